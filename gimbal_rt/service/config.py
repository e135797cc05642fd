"""The service's configuration file (TOML; shipped default ``deploy/gimbal-rt.toml``).

Owns :class:`ServiceConfig` and its sections (frozen dataclasses, validated at load) and
:func:`load_config`. Every key is checked before anything starts; a wrong one is refused as
``FILE: section.key: what is wrong`` (unknown keys name themselves and list the known ones).
Relative paths in a file (gains, log directory, zenoh config file) are taken relative to that
file's directory. Must not open anything (bus, zenoh, files other than the one it reads).

Sections (all optional; the defaults are those of the shipped file):
- ``id``: the gimbal's name, one zenoh key chunk (keys ``gimbal/<id>/...``), default ``"g1"``;
- ``[bus]``: ``interface``, ``channel``, ``bitrate`` (protocol.bus.BusConfig);
- ``[zenoh]``: ``mode`` (peer | client), ``listen`` / ``connect`` endpoint lists (default
  listen ``tcp/127.0.0.1:7447``), ``config_file`` (a zenoh JSON5 file for authentication /
  TLS / access control, applied first), ``scouting`` (multicast scouting, default false).
  Precedence: a key written here overrides the file; a key not written here is the file's
  (None in :class:`ZenohSection`: "not set"), and the built-in default only without a file
  (gimbal_rt.service.zenoh_io.zenoh_config resolves what neither says);
- ``[rates]``: ``state_hz`` (state publishing rate, default 50);
- ``[limits]``: ``torque_limit`` (N m, one number or three);
- ``[health]``: ``missed_tpdo`` (TPDO1 missing in a row before a stop, 20), ``overruns``
  (cycles skipped by stalls in a row, before a stop, 20; late cycles that ran are counted,
  never a stop; 0: counted, never a stop), ``heartbeat_factor`` (a heartbeat is lost after
  this many producer periods, 3),
  ``startup_grace_s`` (s of the first walk to OPERATION ENABLED in which TPDO1 runs are
  tolerated, and after the first hold in which skipped cycles are only counted, 0.5);
- ``[controller]``: ``mode`` (lpv | lpv-ftc), ``feedforward`` (true), ``ftc_estimator``
  (kinematic | rls | pinv: the FTC's fault estimator, default kinematic, the one that holds
  off the model; rls is the thesis' own, docs/ftc.md), ``gains`` (file: the old name of
  ``[model] gains``, kept as an alias; both given: refused);
- ``[model]``: what the controller believes, apart from the gimbal it drives: ``params`` (a
  parameter file, gimbal_rt.model.load_params' format; default the shipped parameters),
  ``gains`` (a gains file computed for that model; default the shipped gains for it). Both
  are loaded and checked by :func:`load_config` (a bad file refused naming file and key);
  ``gimbal-rt run --params / --gains`` override them (gimbal_rt.service.spec.load_model);
- ``[planner]``: gimbal_rt.planner.PlannerConfig keys;
- ``[log]``: ``enabled``, ``directory``, ``rotate_mb``, ``rotate_s``;
- ``[realtime]``: ``priority`` (SCHED_FIFO 1..99, 0: none), ``cpu`` (the cycle's CPU, its
  alone: the service's other threads and processes are kept off it; ``"last"``: the highest
  CPU the service may use; -1: any, nothing pinned), ``lock_memory``, ``cpu_dma_latency_us``
  (the PM QoS wake-up latency held while running, as cyclictest does: 0 keeps the CPUs out
  of idle states that are slow to leave; -1: leave it),
  ``align`` (deadlines at the phase the kernel's periodic interrupts leave alone, found at
  start: gimbal_rt.cycle.phase; true), ``guard`` (the deadlines hop away from an interrupt
  that recurs every period and drifts towards them, e.g. a hypervisor's tick:
  gimbal_rt.cycle.phase.PhaseGuard; true);
- ``[fieldbus]``: ``period`` (s between SYNCs), ``heartbeat_ms``, ``timeout``,
  ``sync_watchdog`` (the drives fault when SYNCs stop: true), ``sync_watchdog_periods``
  (after this many periods without one, written to 0x2031: 50), ``tpdo_timeout`` (s a cycle
  waits for its TPDO1s; default half a period), ``rpdo_deadline_ms`` (the drives fault when
  their torque RPDOs stop for this long, 0: off; what keeps them safe if the service dies
  while the SYNC watchdog is off; at least 3 periods when on).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from gimbal_rt.model.params import read_toml
from gimbal_rt.planner import PlannerConfig
from protocol.bus import BusConfig, BusError

__all__ = ["ServiceConfig", "ZenohSection", "HealthSection", "ControllerSection", "ModelSection",
           "LogSection",
           "RealtimeSection", "FieldbusSection", "ConfigError", "load_config",
           "config_from_dict", "DEFAULT_LISTEN", "validate_id", "with_bus", "ZENOH_DEFAULTS",
           "zenoh_endpoints", "is_loopback", "PASSWORD_PLACEHOLDER", "SHIPPED_PASSWORDS",
           "session_endpoints", "describe_endpoints"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: The password of the shipped zenoh files (deploy/zenoh): a file still holding it is refused.
PASSWORD_PLACEHOLDER = "@GIMBAL_RT_PASSWORD@"
#: Passwords refused in a zenoh file: the placeholder, and the one earlier releases shipped.
SHIPPED_PASSWORDS = frozenset((PASSWORD_PLACEHOLDER, "change-me"))
FHA_MAX_TORQUE_NM = 8.3  # Harmonic Drive FHA-11C-50 maximum torque (datasheet)
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


class ConfigError(ValueError):
    """The service configuration is wrong; the message is ``FILE: key: what``."""


def validate_id(value: object) -> str:
    """A gimbal id: one zenoh key chunk, no wildcard or reserved character (``/ * $ # ?``)."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"expected a non-empty string, got {value!r}")
    bad = sorted(set(value) & set("/*$#? \t\n"))
    if bad:
        raise ValueError(f"{value!r} is not one zenoh key chunk (no {' '.join(bad)!r})")
    return value


@dataclass(frozen=True)
class ZenohSection:
    """The ``[zenoh]`` table. None: not set here (the config file's value, or without a file
    the built-in default: peer, listen DEFAULT_LISTEN, connect nothing, scouting off)."""

    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    config_file: str | None = None
    scouting: bool | None = None  # multicast scouting; docs/design.md: off unless configured


#: The built-in [zenoh] defaults, used for what neither the TOML nor a config file sets.
ZENOH_DEFAULTS = ZenohSection(mode="peer", listen=(DEFAULT_LISTEN,), connect=(), scouting=False)


def zenoh_endpoints(value: Any, mode: str) -> tuple[str, ...]:
    """The endpoints of a zenoh ``listen/endpoints`` or ``connect/endpoints`` value (parsed
    JSON: a list, or zenoh's per-mode table ``{"router": [...], "peer": [...]}``) for ``mode``."""
    if isinstance(value, Mapping):
        value = value.get(mode, [])
    if not isinstance(value, list):
        return ()
    return tuple(str(e) for e in value)


def session_endpoints(get_json: Callable[[str], str]) -> tuple[str, tuple[str, ...],
                                                           tuple[str, ...]]:
    """(mode, listen, connect) of a zenoh configuration, from its ``get_json`` (what the
    session opened from it has: the ``ready`` line names these)."""
    mode = json.loads(get_json("mode")) or "peer"
    return (str(mode), zenoh_endpoints(json.loads(get_json("listen/endpoints")), mode),
            zenoh_endpoints(json.loads(get_json("connect/endpoints")), mode))


def describe_endpoints(listen: tuple[str, ...], connect: tuple[str, ...]) -> str:
    """``listen A B, connect C`` (the parts that are not empty)."""
    parts = [f"{what} {' '.join(eps)}" for what, eps in (("listen", listen),
                                                          ("connect", connect)) if eps]
    return ", ".join(parts) or "nothing"


def is_loopback(endpoint: str) -> bool:
    """An endpoint only this machine reaches (127.0.0.0/8, ::1, localhost, a unix socket)."""
    proto, _, rest = endpoint.partition("/")
    if proto == "unixsock-stream":
        return True
    host = rest.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


@dataclass(frozen=True)
class HealthSection:
    """Timing limits in cycles a non-real-time host meets (docs/design.md "Health")."""

    missed_tpdo: int = 20  # 20 ms bridged at 1 kHz: within the pointing budget
    overruns: int | None = 20  # None: overruns are counted, never a stop
    heartbeat_factor: float = 3.0
    startup_grace_s: float = 0.5  # TPDO1 runs tolerated during the first walk to enabled


#: gimbal_rt.ftc.pipeline.ESTIMATORS, named here so that reading a config does not import the
#: FTC; tests/test_service_config.py ties the two.
FTC_ESTIMATORS = ("kinematic", "rls", "pinv")


@dataclass(frozen=True)
class ControllerSection:
    mode: str = "lpv-ftc"
    feedforward: bool = True
    gains: str | None = None  # None: the shipped gains
    ftc_estimator: str = "kinematic"  # tells a sensor fault from a model error (docs/ftc.md)


@dataclass(frozen=True)
class ModelSection:
    """``[model]``: the controller's model and gains files (absolute paths once loaded)."""

    params: str | None = None  # None: the shipped parameters
    gains: str | None = None  # None: the shipped gains for the model ([controller] gains too)


@dataclass(frozen=True)
class LogSection:
    enabled: bool = True
    directory: str = "gimbal-rt-log"
    rotate_mb: float = 256.0
    rotate_s: float = 3600.0


@dataclass(frozen=True)
class RealtimeSection:
    priority: int | None = 80  # SCHED_FIFO priority; None: normal scheduling
    #: The cycle's CPU, kept for it alone (gimbal_rt.cycle.cpu.reserve_cpu); "last": the
    #: highest the service may use; None: any, nothing pinned.
    cpu: int | Literal["last"] | None = None
    lock_memory: bool = True
    cpu_dma_latency_us: int | None = 0  # PM QoS held while running; None: leave it
    align: bool = True  # deadlines away from the periodic interrupts (gimbal_rt.cycle.phase)
    guard: bool = True  # deadlines hop away from a drifting periodic interrupt (PhaseGuard)


@dataclass(frozen=True)
class FieldbusSection:
    period: float = 1e-3  # s between SYNCs (the cycle period)
    heartbeat_ms: int = 100  # drives' heartbeat producer time
    timeout: float = 0.5  # s, start-up waits (SDO answer, boot-up)
    sync_watchdog: bool = True  # drives fault when SYNCs stop (0x2031)
    sync_watchdog_periods: float = 50.0  # periods without a SYNC before they do (0x2031 / 10)
    tpdo_timeout: float | None = None  # s a cycle waits for its TPDO1s (None: half a period)
    rpdo_deadline_ms: int = 0  # drives fault when RPDOs stop this long (0: off; 0x1400+n:05)


@dataclass(frozen=True)
class ServiceConfig:
    id: str = "g1"
    bus: BusConfig = BusConfig(interface="socketcan", channel="can0")
    zenoh: ZenohSection = ZENOH_DEFAULTS
    state_hz: float = 50.0
    torque_limit: tuple[float, float, float] = (FHA_MAX_TORQUE_NM,) * 3
    health: HealthSection = HealthSection()
    controller: ControllerSection = ControllerSection()
    model: ModelSection = ModelSection()
    planner: PlannerConfig = PlannerConfig()
    log: LogSection = LogSection()
    realtime: RealtimeSection = RealtimeSection()
    fieldbus: FieldbusSection = FieldbusSection()
    source: str = "(defaults)"
    # The [planner] table as written (the cycle's spec takes the mapping, not the object).
    planner_table: Mapping[str, Any] = field(default_factory=dict)

    @property
    def key_prefix(self) -> str:
        return f"gimbal/{self.id}"

    @property
    def state_every(self) -> int:
        """Cycles between two published states (state_hz rounded to a divisor of the rate)."""
        return max(1, round(1.0 / (self.state_hz * self.fieldbus.period)))


def with_bus(cfg: ServiceConfig, interface: str | None, channel: str | None,
             bitrate: int | None) -> ServiceConfig:
    """``cfg`` with the command line's -i/-c/-b applied (a new interface drops the channel)."""
    if interface is None and channel is None and bitrate is None:
        return cfg
    b = cfg.bus
    if interface is not None and interface != b.interface and channel is None:
        b = BusConfig(interface=interface, channel=None, bitrate=b.bitrate)
    try:
        b = BusConfig(interface=interface or b.interface,
                      channel=channel if channel is not None else b.channel,
                      bitrate=bitrate if bitrate is not None else b.bitrate)
    except BusError as exc:
        raise ConfigError(f"command line: {exc}") from None
    return replace(cfg, bus=b)


# ---------------------------------------------------------------------------------- reading
class _Ctx:
    def __init__(self, source: str, base: Path | None) -> None:
        self.source = source
        self.base = base

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: {key}: {msg}")

    def table(self, data: Mapping[str, Any], key: str, known: tuple[str, ...]
              ) -> Mapping[str, Any]:
        t = data.get(key, {})
        if not isinstance(t, Mapping):
            raise self.err(key, f"expected a table [{key}], got {type(t).__name__}")
        self.known(t, known, key)
        return t

    def known(self, t: Mapping[str, Any], known: tuple[str, ...], where: str) -> None:
        for k in t:
            if k not in known:
                raise self.err(f"{where}.{k}" if where else k,
                               f"unknown key (known: {', '.join(known)})")

    def num(self, t: Mapping[str, Any], key: str, where: str, default: float,
            lo: float, hi: float) -> float:
        v = t.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(f"{where}.{key}", f"expected a number, got {v!r}")
        if not lo <= v <= hi:
            raise self.err(f"{where}.{key}", f"expected {lo:g}..{hi:g}, got {v!r}")
        return float(v)

    def int_(self, t: Mapping[str, Any], key: str, where: str, default: int, lo: int,
             hi: int) -> int:
        v = t.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(f"{where}.{key}", f"expected an integer, got {v!r}")
        if not lo <= v <= hi:
            raise self.err(f"{where}.{key}", f"expected {lo}..{hi}, got {v}")
        return v

    def flag(self, t: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
        v = t.get(key, default)
        if not isinstance(v, bool):
            raise self.err(f"{where}.{key}", f"expected true or false, got {v!r}")
        return v

    def string(self, t: Mapping[str, Any], key: str, where: str, default: str | None,
               choices: tuple[str, ...] | None = None) -> str | None:
        v = t.get(key, default)
        if v is None:
            return None
        if not isinstance(v, str) or not v:
            raise self.err(f"{where}.{key}", f"expected a non-empty string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(f"{where}.{key}",
                           f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def path(self, t: Mapping[str, Any], key: str, where: str, default: str | None
             ) -> str | None:
        v = self.string(t, key, where, default)
        if v is None or key not in t or self.base is None:
            return v
        p = Path(v).expanduser()
        return str(p if p.is_absolute() else self.base / p)

    def endpoints(self, t: Mapping[str, Any], key: str, where: str,
                  default: tuple[str, ...]) -> tuple[str, ...]:
        v = t.get(key, list(default))
        if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
            raise self.err(f"{where}.{key}", f"expected a list of endpoint strings, got {v!r}")
        for i, e in enumerate(v):
            if not _ENDPOINT.match(e):
                raise self.err(f"{where}.{key}[{i}]",
                               f"expected an endpoint like {DEFAULT_LISTEN!r}, got {e!r}")
        return tuple(v)


_TOP = ("id", "bus", "zenoh", "rates", "limits", "health", "controller", "model", "planner",
        "log", "realtime", "fieldbus")


def config_from_dict(data: Mapping[str, Any], source: str = "config",
                     base: Path | None = None) -> ServiceConfig:
    """Validate a parsed configuration document (keys: see the module docstring)."""
    c = _Ctx(source, base)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a table at the top level")
    c.known(data, _TOP, "")
    gid = data.get("id", "g1")
    try:
        gid = validate_id(gid)
    except ValueError as exc:
        raise c.err("id", str(exc)) from None

    t = c.table(data, "bus", ("interface", "channel", "bitrate"))
    d = ServiceConfig.bus
    try:
        bus = BusConfig(interface=t.get("interface", d.interface),
                        channel=t.get("channel", d.channel if "interface" not in t else None),
                        bitrate=t.get("bitrate", d.bitrate))
    except BusError as exc:
        key = next((k for k in ("interface", "bitrate", "channel") if k in str(exc)), "bus")
        raise c.err(f"bus.{key}", str(exc)) from None

    t = c.table(data, "zenoh", ("mode", "listen", "connect", "config_file", "scouting"))
    zfile = c.path(t, "config_file", "zenoh", None)
    if zfile is not None and not Path(zfile).is_file():
        raise c.err("zenoh.config_file", f"{zfile}: no such file")
    # only the keys written here: the rest is the file's (or, without a file, the defaults')
    zd = ZENOH_DEFAULTS if zfile is None else ZenohSection()
    zcfg = ZenohSection(
        mode=c.string(t, "mode", "zenoh", None, ("peer", "client")) if "mode" in t else zd.mode,
        listen=c.endpoints(t, "listen", "zenoh", ()) if "listen" in t else zd.listen,
        connect=c.endpoints(t, "connect", "zenoh", ()) if "connect" in t else zd.connect,
        config_file=zfile,
        scouting=c.flag(t, "scouting", "zenoh", False) if "scouting" in t else zd.scouting)
    if zfile is None or ("mode" in t and "connect" in t):  # else the file may say: zenoh_config
        if zcfg.mode == "client" and not zcfg.connect:
            raise c.err("zenoh.connect",
                        "mode \"client\" needs at least one endpoint to connect to")
    if zfile is None and zcfg.mode == "peer" and not zcfg.listen and not zcfg.connect:
        raise c.err("zenoh.listen", "a peer needs an endpoint to listen on or to connect to")

    t = c.table(data, "rates", ("state_hz",))
    state_hz = c.num(t, "state_hz", "rates", 50.0, 0.1, 1000.0)

    t = c.table(data, "limits", ("torque_limit",))
    lim_raw = t.get("torque_limit", FHA_MAX_TORQUE_NM)
    vals = lim_raw if isinstance(lim_raw, list) else [lim_raw]
    if len(vals) not in (1, 3):
        raise c.err("limits.torque_limit", f"expected one number or three, got {len(vals)}")
    lims = [c.num({"torque_limit": v}, "torque_limit", "limits", 0.0, 1e-3, 1e3) for v in vals]
    if len(lims) == 1:
        lims = lims * 3
    torque_limit = (lims[0], lims[1], lims[2])

    t = c.table(data, "health", ("missed_tpdo", "overruns", "heartbeat_factor",
                                 "startup_grace_s"))
    hd = HealthSection()
    health = HealthSection(
        missed_tpdo=c.int_(t, "missed_tpdo", "health", hd.missed_tpdo, 1, 1000),
        overruns=c.int_(t, "overruns", "health", hd.overruns or 0, 0, 1000) or None,
        heartbeat_factor=c.num(t, "heartbeat_factor", "health", 3.0, 1.5, 100.0),
        startup_grace_s=c.num(t, "startup_grace_s", "health", hd.startup_grace_s, 0.0, 5.0))

    t = c.table(data, "controller", ("mode", "feedforward", "gains", "ftc_estimator"))
    gains = c.path(t, "gains", "controller", None)  # read by load_config, as [model] gains
    controller = ControllerSection(
        mode=c.string(t, "mode", "controller", "lpv-ftc", ("lpv", "lpv-ftc")) or "lpv-ftc",
        feedforward=c.flag(t, "feedforward", "controller", True), gains=gains,
        ftc_estimator=c.string(t, "ftc_estimator", "controller", "kinematic",
                               FTC_ESTIMATORS) or "kinematic")

    t = c.table(data, "model", ("params", "gains"))
    mparams = c.path(t, "params", "model", None)
    mgains = c.path(t, "gains", "model", None)
    # the files are read by load_config (check_model_files), not here: replay rebuilds a
    # service log's model from its metadata, whether or not they still exist
    if mgains is not None and gains is not None:  # one key, two names: never two gains
        raise c.err("model.gains", "give either [model] gains or its old name [controller] "
                                   "gains, not both")
    model = ModelSection(params=mparams, gains=mgains if mgains is not None else gains)

    t = c.table(data, "fieldbus", ("period", "heartbeat_ms", "timeout", "sync_watchdog",
                                   "sync_watchdog_periods", "tpdo_timeout",
                                   "rpdo_deadline_ms"))
    fieldbus = FieldbusSection(period=c.num(t, "period", "fieldbus", 1e-3, 2.5e-4, 0.1),
                               heartbeat_ms=c.int_(t, "heartbeat_ms", "fieldbus", 100, 10,
                                                   10_000),
                               timeout=c.num(t, "timeout", "fieldbus", 0.5, 0.01, 60.0),
                               sync_watchdog=c.flag(t, "sync_watchdog", "fieldbus", True),
                               # 0x2031 is tenths of a period, 1..1000 (EDS)
                               sync_watchdog_periods=c.num(t, "sync_watchdog_periods",
                                                           "fieldbus", 50.0, 0.1, 100.0),
                               tpdo_timeout=None,
                               rpdo_deadline_ms=c.int_(t, "rpdo_deadline_ms", "fieldbus", 0,
                                                       0, 65535))
    least = max(1, math.ceil(3 * fieldbus.period * 1e3 - 1e-9))
    if 0 < fieldbus.rpdo_deadline_ms < least:
        # shorter, one late frame on a loaded bus faults the drives
        raise c.err("fieldbus.rpdo_deadline_ms", f"expected 0 (off) or at least 3 periods "
                                                 f"({least} ms), got {fieldbus.rpdo_deadline_ms}")
    if "tpdo_timeout" in t:
        tw = c.num(t, "tpdo_timeout", "fieldbus", 0.0, 1e-5, fieldbus.period)
        if tw >= fieldbus.period:
            raise c.err("fieldbus.tpdo_timeout", f"must be shorter than the period "
                                                 f"({fieldbus.period:g} s), got {tw:g}")
        fieldbus = replace(fieldbus, tpdo_timeout=tw)
    if state_hz * fieldbus.period > 1.0:
        raise c.err("rates.state_hz", f"{state_hz:g} Hz is faster than the cycle "
                                      f"({1.0 / fieldbus.period:g} Hz)")

    t = data.get("planner", {})
    if not isinstance(t, Mapping):
        raise c.err("planner", f"expected a table [planner], got {type(t).__name__}")
    if "dt" in t:
        raise c.err("planner.dt", "set by fieldbus.period, not here")
    planner_table = dict(t)
    try:
        # default: the continuous reference (one sample per cycle, whatever the period)
        planner = PlannerConfig.from_mapping(
            {"dt": fieldbus.period, "sample_rate_hz": 1.0 / fieldbus.period, **t}, "planner")
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None

    t = c.table(data, "log", ("enabled", "directory", "rotate_mb", "rotate_s"))
    ld = LogSection()
    log = LogSection(enabled=c.flag(t, "enabled", "log", ld.enabled),
                     directory=c.path(t, "directory", "log", ld.directory) or ld.directory,
                     rotate_mb=c.num(t, "rotate_mb", "log", ld.rotate_mb, 1.0, 1e6),
                     rotate_s=c.num(t, "rotate_s", "log", ld.rotate_s, 1.0, 1e7))

    t = c.table(data, "realtime", ("priority", "cpu", "lock_memory", "cpu_dma_latency_us",
                                   "align", "guard"))
    prio = c.int_(t, "priority", "realtime", 80, 0, 99)
    cpu: int | Literal["last"] | None = "last"
    if t.get("cpu") != "last":
        if isinstance(t.get("cpu"), str):
            raise c.err("realtime.cpu", f'expected a CPU number, -1 or "last", got '
                                        f'{t["cpu"]!r}')
        n = c.int_(t, "cpu", "realtime", -1, -1, 1023)
        cpu = None if n < 0 else n
    dma = c.int_(t, "cpu_dma_latency_us", "realtime", 0, -1, 2_000_000_000)
    realtime = RealtimeSection(priority=prio or None, cpu=cpu,
                               lock_memory=c.flag(t, "lock_memory", "realtime", True),
                               cpu_dma_latency_us=None if dma < 0 else dma,
                               align=c.flag(t, "align", "realtime", True),
                               guard=c.flag(t, "guard", "realtime", True))

    return ServiceConfig(id=gid, bus=bus, zenoh=zcfg, state_hz=state_hz,
                         torque_limit=torque_limit, health=health, controller=controller,
                         model=model, planner=planner, log=log, realtime=realtime,
                         fieldbus=fieldbus,
                         source=source, planner_table=planner_table)


def load_config(path: str | Path | None) -> ServiceConfig:
    """The configuration in ``path`` (None: the defaults, as in the shipped file)."""
    if path is None:
        return config_from_dict({}, "(defaults)")
    p = Path(path)
    data = read_toml(p, ConfigError)
    cfg = config_from_dict(data, str(path), p.resolve().parent)
    m = data.get("model", {})
    alias = "gains" in data.get("controller", {})  # [controller] gains: [model] gains' old name
    check_model_files(cfg, "params" in m, "gains" in m or alias,
                      "controller.gains" if alias else "model.gains")
    return cfg


def check_model_files(cfg: ServiceConfig, params: bool = True, gains: bool = True,
                      gains_key: str = "model.gains") -> None:
    """Load ``[model] params`` (``params``) and ``[model] gains`` (``gains``, against that
    model or the shipped one) to refuse a bad file now, as ``FILE: model.KEY: what``
    (``gains_key``: the key the gains file was given under)."""
    from gimbal_rt.model.params import default_params, load_params

    m = cfg.model
    model = None
    if m.params is not None and params:
        try:
            model = load_params(m.params)
        except ValueError as exc:
            raise ConfigError(f"{cfg.source}: model.params: {exc}") from None
    if m.gains is not None and gains:
        from gimbal_rt.synthesis.gains import load_gains

        try:
            load_gains(m.gains, model if model is not None else default_params())
        except ValueError as exc:
            raise ConfigError(f"{cfg.source}: {gains_key}: {exc}") from None
