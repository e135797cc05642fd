"""The control cycle: one code for ``sim``, ``run`` and ``replay``.

Owns :class:`Cycle`: per cycle k, on the clock it is handed,

1. ``clock.wait(k)`` (a stall re-anchors the clock and counts once, see gimbal_rt.cycle.clock);
   ``hardware.read(k)`` (SYNC k: the sensors latch the state at t_k);
2. the requests in the inbox (goals, commands; scenario goals enter it at their cycle), each
   validated by the planner's own rules and answered through its Ticket, with an event; at
   most ``inbox.per_cycle`` requests and ONE goal per cycle (the planner's submit is the
   expensive part: the cycle's cost is bounded whatever arrives; gimbal_rt.cycle.inbox);
   the service hands parsed requests only (its "zenoh-goals" thread parses off this one); an
   attached source is pulled first, a few per cycle; a malformed payload: ``goal_refused``
   with the field or limit the parser named (else ``payload``); what the inbox
   coalesced or dropped is reported once per second at most (events ``goals_coalesced``,
   ``goal_dropped``) and in ``status()["inbox"]``;
3. the lifecycle (gimbal_rt.cycle.lifecycle): BOOTING asks ``hardware.enable()`` once if the
   drives are not enabled yet (the walk progresses with the reads and writes of the following
   cycles; a cause meanwhile -> FAULT) and closes the loop once ``hardware.enabled``, with the
   hardware's torque quantum handed to the controller then; ``hardware.health()`` names a
   cause -> quick stop, QUICK_STOPPED, then FAULT once the drives are disabled; ``fault_reset``
   / ``enable`` -> ``hardware.enable()``, HOLDING at the current pose once
   ``hardware.enabled`` (a cause instead: event ``enable_failed``); N cycles skipped by
   stalls in a row are a cause too (cycles that ran late are counted: they still controlled);
4. a stale measurement (``hardware.fresh[i]`` False: its TPDO1 did not come) bridged for this
   cycle by the last reading advanced by a velocity (FTC modes: the observer's, in the
   sensors' scale; else the reading's own);
   one ``bridged`` event when bridging starts on an axis and one when it ends (with the
   number of cycles), counts in ``status()``;
5. the reference (planner, or the spec's setpoint steps, plus sines), the optional model
   feed-forward, the controller (with FTC) -> tau_k; ``hardware.write(tau_k)`` (it acts from
   SYNC k+1 on: over [t_k, t_{k+1}] the drives hold tau_{k-1}). Mode "drive-pid" on a
   hardware in ``position_mode`` (the drives in CSP, their own cascade closing the loop):
   ``hardware.write_positions(q_ref_k)`` instead, and the row's tau is the torque the drives
   report applying (``hardware.tau_actual``);
6. the row (gimbal_rt.cycle.record layout, built from its FIELDS once per Cycle) handed to
   every sink; goal arrivals.

:meth:`Cycle.step` is these points as calls, read -> update -> write (``_lifecycle_step``,
``_requests``, ``_measurements``, ``_reference``, ``_control``, ``_write``, ``_timing``, the
row, ``_idle_work``); every hardware and controller member it uses is in its protocol.

Controlled stop (the ``stop`` command; SHUTDOWN, the service's own command on SIGTERM, which
the log keeps as any command, so that replay takes it again; an exception in a cycle): from
HOLDING / MOVING the reference leaves the planner and decelerates each axis from its current
reference velocity to rest at STOP_DECEL of the planner's acceleration limit (a constant
deceleration, never beyond the limit), state STOPPING; the reference at rest, ``stop`` holds
there (HOLDING); a disabling stop holds STOP_HOLD_S at least, until the measured speeds are
under STOP_STILL (STOP_SETTLE_S at most), then asks the hardware's quick stop (QUICK_STOPPED,
then FAULT once the drives are disabled). An
exception in a cycle is caught in :meth:`Cycle.run`: a ``cycle_error`` event with its
traceback (once a second at most), a disabling controlled stop (another one while stopping:
the quick stop at once), and the loop goes on; only ERROR_GIVE_UP_S of exceptions in every
cycle end it (re-raised). A command's ticket is answered once its transition ended (``stop``
at rest, ``fault_reset`` / ``enable`` holding or failed), or with ``pending`` after PENDING_S.

Everything is tied to the cycle count k (t = k dt): no clock of its own, no I/O, nothing
allocated per cycle beyond the row tuple; events only when something happens. Must not import
drive_emulator or know which hardware it drives (gimbal_rt.hardware.Hardware).
"""

from __future__ import annotations

import logging
import math
import threading
import traceback
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.control.controller import GimbalController
from gimbal_rt.control.ipd import LpvIpd
from gimbal_rt.cycle.clock import Clock, LockstepClock
from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.inbox import COMMANDS, REPLACE_EVERY_S, GoalInbox, Ticket
from gimbal_rt.cycle.lifecycle import STATE_CODES, State
from gimbal_rt.cycle.record import row_builder
from gimbal_rt.cycle.sinks import Sink
from gimbal_rt.cycle.spec import CycleSpec
from gimbal_rt.cycle.timing import TimingStats
from gimbal_rt.ftc.pipeline import FtcPipeline
from gimbal_rt.hardware import Cause, CauseKind, Hardware
from gimbal_rt.model import optical_axis
from gimbal_rt.planner import FeedForward, GoalError, Planner, PlannerConfig, validate_goal
from gimbal_rt.planner.goals import ID_MAX

__all__ = ["Cycle", "Controller", "SHUTDOWN"]

log = logging.getLogger(__name__)

Vec = Sequence[float] | NDArray[np.float64]
_NAN6 = (math.nan,) * 6
_ZERO3 = (0.0, 0.0, 0.0)
_HOLDING, _MOVING, _STOPPING = State.HOLDING, State.MOVING, State.STOPPING
#: the command the service puts to stop for good (SIGTERM): a controlled stop, then the drives
#: disabled; answered in FAULT. Not one of COMMANDS: zenoh cannot send it.
SHUTDOWN = "shutdown"
#: the stop reference's deceleration, a fraction of the planner's acceleration limit per axis
STOP_DECEL = 0.5
#: rad/s: measured speeds under this on every axis: at rest (a controlled stop's end)
STOP_STILL = 0.05  # 3 counts of the drives' velocity quantum (0.016 rad/s)
#: s a controlled stop holds at rest at least, and at most waits for STOP_STILL
STOP_HOLD_S, STOP_SETTLE_S = 0.05, 0.5
#: s a command's ticket waits for its transition before it is answered ``pending``
PENDING_S = 1.5
#: characters of a traceback in a ``cycle_error`` event (its end: where it was raised)
TRACEBACK_MAX = 4000
#: s of an exception in every cycle after which the loop gives up (re-raises)
ERROR_GIVE_UP_S = 2.0
_NEVER = 1 << 62  # a cycle that never comes
_STOP = Cause(CauseKind.OPERATOR, "stop")
_SHUTDOWN = Cause(CauseKind.OPERATOR, "shutdown")


def _as_cause(cause: object) -> Cause:
    """A hardware's cause as a :class:`Cause` (a hardware that still names it in text only:
    kind OTHER), so that events and status always carry its kind."""
    return cause if isinstance(cause, Cause) else Cause(CauseKind.OTHER, str(cause))


def _request_copy(request: Any) -> Any:
    """The raw request as the event logs it (a service log replays from it exactly)."""
    if isinstance(request, Mapping):
        return {str(k): (list(v) if isinstance(v, list | tuple) else v)
                for k, v in request.items()}
    if isinstance(request, list | tuple):
        return list(request)
    return request if isinstance(request, str | int | float | bool) or request is None \
        else repr(request)


#: The row's columns by record field (gimbal_rt.cycle.record.FIELDS), as the arguments of
#: :meth:`Cycle.step`'s row call name them; the FTC's observers or the controller's inputs.
_ROW_ARGS = ("k", "dt", "ref", "qm", "qdm", "t", "s", "times", "code", "ftc", "ctrl")
_ROW_COMMON: dict[str, tuple[str, ...]] = {
    "cycle": ("k",), "t": ("k * dt",), "q_ref": ("ref[0]", "ref[1]", "ref[2]"),
    "q_meas": ("qm[0]", "qm[1]", "qm[2]"), "qd_meas": ("qdm[0]", "qdm[1]", "qdm[2]"),
    "tau": ("t[0]", "t[1]", "t[2]"), "q": ("s[0]", "s[1]", "s[2]"),
    "qd": ("s[3]", "s[4]", "s[5]"), "lateness_us": ("times[0]",),
    "compute_us": ("times[1]",), "bus_wait_us": ("times[2]",), "state": ("code",)}
_ROW_FTC = {  # what the I-PD closed on: the observers' estimates
    "q_hat": ("a1.q_hat", "a2.q_hat", "a3.q_hat"),
    "qd_hat": ("a1.qd_hat", "a2.qd_hat", "a3.qd_hat"),
    "gamma_q": ("e1q.gamma", "e2q.gamma", "e3q.gamma"),
    "offset_q": ("e1q.offset", "e2q.offset", "e3q.offset"),
    "gamma_qd": ("e1v.gamma", "e2v.gamma", "e3v.gamma"),
    "offset_qd": ("e1v.offset", "e2v.offset", "e3v.offset")}
_ROW_FTC_PRELUDE = ("a1, a2, a3 = ftc.axes",
                    "e1q, e2q, e3q = a1.est_q, a2.est_q, a3.est_q",
                    "e1v, e2v, e3v = a1.est_qd, a2.est_qd, a3.est_qd")
_ROW_PLAIN = {  # no FTC: what the controller used, the sensor model's identity
    "q_hat": ("qu[0]", "qu[1]", "qu[2]"), "qd_hat": ("vu[0]", "vu[1]", "vu[2]"),
    "gamma_q": ("1.0",) * 3, "offset_q": ("0.0",) * 3, "gamma_qd": ("1.0",) * 3,
    "offset_qd": ("0.0",) * 3}
_ROW_PLAIN_PRELUDE = ("qu, vu = ctrl.q_used, ctrl.v_used",)


def _row_builder(ftc: bool) -> Any:
    """The row of a cycle with (``ftc``) or without FTC observers, from FIELDS."""
    if ftc:
        return row_builder(_ROW_ARGS, {**_ROW_COMMON, **_ROW_FTC}, _ROW_FTC_PRELUDE)
    return row_builder(_ROW_ARGS, {**_ROW_COMMON, **_ROW_PLAIN}, _ROW_PLAIN_PRELUDE)


class Controller(Protocol):
    """What the cycle calls (GimbalController, or another controller handed in)."""

    q_used: list[float]
    v_used: list[float]

    @property
    def ftc(self) -> FtcPipeline | None:
        """The FTC pipeline (mode "lpv-ftc"), whose observers the row and bridging read."""

    @property
    def ipd(self) -> LpvIpd | None:
        """The I-PD (None: no integrators to set at a bumpless hold)."""

    def set_torque_quantum(self, quantum: Sequence[float] | None) -> None:
        """The drives' torque resolution (N m per axis; None: exact), once they are up."""

    def step(self, q_meas: Vec, qd_meas: Vec, q_ref: Vec, tau_ff: Vec | None,
             q_clean: Vec | None, qd_clean: Vec | None,
             qd_ref: Vec | None) -> NDArray[np.float64]: ...

    def reset(self, q0: Sequence[float], qd0: Sequence[float] = _ZERO3,
              hold: bool = True) -> None: ...


class _DriveCascade:
    """Mode "drive-pid" in the cycle: nothing to compute, the drives' own cascades close the
    loop on the position targets (``hardware.write_positions``); what they closed on is the
    measurement."""

    def __init__(self) -> None:
        self.q_used = [0.0, 0.0, 0.0]
        self.v_used = [0.0, 0.0, 0.0]
        self.ftc: FtcPipeline | None = None
        self.ipd: LpvIpd | None = None

    def set_torque_quantum(self, quantum: Sequence[float] | None) -> None:
        pass  # the drives quantise their own cascade's torque

    def step(self, q_meas: Vec, qd_meas: Vec, q_ref: Vec, tau_ff: Vec | None,
             q_clean: Vec | None, qd_clean: Vec | None,
             qd_ref: Vec | None) -> NDArray[np.float64]:
        raise RuntimeError("drive-pid: the drives compute the torque")

    def reset(self, q0: Sequence[float], qd0: Sequence[float] = _ZERO3,
              hold: bool = True) -> None:
        pass


class Cycle:
    """The cycle (see the module docstring).

    ``spec``: the controller side; ``hardware``: read/write below; ``clock``: when cycles run
    (default lockstep); ``sinks``: who gets rows and events; ``inbox``: where goals and
    commands come in (default a fresh one, ``cycle.inbox``); ``controller``: a controller
    other than the spec's GimbalController. Mode "drive-pid" needs a hardware in
    ``position_mode`` (and only it may drive one).
    """

    def __init__(self, spec: CycleSpec, hardware: Hardware, clock: Clock | None = None,
                 sinks: Iterable[Sink] = (), inbox: GoalInbox | None = None,
                 controller: Controller | None = None) -> None:
        self.spec = spec
        self.hardware = hw = hardware
        self.clock: Clock = clock if clock is not None else LockstepClock()
        self.inbox = inbox if inbox is not None else GoalInbox()
        self.timing = TimingStats()
        self._grace_k = 0  # cycles before it: deadline misses counted, never a stop
        self.dt = spec.dt
        params = spec.params
        if params is None:  # the model is decided by the entry point, never guessed here
            raise ValueError("CycleSpec.params: the controller's model must be given (the "
                             "entry point decides it, with the gains)")
        # position targets to the drives' cascades (gimbal_rt.hardware), or torques
        self._position = bool(hw.position_mode)
        if self._position != (spec.mode == "drive-pid") and (controller is None
                                                             or self._position):
            raise ValueError(
                f"cycle mode {spec.mode!r} on a hardware "
                f"{'in' if self._position else 'not in'} position mode: mode \"drive-pid\" "
                "sends position targets to the drives' own cascades (hardware position_mode), "
                "every other mode torques")
        if self._position:
            controller = _DriveCascade()
        elif controller is None:
            gc_ = GimbalController(spec.gains, spec.controller, params=params)
            if spec.q0 is not None:
                gc_.reset(spec.q0, spec.qd0 if spec.qd0 is not None else _ZERO3,
                          hold=not spec.feedforward)
            controller = gc_
        self.controller: Controller = controller
        self._tau_actual = hw.tau_actual
        self._write_positions = hw.write_positions
        self._tau = np.zeros(3)
        self.ftc = controller.ftc
        # the row: FIELDS' order, built once (gimbal_rt.cycle.record.row_builder)
        self._row = _row_builder(self.ftc is not None)
        self.planner_cfg: PlannerConfig | None = None
        self.planner: Planner | None = None
        if spec.planner is not None:
            self.planner_cfg = PlannerConfig.from_mapping({"dt": spec.dt, **spec.planner},
                                                          "planner")
            if spec.q0 is not None:
                self.planner = Planner(self.planner_cfg, spec.q0)
        self.feedforward = FeedForward(params) if spec.feedforward else None
        q0 = spec.q0 if spec.q0 is not None else _ZERO3
        # Reference buffers, filled in place every cycle.
        self.q_ref = np.array([float(q0[0]), float(q0[1]), float(q0[2])])
        self.qd_ref = np.zeros(3)
        self.qdd_ref = np.zeros(3)
        self.tau_ff = np.zeros(3)
        self.ref = [float(q0[0]), float(q0[1]), float(q0[2])]
        self._base = list(self.ref)
        self._setpoints = [(s.k, s.q) for s in spec.setpoints]
        self._sp_i = 0
        self._sines = [(s.axis - 1, s.k_start, s.k_end, s.amplitude, s.omega, s.phase)
                       for s in spec.sines]
        self._sine_span = ((min(s.k_start for s in spec.sines),
                            max(s.k_end for s in spec.sines)) if spec.sines else (0, 0))
        self._goals = list(spec.goals)
        self._goal_i = 0
        self._next_goal_k = self._goals[0].k if self._goals else _NEVER
        self._next_sp_k = self._setpoints[0][0] if self._setpoints else _NEVER
        self._inq = self.inbox.queue
        # Inbox counters reported at most once per second (one int compare per cycle).
        self._report_every = max(1, round(1.0 / spec.dt))
        self._next_report = self._report_every
        # Ticketless replacing goals taken at most every REPLACE_EVERY_S (gimbal_rt.cycle.inbox).
        self._replace_every = max(1, round(REPLACE_EVERY_S / spec.dt))
        self._next_replace_k = 0
        self._reported = (0, 0, 0)  # superseded, dropped, refused_full
        self._zero = np.zeros(3)
        # Bridging of stale measurements.
        self._qb = [0.0, 0.0, 0.0]
        self._qdb = [0.0, 0.0, 0.0]
        self._bridged_prev = [False, False, False]
        self._bridge_run = [0, 0, 0]  # cycles bridged in a row, per axis
        self.bridged = 0  # cycles x axes bridged since the start
        self.bridged_axes = [0, 0, 0]
        self._health = hw.health
        self._fresh: Sequence[bool] = hw.fresh
        self._hw_idle = hw.idle  # work between cycles, off the timed path
        # simulation only (None elsewhere): the fault-free sensors, for [ftc] open_loop
        self._q_clean = hw.q_clean
        self._qd_clean = hw.qd_clean
        # State.
        self.k = 0
        self.state = State.BOOTING
        self._code = STATE_CODES[self.state]
        self.cause: Cause | None = None  # the active fault, if any
        self._enable_wanted = False
        self._enable_pending = False  # an enable() asked, its outcome not yet seen
        self._boot_enable = False  # BOOTING asked enable() (once)
        self._armed = False
        self._move_end = -1
        self._arrivals: list[tuple[int, str, tuple[float, float, float]]] = []
        self._seq = 0
        # Controlled stop (see the module docstring).
        self._stop_on = False  # the stop reference replaces the planner's
        self._stop_k0 = 0  # the cycle of its q0, v0
        self._stop_q0 = [0.0, 0.0, 0.0]
        self._stop_v0 = [0.0, 0.0, 0.0]
        self._stop_a = [0.0, 0.0, 0.0]  # signed deceleration per axis
        self._stop_t = [0.0, 0.0, 0.0]  # s to rest per axis
        self._stop_rest = -1  # cycle the reference is at rest
        self._stop_disable = False
        self._stop_cause: Cause = _STOP
        # Tickets answered once their transition ended: (ticket, command, deadline cycle).
        self._pending: list[tuple[Ticket, str, int]] = []
        self.errors = 0  # exceptions caught in cycles
        self._step_k = -1
        self._next_error_k = 0
        self.sinks: list[Sink] = []
        self._on_cycle: tuple[Any, ...] = ()
        self._on_event: tuple[Any, ...] = ()
        self.set_sinks(sinks)

    # ------------------------------------------------------------------ wiring
    def set_sinks(self, sinks: Iterable[Sink]) -> None:
        """Replace the sinks (between runs, not while running)."""
        self.sinks = list(sinks)
        self._on_cycle = tuple(s.on_cycle for s in self.sinks if getattr(s, "rows", True))
        self._on_event = tuple(s.on_event for s in self.sinks)
        idles = (getattr(s, "idle", None) for s in self.sinks)
        self._on_idle = tuple(f for f in idles if callable(f))

    def add_sink(self, sink: Sink) -> None:
        self.set_sinks([*self.sinks, sink])

    # ------------------------------------------------------------------ running
    def run(self, n_cycles: int | None = None, stop: threading.Event | None = None) -> int:
        """Run ``n_cycles`` cycles (None: until ``stop`` is set); the cycles run. The clock is
        started before and stopped after, however the run ends; the sinks are not closed
        (their owner closes them)."""
        clock = self.clock
        clock.start()
        clock.reanchor(self.k)  # the set-up before (a bus, the drives) is no backlog
        done = 0
        step = self.step
        try:
            run = 0  # cycles in a row that raised
            give_up = max(1, round(ERROR_GIVE_UP_S / self.dt))
            if stop is None and n_cycles is None:
                raise ValueError("Cycle.run: give n_cycles or a stop event")
            is_set = stop.is_set if stop is not None else (lambda: False)
            while (n_cycles is None or done < n_cycles) and not is_set():
                try:
                    step()
                    run = 0
                except Exception as exc:
                    run += 1
                    self._cycle_error(exc, run >= give_up)
                done += 1
        finally:
            clock.stop()
        return done

    def step(self) -> None:
        """One cycle: read -> update -> write (the module docstring's points 1 to 6)."""
        k = self.k
        self._step_k = k
        clock, hw = self.clock, self.hardware
        # ---- read: SYNC k, the sensors latched at t_k
        late = clock.wait(k)
        timed = clock.timed
        t_wake = clock.now_ns() if timed else 0
        hw.read(k)
        t_read = clock.now_ns() if timed else 0
        s = hw.truth()
        if s is None:
            s = _NAN6
        # ---- update: the lifecycle, the requests, then the loop where it is closed
        self._lifecycle_step(k)
        self._requests(k)
        state = self.state
        if state is _HOLDING or state is _MOVING or state is _STOPPING:
            qm, qdm = self._measurements(k)
            self._reference(k)
            tau = self._control(k, qm, qdm)
        else:  # drives disabled or on their way there: nothing to command
            qm, qdm, tau = hw.q_meas, hw.qd_meas, self._zero
        # ---- write: tau_k acts from SYNC k+1 (over [t_k, t_{k+1}] the drives hold tau_{k-1})
        tau = self._write(tau)
        times = self._timing(k, late, t_wake, t_read) if timed else _ZERO3
        row = self._row(k, self.dt, self.ref, qm, qdm, tau.tolist(), s, times, self._code,
                        self.ftc, self.controller)
        for on_cycle in self._on_cycle:
            on_cycle(row)
        arr = self._arrivals
        while arr and arr[0][0] <= k:
            self._arrived(k, s, qm)
        self.k = k + 1
        self._idle_work()

    def _lifecycle_step(self, k: int) -> None:
        """Why first: a cause found in this read stops the gimbal before it is commanded."""
        state = self.state
        if state is _HOLDING or state is _MOVING or state is _STOPPING:
            cause = self._health()
            if cause is not None:
                self._quick_stop(k, _as_cause(cause))
            elif state is _STOPPING:
                self._stopping(k)
        else:
            self._lifecycle(k)
        if self._pending and k >= self._pending[0][2]:
            self._pending_timeout(k)

    def _requests(self, k: int) -> None:
        """Why here: goals and commands act on this cycle's reference (scenario goals enter
        the inbox at their cycle); what the inbox dropped is said once a second."""
        if k >= self._next_goal_k:
            self._feed_goals(k)
        if self._inq or self.inbox.source is not None:
            self._drain(k)
        if k >= self._next_report:
            self._report_inbox(k)

    def _measurements(self, k: int) -> tuple[Sequence[float], Sequence[float]]:
        """Why: the controller is handed a measurement of SYNC k on every axis (a stale one
        bridged, see :meth:`_bridge`)."""
        hw = self.hardware
        qm, qdm = hw.q_meas, hw.qd_meas
        fr = self._fresh
        if not (fr[0] and fr[1] and fr[2]):
            return self._bridge(k, fr, qm, qdm)
        prev = self._bridged_prev
        if self.bridged and (prev[0] or prev[1] or prev[2]):
            self._end_bridging(k)
        return qm, qdm

    def _reference(self, k: int) -> None:
        """Why one place: the stop ramp, the planner or the scripted setpoints, plus the sines,
        give ``ref`` (and, when feeding forward, its derivatives in qd_ref / qdd_ref)."""
        ff = self.feedforward
        q_ref, qd_ref, qdd_ref = self.q_ref, self.qd_ref, self.qdd_ref
        if self._stop_on:
            self._stop_sample(k)
            r1, r2, r3 = q_ref.tolist()
        elif self.planner is not None:
            self.planner.sample(k, q_ref, qd_ref, qdd_ref)
            r1, r2, r3 = q_ref.tolist()
        else:
            if k >= self._next_sp_k:
                self._next_setpoint(k)
            r1, r2, r3 = self._base
            if ff is not None:
                qd_ref[:] = 0.0
                qdd_ref[:] = 0.0
        sines = self._sines
        if sines:
            dt = self.dt
            for i, k0, k1, amp, w, ph in sines:
                if k0 <= k < k1:
                    arg = w * (k - k0) * dt + ph
                    val = amp * math.sin(arg)
                    if i == 0:
                        r1 += val
                    elif i == 1:
                        r2 += val
                    else:
                        r3 += val
                    if ff is not None:
                        qd_ref[i] += amp * w * math.cos(arg)
                        qdd_ref[i] -= amp * w * w * math.sin(arg)
        ref = self.ref
        ref[0] = r1
        ref[1] = r2
        ref[2] = r3

    def _control(self, k: int, qm: Sequence[float],
                 qdm: Sequence[float]) -> NDArray[np.float64]:
        """Why one call for every mode: the controller (with the feed-forward, the FTC) gives
        tau_k; in mode "drive-pid" the drives' cascades do, on what they measured. Then
        HOLDING / MOVING follows the reference."""
        ctrl, ff, ref = self.controller, self.feedforward, self.ref
        if self._position:
            tau = self._tau
            qu, vu = ctrl.q_used, ctrl.v_used
            qu[0], qu[1], qu[2] = qm[0], qm[1], qm[2]
            vu[0], vu[1], vu[2] = qdm[0], qdm[1], qdm[2]
        elif ff is not None:
            q_ref = self.q_ref
            q_ref[0], q_ref[1], q_ref[2] = ref[0], ref[1], ref[2]
            ff.compute(q_ref, self.qd_ref, self.qdd_ref, self.tau_ff)
            tau = ctrl.step(qm, qdm, ref, self.tau_ff, self._q_clean, self._qd_clean,
                            self.qd_ref)
        else:
            tau = ctrl.step(qm, qdm, ref, None, self._q_clean, self._qd_clean, None)
        span = self._sine_span
        moving = k < self._move_end or span[0] <= k < span[1]
        if moving is not (self.state is _MOVING) and self.state is not _STOPPING:
            self._set_state(k, _MOVING if moving else _HOLDING, None)
        return tau

    def _write(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """Why: tau_k to the drives (it acts from SYNC k+1 on); in mode "drive-pid" the
        position targets, and the torque of the row is what the drives report applying."""
        if not self._position:
            self.hardware.write(tau)
            return tau
        self._write_positions(self.ref)  # held (the last position) while not enabled
        ta = self._tau_actual
        out = self._tau
        out[0], out[1], out[2] = float(ta[0]), float(ta[1]), float(ta[2])
        return out

    def _timing(self, k: int, late: float, t_wake: int,
                t_read: int) -> tuple[float, float, float]:
        """Why after the write: the cycle's compute time ends with the torque sent; a stall
        the clock found is counted once (and may be a cause). The row's (lateness, compute,
        bus wait) in us."""
        clock = self.clock
        t_end = clock.now_ns()
        bus_ns = t_read - t_wake
        comp_ns = t_end - t_read
        late_ns = round(late * 1e9)
        missed = clock.has_deadlines and t_end > clock.deadline_ns(k + 1)
        tm = self.timing
        stalled = clock.stalled
        if stalled:
            self._stalled(k, stalled, late)
        if clock.hopped:
            tm.phase_hops += 1
        tm.record(late_ns, comp_ns, bus_ns, missed)  # a late cycle still controls: no stop
        return late_ns * 1e-3, comp_ns * 1e-3, bus_ns * 1e-3

    def _idle_work(self) -> None:
        """Why off the timed path: the hardware's and the sinks' hand-over work (a thread
        woken in the middle of the cycle would take the GIL from it; woken now, it has the
        time until the next deadline)."""
        self._hw_idle()
        for idle in self._on_idle:
            idle()

    def _feed_goals(self, k: int) -> None:
        goals = self._goals
        i = self._goal_i
        while i < len(goals) and goals[i].k <= k:
            self.inbox.put(goals[i].request, scenario=True)
            i += 1
        self._goal_i = i
        self._next_goal_k = goals[i].k if i < len(goals) else _NEVER

    def _next_setpoint(self, k: int) -> None:
        sp, base = self._setpoints, self._base
        i = self._sp_i
        while i < len(sp) and sp[i][0] <= k:
            base[0], base[1], base[2] = sp[i][1]
            i += 1
        self._sp_i = i
        self._next_sp_k = sp[i][0] if i < len(sp) else _NEVER

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """Mode, state, drive states, active fault, goal queue, bridged counts (total, per
        axis, axes bridging now), the hardware's bus counts (if it has them), timing (any
        thread; tens of us: fine at 50 Hz)."""
        hw = self.hardware
        try:
            drives = list(hw.drive_states())
        except Exception as exc:  # a status query must answer even if the hardware cannot
            drives = [f"unknown ({exc})"]
        dt = self.dt
        queue = [{"id": gid, "t_arrive": ka * dt} for ka, gid, _ in list(self._arrivals)]
        return {"mode": self.spec.mode, "state": self.state.value, "k": self.k,
                "t": self.k * dt, "drive_states": drives,
                "faults": [self.cause.text] if self.cause is not None else [],
                "fault_kinds": [self.cause.kind.value] if self.cause is not None else [],
                "goal_queue": queue, "bridged": self.bridged,
                "bridged_axes": list(self.bridged_axes),
                "bridging": [i + 1 for i in range(3) if self._bridge_run[i]],
                "inbox": self.inbox.counts(),
                **({"bus": bus} if (bus := hw.bus_counts()) is not None else {}),
                "timing": self.timing.snapshot()}

    # ------------------------------------------------------------------ events
    def _emit(self, k: int, kind: str, data: Mapping[str, Any]) -> None:
        ev = Event(k, k * self.dt, kind, data)
        for on_event in self._on_event:
            on_event(ev)

    def _set_state(self, k: int, new: State, cause: Cause | None) -> None:
        old = self.state
        if new is old:
            return
        self.state = new
        self._code = STATE_CODES[new]
        self._emit(k, "state", {"from": old.value, "to": new.value,
                                **(cause.fields() if cause is not None else {"cause": None})})
        if self._pending:
            if new is _HOLDING:
                self._resolve(k, ("stop", "fault_reset", "enable"), None)
            elif new is State.QUICK_STOPPED and old is _STOPPING and not self._stop_disable:
                self._resolve(k, ("stop",), cause.text if cause is not None else "quick stop")
            elif new is State.FAULT:
                self._resolve(k, (SHUTDOWN,), None)

    # ------------------------------------------------------------------ requests
    def _drain(self, k: int) -> None:
        """At most ``per_cycle`` requests, of which one goal (scenario goals aside): a goal
        behind the first waits for the next cycle, and so does what is behind it (order kept).
        An attached source (the zenoh ``goal`` ring) is pulled first: at most
        ``inbox.source_per_cycle`` payloads, parsed here; a malformed one is refused with a
        ``goal_refused`` event (field ``payload``). Not while a replacing goal is held back
        by the pace: what the source brings would only coalesce into it (it waits in the
        source's ring meanwhile, whose overflow keeps the newest)."""
        inbox = self.inbox
        replacing = k >= self._next_replace_k  # paced: see gimbal_rt.cycle.inbox
        if inbox.source is not None and (replacing or not inbox.replace_pending):
            inbox.pull()
        goals = True
        for _ in range(inbox.per_cycle):
            entry = inbox.take_entry(goals, replacing)
            if entry is None:
                return
            if replacing and inbox.is_replacing(entry):
                replacing = False
                self._next_replace_k = k + self._replace_every
            request, ticket = entry[0], entry[1]
            if inbox.is_malformed(entry):
                self._emit(k, "goal_refused", {"id": None, "error": str(request),
                                               "field": getattr(request, "field", "payload"),
                                               "request": None})
            elif isinstance(request, Mapping) and "command" in request:
                self._command(k, request, ticket)
            else:
                if goals and inbox.is_goal(entry):
                    goals = False
                self._goal(k, request, ticket)

    def _report_inbox(self, k: int) -> None:
        """What the inbox coalesced or dropped since the last report: one event each (if any);
        the same for the hardware's frames that cannot be the drives' (``bus_spoof``)."""
        self._next_report = k + self._report_every
        for what, node, n, total in self.hardware.bus_report():
            self._emit(k, "bus_spoof", {"what": what, "node": node, "n": n, "total": total})
        inbox = self.inbox
        sup, drop, full = inbox.superseded, inbox.dropped, inbox.refused_full
        s0, d0, f0 = self._reported
        if sup == s0 and drop == d0 and full == f0:
            return
        self._reported = (sup, drop, full)
        if sup != s0:
            self._emit(k, "goals_coalesced", {"n": sup - s0, "total": sup})
        if drop != d0 or full != f0:
            self._emit(k, "goal_dropped", {"n": drop - d0 + full - f0, "dropped": drop - d0,
                                           "refused_full": full - f0, "total": drop + full})

    def _refuse(self, k: int, ticket: Ticket | None, gid: str | None, error: str,
                field: str | None, request: Any) -> None:
        self._emit(k, "goal_refused", {"id": gid, "error": error, "field": field,
                                       "request": _request_copy(request)})
        if ticket is not None:
            ticket.set({"ok": False, "id": gid, "error": error, "field": field})

    def _goal(self, k: int, request: Any, ticket: Ticket | None) -> None:
        self._seq += 1
        raw_id = request.get("id") if isinstance(request, Mapping) else None
        # an id too long for an event is not echoed (validate_goal refuses it, naming it)
        gid = raw_id if isinstance(raw_id, str) and len(raw_id) <= ID_MAX else None
        cfg = self.planner_cfg
        if not isinstance(request, Mapping):
            self._refuse(k, ticket, None, f"goal: expected a JSON object, got "
                         f"{type(request).__name__}", "goal", request)
            return
        if cfg is None:
            self._refuse(k, ticket, gid, "goal: this cycle has no planner (its reference is "
                         "scripted by setpoints / sines)", "goal", request)
            return
        try:
            goal = validate_goal(request, cfg)
        except GoalError as exc:
            self._refuse(k, ticket, gid, str(exc), exc.field, request)
            return
        if not self.state.running or self.planner is None:
            self._refuse(k, ticket, gid, f"state: {self.state.value}: goals are taken only "
                         "while holding or moving (after a fault: fault_reset)", "state",
                         request)
            return
        try:
            info = self.planner.submit(goal, k)
        except GoalError as exc:
            self._refuse(k, ticket, gid, str(exc), exc.field, request)
            return
        gid = goal.id if goal.id is not None else f"#{self._seq}"
        if not goal.queue:
            self._replace_pending(k, gid)
        self._arrivals.append((int(info.k_arrive), gid, goal.target))
        self._arrivals.sort(key=lambda a: a[0])
        self._move_end = self.planner.k_end
        self._emit(k, "goal_accepted", {
            "id": gid, "target": list(goal.target), "tilt": goal.tilt, "arrive": goal.arrive,
            "t_arrive": info.t_arrive, "stretched": info.stretched, "queue": goal.queue,
            "request": _request_copy(request)})
        if ticket is not None:
            ticket.set({"ok": True, "id": gid, "t_arrive": info.t_arrive,
                        "stretched": info.stretched})

    def _replace_pending(self, k: int, by: str) -> None:
        for _, old, _ in self._arrivals:
            self._emit(k, "goal_replaced", {"id": old, "by": by})
        self._arrivals.clear()

    def _arrived(self, k: int, state: tuple[float, ...], q_meas: Sequence[float]) -> None:
        _, gid, target = self._arrivals.pop(0)
        # the true pose where the hardware knows it (a simulation), else the sensors' (drives)
        src = "truth" if not math.isnan(state[0]) else "sensors"
        q = state[:3] if src == "truth" else tuple(q_meas[:3])
        err: float | None = None
        if not any(math.isnan(x) for x in q):
            tgt = np.asarray(target, dtype=float)
            axis = optical_axis(np.asarray(q, dtype=float))
            c = float(np.dot(axis, tgt) / (np.linalg.norm(axis) * np.linalg.norm(tgt)))
            err = math.degrees(math.acos(max(-1.0, min(1.0, c))))
        self._emit(k, "goal_reached", {"id": gid, "error_deg": err, "from": src})

    def _command(self, k: int, request: Mapping[str, Any], ticket: Ticket | None) -> None:
        cmd = request.get("command")
        error: str | None = None
        extra = sorted(set(request) - {"command"})
        if extra:
            error = f"{extra[0]}: unknown key in a command (only \"command\")"
        elif cmd not in COMMANDS and cmd != SHUTDOWN:
            error = f"command: unknown command {cmd!r} (expected one of {', '.join(COMMANDS)})"
        answer: dict[str, Any] = {"ok": error is None, "command": cmd}
        wait = False  # answered once the transition ended (see _resolve)
        if error is None:
            if cmd == "stop" or cmd == SHUTDOWN:
                disable = cmd == SHUTDOWN
                state = self.state
                if state.running or state is _STOPPING:
                    self._begin_stop(k, _SHUTDOWN if disable else _STOP, disable)
                    wait = True
                elif disable and state is State.BOOTING:
                    self._quick_stop(k, _SHUTDOWN)
                    wait = True
                elif disable and state is State.QUICK_STOPPED:
                    wait = True  # FAULT once the drives are disabled
            elif self.state is _STOPPING:
                pass  # the loop is closed, on its way to rest: nothing to enable
            else:
                if cmd == "fault_reset":
                    self._emit(k, "fault_reset", {})
                if not self.state.running:
                    self._enable_wanted = True
                    wait = True
                    if self.state is not State.QUICK_STOPPED:
                        self._hw_enable()  # from QUICK_STOPPED: once it is FAULT
                        # a re-configuration that failed at once (gimbal_rt.fieldbus): not ok
                        error = self.hardware.enable_error
                        if error is not None:
                            answer["ok"] = False
                            answer["error"] = error
                            wait = False
        else:
            answer["error"] = error
        answer["state"] = self.state.value
        self._emit(k, "command", {"command": cmd, "ok": error is None, "error": error})
        if ticket is not None:
            if wait:
                self._pending.append((ticket, str(cmd), k + max(1, round(PENDING_S / self.dt))))
            else:
                ticket.set(answer)

    def _resolve(self, k: int, commands: tuple[str, ...], error: str | None) -> None:
        """Answer the pending tickets of ``commands``: ok with the state now, or not ok with
        ``error``."""
        keep = []
        for entry in self._pending:
            ticket, cmd, _ = entry
            if cmd not in commands:
                keep.append(entry)
                continue
            answer: dict[str, Any] = {"ok": error is None, "command": cmd,
                                      "state": self.state.value}
            if error is not None:
                answer["error"] = error
            ticket.set(answer)
        self._pending = keep

    def _pending_timeout(self, k: int) -> None:
        """Tickets whose transition outlasts PENDING_S: answered ``pending``, the ``state``
        event will say how it ended."""
        while self._pending and self._pending[0][2] <= k:
            ticket, cmd, _ = self._pending.pop(0)
            ticket.set({"ok": True, "pending": True, "event": "state", "command": cmd,
                        "state": self.state.value})

    # ------------------------------------------------------------------ controlled stop
    def _begin_stop(self, k: int, cause: Cause, disable: bool) -> None:
        """The reference decelerates from its current state to rest (module docstring)."""
        if self.state is _STOPPING:
            if disable and not self._stop_disable:
                self._stop_disable = True
                self._stop_cause = cause
            return
        self._replace_pending(k, "stop")
        self._sines = []
        self._sine_span = (0, 0)
        self._move_end = -1
        cfg = self.planner_cfg
        dt = self.dt
        t_max = 0.0
        for i in range(3):
            q0, v0 = float(self.ref[i]), float(self.qd_ref[i])
            a = STOP_DECEL * cfg.max_acceleration[i] if cfg is not None else math.inf
            t = abs(v0) / a if v0 == v0 and a > 0.0 else 0.0
            self._stop_q0[i] = q0
            self._stop_v0[i] = v0 if t > 0.0 else 0.0
            self._stop_a[i] = (-a if v0 > 0.0 else a) if t > 0.0 else 0.0
            self._stop_t[i] = t
            t_max = max(t_max, t)
        self._stop_k0 = k - 1  # q0, v0: the reference of the cycle before (it goes on from it)
        self._stop_on = True
        self._stop_rest = k - 1 + math.ceil(t_max / dt - 1e-9)
        self._stop_disable = disable
        self._stop_cause = cause
        self._set_state(k, _STOPPING, cause)

    def _stop_sample(self, k: int) -> None:
        """The stop reference at cycle ``k`` into q_ref, qd_ref, qdd_ref."""
        t = (k - self._stop_k0) * self.dt
        q_ref, qd_ref, qdd_ref = self.q_ref, self.qd_ref, self.qdd_ref
        for i in range(3):
            ti = self._stop_t[i]
            v0, a, q0 = self._stop_v0[i], self._stop_a[i], self._stop_q0[i]
            if t < ti:
                q_ref[i] = q0 + v0 * t + 0.5 * a * t * t
                qd_ref[i] = v0 + a * t
                qdd_ref[i] = a
            else:
                q_ref[i] = q0 + v0 * ti + 0.5 * a * ti * ti
                qd_ref[i] = 0.0
                qdd_ref[i] = 0.0

    def _stopping(self, k: int) -> None:
        """STOPPING: at rest (the reference, then the measured speeds), hold or disable."""
        rest = self._stop_rest
        if k < rest or (self._stop_disable and k < rest + STOP_HOLD_S / self.dt):
            return
        qd = self.hardware.qd_meas
        still = abs(qd[0]) < STOP_STILL and abs(qd[1]) < STOP_STILL and abs(qd[2]) < STOP_STILL
        if self._stop_disable and not still and k < rest + STOP_SETTLE_S / self.dt:
            return  # the reference at rest: holding (stop) at once, disabling once still
        self._stop_sample(k)
        pose = (float(self.q_ref[0]), float(self.q_ref[1]), float(self.q_ref[2]))
        self._stop_on = False
        self._hold(pose)
        if self._stop_disable:
            self._quick_stop(k, self._stop_cause)
        else:
            self._set_state(k, _HOLDING, self._stop_cause)

    def _cycle_error(self, exc: Exception, give_up: bool) -> None:
        """An exception in a cycle (module docstring); the cycle's count moves on."""
        k = self._step_k if self._step_k >= 0 else self.k
        if self.k == k:
            self.k = k + 1  # that cycle's slot is spent
        self.errors += 1
        line = f"{type(exc).__name__}: {exc}"[:200]
        cause = Cause(CauseKind.LOOP_ERROR, f"cycle_error: {line}")
        if k >= self._next_error_k or give_up:
            self._next_error_k = k + max(1, round(1.0 / self.dt))
            text = "".join(traceback.format_exception(exc))[-TRACEBACK_MAX:]
            log.error("cycle %d: %s", k, text)
            self._emit(k, "cycle_error", {"error": line, "traceback": text,
                                          "count": self.errors})
        state = self.state
        if state is _STOPPING or give_up:
            self._stop_on = False
            self._quick_stop(k, cause)  # the stop itself failed
        elif state.running:
            self._begin_stop(k, cause, True)
        elif state is State.BOOTING:
            self._quick_stop(k, cause)
        if give_up:
            raise exc

    # ------------------------------------------------------------------ lifecycle
    def _hw_enable(self) -> None:
        self.hardware.enable()  # may block (re-configuring a drive that booted again) ...
        self.clock.reanchor(self.k + 1)  # ... which is no backlog of cycles
        self._enable_pending = True

    def _stalled(self, k: int, skipped: int, late: float) -> None:
        """The clock found a stall of ``skipped`` cycles (and re-anchored): counted once."""
        tm = self.timing
        tm.record_stall(skipped)
        self._emit(k, "timing", {"overruns": tm.in_a_row, "lateness_us": late * 1e6,
                                 "stall_ms": late * 1e3, "skipped": skipped})
        lim, n = self.spec.overrun_limit, tm.skipped_in_a_row
        if lim is not None and self.state.running and n >= lim and k >= self._grace_k:
            self._quick_stop(k, Cause(
                CauseKind.LOOP_STALLED, f"loop: stalled, {n} cycles missed in a row (the last "
                f"stall {late * 1e3:.1f} ms)", count=n))

    def _quick_stop(self, k: int, cause: Cause) -> None:
        self._stop_on = False
        self.hardware.quick_stop()
        if self.bridged:
            self._end_bridging(k)
        self.cause = cause
        self._emit(k, "quick_stop", cause.fields())
        self._replace_pending(k, "quick_stop")
        self._set_state(k, State.QUICK_STOPPED, cause)

    def _lifecycle(self, k: int) -> None:
        """The states where the loop is not closed: what moves them on (after read)."""
        hw = self.hardware
        state = self.state
        if state is State.BOOTING:
            if self._can_arm():
                self._arm(k)
            elif not hw.enabled and not self._boot_enable:
                # drives not yet enabled: walk them there, with this and the next cycles
                self._boot_enable = True
                self._hw_enable()
            else:  # walking there, or enabled with an axis's TPDO1 still to come
                cause = self._health()
                if cause is not None:
                    cause = _as_cause(cause)
                    self._enable_failed(k, cause)
                    self._set_state(k, State.FAULT, cause)
        elif state is State.QUICK_STOPPED:
            # every power stage off, the stop ramps ended (gimbal_rt.hardware)
            if not hw.enabled and hw.disabled:
                self._set_state(k, State.FAULT, self.cause)
                if self._enable_wanted:
                    self._hw_enable()
        elif state is State.FAULT and self._enable_wanted:
            cause = self._health()
            if cause is None:
                if self._can_arm():
                    self._emit(k, "enabled", {})
                    self._arm(k)
            elif self._enable_pending or _as_cause(cause) != self.cause:
                self._enable_failed(k, _as_cause(cause))

    def _enable_failed(self, k: int, cause: Cause) -> None:
        """The enable asked did not take (or the cause changed meanwhile): said once."""
        self._enable_pending = False
        self.cause = cause
        self._emit(k, "enable_failed", cause.fields())
        if self._pending:
            self._resolve(k, ("fault_reset", "enable"), f"enable failed: {cause}")

    def _can_arm(self) -> bool:
        """The drives enabled and every axis's measurement this SYNC's (``fresh``): the only
        cycles :meth:`_arm` may close the loop on. Why fresh: a stale axis holds what the
        hardware kept, which on a fieldbus may be a TPDO1 of an earlier SYNC that came in late,
        between cycles, and was never a cycle's logged ``q_meas`` (a fresh cycle logs what it
        read, a bridged one its prediction); a hold pose taken from it was then a pose no log
        row has, and ``replay --verify`` differed at the arming cycle (seen on a loaded host:
        0.74 mrad on link 2, falling at 0.7 rad/s while the drives came up). Holding at a
        measurement one cycle newer is also the better pose."""
        fr = self._fresh
        return self.hardware.enabled and fr[0] and fr[1] and fr[2]

    def _arm(self, k: int) -> None:
        """Close the loop: HOLDING at the spec's start pose the first time if it has one,
        else at the current measurement (bumpless: integrators take the hold torque); only
        where :meth:`_can_arm`."""
        self._enable_wanted = False
        self._enable_pending = False
        self.cause = None
        # read now: a fieldbus knows its drives' torque resolution once they are up
        qt = self.hardware.torque_quantum
        self.controller.set_torque_quantum(
            qt if qt is not None and all(x > 0.0 for x in qt) else None)
        if not self._armed:  # the first hold: its first cycles' timing counted, not a stop
            self._grace_k = k + math.ceil(self.spec.overrun_grace / self.dt - 1e-9)
        if not self._armed and self.spec.q0 is not None:
            self._armed = True
            self._set_state(k, State.HOLDING, None)
            return
        self._armed = True
        hw = self.hardware
        pose = (float(hw.q_meas[0]), float(hw.q_meas[1]), float(hw.q_meas[2]))
        cfg = self.planner_cfg
        if cfg is not None:
            pose = tuple(min(max(pose[i], cfg.joint_ranges[i][0]), cfg.joint_ranges[i][1])
                         for i in range(3))  # type: ignore[assignment]
        self.controller.reset(pose, _ZERO3, hold=self.feedforward is None)
        ipd = self.controller.ipd
        if self.feedforward is not None and ipd is not None:
            # the tracking form (P on q - r, r = pose): its first torque is the feed-forward's
            # hold of the pose alone, as the I-PD form's is the integrators' (bumpless)
            ipd.reset(pose, _ZERO3, _ZERO3, w=1.0)
        self._hold(pose)
        self.timing.in_a_row = self.timing.skipped_in_a_row = 0
        self._set_state(k, State.HOLDING, None)

    def _hold(self, pose: tuple[float, float, float]) -> None:
        """Replace the reference by a rest at ``pose`` (the scripted reference and a stop's
        end)."""
        self._stop_on = False
        if self.planner_cfg is not None:
            self.planner = Planner(self.planner_cfg, pose)
        self._base[:] = pose
        self._sp_i = len(self._setpoints)
        self._next_sp_k = _NEVER
        self._sines = []
        self._sine_span = (0, 0)
        self._move_end = -1
        self.q_ref[:] = pose
        self.qd_ref[:] = 0.0
        self.qdd_ref[:] = 0.0
        self.ref[:] = pose

    # ------------------------------------------------------------------ stale measurements
    def _bridge(self, k: int, fresh: Sequence[bool], qm: list[float],
                qdm: list[float]) -> tuple[list[float], list[float]]:
        """This cycle's measurements with the stale axes predicted (see the module
        docstring); a ``bridged`` event where bridging starts on an axis, and where it ends."""
        qb, qdb, prev = self._qb, self._qdb, self._bridged_prev
        run = self._bridge_run
        ftc = self.ftc
        dt = self.dt
        for i in range(3):
            if fresh[i]:
                qb[i] = qm[i]
                qdb[i] = qdm[i]
                prev[i] = False
                if run[i]:
                    self._bridge_end(k, i)
                continue
            ax = ftc.axes[i] if ftc is not None else None
            q_last = qb[i] if prev[i] else qm[i]
            if ax is not None and ax.k > 0:
                # The sensor's own track advanced by the observer's velocity, in the sensors'
                # scale: never the observer's position, which carries the model's error (a
                # jump there and back at the bridge's ends reads as a sensor fault).
                v, eq, ev = ax.full.v, ax.est_q, ax.est_qd
                qb[i] = q_last + eq.gamma * v * dt
                qdb[i] = ev.gamma * v + ev.offset
            else:
                v_last = qdb[i] if prev[i] else qdm[i]
                qb[i] = q_last + v_last * dt
                qdb[i] = v_last
            prev[i] = True
            self.bridged += 1
            self.bridged_axes[i] += 1
            if not run[i]:
                self._emit(k, "bridged", {"axis": i + 1, "phase": "start",
                                          "count": self.bridged})
            run[i] += 1
        return qb, qdb

    def _bridge_end(self, k: int, i: int) -> None:
        """Bridging on axis ``i`` ended at cycle ``k`` (fresh again, or the loop opened): the
        axis was stale over cycles [k - cycles, k)."""
        n = self._bridge_run[i]
        self._bridge_run[i] = 0
        self._bridged_prev[i] = False
        self._emit(k, "bridged", {"axis": i + 1, "phase": "end", "cycles": n,
                                  "count": self.bridged})

    def _end_bridging(self, k: int) -> None:
        for i in range(3):
            if self._bridge_run[i]:
                self._bridge_end(k, i)
            self._bridged_prev[i] = False
