"""The service's stdout echo of ``timing`` events: at most a line a second, with the counts
since the last line, rounded; other events echoed as before (one line each, bridged not at
all). Fed 1,000 timing events over 0.5 s, with a fake clock and through the service's own echo
on the real one."""

from __future__ import annotations

import re
import time

from gimbal_rt.service.config import load_config
from gimbal_rt.service.service import Service, TimingEcho

N = 1000
STALL_EVERY = 100  # every 100th event a stall of 3 cycles
LATE_US = 7222.615000000001  # the lateness of the lines


def _event(i: int) -> dict[str, object]:
    msg: dict[str, object] = {"k": 1000 + i, "t": 1.0 + i * 5e-4, "kind": "timing",
                              "overruns": 1, "lateness_us": 100.0 + i}
    if i % STALL_EVERY == 0:
        msg.update(stall_ms=3.0, skipped=3)
    if i == 500:
        msg["lateness_us"] = LATE_US
    return msg


def _counts(lines: list[str]) -> tuple[int, int, int]:
    """(overrun events, stalls, cycles skipped) the lines say, summed."""
    over = stalls = skipped = 0
    for line in lines:
        m = re.search(r"(\d+) overruns?\b", line)
        over += int(m.group(1)) if m else 0
        m = re.search(r"(\d+) stalls? \((\d+) cycles skipped\)", line)
        if m:
            stalls += int(m.group(1))
            skipped += int(m.group(2))
    return over, stalls, skipped


def test_thousand_timing_events_in_half_a_second_make_two_lines() -> None:
    now = [0.0]
    lines: list[str] = []
    echo = TimingEcho(lines.append, clock=lambda: now[0])
    for i in range(N):
        now[0] = i * 5e-4  # 1000 events over 0.5 s
        echo.offer(_event(i))
        if i % 400 == 0:  # the main thread's flush every 0.2 s
            echo.flush()
    assert len(lines) == 1  # the first, at once; the rest held (the second is not over)
    assert lines[0] == "t=1.000s timing: 1 stall (3 cycles skipped), lateness 100 us"
    now[0] = 0.8
    echo.flush()
    assert len(lines) == 1
    now[0] = 1.0
    echo.flush()
    assert len(lines) == 2
    expect_stalls = N // STALL_EVERY
    assert _counts(lines) == (N - expect_stalls, expect_stalls, 3 * expect_stalls)
    t_last = 1.0 + (N - 1) * 5e-4
    assert lines[1] == (f"t={t_last:.3f}s timing: {N - expect_stalls} overruns, "
                        f"{expect_stalls - 1} stalls ({3 * (expect_stalls - 1)} cycles skipped) "
                        "in the last 1.0 s, lateness up to 7.2 ms")
    echo.flush()
    echo.close()
    assert len(lines) == 2  # nothing held any more


def test_close_prints_what_is_held() -> None:
    now = [10.0]
    lines: list[str] = []
    echo = TimingEcho(lines.append, clock=lambda: now[0])
    echo.offer(_event(1))
    now[0] = 10.3
    echo.offer(_event(2))
    echo.offer(_event(3))
    assert len(lines) == 1
    echo.close()
    assert lines[1].endswith("timing: 2 overruns in the last 0.3 s, lateness up to 103 us")


def test_service_echo_rate_limits_timing_only() -> None:
    lines: list[str] = []
    svc = Service(load_config(None), out=lines.append, err=lines.append)
    t0 = time.monotonic()
    for i in range(N):
        svc._echo(_event(i))
        if i % 2 == 1:
            time.sleep(1e-3)  # 1000 events over about 0.5 s
    elapsed = time.monotonic() - t0
    timing = [x for x in lines if " timing: " in x]
    # at most one line a second (plus the first, at once), however slow the machine was
    assert 1 <= len(timing) <= 1 + int(elapsed)
    svc._echo({"k": 5, "t": 0.005, "kind": "bridged", "axis": 1, "phase": "start"})
    svc._echo({"k": 6, "t": 0.006, "kind": "quick_stop", "cause": "node 1: heartbeat lost"})
    assert lines[-1] == "t=0.006s quick_stop cause='node 1: heartbeat lost'"
    assert not any("bridged" in x for x in lines)
    svc._timing_echo.close()  # what the service's shut-down prints
    timing = [x for x in lines if " timing: " in x]
    assert _counts(timing) == (N - N // STALL_EVERY, N // STALL_EVERY, 3 * (N // STALL_EVERY))
    assert len(lines) == len(timing) + 1
