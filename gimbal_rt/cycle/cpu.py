"""Keeping a CPU for the cycle alone.

Owns :func:`reserve_cpu` (every thread of the process off the cycle's CPU, so that all it
starts later is born elsewhere), :class:`CpuReservation` (what was done, and its undoing) and
:func:`cpu_list`. Buys: no other thread of the process woken on the cycle's CPU, each of which
would cost the spin a rescheduling interrupt and run there whenever the cycle sleeps (figures:
docs/benchmarks.md "Why the clock's mechanisms"). Must not touch the cycle's own thread's
scheduling (:class:`gimbal_rt.cycle.clock.RealtimeClock` ``cpu`` moves it) nor know about the
cycle.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["CpuReservation", "cpu_list", "reserve_cpu"]


@dataclass(frozen=True)
class CpuReservation:
    """What :func:`reserve_cpu` did: the cycle's CPU (None: none reserved), the CPUs left to
    the rest (empty: nothing moved), and those the process had before (for :meth:`release`)."""

    cpu: int | None
    others: frozenset[int]
    allowed: frozenset[int]

    def release(self) -> None:
        """Every thread of the process back on the CPUs it had before."""
        if self.others:
            _all_threads_to(self.allowed)


def _all_threads_to(cpus: frozenset[int]) -> None:
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except ProcessLookupError:
            pass  # ended meanwhile


def reserve_cpu(cpu: int | str | None) -> CpuReservation:
    """Keep CPU ``cpu`` for the cycle alone (``"last"``: the highest the process may use;
    None: nothing reserved).

    Every thread of the process moves to the other CPUs (those there already, e.g. the BLAS
    libraries' workers, and the calling one), so every thread and process started from then on
    (zenoh's, the publisher, the log writer) is born there; the cycle's thread moves itself to
    ``cpu`` (:class:`gimbal_rt.cycle.clock.RealtimeClock` ``cpu``). Why: a thread woken on the
    cycle's CPU costs it a rescheduling interrupt, which delays its spin like any interrupt, and
    runs there whenever the cycle sleeps (the module docstring). With one CPU only, nothing
    moves (the rest shares it: ``others`` empty).

    ValueError: ``cpu`` is not one the process may use (the message names them). OSError from
    the kernel goes to the caller."""
    allowed = frozenset(os.sched_getaffinity(0))
    if cpu is None:
        return CpuReservation(None, frozenset(), allowed)
    chosen = max(allowed) if cpu == "last" else cpu
    if not isinstance(chosen, int) or chosen not in allowed:
        raise ValueError(f"realtime.cpu {cpu!r}: not one of the CPUs this process may use "
                         f"({cpu_list(allowed)})")
    others = allowed - {chosen}
    if others:
        _all_threads_to(others)
    return CpuReservation(chosen, others, allowed)


def cpu_list(cpus: frozenset[int]) -> str:
    """CPU numbers for a message: "0, 1"."""
    return ", ".join(map(str, sorted(cpus)))
