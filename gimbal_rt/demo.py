"""``gimbal-rt demo``: the main job on the embedded default, for ``make demo``.

Owns nothing but the choice of what the demo runs and telling where its output went. Must not
implement any of the jobs it calls.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.model import openloop

    out = Path(args.out)
    result = openloop.study(20.0)
    files = openloop.write_report(result, out / "openloop")
    numbers = result["numbers"]["link2_velocity_vs_full"]
    print("open-loop study (thesis Fig 2.3-2.5, 3.1, 3.4): link 2 velocity vs the full model, "
          f"decoupled RMS {numbers['decoupled']['rms_rad_s']:.4f} rad/s, "
          f"simplified RMS {numbers['simplified']['rms_rad_s']:.4f} rad/s")
    print(f"report: {files[0].parent.resolve()}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded default (make demo)")
    p.add_argument("--out", default="out", help="output folder (default out)")
    p.set_defaults(func=run)
