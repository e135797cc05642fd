"""The real-time harness of the benchmarks: cyclictest as the yardstick, a private namespace.

Owns installing and running ``cyclictest`` (Debian's rt-tests), turning its histogram into the
figures a loop is compared with (p50 / p99 / max wake-up latency, wake-ups later than 500 us),
and the loopback-only network namespace (``unshare -n`` as root: SCHED_FIFO and mlockall are
permitted there, unlike in ``unshare -rn``) that udp_multicast needs. Knows nothing of the
project's code.

This VM stalls for milliseconds now and then and is shared: a loop is only ever compared with
cyclictest measured in the same benchmark run, right before, at the same priority and for the
same number of cycles (docs/design.md, timing).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import pytest

__all__ = ["HIST_US", "LATE_US", "Latency", "ensure_cyclictest", "in_netns", "latency_from_bins",
           "netns_prelude", "parse_cyclictest", "run_cyclictest"]

#: Histogram range of cyclictest (-h): 1 us bins from 0 to HIST_US, beyond that an overflow count.
HIST_US = 2000
#: A wake-up later than this (us) counts as late (the half-period line of issue [R]).
LATE_US = 500


@dataclass(frozen=True)
class Latency:
    """Wake-up latency figures of one run (us; percentiles are upper bin edges, 1 us bins)."""

    source: str
    cycles: int
    p50_us: float
    p99_us: float
    max_us: float
    late: int  # wake-ups later than LATE_US

    def line(self) -> str:
        return (f"{self.source:<12} cycles {self.cycles:>6}  p50 {self.p50_us:>7.0f} us  "
                f"p99 {self.p99_us:>7.0f} us  max {self.max_us:>8.0f} us  "
                f">{LATE_US} us: {self.late}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def latency_from_bins(source: str, bins: Sequence[int], max_us: float, overflow: int = 0
                      ) -> Latency:
    """Figures from a histogram of 1 us bins (bin i holds [i, i+1) us) plus ``overflow`` values
    beyond the last bin; a percentile that falls in the overflow is the maximum."""
    n = sum(bins) + overflow
    if n == 0:
        raise ValueError(f"{source}: empty histogram")

    def pct(p: float) -> float:
        rank = max(1, -(-int(p * 1000) * n // 100000))  # ceil(p/100 * n) in integers
        acc = 0
        for i, c in enumerate(bins):
            acc += c
            if acc >= rank:
                return float(i + 1)
        return float(max_us)

    late = sum(bins[LATE_US + 1:]) + overflow  # bin LATE_US+1 starts strictly above the line
    return Latency(source, n, pct(50), pct(99), float(max_us), late)


def ensure_cyclictest() -> str:
    """The path of ``cyclictest``; installs Debian's rt-tests where it is missing and that is
    possible (root with apt-get), else fails the benchmark saying how to get it."""
    path = shutil.which("cyclictest")
    if path:
        return path
    how = "install Debian's rt-tests as root: apt-get update && apt-get install -y rt-tests"
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        pytest.fail(f"cyclictest not found and cannot be installed from here; {how}")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for argv in (["apt-get", "update"], ["apt-get", "install", "-y", "rt-tests"]):
        r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["?"]
            pytest.fail(f"cyclictest: '{' '.join(argv)}' failed ({tail[0]}); {how}")
    path = shutil.which("cyclictest")
    if not path:
        pytest.fail(f"cyclictest still not found after installing rt-tests; {how}")
    return path


def netns_prelude() -> str:
    """Shell lines that make a fresh network namespace usable: loopback up, multicast on it."""
    return ("ip link set lo up && ip link set lo multicast on && "
            "ip route add 224.0.0.0/4 dev lo")


def in_netns(argv: Sequence[str]) -> list[str]:
    """``argv`` run in a private, loopback-only network namespace (``unshare -n``: root, so
    SCHED_FIFO and mlockall stay permitted)."""
    if os.geteuid() != 0:
        pytest.fail("the real-time benchmarks need root (unshare -n, SCHED_FIFO, mlockall); "
                    "run `make bench` as root")
    return ["unshare", "-n", "sh", "-c", netns_prelude() + ' && exec "$@"', "sh", *argv]


def cyclictest_argv(cycles: int, priority: int, interval_us: int = 1000,
                    cpu: int | None = None) -> list[str]:
    argv = [ensure_cyclictest(), "-m", "-p", str(priority), "-i", str(interval_us),
            "-l", str(cycles), "-q", "-h", str(HIST_US)]
    if cpu is not None:
        argv += ["-a", str(cpu)]
    return argv


_ROW = re.compile(r"^(\d+)\s+(\d+)\s*$")


def parse_cyclictest(text: str) -> Latency:
    """Figures from ``cyclictest -q -h N`` output (one thread: the histogram rows
    ``bin count``, then ``# Max Latencies:`` and ``# Histogram Overflows:``)."""
    bins = [0] * HIST_US
    max_us: float | None = None
    overflow = 0
    for line in text.splitlines():
        m = _ROW.match(line)
        if m:
            i = int(m.group(1))
            if 0 <= i < HIST_US:
                bins[i] = int(m.group(2))
        elif line.startswith("# Max Latencies:"):
            max_us = float(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
    if max_us is None:
        raise ValueError("cyclictest output without '# Max Latencies:': "
                         + " | ".join(text.strip().splitlines()[-3:]))
    return latency_from_bins("cyclictest", bins, max_us, overflow)


def run_cyclictest(cycles: int, priority: int, interval_us: int = 1000, cpu: int | None = None,
                   netns: bool = False) -> Latency:
    """``cyclictest -m -p PRIO -i INTERVAL -l CYCLES -q -h 2000``, in a private network
    namespace if ``netns``; its figures."""
    argv = cyclictest_argv(cycles, priority, interval_us, cpu)
    if netns:
        argv = in_netns(argv)
    r = subprocess.run(argv, capture_output=True, text=True,
                       timeout=30 + 2 * cycles * interval_us * 1e-6)
    if r.returncode != 0:
        pytest.fail(f"cyclictest failed (exit {r.returncode}): {r.stderr.strip()[-300:]}")
    return parse_cyclictest(r.stdout)
