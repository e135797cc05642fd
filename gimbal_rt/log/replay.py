"""``gimbal-rt replay run.mcap [--verify | --gains OTHER.toml --out whatif.mcap]``.

Owns :class:`ReplayHardware` (a gimbal_rt.hardware.Hardware that plays the logged measured
inputs back: ``q_meas`` / ``qd_meas`` per cycle, ``fresh`` False over the cycles a logged
``bridged`` run covers (the values before it kept, as the hardware keeps them), ``health()``
the typed cause of a logged ``quick_stop`` (a stall logged on that cycle too changes nothing:
only the stall is the wall clock's), ``enabled`` following the logged state changes, the
logged truth), :func:`spec_from_log` (the CycleSpec rebuilt from the
metadata by the same functions the run used: gimbal_rt.sim.runner.spec_from_scenario for a
simulation, gimbal_rt.service.spec.build_spec for the service, whose logged goals and
commands are scheduled back into the inbox at their cycles) and :func:`replay` (the one
:class:`gimbal_rt.cycle.Cycle` on them, lockstep; ``verify``: every row compared bit for bit
with the log, wall-clock fields aside, the first difference raised as :class:`ReplayMismatch`
naming cycle and field).

Mode "drive-pid" (the cycle sends position targets; the drives' own cascades close the loop,
over the bus or in the busless model): the torques the drives reported are the row's ``tau``,
an input here like the measurements; what --verify compares is what the cycle computes and
records, ``q_ref`` (the targets it sent) first. Logs of ``--bus external`` replay like the
others (the measurements came over the bus).

A service log whose run the loop's own timing quick-stopped (deadline misses in a row, a
stall: ``cause_kind`` loop_stalled; in logs before the typed cause, the text "loop: ..."):
replayed and verified up to the cycle before, and said so
(``ReplayResult.note``).

Limits (refused with a message): a log that is not the first of a rotated series (the
controller's state at its start is not in it), scenarios with ``[ftc] open_loop`` (the
fault-free sensors they close the loop on are not logged), a log whose controller's model
cannot be rebuilt (:func:`model_from_log`: its ``params_toml`` missing, malformed or not of
the logged ``params_hash``; a log without ``params_toml`` replays only if its hash is the
shipped parameters'). The model and the gains are the log's own, never this build's defaults.
Must not change the log.
"""

from __future__ import annotations

import json
import math
import tempfile
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.hardware import Cause, CauseKind, NoBus
from gimbal_rt.log import channels as ch
from gimbal_rt.log.reader import LogData, LogError, read_log

__all__ = ["ReplayHardware", "ReplayMismatch", "ReplayResult", "spec_from_log", "replay",
           "gains_from_text", "model_from_log"]


class ReplayMismatch(Exception):
    def __init__(self, k: int, field: str, logged: float, replayed: float) -> None:
        super().__init__(f"cycle {k}: {field}: logged {logged!r}, replayed {replayed!r}")
        self.k, self.field, self.logged, self.replayed = k, field, logged, replayed


@dataclass
class ReplayResult:
    cycles: int
    verified: bool
    files: list[str]
    #: Why the replay ended before the log did (None: it replayed every cycle).
    note: str | None = None


def _loop_stop(data: dict[str, Any]) -> bool:
    """A quick stop's data names the loop's own timing (kind loop_stalled; logs before the
    typed cause: the text "loop: ...")."""
    kind = data.get("cause_kind")
    if kind is not None:
        return kind == CauseKind.LOOP_STALLED.value
    return str(data.get("cause", "")).startswith("loop:")


def _logged_cause(data: dict[str, Any]) -> Cause:
    """The typed cause a logged event carries (kind OTHER where the log has the text only)."""
    try:
        kind = CauseKind(data.get("cause_kind", CauseKind.OTHER.value))
    except ValueError:
        kind = CauseKind.OTHER
    node, code, count = (data.get(key) for key in ("node", "code", "count"))
    return Cause(kind, str(data.get("cause")), node if isinstance(node, int) else None,
                 code if isinstance(code, int) else None,
                 count if isinstance(count, int) else None)


def _timing_stop(log: LogData) -> tuple[int, str] | None:
    """The first quick stop the loop's own timing caused (deadline misses in a row, a stall:
    kind loop_stalled), if any: a wall-clock event, which a lockstep replay cannot re-create."""
    for e in log.events:
        data = e.get("data") or {}
        if e["kind"] == "quick_stop" and _loop_stop(data):
            return int(e["cycle"]), str(data.get("cause", ""))
    return None


def gains_from_text(text: str, params: Any, source: str) -> Any:
    from gimbal_rt.synthesis.gains import load_gains

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "gains.toml"
        p.write_text(text)
        try:
            return load_gains(p, params)
        except ValueError as exc:
            raise LogError(f"{source}: {str(exc).replace(str(p), 'gains')}") from None


class ReplayHardware(NoBus):
    """The logged inputs of ``log`` as hardware (see the module docstring)."""

    def __init__(self, log: LogData, position_mode: bool = False) -> None:
        self.log = log
        #: Mode "drive-pid": the cycle sends position targets, the drives' cascades closed the
        #: loop; the torque they reported (the row's tau) is then an input, played back here.
        self.position_mode = position_mode
        self.tau_actual = [0.0, 0.0, 0.0]
        self._tau = log.field("tau") if position_mode else None
        self.q_meas = [0.0, 0.0, 0.0]
        self.qd_meas = [0.0, 0.0, 0.0]
        self.fresh = [True, True, True]
        tq = json.loads(log.metadata.get("torque_quantum", "null"))
        self.torque_quantum: tuple[float, ...] | None = tuple(tq) if tq else None
        # what the hardware held before cycle 0 (the service's start-up TPDOs): an axis stale
        # at cycle 0 keeps it
        for key, dst in (("q_meas_start", self.q_meas), ("qd_meas_start", self.qd_meas)):
            v = json.loads(log.metadata.get(key, "null"))
            if v is not None:
                dst[:] = [float(x) for x in v]
        self._qm = log.field("q_meas")
        self._qdm = log.field("qd_meas")
        self._truth: NDArray[np.float64] | None = None
        if log.has("q") and log.has("qd"):
            self._truth = np.hstack((log.field("q"), log.field("qd")))
        self._k0 = int(log.field("cycle")[0]) if log.n else 0
        self._stale: dict[int, set[int]] = {}
        self._health: dict[int, Cause] = {}
        self._enabled_at: list[tuple[int, bool]] = []
        runs: dict[int, int] = {}  # axis -> first stale cycle of the run in progress
        k_last = self._k0 + log.n - 1
        for e in log.events:
            k, kind, data = int(e["cycle"]), e["kind"], e.get("data") or {}
            if kind == "bridged":
                # gimbal_rt.cycle: phase "start" at the first stale cycle of a run, "end" at
                # the first cycle after it (stale over [start, end)); no phase: that cycle only
                axis = int(data["axis"]) - 1
                phase = data.get("phase")
                if phase == "start":
                    runs[axis] = k
                elif phase == "end":
                    k_start = runs.pop(axis, k - int(data.get("cycles", 1)))
                    self._mark_stale(axis, k_start, k)
                else:
                    self._mark_stale(axis, k, k + 1)
            elif kind == "quick_stop" and not _loop_stop(data):
                # a drive's or an operator's stop, also on a cycle that stalled (the stall
                # only is the wall clock's: the cause is an input like the measurements)
                self._health[k] = _logged_cause(data)
            elif kind == "state":
                to, frm = data.get("to"), data.get("from")
                if to == "fault":
                    self._enabled_at.append((k, False))
                elif to == "holding" and frm in ("booting", "fault"):
                    self._enabled_at.append((k, True))
        for axis, k_start in runs.items():  # still stale when the log ends
            self._mark_stale(axis, k_start, k_last + 1)
        self._enabled_at.sort()
        self._en_i = 0
        self.enabled = False
        self._k = -1
        self.quick_stops = 0

    def _mark_stale(self, axis: int, k_start: int, k_end: int) -> None:
        for k in range(k_start, k_end):
            self._stale.setdefault(k, set()).add(axis)

    def read(self, k: int) -> None:
        self._k = k
        i = k - self._k0
        if not 0 <= i < self.log.n:
            raise LogError(f"{self.log.path}: no logged cycle {k}")
        stale = self._stale.get(k, ())
        qm, qdm, fr = self._qm[i], self._qdm[i], self.fresh
        for a in range(3):
            if a in stale:
                fr[a] = False  # the stale value the hardware kept stays in q_meas
            else:
                fr[a] = True
                self.q_meas[a] = float(qm[a])
                self.qd_meas[a] = float(qdm[a])
        if self._tau is not None:
            ta = self._tau[i]
            self.tau_actual[0], self.tau_actual[1], self.tau_actual[2] = (
                float(ta[0]), float(ta[1]), float(ta[2]))
        en = self._enabled_at
        while self._en_i < len(en) and en[self._en_i][0] <= k:
            self.enabled = en[self._en_i][1]
            self._en_i += 1

    def write(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        pass

    def write_positions(self, q_ref: Sequence[float] | NDArray[np.float64]) -> None:
        pass  # the targets are the row's q_ref, which --verify compares

    def truth(self) -> tuple[float, ...] | None:
        if self._truth is None:
            return None
        row = self._truth[self._k - self._k0]
        if not math.isfinite(row[0]):
            return None
        return tuple(float(x) for x in row)

    def health(self) -> Cause | None:
        return self._health.get(self._k)

    def quick_stop(self) -> None:
        self.quick_stops += 1

    def enable(self) -> None:
        pass

    def drive_states(self) -> tuple[str, ...]:
        return ("replay",) * 3

    def close(self) -> None:
        pass

    # The rest of gimbal_rt.hardware.Hardware: what a log does not replay.
    q_clean: list[float] | None = None
    qd_clean: list[float] | None = None
    enable_error: str | None = None
    disabled = True  # the logged state changes say when the drives were down


def _logged_requests(log: LogData) -> list[Any]:
    """Goals and commands of a service log, as ScheduledGoal, in the order the cycle took them."""
    from gimbal_rt.cycle import ScheduledGoal

    out = []
    for e in log.events:
        kind, data, k = e["kind"], e.get("data") or {}, int(e["cycle"])
        if kind in ("goal_accepted", "goal_refused") and isinstance(data.get("request"), dict):
            out.append(ScheduledGoal(k, dict(data["request"])))
        elif kind == "goal_accepted":
            req = {key: data[key] for key in ("target", "tilt", "arrive", "queue") if key in data}
            gid = data.get("id")
            if isinstance(gid, str) and not (gid.startswith("#") and gid[1:].isdigit()):
                req["id"] = gid
            out.append(ScheduledGoal(k, req))
        elif kind == "goal_refused":
            # The request is not in the log; a refusal changes nothing but the goal count, which
            # an empty request (refused again) keeps.
            out.append(ScheduledGoal(k, {}))
        elif kind == "command" and data.get("command") is not None:
            out.append(ScheduledGoal(k, {"command": data["command"]}))
    return out


def _metadata_toml(md: dict[str, Any], key: str, path: Any) -> dict[str, Any]:
    """The TOML text the log's metadata holds under ``key``, parsed (LogError naming it)."""
    try:
        return tomllib.loads(md[key])
    except (KeyError, tomllib.TOMLDecodeError) as exc:
        raise LogError(f"{path}: metadata {key} missing or malformed ({exc})") from None


def model_from_log(md: dict[str, Any], path: Any) -> Any:
    """The controller's model a log ran with, rebuilt from its metadata: ``params_toml``
    (checked against ``params_hash``); without it, the shipped parameters only if the logged
    hash is theirs (logs made before the model was recorded). LogError naming the key else."""
    from gimbal_rt.model import default_params
    from gimbal_rt.model.params import ParamsError, params_from_dict

    want = md.get("params_hash")
    text = md.get("params_toml")
    if text is None:
        shipped = default_params()
        if want in (None, str(shipped.hash)):
            return shipped
        raise LogError(f"{path}: metadata has no params_toml; the controller's model "
                       f"{want!r} (not the shipped parameters) cannot be rebuilt")
    try:
        params = params_from_dict(tomllib.loads(text), "params_toml")
    except (tomllib.TOMLDecodeError, ParamsError) as exc:
        raise LogError(f"{path}: metadata params_toml malformed ({exc})") from None
    if want is not None and str(params.hash) != want:
        raise LogError(f"{path}: metadata params_toml is model {params.hash!r}, not the logged "
                       f"params_hash {want!r}")
    return params


def spec_from_log(log: LogData, gains_path: str | None = None) -> tuple[Any, Any]:
    """(CycleSpec, controller or None) of the run ``log`` describes, with the model and the
    gains its metadata names; ``gains_path``: other gains (what-if, for the same model). See
    the module docstring for what is refused."""
    md, path = log.metadata, log.path
    if md.get("file_index", "0") != "0":
        raise LogError(f"{path}: file {md['file_index']} of a rotated series; replay starts "
                       "from the series' first file (file_index 0)")
    params = model_from_log(md, path)
    if gains_path is not None:
        from gimbal_rt.synthesis.gains import load_gains

        gains = load_gains(gains_path, params)
    else:
        if "gains_toml" not in md:
            raise LogError(f"{path}: metadata has no gains_toml; cannot rebuild the controller")
        gains = gains_from_text(md["gains_toml"], params, f"{path} (logged gains)")
    kind = md.get("kind")
    if kind == "sim":
        from gimbal_rt.sim import runner
        from gimbal_rt.sim.scenario import scenario_from_dict

        sc = scenario_from_dict(_metadata_toml(md, "scenario_toml", path),
                                md.get("scenario_path", "scenario"))
        if sc.controller.ftc_open_loop:
            raise LogError(f"{path}: [ftc] open_loop closes the loop on fault-free sensors "
                           "that the log does not hold; cannot replay")
        # mode "drive-pid": position targets, the drives' cascades (ReplayHardware plays
        # their torques back); the cycle builds its own stand-in controller for it
        return runner.spec_from_scenario(sc, gains, params), None
    if kind == "service":
        from gimbal_rt.service.config import config_from_dict
        from gimbal_rt.service.spec import build_spec

        data = _metadata_toml(md, "service_toml", path)
        src = md.get("service_path", "config")
        cfg = config_from_dict(data, src, Path(src).parent if src else None)
        spec = build_spec(cfg, gains, params)
        return replace(spec, goals=tuple(_logged_requests(log))), None
    raise LogError(f"{path}: metadata kind {kind!r}: replay knows 'sim' and 'service' logs")


class _Compare:
    """The cycle's sink under --verify: rows buffered, compared with the log block by block."""

    rows = True

    def __init__(self, log: LogData, block: int = 1024) -> None:
        self.log = log
        self.block = block
        self.buf = np.zeros((block, log.data.shape[1]))
        self.j = 0
        self.i0 = 0
        self.mask = np.array([not ch.is_wall_clock(n) for n, k in log.fields for _ in range(k)])
        self.cols = [n for n, k in log.fields for _ in range(k)]
        self.sub = [i for _, k in log.fields for i in range(k)]

    def on_cycle(self, row: tuple[float, ...]) -> None:
        self.buf[self.j] = row
        self.j += 1
        if self.j == self.block:
            self.check()

    def on_event(self, event: Any) -> None:
        pass

    def check(self) -> None:
        n = self.j
        if not n:
            return
        a = self.buf[:n]
        b = self.log.data[self.i0:self.i0 + n]
        if len(b) < n:
            raise ReplayMismatch(self.i0 + len(b), "cycle", math.nan, float(a[len(b), 0]))
        diff = (a.view(np.int64) != b.view(np.int64)) & ~(np.isnan(a) & np.isnan(b))
        diff &= self.mask
        if diff.any():
            r, c = np.argwhere(diff)[0]
            name = self.cols[c]
            width = sum(k for nm, k in self.log.fields if nm == name)
            label = name if width == 1 else f"{name}[{self.sub[c]}]"
            raise ReplayMismatch(int(b[r, 0]), label, float(b[r, c]), float(a[r, c]))
        self.i0 += n
        self.j = 0

    def close(self) -> None:
        self.check()


def replay(path: str | Path, verify: bool = True, gains_path: str | None = None,
           out: str | Path | None = None, log: LogData | None = None) -> ReplayResult:
    """Re-run the cycle on the logged inputs (see the module docstring); raises
    :class:`ReplayMismatch` at the first differing row under ``verify``."""
    from gimbal_rt.cycle import Cycle, LockstepClock

    if log is None:
        log = read_log(path, frames=False)
    if not log.n:
        raise LogError(f"{path}: no /gimbal/cycle messages")
    if int(log.field("cycle")[0]) != 0:
        raise LogError(f"{path}: starts at cycle {int(log.field('cycle')[0])}, not 0")
    spec, controller = spec_from_log(log, gains_path)
    hw = ReplayHardware(log, position_mode=spec.mode == "drive-pid")
    sinks: list[Any] = []
    cmp_ = _Compare(log) if verify else None
    if cmp_ is not None:
        sinks.append(cmp_)
    sink = None
    if out is not None:
        from gimbal_rt.log.sink import McapSink

        md = dict(log.metadata)
        md.update({"kind": "replay", "replay_of": str(path),
                   "replay_of_kind": log.metadata.get("kind", "")})
        for key in ("fields", "file_index"):
            md.pop(key, None)
        if gains_path is not None:
            from gimbal_rt.log.meta import gains_toml

            text = gains_toml(spec.gains)
            import hashlib

            md.update({"gains_toml": text, "gains_path": str(gains_path),
                       "gains_sha256": hashlib.sha256(text.encode()).hexdigest()})
        sink = McapSink(out, metadata=md, lossless=True, dt=spec.dt)
        sinks.append(sink)
    cycle = Cycle(spec, hw, LockstepClock(), sinks, controller=controller)
    n, note = log.n, None
    stop = _timing_stop(log)
    if stop is not None:
        n = stop[0] - int(log.field("cycle")[0])
        note = (f"replayed up to cycle {stop[0] - 1} only: at cycle {stop[0]} the loop's own "
                f"timing stopped the run ({stop[1]}), a wall-clock event a lockstep replay "
                "cannot re-create")
    try:
        cycle.run(n)
        if cmp_ is not None:
            cmp_.close()
    finally:
        if sink is not None:
            sink.close()
    return ReplayResult(n, verify, sink.files if sink is not None else [], note)
