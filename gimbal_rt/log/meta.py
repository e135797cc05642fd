"""The log's metadata record: what a file must carry to describe and re-run itself.

Owns the keys of the MCAP Metadata record ``gimbal_rt`` (all values strings; JSON where noted):

- ``kind``: "sim" | "service" | "replay"; ``name``; ``started_utc``;
- ``start_unix_ns``, ``start_monotonic_ns`` (:func:`clock_origin`, added by the writer as it
  opens each file): the wall clock (Unix ns, UTC) and CLOCK_MONOTONIC (ns) read together; they
  map the monotonic ``wall_t`` of the bus frames to wall time (gimbal_rt.log.export);
- ``scenario_toml`` (sim) or ``service_toml`` (service): the file's text, as run;
  ``scenario_path`` / ``service_path``: where it was;
- ``gains_toml`` (the gains as run, in gimbal_rt.synthesis.gains' own format), ``gains_sha256``,
  ``params_hash`` (gimbal_rt.model.GimbalParams.hash, the controller's model), ``params_toml``
  (that model as a parameter file, gimbal_rt.model.params.params_to_toml: exact floats, so
  replay rebuilds the same model, hash checked), ``params_path`` (the ``--params`` /
  ``[model] params`` file it came from, "" for the shipped parameters); ``plant_hash``
  (sim: the simulated plant's hash, set by gimbal_rt.log.simlog; "" when unknown);
- ``torque_quantum`` (JSON list or null), ``torque_limit`` (JSON list), ``faults`` (JSON: the
  injected sensor faults of a simulation, for the report), ``bus``, ``clock``;
- ``versions`` (JSON: gimbal_rt, python, numpy, mcap, foxglove-sdk, python-can);
- ``q_meas_start``, ``qd_meas_start`` (service: JSON, the measurements the hardware held when
  cycle 0 began; with ``torque_quantum`` a later update record, see gimbal_rt.log.writer);
- the writer adds ``fields`` (JSON record layout), ``dt``, ``time_base_ns``, ``file_index``.
Must not open logs or run anything.
"""

from __future__ import annotations

import hashlib
import json
import platform
import tempfile
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from importlib import metadata as im
from pathlib import Path
from typing import Any

__all__ = ["versions", "gains_toml", "sim_metadata", "service_metadata", "common_metadata",
           "clock_origin"]


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("gimbal_rt", "numpy", "mcap", "foxglove-sdk", "python-can"):
        try:
            out[dist] = im.version(dist)
        except im.PackageNotFoundError:
            out[dist] = "unknown"
    return out


def gains_toml(gains: Any) -> str:
    """The gains as TOML text, written by gimbal_rt.synthesis.gains.save_gains (exact floats)."""
    from gimbal_rt.synthesis.gains import save_gains

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "gains.toml"
        save_gains(gains, p)
        return p.read_text()


def clock_origin() -> dict[str, str]:
    """``start_unix_ns`` and ``start_monotonic_ns``: both clocks read back to back (the
    monotonic one between two wall readings, so the pair is off by at most half their gap)."""
    w0 = time.time_ns()
    mono = time.monotonic_ns()
    w1 = time.time_ns()
    return {"start_unix_ns": str((w0 + w1) // 2), "start_monotonic_ns": str(mono)}


def _triple(v: Any) -> list[float] | None:
    if v is None:
        return None
    return [float(x) for x in v]


def common_metadata(kind: str, name: str, gains: Any, params: Any,
                    torque_quantum: Sequence[float] | None,
                    torque_limit: Sequence[float] | None,
                    params_path: str | None = None) -> dict[str, str]:
    """The keys every log carries; ``params``: the controller's model as run (required: the
    caller decided it), ``params_path``: the file it was loaded from (None: shipped)."""
    from gimbal_rt.model.params import params_to_toml

    text = gains_toml(gains)
    return {
        "kind": kind, "name": name,
        "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "gains_toml": text, "gains_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "params_hash": str(params.hash), "params_toml": params_to_toml(params),
        "params_path": params_path or "",
        "torque_quantum": json.dumps(_triple(torque_quantum)),
        "torque_limit": json.dumps(_triple(torque_limit)),
        "versions": json.dumps(versions()),
    }


def sim_metadata(scenario: Any, scenario_text: str, gains: Any, params: Any,
                 hardware: Any, bus: str, realtime: bool,
                 params_path: str | None = None) -> dict[str, str]:
    """For ``gimbal-rt sim`` (``scenario``: gimbal_rt.sim.scenario.Scenario)."""
    md = common_metadata("sim", scenario.name, gains, params,
                         getattr(hardware, "torque_quantum", None),
                         scenario.controller.ipd.torque_limit, params_path)
    faults = [{"axis": f.axis, "sensor": f.sensor, "start": f.start,
               "end": f.end if f.end != float("inf") else None, "gain": f.gain,
               "offset": f.offset, "drift": f.drift} for f in scenario.faults]
    md.update({"scenario_toml": scenario_text, "scenario_path": str(scenario.source),
               "faults": json.dumps(faults), "bus": bus,
               "clock": "realtime" if realtime else "lockstep"})
    return md


def service_metadata(spec: Any, config_text: str, config_path: str, hardware: Any,
                     bus: Mapping[str, Any] | None = None,
                     params_path: str | None = None) -> dict[str, str]:
    """For ``gimbal-rt run`` (``spec``: the service's CycleSpec, whose ``params`` is the model
    the service decided)."""
    if spec.params is None:
        raise ValueError("service metadata: the spec carries no model (CycleSpec.params)")
    md = common_metadata("service", spec.name, spec.gains, spec.params,
                         getattr(hardware, "torque_quantum", None),
                         spec.controller.ipd.torque_limit, params_path)
    md.update({"service_toml": config_text, "service_path": config_path, "faults": "[]",
               "bus": json.dumps(dict(bus or {})), "clock": "realtime"})
    return md
