"""Bus-load arithmetic for classic CAN: bits per frame, nominal and with worst-case stuffing.

Owns the frame-length formula and the load of a PDO set at a SYNC rate, which the master
prints at start-up. A classic data frame with an 11-bit id and n data bytes has 34 + 8n bits
from SOF to the end of the CRC that bit stuffing applies to, then 13 fixed-form bits (CRC
delimiter, ACK slot and delimiter, 7 EOF bits) and 3 bits of interframe space: 47 + 8n bits
without stuffing. Stuffing inserts one bit after five equal bits; the worst case over all
payloads is floor((34 + 8n - 1) / 4) extra bits (29-bit id: 54 instead of 34), the bound of
Davis, Burns, Bril, Lukkien, "CAN schedulability analysis: refuted, revisited and revised"
(Real-Time Systems 35, 2007), Eq. 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from protocol.pdo import PdoLayout

__all__ = ["frame_bits", "FrameRate", "BusLoad", "bus_load", "pdo_frame_rates", "format_load"]


def frame_bits(dlc: int, extended: bool = False, worst_case: bool = False) -> int:
    """Bits on the wire of one data frame with ``dlc`` bytes, interframe space included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"a classic CAN frame has 0..8 data bytes, got {dlc}")
    stuffed = (54 if extended else 34) + 8 * dlc
    bits = stuffed + 13
    if worst_case:
        bits += (stuffed - 1) // 4
    return bits


@dataclass(frozen=True)
class FrameRate:
    """A stream of identical frames, ``per_second`` of them.

    ``cyclic``: sent on SYNC (the part of the load that is there every cycle); event-driven
    streams are counted at their highest rate (once per inhibit time).
    """

    name: str
    dlc: int
    per_second: float
    cyclic: bool = True
    extended: bool = False

    def bits_s(self, worst_case: bool) -> float:
        return self.per_second * frame_bits(self.dlc, self.extended, worst_case)


@dataclass(frozen=True)
class BusLoad:
    bitrate: int
    rows: tuple[FrameRate, ...]

    def _fraction(self, worst_case: bool, cyclic_only: bool) -> float:
        bits = sum(r.bits_s(worst_case) for r in self.rows if r.cyclic or not cyclic_only)
        return bits / self.bitrate

    @property
    def nominal(self) -> float:
        """Fraction of the bitrate, all streams, no stuffing."""
        return self._fraction(False, False)

    @property
    def worst(self) -> float:
        """Fraction of the bitrate, all streams, worst-case stuffing."""
        return self._fraction(True, False)

    @property
    def cyclic_nominal(self) -> float:
        """The SYNC-driven streams only (SYNC, synchronous PDOs), no stuffing."""
        return self._fraction(False, True)

    @property
    def cyclic_worst(self) -> float:
        return self._fraction(True, True)


def bus_load(frames: Iterable[FrameRate], bitrate: int) -> BusLoad:
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    return BusLoad(bitrate, tuple(frames))


def pdo_frame_rates(layouts: Sequence[PdoLayout], nodes: int, cycle_s: float,
                    heartbeat_ms: int = 0, sync_dlc: int = 1) -> list[FrameRate]:
    """Frame streams of one SYNC producer and ``nodes`` drives using ``layouts`` each.
    ``sync_dlc``: 1 for a SYNC with its CiA-301 counter (0x1019 > 0, as the master sends
    it), 0 without.

    Synchronous PDOs go every n-th SYNC (acyclic type 0 counted as every SYNC). Event-driven
    TPDOs (evaluated at SYNC by this drive) are counted at their highest rate, once per inhibit
    time (once per SYNC without one): in CST the torque actual changes nearly every cycle.
    Event-driven RPDOs are counted as one per SYNC.
    """
    if cycle_s <= 0:
        raise ValueError(f"cycle must be > 0, got {cycle_s}")
    f_sync = 1.0 / cycle_s
    rows = [FrameRate("SYNC", sync_dlc, f_sync)]
    for lay in layouts:
        if not lay.valid:
            continue
        if lay.synchronous:
            rate = f_sync / (lay.every_sync or 1)
            rows.append(FrameRate(f"{lay.name} x{nodes}", lay.dlc, nodes * rate))
        elif lay.receive:
            rows.append(FrameRate(f"{lay.name} x{nodes}", lay.dlc, nodes * f_sync))
        else:
            most = min(1e4 / lay.inhibit_time if lay.inhibit_time else f_sync, f_sync)
            rows.append(FrameRate(f"{lay.name} x{nodes} (event)", lay.dlc, nodes * most,
                                  cyclic=False))
    if heartbeat_ms:
        rows.append(FrameRate(f"heartbeat x{nodes}", 1, nodes * 1000.0 / heartbeat_ms,
                              cyclic=False))
    return rows


def format_load(load: BusLoad, title: str = "bus load") -> str:
    """A small table: one line per stream, then the totals."""
    br = load.bitrate
    lines = [f"{title} at {br / 1000:.0f} kbit/s (bits per frame: nominal/worst-case stuffing):"]
    for r in load.rows:
        lines.append(
            f"  {r.name:<22} {r.dlc} B {frame_bits(r.dlc, r.extended):4d}/"
            f"{frame_bits(r.dlc, r.extended, True):3d} bit {r.per_second:8.0f}/s "
            f"{100 * r.bits_s(False) / br:5.1f} % {100 * r.bits_s(True) / br:5.1f} %")
    lines.append(f"  SYNC-driven (every cycle): {100 * load.cyclic_nominal:5.1f} % nominal, "
                 f"{100 * load.cyclic_worst:5.1f} % worst case")
    lines.append(f"  total with event-driven:   {100 * load.nominal:5.1f} % nominal, "
                 f"{100 * load.worst:5.1f} % worst case")
    return "\n".join(lines)
