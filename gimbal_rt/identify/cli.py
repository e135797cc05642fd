"""``gimbal-rt identify``: excite the gimbal, fit its parameters, write a parameter file.

Owns the ``identify`` sub-command: on the emulated drives behind the fieldbus master on an
in-process virtual bus (``--bus embedded``, the default, the hardware path of ``gimbal-rt
sim``; ``--bus none``: the busless model, same plant and sensors, faster; ``--bus external
-i/-c``: the drives already on a bus, through the master as ``sim --bus external``), or a
refit from a log without moving anything (``--from LOG.mcap``); ``--report DIR``: the page of
gimbal_rt.identify.report. Must not hold excitation, fitting or plotting logic
(gimbal_rt.identify.excitation, .fit, .report).

Everything a user can get wrong is checked before anything moves: options, output files,
the plant and scenario files, the limits, the plan against the joint ranges, and that the
gimbal is held at rest (a refusal: one line on stderr, exit 2). A limit crossed
mid-excitation quick-stops the gimbal: one line naming the limit, exit 1 (the log, if any,
has the run up to the stop).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from gimbal_rt.cliutil import add_bus_options

__all__ = ["register", "run", "MAX_LOG_BYTES", "MAX_LOG_CYCLES"]

#: The largest log ``--from`` reads (bytes), and the most cycles it fits (20 min at 1 kHz).
MAX_LOG_BYTES = 1 << 30
MAX_LOG_CYCLES = 1_200_000
#: The longest ``identify_segments`` metadata ``--from`` parses (characters).
MAX_SEGMENTS_TEXT = 1 << 20


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "identify", help="identify the gimbal's parameters (excitation + least squares)",
        description="Excite the gimbal within safe limits (multisine torque around operating "
                    "points, constant-velocity sweeps, a held-out check), fit the base "
                    "parameters and per-axis friction, and write a full parameter file "
                    "(the format of gimbal_rt/data/gimbal_params.toml). --from refits a log "
                    "without moving anything. See docs/identify.md.")
    p.add_argument("--out", required=True, metavar="PARAMS.toml",
                   help="the identified parameter file to write")
    p.add_argument("--from", dest="from_log", metavar="LOG.mcap",
                   help="refit from this log (an identify --log, or any gimbal_rt log) "
                        "without moving anything")
    p.add_argument("--plant", metavar="FILE",
                   help="parameter file of the simulated gimbal (default: the shipped one)")
    p.add_argument("--scenario", metavar="FILE",
                   help="scenario file giving the simulated drives' start state, sensors, "
                        "seed and [plant] (only those are used)")
    add_bus_options(p)
    p.add_argument("--report", metavar="DIR",
                   help="also write DIR/index.html: measured against predicted torque, the "
                        "friction curves, the frequency responses (H1, coherence) per axis")
    p.add_argument("--log", metavar="FILE.mcap", help="log every cycle to this MCAP file")
    p.add_argument("--duration", type=float, default=120.0,
                   help="gimbal time of the whole excitation, s (20 .. 120, default 120)")
    p.add_argument("--max-velocity", type=float, default=None, metavar="RAD_S",
                   help="velocity limit of every joint (default 3 rad/s)")
    p.add_argument("--max-torque", type=float, default=None, metavar="NM",
                   help="torque demand limit of every joint (default 6 N m)")
    p.set_defaults(func=run)


def _sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def _check(args: argparse.Namespace) -> None:
    from gimbal_rt.cliutil import check_writable

    if not str(args.out).endswith(".toml"):
        raise ValueError(f"--out {args.out}: expected a file ending in .toml")
    if args.from_log is not None:
        given = [o for o, v in (("--plant", args.plant), ("--scenario", args.scenario),
                                ("--log", args.log), ("--max-velocity", args.max_velocity),
                                ("--max-torque", args.max_torque),
                                ("-i", args.interface), ("-c", args.channel)) if v is not None]
        if given:
            raise ValueError(f"--from: refits a log without moving anything; not with "
                             f"{', '.join(given)}")
        if not Path(args.from_log).is_file():
            raise ValueError(f"--from {args.from_log}: no such file")
        size = Path(args.from_log).stat().st_size
        if size > MAX_LOG_BYTES:
            raise ValueError(f"--from {args.from_log}: {size} bytes, more than the "
                             f"{MAX_LOG_BYTES} a refit reads")
    bus_given = args.interface is not None or args.channel is not None
    if args.from_log is None and args.bus != "external" and bus_given:
        raise ValueError(f"-i/-c: only with --bus external (not --bus {args.bus})")
    if args.bus == "external" and args.from_log is None:
        if args.interface is None:
            raise ValueError("--bus external: give the bus the drives are on (-i IFACE -c CHAN)")
        if args.plant is not None:
            raise ValueError("--plant: not with --bus external: the drives there simulate "
                             "their own plant (give it to drive-emulator --plant)")
    if args.log is not None:
        from gimbal_rt.log.simlog import check_out

        check_out(args.log, "--log")
    check_writable(args.out, "--out")
    if args.report is not None:
        d = Path(args.report)
        if d.exists() and not d.is_dir():
            raise ValueError(f"--report {args.report}: not a folder")
        # a new folder: that it can be made where it is named (a file tried there, removed)
        check_writable(d / "index.html" if d.is_dir() else d, "--report")


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.identify import excitation as ex
    from gimbal_rt.model import default_params

    _check(args)
    model = default_params()  # the nominal model, decided once here and handed down
    if args.from_log is not None:
        rec, source, excitation = _from_log(args.from_log)
        return _finish(args, rec, source, excitation, model)
    limits = ex.Limits(
        velocity=args.max_velocity if args.max_velocity is not None else ex.Limits.velocity,
        torque=args.max_torque if args.max_torque is not None else ex.Limits.torque)
    cfg = ex.ExcitationConfig(duration=args.duration)
    from gimbal_rt.sim.scenario import load_scenario, scenario_from_dict, with_plant

    scenario = (load_scenario(args.scenario) if args.scenario is not None
                else scenario_from_dict({"duration": 1.0}, "identify"))
    scenario = with_plant(scenario, args.plant)
    try:
        rec, plan_text = _excite(args, scenario, cfg, limits, model)
    except ex.LimitCrossed as exc:
        print(f"gimbal-rt identify: quick stop: {exc}", file=sys.stderr)
        return 1
    source = _sha256(args.log) if args.log is not None else hashlib.sha256(
        rec.q_meas.tobytes() + rec.qd_meas.tobytes() + rec.tau.tobytes()).hexdigest()[:16]
    return _finish(args, rec, source, plan_text, model)


def _excite(args: argparse.Namespace, scenario: Any, cfg: Any, limits: Any, model: Any
            ) -> tuple[Any, str]:
    from gimbal_rt.identify import excitation as ex
    from gimbal_rt.sim.runner import plant_hash, sim_hardware

    plans: list[ex.Plan] = []

    def plan_for(q0: Any) -> ex.Plan:
        plans.append(ex.build_plan(q0, cfg, limits, model))
        return plans[-1]

    hw = sim_hardware(scenario, bus=args.bus, interface=args.interface, channel=args.channel,
                      bitrate=args.bitrate, report=False)
    sink: Any = None
    try:
        sinks = []
        if args.log is not None:
            from gimbal_rt.log.sink import McapSink

            quantum = hw.torque_quantum
            sink = McapSink(args.log, metadata={
                "kind": "identify", "name": "identify",
                "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
                "params_hash": model.hash, "plant_hash": plant_hash(scenario, hw) or "unknown",
                "bus": args.bus, "clock": "lockstep", "faults": "[]",
                "torque_quantum": json.dumps(list(quantum) if quantum is not None else None),
                "identify": json.dumps({"duration": cfg.duration, "seed": cfg.seed,
                                        "limits": {"position": limits.position,
                                                   "velocity": limits.velocity,
                                                   "torque": limits.torque}})},
                lossless=True)
            if hasattr(hw, "frame_tap"):
                hw.frame_tap = sink.frame_tap
            sinks.append(sink.on_cycle)
        try:
            rec = ex.run_excitation(hw, plan_for, limits, model, sinks)
        except ex.LimitCrossed as exc:
            _log_segments(sink, exc.recording)
            raise
        _log_segments(sink, rec)
    finally:
        try:
            if sink is not None:
                if hasattr(hw, "frame_tap"):
                    hw.frame_tap = None
                sink.close()
                h = sink.health()
                if h["error"] is not None or h["dropped"]:
                    # the fit does not need the log, but its reader must know it is partial
                    print(f"gimbal-rt identify: warning: --log {args.log}: "
                          f"{h['dropped']} rows not logged ({h['error'] or 'queue full'})",
                          file=sys.stderr)
        finally:
            hw.close()
    return rec, plans[-1].describe()


def _log_segments(sink: Any, rec: Any) -> None:
    """The segments (which cycles are which phase, which are held out) into the log's
    metadata: what ``--from`` needs to refit it the same way."""
    if sink is not None:
        sink.update_metadata({"identify_segments": json.dumps(
            [s.as_dict() for s in rec.segments])})


def _from_log(path: str) -> tuple[Any, str, str]:
    import numpy as np

    from gimbal_rt.cycle.lifecycle import STATE_CODES, State
    from gimbal_rt.identify.excitation import Recording, Segment
    from gimbal_rt.log.reader import read_log

    log = read_log(path, frames=False)
    if log.n > MAX_LOG_CYCLES:
        raise ValueError(f"--from {path}: {log.n} cycles, more than the {MAX_LOG_CYCLES} a "
                         "refit takes")
    for name in ("q_meas", "qd_meas", "tau"):
        if not log.has(name):
            raise ValueError(f"--from {path}: the log has no {name!r} field")
    q = np.array(log.field("q_meas"), dtype=float)
    qd = np.array(log.field("qd_meas"), dtype=float)
    tau = np.array(log.field("tau"), dtype=float)
    if log.has("state"):
        running = (STATE_CODES[State.HOLDING], STATE_CODES[State.MOVING])
        off = ~np.isin(log.field("state"), running)
        q[off] = np.nan
        tau[off] = np.nan
    try:
        quantum = json.loads(log.metadata.get("torque_quantum", "null"))
    except ValueError:
        quantum = None
    if isinstance(quantum, list) and len(quantum) == 3 and all(
            isinstance(x, int | float) and x > 0 for x in quantum):
        tau = np.round(tau / np.array(quantum)) * np.array(quantum)  # as the drives took it
    segments: list[Segment] = []
    raw = log.metadata.get("identify_segments")
    if raw is not None:
        if len(raw) > MAX_SEGMENTS_TEXT:
            raise ValueError(f"--from {path}: metadata identify_segments longer than "
                             f"{MAX_SEGMENTS_TEXT} characters")
        try:
            segments = [Segment(str(s["kind"]), int(s["start"]), int(s["end"]),
                                int(s["axis"]), float(s["speed"]), bool(s["fit"]))
                        for s in json.loads(raw)]
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"--from {path}: metadata identify_segments malformed "
                             f"({exc})") from None
        for n, seg in enumerate(segments):
            if (seg.kind not in ("multisine", "sweep", "move", "hold") or seg.axis not in
                    (-1, 0, 1, 2) or not 0 <= seg.start <= seg.end <= log.n
                    or (seg.kind == "sweep") != (seg.axis >= 0)):
                raise ValueError(f"--from {path}: metadata identify_segments[{n}]: not a "
                                 f"segment of this log ({seg.as_dict()})")
    rec = Recording(q, qd, tau, segments, log.dt)
    what = (f"refit of {Path(path).name} ({log.metadata.get('kind', '?')} log, "
            f"{rec.cycles} cycles)")
    return rec, _sha256(path), what


def _finish(args: argparse.Namespace, rec: Any, source: str, excitation: str,
            nominal: Any) -> int:
    from gimbal_rt.identify import fit as ft
    from gimbal_rt.model.params import params_to_toml

    s = ft.samples(rec)
    result = ft.fit(s, nominal, rec=rec)
    params, mismatch = ft.physical_params(result, nominal)
    made = datetime.now(UTC).isoformat(timespec="seconds")
    comment = ft.params_comment(result, made, source, excitation, mismatch)
    print(ft.report(result))
    Path(args.out).write_text(params_to_toml(params, comment))
    print(f"gimbal-rt identify: wrote {args.out} (parameters {params.hash})")
    if args.report is not None:
        from gimbal_rt.identify.report import write_identify_report

        page = write_identify_report(args.report, rec, result, nominal, params, source,
                                     excitation)
        print(f"gimbal-rt identify: wrote {page}")
    return 0
