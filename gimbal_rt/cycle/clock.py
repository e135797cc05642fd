"""The clocks the cycle runs on, and the timing figures it keeps.

Owns :class:`LockstepClock` (the next cycle as soon as the last is done: simulation, replay,
a lockstep bus), :class:`RealtimeClock` (absolute deadlines on CLOCK_MONOTONIC, the service and
``sim --realtime``) and :class:`TimingStats` (fixed-size histograms of wake-up lateness, compute
time and bus wait; deadline misses). The cycle asks its clock for the time (``now_ns``); it has
none of its own. Must not know about controllers, hardware or sinks.

Real time: deadline k is ``t0 + k * period`` in integer nanoseconds (no accumulated drift over
hours); the thread sleeps (clock_nanosleep, TIMER_ABSTIME, where libc has it) to ``spin_s``
before the deadline, then spins on time.monotonic_ns, because a sleep's own wake-up latency is
larger than the spin. While running: SCHED_FIFO at ``priority``, affinity to ``cpu`` and
mlockall where permitted (else one warning naming what is missing, and the run goes on), and
the garbage collector frozen and disabled (nothing on the cycle's path needs it), and the
interpreter's thread switch interval cut to ``switch_interval`` (``sys.setswitchinterval``,
default 0.2 ms instead of CPython's 5 ms: a zenoh callback or publisher thread holding the GIL
when the cycle wakes keeps it for up to one interval, so the interval bounds that delay); all
of it restored by ``stop``.

Re-anchoring: :meth:`RealtimeClock.reanchor` makes a given cycle due one period from now (the
cycle calls it when it starts running and after a blocking ``hardware.enable()``); a wake-up
more than ``stall_periods`` periods late is a stall: the clock re-anchors itself at once and
says how many cycles were skipped (``stalled``), which the cycle counts once as misses, rather
than running the backlog back to back as a thousand misses in a row.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any, Protocol

__all__ = ["Clock", "LockstepClock", "RealtimeClock", "TimingStats", "HIST_BINS_US"]

#: Histogram bins: 1 us wide from 0 to HIST_BINS_US us; longer values go to an overflow bin
#: (their maximum is kept exactly).
HIST_BINS_US = 20000

#: GIL switch interval while a RealtimeClock runs (s); CPython's default is 5 ms.
SWITCH_INTERVAL = 2e-4

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_MCL_CURRENT, _MCL_FUTURE = 1, 2


class Clock(Protocol):
    #: True if the clock measures (``now_ns`` is a real time); False: all timing fields are 0.
    timed: bool
    #: True if cycles have deadlines (a cycle can miss one).
    has_deadlines: bool
    #: Cycles skipped by the stall the last ``wait`` found (0: none; see the module docstring).
    stalled: int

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
    ``cpu``: pin the cycle's thread to this CPU (None: leave it); ``lock_memory``: mlockall;
    ``warn``: where the one warning about what could not be had goes (default warnings.warn);
    ``stall_periods``: a wake-up later than this many periods re-anchors the deadlines (see
    the module docstring); ``switch_interval``: s, the GIL switch interval while running
    (None: leave it). Cycle 0 is due one period after :meth:`start`.
    """

    timed = True
    has_deadlines = True

    def __init__(self, period: float, priority: int | None = None, cpu: int | None = None,
                 lock_memory: bool = True, spin_s: float = 200e-6,
                 warn: Callable[[str], None] | None = None, stall_periods: int = 10,
                 switch_interval: float | None = SWITCH_INTERVAL) -> None:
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
        self.switch_interval = switch_interval
        self.period = period
        self.period_ns = round(period * 1e9)
        self.priority = priority
        self.cpu = cpu
        self.lock_memory = lock_memory
        self.spin_ns = round(spin_s * 1e9)
        self.stall_ns = stall_periods * self.period_ns
        self.stalled = 0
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
            elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                self.missing.append(f"mlockall ({os.strerror(err)}; raise RLIMIT_MEMLOCK or "
                                    "grant CAP_IPC_LOCK)")
            else:
                self._restore.append(lambda: libc.munlockall())
        if self._sleep_abs is None:
            self.missing.append("clock_nanosleep (relative sleeps instead)")
        if self.missing:
            self._warn("real-time clock: running without " + "; ".join(self.missing))
        gc_was = gc.isenabled()
        gc.collect()
        gc.freeze()  # what exists now is never scanned again
        gc.disable()

        def _gc_back() -> None:
            gc.unfreeze()
            if gc_was:
                gc.enable()
        self._restore.append(_gc_back)
        if self.switch_interval is not None:
            old_si = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
            self._restore.append(lambda: sys.setswitchinterval(old_si))
        self.t0_ns = time.monotonic_ns()
        self.started = True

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
        """Cycle ``k`` is due one period from now (after a start-up, an enable, a stall)."""
        self.t0_ns = time.monotonic_ns() - k * self.period_ns

    def wait(self, k: int) -> float:
        """Sleep, then spin, until cycle ``k`` is due; the wake-up lateness in s (>= 0)."""
        if not self.started:
            self.start()
        target = self.t0_ns + (k + 1) * self.period_ns
        mono = time.monotonic_ns
        wake = target - self.spin_ns
        now = mono()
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
        while now < target:
            now = mono()
        late = now - target
        if late > self.stall_ns:
            # A stall: the skipped cycles are counted once (by the cycle, from ``stalled``);
            # cycle k runs now and the deadlines go on from here.
            self.stalled = late // self.period_ns
            self.t0_ns = now - (k + 1) * self.period_ns
        elif self.stalled:
            self.stalled = 0
        return late * 1e-9


def _why(exc: BaseException) -> str:
    if isinstance(exc, PermissionError):
        return "not permitted: run as root or grant CAP_SYS_NICE"
    if isinstance(exc, AttributeError):
        return "not available on this platform"
    return str(exc) or type(exc).__name__


_COARSE = 100  # fine bins per coarse bin: a percentile walks <= 201 + 100 bins


class _Hist:
    """Counts per 1 us bin in [0, HIST_BINS_US), one overflow bin; exact max and count; a
    coarse index (100 us bins) so that a percentile costs a few hundred steps, not 20000."""

    __slots__ = ("bins", "coarse", "n", "max_ns")

    def __init__(self) -> None:
        self.bins = [0] * (HIST_BINS_US + 1)
        self.coarse = [0] * (HIST_BINS_US // _COARSE + 1)
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        if ns < 0:
            ns = 0
        i = ns // 1000
        if i > HIST_BINS_US:
            i = HIST_BINS_US
        self.bins[i] += 1
        self.coarse[i // _COARSE] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile(self, p: float, n: int) -> float | None:
        """Upper edge (us) of the bin holding the p-quantile of the first ``n`` samples; None
        without samples. No copy: read from another thread, a sample added meanwhile may or may
        not be in it (the next snapshot has it)."""
        if n == 0:
            return None
        rank = max(1, int(p * n + 0.999999))  # ceil without float surprises at p * n whole
        acc = 0
        bins = self.bins
        for j, c in enumerate(self.coarse):
            if acc + c < rank:
                acc += c
                continue
            for i in range(j * _COARSE, min((j + 1) * _COARSE, HIST_BINS_US + 1)):
                acc += bins[i]
                if acc >= rank:
                    return float(i + 1) if i < HIST_BINS_US else self.max_ns / 1000.0
            break
        return self.max_ns / 1000.0


class TimingStats:
    """Per-cycle timing of a run in constant memory (see the module docstring).

    ``record`` is called on the cycle's thread; ``snapshot`` from any thread, cheap enough
    for a 50 Hz status (tens of us: no copy, a coarse index; a cycle recorded meanwhile may
    show up only in the next snapshot).
    """

    def __init__(self) -> None:
        self.lateness = _Hist()
        self.compute = _Hist()
        self.bus_wait = _Hist()
        self.cycles = 0
        self.misses = 0
        self.in_a_row = 0
        self.max_in_a_row = 0

    def record(self, lateness_ns: int, compute_ns: int, bus_wait_ns: int, missed: bool) -> None:
        self.lateness.add(lateness_ns)
        self.compute.add(compute_ns)
        self.bus_wait.add(bus_wait_ns)
        self.cycles += 1
        if missed:
            self.misses += 1
            self.in_a_row += 1
            if self.in_a_row > self.max_in_a_row:
                self.max_in_a_row = self.in_a_row
        else:
            self.in_a_row = 0

    def record_stall(self, skipped: int) -> None:
        """A stall of the loop: ``skipped`` cycles that never ran count as misses in a row."""
        self.misses += skipped
        self.in_a_row += skipped
        if self.in_a_row > self.max_in_a_row:
            self.max_in_a_row = self.in_a_row

    def snapshot(self) -> dict[str, Any]:
        """Percentiles (us, upper bin edges: 1 us resolution), maxima, misses, cycles."""
        out: dict[str, Any] = {"cycles": self.cycles, "misses": self.misses,
                               "max_misses_in_a_row": self.max_in_a_row}
        for name, h, ps in (("lateness", self.lateness, (0.5, 0.99)),
                            ("compute", self.compute, (0.5, 0.99)),
                            ("bus_wait", self.bus_wait, (0.5, 0.99))):
            n = h.n
            for p in ps:
                out[f"{name}_p{round(p * 100)}_us"] = h.percentile(p, n)
            out[f"{name}_max_us"] = h.max_ns / 1000.0 if n else None
        return out

