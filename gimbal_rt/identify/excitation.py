"""The identification experiment: its plan, its safety limits, and the run on the hardware.

Owns :class:`Limits` and :class:`ExcitationConfig` (frozen, validated), :func:`build_plan`
(the whole excitation as per-cycle arrays, computed before anything moves), and
:func:`run_excitation`, which drives a :class:`gimbal_rt.hardware.Hardware` in torque mode
through the plan with a small safety wrapper and records every cycle. Must not fit anything
(gimbal_rt.identify.fit) nor open hardware or files (gimbal_rt.identify.cli).

The plan, from the pose the gimbal is held at, every move a smooth (raised-cosine) blend:

1. multisine torque on all three axes at once around a few operating points (poses of link 2
   and 3, so gravity and the configuration-dependent inertia are seen), a light PD loop with
   the model's inverse dynamics of the reference as feed-forward, holding the operating
   point; each axis has its own interleaved lines (Schroeder phases) between ``f_min`` and
   ``f_max``;
2. constant-velocity sweeps of each axis in both directions at several speeds (the friction
   curve), each starting and ending in a short hold (a breakaway from rest, for the static
   friction estimate), the other axes held;
3. a last multisine at an operating point of its own, held out of the fit (the prediction
   check), then back to the start pose.

Per cycle the loop only indexes the precomputed arrays, adds the PD terms, checks the limits
(O(1)) and hands a row to its sinks: the cycle of this experiment owns its loop as the
service's does. A limit crossed (a joint outside its range, faster than the velocity limit,
a torque demand above the torque limit) ends the run in a quick stop that names it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.cycle.lifecycle import STATE_CODES, State
from gimbal_rt.cycle.record import NCOL, field_slice
from gimbal_rt.hardware import Hardware
from gimbal_rt.model import regressor as rg
from gimbal_rt.model.params import GimbalParams

__all__ = ["Limits", "ExcitationConfig", "Plan", "Segment", "Recording", "build_plan",
           "run_excitation", "LimitCrossed", "Refused", "MAX_DURATION", "DT", "MULTISINE_PERIOD",
           "MULTISINE_FADE", "multisine_lines"]

FloatArray = NDArray[np.float64]
Triple = tuple[float, float, float]
Range = tuple[float, float]

DT = 1e-3
#: Longest excitation (s of gimbal time).
MAX_DURATION = 120.0
#: Shortest excitation that still has every phase in it (s).
MIN_DURATION = 20.0
#: Below this speed (rad/s) a joint counts as at rest (three motor-encoder counts per cycle).
REST_SPEED = 0.05
#: A joint faster than this (rad/s) in the first cycles of the hold was moving before
#: identify took it: refused (a held gimbal settling onto the hold stays far below).
MOVING_SPEED = 0.2
#: Cycles the at-rest check watches, then cycles the start pose is held before the plan.
CHECK_CYCLES = 5
SETTLE_CYCLES = 300
#: Cycles given to the quick stop after a limit was crossed.
STOP_CYCLES = 300


class Refused(ValueError):
    """The experiment is refused before anything moved (the message says why)."""


class LimitCrossed(RuntimeError):
    """A safety limit was crossed mid-excitation: the gimbal was quick-stopped (the message
    names the limit; ``recording``: the cycles up to and through the stop)."""

    def __init__(self, message: str, recording: Recording) -> None:
        super().__init__(message)
        self.recording = recording


def _triple(v: float | Sequence[float], name: str, positive: bool = True) -> Triple:
    t = (float(v),) * 3 if isinstance(v, int | float) else tuple(float(x) for x in v)
    if len(t) != 3 or not all(math.isfinite(x) and (x > 0.0 or not positive) for x in t):
        raise ValueError(f"{name}: expected one or three finite numbers > 0, got {v!r}")
    return (t[0], t[1], t[2])


@dataclass(frozen=True)
class Limits:
    """What the excitation may do: joint ranges (rad), speed (rad/s), torque demand (N m)."""

    position: tuple[Range, Range, Range] = ((-3.0, 3.0), (-1.8, 1.8), (-1.8, 1.8))
    velocity: Triple = (3.0, 3.0, 3.0)
    torque: Triple = (6.0, 6.0, 6.0)

    def __post_init__(self) -> None:
        pos = tuple(tuple(float(x) for x in r) for r in self.position)
        if len(pos) != 3 or any(len(r) != 2 or not (math.isfinite(r[0]) and math.isfinite(r[1])
                                                    and r[0] < r[1]) for r in pos):
            raise ValueError(f"limits.position: expected 3 (lo, hi) pairs, lo < hi, got "
                             f"{self.position!r}")
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "velocity", _triple(self.velocity, "limits.velocity"))
        object.__setattr__(self, "torque", _triple(self.torque, "limits.torque"))


@dataclass(frozen=True)
class ExcitationConfig:
    """The experiment's shape. ``duration``: gimbal time of the whole excitation (s);
    ``multisine_rms``: torque RMS per axis (N m); ``kp`` / ``kd``: the light PD loop holding
    the operating point (N m/rad, N m s/rad); ``speeds``: sweep speeds (rad/s, capped at 80 %
    of the velocity limit); ``seed``: the multisine phases' stream."""

    duration: float = MAX_DURATION
    multisine_rms: Triple = (1.0, 0.8, 0.4)
    f_min: float = 0.5
    f_max: float = 10.0
    kp: Triple = (10.0, 15.0, 5.0)
    kd: Triple = (1.0, 1.0, 0.3)
    speeds: tuple[float, ...] = (0.3, 0.8, 1.6)
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and MIN_DURATION <= self.duration <= MAX_DURATION):
            raise ValueError(f"duration: must be in [{MIN_DURATION:g}, {MAX_DURATION:g}] s of "
                             f"gimbal time, got {self.duration:g}")
        object.__setattr__(self, "multisine_rms", _triple(self.multisine_rms, "multisine_rms"))
        object.__setattr__(self, "kp", _triple(self.kp, "kp"))
        object.__setattr__(self, "kd", _triple(self.kd, "kd", positive=False))
        if not 0.0 < self.f_min < self.f_max <= 0.05 / DT:
            raise ValueError(f"f_min, f_max: expected 0 < f_min < f_max <= {0.05 / DT:g} Hz")
        if not self.speeds or not all(math.isfinite(s) and s > 0.0 for s in self.speeds):
            raise ValueError(f"speeds: expected speeds > 0, got {self.speeds!r}")


@dataclass(frozen=True)
class Segment:
    """Cycles [start, end) of one phase: ``kind`` multisine | sweep | move | hold;
    ``fit`` False: held out of the fit (the prediction check)."""

    kind: str
    start: int
    end: int
    axis: int = -1
    speed: float = 0.0
    fit: bool = True

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "start": self.start, "end": self.end, "axis": self.axis,
                "speed": self.speed, "fit": self.fit}


@dataclass
class Plan:
    """The excitation per cycle: reference (q, qd), feed-forward torque (multisine plus the
    model's inverse dynamics of the reference), and its segments."""

    q_ref: FloatArray
    qd_ref: FloatArray
    tau_ff: FloatArray
    segments: list[Segment]
    kp: Triple
    kd: Triple

    @property
    def cycles(self) -> int:
        return len(self.q_ref)

    def describe(self) -> str:
        kinds: dict[str, float] = {}
        for s in self.segments:
            kinds[s.kind] = kinds.get(s.kind, 0.0) + (s.end - s.start) * DT
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in kinds.items())
        return f"{self.cycles * DT:.1f} s of gimbal time: {parts}"


class _Builder:
    def __init__(self, start: Sequence[float], speed: float) -> None:
        self.speed = speed  # the fastest a move may go (rad/s)
        self.q: list[FloatArray] = []
        self.qd: list[FloatArray] = []
        self.ms: list[FloatArray] = []
        self.segments: list[Segment] = []
        self.k = 0
        self.pose = np.array(start, dtype=float)

    def _add(self, q: FloatArray, qd: FloatArray, ms: FloatArray, seg: Segment) -> None:
        self.q.append(q)
        self.qd.append(qd)
        self.ms.append(ms)
        self.segments.append(seg)
        self.k = seg.end
        self.pose = q[-1].copy()

    def move(self, target: Sequence[float], duration: float, kind: str = "move") -> None:
        """A raised-cosine blend from the current pose to ``target``, in ``duration`` or
        longer (its peak speed, pi/2 of the mean, at most ``self.speed``)."""
        d = np.asarray(target, dtype=float) - self.pose
        duration = max(duration, math.pi / 2 * float(np.max(np.abs(d))) / self.speed)
        n = max(2, round(duration / DT))
        s = (1.0 - np.cos(np.pi * np.arange(1, n + 1) / n)) / 2.0
        sd = np.pi / (2.0 * n * DT) * np.sin(np.pi * np.arange(1, n + 1) / n)
        q = self.pose + s[:, None] * d
        qd = sd[:, None] * d
        self._add(q, qd, np.zeros((n, 3)), Segment(kind, self.k, self.k + n))

    def hold(self, duration: float) -> None:
        n = max(1, round(duration / DT))
        self._add(np.repeat(self.pose[None, :], n, 0), np.zeros((n, 3)), np.zeros((n, 3)),
                  Segment("hold", self.k, self.k + n))

    def multisine(self, tau: FloatArray, fit: bool) -> None:
        n = len(tau)
        self._add(np.repeat(self.pose[None, :], n, 0), np.zeros((n, 3)), tau,
                  Segment("multisine", self.k, self.k + n, fit=fit))

    def sweep(self, axis: int, b: float, speed: float) -> None:
        """Axis ``axis`` from where it is to ``b`` at ``speed`` (cosine ramps in and out)."""
        a = float(self.pose[axis])
        ramp = min(SWEEP_RAMP, abs(b - a) / speed / 2.0)
        cruise = abs(b - a) / speed - ramp  # a cosine ramp covers speed * ramp / 2 each end
        n = max(4, round((cruise + ramp) / DT))
        t = np.arange(1, n + 1) * DT
        total = n * DT
        v = np.full(n, speed)
        up = t < ramp
        v[up] = speed * (1.0 - np.cos(np.pi * t[up] / ramp)) / 2.0
        down = t > total - ramp
        v[down] = speed * (1.0 - np.cos(np.pi * (total - t[down]) / ramp)) / 2.0
        sign = 1.0 if b >= a else -1.0
        x = a + sign * np.cumsum(v) * DT
        q = np.repeat(self.pose[None, :], n, 0)
        qd = np.zeros((n, 3))
        q[:, axis] = x
        qd[:, axis] = sign * v
        self._add(q, qd, np.zeros((n, 3)), Segment("sweep", self.k, self.k + n, axis=axis,
                                                   speed=sign * speed))


#: The multisine's period (s): its lines are the multiples of 1 / period.
MULTISINE_PERIOD = 2.0
#: Cycles of the multisine's fade in and out (no step in torque at its ends).
MULTISINE_FADE = 250


def multisine_lines(cfg: ExcitationConfig, axis: int) -> FloatArray:
    """The frequencies (Hz) axis ``axis`` (0, 1, 2) is excited at: every third line of the
    period between f_min and f_max, interleaved with the other axes' (no line shared)."""
    period = MULTISINE_PERIOD
    lines = np.arange(round(cfg.f_min * period), round(cfg.f_max * period) + 1)
    return np.asarray(lines[axis::3] / period, dtype=float)


def _multisine(cfg: ExcitationConfig, n: int, rng: np.random.Generator) -> FloatArray:
    """Per axis a multisine of interleaved lines (:func:`multisine_lines`) on a 2 s period
    between f_min and f_max, Schroeder phases plus a random offset, scaled to its RMS."""
    t = np.arange(n) * DT
    out = np.zeros((n, 3))
    for i in range(3):
        mine = multisine_lines(cfg, i) * MULTISINE_PERIOD
        m = len(mine)
        phases = -np.pi * np.arange(m) * (np.arange(m) + 1) / m + rng.uniform(0, 2 * np.pi)
        x = np.zeros(n)
        for f, ph in zip(mine / MULTISINE_PERIOD, phases, strict=True):
            x += np.sin(2 * np.pi * f * t + ph)
        x *= cfg.multisine_rms[i] / math.sqrt(m / 2.0)
        # fade in and out over 0.25 s: no step in torque at the ends
        fade = min(MULTISINE_FADE, n // 4)
        w = np.ones(n)
        w[:fade] = (1 - np.cos(np.pi * np.arange(fade) / fade)) / 2
        w[n - fade:] = w[:fade][::-1]
        out[:, i] = x * w
    return out


#: Ramp time (s) of a sweep's speed up and down (raised cosine).
SWEEP_RAMP = 0.25
#: Operating points of the multisine phases (rad): link 2 and 3 at different poses.
OPERATING_POINTS = ((0.0, 0.0, 0.0), (0.5, 0.7, -0.6), (-0.5, -0.7, 0.8), (0.3, 0.35, 1.1),
                    (-0.3, -0.3, -1.0))
#: Operating point of the held-out multisine.
CHECK_POINT = (0.2, 0.5, 0.4)


def build_plan(start: Sequence[float], cfg: ExcitationConfig, limits: Limits,
               model: GimbalParams) -> Plan:
    """The whole excitation from the pose ``start`` (see the module docstring), the hold
    before it included, within ``cfg.duration``; Refused if it would leave the limits (a
    reference outside a joint's range)."""
    budget = cfg.duration - SETTLE_CYCLES * DT
    d = budget
    for _ in range(8):
        plan = _plan(start, cfg, limits, model, d)
        if plan.cycles * DT <= budget:
            return plan
        # moves between poses take what the speed limit needs: the phases give way
        d *= 0.97 * budget / (plan.cycles * DT)
    raise Refused(f"duration: {cfg.duration:g} s is too short for the moves between the "
                  "excitation's poses at these limits")


def _plan(start: Sequence[float], cfg: ExcitationConfig, limits: Limits,
          model: GimbalParams, d: float) -> Plan:
    rng = np.random.default_rng(cfg.seed)
    b = _Builder(start, 0.4 * min(limits.velocity))
    speeds = sorted({min(s, 0.8 * min(limits.velocity)) for s in cfg.speeds})
    # budget: multisines 45 %, the held-out one 10 %, sweeps 35 %, moves the rest
    n_ops = 2 if d < 30 else 3 if d < 60 else len(OPERATING_POINTS)
    move = max(0.4, 0.012 * d)
    t_ms = 0.45 * d / n_ops
    if t_ms < 1.0:
        raise Refused(f"duration: {cfg.duration:g} s is too short for the moves between the "
                      "excitation's poses at these limits")
    for op in OPERATING_POINTS[:n_ops]:
        b.move(op, move)
        b.multisine(_multisine(cfg, round(t_ms / DT), rng), fit=True)
    per_axis = 0.35 * d / 3.0
    holds = max(0.1, 0.004 * d)
    for axis in range(3):
        lo, hi = limits.position[axis]
        center = 0.0 if lo < 0.0 < hi else (lo + hi) / 2
        # the range swept: what the time at these speeds allows, within 70 % of the limits
        room = 0.7 * min(hi - center, center - lo)
        sweep_time = per_axis - 2 * len(speeds) * (holds + 0.25)
        half = min(room, max(0.15, sweep_time / (4.0 * sum(1.0 / s for s in speeds))))
        # a speed is swept only where it can cruise: its ramps take SWEEP_RAMP each
        mine = [s for s in speeds if 2.0 * half >= 1.5 * s * SWEEP_RAMP] or speeds[:1]
        pose = list(OPERATING_POINTS[1]) if axis != 1 else [0.0, 0.0, 0.3]
        pose[axis] = center - half
        b.move(pose, move)
        b.hold(0.4)  # the first breakaway of this axis from a joint surely at rest
        for s in mine:
            for z in (center + half, center - half):
                b.hold(holds)
                b.sweep(axis, z, s)
        b.hold(holds)
    b.move(CHECK_POINT, move)
    b.multisine(_multisine(cfg, round(0.10 * d / DT), rng), fit=False)
    b.move(start, move)
    b.hold(0.2)
    q = np.concatenate(b.q)
    qd = np.concatenate(b.qd)
    ms = np.concatenate(b.ms)
    for i in range(3):
        lo, hi = limits.position[i]
        if q[:, i].min() < lo or q[:, i].max() > hi:
            raise Refused(f"the excitation from the start pose {tuple(round(x, 3) for x in start)}"
                          f" would take joint {i + 1} outside its range [{lo:g}, {hi:g}] rad")
    # the model's inverse dynamics of the reference (gravity, inertia, viscous friction): the
    # light loop then only corrects the model's error, and a joint stops near its reference
    qdd = np.gradient(qd, DT, axis=0)
    ff = rg.regressor(q, qd, qdd, model.gravity) @ rg.parameters(model)
    return Plan(q, qd, ms + ff, b.segments, cfg.kp, cfg.kd)


@dataclass
class Recording:
    """Every cycle of a run: what the fit needs (q_meas, qd_meas, the torque applied per
    cycle: the demand as the hardware carries it, acting from the next SYNC on), and where."""

    q_meas: FloatArray
    qd_meas: FloatArray
    tau: FloatArray
    segments: list[Segment] = field(default_factory=list)
    dt: float = DT
    stopped: str | None = None

    @property
    def cycles(self) -> int:
        return len(self.q_meas)


Row = Callable[[tuple[float, ...]], None]

_K = int(field_slice("cycle"))  # type: ignore[arg-type]
_T = int(field_slice("t"))  # type: ignore[arg-type]
_STATE = int(field_slice("state"))  # type: ignore[arg-type]
_SL = {name: field_slice(name) for name in ("q_ref", "q_meas", "qd_meas", "q_hat", "qd_hat",
                                            "tau", "q", "qd")}


def _quantise(x: float, quantum: float | None) -> float:
    return x if quantum is None else round(x / quantum) * quantum


def run_excitation(hw: Hardware, plan_for: Callable[[Sequence[float]], Plan], limits: Limits,
                   model: GimbalParams, sinks: Sequence[Row] = ()) -> Recording:
    """Hold the start pose, check the gimbal is at rest (Refused if not: nothing has moved
    but that hold), run the plan built from that pose, and quick-stop on a limit crossed
    (LimitCrossed, after the stop, with the recording so far).

    ``sinks``: called with every cycle's row (gimbal_rt.cycle.record layout), e.g. an MCAP
    sink's ``on_cycle``."""
    quantum = hw.torque_quantum
    quanta = tuple(quantum) if quantum is not None else (None, None, None)
    hw.read(0)
    q0 = list(hw.q_meas)
    for i in range(3):
        lo, hi = limits.position[i]
        if not lo <= q0[i] <= hi:
            raise Refused(f"joint {i + 1} at {q0[i]:.3f} rad is outside its range "
                          f"[{lo:g}, {hi:g}] rad: not starting")
    # held where it is (the model's gravity and the light loop) while the at-rest check runs
    hold_ff = rg.regressor([q0], [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0)], model.gravity)[0] \
        @ rg.parameters(model)
    kp, kd = ExcitationConfig.kp, ExcitationConfig.kd
    tau = [0.0, 0.0, 0.0]
    early: list[tuple[list[float], list[float], list[float]]] = []
    for k in range(CHECK_CYCLES + 1):
        if k > 0:
            hw.read(k)
        qm, qdm = hw.q_meas, hw.qd_meas
        speed = max(abs(v) for v in qdm)
        if speed > MOVING_SPEED:
            raise Refused(f"the gimbal is moving ({speed:.3f} rad/s): identify starts only "
                          "from a gimbal held at rest")
        for i in range(3):
            tau[i] = _quantise(float(kp[i] * (q0[i] - qm[i]) - kd[i] * qdm[i] + hold_ff[i]),
                               quanta[i])
        early.append((list(qm), list(qdm), list(tau)))
        if k < CHECK_CYCLES:
            hw.write(tau)
    plan = plan_for(q0)  # may refuse: nothing has moved but the hold
    hw.write(tau)
    n_total = SETTLE_CYCLES + plan.cycles
    q_rec = np.full((n_total + STOP_CYCLES, 3), np.nan)
    qd_rec = np.full_like(q_rec, np.nan)
    tau_rec = np.full_like(q_rec, np.nan)
    row = [0.0] * NCOL
    holding = STATE_CODES[State.HOLDING]
    for k, (qm_, qdm_, tau_) in enumerate(early):
        q_rec[k], qd_rec[k], tau_rec[k] = qm_, qdm_, tau_
        if sinks:
            _row(row, k, q0, qm_, qdm_, tau_, None, holding)
            for s in sinks:
                s(tuple(row))
    kp, kd = plan.kp, plan.kd
    qr, qdr, ff = plan.q_ref, plan.qd_ref, plan.tau_ff
    pos, vel, tmax = limits.position, limits.velocity, limits.torque
    hold_ff = ff[0]
    stopped: str | None = None
    k = CHECK_CYCLES + 1
    moving = STATE_CODES[State.MOVING]
    while k < n_total:
        hw.read(k)
        qm, qdm = hw.q_meas, hw.qd_meas
        j = k - SETTLE_CYCLES
        if j < 0:
            ref, refd, tff = q0, (0.0, 0.0, 0.0), hold_ff
        else:
            ref, refd, tff = qr[j], qdr[j], ff[j]
        for i in range(3):
            x, v = qm[i], qdm[i]
            t = kp[i] * (ref[i] - x) + kd[i] * (refd[i] - v) + tff[i]
            if not pos[i][0] <= x <= pos[i][1]:
                stopped = (f"position limit: joint {i + 1} at {x:.3f} rad left "
                           f"[{pos[i][0]:g}, {pos[i][1]:g}] rad")
            elif abs(v) > vel[i]:
                if j < 0:
                    raise Refused(f"the gimbal is moving (joint {i + 1} at {v:.3f} rad/s while "
                                  "held): identify starts only from a gimbal held at rest")
                stopped = f"velocity limit: joint {i + 1} at {v:.3f} rad/s > {vel[i]:g} rad/s"
            elif abs(t) > tmax[i]:
                stopped = f"torque limit: joint {i + 1} demanded {t:.3f} N m > {tmax[i]:g} N m"
            tau[i] = _quantise(float(t), quanta[i])
        if stopped is not None:
            stopped = f"{stopped} at t = {max(j, 0) * DT:.3f} s of the excitation"
            break
        hw.write(tau)
        q_rec[k] = qm
        qd_rec[k] = qdm
        tau_rec[k] = tau
        if sinks:
            _row(row, k, ref, qm, qdm, tau, hw.truth(), holding if j < 0 else moving)
            for s in sinks:
                s(tuple(row))
        k += 1
    if stopped is not None:
        hw.quick_stop()
        zero = (0.0, 0.0, 0.0)
        code = STATE_CODES[State.QUICK_STOPPED]
        for _ in range(STOP_CYCLES):
            hw.write(zero)
            q_rec[k] = hw.q_meas
            qd_rec[k] = hw.qd_meas
            tau_rec[k] = zero
            if sinks:
                _row(row, k, hw.q_meas, hw.q_meas, hw.qd_meas, zero, hw.truth(), code)
                for s in sinks:
                    s(tuple(row))
            k += 1
            if not hw.enabled:
                break
            hw.read(k)
    segs = [Segment(s.kind, s.start + SETTLE_CYCLES, s.end + SETTLE_CYCLES, s.axis, s.speed,
                    s.fit) for s in plan.segments]
    rec = Recording(q_rec[:k], qd_rec[:k], tau_rec[:k], [Segment("hold", 0, SETTLE_CYCLES)]
                    + segs, DT, stopped)
    if stopped is not None:
        raise LimitCrossed(stopped, rec)
    return rec


def _row(row: list[float], k: int, ref: Sequence[float], qm: Sequence[float],
         qdm: Sequence[float], tau: Sequence[float], truth: Sequence[float] | None,
         state: float) -> None:
    row[_K] = float(k)
    row[_T] = k * DT
    nan = math.nan
    for name, vals in (("q_ref", ref), ("q_meas", qm), ("qd_meas", qdm), ("q_hat", qm),
                       ("qd_hat", qdm), ("tau", tau)):
        sl = _SL[name]
        assert isinstance(sl, slice)
        row[sl] = [float(vals[0]), float(vals[1]), float(vals[2])]
    tq, tqd = _SL["q"], _SL["qd"]
    assert isinstance(tq, slice) and isinstance(tqd, slice)
    if truth is not None:
        row[tq] = list(truth[:3])
        row[tqd] = list(truth[3:6])
    else:
        row[tq] = [nan, nan, nan]
        row[tqd] = [nan, nan, nan]
    row[_STATE] = state
