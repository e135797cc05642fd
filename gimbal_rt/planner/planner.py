"""The high-level planner: goals in, a C2-continuous joint reference out (thesis ch. 4).

Owns :class:`Planner`, the one piece of planner state: the list of quintic segments the
reference follows, the pose it rests at afterwards, and the zero-order-hold sample handed to the
controller. Must not do I/O, read a clock, or know about the controller or the bus: time is the
cycle index ``k`` (t = k dt) the caller passes in.

How a goal becomes motion:
- IK (Eq 4.3-4.5) gives the target joints; q1 takes the 2 pi wrap nearest to where the motion
  that precedes the goal ends.
- A replacing goal (``queue = false``) starts at its receipt cycle from the current reference
  position, velocity and acceleration (Eq 4.18 boundary conditions, not Eq 4.19's rest), so the
  reference is C2-continuous across goal changes; the old motion and queue are dropped. If the
  reference is moving, the new motion is two quintics (see PlannerConfig.blend_s).
- A queued goal (``queue = true``) starts where and when the last queued motion ends, at rest.
  At most ``MAX_QUEUE`` goals are planned and not yet reached (the moving one included): one
  more queued is refused (field ``queue``), so a stream of queued goals cannot grow the plan.
- Every goal ends at rest on its target at its arrive cycle. Before anything changes, every
  new segment is checked against the per-axis speed and acceleration limits and joint ranges
  (closed form from rest; otherwise Bernstein hull bounds, and the exact extremes of
  quintic.peaks where the hull is not enough); a violation refuses the goal with the earliest
  feasible arrive time, or stretches it to that time if the goal says ``stretch``.
- ``sample`` hands out the reference at cycle k, held for ``hold_cycles`` cycles (sample rate);
  planning always starts from the continuous curve, never from the held sample.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.planner.config import PlannerConfig
from gimbal_rt.planner.goals import Goal, GoalError, validate_goal
from gimbal_rt.planner.ik import pointing_ik
from gimbal_rt.planner.quintic import (
    REST_PEAK_ACC,
    REST_PEAK_VEL,
    hull_bounds,
    peaks,
    poly_eval,
    quintic_coefficients,
    rest_to_rest_coefficients,
    speed_peaks,
)

__all__ = ["Planner", "GoalInfo", "Segment", "MAX_QUEUE"]

State = tuple[float, float, float, float, float, float, float, float, float]
Triple = tuple[float, float, float]

#: Relative slack of the limit checks (float rounding of the polynomial arithmetic).
LIMIT_RTOL = 1e-9

#: Goals planned and not yet reached at most (see the module docstring).
MAX_QUEUE = 32


@dataclass(frozen=True)
class GoalInfo:
    """What the planner made of an accepted goal."""

    q_target: Triple  # joint angles at arrival, rad
    k_start: int  # cycle the motion towards it starts
    k_arrive: int  # cycle it is reached (at rest)
    t_arrive: float  # k_arrive * dt, s
    stretched: bool  # arrive was moved later to respect the limits
    segments: int  # quintic segments used (1, or 2 when blending out of a motion)


class Segment:
    """One quintic per axis over cycles [k0, k0 + n], with derivative coefficients pre-scaled
    to real time (rad/s, rad/s^2) so that a sample is three Horner evaluations per axis."""

    __slots__ = ("k0", "n", "inv_n", "p", "v", "a", "coeffs", "duration", "end_state")

    def __init__(self, k0: int, n: int, dt: float, coeffs: tuple[tuple[float, ...], ...],
                 end_state: State) -> None:
        self.k0 = k0
        self.n = n
        self.inv_n = 1.0 / n
        self.duration = n * dt
        it = 1.0 / self.duration
        it2 = it * it
        self.coeffs = coeffs
        self.p = tuple(c for ax in coeffs for c in ax)
        self.v = tuple(
            x for (a, b, c, d, e, _f) in coeffs
            for x in (5.0 * a * it, 4.0 * b * it, 3.0 * c * it, 2.0 * d * it, e * it))
        self.a = tuple(
            x for (a, b, c, d, _e, _f) in coeffs
            for x in (20.0 * a * it2, 12.0 * b * it2, 6.0 * c * it2, 2.0 * d * it2))
        self.end_state = end_state

    @property
    def k_end(self) -> int:
        return self.k0 + self.n

    def state(self, k: int) -> State:
        """(q1, q2, q3, qd1, qd2, qd3, qdd1, qdd2, qdd3) at cycle k (k0 <= k < k0 + n)."""
        t = (k - self.k0) * self.inv_n
        (a1, b1, c1, d1, e1, f1, a2, b2, c2, d2, e2, f2, a3, b3, c3, d3, e3, f3) = self.p
        (va1, vb1, vc1, vd1, ve1, va2, vb2, vc2, vd2, ve2, va3, vb3, vc3, vd3, ve3) = self.v
        (aa1, ab1, ac1, ad1, aa2, ab2, ac2, ad2, aa3, ab3, ac3, ad3) = self.a
        return (
            ((((a1 * t + b1) * t + c1) * t + d1) * t + e1) * t + f1,
            ((((a2 * t + b2) * t + c2) * t + d2) * t + e2) * t + f2,
            ((((a3 * t + b3) * t + c3) * t + d3) * t + e3) * t + f3,
            (((va1 * t + vb1) * t + vc1) * t + vd1) * t + ve1,
            (((va2 * t + vb2) * t + vc2) * t + vd2) * t + ve2,
            (((va3 * t + vb3) * t + vc3) * t + vd3) * t + ve3,
            ((aa1 * t + ab1) * t + ac1) * t + ad1,
            ((aa2 * t + ab2) * t + ac2) * t + ad2,
            ((aa3 * t + ab3) * t + ac3) * t + ad3,
        )


def _rest(q: Triple) -> State:
    return (q[0], q[1], q[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class Planner:
    """Turns goals into a joint reference, sampled once per cycle (see the module docstring)."""

    def __init__(self, cfg: PlannerConfig, q0: ArrayLike) -> None:
        qa = np.asarray(q0, dtype=float).reshape(3)
        for i in range(3):
            lo, hi = cfg.joint_ranges[i]
            if not (math.isfinite(qa[i]) and lo <= qa[i] <= hi):
                raise ValueError(f"q0[{i}] = {qa[i]} is outside joint_ranges[{i}] = [{lo}, {hi}]")
        self.cfg = cfg
        self._dt = cfg.dt
        self._m = cfg.hold_cycles
        self._segs: list[Segment] = []
        self._ends: list[int] = []  # arrive cycle of each goal planned (at most MAX_QUEUE)
        self._i = 0  # index of the segment the last lookup found (lookups move forward)
        self._rest_state: State = _rest((float(qa[0]), float(qa[1]), float(qa[2])))
        self._held: State = self._rest_state
        self._held_k = -1
        self._k_last = -1
        self._vlim = tuple(v * (1.0 + LIMIT_RTOL) for v in cfg.max_velocity)
        self._alim = tuple(a * (1.0 + LIMIT_RTOL) for a in cfg.max_acceleration)
        self._blend_n = round(cfg.blend_s / cfg.dt)
        self._horizon_n = round(cfg.horizon_s / cfg.dt)

    # ----------------------------------------------------------------- reference (hot path)

    def state(self, k: int) -> State:
        """The continuous reference (q, qd, qdd) at cycle k, as 9 floats (not zero-order held)."""
        segs = self._segs
        if not segs or k >= segs[-1].k0 + segs[-1].n:
            return self._rest_state
        i = self._i
        if i >= len(segs) or segs[i].k0 > k:
            i = 0
        while k >= segs[i].k0 + segs[i].n:
            i += 1
        self._i = i
        seg = segs[i]
        if k < seg.k0:  # before the first segment: only reachable by looking back in time
            return seg.state(seg.k0)
        return seg.state(k)

    def sample(self, k: int, q_ref: NDArray[np.float64], qd_ref: NDArray[np.float64],
               qdd_ref: NDArray[np.float64]) -> None:
        """Fill the three (3,) arrays with the reference for cycle k (zero-order hold at
        ``cfg.sample_rate_hz``: the value of the curve at the last multiple of hold_cycles)."""
        ks = k - k % self._m
        if ks != self._held_k:
            self._held = self.state(ks)
            self._held_k = ks
        h = self._held
        q_ref[0] = h[0]
        q_ref[1] = h[1]
        q_ref[2] = h[2]
        qd_ref[0] = h[3]
        qd_ref[1] = h[4]
        qd_ref[2] = h[5]
        qdd_ref[0] = h[6]
        qdd_ref[1] = h[7]
        qdd_ref[2] = h[8]
        if k > self._k_last:
            self._k_last = k

    # ----------------------------------------------------------------- goals

    @property
    def k_end(self) -> int:
        """Cycle at which the planned motion (including the queue) ends; -1 if none was planned."""
        return self._segs[-1].k_end if self._segs else -1

    def busy(self, k: int) -> bool:
        """True while the reference moves at cycle k."""
        return bool(self._segs) and k < self._segs[-1].k_end

    @property
    def segments(self) -> tuple[Segment, ...]:
        """The planned quintic segments, oldest first (read-only view, for logs and tests)."""
        return tuple(self._segs)

    @property
    def rest_pose(self) -> Triple:
        """Joint angles the reference rests at once all planned motion is done."""
        s = self._rest_state
        return (s[0], s[1], s[2])

    def submit(self, goal: Goal | Mapping[str, Any], k: int) -> GoalInfo:
        """Accept a goal received at cycle k, or raise GoalError and change nothing."""
        if not isinstance(goal, Goal):
            goal = validate_goal(goal, self.cfg)
        if k < self._k_last:
            raise ValueError(f"submit at cycle {k} is before cycle {self._k_last}, already "
                             f"sampled or planned from: time runs forward only")
        dt = self._dt
        segs = self._segs
        if goal.queue and segs and segs[-1].k_end > k:
            pending = sum(1 for e in self._ends if e > k)
            if pending >= MAX_QUEUE:
                raise GoalError("queue", f"{pending} goals queued (the limit)")
            k_start = segs[-1].k_end
            start = segs[-1].end_state
        else:
            k_start = k
            start = self.state(k)
        try:
            qf = pointing_ik(goal.target, goal.tilt, start[0], self.cfg.joint_ranges[0])
        except ValueError as exc:
            raise GoalError("target", str(exc)) from None
        for i in (1, 2):
            lo, hi = self.cfg.joint_ranges[i]
            if not lo <= qf[i] <= hi:
                what = "elevation" if i == 1 else "tilt"
                raise GoalError("target" if i == 1 else "tilt",
                                f"{what} needs q{i + 1} = {qf[i]:.4f} rad, outside "
                                f"joint_ranges[{i}] = [{lo:.4f}, {hi:.4f}]")

        k_arrive = k + round(goal.arrive / dt)
        n = k_arrive - k_start
        stretched = False
        if k_start > k and n <= 0:
            new: list[Segment] | str = (f"it is queued behind motion that ends "
                                         f"{(k_start - k) * dt:.3f} s after receipt")
        else:
            new = self._plan(start, k_start, qf, n)
        if isinstance(new, str):
            reason = new
            n_min = self._earliest(start, k_start, qf, max(n + 1, 0))
            if n_min is None:
                raise GoalError("arrive", f"{goal.arrive:g} s: {reason}; no arrive time within "
                                f"the horizon {self.cfg.horizon_s:g} s is feasible")
            earliest = (k_start + n_min - k) * dt
            if not goal.stretch:
                raise GoalError("arrive", f"{goal.arrive:g} s is too soon: {reason}; earliest "
                                f"feasible arrive is {math.ceil(earliest * 1e3 - 1e-6) / 1e3:.3f}"
                                f" s (or set stretch = true)")
            if earliest > self.cfg.horizon_s:
                raise GoalError("arrive", f"stretched to {earliest:g} s, beyond the horizon "
                                f"{self.cfg.horizon_s:g} s: {reason}")
            planned = self._plan(start, k_start, qf, n_min)
            assert isinstance(planned, list)
            new, n, stretched = planned, n_min, True
            k_arrive = k_start + n

        # Commit (nothing above changed any state).
        if goal.queue and segs and segs[-1].k_end > k:
            # Forget what is fully in the past so a long-running queue does not grow.
            while segs and segs[0].k_end <= k:
                segs.pop(0)
            segs.extend(new)
            self._ends = [e for e in self._ends if e > k]
            self._ends.append(k_arrive)
        else:
            self._segs = list(new)
            self._ends = [k_arrive]
        self._i = 0
        self._rest_state = _rest(qf)
        self._k_last = max(self._k_last, k)
        return GoalInfo(q_target=qf, k_start=k_start, k_arrive=k_arrive, t_arrive=k_arrive * dt,
                        stretched=stretched, segments=len(new))

    # ----------------------------------------------------------------- planning

    def _plan(self, start: State, k0: int, qf: Triple, n: int, build: bool = True,
              rest_ok: bool = False, need: list[float] | None = None) -> list[Segment] | str:
        """Segments from ``start`` at cycle k0 to rest at ``qf`` after n cycles, or a string
        saying which limit they would break. ``build=False`` (the search for the earliest
        feasible duration) only checks: it returns an empty list instead of the segments.
        ``rest_ok``: the caller has proven that the rest-to-rest curve over n cycles is within
        the limits with margin, so the second blended segment (a part of it) is not checked.
        ``need``: see :meth:`_check` (blended segments only)."""
        dt = self._dt
        q0 = start[0:3]
        v0 = start[3:6]
        a0 = start[6:9]
        at_rest = not any(v0) and not any(a0)
        if n == 0:
            if at_rest and all(abs(qf[i] - q0[i]) <= 1e-12 for i in range(3)):
                return []
            return "the camera is not already there at rest"
        end = _rest(qf)
        if at_rest:
            coeffs = tuple(rest_to_rest_coefficients(q0[i], qf[i]) for i in range(3))
            why = self._check_rest(q0, qf, n * dt)
            return why if why else [Segment(k0, n, dt, coeffs, end)] if build else []
        n1 = min(self._blend_n, n // 2)
        if n1 < 1:
            coeffs = tuple(quintic_coefficients(q0[i], v0[i], a0[i], qf[i], 0.0, 0.0, n * dt)
                           for i in range(3))
            why = self._check(coeffs, n * dt)
            return why if why else [Segment(k0, n, dt, coeffs, end)] if build else []
        # Blend: the rest-to-rest curve R from q0 to qf over n cycles, joined at cycle n1.
        t_total = n * dt
        tau = n1 / n
        mid_q: list[float] = []
        mid_v: list[float] = []
        mid_a: list[float] = []
        for i in range(3):
            r = rest_to_rest_coefficients(q0[i], qf[i])
            mid_q.append(poly_eval(r, tau))
            mid_v.append(poly_eval((5 * r[0], 4 * r[1], 3 * r[2], 0.0, 0.0), tau) / t_total)
            mid_a.append(poly_eval((20 * r[0], 12 * r[1], 6 * r[2], 0.0), tau)
                         / (t_total * t_total))
        mid: State = (mid_q[0], mid_q[1], mid_q[2], mid_v[0], mid_v[1], mid_v[2],
                      mid_a[0], mid_a[1], mid_a[2])
        t1, t2 = n1 * dt, (n - n1) * dt
        c1 = tuple(quintic_coefficients(q0[i], v0[i], a0[i], mid_q[i], mid_v[i], mid_a[i], t1)
                   for i in range(3))
        why = self._check(c1, t1, need)
        if why or (rest_ok and not build):
            return why or []
        c2 = tuple(quintic_coefficients(mid_q[i], mid_v[i], mid_a[i], qf[i], 0.0, 0.0, t2)
                   for i in range(3))
        why = "" if rest_ok else self._check(c2, t2, need)
        if why or not build:
            return why or []
        return [Segment(k0, n1, dt, c1, mid), Segment(k0 + n1, n - n1, dt, c2, end)]

    def _violation(self, i: int, pmin: float, pmax: float, v: float, a: float) -> str:
        lo, hi = self.cfg.joint_ranges[i]
        if v > self._vlim[i]:
            return (f"axis {i + 1} would need {v:.4g} rad/s, above its speed limit "
                    f"{self.cfg.max_velocity[i]:.4g} rad/s")
        if a > self._alim[i]:
            return (f"axis {i + 1} would need {a:.4g} rad/s^2, above its acceleration limit "
                    f"{self.cfg.max_acceleration[i]:.4g} rad/s^2")
        if pmin < lo - 1e-9 or pmax > hi + 1e-9:
            return (f"axis {i + 1} would swing to [{pmin:.4f}, {pmax:.4f}] rad, outside "
                    f"joint_ranges[{i}] = [{lo:.4f}, {hi:.4f}]")
        return ""

    def _check_rest(self, q0: tuple[float, ...], qf: Triple, t: float) -> str:
        """Limits of rest-to-rest quintics in closed form (peaks 1.875 h/T, 10/sqrt3 h/T^2)."""
        for i in range(3):
            h = abs(qf[i] - q0[i])
            why = self._violation(i, min(q0[i], qf[i]), max(q0[i], qf[i]),
                                  REST_PEAK_VEL * h / t, REST_PEAK_ACC * h / (t * t))
            if why:
                return why
        return ""

    def _check(self, coeffs: tuple[tuple[float, ...], ...], t: float,
               need: list[float] | None = None) -> str:
        """Limits of general segments: the Bernstein hull first (cheap, from outside), the
        exact extremes only when the hull alone does not prove the segment within limits.

        ``need`` (the earliest-time search only): need[0] is raised to the factor by which the
        duration would roughly have to grow for the speed (1/T) and acceleration (1/T^2)
        peaks seen to fit, from whichever bound decided (inf for a joint range breach). It
        only steers the search; the verdict is the same with or without it."""
        for i in range(3):
            c = coeffs[i]
            c6 = (c[0], c[1], c[2], c[3], c[4], c[5])
            pmin, pmax, vn, an = hull_bounds(c6)
            why = self._violation(i, pmin, pmax, vn / t, an / (t * t))
            lo, hi = self.cfg.joint_ranges[i]
            if why:
                if pmin >= lo - 1e-9 and pmax <= hi + 1e-9:
                    # The hull already keeps the position in range: exact speeds only.
                    vn, an = speed_peaks(c6)
                else:
                    pmin, pmax, vn, an = peaks(c6)
                why = self._violation(i, pmin, pmax, vn / t, an / (t * t))
            if need is not None:
                if pmin < lo - 1e-9 or pmax > hi + 1e-9:
                    need[0] = math.inf
                else:
                    need[0] = max(need[0], vn / (t * self.cfg.max_velocity[i]),
                                  math.sqrt(an / (t * t * self.cfg.max_acceleration[i])))
            if why:
                return why
        return ""

    def _earliest(self, start: State, k0: int, qf: Triple, n_from: int) -> int | None:
        """Smallest feasible duration >= n_from cycles (None if none within the horizon).

        The rest-to-rest curve R from the start position to ``qf`` over n cycles gives the
        first guess, n_rest = the closed form of its peaks (1.875 h/T, 10/sqrt3 h/T^2). From
        rest that is the answer (stepped up past float rounding). While moving (and blending)
        it is also a proven lower bound: the second blended segment *is* R on [tau, 1] with
        tau <= 1/2 (a quintic is fixed by its six boundary values), so it contains R's speed
        peak (tau = 1/2) and its later acceleration peak (tau = (3 + sqrt3)/6), and every
        duration clearly shorter than n_rest breaks a limit without evaluating anything, and
        above it only the first blended segment needs checking. From n_rest up, bracket the
        change from infeasible to feasible by the duration the violated peak asks for,
        extrapolated through the last two probes, or galloping (at most 10 % a step), then
        close the bracket by secant steps on that ratio with bisection as the fallback
        (median 5 limit checks over random mid-motion refusals, was 9). Feasibility is
        monotone in practice here (the blend keeps the old motion's influence bounded) except
        for an odd/even alternation right at the edge, which a last look two cycles down
        covers, so this finds the earliest time; what it returns is always a duration
        that passed the full limit check.
        """
        limit = self._horizon_n
        dt = self._dt
        t_min = 0.0
        for i in range(3):
            h = abs(qf[i] - start[i])
            t_min = max(t_min, REST_PEAK_VEL * h / self.cfg.max_velocity[i],
                        math.sqrt(REST_PEAK_ACC * h / self.cfg.max_acceleration[i]))
        guess = max(n_from, 1, math.ceil(t_min / dt - 1e-9))

        # At or above this duration R's peaks are below every limit with a margin (1e-6)
        # far above float rounding, so the second blended segment (part of R) passes.
        n_rest_ok = math.ceil(t_min * (1.0 + 1e-6) / dt)

        def ok(n: int) -> bool:
            return isinstance(self._plan(start, k0, qf, n, build=False,
                                         rest_ok=n >= n_rest_ok), list)

        if not any(start[3:9]):
            # Rest to rest: the closed form, then step up past float rounding.
            n = guess
            while n <= limit:
                if ok(n):
                    return n
                n += 1
            return None
        if guess > limit:
            return None
        # Durations proven infeasible (see the docstring): R's peaks exceed a limit by far more
        # than float rounding (1e-6 relative) and n >= 2 so that the motion is blended.
        bad = n_from - 1
        if self._blend_n >= 1:
            proven = math.ceil(t_min * (1.0 - 1e-6) / dt) - 1
            if proven >= 2:
                bad = max(bad, proven)
        floor = bad

        def probe(n: int) -> tuple[bool, float]:
            need = [0.0]
            why = self._plan(start, k0, qf, n, build=False, rest_ok=n >= n_rest_ok, need=need)
            return isinstance(why, list), need[0]

        feasible, r = probe(guess)
        if feasible:
            good, r_good, r_bad = guess, r, math.inf
        else:
            # Bracket upwards: scale by the ratio the violated peak asks for (a lower
            # estimate: only the first violated axis is seen), gallop where it gives none.
            bad, r_bad = guess, r
            prev, r_prev = 0, math.inf  # the infeasible probe before ``bad``
            step = 1
            while True:
                n = bad + step
                if 1.0 + 1e-6 < r_bad < math.inf:
                    # Duration the violated peak asks for (1/T, 1/T^2 scaling), or the
                    # log-linear extrapolation through the last two infeasible probes.
                    pred = bad * r_bad
                    if 1.0 < r_prev < math.inf and r_prev > r_bad:
                        lp, lb = math.log(r_prev), math.log(r_bad)
                        pred = max(pred, bad + (bad - prev) * lb / (lp - lb))
                    n = max(n, math.ceil(pred) + 1)
                # Never more than 10 % at a time: far above n_rest feasibility can end again
                # (the blend's first segment stops shortening at blend_s), so a long jump
                # could miss the feasible window.
                n = min(limit, n, max(bad + 1, math.ceil(bad * 1.1)))
                feasible, r = probe(n)
                if feasible:
                    good, r_good = n, r
                    break
                if n >= limit:
                    return None
                prev, r_prev, bad, r_bad = bad, r_bad, n, r
                step *= 2
        # Shrink [bad, good] to adjacent cycles: secant on the need ratio (log-linear in n)
        # where both ends have one, bisection otherwise or when one side stalls.
        side = same = 0
        while good - bad > 1:
            mid = (good + bad) // 2
            if same >= 2:
                same = 0
            elif 0.0 < r_good < 1.0 < r_bad < math.inf:
                lg, lb = math.log(r_good), math.log(r_bad)
                x = bad + (good - bad) * lb / (lb - lg)
                mid = min(good - 1, max(bad + 1, math.ceil(x)))
            feasible, r = probe(mid)
            s = 1 if feasible else -1
            same = same + 1 if s == side else 1
            side = s
            if feasible:
                good, r_good = mid, r
            else:
                bad, r_bad = mid, r
        # The one non-monotone pattern seen: the blend joins at n // 2, so odd and even
        # durations differ slightly and "good - 2 feasible, good - 1 not" happens near the edge.
        while good - 2 > floor and ok(good - 2):
            good -= 2
        return good
