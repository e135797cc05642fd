"""Where the deadlines sit against the interrupts that take the cycle's CPU while it spins.

Owns the start-up alignment (:func:`spin_gaps`, :func:`quiet_phase`) and the run-time
:class:`PhaseGuard`; :class:`gimbal_rt.cycle.clock.RealtimeClock` calls them. Pure timing
arithmetic on CLOCK_MONOTONIC readings: must not change the thread's scheduling, sleep, or know
about the cycle, the bus or the sinks.

An interrupt that lands on the cycle's CPU while it spins holds the spin up by its length, and
the cycle is late by that much when the interrupt straddles its deadline.

Alignment (buys: deadlines off the fixed-phase interrupts, above all the kernel's scheduler
tick, which at HZ 250 straddles every 4th deadline of a badly placed 1 kHz loop): ``start``
spins ``ALIGN_S`` on the cycle's CPU, histograms where the gaps start modulo the period, and
puts the deadlines at the phase whose ``ALIGN_BEFORE_S`` before it saw the fewest. A machine
without periodic interrupts there (nothing seen): the deadlines stay where they fall.

Guard (buys: deadlines off an interrupt that recurs every period at a phase drifting against
CLOCK_MONOTONIC, e.g. a hypervisor's own tick, which no start-up phase can hold against): each
wait notes where the last two gaps in its spin began, and when a recurring gap starts closer
than ``GUARD_NS`` before the deadline the clock moves its deadlines by one hop of at most
``GUARD_ZONE_NS``: earlier if the gap was seen drifting in from further back (it then falls
just after the deadline and drifts on away), else later (it then falls well before the
deadline, in the spin). A hop makes one SYNC interval that much shorter or longer, less than a
CAN frame's time at 1 Mbit/s, the jitter any SYNC already has on a busy bus. The figures that
led to both are in docs/benchmarks.md "Why the clock's mechanisms".
"""

from __future__ import annotations

import time

__all__ = ["ALIGN_BEFORE_S", "ALIGN_BIN_NS", "ALIGN_GAP_NS", "ALIGN_S", "GUARD_GAP_NS",
           "GUARD_MARGIN_NS", "GUARD_NS", "GUARD_RECUR", "GUARD_STEP_NS", "GUARD_ZONE_NS",
           "PhaseGuard", "quiet_phase", "spin_gaps"]

#: How long ``start`` spins to find where the periodic interrupts fall (s), the gap in the spin
#: taken for an interrupt (ns), the bins of the histogram (ns), and how long before a deadline
#: an interrupt may start and still straddle it (s: the longest gaps seen are ~80 us).
ALIGN_S = 0.2
ALIGN_GAP_NS = 5_000
ALIGN_BIN_NS = 10_000
ALIGN_BEFORE_S = 120e-6

#: The guard (module docstring): a gap in the spin longer than ``GUARD_GAP_NS`` is an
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


class PhaseGuard:
    """Where to move the deadlines so that an interrupt recurring every period does not
    straddle them (the module docstring, "Guard"). Pure: fed once a cycle with how long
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

