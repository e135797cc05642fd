"""Unit scaling between the bus's integer units and SI, from the dictionary's own objects.

Owns the conversions both ends must do identically (the emulator turns a per-mille target
torque into N m with exactly the expression the master inverts):
- position: increments of the axis encoder, 0x608F (increments per motor revolutions) and
  0x6091 (motor : shaft revolutions) give increments per axis turn;
- velocity: 0x6090 (increments per second per motor revolution per second) and 0x6091;
- torque: per mille of 0x6076 (rated torque, mN m).
Must not read a bus: a master reads the five objects by SDO and builds :class:`Scaling` with
:meth:`Scaling.from_objects`; the emulator builds it from its own dictionary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.eds import Dictionary

__all__ = ["Scaling", "INT16_MAX", "INT32_MAX"]

INT16_MAX = 32767
INT32_MAX = 2147483647


def _clamp(x: float, hi: int) -> int:
    """Nearest integer of ``x`` clamped to [-hi - 1, hi]; non-finite -> 0 or the bound."""
    if x != x:
        return 0
    if x >= hi:
        return hi
    if x <= -hi - 1:
        return -hi - 1
    return round(x)


@dataclass(frozen=True)
class Scaling:
    """Scaling of one drive. Integers as the objects hold them; derived factors as floats."""

    rated_torque_mnm: int  # 0x6076
    position_increments: int  # 0x608F:1
    position_motor_revs: int  # 0x608F:2
    velocity_increments: int  # 0x6090:1 (per second)
    velocity_motor_revs: int  # 0x6090:2 (per second)
    gear_motor_revs: int  # 0x6091:1
    gear_shaft_revs: int  # 0x6091:2

    def __post_init__(self) -> None:
        for name in ("rated_torque_mnm", "position_increments", "position_motor_revs",
                     "velocity_increments", "velocity_motor_revs", "gear_motor_revs",
                     "gear_shaft_revs"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise ValueError(f"scaling {name} must be a positive integer, got {v!r}")

    @classmethod
    def from_objects(cls, rated_torque: int, pos_res: tuple[int, int], vel_res: tuple[int, int],
                     gear: tuple[int, int]) -> Scaling:
        """From the values of 0x6076, 0x608F:1/2, 0x6090:1/2, 0x6091:1/2."""
        return cls(rated_torque, pos_res[0], pos_res[1], vel_res[0], vel_res[1], gear[0], gear[1])

    @classmethod
    def from_dictionary(cls, d: Dictionary) -> Scaling:
        """From the EDS defaults (what an unconfigured drive holds)."""
        def v(i: int, s: int) -> int:
            x = d.default(i, s)
            if not isinstance(x, int):
                raise ValueError(f"0x{i:04X}:{s:02X} must be an integer")
            return x
        return cls.from_objects(v(0x6076, 0), (v(0x608F, 1), v(0x608F, 2)),
                                (v(0x6090, 1), v(0x6090, 2)), (v(0x6091, 1), v(0x6091, 2)))

    @property
    def counts_per_turn(self) -> float:
        """Position increments per axis (shaft) revolution."""
        return (self.position_increments * self.gear_motor_revs
                / (self.position_motor_revs * self.gear_shaft_revs))

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / self.counts_per_turn

    @property
    def velocity_units_per_turn_s(self) -> float:
        """Velocity units per axis revolution per second."""
        return (self.velocity_increments * self.gear_motor_revs
                / (self.velocity_motor_revs * self.gear_shaft_revs))

    @property
    def rad_s_per_unit(self) -> float:
        return 2.0 * math.pi / self.velocity_units_per_turn_s

    @property
    def nm_per_permille(self) -> float:
        return self.rated_torque_mnm * 1e-6

    # Conversions. *_to_si take the integer bus value; *_from_si round to nearest and clamp.
    def position_to_si(self, counts: int) -> float:
        return counts * self.rad_per_count

    def position_from_si(self, rad: float) -> int:
        return _clamp(rad / self.rad_per_count, INT32_MAX)

    def velocity_to_si(self, units: int) -> float:
        return units * self.rad_s_per_unit

    def velocity_from_si(self, rad_s: float) -> int:
        return _clamp(rad_s / self.rad_s_per_unit, INT32_MAX)

    def torque_to_si(self, permille: int) -> float:
        """N m of a per-mille torque: permille * rated (mN m) / 10^6, one rounding."""
        return permille * self.rated_torque_mnm / 1e6

    def torque_from_si(self, nm: float) -> int:
        return _clamp(nm * 1e6 / self.rated_torque_mnm, INT16_MAX)
