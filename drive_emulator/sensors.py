"""Sensor model of the three axes: what a drive latches at SYNC k, with partial faults.

Owns the measurement chain shared by the drive emulator and the busless simulation
(``gimbal-rt sim --bus none``): per axis an absolute encoder on the output (position, quantised
to ``position_counts_per_rev``), the motor's incremental encoder (2000 lines x 4 quadrature x
gear 50 = 400 000 counts per output turn) whose count difference over one cycle is the velocity,
seeded Gaussian noise, and partial sensor faults ``y = gain * x + offset + drift * (t - start)``
(thesis Eq 5.1) that can be changed while running. Pure: no bus, no clock, no I/O; every value
is a function of the true state, the cycle count k and the seed. Must not know about CANopen
objects or the controller.

Where a fault acts: on the physical quantity before it is quantised (a position fault changes the
counts the drive reports, so emulated drive and busless loop see the same numbers); on the
velocity after the count difference (the drive's velocity estimate is what goes wrong).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

__all__ = ["SensorConfig", "SensorFault", "GimbalSensors", "SENSOR_KINDS"]

SENSOR_KINDS = ("position", "velocity")
TWO_PI = 2.0 * math.pi
_NOISE_BLOCK = 4096  # cycles of noise drawn at once; block b is seeded by (seed, b)


@dataclass(frozen=True)
class SensorConfig:
    """Resolution and noise of the sensors (same for the three axes)."""

    position_counts_per_rev: int = 2**18  # absolute output encoder, counts per output turn
    motor_lines_per_rev: int = 2000  # FHA-11C "D200": 2000 lines per motor turn
    quadrature: int = 4
    gear_ratio: int = 50
    position_noise_std: float = 1e-5  # rad, added to the angle before quantisation
    velocity_noise_std: float = 1e-3  # rad/s, added to the count-difference velocity
    dt: float = 1e-3  # s, one cycle

    def __post_init__(self) -> None:
        for name in ("position_counts_per_rev", "motor_lines_per_rev", "quadrature", "gear_ratio"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"sensors.{name}: expected a positive integer, got {v!r}")
        for name in ("position_noise_std", "velocity_noise_std"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"sensors.{name}: expected a finite number >= 0, got {v!r}")
        if not (isinstance(self.dt, int | float) and math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"sensors.dt: expected a finite number > 0, got {self.dt!r}")

    @property
    def motor_counts_per_rev(self) -> int:
        """Incremental counts per OUTPUT turn (lines x quadrature x gear)."""
        return self.motor_lines_per_rev * self.quadrature * self.gear_ratio

    @property
    def position_resolution(self) -> float:
        """rad per absolute-encoder count."""
        return TWO_PI / self.position_counts_per_rev

    @property
    def velocity_resolution(self) -> float:
        """rad/s per motor count per cycle."""
        return TWO_PI / self.motor_counts_per_rev / self.dt


@dataclass(frozen=True)
class SensorFault:
    """A partial fault on one sensor, active for start <= t < end (thesis Eq 5.1)."""

    axis: int  # 1..3
    sensor: str  # "position" | "velocity"
    start: float  # s
    end: float  # s (math.inf: never ends)
    gain: float = 1.0
    offset: float = 0.0  # rad or rad/s
    drift: float = 0.0  # offset added per second while active

    def __post_init__(self) -> None:
        if self.axis not in (1, 2, 3):
            raise ValueError(f"fault.axis: expected 1, 2 or 3, got {self.axis!r}")
        if self.sensor not in SENSOR_KINDS:
            raise ValueError(f"fault.sensor: expected 'position' or 'velocity', "
                             f"got {self.sensor!r}")
        for name in ("start", "gain", "offset", "drift"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"fault.{name}: must be finite, got {getattr(self, name)}")
        if self.start < 0.0:
            raise ValueError(f"fault.start: must be >= 0 s, got {self.start}")
        if not self.end > self.start:
            raise ValueError(f"fault.end: must be after start ({self.start} s), got {self.end}")
        if not 0.05 <= self.gain <= 20.0:
            raise ValueError(f"fault.gain: a partial fault keeps the signal, expected a gain in "
                             f"[0.05, 20], got {self.gain}")

    @property
    def index(self) -> int:
        """Sensor index 0..5: position of axes 1-3, then velocity of axes 1-3."""
        return (self.axis - 1) + (0 if self.sensor == "position" else 3)


class GimbalSensors:
    """The six sensors of the gimbal, sampled once per cycle with :meth:`sample`.

    After ``sample(q, qd, k)``: ``q_meas``, ``qd_meas`` (faulty, what the drive reports, SI),
    ``q_clean``, ``qd_clean`` (the same readings without faults), ``position_counts`` and
    ``motor_counts`` (integers), all lists of three Python floats / ints, overwritten in place.
    """

    def __init__(self, config: SensorConfig | None = None, seed: int = 0,
                 faults: Iterable[SensorFault] = (),
                 q0: Sequence[float] = (0.0, 0.0, 0.0),
                 qd0: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.config = config if config is not None else SensorConfig()
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
        self.seed = seed
        c = self.config
        self._pcpr = c.position_counts_per_rev / TWO_PI  # counts per rad, absolute encoder
        self._pres = c.position_resolution
        self._mcpr = c.motor_counts_per_rev / TWO_PI  # motor counts per output rad
        self._vres = c.velocity_resolution
        self._pn = float(c.position_noise_std)
        self._vn = float(c.velocity_noise_std)
        self._dt = float(c.dt)
        self.q_meas = [0.0, 0.0, 0.0]
        self.qd_meas = [0.0, 0.0, 0.0]
        self.q_clean = [0.0, 0.0, 0.0]
        self.qd_clean = [0.0, 0.0, 0.0]
        self.position_counts = [0, 0, 0]
        self.motor_counts = [0, 0, 0]
        self._xs = [0.0, 0.0, 0.0]
        self._block = -1
        self._noise: list[list[float]] = []
        self._faults: list[tuple[int, int, int, float, float, float]] = []
        self._fault_specs: tuple[SensorFault, ...] = ()
        self.set_faults(faults)
        self.reset(q0, qd0)

    def reset(self, q0: Sequence[float], qd0: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Start the motor counters as if the axes had moved at qd0 during the cycle before 0."""
        for i in range(3):
            self.motor_counts[i] = math.floor((float(q0[i]) - float(qd0[i]) * self._dt)
                                              * self._mcpr)

    def set_dt(self, dt: float) -> None:
        """A new sampling period (the velocity is a count difference per period)."""
        self.config = replace(self.config, dt=float(dt))
        self._dt = float(dt)
        self._vres = self.config.velocity_resolution
        self.set_faults(self._fault_specs)

    # ------------------------------------------------------------------ faults
    @property
    def faults(self) -> tuple[SensorFault, ...]:
        return self._fault_specs

    def set_faults(self, faults: Iterable[SensorFault]) -> None:
        """Replace the fault list (takes effect at the next sample; start/end in cycles)."""
        specs = tuple(faults)
        for f in specs:
            if not isinstance(f, SensorFault):
                raise TypeError(f"expected SensorFault, got {type(f).__name__}")
        dt = self._dt
        self._faults = [(f.index, round(f.start / dt),
                         round(f.end / dt) if math.isfinite(f.end) else 2**62,
                         f.gain, f.offset, f.drift) for f in specs]
        self._fault_specs = specs

    def add_fault(self, fault: SensorFault) -> None:
        self.set_faults((*self._fault_specs, fault))

    def clear_faults(self) -> None:
        self.set_faults(())

    def active(self, k: int) -> list[tuple[float, float]]:
        """(gain, offset) in effect on each of the 6 sensors at cycle k (composed in list order;
        ``offset`` includes the drift)."""
        out = [(1.0, 0.0)] * 6
        for idx, k0, k1, g, off, drift in self._faults:
            if k0 <= k < k1:
                g0, o0 = out[idx]
                out[idx] = (g * g0, g * o0 + off + drift * (k - k0) * self._dt)
        return out

    # ------------------------------------------------------------------ sampling
    def _noise_row(self, k: int) -> list[float]:
        b = k // _NOISE_BLOCK
        if b != self._block:
            # Seeded per block, so the noise of cycle k depends on (seed, k) only, not on how
            # many times sample() was called before.
            rng = np.random.default_rng([self.seed, b])
            self._noise = rng.standard_normal((_NOISE_BLOCK, 6)).tolist()
            self._block = b
        return self._noise[k - b * _NOISE_BLOCK]

    def sample(self, q: Sequence[float], qd: Sequence[float], k: int) -> None:
        """Latch the sensors at SYNC k from the true state (q, qd) at that instant.

        ``qd`` is not used by the encoders (velocity comes from the count difference since the
        previous sample, so call this once per cycle, in order); it is accepted so a caller can
        pass the plant state as it is.
        """
        del qd
        n = self._noise_row(k)
        pn, vn = self._pn, self._vn
        pc, pres, mc, vres = self._pcpr, self._pres, self._mcpr, self._vres
        qm, qdm, qc, qdc = self.q_meas, self.qd_meas, self.q_clean, self.qd_clean
        pcount, mcount = self.position_counts, self.motor_counts
        xs = self._xs
        for i in range(3):
            x = float(q[i])
            xn = x + pn * n[i]
            xs[i] = xn
            cnt = round(xn * pc)
            pcount[i] = cnt
            qm[i] = qc[i] = cnt * pres
            c = math.floor(x * mc)
            qdm[i] = qdc[i] = (c - mcount[i]) * vres + vn * n[3 + i]
            mcount[i] = c
        if not self._faults:
            return
        dt = self._dt
        hit = 0
        for idx, k0, k1, g, off, drift in self._faults:
            if k0 <= k < k1:
                o = off + drift * (k - k0) * dt
                if idx < 3:
                    xs[idx] = g * xs[idx] + o
                    hit |= 1 << idx
                else:
                    qdm[idx - 3] = g * qdm[idx - 3] + o
        if hit:
            for i in range(3):
                if hit >> i & 1:
                    cnt = round(xs[i] * pc)
                    pcount[i] = cnt
                    qm[i] = cnt * pres
