"""The fit: a recorded excitation to identified base parameters, friction and a parameter file.

Owns :func:`filtered` and :func:`samples` (the recording to filtered states, accelerations
and the torque that acted, offline and zero-phase; every cycle, and the rows fitted),
:func:`fit` (weighted least squares on the base parameters of gimbal_rt.model.regressor and
per-axis viscous and Coulomb friction, standard errors from the residual covariance,
identifiability warnings, a breakaway estimate of the static friction),
:func:`physical_params` (physical parameters consistent with the identified base ones, the
nearest to the nominal), :func:`link3_on_axis` (the set a controller can be designed on) and
:func:`report` / :func:`params_comment`. Must not move anything
or read files (gimbal_rt.identify.cli).

Timing of the samples (docs/design.md "One cycle"): ``q_meas`` of cycle k is the state at
SYNC k; the torque computed in cycle k acts over [t_{k+1}, t_{k+2}]. At t_k the second
central difference of the position is the triangle-weighted mean of the acceleration over
[t_{k-1}, t_{k+1}], and the same weighting of the held torques is (tau_{k-2} + tau_{k-1})/2:
that pair is what is fitted, both through the same zero-phase low-pass (Butterworth,
``filtfilt``), so filtering changes neither side's phase. A row of axis i is used only while
that joint moves faster than ``min_speed`` throughout the filter's reach: at rest the
friction torque is whatever stiction holds, and near a stop the Stribeck hump and the stop's
impulse are not in the regressor (the other joints' rows stay valid: the impulse acts on
the stopping joint alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.ndimage
import scipy.optimize
import scipy.signal
from numpy.typing import NDArray

from gimbal_rt.identify.excitation import REST_SPEED, Recording, Segment
from gimbal_rt.model import regressor as rg
from gimbal_rt.model.params import (
    STRIBECK_VELOCITY,
    FrictionParams,
    GimbalParams,
    LinkParams,
    with_friction,
)

__all__ = ["FitConfig", "Samples", "Filtered", "FitResult", "filtered", "samples", "fit",
           "physical_params", "link3_on_axis", "AXIS_SIGMAS", "AXIS_FLOOR", "report",
           "params_comment"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FitConfig:
    """``cutoff``: the low-pass (Hz); ``min_speed``: a joint's row is used only above this
    speed (rad/s); ``decimate``: every n-th filtered sample is fitted (the filter makes
    neighbours dependent); ``warn_rel``: a quantity whose standard error exceeds this
    fraction of its value is reported as not identified; ``warn_cond``: likewise the
    condition number of the scaled regressor."""

    cutoff: float = 25.0
    order: int = 4
    min_speed: float = 0.1
    decimate: int = 10
    edge: int = 200
    warn_rel: float = 0.05
    warn_cond: float = 1e4
    holdout_fraction: float = 0.15

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cutoff) and self.cutoff > 0.0):
            raise ValueError(f"cutoff: must be > 0 Hz, got {self.cutoff}")
        if not (math.isfinite(self.min_speed) and self.min_speed >= 0.0):
            raise ValueError(f"min_speed: must be >= 0, got {self.min_speed}")
        if self.decimate < 1 or self.order < 1 or self.edge < 0:
            raise ValueError("decimate, order: must be >= 1; edge: >= 0")
        if not 0.0 < self.holdout_fraction < 0.5:
            raise ValueError("holdout_fraction: must be in (0, 0.5)")


@dataclass
class Samples:
    """Filtered states and torque at the fitted instants, with per-row validity."""

    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    tau: FloatArray
    valid: NDArray[np.bool_]  # (n, 3): the row of this axis is used
    fit: NDArray[np.bool_]  # (n,): in the fit (else held out)


def _segments_mask(n: int, segments: list[Segment], want_fit: bool) -> NDArray[np.bool_]:
    m = np.zeros(n, dtype=bool)
    for s in segments:
        if s.fit == want_fit and s.kind != "hold":
            m[max(0, s.start):min(n, s.end)] = True
    return m


@dataclass
class Filtered:
    """The recording's longest finite stretch, from cycle ``first`` on, zero-phase filtered:
    states, accelerations and the torque that acted at each t_k (the module docstring);
    ``bad``: cycles bridged over a gap."""

    first: int
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    tau: FloatArray
    bad: NDArray[np.bool_]


def filtered(rec: Recording, cfg: FitConfig = FitConfig()) -> Filtered:
    """Every cycle of the recording's finite stretch as the fit sees it (see :func:`samples`,
    which picks its rows from these)."""
    good = np.all(np.isfinite(rec.q_meas), axis=1) & np.all(np.isfinite(rec.tau), axis=1)
    if not good.any():
        raise ValueError("the recording holds no usable cycles")
    # the longest run of finite cycles (a stop's tail or gaps cut off)
    last = int(np.flatnonzero(good)[-1]) + 1
    first = int(np.flatnonzero(good)[0])
    q = rec.q_meas[first:last].copy()
    tau = rec.tau[first:last].copy()
    bad = ~np.all(np.isfinite(q), axis=1) | ~np.all(np.isfinite(tau), axis=1)
    q[bad] = np.nan
    q = _fill(q)
    tau = np.nan_to_num(tau)
    dt = rec.dt
    u = np.zeros_like(tau)
    u[2:] = 0.5 * (tau[:-2] + tau[1:-1])  # the held torques' weighting at t_k
    b, a = scipy.signal.butter(cfg.order, cfg.cutoff, fs=1.0 / dt)
    qf = scipy.signal.filtfilt(b, a, q, axis=0)
    uf = scipy.signal.filtfilt(b, a, u, axis=0)
    qd = np.zeros_like(qf)
    qdd = np.zeros_like(qf)
    qd[1:-1] = (qf[2:] - qf[:-2]) / (2.0 * dt)
    qdd[1:-1] = (qf[2:] - 2.0 * qf[1:-1] + qf[:-2]) / dt**2
    return Filtered(first, qf, qd, qdd, uf, bad)


def samples(rec: Recording, cfg: FitConfig = FitConfig()) -> Samples:
    """The recording as fit samples (see the module docstring); ValueError if too short."""
    n = rec.cycles
    good = np.all(np.isfinite(rec.q_meas), axis=1) & np.all(np.isfinite(rec.tau), axis=1)
    if n < 4 * cfg.edge + 100 or good.sum() < n // 2:
        raise ValueError(f"the recording holds {int(good.sum())} usable cycles: too few to fit")
    f = filtered(rec, cfg)
    first, qf, qd, qdd, uf, bad = f.first, f.q, f.qd, f.qdd, f.tau, f.bad
    dt = rec.dt
    m = len(qf)
    reach = max(3, int(round(1.0 / (cfg.cutoff * dt))))  # the filter's reach, samples
    moving = scipy.ndimage.minimum_filter1d(np.abs(qd), size=2 * reach + 1, axis=0)
    valid = moving >= max(cfg.min_speed, REST_SPEED)
    inside = np.zeros(m, dtype=bool)
    inside[cfg.edge:m - cfg.edge] = True
    bad_near = scipy.ndimage.maximum_filter1d(bad.astype(np.uint8), size=2 * reach + 1) > 0
    inside &= ~bad_near
    segs = [Segment(s.kind, s.start - first, s.end - first, s.axis, s.speed, s.fit)
            for s in rec.segments]
    fit_m = _segments_mask(m, segs, True)
    hold_m = _segments_mask(m, segs, False)
    if not hold_m.any():  # a log without segments: the last part is held out
        cut = int(m * (1.0 - cfg.holdout_fraction))
        fit_m = np.zeros(m, dtype=bool)
        fit_m[:cut] = True
        hold_m = ~fit_m
    keep = inside & (fit_m | hold_m)
    keep[np.arange(m) % cfg.decimate != 0] = False
    idx = np.flatnonzero(keep)
    return Samples(qf[idx], qd[idx], qdd[idx], uf[idx], valid[idx], fit_m[idx])


def _fill(x: FloatArray) -> FloatArray:
    """Gaps (NaN) linearly bridged per column, so the filter can run over them."""
    out = x.copy()
    t = np.arange(len(x))
    for i in range(x.shape[1]):
        ok = np.isfinite(x[:, i])
        out[:, i] = np.interp(t, t[ok], x[ok, i])
    return out


@dataclass
class FitResult:
    """The identified base parameters (``theta``, ``se``: standard errors), the nominal's,
    their names, residuals, held-out prediction errors, static friction estimates, and the
    warnings for what the data did not make identifiable."""

    base: rg.BaseMap
    theta: FloatArray
    se: FloatArray
    nominal: FloatArray
    names: list[str]
    rms_fit: FloatArray  # per axis, N m
    rms_holdout_nominal: FloatArray
    rms_holdout_identified: FloatArray
    static: FloatArray  # breakaway torque per axis, N m (NaN: not seen)
    condition: float
    rows: int
    warnings: list[str] = field(default_factory=list)

    def friction(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(viscous, its se, Coulomb, its se) per axis."""
        ix = {rg.NAMES[j]: r for r, j in enumerate(self.base.independent)}
        fv = np.array([self.theta[ix[f"fv{i}"]] for i in (1, 2, 3)])
        sv = np.array([self.se[ix[f"fv{i}"]] for i in (1, 2, 3)])
        fc = np.array([self.theta[ix[f"fc{i}"]] for i in (1, 2, 3)])
        sc = np.array([self.se[ix[f"fc{i}"]] for i in (1, 2, 3)])
        return fv, sv, fc, sc


def _rows(s: Samples, mask: NDArray[np.bool_], base: rg.BaseMap, gravity: float
          ) -> tuple[FloatArray, FloatArray, NDArray[np.int_]]:
    """(stacked base regressor rows, torques, axis of each row) of the valid rows in mask."""
    y = base.columns(rg.regressor(s.q[mask], s.qd[mask], s.qdd[mask], gravity))
    v = s.valid[mask]
    axis = np.broadcast_to(np.arange(3), v.shape)
    return y[v], s.tau[mask][v], axis[v]


def fit(s: Samples, nominal: GimbalParams, cfg: FitConfig = FitConfig(),
        rec: Recording | None = None) -> FitResult:
    """Weighted least squares of the base parameters on the fit samples (weights: 1/sigma^2
    per axis from a first, unweighted pass); ValueError if the rows do not determine them."""
    base = rg.base_map(nominal.gravity)
    a, t, axis = _rows(s, s.fit, base, nominal.gravity)
    nb = base.size
    if len(t) < 3 * nb:
        raise ValueError(f"only {len(t)} usable rows for {nb} base parameters: the excitation "
                         "did not move the joints enough")
    scale = np.linalg.norm(a, axis=0)
    if np.any(scale == 0.0):
        missing = [rg.NAMES[base.independent[j]] for j in np.flatnonzero(scale == 0.0)]
        raise ValueError(f"the data do not excite {', '.join(missing)}")
    theta = np.linalg.lstsq(a / scale, t, rcond=None)[0] / scale
    r = t - a @ theta
    sigma = np.array([math.sqrt(np.mean(r[axis == i] ** 2)) if np.any(axis == i) else 1.0
                      for i in range(3)])
    sigma = np.maximum(sigma, 1e-9)
    w = 1.0 / sigma[axis]
    aw = a * w[:, None] / scale
    tw = t * w
    sol, *_ = np.linalg.lstsq(aw, tw, rcond=None)
    theta = sol / scale
    rw = tw - aw @ sol
    dof = max(1, len(tw) - nb)
    s2 = float(rw @ rw) / dof
    sv = np.linalg.svd(aw, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    cov = s2 * np.linalg.pinv(aw.T @ aw) / np.outer(scale, scale)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    r = t - a @ theta
    rms_fit = np.array([math.sqrt(np.mean(r[axis == i] ** 2)) if np.any(axis == i) else math.nan
                        for i in range(3)])
    nom = base.base(rg.parameters(nominal))
    names = base.names()
    warnings = []
    if cond > cfg.warn_cond:
        warnings.append(f"the scaled regressor's condition number is {cond:.3g} "
                        f"(> {cfg.warn_cond:g}): the excitation barely separates some base "
                        "parameters")
    # a parameter's size that would move the torque by 1 % of its rms: below it, a value
    # and its error are both immaterial to the model (a zero product of inertia, say)
    col_rms = np.sqrt(np.mean(a**2, axis=0))
    floor = 0.01 * math.sqrt(float(np.mean(t**2))) / np.maximum(col_rms, 1e-300)
    for j in range(nb):
        ref = max(abs(theta[j]), abs(nom[j]), floor[j])
        if se[j] > cfg.warn_rel * ref and not names[j].startswith("fc"):
            warnings.append(f"{names[j]} not identified: {theta[j]:.4g} +- {se[j]:.2g} "
                            f"(std error {100 * se[j] / ref:.0f} % of its size)")
    fv, sv_, fc, sc = _friction(base, theta, se)
    for i in range(3):
        if sc[i] > max(0.005, cfg.warn_rel * abs(fc[i])):
            warnings.append(f"fc{i + 1} not identified: {fc[i]:.4g} +- {sc[i]:.2g} N m")
    # held-out prediction
    hold = ~s.fit
    rms_n = np.full(3, math.nan)
    rms_i = np.full(3, math.nan)
    if np.any(hold):
        ah, th, axh = _rows(s, hold, base, nominal.gravity)
        rn = th - ah @ nom
        ri = th - ah @ theta
        for i in range(3):
            sel = axh == i
            if np.any(sel):
                rms_n[i] = math.sqrt(np.mean(rn[sel] ** 2))
                rms_i[i] = math.sqrt(np.mean(ri[sel] ** 2))
    static = breakaway(rec, base, theta, nominal.gravity) if rec is not None else \
        np.full(3, math.nan)
    return FitResult(base, theta, se, nom, names, rms_fit, rms_n, rms_i, static, cond,
                     len(t), warnings)


def _friction(base: rg.BaseMap, theta: FloatArray, se: FloatArray
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    ix = {rg.NAMES[j]: r for r, j in enumerate(base.independent)}
    get = [[ix[f"{n}{i}"] for i in (1, 2, 3)] for n in ("fv", "fc")]
    return theta[get[0]], se[get[0]], theta[get[1]], se[get[1]]


#: A joint counts as moving at its first motor-encoder count (rad/s; one count per cycle is
#: 0.0157 rad/s, the velocity noise 0.001 rad/s), as stuck below half a count per cycle.
BREAKAWAY_SPEED = 0.012
STUCK_SPEED = 0.008
#: Cycles a joint must have been stuck for before a breakaway counts, and the cycles after
#: its first count over which its start is traced back.
STUCK_CYCLES = 50
TRACE_CYCLES = 40


def _start_residual(z: FloatArray, t: FloatArray, d: FloatArray) -> FloatArray:
    """Distance from rest A (t - t0)^2 + C (t - t0)^3 (z = t0, A, C) minus the measured."""
    tau = np.maximum(t - z[0], 0.0)
    return np.asarray(z[1] * tau**2 + z[2] * tau**3 - d)


def breakaway(rec: Recording, base: rg.BaseMap, theta: FloatArray, gravity: float
              ) -> FloatArray:
    """Per axis the median, over the sweeps that start from a stuck joint, of the torque
    beyond the identified rigid model (gravity) that acted when the joint broke away; NaN
    where no sweep starts from rest. The start t0 is traced back from the first counts:
    moving off from rest, the distance grows as A (t - t0)^2 (the torque beyond friction at
    the start) + C (t - t0)^3 (the loop's torque still rising), fitted from the zero of
    sqrt(distance)'s line as first guess."""
    out = np.full(3, math.nan)
    est: list[list[float]] = [[], [], []]
    rigid = np.array(theta, dtype=float)
    ix = {rg.NAMES[j]: r for r, j in enumerate(base.independent)}
    for name in ("fv1", "fv2", "fv3", "fc1", "fc2", "fc3"):
        rigid[ix[name]] = 0.0
    dt = rec.dt
    for seg in rec.segments:
        if seg.kind != "sweep" or seg.start < STUCK_CYCLES + 3 or seg.end > rec.cycles:
            continue
        i = seg.axis
        v = np.abs(rec.qd_meas[:, i])
        moved = np.flatnonzero(v[seg.start:seg.end] > BREAKAWAY_SPEED)
        if len(moved) == 0:
            continue
        kb = seg.start + int(moved[0])
        if kb < STUCK_CYCLES + 3 or kb + TRACE_CYCLES > rec.cycles or np.any(
                v[kb - STUCK_CYCLES:kb] > STUCK_SPEED):
            continue  # not stuck before: no breakaway to see
        d = np.abs(np.cumsum(rec.qd_meas[kb - 1:kb + TRACE_CYCLES, i]) * dt)
        t = np.arange(kb - 1, kb + TRACE_CYCLES) * dt
        keep = d > 0.0
        if keep.sum() < 5:
            continue
        slope, icpt = np.polyfit(t[keep], np.sqrt(d[keep]), 1)
        if not slope > 0.0:
            continue
        t0 = min(max(-icpt / slope, (kb - STUCK_CYCLES) * dt), kb * dt)
        # the net torque after breakaway also grows with time (the loop's ramp): d is
        # A (t - t0)^2 + C (t - t0)^3; the square-root line above is its first guess
        z = scipy.optimize.least_squares(
            _start_residual, [t0, slope**2, 0.0], args=(t, d),
            bounds=([(kb - STUCK_CYCLES) * dt, 0.0, 0.0], [kb * dt, np.inf, np.inf])).x
        t0 = float(z[0])
        j0 = int(math.floor(t0 / dt + 1e-9))
        q = rec.q_meas[j0:j0 + 1]
        g = base.columns(rg.regressor(q, np.zeros((1, 3)), np.zeros((1, 3)), gravity))[0] @ rigid
        acting = rec.tau[j0 - 1, i]  # computed in j0 - 1, held over [t_j0, t_j0+1]
        est[i].append(abs(acting - g[i]))
    for i in range(3):
        if est[i]:
            out[i] = float(np.median(est[i]))
    return out


# ------------------------------------------------------------------ base -> physical
def _physical(link: LinkParams) -> bool:
    """What load_params accepts: positive definite, triangle inequalities of the diagonal."""
    d = (link.ixx, link.iyy, link.izz)
    return (min(d) > 0.0 and link.ixx * link.izz - link.ixz**2 > 0.0
            and all(d[i] <= d[(i + 1) % 3] + d[(i + 2) % 3] for i in range(3)))


_LINK_FIELDS = ("mass", "cx", "cy", "cz", "ixx", "iyy", "izz", "ixz")


def _vector(p: GimbalParams) -> FloatArray:
    return np.array([x for link in p.links for x in
                     (link.mass, *link.com, link.ixx, link.iyy, link.izz, link.ixz)])


def _links(x: FloatArray) -> tuple[LinkParams, LinkParams, LinkParams]:
    links = [LinkParams(float(x[8 * i]), (float(x[8 * i + 1]), float(x[8 * i + 2]),
                                           float(x[8 * i + 3])),
                        float(x[8 * i + 4]), float(x[8 * i + 5]), float(x[8 * i + 6]),
                        float(x[8 * i + 7])) for i in range(3)]
    return links[0], links[1], links[2]


def _std(x: FloatArray) -> FloatArray:
    out = np.empty(27)
    for i in range(3):
        m, cx, cy, cz, ixx, iyy, izz, ixz = x[8 * i:8 * i + 8]
        cc = cx * cx + cy * cy + cz * cz
        out[9 * i:9 * i + 9] = (ixx + m * (cc - cx * cx), -m * cx * cy, -ixz - m * cx * cz,
                                iyy + m * (cc - cy * cy), -m * cy * cz, izz + m * (cc - cz * cz),
                                m * cx, m * cy, m * cz)
    return out


# Each link's inertia through the second moments of its mass about the centre of mass,
# S = tr(I)/2 E - I, which is positive semi-definite exactly when I is physical: with
# S = [[l1^2, 0, l1 l2], [0, l4^2, 0], [l1 l2, 0, l2^2 + l3^2]] (a Cholesky factor), every
# w = (sqrt m, c, l1..l4) is a physical link, so the fit below needs no constraints.
def _to_w(x: FloatArray) -> FloatArray:
    w = np.array(x, dtype=float)
    for i in range(3):
        w[8 * i] = math.sqrt(max(x[8 * i], 0.0))
        ixx, iyy, izz, ixz = x[8 * i + 4:8 * i + 8]
        tiny = 1e-9 * max(ixx, iyy, izz)
        sxx = max((iyy + izz - ixx) / 2, tiny)
        syy = max((ixx + izz - iyy) / 2, tiny)
        szz = max((ixx + iyy - izz) / 2, tiny)
        l1 = math.sqrt(sxx)
        l2 = ixz / l1
        l3 = math.sqrt(max(szz - l2 * l2, tiny))
        w[8 * i + 4:8 * i + 8] = (l1, l2, l3, math.sqrt(syy))
    return w


def _from_w(w: FloatArray) -> FloatArray:
    x = np.array(w, dtype=float)
    for i in range(3):
        x[8 * i] = w[8 * i] ** 2
        l1, l2, l3, l4 = w[8 * i + 4:8 * i + 8]
        x[8 * i + 4:8 * i + 8] = (l4 * l4 + l2 * l2 + l3 * l3, l1 * l1 + l2 * l2 + l3 * l3,
                                  l1 * l1 + l4 * l4, l1 * l2)
    return x


def _from_w_jac(w: FloatArray) -> FloatArray:
    j = np.eye(24)
    for i in range(3):
        j[8 * i, 8 * i] = 2.0 * w[8 * i]
        l1, l2, l3, l4 = w[8 * i + 4:8 * i + 8]
        j[8 * i + 4:8 * i + 8, 8 * i + 4:8 * i + 8] = [
            [0.0, 2 * l2, 2 * l3, 2 * l4], [2 * l1, 2 * l2, 2 * l3, 0.0],
            [2 * l1, 0.0, 0.0, 2 * l4], [l2, l1, 0.0, 0.0]]
    return j


def _std_jac(x: FloatArray) -> FloatArray:
    """d _std / dx (27 x 24), block diagonal per link."""
    out = np.zeros((27, 24))
    for i in range(3):
        m, cx, cy, cz = x[8 * i:8 * i + 4]
        out[9 * i:9 * i + 9, 8 * i:8 * i + 8] = [
            [cy * cy + cz * cz, 0.0, 2 * m * cy, 2 * m * cz, 1, 0, 0, 0],
            [-cx * cy, -m * cy, -m * cx, 0.0, 0, 0, 0, 0],
            [-cx * cz, -m * cz, 0.0, -m * cx, 0, 0, 0, -1],
            [cx * cx + cz * cz, 2 * m * cx, 0.0, 2 * m * cz, 0, 1, 0, 0],
            [-cy * cz, 0.0, -m * cz, -m * cy, 0, 0, 0, 0],
            [cx * cx + cy * cy, 2 * m * cx, 2 * m * cy, 0.0, 0, 0, 1, 0],
            [cx, m, 0.0, 0.0, 0, 0, 0, 0],
            [cy, 0.0, m, 0.0, 0, 0, 0, 0],
            [cz, 0.0, 0.0, m, 0, 0, 0, 0],
        ]
    return out


def physical_params(result: FitResult, nominal: GimbalParams,
                    stribeck: tuple[float, float, float] | None = None
                    ) -> tuple[GimbalParams, float]:
    """A full parameter set whose base parameters are the identified ones, the nearest to
    ``nominal`` (relative change of each physical parameter, least squares), with masses and
    inertias physical (positive, positive definite, triangle inequalities); friction from the
    fit (Coulomb clipped at 0, static the breakaway estimate, at least the Coulomb), Stribeck
    velocity ``stribeck`` (not identified: the nominal's or the default). Returns it and the
    largest mismatch of its base parameters (relative to the largest base parameter)."""
    base = result.base
    rigid_rows = [r for r, j in enumerate(base.independent) if j < rg.N_STD]
    e = base.e[rigid_rows, :rg.N_STD]
    target = result.theta[rigid_rows]
    # each base parameter matched within its own standard error (a noise-level one, which no
    # physical set may reproduce exactly, e.g. lxy3 = -m3 cx3 cy3, only that well)
    tol = np.maximum(result.se[rigid_rows], 1e-6 * float(np.max(np.abs(target))))
    x0 = _vector(nominal)
    scale = np.array([max(abs(v), s) for v, s in
                      zip(x0, [0.0, 0.05, 0.05, 0.05, 1e-4, 1e-4, 1e-4, 1e-4] * 3, strict=True)])
    w0 = _to_w(x0)

    def resid(w: FloatArray) -> FloatArray:
        x = _from_w(w)
        return np.concatenate([(e @ _std(x) - target) / tol, (x - x0) / scale])

    def jac(w: FloatArray) -> FloatArray:
        jx = _from_w_jac(w)
        return np.vstack([(e @ _std_jac(_from_w(w)) @ jx) / tol[:, None],
                          jx / scale[:, None]])

    w = scipy.optimize.least_squares(resid, w0, jac=jac, method="lm", x_scale="jac",
                                     xtol=1e-12, ftol=1e-12, max_nfev=400).x
    x = _from_w(w)
    if not all(_physical(link) for link in _links(x)) or np.any(x[0::8] < 0.05 * x0[0::8]):
        raise ValueError("no physical parameter set matches the identified base parameters")
    mismatch = float(np.max(np.abs(e @ _std(x) - target)) / np.max(np.abs(target)))
    links = _links(x)
    fv, _, fc, _ = result.friction()
    fc = np.maximum(fc, 0.0)
    fv = np.maximum(fv, 0.0)
    st = np.where(np.isfinite(result.static), result.static, fc)
    st = np.maximum(st, fc)
    vs = stribeck if stribeck is not None else (STRIBECK_VELOCITY,) * 3
    fric = FrictionParams((float(fv[0]), float(fv[1]), float(fv[2])),
                          (float(fc[0]), float(fc[1]), float(fc[2])),
                          (float(st[0]), float(st[1]), float(st[2])), vs)
    rigid = GimbalParams(links[0], links[1], links[2], viscous=nominal.viscous,
                         gravity=nominal.gravity)
    return with_friction(rigid, fric), mismatch


#: Link 3's identified first moments off its axis (mx3, my3) count as zero within this many
#: standard errors of it, or below AXIS_FLOOR (kg m: 1 mN m of gravity torque at most).
AXIS_SIGMAS = 3.0
AXIS_FLOOR = 1e-4


def link3_on_axis(params: GimbalParams, result: FitResult) -> GimbalParams:
    """``params`` with link 3's centre of mass on its axis (its x and y put to 0), the form the
    controller's model needs (gimbal_rt.model.control: the LPV embedding of Eq 3.10), when the
    fit does not tell them from zero (:data:`AXIS_SIGMAS`, :data:`AXIS_FLOOR`): a physical set
    fitted to noise has them of the order of their standard errors. ValueError naming the
    first moment the data says is off the axis."""
    ix = {n: r for r, n in enumerate(result.names)}
    for name in ("mx3", "my3"):
        if name not in ix:
            continue  # not a base parameter of its own: nothing measured it
        v, se = float(result.theta[ix[name]]), float(result.se[ix[name]])
        if abs(v) > max(AXIS_SIGMAS * se, AXIS_FLOOR):
            raise ValueError(f"identified {name} = {v:.3g} +- {se:.2g} kg m: link 3's centre of "
                             "mass is off its axis, and the controller's model (Eq 3.10) needs "
                             "it on")
    l3 = params.link3
    return replace(params, link3=replace(l3, com=(0.0, 0.0, l3.com[2])))


# ------------------------------------------------------------------ reporting
def report(result: FitResult) -> str:
    """The table: each identified quantity with its standard error, then the residuals and
    the held-out torque prediction error of the nominal and the identified model."""
    lines = [f"{'quantity':<28} {'nominal':>11} {'identified':>11} {'std err':>9}"]
    for name, n, v, s in zip(result.names, result.nominal, result.theta, result.se,
                             strict=True):
        lines.append(f"{name:<28} {n:>11.5g} {v:>11.5g} {s:>9.2g}")
    for i in range(3):
        st = result.static[i]
        lines.append(f"{f'static (breakaway) {i + 1}':<28} {'':>11} "
                     f"{'-' if not math.isfinite(st) else f'{st:.4g}':>11} {'':>9}")
    lines.append(f"rows fitted {result.rows}, scaled condition number {result.condition:.3g}")
    lines.append("torque residual rms (N m), fit:      " + _three(result.rms_fit))
    lines.append("held-out prediction rms, nominal:    " + _three(result.rms_holdout_nominal))
    lines.append("held-out prediction rms, identified: "
                 + _three(result.rms_holdout_identified))
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)


def _three(v: FloatArray) -> str:
    return "  ".join("-" if not math.isfinite(x) else f"{x:.4f}" for x in v)


def params_comment(result: FitResult, made: str, source_hash: str, excitation: str,
                   mismatch: float) -> str:
    """The header of the written parameter file: how it was made."""
    return "\n".join([
        "Identified by gimbal-rt identify (gimbal_rt.identify): weighted least squares on the",
        "base parameters of the Lagrange regressor (gimbal_rt.model.regressor) and per-axis",
        "viscous + Coulomb friction; physical parameters: the nearest to the nominal with",
        "these base parameters. static: breakaway estimate; stribeck_velocity: not identified.",
        f"made {made}; data sha256 {source_hash}",
        f"excitation: {excitation}",
        f"torque residual rms (N m): {_three(result.rms_fit)}; held-out prediction rms "
        f"nominal {_three(result.rms_holdout_nominal)}, identified "
        f"{_three(result.rms_holdout_identified)}",
        f"base parameter mismatch of the physical set: {mismatch:.2g} (relative)",
    ] + [f"warning: {w}" for w in result.warnings])
