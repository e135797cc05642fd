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
mlockall where permitted (else one warning naming what is missing, and the run goes on), the
PM QoS CPU wake-up latency held at ``cpu_dma_latency_us`` (``/dev/cpu_dma_latency``, 0 by
default in the service, as cyclictest holds it while it measures: a CPU left to enter an idle
state is slow to wake for the cycle's timer or the drives' answer; docs/design.md "One cycle"
has the figures), the garbage collector frozen and disabled (nothing on the cycle's path needs
it), and the interpreter's thread switch interval cut to ``switch_interval``
(``sys.setswitchinterval``, default 0.2 ms instead of CPython's 5 ms: a zenoh callback or
publisher thread holding the GIL when the cycle wakes keeps it for up to one interval, so the
interval bounds that delay; :class:`HelperGate` keeps the helpers' bursts out of the wake-up);
all of it restored by ``stop``.

Phase: an interrupt that lands on the cycle's CPU while it spins holds the spin up by its
length (on this VM 20-80 us a time: a VM exit, measured with the spin loop's gaps and the thread's
context-switch counts: no switch, so neither the GIL nor another thread), and the cycle is late
by that much when the interrupt straddles its deadline. The kernel's scheduler tick (HZ 250:
every 4 ms, at the same phase of CLOCK_MONOTONIC on every CPU) is the most frequent and sits at
a fixed phase: with deadlines at a phase it straddles, one cycle in four was late (quiet runs
0.1-8 % late cycles, p99 1 us or 50-85 us, depending only on where ``start`` happened to put
the deadlines). So ``start`` (``align``, default on) spins ``ALIGN_S`` on the cycle's CPU first,
histograms where the gaps start modulo the period, and puts the deadlines at the phase whose
``ALIGN_BEFORE_S`` before it saw the fewest (every anchoring and re-anchoring keeps that phase:
the first cycle comes up to one period later). A machine without periodic interrupts there
(nothing seen): the deadlines stay where they fall.

Phase guard: an interrupt that recurs every period at a phase that drifts against
CLOCK_MONOTONIC cannot be aligned away at start. On this VM the hypervisor's own 1 kHz tick
takes the guest's CPU for ~7.5 us every millisecond, and its phase drifts 25-30 us/s against
the guest's clock (a spin on the cycle's CPU, FIFO 80, 12 s: 920 gaps per 0.9 s in one 100 us
bin of the period, moving one bin every 3-4 s; CLOCK_MONOTONIC against CLOCK_MONOTONIC_RAW 0.03
ppm, so not NTP): once every ~35 s it crosses the deadlines, and for the quarter to half second
it straddles them every cycle is late by up to its length (a window of 5,000 cycles with 569
late, p99 8 us, against ~0 in the windows beside it). The spin sees it coming: each wait notes
where the last two gaps in its spin began (:class:`PhaseGuard`), and when a gap that recurs starts
closer than ``GUARD_NS`` before the deadline the clock moves its deadlines by one hop of at
most ``GUARD_ZONE_NS``: earlier, if the gap was seen drifting in from further back every
cycle (it then falls just after the deadline and drifts on away from it), else later (it then
falls well before the deadline, in the spin). A hop makes one SYNC interval that much shorter
or longer, less than a CAN frame's time at 1 Mbit/s (~110-135 us), the jitter any SYNC
already has on a busy bus; ``hops`` counts them (the cycle's timing ``phase_hops``). A
RealtimeClock, FIFO 80 on its own CPU, 0.3 ms of sleep a cycle, runs of 60 s: without the
guard 490 and 976 wake-ups later than 2 us (p99 0.3 and 6.5 us, by how long the crossing
lasted); with it 44 and 55 (p99 0.2 us), in 8 and 4 hops.

Re-anchoring: :meth:`RealtimeClock.reanchor` makes a given cycle due one period from now (the
cycle calls it when it starts running and after a blocking ``hardware.enable()``); a wake-up
more than ``stall_periods`` periods late (default one) is a stall: the clock re-anchors itself
at once and says how many cycles were skipped (``stalled``), which the cycle counts once, with
the cycles skipped, rather than running the backlog back to back: SYNCs closer together than
the period the drives were told, and every cycle of the backlog a miss (a 4.6 ms stall of this
VM made five in a row). cyclictest skips the periods a late wake-up missed alike.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = ["Clock", "HelperGate", "LockstepClock", "PhaseGuard", "RealtimeClock", "TimingStats",
           "CpuReservation", "HIST_BINS_US", "cpu_list", "quiet_phase", "reserve_cpu",
           "spin_gaps"]

#: Histogram bins: 1 us wide from 0 to HIST_BINS_US us; longer values go to an overflow bin
#: (their maximum is kept exactly).
HIST_BINS_US = 20000

#: GIL switch interval while a RealtimeClock runs (s); CPython's default is 5 ms.
SWITCH_INTERVAL = 2e-4

#: How long ``start`` spins to find where the periodic interrupts fall (s), the gap in the spin
#: taken for an interrupt (ns), the bins of the histogram (ns), and how long before a deadline
#: an interrupt may start and still straddle it (s: the longest gaps seen are ~80 us).
ALIGN_S = 0.2
ALIGN_GAP_NS = 5_000
ALIGN_BIN_NS = 10_000
ALIGN_BEFORE_S = 120e-6

#: The phase guard (module docstring): a gap in the spin longer than ``GUARD_GAP_NS`` is an
#: interrupt; one starting less than ``GUARD_NS`` before the deadline is moved
#: ``GUARD_MARGIN_NS`` past that line (after the deadline, or before the guard's line); gaps
#: up to ``GUARD_ZONE_NS`` before it are watched as they drift in; a gap recurs if seen again
#: within ``GUARD_RECUR`` cycles (the kernel's 250 Hz tick is every 4th cycle at 1 kHz); one
#: that drifted in has moved less than ``GUARD_STEP_NS`` since it was last seen.
GUARD_GAP_NS = 2_000
GUARD_NS = 25_000
GUARD_MARGIN_NS = 20_000
GUARD_ZONE_NS = 100_000
GUARD_RECUR = 4
GUARD_STEP_NS = 2_000

#: The PM QoS CPU wake-up latency request (Documentation/power/pm_qos_interface.rst).
PM_QOS_PATH = "/dev/cpu_dma_latency"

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
    (None: leave it); ``align``: put the deadlines where the periodic interrupts are not (the
    module docstring; ``phase_ns`` is then the chosen phase modulo the period, None: none
    seen); ``guard``: hop the deadlines away from a recurring interrupt that drifts towards
    them (:class:`PhaseGuard`; ``hops`` counts the hops, ``hopped`` is the last wait's). Cycle
    0 is due one to two periods after :meth:`start`.
    """

    timed = True
    has_deadlines = True

    def __init__(self, period: float, priority: int | None = None, cpu: int | None = None,
                 lock_memory: bool = True, spin_s: float = 200e-6,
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
        self.guard = PhaseGuard() if guard and self.spin_ns >= GUARD_ZONE_NS else None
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
        if self.cpu_dma_latency_us is not None:
            self._hold_pm_qos(self.cpu_dma_latency_us)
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


class PhaseGuard:
    """Where to move the deadlines so that an interrupt recurring every period does not
    straddle them (the module docstring, "Phase guard"). Pure: fed once a cycle with how long
    before its deadline the last two gaps of its spin began, it answers the hop (ns: + later,
    - earlier; 0: none) for the deadlines from the next cycle on.

    - a gap starting ``zone_ns`` or more before the deadline: ignored;
    - in [``guard_ns``, ``zone_ns``): watched (one seen there on consecutive cycles recurs
      every period, drifting in or out) and remembered with the gap before it in the same
      spin, if that too is in the zone (the last ``RING`` such sightings);
    - under ``guard_ns``: if a gap was in the watched zone on ``run`` cycles in a row up to
      ``recur`` cycles ago, less than ``GUARD_STEP_NS`` further back than this one, it has
      drifted in (another interrupt nearer the deadline, while the drifting one is still in
      the zone, is not it: measured, such lone gaps made half the hops until this was
      checked, each putting the drifting one after the deadline to cross it once more): hop
      earlier by its distance plus ``margin_ns``, so that it falls after the deadline and
      drifts on away from it; the hop grows past any gap remembered from the last
      ``2 * recur`` cycles that it would otherwise bring under ``guard_ns`` (the kernel's tick
      sitting a little further back: without it, that tick took the next hop, and the two
      hopped the deadlines to and fro);
      otherwise, if a gap was under ``guard_ns`` ``recur`` cycles ago or less (one that recurs
      but was not seen drifting in: it came from after the deadline, or sits at a fixed
      phase), hop later, so that the deadline comes ``guard_ns + margin_ns`` after it; a gap
      alone is only noted (a single interrupt is no reason to move).
    After a hop the guard starts afresh. No allocation per call."""

    RING = 16

    def __init__(self, guard_ns: int = GUARD_NS, margin_ns: int = GUARD_MARGIN_NS,
                 zone_ns: int = GUARD_ZONE_NS, recur: int = GUARD_RECUR, run: int = 3) -> None:
        if not 0 < guard_ns < zone_ns or margin_ns <= 0 or recur < 1 or run < 1:
            raise ValueError(f"phase guard: expected 0 < guard_ns < zone_ns, margin_ns > 0, "
                             f"recur >= 1, run >= 1; got guard_ns {guard_ns}, zone_ns "
                             f"{zone_ns}, margin_ns {margin_ns}, recur {recur}, run {run}")
        self.guard_ns, self.margin_ns, self.zone_ns = guard_ns, margin_ns, zone_ns
        self.recur, self.run = recur, run
        self._ks = [0] * self.RING
        self._xs = [0] * self.RING
        self._reset()

    def _reset(self) -> None:
        never = -(1 << 62)
        self._zone_k = self._close_k = never
        self._zone_run = 0
        self._zone_x = 0
        ks = self._ks
        for i in range(self.RING):
            ks[i] = never
        self._i = 0

    def _note(self, k: int, x_ns: int) -> None:
        i = self._i
        self._ks[i] = k
        self._xs[i] = x_ns
        self._i = (i + 1) % self.RING

    def hop(self, k: int, near_ns: int | None, before_ns: int | None = None) -> int:
        """Cycle ``k``'s spin saw its last gap begin ``near_ns`` before the deadline and the
        one before that ``before_ns`` (None: no such gap); the hop for the deadlines from cycle
        ``k + 1`` on."""
        if near_ns is None or near_ns >= self.zone_ns or near_ns < 0:
            return 0
        guard, margin = self.guard_ns, self.margin_ns
        if before_ns is not None and guard <= before_ns < self.zone_ns:
            self._note(k, before_ns)  # e.g. the kernel's tick behind a nearer interrupt
        if near_ns >= guard:
            self._zone_run = self._zone_run + 1 if k == self._zone_k + 1 else 1
            self._zone_k = k
            self._zone_x = near_ns
            self._note(k, near_ns)
            return 0
        if self._zone_run >= self.run and k - self._zone_k <= self.recur \
                and self._zone_x - near_ns <= GUARD_STEP_NS:
            shift = near_ns + margin
            ks, xs, since = self._ks, self._xs, k - 2 * self.recur
            moved = True
            while moved and shift < self.zone_ns:
                moved = False
                for i in range(self.RING):
                    x = xs[i]
                    if ks[i] >= since and shift <= x < shift + guard:
                        shift = x + margin
                        moved = True
            shift = -min(shift, self.zone_ns)
        elif k - self._close_k <= self.recur:
            shift = guard + margin - near_ns
        else:
            self._close_k = k
            return 0
        self._reset()
        return shift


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
    ``cpu`` (:class:`RealtimeClock` ``cpu``). Why: a thread woken on the cycle's CPU costs it a
    rescheduling interrupt, which delays its spin like any interrupt (a VM exit here), and runs
    there whenever the cycle sleeps; measured under a goal flood (10,000 puts/s): 877-1,453
    rescheduling interrupts/s on the cycle's CPU with nothing pinned, 11-17/s with the cycle on
    it and the rest kept off it (/proc/interrupts RES). With one CPU only, nothing moves (the
    rest shares it: ``others`` empty).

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


def spin_gaps(seconds: float, gap_ns: int = ALIGN_GAP_NS) -> list[int]:
    """Spin for ``seconds`` reading CLOCK_MONOTONIC; the times (ns) at which a read came more
    than ``gap_ns`` after the one before: where something took the CPU (an interrupt)."""
    mono = time.monotonic_ns
    out: list[int] = []
    prev = mono()
    end = prev + round(seconds * 1e9)
    while prev < end:
        now = mono()
        if now - prev > gap_ns:
            out.append(prev)
        prev = now
    return out


def quiet_phase(gaps: list[int], period_ns: int, bin_ns: int = ALIGN_BIN_NS,
                before_s: float = ALIGN_BEFORE_S) -> int | None:
    """The phase (ns modulo ``period_ns``) for deadlines that the interrupts starting at
    ``gaps`` straddle least: the end of the ``before_s`` window (bins of ``bin_ns``, circular)
    in which the fewest gaps started, its middle when several windows tie (None: no gaps)."""
    if not gaps:
        return None
    n = max(1, period_ns // bin_ns)
    hist = [0] * n
    for t in gaps:
        hist[(t % period_ns) * n // period_ns] += 1
    w = max(1, round(before_s * 1e9 / bin_ns))
    # counts of the window ending at bin j (the deadline at the end of bin j)
    win = [sum(hist[(j - i) % n] for i in range(w)) for j in range(n)]
    best = min(win)
    # the longest run of best windows (circular); its middle
    run_start, run_len, best_start, best_len = 0, 0, 0, 0
    for j in range(2 * n):
        if win[j % n] == best:
            if run_len == 0:
                run_start = j
            run_len += 1
            if run_len > best_len:
                best_start, best_len = run_start, min(run_len, n)
        else:
            run_len = 0
    j = (best_start + best_len // 2) % n
    return ((j + 1) * period_ns) // n % period_ns


class HelperGate:
    """Where a helper thread of the cycle's process (the zenoh publisher, the log's event
    forwarder) does its Python work: not across the cycle's next wake-up.

    A thread that holds the GIL when the cycle wakes keeps the cycle waiting for up to a switch
    interval; woken in the cycle's ``idle`` it starts in the time left before the next
    deadline, but a burst of work (the events of a goal, echoed, encoded, published and
    forwarded) can run into that deadline. :meth:`wait`, called before a batch of ``units``
    such units of work, returns at once while the cycle's next wake-up (its deadline minus the
    clock's spin) is at least ``units`` x ``need_s`` away (``units`` capped at ``max_units``),
    and otherwise sleeps, once, until ``work_s`` after that wake-up, when the cycle's bus wait
    and compute are normally done (the window left then, a period less ``work_s`` and the
    spin, is what a batch gets). It never waits while the clock does not run or the cycle is
    behind by more than ``work_s`` (a stall, a start-up), and never more than once a call: it
    cannot block a helper for long. ``next_cycle``: the index of the cycle due next
    (``Cycle.k``).

    ``priority``: the SCHED_FIFO priority a helper thread takes at its first :meth:`wait`
    (None: its policy is left alone; the service gives 1, the lowest, when the cycle runs
    SCHED_FIFO). Why: a helper that holds the GIL and is preempted by ordinary load on its CPU
    (a goal flood's zenoh receive threads, any other process) keeps the GIL, and the cycle
    waits, after its wake-up, until that helper runs again: measured under a flood of 10,000
    goal puts/s, 23-36 late cycles in 15,000-30,000 whose wake-up waited for the GIL (a second
    voluntary context switch inside ``wait``) with the helpers under normal scheduling, 0-8 in
    15,000 at priority 1. Their work is bounded by what the cycle produces (its events, its
    state rate), so they cannot starve that CPU's ordinary threads.
    """

    def __init__(self, clock: RealtimeClock, next_cycle: Callable[[], int],
                 need_s: float = 200e-6, work_s: float = 600e-6, max_units: int = 3,
                 priority: int | None = None) -> None:
        if priority is not None and not 1 <= priority <= 99:
            raise ValueError(f"helper priority: expected 1..99, got {priority!r}")
        self._clock = clock
        self._next = next_cycle
        self.need_ns = round(need_s * 1e9)
        self.max_units = max_units
        self.work_ns = round(work_s * 1e9)
        self.priority = priority
        #: Native ids of the threads raised to ``priority`` (or refused: tried once each).
        self.raised: set[int] = set()
        #: Waits made so far (for the curious; not on any path that matters).
        self.waits = 0

    def wait(self, units: int = 1) -> None:
        """Before ``units`` units of work (a batch of messages): room for all of them, up to
        ``max_units`` (a larger backlog goes in one window: waiting a window per few messages
        would let a flood's events outrun the helper)."""
        c = self._clock
        if not c.started:
            return
        if self.priority is not None and (tid := threading.get_native_id()) not in self.raised:
            self._raise(tid, self.priority)
        room = c.deadline_ns(self._next()) - c.spin_ns - time.monotonic_ns()
        if room >= self.need_ns * min(max(units, 1), self.max_units):
            return
        pause = room + self.work_ns
        if pause > 0:
            self.waits += 1
            time.sleep(pause * 1e-9)

    def _raise(self, tid: int, priority: int) -> None:
        self.raised.add(tid)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            pass  # not permitted: the cycle's own priority was refused too, and warned about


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
        #: Cycles that ran and ended after the next deadline (``misses`` without the stalls).
        self.overruns = 0
        #: Stalls (wake-ups so late the clock re-anchored) and the cycles they skipped.
        self.stalls = 0
        self.skipped = 0
        self.in_a_row = 0
        self.max_in_a_row = 0
        #: Phase hops of the clock's guard (:class:`PhaseGuard`).
        self.phase_hops = 0

    def record(self, lateness_ns: int, compute_ns: int, bus_wait_ns: int, missed: bool) -> None:
        self.lateness.add(lateness_ns)
        self.compute.add(compute_ns)
        self.bus_wait.add(bus_wait_ns)
        self.cycles += 1
        if missed:
            self.misses += 1
            self.overruns += 1
            self.in_a_row += 1
            if self.in_a_row > self.max_in_a_row:
                self.max_in_a_row = self.in_a_row
        else:
            self.in_a_row = 0

    def record_stall(self, skipped: int) -> None:
        """A stall of the loop: ``skipped`` cycles that never ran count as misses in a row."""
        self.misses += skipped
        self.stalls += 1
        self.skipped += skipped
        self.in_a_row += skipped
        if self.in_a_row > self.max_in_a_row:
            self.max_in_a_row = self.in_a_row

    def snapshot(self) -> dict[str, Any]:
        """Percentiles (us, upper bin edges: 1 us resolution), maxima, misses, cycles.

        ``misses`` = ``overruns`` (cycles that ended after the next deadline) + ``skipped``
        (cycles a stall skipped); ``stalls`` counts the stalls themselves, so that
        ``overruns + stalls`` counts late cycles as cyclictest counts late wake-ups (it skips
        the periods a late wake-up missed, as this clock does, and counts the wake-up once)."""
        out: dict[str, Any] = {"cycles": self.cycles, "misses": self.misses,
                               "overruns": self.overruns, "stalls": self.stalls,
                               "skipped": self.skipped,
                               "max_misses_in_a_row": self.max_in_a_row,
                               "phase_hops": self.phase_hops}
        for name, h, ps in (("lateness", self.lateness, (0.5, 0.99)),
                            ("compute", self.compute, (0.5, 0.99)),
                            ("bus_wait", self.bus_wait, (0.5, 0.99))):
            n = h.n
            for p in ps:
                out[f"{name}_p{round(p * 100)}_us"] = h.percentile(p, n)
            out[f"{name}_max_us"] = h.max_ns / 1000.0 if n else None
        return out

