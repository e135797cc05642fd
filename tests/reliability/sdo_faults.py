"""Drive faults injected the way a technician would: SDO writes to the drives' injection objects.

Owns tiny expedited SDO downloads (CiA 301 7.2.4.3.3) to the manufacturer objects of
protocol/gimbal_drive.eds, sent on the same bus as the master by a second SDO client:
- 0x2000 sub 1 (UNSIGNED16): an EMCY code faults the drive now (0x4310 over-temperature,
  0x8611 following error, 0x8400 over-speed); the fault reset clears it;
- 0x2001 / 0x2002 sub 1..3 (REAL32): gain, offset, drift of the position / velocity sensor
  (thesis Eq 5.1); 1, 0, 0 is healthy.
Use it only while the master is not itself talking SDO to that node (after start-up): both
clients would read each other's 0x580 + node answers. Must not import gimbal_rt.
"""

from __future__ import annotations

import struct
import time

import can

__all__ = ["SdoAbort", "sdo_download", "inject_drive_fault", "set_sensor_fault", "clear_sensor"]

SDO_RX, SDO_TX = 0x600, 0x580
SENSOR_OBJECT = {"position": 0x2001, "velocity": 0x2002}


class SdoAbort(RuntimeError):
    """The drive refused the write (abort code in the message), or did not answer."""


def sdo_download(bus: can.BusABC, node: int, index: int, sub: int, data: bytes,
                 timeout: float = 0.5) -> None:
    """Expedited download of 1..4 bytes; returns once the drive confirmed, else SdoAbort."""
    if not 1 <= len(data) <= 4:
        raise ValueError(f"expedited SDO carries 1..4 bytes, got {len(data)}")
    if not 1 <= node <= 127:
        raise ValueError(f"node id must be 1..127, got {node}")
    n = 4 - len(data)
    cmd = (1 << 5) | (n << 2) | 0x02 | 0x01  # initiate download, expedited, size indicated
    frame = bytes([cmd]) + struct.pack("<HB", index, sub) + data + bytes(n)
    bus.send(can.Message(arbitration_id=SDO_RX + node, data=frame, is_extended_id=False))
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is None or msg.arbitration_id != SDO_TX + node or len(msg.data) < 8:
            continue
        if struct.unpack_from("<HB", msg.data, 1) != (index, sub):
            continue
        if msg.data[0] == 0x60:
            return
        if msg.data[0] == 0x80:
            code = struct.unpack_from("<I", msg.data, 4)[0]
            raise SdoAbort(f"node {node}: SDO write 0x{index:04X}:{sub} aborted 0x{code:08X}")
    raise SdoAbort(f"node {node}: no answer to SDO write 0x{index:04X}:{sub} in {timeout} s")


def inject_drive_fault(bus: can.BusABC, node: int, emcy_code: int) -> None:
    """Fault drive ``node`` now with ``emcy_code`` (0x2000:1)."""
    sdo_download(bus, node, 0x2000, 1, struct.pack("<H", emcy_code))


def set_sensor_fault(bus: can.BusABC, node: int, sensor: str, gain: float = 1.0,
                     offset: float = 0.0, drift: float = 0.0) -> None:
    """Partial sensor fault y = gain x + offset + drift t on ``node`` (0x2001 / 0x2002)."""
    if sensor not in SENSOR_OBJECT:
        raise ValueError(f"sensor must be one of {sorted(SENSOR_OBJECT)}, got {sensor!r}")
    index = SENSOR_OBJECT[sensor]
    for sub, value in ((1, gain), (2, offset), (3, drift)):
        sdo_download(bus, node, index, sub, struct.pack("<f", value))


def clear_sensor(bus: can.BusABC, node: int, sensor: str) -> None:
    set_sensor_fault(bus, node, sensor, 1.0, 0.0, 0.0)
