"""The service configuration (gimbal_rt.service.config): the shipped file, defaults, and every
kind of wrong key refused as ``FILE: key: what`` before anything starts."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from importlib import resources
from pathlib import Path

import pytest

from gimbal_rt.service.config import ConfigError, ServiceConfig, load_config, with_bus

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "deploy" / "gimbal-rt.toml"


def _load(tmp_path: Path, text: str) -> ServiceConfig:
    p = tmp_path / "svc.toml"
    p.write_text(text)
    return load_config(p)


def test_shipped_file_is_the_defaults_but_for_the_log_folder_and_the_cycles_cpu() -> None:
    """The installed service (one per gateway) keeps the last CPU for its cycle; a service
    started without a file pins nothing (several on one machine, the tests)."""
    shipped = load_config(SHIPPED)
    builtin = load_config(None)
    assert shipped.log.directory == "/var/log/gimbal-rt"
    assert shipped.realtime.cpu == "last" and builtin.realtime.cpu is None
    assert replace(shipped, source=builtin.source, log=builtin.log,
                   realtime=replace(shipped.realtime, cpu=None)) == builtin
    assert builtin.id == "g1" and builtin.key_prefix == "gimbal/g1"
    assert builtin.zenoh.listen == ("tcp/127.0.0.1:7447",) and not builtin.zenoh.scouting
    assert builtin.state_hz == 50.0 and builtin.state_every == 20
    # docs/design.md "Health limits": 20 ms at 1 kHz, the drives' SYNC watchdog beyond it
    assert builtin.health.missed_tpdo == 20 and builtin.health.overruns == 20
    assert builtin.health.startup_grace_s == 0.5
    assert builtin.fieldbus.sync_watchdog and builtin.fieldbus.sync_watchdog_periods == 50.0
    assert builtin.controller.feedforward and builtin.controller.mode == "lpv-ftc"


def test_values_and_relative_paths(tmp_path: Path) -> None:
    (tmp_path / "z.json5").write_text("{}")
    shipped = resources.files("gimbal_rt.data").joinpath("gains.toml").read_text()
    (tmp_path / "gains.toml").write_text(shipped)  # loaded and checked at load
    cfg = _load(tmp_path, """
        id = "north-3"
        [bus]
        interface = "udp_multicast"
        [zenoh]
        mode = "client"
        connect = ["tcp/127.0.0.1:7500"]
        listen = []
        config_file = "z.json5"
        [rates]
        state_hz = 10
        [limits]
        torque_limit = [1.0, 2.0, 3.0]
        [controller]
        mode = "lpv"
        feedforward = false
        gains = "gains.toml"
        [planner]
        blend_s = 0.5
        [log]
        directory = "logs"
        [realtime]
        priority = 0
        cpu = 1
        guard = false
        [fieldbus]
        period = 0.002
    """.replace("\n        ", "\n"))
    assert cfg.id == "north-3" and cfg.bus.interface == "udp_multicast"
    assert cfg.bus.channel is None  # the interface's own default group
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == ("tcp/127.0.0.1:7500",)
    assert cfg.zenoh.config_file == str(tmp_path / "z.json5")
    assert cfg.controller.gains == str(tmp_path / "gains.toml")
    assert cfg.log.directory == str(tmp_path / "logs")
    assert cfg.torque_limit == (1.0, 2.0, 3.0)
    assert cfg.planner.blend_s == 0.5 and cfg.planner.dt == 0.002
    assert cfg.planner_table == {"blend_s": 0.5}
    assert cfg.realtime.priority is None and cfg.realtime.cpu == 1
    assert cfg.realtime.cpu_dma_latency_us == 0  # as cyclictest holds it
    assert cfg.realtime.align is True and cfg.realtime.guard is False
    assert cfg.state_every == 50  # 10 Hz at 500 Hz


@pytest.mark.parametrize("text, words", [
    ("idd = 'x'", "idd: unknown key"),
    ("id = 'a/b'", "id: 'a/b' is not one zenoh key chunk"),
    ("id = 'g*'", "id: 'g*' is not one zenoh key chunk"),
    ("id = ''", "id: expected a non-empty string"),
    ("[bus]\ninterface = 'pcan'", "bus.interface:"),
    ("[bus]\nbitrate = 5", "bus.bitrate:"),
    ("[zenoh]\nlisten = ['127.0.0.1:7447']", "zenoh.listen[0]: expected an endpoint"),
    ("[zenoh]\nmode = 'router'", "zenoh.mode: expected one of peer, client"),
    ("[zenoh]\nmode = 'client'", "zenoh.connect: mode \"client\" needs"),
    ("[zenoh]\nlisten = 'tcp/127.0.0.1:1'", "zenoh.listen: expected a list"),
    ("[zenoh]\nconfig_file = 'nope.json5'", "zenoh.config_file:"),
    ("[zenoh]\nscouting = 1", "zenoh.scouting: expected true or false"),
    ("[zenoh]\nlisten_endpoints = []", "zenoh.listen_endpoints: unknown key"),
    ("[rates]\nstate_hz = 0", "rates.state_hz: expected 0.1..1000"),
    ("[rates]\nstate_hz = nan", "rates.state_hz: expected a number"),
    ("[limits]\ntorque_limit = [1.0, 2.0]", "limits.torque_limit: expected one number or"),
    ("[limits]\ntorque_limit = -1.0", "limits.torque_limit: expected"),
    ("[health]\nmissed_tpdo = 0", "health.missed_tpdo: expected 1..1000"),
    ("[health]\noverruns = -1", "health.overruns: expected 0..1000"),
    ("[health]\noverruns = 2.5", "health.overruns: expected an integer"),
    ("[health]\nstartup_grace_s = -1", "health.startup_grace_s: expected 0..5"),
    ("[fieldbus]\nsync_watchdog_periods = 0", "fieldbus.sync_watchdog_periods: expected 0.1..100"),
    ("[controller]\nmode = 'drive-pid'", "controller.mode: expected one of lpv, lpv-ftc"),
    ("[controller]\ngains = 'missing.toml'", "controller.gains:"),
    ("[controller]\nfeed_forward = true", "controller.feed_forward: unknown key"),
    ("[planner]\nmax_velocity = [1, 2]", "planner.max_velocity"),
    ("[planner]\nspeed = 1", "planner: unknown key(s) speed"),
    ("[planner]\ndt = 0.001", "planner.dt: set by fieldbus.period"),
    ("[log]\nrotate_mb = 0", "log.rotate_mb: expected"),
    ("[log]\nenable = true", "log.enable: unknown key"),
    ("[realtime]\npriority = 120", "realtime.priority: expected 0..99"),
    ("[realtime]\ncpu_dma_latency_us = -2", "realtime.cpu_dma_latency_us: expected -1.."),
    ("[realtime]\nalign = 'yes'", "realtime.align: expected true or false"),
    ("[realtime]\nguard = 1", "realtime.guard: expected true or false"),
    ("[realtime]\ncpu = 'first'", 'realtime.cpu: expected a CPU number, -1 or "last"'),
    ("[realtime]\ncpu = -2", "realtime.cpu: expected -1..1023"),
    ("[realtime]\ncpu_dma_latency_us = 'low'", "realtime.cpu_dma_latency_us: expected an int"),
    ("[fieldbus]\nperiod = 0.5", "fieldbus.period: expected"),
    ("[rates]\nstate_hz = 900\n[fieldbus]\nperiod = 0.002", "rates.state_hz: 900 Hz is faster"),
    ("bus = 1", "bus: expected a table"),
])
def test_wrong_keys_are_refused_naming_file_and_key(tmp_path: Path, text: str,
                                                     words: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, text)
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / 'svc.toml'}: "), msg
    assert words in msg, msg


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        _load(tmp_path, "[bus\n")


def test_command_line_bus_overrides() -> None:
    cfg = load_config(SHIPPED)
    assert with_bus(cfg, None, None, None) is cfg
    b = with_bus(cfg, "udp_multicast", None, None).bus
    assert b.interface == "udp_multicast" and b.channel is None  # not can0 on multicast
    assert with_bus(cfg, None, "vcan0", 500_000).bus.channel == "vcan0"
    with pytest.raises(ConfigError, match="command line: bitrate"):
        with_bus(cfg, None, None, 3)


def test_rpdo_deadline_ms_is_off_by_default_and_validated(tmp_path: Path) -> None:
    assert load_config(SHIPPED).fieldbus.rpdo_deadline_ms == 0  # off, as the master's default
    assert _load(tmp_path, "[fieldbus]\nrpdo_deadline_ms = 20").fieldbus.rpdo_deadline_ms == 20
    # at least 3 periods: 3 ms at 1 ms, ceil(3 x 2.5 ms) = 8 ms at 2.5 ms
    assert _load(tmp_path, "[fieldbus]\nrpdo_deadline_ms = 3").fieldbus.rpdo_deadline_ms == 3
    for text, words in (("rpdo_deadline_ms = 2", "at least 3 periods (3 ms), got 2"),
                        ("period = 0.0025\nrpdo_deadline_ms = 7", "(8 ms), got 7"),
                        ("rpdo_deadline_ms = 70000", "expected 0..65535"),
                        ("rpdo_deadline_ms = 2.5", "expected an integer")):
        with pytest.raises(ConfigError, match=r"fieldbus\.rpdo_deadline_ms: ") as err:
            _load(tmp_path, f"[fieldbus]\n{text}")
        assert words in str(err.value), err.value


def test_run_refuses_a_bad_config_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[zenoh]\nlisen = []\n")
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "run", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0, r.stderr
    assert f"{bad}: zenoh.lisen: unknown key" in r.stderr


def test_run_refuses_a_cpu_it_may_not_use_in_one_line_before_opening_anything(
        tmp_path: Path) -> None:
    """realtime.cpu names a CPU this process may not run on (os.sched_getaffinity): one line,
    exit 2, before zenoh or the bus are opened (neither is reachable here: nothing waits)."""
    cfg = tmp_path / "cpu.toml"
    cfg.write_text('[realtime]\ncpu = 1023\n[log]\nenabled = false\n[bus]\n'
                   'interface = "udp_multicast"\n[zenoh]\nmode = "client"\n'
                   'connect = ["tcp/127.0.0.1:9"]\nlisten = []\n')
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    allowed = ", ".join(map(str, sorted(os.sched_getaffinity(0))))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert r.stderr.strip() == (f"gimbal-rt run: error: realtime.cpu 1023: not one of the CPUs "
                                f"this process may use ({allowed})"), r.stderr
    assert r.stdout == "", r.stdout


# ---- [zenoh] config_file precedence (docs/design.md "Service config") ----------------------

def _zenoh(cfg: ServiceConfig) -> dict[str, object]:
    """What the session would be opened with: zenoh's own view of the built configuration."""
    import json

    from gimbal_rt.service.zenoh_io import zenoh_config

    z = zenoh_config(cfg.zenoh)
    return {k: json.loads(z.get_json(k)) for k in (
        "mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled",
        "transport/link/rx/max_message_size")}


FILE = """{ mode: "peer", listen: { endpoints: ["tcp/0.0.0.0:7601"] },
  connect: { endpoints: ["tcp/192.0.2.7:7447"] }, scouting: { multicast: { enabled: false } },
  transport: { link: { rx: { max_message_size: 4096 } } } }"""


def test_config_file_keys_stand_unless_the_toml_sets_them(tmp_path: Path) -> None:
    (tmp_path / "z.json5").write_text(FILE)
    # the TOML names only the file: the file's listen, connect, mode and receive limit
    cfg = _load(tmp_path, '[zenoh]\nconfig_file = "z.json5"\n')
    assert cfg.zenoh.listen is None and cfg.zenoh.connect is None and cfg.zenoh.mode is None
    assert _zenoh(cfg) == {"mode": "peer", "listen/endpoints": ["tcp/0.0.0.0:7601"],
                           "connect/endpoints": ["tcp/192.0.2.7:7447"],
                           "scouting/multicast/enabled": False,
                           "transport/link/rx/max_message_size": 4096}
    # a key written in the TOML wins over the file's
    cfg = _load(tmp_path, '[zenoh]\nconfig_file = "z.json5"\nlisten = ["tcp/127.0.0.1:7602"]\n'
                          'scouting = false\n')
    got = _zenoh(cfg)
    assert got["listen/endpoints"] == ["tcp/127.0.0.1:7602"]
    assert got["connect/endpoints"] == ["tcp/192.0.2.7:7447"]  # still the file's


def test_without_a_file_the_built_in_defaults(tmp_path: Path) -> None:
    assert _zenoh(_load(tmp_path, "")) == {
        "mode": "peer", "listen/endpoints": ["tcp/127.0.0.1:7447"], "connect/endpoints": [],
        "scouting/multicast/enabled": False,
        "transport/link/rx/max_message_size": 1 << 20}  # 1 MiB, zenoh's own is 1 GiB


def test_a_file_that_leaves_listen_and_scouting_out_gets_ours_not_zenohs(
        tmp_path: Path) -> None:
    """zenoh's own defaults would listen on every interface (tcp/[::]:0) and scout by multicast:
    a file that says nothing about them gets the built-in loopback and no scouting."""
    (tmp_path / "auth.json5").write_text('{ transport: { auth: { usrpwd: { user: "u", '
                                         'password: "p" } } } }')
    got = _zenoh(_load(tmp_path, '[zenoh]\nconfig_file = "auth.json5"\n'))
    assert got["listen/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert got["scouting/multicast/enabled"] is False
    assert got["connect/endpoints"] == []


def test_client_mode_takes_the_files_connect_or_is_refused(tmp_path: Path) -> None:
    from gimbal_rt.service.zenoh_io import ZenohError, zenoh_config

    (tmp_path / "z.json5").write_text(FILE)
    got = _zenoh(_load(tmp_path, '[zenoh]\nconfig_file = "z.json5"\nmode = "client"\n'))
    assert got["mode"] == "client" and got["connect/endpoints"] == ["tcp/192.0.2.7:7447"]
    (tmp_path / "empty.json5").write_text("{}")
    cfg = _load(tmp_path, '[zenoh]\nconfig_file = "empty.json5"\nmode = "client"\n')
    with pytest.raises(ZenohError, match="mode client needs connect/endpoints"):
        zenoh_config(cfg.zenoh)


def test_ftc_estimator_choices_are_the_ftcs(tmp_path: Path) -> None:
    from gimbal_rt.ftc.pipeline import ESTIMATORS
    from gimbal_rt.service.config import FTC_ESTIMATORS
    from gimbal_rt.service.spec import build_spec

    assert sorted(FTC_ESTIMATORS) == sorted(ESTIMATORS)
    assert load_config(None).controller.ftc_estimator == "kinematic"
    cfg = _load(tmp_path, "[controller]\nftc_estimator = 'rls'")
    from gimbal_rt.model import default_params
    from gimbal_rt.synthesis.gains import default_gains
    spec = build_spec(cfg, default_gains(default_params()), default_params())
    assert spec.controller.ftc.estimator == "rls"
    with pytest.raises(ConfigError, match="controller.ftc_estimator: expected one of"):
        _load(tmp_path, "[controller]\nftc_estimator = 'magic'")


def test_a_moved_controller_gains_file_does_not_stop_a_replay_from_reading_the_config(
        tmp_path: Path) -> None:
    from gimbal_rt.service.config import config_from_dict

    # replay rebuilds the spec from the logged TOML; the file it names may be gone by then
    cfg = config_from_dict({"controller": {"gains": str(tmp_path / "gone.toml")}}, "logged")
    assert cfg.model.gains == str(tmp_path / "gone.toml")
    with pytest.raises(ConfigError, match="controller.gains:"):  # the service still refuses it
        _load(tmp_path, "[controller]\ngains = 'gone.toml'")
