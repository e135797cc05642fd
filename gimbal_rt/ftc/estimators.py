"""Online estimation of a sensor's partial fault y = gamma x + f (thesis Eq 5.1-5.5, 5.9).

Owns the two estimators of (gamma, f) from pairs (x, y) = (fault-free estimate, faulty reading):
- :class:`FaultRls` (default, the thesis' final choice): recursive least squares with
  exponential forgetting (Eq 5.9: memory T0 = 1 / (1 - lambda) samples), written in information
  form with an information floor so that it cannot wind up when the axis does not move;
- :class:`FaultPinv`: the sliding-window Moore-Penrose solution of Eq 5.5 (window n + 1), kept
  for the comparison the thesis makes (Section 5.1) and nothing else.
Both take one sample per update and are scalar float code (no allocation). And
:class:`KinematicFault`, not in the thesis: both sensors of one axis from the raw readings alone
(q' = qd and the onset's continuity), no fault-free estimate needed, so no model either (see
its docstring). Must not know about observers, sensors or the controller.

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
    """Both sensors of one axis, (gamma_q, f_q, gamma_qd, f_qd), from kinematics only.

    What holds on every plant is q' = qd, and the velocity reading is a count difference over
    the cycle. From an onset (the caller's: the kinematic residual rose; anchor a = the last
    cycle whose residual was quiet or before it jumped, with raw position y_a, trusted position q_a,
    velocity v_a and acceleration a_a fitted on the trusted virtual sensor before it), the raw
    position increment z_k = y_q,k - y_a is regressed on the integrated raw velocity S_k =
    sum dt y_qd, the time T_k since the anchor and 1 (growing window: a fault is constant until
    the next change, which is a new onset):

        z_k = rho S_k + c T_k + J,   rho = gamma_q / gamma_qd,  f_qd = -c / rho

    and the onset's continuity (the true q does not jump) gives f_q = y_a + J - gamma_q q_a.
    One unknown is left, the common scale (gamma_q given rho), chosen in this order:

    - healthy: rho ~ 1, f_qd ~ 0 and y_a + J ~ q_a: the healthy sensor (1, 0, 1, 0);
    - onset while moving (|v_a| >= ``moving``): the position continuity over the first
      ``window`` cycles, z = gamma_q (v_a T + a_a T^2 / 2) + J, gives gamma_q itself; the
      hypotheses "velocity gain 1" (gamma_q = rho) or "position gain 1" (gamma_q = 1) are
      taken when within ``tol_cont`` of it, else that gamma_q (all four changed);
    - onset at rest: minimum-cardinality diagnosis between "velocity gain 1" (gamma_q = rho,
      f_q = y_a + J - rho q_a) and "position gain 1" (gamma_q = 1, f_q = y_a + J - q_a),
      counting the parameters off nominal beyond (``tol_gain``, ``tol_q``); on a tie the
      last-known position gain is kept (gamma_q as before the onset).

    Until the axis has moved enough for rho (``excitation``: the integrated velocity's spread
    not explained by T and 1, rad^2 x samples), rho stays near its last-known value (prior
    ``rho_info``) and gamma_q is the last-known one; for the first ``window`` cycles the
    virtual sensors are the continuity's extrapolation q_a + v_a T + a_a T^2 / 2, v_a + a_a T
    (no jump reaches the controller; at rest: the anchor itself).

    An estimate outside ``gamma_bounds`` falls back to the raw sensors (1, 0, 1, 0) for the
    rest of the episode (``fallbacks`` counts it); estimates within (``snap_gamma``,
    ``snap_q``, ``snap_qd``) of healthy are healthy. Scalar float code on preallocated moments
    and ring; O(1) per cycle except at an onset (one pass over the ring of ``ring`` cycles).
    """

    __slots__ = ("gq", "fq", "gv", "fv", "episodes", "fallbacks", "open", "age", "rho",
                 "choice", "identified", "_dt", "_ring", "_ry", "_rv", "_rk", "_rq", "_ri",
                 "_n", "_ya", "_qa", "_qh", "_va", "_aa", "_S", "_T", "_km", "_wm", "_gc", "_jc",
                 "_fvc", "_moving", "_gq0", "_gv0", "_rho0", "_lr", "_W", "_E", "_tg", "_tq",
                 "_tv", "_tc", "_th", "_sz", "_vmin", "gmin", "gmax", "_snap", "_dec", "_fb",
                 "_quiet_gate", "_prior")

    def __init__(self, dt: float, gamma_bounds: tuple[float, float] = (0.1, 10.0),
                 rho_info: float = 1e-6, ring: int = 512, window: int = 50,
                 prior: int = 250,
                 excitation: float = 4e-6, tol_gain: float = 0.01, tol_q: float = 5e-4,
                 tol_cont: float = 0.05, moving: float = 0.04, snap_gamma: float = 0.01,
                 snap_q: float = 5e-4, snap_qd: float = 0.01, decimation: int = 10,
                 quiet_gate: float = 1e-4, healthy_q: float = 0.012,
                 noise: float = 3e-5) -> None:
        lo, hi = gamma_bounds
        if not 0.0 < lo < 1.0 < hi:
            raise ValueError(f"ftc gamma bounds: expected 0 < lo < 1 < hi, got {gamma_bounds}")
        if not (dt > 0.0 and rho_info > 0.0 and ring >= 2 and 1 <= window < ring
                and excitation > 0.0 and decimation >= 1 and quiet_gate > 0.0
                and tol_gain > 0.0 and tol_q > 0.0 and tol_cont > 0.0 and moving > 0.0):
            raise ValueError("ftc kinematic estimator: expected positive settings")
        self._dt = float(dt)
        self.gmin, self.gmax = float(lo), float(hi)
        self._lr = float(rho_info)
        self._ring = int(ring)
        self._prior = int(prior)
        self._ry = [0.0] * ring
        self._rv = [0.0] * ring
        self._rk = [0.0] * ring
        self._rq = [0.0] * ring
        self._W = int(window)
        self._E = float(excitation)
        self._tg, self._tq, self._tc = float(tol_gain), float(tol_q), float(tol_cont)
        self._tv = float(snap_qd)
        self._vmin = float(moving)
        self._th = float(healthy_q)
        self._sz = float(noise)
        self._snap = (float(snap_gamma), float(snap_q), float(snap_qd))
        self._dec = int(decimation)
        self._quiet_gate = float(quiet_gate)
        self._km = [0.0] * 9
        self._wm = [0.0] * 8
        self.reset()

    def reset(self) -> None:
        self.gq = self.gv = 1.0
        self.fq = self.fv = 0.0
        self.episodes = self.fallbacks = 0
        self.open = False
        self.identified = False
        self.age = 0
        self.rho = 1.0
        self.choice = 0
        self._ri = self._n = 0
        self._ya = self._qa = self._qh = self._va = self._aa = self._S = self._T = 0.0
        self._gc = self._jc = self._fvc = 0.0
        self._moving = False
        self._gq0 = self._gv0 = self._rho0 = 1.0
        self._fb = False
        for i in range(9):
            self._km[i] = 0.0
        for i in range(8):
            self._wm[i] = 0.0

    def step(self, yq: float, yv: float, vq: float, kr: float, onset: bool,
             pending: bool = False) -> bool:
        """One cycle: raw readings, the virtual position ``vq`` under the current estimates,
        the kinematic residual ``kr`` under them; ``onset``: the caller says a change is to be
        explained (opens an episode anchored before the residual rose; a new onset within an
        episode re-anchors); ``pending``: a change may be starting, so the fit holds. Returns
        True when the estimates changed."""
        ring = self._ring
        i = self._ri
        self._ry[i] = yq
        self._rv[i] = yv
        self._rk[i] = kr
        self._rq[i] = vq
        self._ri = (i + 1) % ring
        if self._n < ring:
            self._n += 1
        if onset:
            self._open_episode()
        elif not self.open:
            return False
        self.age += 1
        self._advance(yq, yv)
        if pending and not onset:
            return False
        if self.age <= self._W:
            return self._hold(yq, yv)
        if self.age % self._dec == 0 or self.age == self._W + 1:
            return self._estimate()
        return False

    def _advance(self, yq: float, yv: float) -> None:
        """Add this cycle's sample to the episode's moments."""
        dt = self._dt
        self._S += dt * yv
        self._T += dt
        S, T = self._S, self._T
        z = yq - self._ya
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
        if self.age <= self._W:
            # the continuity window: z = gamma_q D + J, D the trusted extrapolation
            D = self._va * T + 0.5 * self._aa * T * T
            w = self._wm
            w[0] += D * D
            w[1] += D
            w[2] += 1.0
            w[3] += D * z
            w[4] += z
            w[5] = D
            w[6] = S
            w[7] = T

    def _open_episode(self) -> None:
        ring, n, ri = self._ring, self._n, self._ri
        # Anchor: the most recent cycle (before this one) whose residual was quiet.
        # A jump of the residual from one cycle to the next marks the onset as well: before
        # it the residual may be non-zero (the previous fault's estimate while it converged).
        back = 1
        qg = self._quiet_gate
        jg = 10.0 * qg
        while back < n - 1:
            j = (ri - 1 - back) % ring
            d = self._rk[(j + 1) % ring] - self._rk[j]
            if -qg < self._rk[j] < qg or d > jg or d < -jg:
                break
            back += 1
        ja = (ri - 1 - back) % ring
        # The trusted motion at the anchor: q_a + v_a t + a_a t^2 / 2 fitted on the virtual
        # sensor over the cycles before it (least squares, t <= 0).
        p = min(self._prior, n - back - 1)
        s1 = st = stt = sttt = stttt = sy = sty = stty = 0.0
        dt = self._dt
        for b in range(p):
            j = (ja - b) % ring
            t = -b * dt
            y = self._rq[j] - self._rq[ja]
            t2 = t * t
            s1 += 1.0
            st += t
            stt += t2
            sttt += t2 * t
            stttt += t2 * t2
            sy += y
            sty += t * y
            stty += t2 * y
        sol = _solve3(s1, st, 0.5 * stt, stt, 0.5 * sttt, 0.25 * stttt, sy, sty, 0.5 * stty) \
            if p >= 8 else None
        if sol is not None and all(math.isfinite(x) for x in sol):
            q0, va, aa = sol
        else:
            q0, va, aa = 0.0, 0.0, 0.0
        self._ya = self._ry[ja]
        self._qa = self._rq[ja] + q0
        self._qh = self._rq[ja]
        self._va, self._aa = va, aa
        self._moving = va > self._vmin or va < -self._vmin
        self._gq0, self._gv0 = self.gq, self.gv
        self._rho0 = self.gq / self.gv
        self.rho = self._rho0
        self.episodes += 1
        self.open = True
        self.identified = False
        self._fb = False
        self.choice = 0
        self._gc = self._jc = self._fvc = 0.0
        for k in range(9):
            self._km[k] = 0.0
        for k in range(8):
            self._wm[k] = 0.0
        self._S = self._T = 0.0
        # the samples since the anchor (the current one is added by step)
        self.age = 0
        for b in range(back - 1, 0, -1):
            jj = (ri - 1 - b) % ring
            self.age += 1
            self._advance(self._ry[jj], self._rv[jj])

    def _set(self, gq: float, fq: float, gv: float, fv: float) -> bool:
        changed = (gq, fq, gv, fv) != (self.gq, self.fq, self.gv, self.fv)
        self.gq, self.fq, self.gv, self.fv = gq, fq, gv, fv
        return changed

    def _hold(self, yq: float, yv: float) -> bool:
        """The first ``window`` cycles: the virtual sensors are the trusted extrapolation at
        the last-known gains (no jump reaches the controller)."""
        T = self._T
        D = self._va * T + 0.5 * self._aa * T * T
        gq, gv = self._gq0, self._gv0
        # from the last virtual position the controller saw (the smooth fit's intercept
        # differs from it by up to a count: a step the P term would turn into a kick)
        fq = yq - gq * (self._qh + D)
        # the velocity too (a wrong velocity gain in the loop would change the D term's gain
        # and the plant's course, which the continuity window measures)
        fv = yv - gv * (self._va + self._aa * T)
        if self.age == self._W and self._moving:
            w = self._wm
            det = w[0] * w[2] - w[1] * w[1]
            if det > 0.0 and w[0] > 0.0:
                self._gc = (w[2] * w[3] - w[1] * w[4]) / det
                self._jc = (w[0] * w[4] - w[1] * w[3]) / det
                if self._gc > 0.0:
                    # velocity gain as last known until rho is identified
                    self._fvc = (w[6] - gv * w[5]) / w[7]
                else:
                    self._gc = 0.0
        return self._set(gq, fq, gv, fv)

    def _estimate(self) -> bool:
        m = self._km
        lr = self._lr
        eps = 1e-12
        # excitation of rho: the spread of S not explained by T and 1 (Schur complement)
        d2 = m[3] * m[5] - m[4] * m[4]
        d3 = (m[0] * d2 - m[1] * (m[1] * m[5] - m[4] * m[2])
              + m[2] * (m[1] * m[4] - m[3] * m[2]))
        exc = d3 / d2 if d2 > 0.0 else 0.0
        if exc >= self._E and not self.identified:
            self.identified = True
        if self.identified:
            sol = _solve3(m[0] + lr, m[1], m[2], m[3] + eps, m[4], m[5] + eps,
                          m[6] + lr * self._rho0, m[7], m[8])
        else:
            # rho as last known until the axis has moved: z - rho0 S = c T + J
            r0 = self._rho0
            d2e = (m[3] + eps) * (m[5] + eps) - m[4] * m[4]
            b1, b2 = m[7] - r0 * m[1], m[8] - r0 * m[2]
            sol = (r0, ((m[5] + eps) * b1 - m[4] * b2) / d2e,
                   ((m[3] + eps) * b2 - m[4] * b1) / d2e) if d2e > 0.0 else None
        if sol is None:
            return False
        rho, c, jump = sol
        if not (math.isfinite(rho) and rho > 0.0 and math.isfinite(c) and math.isfinite(jump)):
            return self._fallback()
        y0 = self._ya + jump
        qa = self._qa
        fv = -c / rho
        tg, tq = self._tg, self._tq
        if self._gc > 0.0 and not self.identified:
            # moving onset: the position continuity's gain, the velocity gain as last known
            gq = self._gc
            gv = self._gv0
            self.rho = gq / gv
            return self._finish(gq, self._ya + self._jc - gq * qa, gv, self._fvc, 3)
        self.rho = rho
        th = self._th
        # beyond noise: the rho fit's own uncertainty (3 sigma) widens the tolerances
        drho = 3.0 * self._sz / math.sqrt(exc) if exc > 0.0 else 1.0
        tg = tg if tg > drho else drho
        if (-self._tv <= fv <= self._tv and -th <= y0 - qa <= th and (
                (self.identified and -tg <= rho - 1.0 <= tg) or (
                not self.identified and self._gc == 0.0))):
            return self._finish(1.0, 0.0, 1.0, 0.0, 4)
        if not self.identified:
            gq, choice = self._gq0, 0
        elif self._gc > 0.0:
            ga, gb, gc = rho, 1.0, self._gc
            da, db = abs(gc - ga), abs(gc - gb)
            if da <= db and da <= self._tc * ga:
                gq, choice = ga, 1
            elif db <= self._tc:
                gq, choice = gb, 2
            else:
                gq, choice = gc, 3
        else:
            na = (abs(rho - 1.0) > tg) + (abs(y0 - rho * qa) > tq + drho * abs(qa))
            nb = (abs(1.0 / rho - 1.0) > tg) + (abs(y0 - qa) > tq)
            if na < nb:
                gq, choice = rho, 1
            elif nb < na:
                gq, choice = 1.0, 2
            else:
                gq, choice = self._gq0, 5
        return self._finish(gq, y0 - gq * qa, gq / rho, fv, choice)

    def _finish(self, gq: float, fq: float, gv: float, fv: float, choice: int) -> bool:
        if not (self.gmin <= gq <= self.gmax and self.gmin <= gv <= self.gmax):
            return self._fallback()
        sg, sq, sv = self._snap
        if abs(gq - 1.0) <= sg and abs(gv - 1.0) <= sg and abs(fq) <= sq and abs(fv) <= sv:
            gq, fq, gv, fv = 1.0, 0.0, 1.0, 0.0
        self._fb = False
        self.choice = choice
        return self._set(gq, fq, gv, fv)

    def _fallback(self) -> bool:
        """The run-away guard: the raw sensors."""
        if not self._fb:
            self.fallbacks += 1
            self._fb = True
        return self._set(1.0, 0.0, 1.0, 0.0)
