"""python-can virtual buses opened by a test module's rigs, shut down after each test (the
``close_virtual_buses`` fixture of tests/conftest.py)."""

from __future__ import annotations

import can

OPEN: list[can.BusABC] = []


def virtual_bus(channel: str) -> can.BusABC:
    OPEN.append(can.Bus(interface="virtual", channel=channel))
    return OPEN[-1]


def close_buses() -> None:
    while OPEN:
        OPEN.pop().shutdown()
