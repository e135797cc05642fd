"""The Foxglove layout of a gimbal_rt log or live server (deploy/foxglove-layout.json).

Owns :func:`build_layout`, written with foxglove-sdk's own layout model (foxglove.layouts): a
3D panel on ``/tf`` and ``/gimbal/target`` (fixed frame ``base``), per-axis plots of
reference / measured / estimated / true angle, torques, the fault estimates, the events and the
goals. ``python -m gimbal_rt.log.layout`` writes the deploy file. Must not read logs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["build_layout", "DEPLOY_FILE"]

DEPLOY_FILE = Path(__file__).resolve().parents[2] / "deploy" / "foxglove-layout.json"


def build_layout() -> str:
    import foxglove.layouts as fl

    def axis_plot(i: int) -> fl.PlotPanel:
        return fl.PlotPanel(title=f"axis {i + 1} (rad)", config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=f"/gimbal/cycle.q_ref[{i}]", label="reference"),
            fl.PlotSeries(value=f"/gimbal/cycle.q_meas[{i}]", label="measured"),
            fl.PlotSeries(value=f"/gimbal/cycle.q_hat[{i}]", label="estimate"),
            fl.PlotSeries(value=f"/gimbal/truth.q[{i}]", label="true (simulation)"),
        ], show_legend=True))

    def fault_plot(what: str) -> fl.PlotPanel:
        return fl.PlotPanel(title=f"fault estimate {what}", config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=f"/gimbal/cycle.{what}[{i}]", label=f"axis {i + 1}")
            for i in range(3)], show_legend=True))

    torques = fl.PlotPanel(title="torque (N m)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"/gimbal/cycle.tau[{i}]", label=f"tau{i + 1}") for i in range(3)],
        show_legend=True))
    three_d = fl.ThreeDeePanel(config=fl.ThreeDeeConfig(fixed_frame="base", follow_tf="base"))
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=1, content=fl.RawMessagesPanel(
            config=fl.RawMessagesConfig(topic_path="/gimbal/events"))),
        fl.SplitItem(proportion=1, content=fl.RawMessagesPanel(
            config=fl.RawMessagesConfig(topic_path="/gimbal/goal"))),
    ])
    middle = fl.SplitContainer(direction="column", items=[
        *(fl.SplitItem(proportion=1, content=axis_plot(i)) for i in range(3)),
        fl.SplitItem(proportion=1, content=torques)])
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=fault_plot(w))
        for w in ("gamma_q", "offset_q", "gamma_qd", "offset_qd")])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=left), fl.SplitItem(proportion=2, content=middle),
        fl.SplitItem(proportion=1, content=right)]))
    return json.dumps(json.loads(layout.to_json()), indent=1) + "\n"


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else DEPLOY_FILE
    out.write_text(build_layout())
    print(f"layout written to {out}")
