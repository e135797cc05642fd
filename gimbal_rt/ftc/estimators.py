"""Online estimation of a sensor's partial fault y = gamma x + f (thesis Eq 5.1-5.5, 5.9).

Owns the two estimators of (gamma, f) from pairs (x, y) = (fault-free estimate, faulty reading):
- :class:`FaultRls` (default, the thesis' final choice): recursive least squares with
  exponential forgetting (Eq 5.9: memory T0 = 1 / (1 - lambda) samples), written in information
  form with an information floor so that it cannot wind up when the axis does not move;
- :class:`FaultPinv`: the sliding-window Moore-Penrose solution of Eq 5.5 (window n + 1), kept
  for the comparison the thesis makes (Section 5.1) and nothing else.
Both take one sample per update and are scalar float code (no allocation). Must not know about
observers, sensors or the controller.

Why the information floor (thesis Fig 5.20: without excitation the gamma estimate wanders):
ordinary RLS with forgetting keeps P = R^-1 and, when the regressor (x, 1) stops changing, the
information R in the direction that separates gamma from f decays like lambda^k, P blows up in
that direction and noise walks the estimate along the line gamma x0 + f = y0. Here

    R_k     = lambda R_{k-1} + (1 - lambda) R0 + phi phi^T,     phi = (x, 1)
    theta_k = theta_{k-1} + R_k^-1 phi (y - phi^T theta_{k-1})

which minimises the forgetting cost plus (1 - lambda)|theta - theta_{k-1}|^2_R0 at every step:
R never falls below R0 (no wind-up, P <= R0^-1), and in a direction the data do not excite the
estimate holds. R0 = diag(r_gamma, r_f) with r_f tiny and r_gamma = T0 * sigma_min^2, where
sigma_min is the smallest spread of x over the memory that counts as excitation: with less, a
residual is explained by the offset (which is exact at the current operating point, so the
virtual sensor stays right) and gamma holds; with more, the estimate is ordinary RLS.

Why the residual gate (found in closed loop, not in the thesis): the regressor x is the
observer's estimate, and the observer is fed by the virtual sensor that the estimate defines.
An estimator that adapts all the time makes y_v follow q_hat: the loop becomes dead reckoning
on the observer's model, which is neutral for links 1 and 3 and unstable for link 2 where
gravity destabilises (measured: a 1 mrad error doubling every 2 s at q2 = 0.5 at rest). So the
estimate moves only while there is evidence of a fault: from a block whose residual
|y - gamma x - f| exceeds ``threshold`` (set above the observer's model error) until ``hold``
samples after the last one. At the start of such an episode the information is reset (the old
samples describe the old sensor) to a start that is stiff in gamma and loose in f, and the
detecting block itself, which may straddle the change, is left out. An episode that ends with
the estimate within (``snap_gamma``, ``snap_offset``) of the healthy sensor declares it
healthy (1, 0): the idea of the thesis' compensated sensor (Eq 5.8, |gamma - 1| <= 0.03), but
decided once per episode instead of every sample (which is what made it chatter, Fig 5.7) and
with the offset in the test (which is why it failed on additive faults, Fig 5.6).

Excitation-aware hold (``span`` > 0; 0, the default, is the behaviour above bit for bit): an
episode that opens while the axis barely moves cannot tell gain from offset, and closing it
after ``hold`` leaves a pair fitted at one operating point that later motion reveals only
slowly (the observer follows the wrong virtual sensor meanwhile). With ``span`` the hold does
not count down until the regressor has spanned ``span`` within the episode (or ``max_hold``
samples passed, which bounds the at-rest dead reckoning), and a residual back above the gate
after one quiet memory starts a fresh episode (an episode may now outlast its fault).

Healthy hypothesis (``healthy`` > 0; 0, the default, is the behaviour above bit for bit): the
snap above waits for the episode to end, and an episode opened by a sensor that healed at rest
ends with whatever (gamma, f) pair explains the reading at that one point. So within an episode
the estimator also keeps exponentially weighted moments of the samples since the change and,
after ``healthy_min`` of them, compares the weighted squared residual of (1, 0) with that of
its estimate: if (1, 0) is no worse by more than ``healthy``^2 per sample, the sensor is
healthy and the episode ends (``healthy_snaps`` counts these). A real fault is never taken for
healthy this way: the regressor is the fault-free estimate, so y - x is the fault itself.

Independent evidence (``update(..., evidence=False)``): the caller may say that the sensor is
consistent by other means (the pipeline's kinematic gate); then a residual above the gate
neither opens nor prolongs an episode. ``episodes`` counts the episodes opened since reset.
"""

from __future__ import annotations

import math

__all__ = ["FaultRls", "FaultPinv", "FaultEstimator", "KinematicFault"]


class FaultRls:
    """Regularised exponentially weighted least squares for (gamma, f), gated by a residual.

    The information matrix follows every sample (it describes the regressor only); the estimate
    moves only while the estimator is *active*: from a sample whose residual
    ``|y - gamma x - f|`` exceeds ``threshold`` until ``hold`` samples after the last such one.
    Without evidence of a fault the estimate holds; this is what keeps the estimator from
    following the observer's own model error (see the module docstring).
    """

    __slots__ = ("gamma", "offset", "lam", "_r0g", "_r0f", "_a", "_b", "_c", "gmin", "gmax",
                 "updates", "threshold", "hold", "_left", "residual", "_reset_stiffness",
                 "snap_gamma", "snap_offset", "span", "max_hold", "_xmin", "_xmax", "_ident",
                 "_age", "_quiet", "healthy", "healthy_min", "healthy_snaps", "_n", "_sx",
                 "_sy", "_sxx", "_sxy", "_syy", "_shh", "_s1", "episodes")

    def __init__(self, forgetting: float, r0_gamma: float, r0_offset: float = 1e-6,
                 gamma_bounds: tuple[float, float] = (0.1, 10.0), threshold: float = 0.0,
                 hold: int = 0, reset_stiffness: float = 1000.0, snap_gamma: float = 0.0,
                 snap_offset: float = 0.0, span: float = 0.0, max_hold: int = 0,
                 healthy: float = 0.0, healthy_min: int = 10) -> None:
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"ftc forgetting factor: expected 0 < lambda < 1, got {forgetting}")
        if not (r0_gamma > 0.0 and r0_offset > 0.0):
            raise ValueError("ftc information floor: expected r0_gamma > 0 and r0_offset > 0")
        lo, hi = gamma_bounds
        if not 0.0 < lo < 1.0 < hi:
            raise ValueError(f"ftc gamma bounds: expected 0 < lo < 1 < hi, got {gamma_bounds}")
        if not threshold >= 0.0 or hold < 0 or not span >= 0.0 or max_hold < 0 or \
                not healthy >= 0.0 or healthy_min < 1:
            raise ValueError("ftc residual threshold and hold: expected >= 0")
        self.lam = float(forgetting)
        self._r0g = (1.0 - self.lam) * float(r0_gamma)
        self._r0f = (1.0 - self.lam) * float(r0_offset)
        self.gmin, self.gmax = float(lo), float(hi)
        self.threshold = float(threshold)
        self.hold = int(hold)
        self.snap_gamma = float(snap_gamma)
        self.snap_offset = float(snap_offset)
        self.span = float(span)
        self.max_hold = int(max_hold)
        self.healthy = float(healthy)
        self.healthy_min = int(healthy_min)
        self.healthy_snaps = 0
        self._n = 0
        self._sx = self._sy = self._sxx = self._sxy = self._syy = self._shh = self._s1 = 0.0
        self._xmin = self._xmax = 0.0
        self._ident = True
        self._age = 0
        self._quiet = 0
        # gamma information right after a reset, in units of the floor r0_gamma (decays as
        # lambda^k towards the floor)
        self._reset_stiffness = float(reset_stiffness) / (1.0 - self.lam)
        self.gamma = 1.0
        self.offset = 0.0
        self.residual = 0.0
        self._a = self._b = self._c = 0.0
        self._left = 0
        self.updates = 0
        self.episodes = 0
        self.reset()

    def reset(self, gamma: float = 1.0, offset: float = 0.0) -> None:
        """Back to the nominal sensor with only the floor as information."""
        self.gamma = float(gamma)
        self.offset = float(offset)
        s = 1.0 / (1.0 - self.lam)
        self._a = self._r0g * s  # R = [[a, b], [b, c]]
        self._b = 0.0
        self._c = self._r0f * s
        self._left = 0
        self._ident = True
        self._age = 0
        self.residual = 0.0
        self.updates = 0
        self.healthy_snaps = 0
        self.episodes = 0

    @property
    def information(self) -> tuple[float, float, float]:
        """(R11, R12, R22) of the information matrix."""
        return self._a, self._b, self._c

    @property
    def active(self) -> bool:
        return self._left > 0

    def _healthy_test(self, x: float, y: float) -> bool:
        """Healthy hypothesis: does (1, 0) explain this episode's samples as well as the
        estimate, within ``healthy`` RMS? Then the sensor is healthy and the episode ends."""
        lam = self.lam
        d = y - x
        self._n += 1
        self._sx = lam * self._sx + x
        self._sy = lam * self._sy + y
        self._sxx = lam * self._sxx + x * x
        self._sxy = lam * self._sxy + x * y
        self._syy = lam * self._syy + y * y
        self._shh = lam * self._shh + d * d
        self._s1 = lam * self._s1 + 1.0
        if self._n < self.healthy_min or (self.gamma == 1.0 and self.offset == 0.0):
            return False
        n1 = self._s1  # weight of the window (sum of lam^j)
        g, f = self.gamma, self.offset
        # Weighted squared residual of the estimate over the window (moments, no buffer).
        je = (self._syy - 2.0 * g * self._sxy - 2.0 * f * self._sy + g * g * self._sxx
              + 2.0 * g * f * self._sx + f * f * n1)
        if self._shh > je + n1 * self.healthy * self.healthy:
            return False
        self.gamma = 1.0
        self.offset = 0.0
        self._left = 0
        self.healthy_snaps += 1
        return True

    def update(self, x: float, y: float, evidence: bool = True) -> None:
        """One sample (x fault-free, y the reading). ``evidence`` False: a residual above the
        gate neither opens nor prolongs an episode (the caller has independent evidence that
        the sensor is consistent, e.g. with the other sensor of its axis)."""
        lam = self.lam
        e = y - self.gamma * x - self.offset
        self.residual = e
        if evidence and (e > self.threshold or e < -self.threshold):
            # A new change: no episode open, or (with the excitation-aware hold, where an
            # episode can outlast a fault) a residual back above the gate after a quiet memory.
            fresh = self._left <= 0 or (self.span > 0.0 and self._quiet * (1.0 - lam) >= 1.0)
            self._quiet = 0
            self._left = self.hold + 1
            if fresh:
                self.episodes += 1
                # A new fault: what was learnt before it describes the old sensor, forget it
                # (covariance reset), and leave out this sample: its block may straddle the
                # change, and a half-faulty mean tilts the first fits. The fresh start is
                # stiff in gamma and loose in f, decaying with lambda: the first samples after
                # a change lie close together in x and cannot tell a slope from noise.
                self._a = self._r0g * self._reset_stiffness
                self._b = 0.0
                self._c = self._r0f / (1.0 - lam)
                self._xmin = self._xmax = x
                self._ident = self.span <= 0.0
                self._age = 0
                self._n = 0
                self._sx = self._sy = self._sxx = self._sxy = self._syy = self._shh = self._s1 = 0.0
                return
        else:
            self._quiet += 1
        a = lam * self._a + self._r0g + x * x
        b = lam * self._b + x
        c = lam * self._c + self._r0f + 1.0
        self._a, self._b, self._c = a, b, c
        if self._left <= 0:
            return
        if self.healthy > 0.0 and self._healthy_test(x, y):
            return
        if not self._ident:
            # Excitation-aware hold: the episode does not close before the axis has moved
            # enough for the gain to be told from the offset (or max_hold samples passed).
            if x < self._xmin:
                self._xmin = x
            elif x > self._xmax:
                self._xmax = x
            self._age += 1
            if self._xmax - self._xmin >= self.span or self._age >= self.max_hold:
                self._ident = True
        if self._ident:
            self._left -= 1
        if self._left == 0 and abs(self.gamma - 1.0) <= self.snap_gamma and \
                abs(self.offset) <= self.snap_offset:
            # End of an episode that found the sensor (nearly) healthy again: it is healthy.
            # Without this, each episode re-anchors the virtual sensor to the observer, whose
            # small model error then accumulates from one fault to the next.
            self.gamma = 1.0
            self.offset = 0.0
            return
        det = a * c - b * b  # >= r0g r0f > 0 because R >= R0
        g = self.gamma + (c * x - b) * e / det
        self.offset += (a - b * x) * e / det
        if g < self.gmin or g > self.gmax:
            c = self.gmin if g < self.gmin else self.gmax
            self.offset += (g - c) * x  # stay consistent with this sample
            g = c
        self.gamma = g
        self.updates += 1


class FaultPinv:
    """Eq 5.5: least squares over the last ``window + 1`` samples via the pseudo-inverse.

    The regressor matrix [x_j, 1] has rank 1 when x does not change; the pseudo-inverse then
    returns the minimum-norm solution, which is what makes this estimator wander without
    excitation (the reason the thesis moved to RLS).
    """

    __slots__ = ("gamma", "offset", "_xs", "_ys", "_i", "_n", "_sx", "_sy", "_sxx", "_sxy",
                 "gmin", "gmax", "updates", "healthy_snaps", "episodes", "active")

    def __init__(self, window: int = 10, gamma_bounds: tuple[float, float] = (0.1, 10.0)) -> None:
        if window < 1:
            raise ValueError(f"ftc pinv window: expected >= 1, got {window}")
        self._xs = [0.0] * (window + 1)
        self._ys = [0.0] * (window + 1)
        self.gmin, self.gmax = gamma_bounds
        self.gamma = 1.0
        self.offset = 0.0
        self._i = self._n = 0
        self._sx = self._sy = self._sxx = self._sxy = 0.0
        self.updates = 0
        self.healthy_snaps = 0  # no healthy test here (the interface of FaultRls)
        self.episodes = 0  # no episodes either: it adapts all the time
        self.active = True

    def reset(self, gamma: float = 1.0, offset: float = 0.0) -> None:
        self.gamma, self.offset = float(gamma), float(offset)
        m = len(self._xs)
        self._xs[:] = [0.0] * m
        self._ys[:] = [0.0] * m
        self._i = self._n = 0
        self._sx = self._sy = self._sxx = self._sxy = 0.0
        self.updates = 0

    def update(self, x: float, y: float, evidence: bool = True) -> None:
        """One sample; ``evidence`` is ignored (this estimator has no gate)."""
        m = len(self._xs)
        i = self._i
        if self._n == m:  # drop the oldest sample
            ox, oy = self._xs[i], self._ys[i]
            self._sx -= ox
            self._sy -= oy
            self._sxx -= ox * ox
            self._sxy -= ox * oy
        else:
            self._n += 1
        self._xs[i], self._ys[i] = x, y
        self._i = (i + 1) % m
        self._sx += x
        self._sy += y
        self._sxx += x * x
        self._sxy += x * y
        n = float(self._n)
        # Recompute the sums now and then: the running sums drift by rounding otherwise.
        self.updates += 1
        if self.updates % 1000 == 0:
            xs, ys = self._xs[:self._n], self._ys[:self._n]
            self._sx, self._sy = math.fsum(xs), math.fsum(ys)
            self._sxx = math.fsum(v * v for v in xs)
            self._sxy = math.fsum(v * w for v, w in zip(xs, ys, strict=True))
        sx, sy, sxx, sxy = self._sx, self._sy, self._sxx, self._sxy
        det = n * sxx - sx * sx
        scale = n * sxx + 1e-300
        if det > 1e-12 * scale:
            g = (n * sxy - sx * sy) / det
            f = (sxx * sy - sx * sxy) / det
        else:
            # Rank one: every row is (x0, 1); pinv gives theta = phi0 * y0 / |phi0|^2.
            x0, y0 = sx / n, sy / n
            d = x0 * x0 + 1.0
            g, f = x0 * y0 / d, y0 / d
        self.gamma = min(max(g, self.gmin), self.gmax)
        self.offset = f


FaultEstimator = FaultRls | FaultPinv


def _solve3(a11: float, a12: float, a13: float, a22: float, a23: float, a33: float,
            b1: float, b2: float, b3: float) -> tuple[float, float, float] | None:
    """The symmetric 3x3 system A x = b by Cramer's rule (None when singular)."""
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    det = a11 * c11 + a12 * c12 + a13 * c13
    if not det > 0.0 and not det < 0.0:
        return None
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
    return ((c11 * b1 + c12 * b2 + c13 * b3) / det, (c12 * b1 + c22 * b2 + c23 * b3) / det,
            (c13 * b1 + c23 * b2 + c33 * b3) / det)


class KinematicFault:
    """Both sensors of one axis, (gamma_q, f_q, gamma_qd, f_qd), from kinematics first.

    Plant-independent part (q' = qd, and the velocity is a count difference over the cycle):
    from an onset (anchor a: raw reading y_a, trusted position q_a) the raw position increment
    z_k = y_q,k - y_a is regressed on the integrated raw velocity S_k = sum dt y_qd, the time
    T_k since the anchor and 1:

        z_k = rho S_k + c T_k + J,   rho = gamma_q / gamma_qd,  f_qd = -c / rho,  J: the jump

    (growing window: a fault is constant until the next change; a prior ``rho_info`` keeps rho
    at its previous value until the axis has moved). That leaves one unknown, the common scale
    s = gamma_qd (then gamma_q = s rho and f_q = y_a + J - s rho q_a, the onset's continuity).
    The scale is chosen from two plant-independent hypotheses, "the velocity gain did not
    change" (s = previous gamma_qd) and "the position gain did not change" (s = previous
    gamma_q / rho), by the dynamics: a model a = th_u u + th_v v + th_g g + th_0 of this axis,
    fitted (RLS, ``dyn_memory`` samples of ``decimation`` cycles) on the trusted sensors
    while nothing is suspected, i.e. the plant's own dynamics, not the controller's model; the
    hypothesis whose accelerations it explains better wins once the episode has
    ``dyn_min`` samples of excitation. Until then the velocity-gain hypothesis holds.

    Guard: an estimate outside ``gamma_bounds`` falls back to the raw sensors (1, 0, 1, 0)
    for the rest of the episode (``fallbacks`` counts it). Estimates within (``snap_gamma``,
    ``snap_q``, ``snap_qd``) of the healthy sensor are the healthy sensor. Scalar float code,
    O(1) per cycle except at an onset (one pass over the ring of ``ring`` cycles).
    """

    __slots__ = ("gq", "fq", "gv", "fv", "episodes", "fallbacks", "open", "age", "_dt", "_ring",
                 "_ry", "_rv", "_rk", "_rq", "_ri", "_n", "_ya", "_qa", "_S", "_T",
                 "_rho0", "_gq0", "_gv0", "_lr", "gmin", "gmax", "_snap", "_dec", "_dn", "_by",
                 "_bu", "_bg", "_pv", "_pu", "_pg", "_have", "_th", "_R", "_dlam", "_dth",
                 "_dm", "dyn_min", "_fb", "rho", "scale_choice", "_dth_set", "_quiet_gate", "_km",
                 "_dr", "_nl", "dyn_learn", "dyn_ratio")

    def __init__(self, dt: float, gamma_bounds: tuple[float, float] = (0.1, 10.0),
                 rho_info: float = 1e-4, ring: int = 128, snap_gamma: float = 0.03,
                 snap_q: float = 0.012, snap_qd: float = 0.03, decimation: int = 10,
                 dyn_memory: float = 200.0, dyn_min: int = 30, quiet_gate: float = 1e-4,
                 dyn_learn: int = 200, dyn_ratio: float = 0.5) -> None:
        lo, hi = gamma_bounds
        if not 0.0 < lo < 1.0 < hi:
            raise ValueError(f"ftc gamma bounds: expected 0 < lo < 1 < hi, got {gamma_bounds}")
        if not (dt > 0.0 and rho_info > 0.0 and ring >= 2 and decimation >= 1
                and dyn_memory > 1.0 and dyn_min >= 1 and quiet_gate > 0.0):
            raise ValueError("ftc kinematic estimator: expected positive settings")
        self._dt = float(dt)
        self.gmin, self.gmax = float(lo), float(hi)
        self._lr = float(rho_info)
        self._ring = int(ring)
        self._ry = [0.0] * ring
        self._rv = [0.0] * ring
        self._rk = [0.0] * ring
        self._rq = [0.0] * ring
        self._snap = (float(snap_gamma), float(snap_q), float(snap_qd))
        self._dec = int(decimation)
        self._dlam = 1.0 - 1.0 / float(dyn_memory)
        self.dyn_min = int(dyn_min)
        self.dyn_learn = int(dyn_learn)
        self.dyn_ratio = float(dyn_ratio)
        self._quiet_gate = float(quiet_gate)
        self._th = [0.0, 0.0, 0.0, 0.0]
        self._R = [0.0] * 10
        self._dth = [0.0, 0.0, 0.0, 0.0]
        self._dr = [0.0] * 4
        self._km = [0.0] * 9
        self._dm = [0.0] * 6
        self._nl = 0
        self.gq = self.gv = 1.0
        self.fq = self.fv = 0.0
        self.episodes = self.fallbacks = 0
        self.open = False
        self.age = 0
        self.rho = 1.0
        self.scale_choice = 0
        self.reset()

    def reset(self) -> None:
        self.gq = self.gv = 1.0
        self.fq = self.fv = 0.0
        self.episodes = self.fallbacks = 0
        self.open = False
        self.age = 0
        self._ri = self._n = 0
        self._ya = self._qa = self._S = self._T = 0.0
        self._rho0 = self._gq0 = self._gv0 = 1.0
        self.rho = 1.0
        self.scale_choice = 0
        self._fb = False
        self._dn = 0
        self._by = self._bu = self._bg = 0.0
        self._pv = self._pu = self._pg = 0.0
        self._have = False
        for i in range(4):
            self._th[i] = 0.0
            self._dth[i] = 0.0
        for i in range(10):
            self._R[i] = 0.0
        for i in range(4):
            self._dr[i] = 0.0
        for i in range(9):
            self._km[i] = 0.0
        for i in range(6):
            self._dm[i] = 0.0
        self._nl = 0
        self._dth_set = False

    # -- the plant's own dynamics, learnt on trusted sensors ------------------------------
    def _learn(self, a: float, u: float, v: float, g: float) -> None:
        """RLS step (information form, 4 regressors) of a = th . (u, v, g, 1)."""
        lam = self._dlam
        R = self._R
        phi = (u, v, g, 1.0)
        # R packed upper triangle: (00, 01, 02, 03, 11, 12, 13, 22, 23, 33); rhs in _dr
        idx = 0
        for i in range(4):
            for j in range(i, 4):
                R[idx] = lam * R[idx] + phi[i] * phi[j]
                idx += 1
        m = self._dr
        for i in range(4):
            m[i] = lam * m[i] + phi[i] * a
        self._nl += 1

    def _solve_dyn(self) -> bool:
        """th from the learnt moments (Gaussian elimination with a tiny ridge)."""
        R = self._R
        full = [[0.0] * 5 for _ in range(4)]
        idx = 0
        for i in range(4):
            for j in range(i, 4):
                full[i][j] = full[j][i] = R[idx]
                idx += 1
        for i in range(4):
            full[i][i] += 1e-9 * (1.0 + full[i][i])
            full[i][4] = self._dr[i]
        for c in range(4):
            p = max(range(c, 4), key=lambda r: abs(full[r][c]))
            if full[p][c] == 0.0:
                return False
            full[c], full[p] = full[p], full[c]
            for r in range(c + 1, 4):
                f = full[r][c] / full[c][c]
                for j in range(c, 5):
                    full[r][j] -= f * full[c][j]
        x = [0.0] * 4
        for c in range(3, -1, -1):
            x[c] = (full[c][4] - sum(full[c][j] * x[j] for j in range(c + 1, 4))) / full[c][c]
        for i in range(4):
            if not math.isfinite(x[i]):
                return False
            self._dth[i] = x[i]
        return True

    # -- per cycle --------------------------------------------------------------------------
    def step(self, yq: float, yv: float, u: float, g: float, vq: float, kr: float,
             onset: bool, pending: bool = False) -> bool:
        """One cycle: raw readings, the torque over the cycle, the model's gravity acceleration
        at the virtual position ``vq`` (0 where none), the kinematic residual ``kr`` under the
        current estimates; ``onset``: the caller says a change is to be explained (opens an
        episode anchored before the residual rose); ``pending``: a change may be starting, so
        the fit holds (it must not absorb a new fault). Returns True when the estimates
        changed."""
        ring = self._ring
        i = self._ri
        self._ry[i] = yq
        self._rv[i] = yv
        self._rk[i] = kr
        self._rq[i] = vq
        self._ri = (i + 1) % ring
        if self._n < ring:
            self._n += 1
        # Block means for the dynamics (raw velocity, torque, gravity).
        self._by += yv
        self._bu += u
        self._bg += g
        self._dn += 1
        if self._dn == self._dec:
            inv = 1.0 / self._dec
            v, uu, gg = self._by * inv, self._bu * inv, self._bg * inv
            self._by = self._bu = self._bg = 0.0
            self._dn = 0
            if self._have:
                a_raw = (v - self._pv) / (self._dec * self._dt)
                um, vm, gm = 0.5 * (uu + self._pu), 0.5 * (v + self._pv), 0.5 * (gg + self._pg)
                if not self.open:
                    # trusted: learn the plant's acceleration on the virtual sensors
                    self._learn(a_raw / self.gv, um, (vm - self.fv) / self.gv, gm)
                elif self._dth_set:
                    th = self._dth
                    nk = a_raw - th[1] * vm
                    pk = th[0] * um + th[2] * gm + th[3]
                    dm = self._dm
                    dm[0] += nk * nk
                    dm[1] += nk
                    dm[2] += nk * pk
                    dm[3] += pk
                    dm[4] += pk * pk
                    dm[5] += 1.0
            self._pv, self._pu, self._pg = v, uu, gg
            self._have = True
        changed = False
        if onset:
            self._open_episode()
            changed = True
        elif not self.open:
            return False
        self.age += 1
        self._S += self._dt * yv
        self._T += self._dt
        z = yq - self._ya
        S, T = self._S, self._T
        m = self._m_add(S, T, z)
        if (self.age % self._dec == 0 or onset) and not pending:
            changed = self._estimate(m) or changed
        return changed

    def _m_add(self, S: float, T: float, z: float) -> list[float]:
        m = self._km
        m[0] += S * S
        m[1] += S * T
        m[2] += S
        m[3] += T * T
        m[4] += T
        m[5] += 1.0
        m[6] += S * z
        m[7] += T * z
        m[8] += z
        return m

    def _open_episode(self) -> None:
        ring = self._ring
        n = self._n
        # Anchor: the most recent cycle (before this one) whose residual was quiet.
        back = 1
        qg = self._quiet_gate
        while back < n - 1:
            j = (self._ri - 1 - back) % ring
            if -qg < self._rk[j] < qg:
                break
            back += 1
        j = (self._ri - 1 - back) % ring
        self._ya = self._ry[j]
        self._qa = self._rq[j]
        self._rho0 = self.gq / self.gv
        self._gq0, self._gv0 = self.gq, self.gv
        self.episodes += 1
        self.open = True
        self.age = 0
        self._fb = False
        self.scale_choice = 1
        # the plant's dynamics as learnt so far (frozen over the episode)
        self._dth_set = self._nl >= self.dyn_learn and self._solve_dyn()
        for k in range(6):
            self._dm[k] = 0.0
        m = self._km
        for k in range(9):
            m[k] = 0.0
        # the samples since the anchor (the current one is added by step)
        S = T = 0.0
        for b in range(back - 1, 0, -1):
            jj = (self._ri - 1 - b) % ring
            S += self._dt * self._rv[jj]
            T += self._dt
            self._m_add(S, T, self._ry[jj] - self._ya)
        self._S, self._T = S, T
        self.age = back - 1

    def _estimate(self, m: list[float]) -> bool:
        lr = self._lr
        eps = 1e-12
        sol = _solve3(m[0] + lr, m[1], m[2], m[3] + eps, m[4], m[5] + eps,
                      m[6] + lr * self._rho0, m[7], m[8])
        if sol is None:
            return False
        rho, c, jump = sol
        if not (math.isfinite(rho) and rho > 0.0):
            return self._fallback()
        self.rho = rho
        fv = -c / rho
        # Scale hypotheses: the velocity gain unchanged, or the position gain unchanged.
        s1 = self._gv0
        s2 = self._gq0 / rho
        s = s2 if self.scale_choice == 2 else s1
        dm = self._dm
        if self._dth_set and dm[5] >= self.dyn_min and abs(s2 - s1) > 1e-3 * s1:
            th_v = self._dth[1]
            # residual of hypothesis s: (n + th_v fv) / s - p, summed squares by moments
            smm = dm[0] + 2.0 * th_v * fv * dm[1] + th_v * th_v * fv * fv * dm[5]
            smp = dm[2] + th_v * fv * dm[3]
            spp = dm[4]
            j1 = smm / (s1 * s1) - 2.0 * smp / s1 + spp
            j2 = smm / (s2 * s2) - 2.0 * smp / s2 + spp
            # a clear win only (the learnt dynamics are not exact): else the choice holds
            if self.scale_choice == 2 and not j1 < self.dyn_ratio * j2:
                s = s2
            elif j2 < self.dyn_ratio * j1:
                s = s2
            self.scale_choice = 2 if s == s2 else 1
        gv = s
        gq = s * rho
        fq = self._ya + jump - gq * self._qa
        if not (self.gmin <= gq <= self.gmax and self.gmin <= gv <= self.gmax):
            return self._fallback()
        sg, sq, sv = self._snap
        if abs(gq - 1.0) <= sg and abs(gv - 1.0) <= sg and abs(fq) <= sq and abs(fv) <= sv:
            gq, fq, gv, fv = 1.0, 0.0, 1.0, 0.0
        self._fb = False
        changed = (gq, fq, gv, fv) != (self.gq, self.fq, self.gv, self.fv)
        self.gq, self.fq, self.gv, self.fv = gq, fq, gv, fv
        return changed

    def _fallback(self) -> bool:
        """The run-away guard: the raw sensors."""
        if not self._fb:
            self.fallbacks += 1
            self._fb = True
        changed = (self.gq, self.fq, self.gv, self.fv) != (1.0, 0.0, 1.0, 0.0)
        self.gq, self.fq, self.gv, self.fv = 1.0, 0.0, 1.0, 0.0
        return changed
