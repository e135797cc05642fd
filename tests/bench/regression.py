"""Known regressions, put back for one benchmark run, to show that each timing budget can fail.

``GIMBAL_BENCH_REGRESSION=NAME`` (read by rt_service.py, test_rt_bench.py and this launcher;
unset or empty: none) selects one of :data:`REGRESSIONS`. Each is applied in the benchmark's
own harness, never by a branch in the product: a key of the service's config file
(:func:`config_lines`), or a default of ``RealtimeClock.__init__`` changed before
``gimbal_rt.cli.main`` runs, when the service is started as ``python regression.py run ...``
(this file as a launcher, :func:`service_argv`). Owns nothing else.

Which budget each is meant to fail (docs/benchmarks.md "Timing budgets that measure the product"):

- ``spin``: the clock's spin back to 200 us before every deadline (the default before the
  sleep-policy change): the process CPU per cycle;
- ``no_fifo``: the cycle under normal scheduling (``realtime.priority = 0``): late cycles
  against the transport's floor and cyclictest;
- ``gil_5ms``: CPython's 5 ms GIL switch interval instead of the clock's 0.2 ms: a helper or
  zenoh thread holding the GIL when the cycle wakes keeps it up to 5 ms (the flood's extra
  late cycles);
- ``guard_off``: the phase guard off (``realtime.guard = false``): the hypervisor tick
  straddling the deadlines;
- ``tpdo_short``: the cycle waits only 250 us for its TPDO1s (``fieldbus.tpdo_timeout``):
  the drives' answers missed, bridged by the observer (pointing in real time vs lockstep).
"""

from __future__ import annotations

import inspect
import os
import sys
from pathlib import Path

__all__ = ["ENV", "REGRESSIONS", "active", "apply_clock", "config_lines", "service_argv"]

ENV = "GIMBAL_BENCH_REGRESSION"
#: name -> what it puts back (printed beside the figures).
REGRESSIONS = {
    "spin": "RealtimeClock spin_s 200 us (the former default)",
    "no_fifo": "[realtime] priority = 0 (normal scheduling)",
    "gil_5ms": "RealtimeClock switch_interval None (CPython's 5 ms)",
    "guard_off": "[realtime] guard = false",
    "tpdo_short": "[fieldbus] tpdo_timeout = 0.00025 s (a quarter period)",
}
#: Regressions that are a default of RealtimeClock.__init__: name -> (parameter, value).
_CLOCK = {"spin": ("spin_s", 200e-6), "gil_5ms": ("switch_interval", None)}


def active() -> str:
    """The regression this run puts back ('' for none); an unknown name is refused
    (ValueError naming the known ones)."""
    name = os.environ.get(ENV, "").strip()
    if name and name not in REGRESSIONS:
        raise ValueError(f"{ENV}={name!r}: expected one of {', '.join(sorted(REGRESSIONS))}")
    return name


def config_lines(section: str) -> list[str]:
    """The config-file lines of ``section`` (``realtime``, ``fieldbus``) the active regression
    puts in (empty: none)."""
    name = active()
    lines = {("no_fifo", "realtime"): ["priority = 0"],
             ("guard_off", "realtime"): ["guard = false"],
             ("tpdo_short", "fieldbus"): ["tpdo_timeout = 0.00025"]}
    return lines.get((name, section), [])


def service_argv(gimbal_rt: Path) -> list[str]:
    """How to start ``gimbal-rt``: itself, or this launcher where the active regression is a
    clock default."""
    if active() in _CLOCK:
        return [sys.executable, str(Path(__file__).resolve())]
    return [str(gimbal_rt)]


def apply_clock() -> None:
    """Change the RealtimeClock default the active regression names (none: nothing)."""
    name = active()
    if name not in _CLOCK:
        return
    from gimbal_rt.cycle.clock import RealtimeClock

    param, value = _CLOCK[name]
    init = RealtimeClock.__init__
    names = [p.name for p in inspect.signature(init).parameters.values()
             if p.default is not inspect.Parameter.empty]
    defaults = list(init.__defaults__ or ())
    defaults[names.index(param)] = value
    init.__defaults__ = tuple(defaults)


if __name__ == "__main__":
    try:
        apply_clock()
    except ValueError as exc:
        print(f"regression.py: {exc}", file=sys.stderr)
        sys.exit(2)
    from gimbal_rt.cli import main

    sys.exit(main(sys.argv[1:]))
