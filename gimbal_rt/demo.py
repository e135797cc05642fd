"""``gimbal-rt demo``: the main job on the embedded default, for ``make demo``.

Owns the choice of what the demo runs and telling where its output went: the thesis' flagship
experiment (Table 4.2's pointing path with the sensor faults of Tables 5.2-5.5 and the FTC on)
through the whole stack on the embedded fieldbus (master + three emulated CiA-402 drives on a
python-can virtual bus), then the same path fault-free and with the faults but no FTC for
comparison, and the open-loop model study. Must not implement any of the jobs it calls.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
MAIN = "table-4-2-faults-ftc.toml"
# the same controller and gains as MAIN: fault-free (FTC on), and with the faults but no FTC
COMPARE = ("table-4-2-ftc.toml", "table-4-2-faults-noftc.toml")


def _run(scenario: Any, params: Any, gains: Any) -> Any:
    from gimbal_rt.sim.runner import run_scenario

    return run_scenario(scenario, bus="embedded", params=params, gains=gains)


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.cliutil import check_writable
    from gimbal_rt.model import default_params, openloop
    from gimbal_rt.sim.plots import plot_run
    from gimbal_rt.sim.runner import scenario_gains
    from gimbal_rt.sim.scenario import load_scenario
    from gimbal_rt.sim.summary import json_default

    out = Path(args.out)
    scenarios = Path(args.scenarios)
    # Every input is read before the first run starts: a bad file fails now, not minutes in.
    loaded = {name: load_scenario(scenarios / name) for name in (MAIN, *COMPARE)}
    params = default_params()  # the controller's model, decided once for every run
    gains = {name: scenario_gains(sc, params) for name, sc in loaded.items()}
    out.mkdir(parents=True, exist_ok=True)
    check_writable(out / "summary.json", "--out")
    print(f"running {MAIN} on the embedded fieldbus (3 emulated CiA-402 drives, virtual bus)")
    from gimbal_rt.log.report import write_report
    from gimbal_rt.log.simlog import run_scenario_logged

    log = out / (Path(MAIN).stem + ".mcap")  # every cycle and bus frame, MCAP (gimbal_rt.log)
    main = run_scenario_logged(loaded[MAIN], bus=True, out=log, params=params,
                               gains=gains[MAIN])
    (out / "summary.json").write_text(json.dumps(main.summary, indent=2,
                                                 default=json_default) + "\n")
    page = write_report(log, out / "report")
    files = plot_run(main.record, main.summary, out)
    rows = [(MAIN, main.summary)]
    for name in COMPARE:
        rows.append((name, _run(loaded[name], params, gains[name]).summary))
    result = openloop.study(20.0)
    openloop.write_report(result, out / "openloop")
    print()
    print(f"{'scenario':32s} {'pointing RMS':>13s} {'max':>9s} {'max |tau|':>10s} "
          f"{'x real time':>12s}")
    for name, s in rows:
        pe = s["pointing_error_deg"]
        tau = max(a["max_abs_torque_nm"] for a in s["axes"])
        print(f"{name:32s} {pe['rms']:11.3f} deg {pe['max']:7.3f} deg {tau:8.2f} Nm "
              f"{s['realtime_factor']:10.1f}x")
    g = main.summary["goals"]
    print("error at each arrive time (deg): "
          + ", ".join(f"{x['error_deg_at_arrive']:.3f}" for x in g if x["accepted"]))
    load = main.summary.get("fieldbus", {}).get("bus_load") or {}
    if load:
        print(f"bus load at 1 kHz, 1 Mbit/s: {load['cyclic_nominal_pct']:.1f} % nominal, "
              f"{load['cyclic_worst_pct']:.1f} % worst case (SYNC + PDOs)")
    print()
    print(f"log (MCAP: every cycle, bus frames, /tf; replay, Foxglove): {log.resolve()}")
    print(f"HTML report: {page.resolve()}")
    print(f"summary: {(out / 'summary.json').resolve()}")
    print(f"report: {', '.join(str(f.resolve()) for f in files)}")
    print(f"open-loop model study: {(out / 'openloop').resolve()}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded default (make demo)")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--scenarios", default=str(SCENARIOS),
                   help="folder of the shipped scenarios")
    p.set_defaults(func=run)
