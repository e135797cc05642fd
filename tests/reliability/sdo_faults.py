"""Drive faults injected the way a technician would: SDO writes to the drives' injection objects.

Owns tiny expedited SDO downloads (CiA 301 7.2.4.3.3) to the manufacturer objects of
protocol/gimbal_drive.eds, sent on the same bus as the master by a second SDO client:
- 0x2000 sub 1 (UNSIGNED16): an EMCY code faults the drive now (0x4310 over-temperature,
  0x8611 following error, 0x8400 over-speed); the fault reset clears it;
- 0x2001 / 0x2002 sub 1..3 (REAL32): gain, offset, drift of the position / velocity sensor
  (thesis Eq 5.1); 1, 0, 0 is healthy;
and SDO uploads (CiA 301 7.2.4.3.5-7, expedited or segmented) to read one back, e.g. 0x2041
(REAL64), the simulated true position the faulty sensor no longer shows.
Use it only while the master is not itself talking SDO to that node (after start-up): both
clients would read each other's 0x580 + node answers. Must not import gimbal_rt.
"""

from __future__ import annotations

import struct
import time

import can

__all__ = ["SdoAbort", "sdo_download", "sdo_upload", "inject_drive_fault", "set_sensor_fault",
           "clear_sensor", "true_position"]

SDO_RX, SDO_TX = 0x600, 0x580
SENSOR_OBJECT = {"position": 0x2001, "velocity": 0x2002}


class SdoAbort(RuntimeError):
    """The drive refused the write (abort code in the message), or did not answer."""


def _answer(bus: can.BusABC, node: int, end: float, what: str, timeout: float,
            match: tuple[int, int] | None = None) -> bytes:
    """The next SDO answer of ``node`` (8 bytes) before ``end``: one about object ``match``
    (index, sub) when given (segments name none); an abort raises SdoAbort naming ``what``."""
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is None or msg.arbitration_id != SDO_TX + node or len(msg.data) < 8:
            continue
        d = bytes(msg.data)
        if match is not None and struct.unpack_from("<HB", d, 1) != match:
            continue
        if d[0] == 0x80:
            code = struct.unpack_from("<I", d, 4)[0]
            raise SdoAbort(f"node {node}: SDO {what} aborted 0x{code:08X}")
        return d
    raise SdoAbort(f"node {node}: no answer to SDO {what} in {timeout} s")


def _request(bus: can.BusABC, node: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=SDO_RX + node, data=data, is_extended_id=False))


def sdo_download(bus: can.BusABC, node: int, index: int, sub: int, data: bytes,
                 timeout: float = 0.5) -> None:
    """Expedited download of 1..4 bytes; returns once the drive confirmed, else SdoAbort."""
    if not 1 <= len(data) <= 4:
        raise ValueError(f"expedited SDO carries 1..4 bytes, got {len(data)}")
    if not 1 <= node <= 127:
        raise ValueError(f"node id must be 1..127, got {node}")
    n = 4 - len(data)
    cmd = (1 << 5) | (n << 2) | 0x02 | 0x01  # initiate download, expedited, size indicated
    _request(bus, node, bytes([cmd]) + struct.pack("<HB", index, sub) + data + bytes(n))
    end = time.monotonic() + timeout
    what = f"write 0x{index:04X}:{sub}"
    while _answer(bus, node, end, what, timeout, (index, sub))[0] != 0x60:
        pass  # another answer about this object: not the confirmation


def sdo_upload(bus: can.BusABC, node: int, index: int, sub: int, timeout: float = 0.5) -> bytes:
    """Upload ``index:sub``: its bytes (expedited, or segment by segment), else SdoAbort."""
    if not 1 <= node <= 127:
        raise ValueError(f"node id must be 1..127, got {node}")
    what = f"read 0x{index:04X}:{sub}"
    end = time.monotonic() + timeout
    _request(bus, node, bytes([0x40]) + struct.pack("<HB", index, sub) + bytes(4))
    while (d := _answer(bus, node, end, what, timeout, (index, sub)))[0] & 0xE0 != 0x40:
        pass  # not the initiate answer
    cmd = d[0]
    if cmd & 0x02:  # expedited; the size in bits 2-3 when bit 0 is set
        return d[4:8 - ((cmd >> 2) & 0x3)] if cmd & 0x01 else d[4:8]
    size = struct.unpack_from("<I", d, 4)[0] if cmd & 0x01 else None
    out = bytearray()
    toggle = 0
    while True:
        _request(bus, node, bytes([0x60 | toggle]) + bytes(7))
        d = _answer(bus, node, end, what, timeout)
        if d[0] & 0xE0 != 0x00 or d[0] & 0x10 != toggle:
            raise SdoAbort(f"node {node}: SDO {what}: unexpected segment 0x{d[0]:02X}")
        out += d[1:8 - ((d[0] >> 1) & 0x7)]
        if d[0] & 0x01:  # the last segment
            break
        toggle ^= 0x10
    if size is not None and len(out) != size:
        raise SdoAbort(f"node {node}: SDO {what}: {len(out)} bytes, announced {size}")
    return bytes(out)


def true_position(bus: can.BusABC, node: int) -> float:
    """The emulated axis' true position (rad, 0x2041 REAL64), whatever its sensor says."""
    return float(struct.unpack("<d", sdo_upload(bus, node, 0x2041, 0))[0])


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
