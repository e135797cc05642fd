"""MCAP sink: the log reads back with the mcap library and plain json, schemas embedded,
deterministic payloads, /tf equal to forward_kinematics, drops counted, rotation."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from gimbal_rt.cycle.record import FIELDS, NCOL
from gimbal_rt.log.channels import is_wall_clock
from gimbal_rt.log.simlog import run_scenario_logged
from gimbal_rt.log.sink import McapSink
from gimbal_rt.model import forward_kinematics
from gimbal_rt.model.kinematics import R_WORLD_0
from gimbal_rt.sim.scenario import load_scenario

from helpers.logs import short_scenario

SCENARIO = short_scenario("log-test", 1.2, "lpv-ftc", seed=3, q0=(0.1, -0.2, 0.05),
                          goal=((1.0, 1.0, 0.5), 1.0),
                          fault={"axis": 1, "sensor": "position", "start": 0.4, "end": 0.9,
                                 "gain": 0.8})


def _scenario(tmp: Path) -> Path:
    p = tmp / "s.toml"
    p.write_text(SCENARIO)
    return p


def _messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append((m.log_time, m.data))
    return out


@pytest.fixture(scope="module")
def busless_logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("busless")
    sc = load_scenario(_scenario(tmp))
    a, b = tmp / "a.mcap", tmp / "b.mcap"
    run_scenario_logged(sc, bus=False, out=a)
    run_scenario_logged(sc, bus=False, out=b)
    return a, b


def test_two_lockstep_runs_log_identical_cycle_payloads(busless_logs: tuple[Path, Path]) -> None:
    a, b = (_messages(p)["/gimbal/cycle"] for p in busless_logs)
    assert len(a) == len(b) == 1200
    for (ta, da), (tb, db) in zip(a, b, strict=True):
        ja, jb = json.loads(da), json.loads(db)
        for key in ja:
            if not is_wall_clock(key):
                assert ja[key] == jb[key], key
        assert ta == tb


def test_log_reads_back_with_mcap_and_json_schemas_embedded(busless_logs: tuple[Path, Path]
                                                            ) -> None:
    path = busless_logs[0]
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        for topic in ("/gimbal/cycle", "/gimbal/truth", "/gimbal/goal", "/gimbal/events", "/tf",
                      "/gimbal/target", "/can/frames"):
            assert topic in topics, topic
            schema = summary.schemas[topics[topic].schema_id]
            assert schema.data, topic
        cyc = summary.schemas[topics["/gimbal/cycle"].schema_id]
        assert cyc.encoding == "jsonschema" and topics["/gimbal/cycle"].message_encoding == "json"
        js = json.loads(cyc.data)
        names = [n for n, _ in FIELDS if n not in ("q", "qd")]
        assert js["required"] == names
        assert summary.schemas[topics["/tf"].schema_id].name == "foxglove.FrameTransforms"
        md = next(m for m in reader.iter_metadata() if m.name == "gimbal_rt").metadata
        for key in ("scenario_toml", "gains_toml", "gains_sha256", "params_hash",
                    "torque_quantum", "versions", "fields"):
            assert key in md, key
        assert md["scenario_toml"] == SCENARIO
        k = 0
        for _s, _ch, m in reader.iter_messages(topics=["/gimbal/cycle"]):
            obj = json.loads(m.data)
            assert set(obj) == set(names)
            assert obj["cycle"] == k and m.log_time == k * 1_000_000
            for n, w in FIELDS:
                if n in obj and w == 3:
                    assert len(obj[n]) == 3
            k += 1
        goals = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/gimbal/goal"])]
        assert goals[0]["kind"] == "goal_accepted" and goals[0]["data"]["target"] == [1, 1, 0.5]


# ---------------------------------------------------------------- protobuf, by the wire format


def _varint(b: bytes, i: int) -> tuple[int, int]:
    v = s = 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << s
        s += 7
        if not c & 0x80:
            return v, i


def _fields(b: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, value) of one protobuf message (wire format spec)."""
    import struct

    out: list[tuple[int, int, object]] = []
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
            out.append((num, wt, v))
        elif wt == 1:
            out.append((num, wt, struct.unpack_from("<d", b, i)[0]))
            i += 8
        elif wt == 2:
            n, i = _varint(b, i)
            out.append((num, wt, b[i:i + n]))
            i += n
        elif wt == 5:
            out.append((num, wt, struct.unpack_from("<f", b, i)[0]))
            i += 4
        else:
            raise AssertionError(f"wire type {wt}")
    return out


def _field_numbers(descriptor_set: bytes) -> dict[str, dict[str, int]]:
    """message name -> field name -> number, from a FileDescriptorSet (descriptor.proto)."""
    out: dict[str, dict[str, int]] = {}
    for num, _, fd in _fields(descriptor_set):
        assert num == 1
        for n2, _, mt in _fields(fd):
            if n2 != 4:
                continue
            name = ""
            nums: dict[str, int] = {}
            for n3, _, v in _fields(mt):
                if n3 == 1:
                    name = v.decode()
                elif n3 == 2:
                    f = {k: x for k, _, x in _fields(v)}
                    nums[f[1].decode()] = int(f[3])
            out[name] = nums
    return out


def test_tf_chains_base_link1_link2_link3_with_rotations_of_forward_kinematics(
        busless_logs: tuple[Path, Path]) -> None:
    path = busless_logs[0]
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        tf_ch = next(c for c in summary.channels.values() if c.topic == "/tf")
        nums = _field_numbers(summary.schemas[tf_ch.schema_id].data)
        ft, q4 = nums["FrameTransform"], nums["Quaternion"]
        truth = {json.loads(m.data)["cycle"]: json.loads(m.data)["q"]
                 for _s, _c, m in reader.iter_messages(topics=["/gimbal/truth"])}
        checked = 0
        for _s, _c, m in reader.iter_messages(topics=["/tf"]):
            k = m.log_time // 1_000_000
            chain = []
            for num, _, tr in _fields(m.data):
                assert num == nums["FrameTransforms"]["transforms"]
                fs = {n: v for n, _, v in _fields(tr)}
                rot = {n: v for n, _, v in _fields(fs[ft["rotation"]])}
                quat = [float(rot.get(q4[a], 0.0)) for a in "xyzw"]
                chain.append((fs[ft["parent_frame_id"]].decode(),
                              fs[ft["child_frame_id"]].decode(), quat))
            assert [(p, c) for p, c, _ in chain] == [("base", "link1"), ("link1", "link2"),
                                                     ("link2", "link3")]
            r = np.eye(3)
            for _, _, quat in chain:
                r = r @ Rotation.from_quat(quat).as_matrix()
            want = R_WORLD_0 @ forward_kinematics(np.array(truth[k]))
            assert np.allclose(r, want, atol=1e-12), k
            checked += 1
        assert checked == 60  # 1.2 s at 50 Hz


def _rows(n: int) -> list[tuple[float, ...]]:
    out = []
    for k in range(n):
        r = [0.5] * NCOL
        r[0], r[1] = float(k), k * 1e-3
        out.append(tuple(r))
    return out


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_a_full_queue_drops_counts_and_logs_log_dropped(tmp_path: Path, mode: str) -> None:
    sink = McapSink(tmp_path / "d.mcap", mode=mode, capacity=64)
    for row in _rows(5000):  # far faster than the writer drains 64 rows
        sink.on_cycle(row)
    sink.on_event(SimpleNamespace(k=4999, t=4.999, kind="state",
                                  data={"from": "a", "to": "b", "cause": None}))
    sink.close()
    dropped = sink.dropped
    assert dropped > 0
    msgs = _messages(tmp_path / "d.mcap")
    ev = [json.loads(d) for _, d in msgs["/gimbal/events"]]
    assert sum(e["data"]["n"] for e in ev if e["kind"] == "log_dropped") == dropped
    assert len(msgs["/gimbal/cycle"]) + dropped == 5000


def test_rotation_by_size_starts_new_files_each_with_metadata(tmp_path: Path) -> None:
    sink = McapSink(tmp_path / "r.mcap", mode="thread", lossless=True, rotate_bytes=1 << 16,
                    chunk_bytes=1 << 14)
    for row in _rows(3000):
        sink.on_cycle(row)
    sink.close()
    files = sink.files
    assert len(files) >= 3 and all(Path(f).name.startswith("r-") for f in files)
    ks = []
    for i, f in enumerate(files):
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            md = next(m for m in reader.iter_metadata() if m.name == "gimbal_rt").metadata
            assert md["file_index"] == str(i)
            ks += [json.loads(m.data)["cycle"] for _s, _c, m in
                   reader.iter_messages(topics=["/gimbal/cycle"])]
    assert ks == list(range(3000))


def test_non_finite_values_are_json_null(tmp_path: Path) -> None:
    sink = McapSink(tmp_path / "n.mcap", mode="thread", lossless=True)
    r = list(_rows(1)[0])
    r[5] = math.nan
    sink.on_cycle(tuple(r))
    sink.close()
    obj = json.loads(_messages(tmp_path / "n.mcap")["/gimbal/cycle"][0][1])
    assert obj["q_meas"][0] is None


def test_realtime_run_logs_the_lockstep_payloads(tmp_path: Path,
                                                 busless_logs: tuple[Path, Path]) -> None:
    sc = load_scenario(_scenario(tmp_path))
    rt = tmp_path / "rt.mcap"
    run_scenario_logged(sc, bus=False, out=rt, realtime=True)
    a = _messages(busless_logs[0])["/gimbal/cycle"]
    b = _messages(rt)["/gimbal/cycle"]
    assert len(a) == len(b)
    timed = 0
    for (_, da), (_, db) in zip(a, b, strict=True):
        ja, jb = json.loads(da), json.loads(db)
        assert {k: v for k, v in ja.items() if not is_wall_clock(k)} == \
            {k: v for k, v in jb.items() if not is_wall_clock(k)}
        timed += jb["compute_us"] > 0
    assert timed > len(b) // 2  # the real-time run did time its cycles
    from gimbal_rt.log.replay import replay

    assert replay(rt, verify=True).cycles == len(b)  # and it replays bit for bit


# ---------------------------------------------------------------- what the log survives


def _deep(n: int) -> Any:
    """A list nested ``n`` deep (deeper than pickle and json go: RecursionError)."""
    x: Any = "leaf"
    for _ in range(n):
        x = [x]
    return x


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_an_event_that_cannot_be_logged_becomes_a_placeholder_and_the_log_goes_on(
        tmp_path: Path, mode: str) -> None:
    sink = McapSink(tmp_path / "u.mcap", mode=mode, lossless=True)
    rows = _rows(2000)
    bad = {100: {"id": _deep(5000), "error": "x", "field": "id", "request": None},
           200: {"id": "f", "error": "y", "field": "id", "request": {"f": lambda: 0}}}
    for k, row in enumerate(rows):
        sink.on_cycle(row)
        if k in (100, 200, 300):  # too deep for pickle and json; not picklable; fine
            data = bad.get(k, {"id": "ok", "error": "z", "field": "id", "request": None})
            sink.on_event(SimpleNamespace(k=k, t=k * 1e-3, kind="goal_refused", data=data))
        sink.idle()
    sink.close()
    msgs = _messages(tmp_path / "u.mcap")
    assert [json.loads(d)["cycle"] for _, d in msgs["/gimbal/cycle"]] == list(range(2000))
    goals = {e["cycle"]: e for e in (json.loads(d) for _, d in msgs["/gimbal/goal"])}
    assert sorted(goals) == [100, 200, 300]
    # in a thread the writer gets the objects themselves: a function is logged as its text
    placeholders = (100, 200) if mode == "process" else (100,)
    for k in placeholders:
        assert goals[k]["kind"] == "goal_refused" and set(goals[k]["data"]) == {"unlogged"}
    assert "RecursionError" in goals[100]["data"]["unlogged"]
    assert goals[300]["data"]["id"] == "ok"
    stats = sink.stats
    assert stats is not None  # the forwarder's count, or the writer's
    assert sink.unlogged + stats["unlogged"] == len(placeholders)


class _Held:
    """A gate (McapSink.gate) that holds the forwarder until released."""

    def __init__(self) -> None:
        import threading

        self.entered = threading.Event()
        self.release = threading.Event()

    def wait(self, n: int) -> None:
        self.entered.set()
        self.release.wait(30)


def test_the_event_queue_is_bounded_and_its_drops_counted_and_logged(tmp_path: Path) -> None:
    from gimbal_rt.log.sink import EVENT_QUEUE

    sink = McapSink(tmp_path / "q.mcap", lossless=True)
    held = _Held()
    sink.gate = held
    rows = _rows(10)
    ev = SimpleNamespace(k=0, t=0.0, kind="state", data={"from": "a", "to": "b", "cause": None})
    sink.on_cycle(rows[0])
    sink.on_event(ev)
    sink.idle()
    assert held.entered.wait(10)  # the forwarder holds that one event, waiting
    extra = 500
    for _ in range(EVENT_QUEUE + extra):
        sink.on_event(ev)
    sink.idle()
    assert sink.events_dropped == extra
    held.release.set()
    for row in rows[1:]:
        sink.on_cycle(row)
    sink.close()
    msgs = _messages(tmp_path / "q.mcap")
    evs = [json.loads(d) for _, d in msgs["/gimbal/events"]]
    states = [e for e in evs if e["kind"] == "state"]
    drops = [e["data"] for e in evs if e["kind"] == "log_dropped"]
    assert len(states) == 1 + EVENT_QUEUE
    assert drops == [{"n": extra, "total": extra, "queue": "events"}]
    assert len(msgs["/gimbal/cycle"]) == 10


def test_a_writer_that_dies_is_a_failure_at_once_and_the_cycle_only_counts(
        tmp_path: Path) -> None:
    import os
    import signal
    import time

    sink = McapSink(tmp_path / "k.mcap")
    told: list[tuple[float, dict[str, Any]]] = []
    sink.on_failure(lambda h: told.append((time.monotonic(), h)))
    rows = _rows(300)
    for row in rows[:100]:
        sink.on_cycle(row)
    assert sink.health()["state"] == "ok"
    pid = sink._proc.pid
    os.kill(pid, signal.SIGTERM)  # ignored: the service ends the writer, not a signal
    os.kill(pid, signal.SIGINT)
    time.sleep(0.3)
    assert sink._proc.poll() is None and sink.health()["state"] == "ok"
    assert os.getsid(pid) == pid != os.getsid(0)  # a session of its own
    os.kill(pid, signal.SIGKILL)
    t_kill = time.monotonic()
    end = t_kill + 5
    while not told and time.monotonic() < end:
        time.sleep(0.005)
    assert len(told) == 1, "no failure reported"
    assert told[0][0] - t_kill < 1.0  # the bound
    h = told[0][1]
    assert h["state"] == "failed" and "exit code -9" in h["error"], h
    for row in rows[100:]:
        sink.on_cycle(row)  # the cycle goes on, counted
    h = sink.health()
    assert h["state"] == "failed" and h["dropped"] >= 200, h
    late: list[dict[str, Any]] = []
    sink.on_failure(late.append)  # a callback set after the failure hears of it at once
    assert len(late) == 1 and late[0]["state"] == "failed"
    with pytest.raises(OSError, match="log writer failed"):
        sink.close()
    assert len(told) == 1
