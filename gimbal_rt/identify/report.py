"""``gimbal-rt identify --report DIR``: one static HTML page of an identification.

Owns :func:`write_identify_report` (DIR/index.html, self-contained as ``gimbal-rt report``'s
page is: PNG plots inline as data: URIs, CSS inline, no script, no network) and the figures
it draws, each also usable alone: :func:`holdout_torque` (measured against predicted torque
on the held-out multisine, nominal and identified model), :func:`friction_points` (the
constant-velocity sweeps' friction torque, one point per sweep), :func:`frequency_response`
(the H1 estimate ``Pxy / Pxx`` of joint position over applied torque on one multisine
segment, with its coherence, at the axis's excited lines) and :func:`linear_response` (the
linearised joint model's response at an operating point, what the H1 estimate is compared
with). Must not fit anything (gimbal_rt.identify.fit), move anything or read logs
(gimbal_rt.identify.cli).

The linearised joint model: at the operating point q0 (the segment's mean measured pose, at
rest), ``M(q0) qdd + D qd + K q = tau`` with ``D`` the per-axis viscous friction and
``K = dg/dq (q0)`` the gravity stiffness; Coulomb and static friction are left out (they are
not linear: on a plant with them the measured response sits below this one at small
amplitudes). While axis i is excited at its lines, the other two joints carry only the
excitation's light PD loop at those frequencies (their own lines are interleaved), so the
response of joint i is ``e^{-s T} [(M s^2 + D s + K + e^{-s T} C)^{-1}]_ii`` with ``C`` the
other joints' PD (``kp + kd s``) and ``T = 1.5`` cycles: the torque computed at SYNC k acts
over [t_{k+1}, t_{k+2}] (docs/design.md "One cycle").
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal
from numpy.typing import NDArray

from gimbal_rt.identify import excitation as ex
from gimbal_rt.identify import fit as ft
from gimbal_rt.model import dynamics as dyn
from gimbal_rt.model import regressor as rg
from gimbal_rt.model.params import GimbalParams

__all__ = ["Bode", "frequency_response", "linear_response", "friction_points",
           "holdout_torque", "write_identify_report", "MIN_WINDOWS", "DELAY_CYCLES"]

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

#: The torque's delay from its computation to the middle of the cycle it acts over (cycles).
DELAY_CYCLES = 1.5
#: Fewest averaged windows an H1 estimate needs: with one, the coherence is 1 by definition.
MIN_WINDOWS = 3
#: Coherence above which an H1 point counts as measured (drawn solid, compared in tests).
COHERENT = 0.9
_FRICTION_MARGIN = 0.1  # s trimmed off a sweep's cruise at each end beyond its ramp
#: The excitation's shape: its lines and its PD loop (identify's, which the log does not vary).
_CONFIG = ex.ExcitationConfig()


@dataclass
class Bode:
    """One axis's frequency response on one multisine segment: the excited lines ``f`` (Hz),
    the H1 estimate and its coherence there, the nominal and the identified model's
    :func:`linear_response`, the operating point and the windows averaged."""

    axis: int
    q0: FloatArray
    f: FloatArray
    h1: ComplexArray
    coherence: FloatArray
    nominal: ComplexArray
    identified: ComplexArray
    windows: int
    segment: ex.Segment

    def as_dict(self) -> dict[str, Any]:
        def cx(z: ComplexArray) -> list[list[float]]:
            return [[float(v.real), float(v.imag)] for v in z]

        return {"axis": self.axis + 1, "q0": [float(x) for x in self.q0],
                "f": [float(x) for x in self.f], "h1": cx(self.h1),
                "coherence": [float(x) for x in self.coherence], "nominal": cx(self.nominal),
                "identified": cx(self.identified), "windows": self.windows,
                "cycles": [self.segment.start, self.segment.end],
                "held_out": not self.segment.fit}


def _stiffness(q0: FloatArray, p: GimbalParams, h: float = 1e-6) -> FloatArray:
    k = np.zeros((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        k[:, j] = (np.asarray(dyn.gravity_torque(q0 + e, p))
                   - np.asarray(dyn.gravity_torque(q0 - e, p))) / (2.0 * h)
    return k


def linear_response(p: GimbalParams, q0: Sequence[float] | FloatArray,
                    f: Sequence[float] | FloatArray, axis: int, kp: Sequence[float],
                    kd: Sequence[float], dt: float = ex.DT) -> ComplexArray:
    """Joint ``axis``'s position over its applied torque (rad / N m) at frequencies ``f`` of
    the linearised model of ``p`` at ``q0``, the other joints under the PD ``kp``, ``kd``
    (see the module docstring)."""
    q = np.asarray(q0, dtype=float)
    m = np.asarray(dyn.mass_matrix(q, p), dtype=float)
    d = np.diag(np.asarray(p.viscous_axes, dtype=float))
    k = _stiffness(q, p)
    out = np.zeros(len(f), dtype=complex)
    e = np.eye(3)[axis]
    for n, fk in enumerate(f):
        s = 2j * math.pi * float(fk)
        delay = np.exp(-s * DELAY_CYCLES * dt)
        c = np.diag([0.0 if j == axis else (kp[j] + kd[j] * s) * delay for j in range(3)])
        out[n] = delay * np.linalg.solve(m * s * s + d * s + k + c, e)[axis]
    return out


def frequency_response(rec: ex.Recording, seg: ex.Segment, axis: int,
                       cfg: ex.ExcitationConfig = _CONFIG
                       ) -> tuple[FloatArray, ComplexArray, FloatArray, int] | None:
    """(excited lines, H1, coherence, windows) of ``axis`` on the multisine ``seg``: the
    torque applied (``rec.tau``) to the measured position, Welch averages over windows of
    one multisine period (rectangular: the lines fall on bins, no leakage), overlapping by
    3/4, the fades and the first period's transient left out; None if fewer than
    :data:`MIN_WINDOWS` fit in."""
    n = round(ex.MULTISINE_PERIOD / rec.dt)
    a = seg.start + ex.MULTISINE_FADE
    b = min(seg.end, rec.cycles) - ex.MULTISINE_FADE
    step = n // 4
    if b - a < n or (b - a - n) // step + 1 < MIN_WINDOWS:
        return None
    x = rec.tau[a:b, axis]
    y = rec.q_meas[a:b, axis]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        return None
    kw: dict[str, Any] = {"fs": 1.0 / rec.dt, "window": "boxcar", "nperseg": n,
                          "noverlap": n - step}
    freq, pxy = scipy.signal.csd(x, y, **kw)
    _, pxx = scipy.signal.welch(x, **kw)
    _, coh = scipy.signal.coherence(x, y, **kw)
    lines = ex.multisine_lines(cfg, axis)
    idx = np.round(lines * n * rec.dt).astype(int)
    keep = idx < len(freq)
    idx = idx[keep]
    windows = (b - a - n) // step + 1
    return (np.asarray(freq[idx], dtype=float), np.asarray(pxy[idx] / pxx[idx]),
            np.asarray(coh[idx], dtype=float), windows)


def bode(rec: ex.Recording, nominal: GimbalParams, identified: GimbalParams,
         cfg: ex.ExcitationConfig = _CONFIG) -> list[Bode]:
    """:func:`frequency_response` of every axis on every multisine segment long enough, with
    both models' :func:`linear_response` at the segment's mean measured pose."""
    out: list[Bode] = []
    for seg in rec.segments:
        if seg.kind != "multisine":
            continue
        sl = rec.q_meas[seg.start:min(seg.end, rec.cycles)]
        if not len(sl) or not np.all(np.isfinite(sl)):
            continue
        q0 = np.mean(sl, axis=0)
        for axis in range(3):
            r = frequency_response(rec, seg, axis, cfg)
            if r is None:
                continue
            f, h1, coh, windows = r
            out.append(Bode(axis, q0, f, h1, coh,
                            linear_response(nominal, q0, f, axis, cfg.kp, cfg.kd, rec.dt),
                            linear_response(identified, q0, f, axis, cfg.kp, cfg.kd, rec.dt),
                            windows, seg))
    return out


def _base_prediction(fl: ft.Filtered, idx: NDArray[np.int_], theta: FloatArray,
                     base: rg.BaseMap, gravity: float) -> FloatArray:
    y = base.columns(rg.regressor(fl.q[idx], fl.qd[idx], fl.qdd[idx], gravity))
    return np.asarray(y @ theta, dtype=float)


def holdout_torque(rec: ex.Recording, result: ft.FitResult, gravity: float,
                   fl: ft.Filtered | None = None
                   ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
    """(t, measured, nominal, identified) on the held-out segments: the torque that acted
    (filtered as the fit filters it) and the two models' prediction from the filtered states,
    every 5th cycle; None if the recording has no held-out segment."""
    fl = fl if fl is not None else ft.filtered(rec)
    m = len(fl.q)
    keep = np.zeros(m, dtype=bool)
    for s in rec.segments:
        if not s.fit and s.kind != "hold":
            keep[max(0, s.start - fl.first):max(0, min(m, s.end - fl.first))] = True
    keep[np.arange(m) % 5 != 0] = False
    idx = np.flatnonzero(keep)
    if not len(idx):
        return None
    nom = _base_prediction(fl, idx, result.nominal, result.base, gravity)
    ide = _base_prediction(fl, idx, result.theta, result.base, gravity)
    return (np.asarray((idx + fl.first) * rec.dt, dtype=float), fl.tau[idx], nom, ide)


def friction_points(rec: ex.Recording, result: ft.FitResult, gravity: float,
                    fl: ft.Filtered | None = None) -> list[tuple[int, float, float]]:
    """(axis, mean speed, mean friction torque) of every constant-velocity sweep: over its
    cruise (its speed ramps and a margin left out), the torque that acted less the identified
    rigid-body model's (gravity, inertia, Coriolis), which leaves the joint's friction."""
    fl = fl if fl is not None else ft.filtered(rec)
    rigid = np.array(result.theta, dtype=float)
    ix = {rg.NAMES[j]: r for r, j in enumerate(result.base.independent)}
    for name in ("fv1", "fv2", "fv3", "fc1", "fc2", "fc3"):
        rigid[ix[name]] = 0.0
    trim = round((ex.SWEEP_RAMP + _FRICTION_MARGIN) / rec.dt)
    out: list[tuple[int, float, float]] = []
    m = len(fl.q)
    for s in rec.segments:
        if s.kind != "sweep":
            continue
        a, b = s.start - fl.first + trim, s.end - fl.first - trim
        if a < 0 or b > m or b - a < 20 or np.any(fl.bad[a:b]):
            continue
        idx = np.arange(a, b)
        rest = fl.tau[idx, s.axis] - _base_prediction(fl, idx, rigid, result.base,
                                                       gravity)[:, s.axis]
        out.append((s.axis, float(np.mean(fl.qd[idx, s.axis])), float(np.mean(rest))))
    return out


def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _figures(rec: ex.Recording, result: ft.FitResult, nominal: GimbalParams,
             identified: GimbalParams, bodes: list[Bode]
             ) -> list[tuple[str, str, str, str, dict[str, str]]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fl = ft.filtered(rec)
    out: list[tuple[str, str, str, str, dict[str, str]]] = []
    g = nominal.gravity

    ho = holdout_torque(rec, result, g, fl)
    fig, axes = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    if ho is not None:
        t, meas, nom, ide = ho
        for i in range(3):
            ax = axes[i]
            ax.plot(t, meas[:, i], color="k", lw=1.2, label="measured (torque that acted)")
            ax.plot(t, nom[:, i], "--", color="tab:red", lw=1,
                    label=f"nominal (rms err {result.rms_holdout_nominal[i]:.3g} N m)")
            ax.plot(t, ide[:, i], color="tab:blue", lw=1,
                    label=f"identified (rms err {result.rms_holdout_identified[i]:.3g} N m)")
            ax.set_ylabel(f"axis {i + 1} (N m)")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=8, ncol=3)
        axes[2].set_xlabel("t (s)")
    fig.suptitle("Held-out multisine: measured against predicted torque")
    fig.tight_layout()
    out.append(("holdout", "Measured against predicted torque (held-out part)", _png(fig),
                "The torque that acted and the models' inverse dynamics of the measured "
                "motion (both filtered as the fit filters them); the rms errors are over the "
                "rows the fit uses (joints moving)." if ho is not None else
                "The recording has no held-out part.", {}))

    pts = friction_points(rec, result, g, fl)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    for i in range(3):
        ax = axes[i]
        mine = [(v, t_) for a, v, t_ in pts if a == i]
        vmax = max([abs(v) for v, _ in mine] + [0.5]) * 1.1
        v = np.linspace(-vmax, vmax, 801)
        ax.plot(v, [dyn.friction_torque((x, x, x), identified)[i] for x in v],
                color="tab:blue", lw=1.2, label="identified (Stribeck + viscous)")
        ax.plot(v, [dyn.friction_torque((x, x, x), nominal)[i] for x in v], "--",
                color="tab:red", lw=1, label="nominal")
        if mine:
            ax.plot([p[0] for p in mine], [p[1] for p in mine], "o", color="k", ms=5,
                    label="measured (one per sweep)")
        ax.set(xlabel="qd (rad/s)", ylabel="N m", title=f"axis {i + 1}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Friction torque against joint speed")
    fig.tight_layout()
    out.append(("friction", "Friction curve per axis", _png(fig),
                f"{len(pts)} constant-velocity sweeps: the mean torque over each cruise less "
                "the identified rigid-body model's. The curve's static level is the breakaway "
                "estimate and its Stribeck velocity the default (not identified).",
                {"data-points": json.dumps([[a + 1, v, t] for a, v, t in pts])}))

    shown = _shown(bodes)
    fig, axes = plt.subplots(2, 3, figsize=(11, 6), sharex=True)
    for i in range(3):
        mag, ph = axes[0, i], axes[1, i]
        b = shown.get(i)
        if b is None:
            mag.text(0.5, 0.5, "no multisine long enough", ha="center",
                     transform=mag.transAxes)
            continue
        good = b.coherence > COHERENT
        for z, style, label in ((b.nominal, "--", "nominal model"),
                                (b.identified, "-", "identified model")):
            mag.semilogx(b.f, 20 * np.log10(np.abs(z)), style, lw=1.2, label=label)
            ph.semilogx(b.f, np.degrees(np.unwrap(np.angle(z))), style, lw=1.2)
        h_db = 20 * np.log10(np.abs(b.h1))
        h_ph = np.degrees(np.unwrap(np.angle(b.h1)))
        mag.semilogx(b.f[good], h_db[good], "o", color="k", ms=4,
                     label=f"H1, coherence > {COHERENT:g}")
        mag.semilogx(b.f[~good], h_db[~good], "x", color="0.5", ms=5,
                     label="H1, coherence lower")
        ph.semilogx(b.f[good], h_ph[good], "o", color="k", ms=4)
        ph.semilogx(b.f[~good], h_ph[~good], "x", color="0.5", ms=5)
        mag.set_title(f"axis {i + 1} at q0 = ({', '.join(f'{x:.2f}' for x in b.q0)})",
                      fontsize=9)
        mag.set_ylabel("|q / tau| (dB rad/N m)")
        ph.set_ylabel("phase (deg)")
        ph.set_xlabel("f (Hz)")
        ax2 = mag.twinx()
        ax2.semilogx(b.f, b.coherence, ":", color="tab:green", lw=1)
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("coherence", color="tab:green", fontsize=8)
        for a in (mag, ph):
            a.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Frequency response from the multisines: H1 estimate against the linearised "
                 "joint model")
    fig.tight_layout()
    out.append(("bode", "Frequency response per axis (Bode, H1 estimate, coherence)", _png(fig),
                "H1 = Pxy / Pxx of the joint's measured position over its applied torque "
                "(scipy.signal.csd / welch, windows of one multisine period) at the axis's "
                "excited lines, with the coherence (dotted). The models: the linearised joint "
                "model at the segment's mean pose, at rest: M(q0) s^2 + D s + dg/dq(q0), the "
                "other joints under the excitation's PD loop, a 1.5-cycle torque delay; "
                "Coulomb and static friction left out. Shown per axis: the longest multisine "
                "(the data attribute holds every segment's).",
                {"data-bode": json.dumps([b.as_dict() for b in bodes])}))
    return out


def _shown(bodes: list[Bode]) -> dict[int, Bode]:
    """Per axis, the estimate on the longest segment (the first of equals)."""
    out: dict[int, Bode] = {}
    for b in bodes:
        cur = out.get(b.axis)
        if cur is None or b.windows > cur.windows:
            out[b.axis] = b
    return out


_CSS = """body{font-family:sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:22px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 8px;
text-align:left;vertical-align:top}th{background:#f0f0f0}img{max-width:100%;display:block}
pre{font-size:12px;background:#f8f8f8;padding:8px}"""


def write_identify_report(out: str | Path, rec: ex.Recording, result: ft.FitResult,
                          nominal: GimbalParams, identified: GimbalParams, source: str,
                          excitation: str, cfg: ex.ExcitationConfig = _CONFIG
                          ) -> Path:
    """Write ``out``/index.html (see the module docstring); returns the page's path."""
    bodes = bode(rec, nominal, identified, cfg)
    figs = _figures(rec, result, nominal, identified, bodes)
    e = html.escape
    summary = [("data", source), ("excitation", excitation),
               ("cycles", f"{rec.cycles} ({rec.cycles * rec.dt:.1f} s)"),
               ("nominal parameters", nominal.hash), ("identified parameters", identified.hash),
               ("frequency responses", f"{len(bodes)} (axis x multisine segment with at least "
                                       f"{MIN_WINDOWS} windows)")]
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>gimbal_rt identify "
             f"report</title><style>{_CSS}</style></head><body>",
             "<h1>gimbal_rt identification report</h1>", "<h2>Summary</h2><table id='summary'>"]
    parts += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in summary]
    parts.append("</table>")
    parts.append(f"<h2>Identified quantities</h2><pre id='table'>{e(ft.report(result))}</pre>")
    for fid, title, b64, caption, attrs in figs:
        extra = "".join(f" {k}='{e(v)}'" for k, v in attrs.items())
        parts.append(f"<h2>{e(title)}</h2><img id='plot-{fid}' alt='{e(title)}'{extra} "
                     f"src='data:image/png;base64,{b64}'>")
        parts.append(f"<p class='note' id='note-{fid}'>{e(caption)}</p>")
    parts.append("</body></html>")
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    page = d / "index.html"
    page.write_text("\n".join(parts))
    return page
