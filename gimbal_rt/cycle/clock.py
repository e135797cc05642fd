"""The clocks the cycle runs on.

Owns :class:`LockstepClock` (the next cycle as soon as the last is done: simulation, replay, a
lockstep bus), :class:`RealtimeClock` (absolute deadlines on CLOCK_MONOTONIC, the service and
``sim --realtime``) and the OS set-up a RealtimeClock takes while it runs. The cycle asks its
clock for the time (``now_ns``); it has none of its own. Must not know about controllers,
hardware or sinks. Where the deadlines sit against interrupts is gimbal_rt.cycle.phase, the
timing figures gimbal_rt.cycle.timing, the CPU kept for the cycle gimbal_rt.cycle.cpu, the
helper threads' gate gimbal_rt.cycle.gate. The figures behind each mechanism are in
docs/benchmarks.md "Why the clock's mechanisms".

What each mechanism of a RealtimeClock buys:

- deadline k is ``t0 + k * period`` in integer nanoseconds: no accumulated drift over hours;
- sleep (clock_nanosleep, TIMER_ABSTIME, where libc has it) to ``spin_s`` (``SPIN_S``, 80 us)
  before the deadline, then spin on time.monotonic_ns: a sleep's own wake-up latency is
  larger than the spin's, and a longer spin only burns CPU (docs/benchmarks.md);
- SCHED_FIFO at ``priority``: ordinary load cannot take the CPU from the cycle;
- affinity to ``cpu``: the cycle on the CPU kept for it (gimbal_rt.cycle.cpu);
- mlockall, on fault (``MCL_ONFAULT``): a page the cycle has touched once (its first
  cycles) is never paged out, so it never faults again (a path first taken later faults
  once), and the pages the process never touches (most of numpy's libraries)
  are not read in and locked;
- the PM QoS CPU wake-up latency held at ``cpu_dma_latency_us`` (``/dev/cpu_dma_latency``, 0 in
  the service, as cyclictest holds it while it measures): a CPU left to enter an idle state is
  slow to wake for the cycle's timer or the drives' answer;
- the garbage collector frozen at start (what start-up made is never scanned again), its
  automatic collections off, and the young generations collected in the cycle's slack
  instead (:meth:`RealtimeClock.wait`, before it sleeps, when the next wake-up is at least
  ``GC_SLACK_NS`` away and ``GC_YOUNG`` new objects are pending; CPython's own thresholds
  otherwise): no collection pause across a deadline, and garbage that a reference cycle
  holds (a helper thread's, an exception's) is still freed rather than locked for good;
- the interpreter's switch interval cut to ``switch_interval`` (default 0.2 ms instead of
  CPython's 5 ms): a helper thread holding the GIL when the cycle wakes keeps it for up to one
  interval, so the interval bounds that delay;
- ``align`` and ``guard``: deadlines where the interrupts are not (gimbal_rt.cycle.phase);
- re-anchoring and stalls: :meth:`RealtimeClock.reanchor` makes a given cycle due one period
  from now (the cycle calls it when it starts running and after a blocking
  ``hardware.enable()``); a wake-up more than ``stall_periods`` periods late is a stall: the
  clock re-anchors itself at once and says how many cycles were skipped (``stalled``), which
  the cycle counts once, rather than running the backlog back to back (SYNCs closer together
  than the period the drives were told, and every cycle of the backlog a miss). cyclictest
  skips the periods a late wake-up missed alike.

Where something cannot be had (no privilege, no libc function), one warning names it and the
run goes on; ``stop`` gives everything back.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any, Protocol

from gimbal_rt.cycle.phase import (
    ALIGN_S,
    GUARD_GAP_NS,
    GUARD_NS,
    GUARD_ZONE_NS,
    PhaseGuard,
    quiet_phase,
    spin_gaps,
)

__all__ = ["Clock", "LockstepClock", "PM_QOS_PATH", "RealtimeClock", "SPIN_S",
           "SWITCH_INTERVAL", "WAKE_NS"]

#: GIL switch interval while a RealtimeClock runs (s); CPython's default is 5 ms.
SWITCH_INTERVAL = 2e-4

#: The PM QoS CPU wake-up latency request (Documentation/power/pm_qos_interface.rst).
PM_QOS_PATH = "/dev/cpu_dma_latency"

#: Young objects pending (``gc.get_count()[0]``) that start a collection in the slack: CPython's
#: own generation-0 threshold; a gen-0 collection of that many costs tens of us here.
GC_YOUNG = 700
#: CPython's thresholds of the older generations (collections of the one below, pending).
GC_OLDER = 10
#: A collection starts only this long (ns) or more before the clock's wake-up.
GC_SLACK_NS = 400_000
#: Pending young objects that start one whatever the slack: a loop with no slack for
#: seconds still has its garbage freed (a miss then, rather than memory locked for good).
GC_FORCE = 50_000

#: How long before a deadline the clock stops sleeping and spins (s): the sleep's wake-up
#: latency covered, at less than half the CPU a 200 us spin took (docs/benchmarks.md "The clock's
#: spin and the process CPU per cycle").
SPIN_S = 80e-6
#: A SCHED_FIFO sleep's usual wake-up latency here (ns; cyclictest's p50 on the build VM is
#: 20-30 us): the part of ``spin_s`` the spin does not see.
WAKE_NS = 20_000

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


class Clock(Protocol):
    #: True if the clock measures (``now_ns`` is a real time); False: all timing fields are 0.
    timed: bool
    #: True if cycles have deadlines (a cycle can miss one).
    has_deadlines: bool
    #: Cycles skipped by the stall the last ``wait`` found (0: none; see the module docstring).
    stalled: int
    #: The phase hop the last ``wait`` made (ns, + later, - earlier; 0: none; module docstring).
    hopped: int

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def wait(self, k: int) -> float:
        """Block until cycle ``k`` is due; the wake-up lateness in s (0 in lockstep)."""
    def now_ns(self) -> int: ...
    def deadline_ns(self, k: int) -> int: ...
    def reanchor(self, k: int) -> None:
        """Cycle ``k`` is due one period from now (later deadlines follow from it)."""


class LockstepClock:
    """No deadlines: cycle k starts when cycle k-1 is done. ``timed``: measure compute time and
    bus wait on CLOCK_MONOTONIC (off by default: the record then holds no wall-clock values
    and a run is deterministic to the bit)."""

    has_deadlines = False
    stalled = 0
    hopped = 0

    def __init__(self, timed: bool = False) -> None:
        self.timed = timed

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def wait(self, k: int) -> float:
        return 0.0

    def now_ns(self) -> int:
        return time.monotonic_ns() if self.timed else 0

    def deadline_ns(self, k: int) -> int:
        return 0

    def reanchor(self, k: int) -> None:
        pass


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc() -> Any:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


class RealtimeClock:
    """Absolute 1 kHz (``period`` s) deadlines on CLOCK_MONOTONIC; see the module docstring.

    ``priority``: SCHED_FIFO priority of the cycle's thread (None: leave the policy alone);
    ``cpu_dma_latency_us``: the PM QoS wake-up latency to hold while running (None: leave it);
    ``cpu``: pin the cycle's thread to this CPU (None: leave it); ``lock_memory``: mlockall;
    ``warn``: where the one warning about what could not be had goes (default warnings.warn);
    ``stall_periods``: a wake-up later than this many periods re-anchors the deadlines (see
    the module docstring); ``switch_interval``: s, the GIL switch interval while running
    (None: leave it); ``align``: put the deadlines where the periodic interrupts are not
    (gimbal_rt.cycle.phase; ``phase_ns`` is then the chosen phase modulo the period, None: none
    seen); ``guard``: hop the deadlines away from a recurring interrupt that drifts towards
    them (gimbal_rt.cycle.phase.PhaseGuard; ``hops`` counts the hops, ``hopped`` is the last
    wait's). Cycle 0 is due one to two periods after :meth:`start`.
    """

    timed = True
    has_deadlines = True

    def __init__(self, period: float, priority: int | None = None, cpu: int | None = None,
                 lock_memory: bool = True, spin_s: float = SPIN_S,
                 warn: Callable[[str], None] | None = None, stall_periods: int = 1,
                 switch_interval: float | None = SWITCH_INTERVAL,
                 cpu_dma_latency_us: int | None = None, align: bool = True,
                 guard: bool = True) -> None:
        if not (period > 0.0) or period > 10.0:
            raise ValueError(f"clock period: expected (0, 10] s, got {period!r}")
        if priority is not None and not 1 <= priority <= 99:
            raise ValueError(f"realtime priority: expected 1..99, got {priority!r}")
        if cpu is not None and cpu < 0:
            raise ValueError(f"realtime cpu: expected >= 0, got {cpu!r}")
        if isinstance(stall_periods, bool) or not isinstance(stall_periods, int) \
                or stall_periods < 1:
            raise ValueError(f"clock stall_periods: expected an integer >= 1, got "
                             f"{stall_periods!r}")
        if switch_interval is not None and not 1e-6 <= switch_interval <= 0.1:
            raise ValueError(f"clock switch_interval: expected 1e-6..0.1 s, got "
                             f"{switch_interval!r}")
        if cpu_dma_latency_us is not None and not 0 <= cpu_dma_latency_us < 2**31:
            raise ValueError(f"clock cpu_dma_latency_us: expected 0..2**31-1 us, got "
                             f"{cpu_dma_latency_us!r}")
        self.cpu_dma_latency_us = cpu_dma_latency_us
        self.switch_interval = switch_interval
        self.period = period
        self.period_ns = round(period * 1e9)
        self.priority = priority
        self.cpu = cpu
        self.lock_memory = lock_memory
        self.spin_ns = round(spin_s * 1e9)
        self.stall_ns = stall_periods * self.period_ns
        self.stalled = 0
        self.align = align
        self.phase_ns: int | None = None
        # The guard watches only the part of the zone the spin sees (it starts a sleep's
        # wake-up after ``spin_s`` before the deadline).
        zone_ns = min(GUARD_ZONE_NS, self.spin_ns - WAKE_NS)
        self.guard = PhaseGuard(zone_ns=zone_ns) if guard and zone_ns > GUARD_NS else None
        self.hops = 0
        self.hopped = 0
        self._warn = warn if warn is not None else self._warnings_warn
        self.t0_ns = 0
        self.started = False
        #: What could not be had at the last start (empty: everything asked for).
        self.missing: list[str] = []
        self._libc = _libc()
        self._ts = _Timespec()
        self._sleep_abs = None
        if self._libc is not None and hasattr(self._libc, "clock_nanosleep"):
            fn = self._libc.clock_nanosleep
            fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                           ctypes.c_void_p]
            fn.restype = ctypes.c_int
            self._sleep_abs = fn
        self._ts_ref = ctypes.byref(self._ts)
        self._restore: list[Callable[[], None]] = []
        #: Collections the slack ran, per generation; unreachable objects they found; the
        #: longest (ns).
        self.gc_runs = [0, 0, 0]
        self.gc_found = 0
        self.gc_max_ns = 0

    @staticmethod
    def _warnings_warn(msg: str) -> None:
        warnings.warn(msg, RuntimeWarning, stacklevel=3)

    # ------------------------------------------------------------------ set-up
    def start(self) -> None:
        """Take what real time needs (see the class docstring); cycle 0 is due in one period."""
        if self.started:
            return
        self.missing = []
        self._restore = []
        if self.priority is not None:
            try:
                old = os.sched_getscheduler(0), os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self._restore.append(lambda: os.sched_setscheduler(0, old[0], old[1]))
            except (OSError, AttributeError) as exc:
                self.missing.append(f"SCHED_FIFO priority {self.priority} ({_why(exc)})")
        if self.cpu is not None:
            try:
                old_cpus = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {self.cpu})
                self._restore.append(lambda: os.sched_setaffinity(0, old_cpus))
            except (OSError, AttributeError) as exc:
                self.missing.append(f"CPU affinity to cpu {self.cpu} ({_why(exc)})")
        if self.lock_memory:
            libc = self._libc
            if libc is None or not hasattr(libc, "mlockall"):
                self.missing.append("mlockall (no libc)")
            # MCL_ONFAULT (Linux >= 4.4): pages lock once touched; without it every mapped page
            # of numpy's libraries is read in and locked, most never used.
            elif (libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0
                  and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0):
                err = ctypes.get_errno()
                self.missing.append(f"mlockall ({os.strerror(err)}; raise RLIMIT_MEMLOCK or "
                                    "grant CAP_IPC_LOCK)")
            else:
                self._restore.append(lambda: libc.munlockall())
        if self.cpu_dma_latency_us is not None:
            self._hold_pm_qos(self.cpu_dma_latency_us)
        if self._sleep_abs is None:
            self.missing.append("clock_nanosleep (relative sleeps instead)")
        if self.missing:
            self._warn("real-time clock: running without " + "; ".join(self.missing))
        gc_was = gc.isenabled()
        gc.collect()
        gc.freeze()  # what exists now is never scanned again
        gc.disable()  # collections run in the slack instead (wait)

        def _gc_back() -> None:
            gc.unfreeze()
            if gc_was:
                gc.enable()
        self._restore.append(_gc_back)
        if self.switch_interval is not None:
            old_si = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
            self._restore.append(lambda: sys.setswitchinterval(old_si))
        self.phase_ns = quiet_phase(spin_gaps(ALIGN_S), self.period_ns) if self.align else None
        self.reanchor(0)
        self.started = True

    def _aligned(self, due_ns: int) -> int:
        """``due_ns``, or the first time after it at the chosen phase."""
        if self.phase_ns is None:
            return due_ns
        return due_ns + (self.phase_ns - due_ns) % self.period_ns

    def _hold_pm_qos(self, us: int) -> None:
        """Hold the PM QoS CPU latency request at ``us`` until :meth:`stop` (the kernel keeps
        it while the file stays open, and drops it when it is closed or the process dies)."""
        try:
            fd = os.open(PM_QOS_PATH, os.O_WRONLY)
        except OSError as exc:
            why = ("not present" if isinstance(exc, FileNotFoundError) else _why(exc))
            self.missing.append(f"{PM_QOS_PATH} {us} us ({why})")
            return
        try:
            os.write(fd, struct.pack("=i", us))
        except OSError as exc:
            os.close(fd)
            self.missing.append(f"{PM_QOS_PATH} {us} us ({_why(exc)})")
            return
        self._restore.append(lambda: os.close(fd))

    def stop(self) -> None:
        """Give back everything :meth:`start` took, newest first."""
        if not self.started:
            return
        self.started = False
        for undo in reversed(self._restore):
            try:
                undo()
            except OSError:
                pass  # e.g. the thread's policy was changed behind our back
        self._restore = []

    # ------------------------------------------------------------------ per cycle
    def deadline_ns(self, k: int) -> int:
        """When cycle ``k`` is due (CLOCK_MONOTONIC ns)."""
        return self.t0_ns + (k + 1) * self.period_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def reanchor(self, k: int) -> None:
        """Cycle ``k`` is due one period from now (after a start-up, an enable, a stall), or
        up to one more, at the chosen phase."""
        self.t0_ns = self._aligned(time.monotonic_ns() + self.period_ns) - (k + 1) * self.period_ns

    def wait(self, k: int) -> float:
        """Sleep, then spin, until cycle ``k`` is due; the wake-up lateness in s (>= 0)."""
        if not self.started:
            self.start()
        target = self.t0_ns + (k + 1) * self.period_ns
        mono = time.monotonic_ns
        wake = target - self.spin_ns
        now = mono()
        if (wake - now > GC_SLACK_NS or gc.get_count()[0] > GC_FORCE) and self._collect():
            now = mono()  # only a collection that ran took time
        if wake > now:
            fn = self._sleep_abs
            if fn is not None:
                ts = self._ts
                ts.tv_sec = wake // 1_000_000_000
                ts.tv_nsec = wake % 1_000_000_000
                fn(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ref, None)
            else:
                time.sleep((wake - now) * 1e-9)
        now = mono()
        gap_at = gap_before = 0
        prev = now
        while now < target:
            now = mono()
            if now - prev > GUARD_GAP_NS:
                gap_before = gap_at
                gap_at = prev  # the last gap before the deadline: the one that matters
            prev = now
        late = now - target
        guard = self.guard
        if guard is not None:
            hop = guard.hop(k, target - gap_at if gap_at else None,
                            target - gap_before if gap_before else None)
            self.hopped = hop
            if hop:
                self.hops += 1
                self.t0_ns += hop
                if self.phase_ns is not None:
                    self.phase_ns = (self.phase_ns + hop) % self.period_ns
        if late > self.stall_ns:
            # A stall: the skipped cycles are counted once (by the cycle, from ``stalled``);
            # cycle k runs now and the deadlines go on from here.
            self.stalled = late // self.period_ns
            self.t0_ns = self._aligned(now + self.period_ns) - (k + 2) * self.period_ns
        elif self.stalled:
            self.stalled = 0
        return late * 1e-9

    def _collect(self) -> bool:
        """The collection CPython would make now, if one is due (module docstring); whether
        one ran."""
        young, mid, old = gc.get_count()
        if young < GC_YOUNG:
            return False
        gen = 2 if old >= GC_OLDER else 1 if mid >= GC_OLDER else 0
        t0 = time.monotonic_ns()
        self.gc_found += gc.collect(gen)
        took = time.monotonic_ns() - t0
        self.gc_runs[gen] += 1
        if took > self.gc_max_ns:
            self.gc_max_ns = took
        return True


def _why(exc: BaseException) -> str:
    if isinstance(exc, PermissionError):
        return "not permitted: run as root or grant CAP_SYS_NICE"
    if isinstance(exc, AttributeError):
        return "not available on this platform"
    return str(exc) or type(exc).__name__
