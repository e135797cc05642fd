"""``gimbal-rt commission``: identify the gimbal, re-design its gains on the result, prove it.

Owns the ``commission`` sub-command: the excitation and fit of ``gimbal-rt identify`` (the
same path: gimbal_rt.identify.cli's excitation on the same hardware, gimbal_rt.identify.fit),
link 3's centre of mass put on its axis where the fit cannot tell it from there (the form the
controller's model needs, :func:`gimbal_rt.identify.fit.link3_on_axis`), the synthesis of
gimbal_rt.synthesis on the result (by default the robust spec, gimbal_rt/data/robust-spec.toml,
and where the identified model cannot meet it over the plant family's box, ``FALLBACK_SPEC``
here: the same pole regions over the box an identified model is known to within), a short
verification motion on the drives with the old model and gains and with the new (the first
leg of thesis Table 4.2 through the planner, its pointing error from the encoders:
``q_meas`` against the reference, not the simulator's truth), and the files ``run`` takes:
``DIR/params.toml``, ``DIR/gains.toml`` and ``DIR/service.toml`` (a ``[model]`` snippet,
checked with the service's own config loader). Must not hold excitation, fitting, synthesis
or cycle logic (their modules), nor change anything outside ``--out-dir`` (and ``--log``).

Everything a user can get wrong is checked before anything moves (one line on stderr, exit
2): the options, ``--out-dir`` (made if missing, its files writable), the plant, spec and old
model files, the durations. A limit crossed mid-excitation: a quick stop, one line, exit 1,
nothing written; a design the spec cannot meet on the identified model: one line, exit 1,
``DIR/params.toml`` written (the identification stands), no gains.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from gimbal_rt.cliutil import add_bus_options

__all__ = ["register", "run", "Verification", "verify_scenario", "encoder_pointing",
           "VERIFY_DURATION", "VERIFY_TARGET", "DEFAULT_SPEC", "FALLBACK_SPEC"]

#: Gimbal time of each verification run (s) and the range allowed; its goal arrives
#: VERIFY_REST s before the end (the rest after the move is part of what is measured).
VERIFY_DURATION = 12.0
VERIFY_RANGE = (4.0, 50.0)
VERIFY_REST = 2.0
#: The goal of the verification: thesis Table 4.2's first waypoint after the start pose.
VERIFY_TARGET = (1.0, 1.0, 0.0)


def _data_file(name: str, package: str = "gimbal_rt.data") -> Path:
    return Path(str(resources.files(package).joinpath(name)))


#: The default design spec (gimbal_rt/data), and the one tried when the identified model
#: cannot meet it (here): the same pole regions over an identified model's box.
DEFAULT_SPEC = "robust-spec.toml"
FALLBACK_SPEC = "commission-spec.toml"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "commission", help="identify the gimbal, re-design its gains, verify on the drives",
        description="Identify the gimbal through its drives (as gimbal-rt identify), design "
                    "gains on the identified model (as gimbal-rt synth, the robust spec by "
                    "default), run a short verification motion with the old and the new "
                    "model and gains, print the pointing error of each from the encoders, "
                    "and write DIR/params.toml, DIR/gains.toml and DIR/service.toml (the "
                    "[model] section gimbal-rt run --config takes). See docs/identify.md.")
    p.add_argument("--out-dir", required=True, metavar="DIR",
                   help="folder for params.toml, gains.toml and service.toml (made if missing)")
    p.add_argument("--plant", metavar="FILE",
                   help="parameter file of the simulated gimbal (default: the shipped one; "
                        "not with --bus external)")
    add_bus_options(p)
    p.add_argument("--log", metavar="FILE.mcap",
                   help="log every cycle of the identification to this MCAP file")
    p.add_argument("--duration", type=float, default=120.0,
                   help="gimbal time of the identification's excitation, s (20 .. 120, "
                        "default 120)")
    p.add_argument("--spec", metavar="FILE",
                   help="design spec of the new gains (default: gimbal_rt/data/robust-spec.toml, "
                        "and if the identified model cannot meet it, gimbal_rt/identify/"
                        "commission-spec.toml: its pole regions over the identified model's "
                        "box)")
    p.add_argument("--old-params", metavar="FILE",
                   help="the model the gimbal ran with so far (default: the shipped one, what "
                        "gimbal-rt run takes without [model] params)")
    p.add_argument("--old-gains", metavar="FILE",
                   help="the gains it ran with so far, computed for --old-params (default: "
                        "what gimbal-rt run takes without [model] gains: the shipped gains "
                        "for that model)")
    p.add_argument("--verify-duration", type=float, default=VERIFY_DURATION, metavar="S",
                   help=f"gimbal time of each verification run, s ({VERIFY_RANGE[0]:g} .. "
                        f"{VERIFY_RANGE[1]:g}, default {VERIFY_DURATION:g})")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class Verification:
    """Pointing error (deg) of one verification run, from the encoders; ``truth_rms``: the
    simulator's true-state figure where there is one (NaN on real drives)."""

    label: str
    rms_deg: float
    max_deg: float
    truth_rms: float


@dataclass(frozen=True)
class _Checked:
    out_dir: Path
    specs: list[tuple[Path, Any]]  # tried in turn until one is met
    old_params: Any
    old_gains: Any
    scenario: Any
    cfg: Any


def _in_option(option: str, path: str | Path, exc: Exception) -> ValueError:
    msg = str(exc)
    return ValueError(f"{option} {msg}" if msg.startswith(f"{path}") else
                      f"{option} {path}: {msg}")


def _check(args: argparse.Namespace) -> _Checked:
    """Every input, before anything moves (ValueError: the one line)."""
    from gimbal_rt.cliutil import check_writable
    from gimbal_rt.identify.excitation import ExcitationConfig
    from gimbal_rt.model import default_params, load_params
    from gimbal_rt.sim.scenario import scenario_from_dict, with_plant
    from gimbal_rt.synthesis.gains import default_gains, load_gains
    from gimbal_rt.synthesis.spec import load_spec

    bus_given = args.interface is not None or args.channel is not None
    if args.bus != "external" and bus_given:
        raise ValueError(f"-i/-c: only with --bus external (not --bus {args.bus})")
    if args.bus == "external":
        if args.interface is None:
            raise ValueError("--bus external: give the bus the drives are on (-i IFACE -c CHAN)")
        if args.plant is not None:
            raise ValueError("--plant: not with --bus external: the drives there simulate "
                             "their own plant (give it to drive-emulator --plant)")
    d = float(args.verify_duration)
    if not (math.isfinite(d) and VERIFY_RANGE[0] <= d <= VERIFY_RANGE[1]):
        raise ValueError(f"--verify-duration: must be in [{VERIFY_RANGE[0]:g}, "
                         f"{VERIFY_RANGE[1]:g}] s, got {args.verify_duration:g}")
    cfg = ExcitationConfig(duration=args.duration)
    if args.log is not None:
        log = Path(args.log)
        if log.suffix != ".mcap":
            raise ValueError(f"--log {args.log}: expected a file ending in .mcap")
        check_writable(log, "--log")
    paths = ([Path(args.spec)] if args.spec is not None
             else [_data_file(DEFAULT_SPEC), _data_file(FALLBACK_SPEC, "gimbal_rt.identify")])
    specs = []
    for path in paths:
        try:
            specs.append((path, load_spec(path)))
        except (ValueError, OSError) as exc:
            raise _in_option("--spec", path, exc) from None
    try:
        old_params = (load_params(args.old_params) if args.old_params is not None
                      else default_params())
    except (ValueError, OSError) as exc:
        raise _in_option("--old-params", args.old_params, exc) from None
    try:
        # what run takes without [model] gains: the shipped gains if made for the model
        old_gains = (load_gains(args.old_gains, old_params) if args.old_gains is not None
                     else default_gains(old_params))
    except (ValueError, OSError) as exc:
        raise _in_option("--old-gains", args.old_gains, exc) from None
    scenario = with_plant(scenario_from_dict({"duration": 1.0}, "commission"), args.plant)
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out-dir {out}: not a folder")
    if not out.exists():
        if not out.parent.is_dir():
            raise ValueError(f"--out-dir {out}: no such folder {out.parent}")
        try:
            out.mkdir()
        except OSError as exc:
            raise ValueError(f"--out-dir {out}: cannot make it ({exc.strerror or exc})") from None
    for name in ("params.toml", "gains.toml", "service.toml"):
        check_writable(out / name, "--out-dir")
    return _Checked(out, specs, old_params, old_gains, scenario, cfg)


def verify_scenario(plant: Any, duration: float = VERIFY_DURATION, seed: int = 1) -> Any:
    """The verification motion: from rest at q = 0, Table 4.2's first goal through the planner
    at the cycle rate with the feed-forward, arriving ``VERIFY_REST`` s before the end."""
    from gimbal_rt.sim.scenario import scenario_from_dict

    sc = scenario_from_dict({
        "name": "commission-verify", "duration": duration, "seed": seed,
        "initial": {"q": [0.0, 0.0, 0.0]},
        "controller": {"mode": "lpv", "feedforward": True},
        "planner": {"sample_rate_hz": 1000.0},
        "goal": [{"at": 0.0, "target": list(VERIFY_TARGET), "tilt": 0.0,
                  "arrive": duration - VERIFY_REST, "queue": True}]}, "commission-verify")
    return replace(sc, plant=plant, plant_path=None)


def encoder_pointing(q_meas: np.ndarray, q_ref: np.ndarray) -> tuple[float, float]:
    """(rms, max) in degrees of the angle between the optical axis at the measured joint
    angles and at the reference, over the rows given."""
    from gimbal_rt.model.kinematics import optical_axis_frame0

    def axes(q: np.ndarray) -> np.ndarray:
        return np.array([optical_axis_frame0(float(a), float(b), float(c)) for a, b, c in q])

    a, b = axes(q_meas), axes(q_ref)
    ang = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))
    return (math.degrees(math.sqrt(float(np.mean(ang * ang)))),
            math.degrees(float(np.max(ang))))


def _verify(args: argparse.Namespace, label: str, scenario: Any, params: Any,
            gains: Any) -> Verification:
    from gimbal_rt.sim.runner import run_scenario, sim_hardware

    hw = sim_hardware(scenario, bus=args.bus, interface=args.interface, channel=args.channel,
                      bitrate=args.bitrate, report=False)
    try:
        res = run_scenario(scenario, hardware=hw, params=params, gains=gains, record=True)
    finally:
        hw.close()
    rec = res.record
    assert rec is not None  # record=True
    rms, mx = encoder_pointing(rec.field("q_meas"), rec.field("q_ref"))
    truth = float(res.summary["pointing_error_deg"]["rms"])
    return Verification(label, rms, mx, truth if math.isfinite(truth) else math.nan)


def _fail(msg: str, code: int) -> int:
    one_line = "; ".join(line.strip() for line in msg.splitlines() if line.strip())
    print(f"gimbal-rt commission: error: {one_line}", file=sys.stderr)
    return code


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.identify import excitation as ex
    from gimbal_rt.identify import fit as ft
    from gimbal_rt.identify.cli import _excite, _sha256
    from gimbal_rt.model import default_params, load_params
    from gimbal_rt.model.params import params_to_toml
    from gimbal_rt.service.config import load_config
    from gimbal_rt.synthesis.design import synthesize
    from gimbal_rt.synthesis.gains import load_gains, save_gains
    from gimbal_rt.synthesis.lmi import SynthesisError
    from gimbal_rt.synthesis.report import format_report

    c = _check(args)
    nominal = default_params()  # the excitation's and the fit's reference, as identify's
    try:
        rec, excitation = _excite(args, c.scenario, c.cfg, ex.Limits(), nominal)
    except ex.LimitCrossed as exc:
        return _fail(f"quick stop: {exc}", 1)
    source = _sha256(args.log) if args.log is not None else hashlib.sha256(
        rec.q_meas.tobytes() + rec.qd_meas.tobytes() + rec.tau.tobytes()).hexdigest()[:16]
    result = ft.fit(ft.samples(rec), nominal, rec=rec)
    physical, mismatch = ft.physical_params(result, nominal)
    print(ft.report(result))
    try:
        model = ft.link3_on_axis(physical, result)
    except ValueError as exc:
        return _fail(str(exc), 1)
    made = datetime.now(UTC).isoformat(timespec="seconds")
    how = _how(args)
    comment = (f"Made by {how}\n"
               "link 3's centre of mass put on its axis (not told from it by the fit: "
               "gimbal_rt.identify.fit.link3_on_axis)\n"
               + ft.params_comment(result, made, source, excitation, mismatch))
    params_file = c.out_dir / "params.toml"
    params_file.write_text(params_to_toml(model, comment))
    model = load_params(params_file)  # the file's numbers, to the bit: the gains' hash is its
    print(f"gimbal-rt commission: wrote {params_file} (parameters {model.hash})")
    gains = None
    for n, (spec_path, spec) in enumerate(c.specs):
        print(f"gimbal-rt commission: designing gains on it ({spec_path.name})")
        try:
            gains = synthesize(model, spec)
            break
        except (SynthesisError, ValueError) as exc:
            if n == len(c.specs) - 1:
                return _fail(f"{spec_path}: infeasible on the identified model: {exc}", 1)
            print(f"gimbal-rt commission: {spec_path.name} not met on the identified model "
                  f"({exc}); next: {c.specs[n + 1][0].name}")
    assert gains is not None  # the loop ends in a design or returns
    print(format_report(gains))
    gains_file = c.out_dir / "gains.toml"
    save_gains(gains, gains_file)
    shipped = args.spec is None  # a spec of the package: named, not its install path
    where = f"the shipped {spec_path.name}" if shipped else str(spec_path)
    gains_file.write_text(f"# Made by {how}\n# spec {where}\n"
                          + gains_file.read_text())
    gains = load_gains(gains_file, model)
    service_file = c.out_dir / "service.toml"
    service_file.write_text(
        f"# The controller's model and gains from {how}, made {made}.\n"
        "# Merge this [model] section into the service's config (gimbal-rt run --config);\n"
        "# relative paths are taken from this file's folder.\n"
        "[model]\nparams = \"params.toml\"\ngains = \"gains.toml\"\n")
    load_config(service_file)  # run's own loader: refuses what run would refuse
    print(f"gimbal-rt commission: wrote {gains_file}, {service_file}")
    sc = verify_scenario(c.scenario.plant, float(args.verify_duration))
    runs = [_verify(args, "old", sc, c.old_params, c.old_gains),
            _verify(args, "new", sc, model, gains)]
    print(f"verification: Table 4.2's first goal {VERIFY_TARGET} through the planner, "
          f"{args.verify_duration:g} s of gimbal time each; pointing error from the encoders")
    for v in runs:
        truth = "" if math.isnan(v.truth_rms) else f" (simulator's truth rms {v.truth_rms:.5f})"
        print(f"  {v.label} model and gains: rms {v.rms_deg:.5f} deg, max {v.max_deg:.5f} "
              f"deg{truth}")
    return 0


def _how(args: argparse.Namespace) -> str:
    where = (f"--bus external -i {args.interface}" + (f" -c {args.channel}" if args.channel
                                                         else "")
             if args.bus == "external" else f"--bus {args.bus}")
    plant = f" --plant {args.plant}" if args.plant is not None else ""
    spec = f" --spec {args.spec}" if args.spec is not None else ""
    return f"gimbal-rt commission {where}{plant} --duration {args.duration:g}{spec}"
