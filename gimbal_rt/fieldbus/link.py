"""The master's link to the bus: frames out and in, the frame tap, and the waits of start-up.

Owns the bus object, the frame tap (the MCAP /can/frames channel), the ids this master sends
(their echoes are not tapped), the send failures (counted; the first is a cause), the pump
(lockstep) and the waits built on it: :meth:`Link.wait` for one frame, :meth:`Link.listen`
and :meth:`Link.drain`, every other frame handed to ``handle`` (the coordinator's bookkeeping)
on the way. Must not interpret a frame: that is the services' (sdo, nmt, pdo, heartbeat).

Lockstep: with ``pump`` (e.g. an embedded emulator's ``poll``) every wait becomes "let the
other side run, then look": deterministic, no sleeps, in one thread. Without ``pump`` it waits
on the bus in real time, up to its timeouts.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from gimbal_rt.fieldbus.latch import CauseLatch
from gimbal_rt.fieldbus.sdo import MasterError
from gimbal_rt.hardware import Cause, CauseKind

__all__ = ["FrameTap", "Link", "bus_echoes"]

#: Called for every frame sent and received: (CLOCK_MONOTONIC s, arbitration id, data, is_rx).
FrameTap = Callable[[float, int, bytes, bool], None]


def bus_echoes(bus: can.BusABC) -> bool:
    """The bus hands a sender its own frames back: python-can's udp_multicast always (IP
    multicast loop), the others with receive_own_messages (virtual keeps it as an attribute)."""
    return type(bus).__name__ == "UdpMulticastBus" or getattr(
        bus, "receive_own_messages", False) is True


def _ignore(msg: can.Message) -> None:
    pass


class Link:
    def __init__(self, bus: can.BusABC, own_ids: frozenset[int], latch: CauseLatch,
                 pump: Callable[[], object] | None, timeout: float) -> None:
        self.bus = bus
        # The ids this master sends (NMT, SYNC, SDO requests, RPDOs): a frame with one of them
        # coming back is the bus's echo of our own (udp_multicast delivers every frame to its
        # sender too; SocketCAN does not), not the drives' traffic, and is not tapped (the log
        # has it once, as sent).
        self.own_ids = own_ids
        self.latch = latch
        self.pump = pump
        self.timeout = timeout  # s, the default of a real-time wait
        #: Called for every frame sent and received (the MCAP /can/frames channel); O(1).
        self.frame_tap: FrameTap | None = None
        #: Bookkeeping of every frame a wait passes over (the coordinator's).
        self.handle: Callable[[can.Message], None] = _ignore
        self.tx_errors = 0

    def tx(self, msg: can.Message) -> None:
        tap = self.frame_tap
        if tap is not None:
            tap(time.monotonic(), msg.arbitration_id, bytes(msg.data), False)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            if self.latch.cause is None:
                self.latch.cause = Cause(
                    CauseKind.BUS_SEND,
                    f"bus: send of 0x{msg.arbitration_id:03X} failed: {exc}")

    def send(self, cob: int, data: bytes | bytearray) -> None:
        self.tx(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def recv(self, timeout: float) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            tap = self.frame_tap
            if tap is not None and msg.arbitration_id not in self.own_ids:
                tap(time.monotonic(), msg.arbitration_id, bytes(msg.data), True)
        return msg

    def wait(self, pred: Callable[[can.Message], bool], what: str,
             timeout: float | None = None) -> can.Message:
        """The first frame matching ``pred`` (others are booked on the way); MasterError if none."""
        if self.pump is not None:
            self.pump()
            while (msg := self.recv(0.0)) is not None:
                if pred(msg):
                    return msg
                self.handle(msg)
            raise MasterError(f"{what}: no answer (lockstep: the drive did not answer)")
        limit = self.timeout if timeout is None else timeout
        end = time.monotonic() + limit
        while (left := end - time.monotonic()) > 0:
            msg = self.recv(left)
            if msg is None:
                break
            if pred(msg):
                return msg
            self.handle(msg)
        raise MasterError(f"{what}: no answer within {limit:g} s")

    def listen(self, seconds: float) -> None:
        """Book every frame for ``seconds`` (lockstep: what is there now)."""
        if self.pump is not None:
            self.pump()
            while (msg := self.recv(0.0)) is not None:
                self.handle(msg)
            return
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msg = self.recv(left)
            if msg is not None:
                self.handle(msg)

    def drain(self) -> None:
        if self.pump is not None:
            self.pump()
        while (msg := self.recv(0.0)) is not None:
            self.handle(msg)
