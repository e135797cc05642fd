"""The cycle's timing figures in constant memory.

Owns :class:`TimingStats` (fixed-size histograms of wake-up lateness, compute time and bus
wait; deadline misses, overruns, stalls, phase hops) and its histogram ``_Hist``. Buys:
percentiles of a run of any length at 1 us resolution, recorded on the cycle's thread without
allocation and read from any thread without a copy. Must not read a clock or know about the
cycle's work: the cycle hands it the figures.
"""

from __future__ import annotations

from typing import Any

__all__ = ["HIST_BINS_US", "TimingStats"]

#: Histogram bins: 1 us wide from 0 to HIST_BINS_US us; longer values go to an overflow bin
#: (their maximum is kept exactly).
HIST_BINS_US = 20000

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
    """Per-cycle timing of a run in constant memory.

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
        #: Cycles a stall skipped since the last cycle on time (late ones do not end the run):
        #: the loop's stop rule, cycles in which no torque was computed at all.
        self.skipped_in_a_row = 0
        #: Phase hops of the clock's guard (gimbal_rt.cycle.phase.PhaseGuard).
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
            self.skipped_in_a_row = 0

    def record_stall(self, skipped: int) -> None:
        """A stall of the loop: ``skipped`` cycles that never ran count as misses in a row."""
        self.misses += skipped
        self.stalls += 1
        self.skipped += skipped
        self.in_a_row += skipped
        self.skipped_in_a_row += skipped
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

