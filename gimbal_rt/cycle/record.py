"""The per-cycle row of the control cycle: its column layout, and an in-memory record of rows.

Owns ``FIELDS`` / ``COLUMNS`` / ``NCOL`` (the one layout every sink, log and report reads, by
name) and :class:`CycleRecord` (rows in one float64 array, for tests, plots and the demo):
``cycle, t, q_ref[3], q_meas[3], qd_meas[3], q_hat[3], qd_hat[3], tau[3], gamma_q[3],
offset_q[3], gamma_qd[3], offset_qd[3], q[3], qd[3], lateness_us, compute_us, bus_wait_us,
state``.

- ``q_meas`` / ``qd_meas``: what the controller was handed (a missing TPDO1 bridged, see
  gimbal_rt.cycle.cycle); ``q_hat`` / ``qd_hat``: what the I-PD closed on; ``tau``: the torque
  computed in that cycle (it acts from the next SYNC on);
- ``q``, ``qd``: the true state where the hardware is simulated, NaN otherwise;
- wall-clock fields, and only they, end in ``_us`` or start with ``wall``: wake-up lateness,
  compute time and bus wait of the cycle (0 under a clock that does not time, e.g. lockstep
  sim, which keeps records deterministic to the bit);
- ``state``: the lifecycle code (gimbal_rt.cycle.lifecycle.STATE_CODES).
Readers find columns by name through FIELDS, never by position; the writer too
(:func:`row_builder`: the row's tuple made from FIELDS, in its order, from one expression per
column named by field). Must not write files.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["COLUMNS", "FIELDS", "NCOL", "CycleRecord", "column_index", "field_slice",
           "row_builder"]

FIELDS: tuple[tuple[str, int], ...] = (
    ("cycle", 1), ("t", 1), ("q_ref", 3), ("q_meas", 3), ("qd_meas", 3), ("q_hat", 3),
    ("qd_hat", 3), ("tau", 3), ("gamma_q", 3), ("offset_q", 3), ("gamma_qd", 3),
    ("offset_qd", 3), ("q", 3), ("qd", 3),
    ("lateness_us", 1), ("compute_us", 1), ("bus_wait_us", 1), ("state", 1),
)
COLUMNS: tuple[str, ...] = tuple(
    name if n == 1 else f"{name}[{i}]" for name, n in FIELDS for i in range(n))
NCOL = len(COLUMNS)
_SLICES: dict[str, slice | int] = {}
_c = 0
for _name, _n in FIELDS:
    _SLICES[_name] = _c if _n == 1 else slice(_c, _c + _n)
    _c += _n
del _c, _name, _n


def field_slice(name: str) -> slice | int:
    """Column index (1-wide field) or slice (3-wide field) of ``name`` in a row."""
    try:
        return _SLICES[name]
    except KeyError:
        raise KeyError(f"unknown record field {name!r}; fields: "
                       f"{', '.join(n for n, _ in FIELDS)}") from None


def row_builder(args: Sequence[str], sources: Mapping[str, Sequence[str]],
                prelude: Sequence[str] = ()) -> Callable[..., tuple[float, ...]]:
    """A function of ``args`` returning the row: one tuple in FIELDS' order, each field's
    columns the Python expressions ``sources[name]`` (after the ``prelude`` statements).

    Made once (the cycle does it at construction): the row is then one tuple expression, as
    cheap as one written by hand, and its order cannot drift from FIELDS. ValueError naming
    the field where ``sources`` lacks one of FIELDS, has one more, or has the wrong width."""
    names = [n for n, _ in FIELDS]
    extra = sorted(set(sources) - set(names))
    if extra:
        raise ValueError(f"row: {extra[0]!r} is not a record field (FIELDS: {', '.join(names)})")
    cols = []
    for name, width in FIELDS:
        if name not in sources:
            raise ValueError(f"row: no source for record field {name!r}")
        exprs = list(sources[name])
        if len(exprs) != width:
            raise ValueError(f"row: field {name!r} is {width} wide, {len(exprs)} given")
        cols.extend(exprs)
    body = "".join(f"    {line}\n" for line in prelude)
    src = f"def row({', '.join(args)}):\n{body}    return ({', '.join(cols)},)\n"
    scope: dict[str, Any] = {}
    exec(compile(src, "<gimbal_rt.cycle.record row>", "exec"), scope)  # noqa: S102
    fn: Callable[..., tuple[float, ...]] = scope["row"]
    return fn


def column_index(column: str) -> int:
    """Index of one column (``"q_ref[1]"``, ``"t"``) in a row."""
    try:
        return COLUMNS.index(column)
    except ValueError:
        raise KeyError(f"unknown record column {column!r}") from None


class CycleRecord:
    """Rows 0..n-1 of a run; ``rec.q_hat`` is an (n, 3) view, ``rec.t`` an (n,) view, etc.

    ``cycles``: rows preallocated; :meth:`append` grows the array (doubling) beyond them.
    """

    def __init__(self, cycles: int) -> None:
        self.data: NDArray[np.float64] = np.zeros((max(int(cycles), 0), NCOL))
        self.n = 0

    def append(self, row: tuple[float, ...]) -> None:
        n = self.n
        data = self.data
        if n == len(data):
            grown = np.zeros((max(2 * n, 1024), NCOL))
            grown[:n] = data
            self.data = data = grown
        data[n] = row
        self.n = n + 1

    def field(self, name: str) -> NDArray[np.float64]:
        """The column(s) of ``name`` over the rows written so far (a view)."""
        return self.data[:self.n, field_slice(name)]

    def __getattr__(self, name: str) -> NDArray[np.float64]:
        if name in _SLICES:
            return self.field(name)
        raise AttributeError(name)
