"""Robustness benchmark (issue 21), run by `make bench` only: Table 4.2 on plants that are not
the controller's model.

Plants: tests/bench/robust.py's set: the nominal model, ``GIMBAL_ROBUST_BENCH_N`` (default 50)
seeded members of the plant family (docs/model.md "The plant family") and its four corners.
Each runs busless (``--bus none``), lockstep, the whole 50 s scenario, with the product's
default (scenarios/table-4-2.toml: LPV + feed-forward on the robust gains) and the drives'
own CSP cascade (scenarios/table-4-2-drive-pid.toml), over the CPUs this process may use.

Budgets (issue 21): on every plant, LPV + FF pointing RMS <= drive-pid's on the same plant;
the LPV median <= 0.5 x drive-pid's median; on the nominal plant <= 0.026 deg (2x the 0.013
deg of the thesis gains it replaced). Prints median / p95 / max per controller and writes
out/bench/robustness.png (docs/robustness.png is a copy, shown in docs/model.md).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from robust import N_PLANTS, ROOT, Run, plants, run_all

CONTROLLERS = ("lpv-ff", "drive-pid")
NOMINAL_RMS_DEG = 0.026  # 2 x the 0.013 deg the thesis gains give on the model itself
MEDIAN_RATIO = 0.5
OUT = ROOT / "out" / "bench" / "robustness.png"


def _plot(runs: list[Run], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    for i, c in enumerate(CONTROLLERS):
        rms = np.array([r.rms_deg for r in runs if r.controller == c and r.plant != "nominal"])
        jitter = np.linspace(-0.15, 0.15, len(rms))
        ax.scatter(i + jitter, rms, s=12, alpha=0.6, label=None)
        ax.boxplot([rms], positions=[i], widths=0.45, showfliers=False)
        nom = [r.rms_deg for r in runs if r.controller == c and r.plant == "nominal"]
        ax.scatter([i], nom, marker="*", s=160, color="k", zorder=5,
                   label="nominal plant (the model)" if i == 0 else None)
    ax.set_xticks(range(len(CONTROLLERS)),
                  ["LPV + feed-forward (robust gains)", "drive-pid (CSP cascade)"])
    ax.set_yscale("log")
    ax.set_ylabel("pointing error RMS (deg)")
    n = len({r.plant for r in runs}) - 1
    ax.set_title(f"Table 4.2 busless on {n} plants of the family (+ the nominal)")
    ax.grid(True, which="both", axis="y", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def test_robustness_on_the_plant_family() -> None:
    n = int(os.environ.get("GIMBAL_ROBUST_BENCH_N", str(N_PLANTS)))
    ps = plants(n)
    runs = run_all(ps, CONTROLLERS)
    by = {(r.plant, r.controller): r for r in runs}
    drawn = [p.name for p in ps if p.name != "nominal"]
    print(f"\nrobustness: Table 4.2 busless on {len(drawn)} plants + nominal")
    stats = {}
    for c in CONTROLLERS:
        rms = np.array([by[(p, c)].rms_deg for p in drawn])
        mx = np.array([by[(p, c)].max_deg for p in drawn])
        stats[c] = (float(np.median(rms)), float(np.percentile(rms, 95)), float(rms.max()))
        print(f"  {c:10s} pointing RMS deg: median {stats[c][0]:.4f}  p95 {stats[c][1]:.4f}  "
              f"max {stats[c][2]:.4f}  (max error: median {np.median(mx):.3f}, "
              f"max {mx.max():.3f}); nominal {by[('nominal', c)].rms_deg:.4f}")
    worst = max(drawn, key=lambda p: by[(p, "lpv-ff")].rms_deg / by[(p, "drive-pid")].rms_deg)
    print(f"  worst LPV/drive-pid ratio: {worst} "
          f"{by[(worst, 'lpv-ff')].rms_deg:.4f} / {by[(worst, 'drive-pid')].rms_deg:.4f}")
    _plot(runs, OUT)
    print(f"  plot: {OUT}")
    losers = [(p, by[(p, "lpv-ff")].rms_deg, by[(p, "drive-pid")].rms_deg) for p in drawn
              if not by[(p, "lpv-ff")].rms_deg <= by[(p, "drive-pid")].rms_deg]
    assert not losers, f"LPV + FF worse than drive-pid on {losers}"
    assert stats["lpv-ff"][0] <= MEDIAN_RATIO * stats["drive-pid"][0], stats
    assert by[("nominal", "lpv-ff")].rms_deg <= NOMINAL_RMS_DEG, by[("nominal", "lpv-ff")]
