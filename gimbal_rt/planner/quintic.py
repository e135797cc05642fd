"""Quintic splines of one axis (thesis Eq 4.6-4.19) and their exact peak values.

Owns the arithmetic of one polynomial segment in normalised time tau = t / T (Eq 4.16):
coefficients from boundary conditions (Eq 4.18, the general form, not the rest-to-rest
simplification of Eq 4.19), evaluation, and the exact extreme values of position, velocity and
acceleration over tau in [0, 1] that the limit checks need. Plain float code, no numpy: a
segment is 6 floats and is evaluated once per cycle. Must not know about goals, limits or
cycles.

Why exact extremes instead of dense sampling: "an accepted goal never exceeds its limits" must
hold for every sample, and a grid can miss a peak between two points. The extremes of a
polynomial on [0, 1] are at the ends or at roots of its derivative; the derivative's roots are
bracketed by the roots of the next derivative (the polynomial is monotone in between), so the
chain jerk (quadratic, closed form) -> acceleration roots -> velocity roots, each by Newton's
method kept inside its bracket, finds them all (:func:`peaks`). :func:`hull_bounds` gives cheap
outer bounds from the Bernstein form, enough to accept most segments without the root search.
"""

from __future__ import annotations

import math

__all__ = [
    "REST_PEAK_VEL",
    "REST_PEAK_ACC",
    "quintic_coefficients",
    "rest_to_rest_coefficients",
    "poly_eval",
    "peaks",
    "speed_peaks",
    "hull_bounds",
]

#: Peak of |dS/dtau| of the rest-to-rest quintic 10 tau^3 - 15 tau^4 + 6 tau^5 (at tau = 1/2).
REST_PEAK_VEL = 1.875
#: Peak of |d2S/dtau2| of the same quintic (at tau = (3 - sqrt 3) / 6): 10 / sqrt(3).
REST_PEAK_ACC = 10.0 / math.sqrt(3.0)

Coeffs = tuple[float, float, float, float, float, float]


def quintic_coefficients(
    q0: float, v0: float, a0: float, qf: float, vf: float, af: float, duration: float
) -> Coeffs:
    """(A, B, C, D, E, F) of S(tau) = A tau^5 + ... + F for one axis (Eq 4.18).

    Boundary velocities and accelerations are in real time (rad/s, rad/s^2); they are scaled to
    normalised time by ``duration`` (dS/dtau = T dq/dt, d2S/dtau2 = T^2 d2q/dt2).
    """
    t = duration
    v0n, vfn = v0 * t, vf * t
    a0n, afn = a0 * t * t, af * t * t
    a = 6.0 * qf - 3.0 * v0n - 6.0 * q0 - 0.5 * a0n + 0.5 * afn - 3.0 * vfn
    b = 7.0 * vfn - 15.0 * qf + 8.0 * v0n + 15.0 * q0 + 1.5 * a0n - afn
    c = 0.5 * afn + 10.0 * qf - 6.0 * v0n - 10.0 * q0 - 1.5 * a0n - 4.0 * vfn
    return (a, b, c, 0.5 * a0n, v0n, q0)


def rest_to_rest_coefficients(q0: float, qf: float) -> Coeffs:
    """Eq 4.19: zero boundary velocity and acceleration (independent of the duration)."""
    h = qf - q0
    return (6.0 * h, -15.0 * h, 10.0 * h, 0.0, 0.0, q0)


def poly_eval(c: tuple[float, ...], x: float) -> float:
    """Horner evaluation, coefficients from the highest power down."""
    acc = 0.0
    for ci in c:
        acc = acc * x + ci
    return acc


def _quad_roots(a: float, b: float, c: float) -> list[float]:
    """Roots in (0, 1) of a x^2 + b x + c with a sign change (closed form, no cancellation)."""
    scale = max(abs(a), abs(b), abs(c))
    if scale == 0.0:
        return []
    if abs(a) <= 1e-14 * scale:
        if b == 0.0:
            return []
        r = -c / b
        return [r] if 0.0 < r < 1.0 else []
    disc = b * b - 4.0 * a * c
    if disc <= 0.0:
        return []
    qv = -0.5 * (b + math.copysign(math.sqrt(disc), b))
    r1 = qv / a
    r2 = c / qv if qv != 0.0 else r1
    lo, hi = (r1, r2) if r1 <= r2 else (r2, r1)
    return [r for r in (lo, hi) if 0.0 < r < 1.0]


def _roots_between(c: tuple[float, ...], dc: tuple[float, ...], knots: list[float]) -> list[float]:
    """Roots of polynomial c (highest power first) in (0, 1), given the roots ``knots`` of its
    derivative dc: c is monotone between consecutive knots, so each sign change there holds
    exactly one root, found by Newton's method kept inside its bracket."""
    pts = [0.0, *knots, 1.0]
    out: list[float] = []
    # |c(x)| below this ends the search: near a double root (a segment ending at rest has
    # v = a = 0 at tau = 1) Newton is only linear, and an extremum of the antiderivative found
    # there is off by at most tiny * (distance to the true root), far inside LIMIT_RTOL.
    tiny = 1e-13 * sum(abs(ci) for ci in c)
    f_prev = poly_eval(c, 0.0)
    for j in range(1, len(pts)):
        lo, hi = pts[j - 1], pts[j]
        flo, fhi = f_prev, poly_eval(c, hi)
        f_prev = fhi
        if flo == 0.0 or fhi == 0.0 or (flo < 0.0) == (fhi < 0.0):
            if flo == 0.0 and lo > 0.0:
                out.append(lo)
            continue
        neg_lo = flo < 0.0
        x = lo + (hi - lo) * flo / (flo - fhi)  # regula falsi start
        for _ in range(60):
            fx = poly_eval(c, x)
            if abs(fx) <= tiny:
                break
            if (fx < 0.0) == neg_lo:
                lo = x
            else:
                hi = x
            d = poly_eval(dc, x)
            nx = x - fx / d if d != 0.0 else 0.5 * (lo + hi)
            if not lo < nx < hi:
                nx = 0.5 * (lo + hi)
            # 1e-10 in tau is ample: an extremum's value is off by O(error^2) there.
            if abs(nx - x) <= 1e-10 or hi - lo <= 1e-10:
                x = nx
                break
            x = nx
        out.append(x)
    return out


def peaks(c: Coeffs) -> tuple[float, float, float, float]:
    """(min S, max S, max |dS/dtau|, max |d2S/dtau2|) over tau in [0, 1], exactly.

    Divide the last two by T and T^2 for real-time velocity and acceleration. Extremes are at
    the ends or at roots of the next derivative: jerk (quadratic, closed form) -> acceleration
    roots -> velocity roots, each bracketed by the previous ones.
    """
    a, b, cc, d, e, f = c
    if a == 0.0 and b == 0.0 and cc == 0.0 and d == 0.0 and e == 0.0:
        return f, f, 0.0, 0.0
    vel, acc, a_roots, vmax, amax = _speed_peaks(c)
    v_roots = _roots_between(vel, acc, a_roots)
    p0, p1 = f, a + b + cc + d + e + f
    pmin, pmax = min(p0, p1), max(p0, p1)
    for x in v_roots:
        p = poly_eval(c, x)
        pmin = min(pmin, p)
        pmax = max(pmax, p)
    return pmin, pmax, vmax, amax


def _speed_peaks(c: Coeffs) -> tuple[tuple[float, ...], tuple[float, ...], list[float],
                                      float, float]:
    a, b, cc, d, e, _f = c
    vel = (5.0 * a, 4.0 * b, 3.0 * cc, 2.0 * d, e)
    acc = (20.0 * a, 12.0 * b, 6.0 * cc, 2.0 * d)
    jerk = (60.0 * a, 24.0 * b, 6.0 * cc)
    j_roots = _quad_roots(*jerk)
    a_roots = _roots_between(acc, jerk, j_roots)
    amax = max(abs(poly_eval(acc, x)) for x in (0.0, 1.0, *j_roots))
    vmax = max(abs(poly_eval(vel, x)) for x in (0.0, 1.0, *a_roots))
    return vel, acc, a_roots, vmax, amax


def speed_peaks(c: Coeffs) -> tuple[float, float]:
    """(max |dS/dtau|, max |d2S/dtau2|) over tau in [0, 1], exactly: :func:`peaks` without
    the position extremes (one root search fewer), for when the position is known to be fine
    from :func:`hull_bounds`."""
    _vel, _acc, _roots, vmax, amax = _speed_peaks(c)
    return vmax, amax


def hull_bounds(c: Coeffs) -> tuple[float, float, float, float]:
    """Cheap outer bounds of what :func:`peaks` computes, from the Bernstein form.

    A polynomial on [0, 1] lies inside the hull of its Bernstein coefficients, and those of
    its derivatives are scaled differences of them, so (min b, max b, max |5 db|,
    max |20 d2b|) bound (min S, max S, max |S'|, max |S''|) from outside. When these already
    satisfy the limits the exact (and costlier) root search is not needed.
    """
    a5, a4, a3, a2, a1, a0 = c
    b0 = a0
    b1 = a0 + 0.2 * a1
    b2 = a0 + 0.4 * a1 + 0.1 * a2
    b3 = a0 + 0.6 * a1 + 0.3 * a2 + 0.1 * a3
    b4 = a0 + 0.8 * a1 + 0.6 * a2 + 0.4 * a3 + 0.2 * a4
    b5 = a0 + a1 + a2 + a3 + a4 + a5
    d0, d1, d2, d3, d4 = b1 - b0, b2 - b1, b3 - b2, b4 - b3, b5 - b4
    vmax = 5.0 * max(abs(d0), abs(d1), abs(d2), abs(d3), abs(d4))
    amax = 20.0 * max(abs(d1 - d0), abs(d2 - d1), abs(d3 - d2), abs(d4 - d3))
    return min(b0, b1, b2, b3, b4, b5), max(b0, b1, b2, b3, b4, b5), vmax, amax
