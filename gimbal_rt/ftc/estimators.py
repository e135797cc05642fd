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

__all__ = ["FaultRls", "FaultPinv", "FaultEstimator"]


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
