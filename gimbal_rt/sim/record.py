"""The per-cycle record of a simulation: one preallocated float64 array, one row per cycle.

Owns the column layout (``COLUMNS``) that the busless runner fills and that a later MCAP logger
or report reads: ``cycle, t, q_ref[3], q_meas[3], qd_meas[3], q_hat[3], qd_hat[3], tau[3],
gamma_q[3], offset_q[3], gamma_qd[3], offset_qd[3], q[3], qd[3]`` (``q``, ``qd``: the true
state, simulation only). ``tau`` is the torque computed in that cycle (it acts from the next
SYNC on). Must not write files.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["COLUMNS", "FIELDS", "NCOL", "CycleRecord"]

FIELDS: tuple[tuple[str, int], ...] = (
    ("cycle", 1), ("t", 1), ("q_ref", 3), ("q_meas", 3), ("qd_meas", 3), ("q_hat", 3),
    ("qd_hat", 3), ("tau", 3), ("gamma_q", 3), ("offset_q", 3), ("gamma_qd", 3),
    ("offset_qd", 3), ("q", 3), ("qd", 3),
)
COLUMNS: tuple[str, ...] = tuple(
    name if n == 1 else f"{name}[{i}]" for name, n in FIELDS for i in range(n))
NCOL = len(COLUMNS)
_SLICES: dict[str, slice | int] = {}
_c = 0
for _name, _n in FIELDS:
    _SLICES[_name] = _c if _n == 1 else slice(_c, _c + _n)
    _c += _n


class CycleRecord:
    """Rows 0..n-1 of a run; ``rec.q_hat`` is an (n, 3) view, ``rec.t`` an (n,) view, etc."""

    def __init__(self, cycles: int) -> None:
        self.data: NDArray[np.float64] = np.zeros((cycles, NCOL))
        self.n = 0

    def field(self, name: str) -> NDArray[np.float64]:
        """The column(s) of ``name`` over the rows written so far (a view)."""
        try:
            s = _SLICES[name]
        except KeyError:
            raise KeyError(f"unknown record field {name!r}; fields: "
                           f"{', '.join(n for n, _ in FIELDS)}") from None
        return self.data[:self.n, s]

    def __getattr__(self, name: str) -> NDArray[np.float64]:
        if name in _SLICES:
            return self.field(name)
        raise AttributeError(name)
