"""``gimbal-rt run``: the service of one gimbal, wired from its configuration.

Owns :class:`Service`: the order of start-up and shut-down and the threads. Start-up, every
step checked before the next (a failure: one line naming the culprit, exit 2, everything
opened so far closed again): gains and log folder; the zenoh session (its endpoint may be in
use); the bus and the master's start-up (boot, scaling, PDOs, enable: gimbal_rt.fieldbus);
the cycle (gimbal_rt.cycle) on :class:`~gimbal_rt.fieldbus.hardware.FieldbusHardware` with a
real-time clock, in its own thread, holding the gimbal where it is (``q0`` None); the zenoh
keys (gimbal_rt.service.zenoh_io); READY=1 to systemd once the drives are enabled, or once
the first cycles ended in a fault (the walk to OPERATION ENABLED failed, a stop right after
it): the service then stays up in fault and answering, as after any later fault.
Then the main thread only waits: SIGTERM / SIGINT -> a controlled stop (the cycle's SHUTDOWN
command: the reference decelerates to rest within the planner's limits, holds, then the drives'
quick stop ramps and their holding brakes; at most STOP_WAIT s), the cycle's thread ends, the
drives are disabled (``hardware.close()``: SWITCH ON DISABLED), the log is closed, zenoh is
closed, exit 0. An exception in a cycle does not end the service: the cycle reports it (event
``cycle_error``), stops the gimbal and disables the drives, and answers on (``fault_reset`` /
``enable`` bring it back); only a cycle that raises in every cycle for long ends it.

Prints (stdout, one line each; the journal under systemd): the master's bus-load table, a
``ready`` line, every event (``t=...s kind key=value ...``; ``timing`` events summed up, at
most a line a second: :class:`TimingEcho`), the timing on exit. Warnings
(stderr): what real time could not be had (SCHED_FIFO, mlockall), once.
Must not hold cycle logic (gimbal_rt.cycle's) or protocol logic (gimbal_rt.fieldbus's).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from types import FrameType
from typing import Any

from gimbal_rt.cycle.clock import RealtimeClock
from gimbal_rt.cycle.cpu import cpu_list, reserve_cpu
from gimbal_rt.cycle.cycle import SHUTDOWN, Cycle
from gimbal_rt.cycle.gate import HelperGate
from gimbal_rt.cycle.inbox import GoalInbox, Ticket
from gimbal_rt.cycle.spec import CycleSpec
from gimbal_rt.fieldbus.hardware import FieldbusHardware
from gimbal_rt.log.sink import HelperWatch
from gimbal_rt.service.config import (
    ServiceConfig,
    describe_endpoints,
    is_loopback,
    session_endpoints,
)
from gimbal_rt.service.spec import ServiceModel, build_spec, load_model
from gimbal_rt.service.zenoh_io import (
    ECHO_MAX,
    EventSink,
    GoalWake,
    StateSink,
    ZenohIO,
    open_session,
    zenoh_config,
)

__all__ = ["Service", "format_event"]

_QUIET = ("bridged",)  # event kinds published but not printed
STOP_JOIN = 1.0  # s the main thread waits for the cycle's thread at shut-down
STOP_WAIT = 1.5  # s the main thread waits for the controlled stop at shut-down (exit in 3 s)


def format_event(msg: Mapping[str, Any]) -> str:
    """One line per event: ``t=12.345s quick_stop cause='node 1: heartbeat lost'``; every value
    cut to ECHO_MAX characters ("..."), so no input is echoed whole."""
    t = msg.get("t")
    head = f"t={t:.3f}s" if isinstance(t, int | float) else "t=-"
    rest = " ".join(f"{str(k)[:ECHO_MAX]}={_cut(v)}" for k, v in msg.items()
                    if k not in ("k", "t", "kind"))
    return f"{head} {msg.get('kind')}" + (f" {rest}" if rest else "")


def _cut(v: Any) -> str:
    if isinstance(v, str) and len(v) > ECHO_MAX:
        v = v[:ECHO_MAX]  # the head only: never format the whole of a long string
        return repr(v)[:ECHO_MAX - 3] + "..."
    try:
        text = repr(v) if isinstance(v, str) else str(v)
    except (RecursionError, ValueError):  # too deep, an int of too many digits
        text = f"<{type(v).__name__}>"
    return text if len(text) <= ECHO_MAX else text[:ECHO_MAX - 3] + "..."


class TimingEcho:
    """The echo of the cycle's ``timing`` events (overruns, stalls): at most one line per
    ``period`` s, counting what came since the last line, numbers rounded: ``t=12.345s timing:
    12 overruns, 1 stall (40 cycles skipped) in the last 1.0 s, lateness up to 7.2 ms``. The
    first event after a quiet ``period`` is printed at once; later ones are held until
    :meth:`flush` (the main thread, every 0.2 s) or the next event finds the period over;
    :meth:`close` prints what is held. Only the echo: the events are published and logged in
    full elsewhere. Any thread (a lock); ``out`` is called outside it."""

    def __init__(self, out: Callable[[str], None], period: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._out = out
        self.period = period
        self._clock = clock
        self._lock = threading.Lock()
        self._last: float | None = None  # when the last line was printed
        self._clear()

    def _clear(self) -> None:
        self._overruns = self._stalls = self._skipped = 0
        self._late_us = 0.0
        self._t: Any = None  # the newest event's t

    def offer(self, msg: Mapping[str, Any]) -> None:
        """One timing event: counted, printed if the period since the last line is over."""
        late = msg.get("lateness_us")
        skipped = msg.get("skipped")
        with self._lock:
            if isinstance(skipped, int) and not isinstance(skipped, bool):
                self._stalls += 1
                self._skipped += max(skipped, 0)
            else:
                self._overruns += 1
            if isinstance(late, int | float) and math.isfinite(late):
                self._late_us = max(self._late_us, float(late))
            self._t = msg.get("t")
            line = self._due(self._clock())
        if line is not None:
            self._out(line)

    def flush(self) -> None:
        """What is held, if the period since the last line is over."""
        with self._lock:
            line = self._due(self._clock())
        if line is not None:
            self._out(line)

    def close(self) -> None:
        """What is held, now."""
        with self._lock:
            line = self._line(self._clock()) if self._overruns + self._stalls else None
        if line is not None:
            self._out(line)

    def _due(self, now: float) -> str | None:
        if not self._overruns + self._stalls:
            return None
        if self._last is not None and now - self._last < self.period:
            return None
        return self._line(now)

    def _line(self, now: float) -> str:
        n = self._overruns + self._stalls
        parts = []
        if self._overruns:
            parts.append(f"{self._overruns} overrun{'s' if self._overruns != 1 else ''}")
        if self._stalls:
            parts.append(f"{self._stalls} stall{'s' if self._stalls != 1 else ''} "
                         f"({self._skipped} cycles skipped)")
        text = ", ".join(parts)
        if n > 1 and self._last is not None:
            text += f" in the last {now - self._last:.1f} s"
        if self._late_us > 0:
            us = self._late_us
            late = f"{us / 1e3:.1f} ms" if us >= 1e3 else f"{us:.0f} us"
            text += f", lateness {'up to ' if n > 1 else ''}{late}"
        t = self._t
        head = f"t={t:.3f}s" if isinstance(t, int | float) and math.isfinite(t) else "t=-"
        self._last = now
        self._clear()
        return f"{head} timing: {text}"


class _WatchdogSink:
    """Hands the cycle count to the systemd watchdog (gimbal_rt.notify.Watchdog.kick: O(1)).

    ``hang``: the test hook (see :func:`_test_hang`): once set, the cycle's thread sleeps here
    for ever, the process and its other threads live on: the hung loop systemd must catch."""

    def __init__(self, kick: Callable[[int], None],
                 hang: threading.Event | None = None,
                 fail: threading.Event | None = None) -> None:
        self._kick = kick
        self._k = 0
        self._hang = hang
        self._fail = fail

    def on_cycle(self, row: tuple[float, ...]) -> None:
        if self._hang is not None and self._hang.is_set():
            while True:
                time.sleep(3600.0)
        if self._fail is not None and self._fail.is_set():
            self._fail.clear()
            raise RuntimeError("test hook: an exception in the cycle "
                               "(GIMBAL_RT_TEST_RAISE_SIGNAL)")
        self._k += 1
        self._kick(self._k)

    def on_event(self, event: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _line_writer(name: str) -> Callable[[str], None]:
    """Whole lines to ``sys.<name>`` from any thread: print() writes the text and its newline
    separately, so lines of the publisher's event echo and of the main thread ran together."""
    lock = threading.Lock()

    def write(s: str) -> None:
        stream = getattr(sys, name)
        with lock:
            stream.write(s + "\n")
            stream.flush()
    return write


class Service:
    """One gimbal's service (see the module docstring). ``run()`` returns the exit code."""

    def __init__(self, config: ServiceConfig, out: Callable[[str], None] | None = None,
                 err: Callable[[str], None] | None = None,
                 foxglove: int | None = None, model: ServiceModel | None = None) -> None:
        """``foxglove``: serve live data on ws://127.0.0.1:PORT (gimbal_rt.log.live; 0: any
        free port), None: no server. ``model``: the controller's model and gains as the
        command line decided them (gimbal_rt.service.spec.load_model; None: decided from
        ``config`` there, at the start of :meth:`run`)."""
        self.config = config
        self.model = model
        self.foxglove_port = foxglove
        self.foxglove: Any = None  # the FoxgloveSink
        self.foxglove_bound: int | None = None  # the port it serves on
        self._out = out or _line_writer("stdout")
        self._err = err or _line_writer("stderr")
        self._stop = threading.Event()
        self._signal: str | None = None
        self._warned: set[str] = set()
        self._timing_echo = TimingEcho(lambda line: self._out(line))  # at most a line a second
        self._closers: list[tuple[str, Callable[[], None]]] = []  # newest last
        self._cycle_error: BaseException | None = None
        self._lost: str | None = None  # a zenoh helper failed for good (HelperWatch)

    # ------------------------------------------------------------------ helpers
    def _warn(self, msg: str) -> None:
        if msg not in self._warned:  # once: the clock may start again after a restart
            self._warned.add(msg)
            self._err(f"gimbal-rt run: warning: {msg}")

    def _echo(self, msg: Mapping[str, Any]) -> None:
        # A stale TPDO1 bridged is routine on a loaded bus: counted in status, not printed.
        if msg.get("kind") == "timing":  # a loaded machine raises them by the thousand
            self._timing_echo.offer(msg)
        elif msg.get("kind") not in _QUIET:
            self._out(format_event(msg))

    def _helper_lost(self, name: str, error: str) -> None:
        """A zenoh helper past its restart budget (any thread): the controlled stop, as for
        SIGTERM, then exit 1 (nobody could command or watch the gimbal any more)."""
        self._lost = name
        self._signal = f"helper {name} failed: {error}"
        self._stop.set()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self._signal = signal.Signals(signum).name
        self._stop.set()

    def _closing(self, what: str, fn: Callable[[], None]) -> None:
        self._closers.append((what, fn))

    def _close_all(self) -> None:
        while self._closers:
            what, fn = self._closers.pop()
            try:
                fn()
            except Exception as exc:  # shut-down goes on: the drives matter more than a log
                self._warn(f"closing {what}: {exc}")

    def _check_stop(self) -> None:
        if self._stop.is_set():
            raise _Stopped()

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            try:
                return self._run()
            except _Stopped:
                self._out(f"stopped by {self._signal} during start-up")
                return 0
            finally:
                self._close_all()
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    def _run(self) -> int:
        cfg = self.config
        from gimbal_rt.fieldbus.master import Cia402Master, MasterConfig
        from gimbal_rt.notify import Notifier, Watchdog

        # ---- what can be checked before anything is opened
        model = self.model if self.model is not None else load_model(cfg)
        spec = build_spec(cfg, model.gains, model.params)
        if cfg.log.enabled:
            _check_folder(Path(cfg.log.directory))
        # ---- the cycle's CPU, its alone: every thread there is moves off it first, so that
        # all started from here on (zenoh's threads, the helpers, the log writer) is born off it
        cpus = reserve_cpu(cfg.realtime.cpu)  # ValueError: no such CPU (one line)
        cpu = cpus.cpu
        self._closing("cpu affinity", cpus.release)
        if cpus.others:
            self._out(f"realtime: the cycle on CPU {cpu} alone; the service's other threads "
                      f"and processes on CPU {cpu_list(cpus.others)}")
        elif cpu is not None:
            self._warn(f"realtime.cpu: CPU {cpu} is the only one; the service's other threads "
                       "share it with the cycle")
        notifier = Notifier()
        self._closing("notify", notifier.close)

        # ---- zenoh first: an endpoint in use fails in milliseconds, before the drives move
        zconf = zenoh_config(cfg.zenoh)
        zmode, zlisten, zconnect = session_endpoints(zconf.get_json)  # what the file + TOML say
        where = describe_endpoints(zlisten, zconnect)
        if cfg.zenoh.config_file and not zconnect and all(map(is_loopback, zlisten)):
            self._warn(f"zenoh: {cfg.zenoh.config_file} given, but the session only listens "
                       f"on loopback ({where}) and connects to nothing")
        session = open_session(zconf, where)
        self._closing("zenoh session", session.close)
        self._check_stop()

        # ---- the bus (opened, not yet started), the hardware, the cycle, the sinks
        mcfg = MasterConfig(bus=cfg.bus, cycle=cfg.fieldbus.period,
                            heartbeat_ms=cfg.fieldbus.heartbeat_ms,
                            heartbeat_factor=cfg.health.heartbeat_factor,
                            max_missed=cfg.health.missed_tpdo, timeout=cfg.fieldbus.timeout,
                            sync_watchdog=cfg.fieldbus.sync_watchdog,
                            sync_watchdog_periods=cfg.fieldbus.sync_watchdog_periods,
                            enable_grace=cfg.health.startup_grace_s,
                            tpdo_timeout=cfg.fieldbus.tpdo_timeout,
                            rpdo_deadline_ms=cfg.fieldbus.rpdo_deadline_ms)
        master = Cia402Master(mcfg, report=self._out)
        self._closing("bus", master.close)
        hardware = _ServiceHardware(master)
        inbox = GoalInbox()
        state_sink = StateSink(cfg.state_every)
        event_sink = EventSink()
        goal_wake = GoalWake()  # the goal parser, woken after the cycle's work
        log_sink: Any = None

        def helper_event(kind: str, data: dict[str, Any]) -> None:
            # a helper's death or restart: published, printed, and logged (the log's own
            # restart too: the queue outlives its writer)
            event_sink.local(kind, data)
            if log_sink is not None:
                log_sink.log_event(kind, data)
        watch = HelperWatch(helper_event)  # status "helpers"; budget: docs/design.md
        sinks: list[Any] = [state_sink, event_sink, goal_wake]

        def close_sinks() -> None:
            for sink in sinks:
                sink.close()
        self._closing("sinks", close_sinks)
        if self.foxglove_port is not None:
            # before the drives: a port in use is one line, nothing moved
            from gimbal_rt.log.live import FoxgloveSink

            try:
                self.foxglove = FoxgloveSink(port=self.foxglove_port, dt=cfg.fieldbus.period,
                                             name=f"gimbal-rt {cfg.id}",
                                             time_base_ns=time.time_ns())
            except Exception as exc:  # foxglove-sdk raises its own errors for a busy port
                raise ValueError(f"--foxglove {self.foxglove_port}: cannot serve on "
                                 f"127.0.0.1:{self.foxglove_port} ({exc})") from None
            sinks.append(self.foxglove)
            self.foxglove_bound = self.foxglove.port
            self._out(f"foxglove: ws://127.0.0.1:{self.foxglove_bound} (live, decimated)")
        if cfg.log.enabled:
            from gimbal_rt.log.sink import RotatingMcapSink

            log_sink = RotatingMcapSink(cfg.log.directory, prefix=f"gimbal-{cfg.id}",
                                        rotate_bytes=int(cfg.log.rotate_mb * 1e6),
                                        rotate_s=cfg.log.rotate_s, dt=cfg.fieldbus.period,
                                        idle=not cpus.others, watch=watch,
                                        metadata=_log_metadata(spec, cfg, hardware,
                                                               model.params_path))
            sinks.append(log_sink)
            hardware.frame_tap = log_sink.frame_tap
        watchdog = Watchdog(notifier)
        sinks.append(_WatchdogSink(watchdog.kick, _test_hang(self._warn),
                                   _test_raise(self._warn)))
        clock = RealtimeClock(cfg.fieldbus.period, priority=cfg.realtime.priority,
                              cpu=cpu, lock_memory=cfg.realtime.lock_memory,
                              cpu_dma_latency_us=cfg.realtime.cpu_dma_latency_us,
                              align=cfg.realtime.align, guard=cfg.realtime.guard,
                              warn=self._warn)
        cycle = Cycle(spec, hardware, clock, sinks, inbox)

        def context() -> dict[str, Any]:
            # Not cycle.status(): its timing snapshot copies the histograms, too much at 50 Hz.
            cause = cycle.cause
            return {"drive_states": list(hardware.drive_states()),
                    "faults": [cause.text] if cause is not None else []}

        def status() -> dict[str, Any]:
            # the log's health beside the cycle's (gimbal_rt.log.sink.McapSink.health)
            log = log_sink.health() if log_sink is not None else {"state": "off"}
            return {**cycle.status(), "log": log, "helpers": watch.snapshot()}

        self._closing("timing echo", self._timing_echo.close)  # after zenoh's last echo
        io = ZenohIO(session, cfg.id, inbox, status, state_sink, event_sink,
                     cfg.state_hz, context=context,
                     echo=self._echo, echo_line=self._out, goals=goal_wake,
                     watch=watch, on_lost=self._helper_lost)
        # The helper threads' bursts (a goal's events echoed, published, logged) keep out of
        # the cycle's wake-up (docs/benchmarks.md "Figures behind the code"), and run
        # SCHED_FIFO 1 when the cycle runs SCHED_FIFO: not preempted by ordinary load while
        # they hold the GIL (HelperGate "priority").
        gate = HelperGate(clock, lambda: cycle.k,
                          priority=1 if cfg.realtime.priority is not None else None)
        io.gate = gate
        if log_sink is not None:
            log_sink.gate = gate
            # the writer's end, at once: published, printed (the control goes on)
            log_sink.on_failure(lambda h: event_sink.local("log_failed", {
                "error": h["error"], "file": h["file"], "cycle": cycle.k}))
        self._closers = [c for c in self._closers if c[0] != "zenoh session"]
        self._closing("zenoh", io.close)  # io closes the session after its threads
        self._check_stop()

        # ---- the cycle's thread: real time first, then the drives up but not enabled, then
        # the cycle, whose BOOTING walks them to OPERATION ENABLED in its own cycles (so the
        # SYNCs never pause once the drives are powered: their watchdog, 0x2031).
        cycle_stop = threading.Event()
        started = threading.Event()

        def cycle_main() -> None:
            try:
                clock.start()  # SCHED_FIFO, affinity, mlockall, gc frozen: the slow parts
                master.start(enable=False)  # boot, check, configure (MasterError: one line)
                started.set()
                cycle.run(None, cycle_stop)
            except BaseException as exc:  # reported by the main thread, which then stops
                self._cycle_error = exc
                self._stop.set()
            finally:
                clock.stop()

        thread = threading.Thread(target=cycle_main, name="gimbal-cycle", daemon=True)

        def stop_cycle() -> None:
            cycle_stop.set()
            thread.join(STOP_JOIN)
            if thread.is_alive():  # hung: the drives are disabled from here all the same
                self._warn(f"the cycle's thread did not end within {STOP_JOIN:g} s (hung in a "
                           "cycle); disabling the drives from the main thread")
        self._closing("drives", hardware.close)  # after the cycle's last write
        thread.start()
        self._closing("cycle", stop_cycle)

        # ---- ready once the drives follow the torques, or once the first cycles ended in a
        # fault (the walk failed, a stop right after it): up in fault, answering, for
        # fault_reset / enable; only a start-up that never reached the cycle ends the process
        while not (started.is_set() and cycle.state.value != "booting"):
            if self._cycle_error is not None:
                raise self._cycle_error
            self._check_stop()
            time.sleep(0.005)
        if not cycle.state.running:
            self._warn(f"the drives did not come up: {cycle.cause or 'enable failed'}; "
                       f"staying up in {cycle.state.value} (fault_reset or enable to retry)")
        if log_sink is not None:  # the quantum the controller got (gimbal_rt.log replay)
            log_sink.update_metadata(_log_start(hardware))
        state = cycle.status().get("state")
        q = ", ".join(f"{v:+.4f}" for v in hardware.q_meas)
        self._out(f"ready: gimbal {cfg.id}, state {state}, q = [{q}] rad; zenoh {zmode}"
                  f" on {where}: put gimbal/{cfg.id}/goal, query gimbal/{cfg.id}/command | "
                  f"status, subscribe gimbal/{cfg.id}/state | events")
        notifier.ready(f"gimbal {cfg.id}: {state}")
        watchdog.start()
        self._closing("watchdog", watchdog.stop)

        # ---- run until told to stop (a signal's handler or the cycle's error sets _stop). The
        # timeout is the signal's latency: Python runs a handler on this thread only, and a
        # signal the kernel delivers to another thread does not interrupt this wait (tried at
        # 1 s: the watchdog-hang hook of tests/test_deploy_notify.py then came up to 1 s late)
        while not self._stop.wait(0.2):
            self._timing_echo.flush()  # the timing counts held back, once their second is up
        if self._cycle_error is not None:
            notifier.stopping("cycle failed")
            raise self._cycle_error
        notifier.stopping(f"stopping ({self._signal})")
        self._out(f"stopping ({self._signal}): controlled stop, then the drives to SWITCH ON "
                  "DISABLED (holding brakes), closing zenoh")
        if thread.is_alive():
            done = Ticket()
            inbox.put({"command": SHUTDOWN}, done)
            answer = done.wait(STOP_WAIT)
            if answer is None or answer.get("pending"):
                self._warn(f"controlled stop: not at rest and disabled within {STOP_WAIT:g} s "
                           f"(state {cycle.state.value}); the drives' quick stop follows")
        stop_cycle()
        timing = cycle.status().get("timing", {})
        self._out("timing: " + " ".join(f"{k}={v}" for k, v in timing.items()))
        return 1 if self._lost is not None else 0  # a lost helper: systemd restarts us


class _ServiceHardware(FieldbusHardware):
    """FieldbusHardware that keeps the measurements held before SYNC 0 (for the log). The
    torque quantum: the cycle hands it to the controller once the drives are enabled."""

    #: The measurements held when cycle 0 began (from the drives' start-up TPDOs): an axis
    #: whose TPDO1 is late at cycle 0 keeps these, so replay needs them (see _log_start).
    start_meas: tuple[list[float], list[float]] | None = None

    def read(self, k: int) -> None:
        if self.start_meas is None:  # once, before SYNC 0
            self.start_meas = (list(self.q_meas), list(self.qd_meas))
        self.master.sync()


def _test_signal(env: str, what: str, warn: Callable[[str], None]) -> threading.Event | None:
    """A test hook, off unless the environment variable ``env`` names a signal (e.g. ``USR1``):
    that signal then sets the returned event (main thread only: signal handlers)."""
    name = os.environ.get(env)
    if not name:
        return None
    try:
        sig = signal.Signals[name if name.startswith("SIG") else "SIG" + name]
    except KeyError:
        raise ValueError(f"{env}: unknown signal {name!r}") from None
    event = threading.Event()
    signal.signal(sig, lambda _s, _f: event.set())
    warn(f"test hook: {sig.name} {what} ({env})")
    return event


def _test_hang(warn: Callable[[str], None]) -> threading.Event | None:
    """``GIMBAL_RT_TEST_HANG_SIGNAL``: hangs the cycle's thread for good
    (tests/test_deploy_notify.py)."""
    return _test_signal("GIMBAL_RT_TEST_HANG_SIGNAL", "hangs the cycle", warn)


def _test_raise(warn: Callable[[str], None]) -> threading.Event | None:
    """``GIMBAL_RT_TEST_RAISE_SIGNAL``: each such signal raises one exception in the next cycle
    (tests/test_controlled_stop.py)."""
    return _test_signal("GIMBAL_RT_TEST_RAISE_SIGNAL", "raises an exception in the cycle", warn)


class _Stopped(Exception):
    """SIGTERM / SIGINT arrived during start-up."""


def _check_folder(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"log.directory {path}: cannot create ({exc.strerror or exc})") from None
    probe = path / ".gimbal-rt-write-test"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"log.directory {path}: cannot write ({exc.strerror or exc})") from None


def _log_metadata(spec: CycleSpec, cfg: ServiceConfig, hardware: Any,
                  params_path: str | None = None) -> dict[str, str]:
    """What ``gimbal-rt replay`` rebuilds the run from (gimbal_rt.log.meta): the config file as
    run, the gains, hashes, versions. The torque quantum is not known yet (the drives' 0x6076
    is read at their start-up): :func:`_log_start` adds it once the cycle runs."""
    from gimbal_rt.log.meta import service_metadata

    path = Path(cfg.source)
    try:  # no file (the built-in defaults): the empty TOML, which gives them again
        text = path.read_text() if cfg.source != "(defaults)" or path.exists() else ""
    except OSError as exc:
        raise ValueError(f"{cfg.source}: cannot read the configuration for the log's "
                         f"metadata ({exc.strerror or exc})") from None
    return service_metadata(spec, text, cfg.source, hardware, asdict(cfg.bus), params_path)


def _log_start(hardware: _ServiceHardware) -> dict[str, str]:
    """The metadata update once the cycle runs (gimbal_rt.log.meta): the torque quantum the
    controller was given, the measurements held before cycle 0."""
    import json

    q = hardware.torque_quantum
    md = {"torque_quantum": json.dumps([float(x) for x in q] if q is not None else None)}
    if hardware.start_meas is not None:
        md["q_meas_start"] = json.dumps([float(x) for x in hardware.start_meas[0]])
        md["qd_meas_start"] = json.dumps([float(x) for x in hardware.start_meas[1]])
    return md
