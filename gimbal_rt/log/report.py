"""``gimbal-rt report run.mcap --out DIR``: one static HTML page a person reads.

Owns :func:`write_report`: DIR/index.html, self-contained (PNG plots inline as data: URIs, CSS
inline, no script, no network): per axis reference vs measured vs estimated (vs truth in a
simulation), torques against their limits, pointing error, fault estimates against the faults
injected (from the log's metadata), wake-up lateness and compute-time histograms, the events
and a summary table; a progress bar on stderr while a long log is read. Events: a table of every
kind (count, first and last time), then every event of the kinds that matter (:data:`MATTERS`:
goals, commands, state changes, quick stops, faults, resets, enables, the log's failure) in
full, in time order; the others (bridged, timing, drops, ...) only counted. Torque panels are
scaled to the data, the limit drawn where it is in view and noted where it is not. Must not
change the log.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.log.reader import LogData, read_log

__all__ = ["write_report", "pointing_error_deg", "injected", "MATTERS"]

_PROGRESS_MIN = 50_000  # messages: below this, reading is quick and the bar only clutters
_MAX_POINTS = 5000

#: Event kinds listed one by one (gimbal_rt.cycle.events): what a person looks for in a run.
#: Every other kind is noise at this level and only counted in the table of kinds.
MATTERS = frozenset({
    "goal_accepted", "goal_refused", "goal_replaced", "goal_reached", "command", "state",
    "drive_fault", "quick_stop", "fault_reset", "enabled", "enable_failed", "log_failed"})

_TAU_FLOOR = 1e-3  # N m: the half-range of a torque panel whose torques are all zero
_TAU_MARGIN = 1.15  # the half-range over the largest |torque|
_LIMIT_REACH = 1.5  # a limit within this many half-ranges widens the panel to show it


def _progress_bar(label: str) -> Callable[[int, int], None]:
    # On a terminal the bar is redrawn at every percent; into a file or a pipe, one line per 25 %
    tty = sys.stderr.isatty()
    step = 1 if tty else 25
    last = [-1]

    def show(done: int, total: int) -> None:
        if total < _PROGRESS_MIN:
            return
        pct = int(100 * done / max(total, 1))
        if pct // step == last[0]:
            return
        last[0] = pct // step
        bar = "#" * (pct // 4) + "." * (25 - pct // 4)
        if tty:
            sys.stderr.write(f"\r{label} [{bar}] {pct:3d}%" + ("\n" if done >= total else ""))
        else:
            sys.stderr.write(f"{label} [{bar}] {pct:3d}%\n")
        sys.stderr.flush()

    return show


def pointing_error_deg(q: NDArray[np.float64], q_ref: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle between the optical axes (z3, thesis Eq 2.3) at ``q`` and at ``q_ref``, per row."""
    from gimbal_rt.model.kinematics import optical_axis_frame0

    out = np.full(len(q), math.nan)
    for i in range(len(q)):
        if not (np.isfinite(q[i]).all() and np.isfinite(q_ref[i]).all()):
            continue
        a = optical_axis_frame0(float(q[i, 0]), float(q[i, 1]), float(q[i, 2]))
        b = optical_axis_frame0(float(q_ref[i, 0]), float(q_ref[i, 1]), float(q_ref[i, 2]))
        c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        out[i] = math.degrees(math.acos(max(-1.0, min(1.0, c))))
    return out


def injected(faults: list[dict[str, Any]], t: NDArray[np.float64], axis: int,
             sensor: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The injected gain and offset over ``t`` of one sensor (thesis Eq 5.1, with drift)."""
    gain = np.ones_like(t)
    offset = np.zeros_like(t)
    for f in faults:
        if f["axis"] != axis or f["sensor"] != sensor:
            continue
        end = f["end"] if f["end"] is not None else math.inf
        on = (t >= f["start"]) & (t < end)
        gain[on] = f["gain"]
        offset[on] = f["offset"] + f["drift"] * (t[on] - f["start"])
    return gain, offset


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _torque_range(tau: NDArray[np.float64], limit: float | None) -> tuple[float, bool]:
    """(half-range of one axis's torque panel, whether its limit is in view): the largest
    |torque| with a margin, at least _TAU_FLOOR; widened to a limit that is near."""
    v = np.abs(tau[np.isfinite(tau)])
    peak = float(v.max()) if v.size else 0.0
    half = max(peak * _TAU_MARGIN, _TAU_FLOOR)
    if limit is None or not math.isfinite(limit) or limit <= 0:
        return half, False
    if limit <= half:
        return half, True
    if limit <= half * _LIMIT_REACH:
        return limit * 1.05, True
    return half, False


#: A plot: id, title, base64 PNG, caption ("" none), extra attributes of its <img>.
Figure = tuple[str, str, str, str, dict[str, str]]


def _figures(log: LogData, faults: list[dict[str, Any]],
             limits: list[float] | None) -> list[Figure]:
    """Every plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stride = max(1, log.n // _MAX_POINTS)
    sl = slice(None, None, stride)
    t = log.field("t")[sl]
    q_ref, q_meas, q_hat = log.field("q_ref")[sl], log.field("q_meas")[sl], log.field("q_hat")[sl]
    truth = log.field("q")[sl] if log.has("q") else np.full_like(q_ref, math.nan)
    has_truth = bool(np.isfinite(truth).any())
    tau = log.field("tau")[sl]
    out: list[Figure] = []

    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    for i in range(3):
        ax = axes[i]
        ax.plot(t, q_ref[:, i], "--", color="k", lw=1.2, label="reference q_ref")
        ax.plot(t, q_meas[:, i], color="tab:orange", lw=0.8, alpha=0.8, label="measured q_meas")
        ax.plot(t, q_hat[:, i], color="tab:blue", lw=1.0, label="estimate q_hat")
        if has_truth:
            ax.plot(t, truth[:, i], color="tab:green", lw=1.0, label="true q (simulation)")
        ax.set_ylabel(f"axis {i + 1} (rad)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[2].set_xlabel("t (s)")
    fig.suptitle("Joint angles: reference, measured, estimated" +
                 (", true" if has_truth else ""))
    fig.tight_layout()
    out.append(("tracking", "Tracking per axis", _png(fig), "", {}))

    fig, axes = plt.subplots(3, 1, figsize=(11, 6), sharex=True)
    ylims: list[list[float]] = []
    notes: list[str] = []
    for i in range(3):
        ax = axes[i]
        ax.plot(t, tau[:, i], lw=0.9, label=f"tau{i + 1}")
        half, shown = _torque_range(log.field("tau")[:, i],
                                    None if limits is None else float(limits[i]))
        if limits is not None and shown:
            for s in (1, -1):
                ax.axhline(s * limits[i], color="r", ls="--", lw=1,
                           label="limit" if s == 1 else None)
        elif limits is not None:
            ax.text(0.01, 0.92, f"limit +-{limits[i]:.3g} N m: off scale",
                    transform=ax.transAxes, fontsize=8, color="r", va="top")
        ax.set_ylim(-half, half)
        ax.set_ylabel("N m")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        lo, hi = (float(v) for v in ax.get_ylim())
        ylims.append([lo, hi])
        notes.append(f"axis {i + 1}: +-{hi:.3g} N m" + (
            "" if limits is None else f", limit +-{limits[i]:.3g} N m "
            + ("drawn" if shown else "off scale")))
    axes[2].set_xlabel("t (s)")
    fig.suptitle("Commanded torque against its limits (scaled to the data)")
    fig.tight_layout()
    out.append(("torques", "Torques", _png(fig), "y ranges: " + "; ".join(notes),
                {"data-ylim": json.dumps(ylims)}))

    fig, ax = plt.subplots(figsize=(11, 3.2))
    pe = pointing_error_deg(truth if has_truth else q_hat, q_ref)
    ax.plot(t, pe, lw=1)
    ax.set(xlabel="t (s)", ylabel="deg",
           title="Pointing error: optical axis at the " + ("true" if has_truth else "estimated")
           + " state vs at the reference")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.append(("pointing", "Pointing error", _png(fig), "", {}))

    est = {n: log.field(n)[sl] for n in ("gamma_q", "offset_q", "gamma_qd", "offset_qd")}
    active = bool(faults) or any(
        not np.allclose(est[n][np.isfinite(est[n])], 1.0 if n.startswith("gamma") else 0.0)
        for n in est)
    if active:
        fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
        colors = ("tab:blue", "tab:orange", "tab:green")
        for col, (g, o, sensor) in enumerate((("gamma_q", "offset_q", "position"),
                                              ("gamma_qd", "offset_qd", "velocity"))):
            for i in range(3):
                gi, oi = injected(faults, t, i + 1, sensor)
                axes[0, col].plot(t, est[g][:, i], color=colors[i], lw=1,
                                  label=f"axis {i + 1} estimate")
                axes[0, col].plot(t, gi, color=colors[i], ls=":", lw=1.4,
                                  label=f"axis {i + 1} injected")
                axes[1, col].plot(t, est[o][:, i], color=colors[i], lw=1)
                axes[1, col].plot(t, oi, color=colors[i], ls=":", lw=1.4)
            axes[0, col].set_title(f"{sensor} sensor: gain")
            axes[1, col].set_title(f"{sensor} sensor: offset")
            axes[1, col].set_xlabel("t (s)")
            for a in axes[:, col]:
                a.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, ncol=2)
        fig.suptitle("Fault estimates (RLS, thesis Eq 5.3) against the injected faults "
                     "(Eq 5.1; dotted)")
        fig.tight_layout()
        out.append(("faults", "Fault estimates", _png(fig), "", {}))

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
    for ax, name, what in ((axes[0], "lateness_us", "wake-up lateness"),
                           (axes[1], "compute_us", "compute time")):
        v = log.field(name) if log.has(name) else np.zeros(log.n)
        v = v[np.isfinite(v)]
        timed = bool(v.size and v.max() > 0)
        ax.hist(v if v.size else [0.0], bins=60, color="tab:blue", log=True)
        ax.set(xlabel="us", ylabel="cycles", title=f"{what}" + ("" if timed else
                                                                  " (not timed: lockstep)"))
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.append(("timing", "Timing", _png(fig), "", {}))
    return out


def _summary(log: LogData, faults: list[dict[str, Any]], size: int) -> list[tuple[str, str]]:
    md = log.metadata
    rows: list[tuple[str, str]] = []
    t = log.field("t")
    q_ref = log.field("q_ref")
    truth = log.field("q") if log.has("q") else np.full_like(q_ref, math.nan)
    has_truth = bool(np.isfinite(truth).any())
    q_act = truth if has_truth else log.field("q_hat")
    stride = max(1, log.n // 20000)
    pe = pointing_error_deg(q_act[::stride], q_ref[::stride])
    pe = pe[np.isfinite(pe)]
    rows += [("run", f"{md.get('name', '?')} ({md.get('kind', '?')}, bus {md.get('bus', '?')}, "
                     f"clock {md.get('clock', '?')})"),
             ("cycles", f"{log.n} ({t[-1] - t[0] + log.dt:.3f} s)" if log.n else "0"),
             ("pointing error (deg)", f"RMS {math.sqrt(float(np.mean(pe ** 2))):.4f}, max "
                                      f"{float(pe.max()):.4f}" if pe.size else "n/a"),
             ("tracking vs", "true state" if has_truth else "estimated state (no truth)")]
    tau = log.field("tau")
    for i in range(3):
        err = q_ref[:, i] - q_act[:, i]
        err = err[np.isfinite(err)]
        rows.append((f"axis {i + 1}", f"RMS error {math.sqrt(float(np.mean(err ** 2))):.3e} "
                                      f"rad, max |tau| {float(np.nanmax(np.abs(tau[:, i]))):.3f}"
                                      " N m"))
    for name in ("lateness_us", "compute_us"):
        if log.has(name):
            v = log.field(name)
            v = v[np.isfinite(v)]
            if v.size and v.max() > 0:
                rows.append((name, f"p50 {np.percentile(v, 50):.1f}, p99 "
                                   f"{np.percentile(v, 99):.1f}, max {v.max():.1f} us"))
    kinds = {str(e.get("kind")) for e in log.events}
    listed = sum(1 for e in log.events if e.get("kind") in MATTERS)
    rows.append(("events", f"{len(log.events)} of {len(kinds)} kinds, {listed} of them listed "
                           "below (the others counted in the table of kinds)"
                 if log.events else "none"))
    dropped = sum(_int(e.get("data", {}).get("n", 0)) for e in log.events
                  if e.get("kind") == "log_dropped" and isinstance(e.get("data"), dict))
    rows.append(("records dropped by the logger", str(dropped)))
    rows.append(("injected faults", str(len(faults))))
    rows.append(("messages", ", ".join(f"{k} {n}" for k, n in sorted(log.counts.items()))))
    rows.append(("file", f"{log.path} ({size / 1e6:.2f} MB)"))
    for key in ("gains_sha256", "params_hash", "torque_quantum", "torque_limit", "started_utc",
                "scenario_path", "service_path", "versions"):
        if key in md:
            rows.append((key, md[key]))
    return rows


def _int(v: Any) -> int:
    try:
        return int(v)
    except (TypeError, ValueError, OverflowError):
        return 0


def _t(ev: dict[str, Any]) -> float:
    t = ev.get("t")
    return float(t) if isinstance(t, int | float) and math.isfinite(t) else math.nan


def _event_tables(events: list[dict[str, Any]]) -> list[str]:
    """The table of kinds (count, first and last time), then the events that matter in full,
    in time order (HTML rows)."""
    e = html.escape
    kinds: dict[str, list[float]] = {}  # kind -> [count, first t, last t]
    for ev in events:
        t = _t(ev)
        row = kinds.setdefault(str(ev.get("kind")), [0, math.inf, -math.inf])
        row[0] += 1
        if math.isfinite(t):
            row[1], row[2] = min(row[1], t), max(row[2], t)

    def ts(t: float) -> str:
        return f"{t:.3f}" if math.isfinite(t) else "-"

    out = [f"<h2>Events by kind ({len(events)} events)</h2><table id='event-kinds'><tr>"
           "<th>kind</th><th>count</th><th>first t (s)</th><th>last t (s)</th><th>below</th>"
           "</tr>"]
    for kind, (n, first, last) in sorted(kinds.items(), key=lambda kv: (kv[1][1], kv[0])):
        out.append(f"<tr><td>{e(kind)}</td><td>{int(n)}</td><td>{ts(first)}</td>"
                   f"<td>{ts(last)}</td><td>{'listed' if kind in MATTERS else 'counted only'}"
                   "</td></tr>")
    out.append("</table>")
    shown = sorted((ev for ev in events if ev.get("kind") in MATTERS),
                   key=lambda ev: (_t(ev) if math.isfinite(_t(ev)) else math.inf,
                                   _int(ev.get("cycle"))))
    out.append(f"<h2>Goals, commands, stops, faults, resets ({len(shown)})</h2>"
               "<table id='events'><tr><th>cycle</th><th>t (s)</th><th>channel</th>"
               "<th>kind</th><th>data</th></tr>")
    for ev in shown:
        data = json.dumps(ev.get("data", {}), default=str)
        if len(data) > 240:
            data = data[:237] + "..."
        out.append(f"<tr><td>{e(str(ev.get('cycle')))}</td><td>{ts(_t(ev))}</td>"
                   f"<td>{e(str(ev.get('topic')))}</td><td>{e(str(ev.get('kind')))}</td>"
                   f"<td><code>{e(data)}</code></td></tr>")
    out.append("</table>")
    if not shown:
        out.append("<p>none</p>")
    return out


_CSS = """body{font-family:sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:22px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 8px;
text-align:left;vertical-align:top}th{background:#f0f0f0}img{max-width:100%;display:block}
code{font-size:12px}"""


def write_report(path: str | Path, out: str | Path) -> Path:
    """Read the log ``path`` and write ``out``/index.html; returns the page's path."""
    path = Path(path)
    out = Path(out)
    log = read_log(path, frames=False, progress=_progress_bar(f"reading {path.name}"))
    if not log.n:
        raise ValueError(f"{path}: no /gimbal/cycle messages: nothing to report")
    md = log.metadata
    faults = json.loads(md.get("faults", "[]") or "[]")
    limits = json.loads(md.get("torque_limit", "null") or "null")
    figs = _figures(log, faults, limits)
    summary = _summary(log, faults, path.stat().st_size)
    e = html.escape
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>gimbal_rt report: "
             f"{e(path.name)}</title><style>{_CSS}</style></head><body>",
             f"<h1>gimbal_rt run report: {e(md.get('name', path.name))}</h1>",
             "<h2>Summary</h2><table id='summary'>"]
    parts += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in summary]
    parts.append("</table>")
    for fid, title, b64, caption, attrs in figs:
        extra = "".join(f" {k}='{e(v)}'" for k, v in attrs.items())
        parts.append(f"<h2>{e(title)}</h2><img id='plot-{fid}' alt='{e(title)}'{extra} "
                     f"src='data:image/png;base64,{b64}'>")
        if caption:
            parts.append(f"<p class='note' id='note-{fid}'>{e(caption)}</p>")
    parts += _event_tables(log.events)
    parts.append("</body></html>")
    out.mkdir(parents=True, exist_ok=True)
    page = out / "index.html"
    page.write_text("\n".join(parts))
    return page
