"""The final FTC scheme of the thesis (Fig 5.15), one axis at a time, at 1 kHz.

Owns the wiring of virtual sensors, observers and fault estimators for the six sensors:

    y_q, y_qd (faulty sensors)  --Eq 5.4-->  virtual sensors  yv_q = (y_q - f_q) / gamma_q,
                                                              yv_qd = (y_qd - f_qd) / gamma_qd
    observer C = I  (position path, Eq 5.19/5.26) <- u, yv_q, yv_qd   ->  q_hat (fault-free q)
    observer C = [1 0] (velocity path, Section 5.3) <- u, q_hat        ->  qd_hat (fault-free qd)
    estimator of the position sensor  <- (q_hat,  y_q)  -> gamma_q,  f_q
    estimator of the velocity sensor  <- (qd_hat, y_qd) -> gamma_qd, f_qd
    the controller closes its loop on q_hat and yv_qd (on yv_q instead while the axis is quiet).

Plants that are not the model (docs/ftc.md): the observers' model error is not a sensor fault,
and only kinematics (q' = qd) holds on every plant. So an episode may open, and a coast start,
only while the two virtual sensors of the axis disagree on kinematics (``kinematic_gate``: the
leaky residual sum((y_q,k - y_q,k-1) / gamma_q - dt yv_qd,k), quantisation and noise only on
healthy sensors since the velocity is a count difference over the same cycle), and for
``kinematic_hold`` after; and while nothing is suspected (no evidence, no open position
episode, no coast) the loop closes on the virtual position sensor, not on q_hat, which carries
the model's error (``loop_on_sensor``; back from q_hat over ``loop_blend``). With healthy
sensors the FTC then gives the controller exactly the raw sensors, whatever the plant.
``observer = "disturbance"`` (observer.DisturbanceObserver, not the default) replaces both
observers by position-input ones with a disturbance torque learnt while the axis is quiet.
Run-away guard (``guard``): an axis whose q_hat was further than ``guard`` from its trusted
sensor while nothing was suspected (the model's error) falls back to its raw sensors at its
first fault evidence, as does any axis whose estimate reaches a gamma bound: the estimators
fitted against such a q_hat run away. ``estimator = "kinematic"`` (option): per axis
estimators.KinematicFault estimates both sensors from kinematics and the onset's continuity
(no model), each change of the kinematic residual re-anchoring it, and the loop is on its
virtual sensors; it compensates the Tables 5.2-5.5 faults on plants that are not the model
(docs/ftc.md), the observers and RLS estimators then only run alongside.

The velocity observer is fed with the fault-free q_hat, not with the position sensor, so that a
position fault cannot leak into the velocity estimate (thesis 5.3). Must not compute torques and
must not touch sensors or buses: it sees numbers.

Timing (the fieldbus loop's, docs/design.md): the sensors of SYNC k describe the state at t_k; the
torque that acted over [t_{k-1}, t_k] is the one computed ``delay_cycles + 1`` cycles earlier,
which the caller passes. Each observer is advanced over [t_{k-1}, t_k] (exact ZOH/FOH, see
observer.py) and so gives the estimate at t_k, the instant of the measurements.

Rates (the thesis ran the estimation at 100 Hz with lambda = 0.9, a memory of 10 samples =
0.1 s): the estimators here run on block means of ``decimation`` = 10 cycles with lambda = 1 -
decimation dt / memory = 0.9: the same 0.1 s memory, and the mean of 10 count-difference
velocities is the 10 ms count difference, ten times less quantisation noise than one cycle's.
The six estimators are phase-shifted (sensor j closes its block when k mod 10 = j), so each
cycle runs at most one update and the cost per cycle stays flat. Regressor of the velocity
sensor: the mean of qd_hat over the cycle ((qd_hat_{k-1} + qd_hat_k) / 2), which is what a
count difference over that cycle measures.

Start-up (thesis 5.2): the observers start at the first measurement; during ``grace`` seconds
the estimators do not run and the controller is given the raw sensors, then the FTC takes over.

Estimators (estimators.py): RLS with forgetting and an information floor (no wind-up without
excitation), gated by the residual: an estimate moves only while a residual above
``threshold_position`` / ``threshold_velocity`` says a sensor changed, and for ``hold`` seconds
after the last one. The thresholds sit above the observers' model error in normal motion; a
fault smaller than them is not corrected, and one that the estimate misses by less than them
(e.g. a gain identified over little motion) is not re-examined: the observer follows the
slightly wrong virtual sensor, so the residual stays at the observer's lag. Hence the position
threshold is as low as the model allows: 2 mrad, with a false alarm in the fault-free runs only
from ~1 mrad (link 2 on the Table 4.2 path); with the constant b1 link 1 alarms at 2 mrad.
An episode that ends near the healthy sensor declares it healthy (``snap_*``), so model errors
do not pile up from fault to fault.

Observer model (Eq 3.6 with the input gain of the full model instead of its mean, Eq 3.4):
the torque acts through b_i(q_hat) = 1 / B_ii(q_hat) (link 1: 9.9 to 11.7 with q2, q3 where the
constant mean is 10.8; link 2: 51.8 to 53.5 with q3), the damping stays consistent with it
(b_i(q) (u - f_v v), not b_i(q) u - b_i f_v v, which would change the steady velocity), the
Coriolis diagonal c_ii(q_hat, qd_hat) qd_hat_i and link 2's gravity go through the same gain.
All are held over the cycle and enter as known inputs (see :meth:`FtcAxis.step`), evaluated
from the previous cycle's fault-free estimates by :class:`FtcPipeline` with the generated
model code (scalar float, no allocation). The constant-b1 velocity estimate of link 1 is the
model's open-loop prediction (L has ~0 in the velocity row) and was 1 % off in normal motion.

Coasting: when the position sensor jumps away from the C = I observer's one-cycle prediction
by more than ``threshold_position``, that observer runs on its model alone for ``coast``
seconds, so that the jump does not leak into q_hat (the fault-free memory the estimator
compares the sensor with) during the tens of milliseconds the estimator needs. Two things keep
the coast on the truth (``coast_gravity``, ``coast_bias``): link 2's gravity input is evaluated
at the observer's own predicted position, not at the virtual sensor that has just jumped (0.2
rad of offset there is ~8 rad/s^2 of phantom acceleration: at rest it put q_hat 2 mrad off in
50 ms, which the slow C = I position correction then took seconds to undo, and it was most of
the transients when faults began or ended on the Table 4.2 path); and the mean correction the
sensors applied over the last ``coast_bias`` seconds (state after a sensor step minus after a
model step) is applied during the coast, so that a model error the sensors were balancing (a
torque the model does not explain) is not integrated into a drift. Table 4.2 path with the
Tables 5.2-5.5 faults: 0.0410 deg RMS without either, 0.0337 with the gravity fix, 0.0332 with
both (fault-free 0.0272); neither acts in a run without a coast.

Healthy hypothesis (``healthy_position`` / ``healthy_velocity``, off by default): within an
episode, the estimator also scores (1, 0) against its estimate over the samples since the
change and declares the sensor healthy as soon as (1, 0) explains them as well, to within that
RMS (estimators.py). It ends an episode opened by a sensor healing at rest at once, but with
the coast fixed it bought nothing (0.0332 deg on the path above either way, 9.2646 -> 9.2747
deg on Tables 5.2-5.5, with 2 mrad over 5 samples), so it stays a switch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

from gimbal_rt.ftc.estimators import FaultPinv, FaultRls, KinematicFault
from gimbal_rt.ftc.observer import DisturbanceObserver, FullObserver, PositionObserver
from gimbal_rt.model.params import GimbalParams
from gimbal_rt.model.scalar import coriolis_matrix as _coriolis
from gimbal_rt.model.scalar import mass_matrix as _mass
from gimbal_rt.synthesis.gains import ObserverGains

__all__ = ["FtcConfig", "FtcAxis", "FtcPipeline", "ESTIMATORS"]

ESTIMATORS = ("rls", "pinv", "kinematic")
OBSERVERS = ("disturbance", "thesis")


@dataclass(frozen=True)
class FtcConfig:
    """Configuration of the FTC pipeline (validated)."""

    estimator: str = "rls"  # "rls" (thesis' final) | "pinv" (Eq 5.5, comparison) |
    #                         "kinematic" (estimators.KinematicFault: both sensors of an axis
    #                         from kinematics and the onset's continuity, plant-independent)
    compensate: bool = False  # the compensated virtual sensor of Eq 5.6-5.8 (comparison)
    memory: float = 0.1  # s, T0 of Eq 5.9 for the position sensors (thesis: lambda 0.9, 100 Hz)
    memory_velocity: float = 0.1  # s, T0 for the velocity sensors
    decimation: int = 10  # cycles per estimator sample (block mean)
    grace: float = 1.0  # s during which the FTC does not act (thesis 5.2)
    excitation_position: float = 1e-3  # rad: spread of q_hat over the memory that excites gamma
    excitation_velocity: float = 0.01  # rad/s: the same for qd_hat
    threshold_position: float = 2e-3  # rad: residual that starts an estimation (fault evidence)
    threshold_velocity: float = 0.03  # rad/s
    hold: float = 1.0  # s an estimation goes on after the last residual above the threshold
    reset_stiffness: float = 10.0  # gamma information at a fresh start, in floors
    snap_position: float = 0.012  # rad: an episode ending with |f| below this and |gamma - 1|
    #                              below residual_threshold declares the sensor healthy again
    snap_velocity: float = 0.03  # rad/s: the same for the velocity sensors
    span_position: float = 0.02  # rad: an episode closes only after q_hat spanned this much
    #                              (gain identifiable) or after max_hold s (0: close after hold)
    span_velocity: float = 0.0  # rad/s: the same for qd_hat; off: velocity gains need
    #                            acceleration, and on the slow sines of Tables 5.2-5.5 holding
    #                            the episode open left qd1's gain at 0.70 for a true 0.9
    max_hold: float = 2.0  # s
    healthy_position: float = 0.0  # rad: within an episode, (1, 0) is declared as soon as it
    #                               explains the samples since the change as well as the
    #                               estimate does, to within this RMS (0: off)
    healthy_velocity: float = 0.0  # rad/s: the same for the velocity sensors
    healthy_samples: int = 10  # estimator samples an episode needs before that test
    coast: float = 0.3  # s the position observer runs on its model after the position sensor
    #                     jumped away from it by more than threshold_position (0: never)
    coast_bias: float = 0.05  # s: memory of the observer's mean sensor correction, which a
    #                          coast keeps applying (0: coast on the bare model)
    coast_gravity: bool = True  # while coasting, link 2's gravity input at the observer's
    #                              own position instead of at the virtual sensor
    schedule_input: bool = True  # observers' input gain b_i(q_hat) = 1 / B_ii(q_hat)
    coriolis: bool = True  # and the Coriolis diagonal c_ii(q_hat, qd_hat) qd_hat_i as a known
    #                        input (only with schedule_input)
    observer: str = "thesis"  # "disturbance": position-input observers with a disturbance torque
    #                         that learns the model's error while the sensors are trusted;
    #                         "thesis": Eq 5.19/5.26's observers as synthesised
    observer_bandwidth: float = 20.0  # rad/s: tracking poles at 0.75, 1, 1.25 x this
    kinematic_gate: float = 5e-4  # rad: a fault episode may open (and a coast start) only
    #                               while the two virtual sensors of the axis disagree by
    #                               this much on kinematics (q' = qd); 0: the thesis' gate only
    kinematic_memory: float = 0.1  # s: leak of that kinematic residual
    kinematic_hold: float = 0.5  # s the kinematic evidence lasts after its residual fell back
    loop_on_sensor: bool = True  # close the loop on the virtual position sensor while the
    #                              axis is quiet (no evidence, episode or coast), on q_hat else
    loop_blend: float = 0.2  # s over which the loop goes back from q_hat to the sensor
    kinematic_settle: float = 0.3  # s: with estimator "kinematic", no new onset this soon
    #                               after one (the fit is still converging)
    kinematic_persist: int = 30  # cycles the residual must stay above the gate for a new
    #                              onset within an episode
    guard: float = 5e-3  # rad: run-away guard (estimator "rls"): an axis whose observer was
    #                     this far from its trusted sensor while nothing was suspected (the
    #                     model's error, learnt while healthy) falls back to its raw sensors
    #                     at its first fault evidence, and any axis whose estimate reaches
    #                     gamma_min / gamma_max falls back at once (0: off)
    pinv_window: int = 10  # n of Eq 5.5
    residual_threshold: float = 0.03  # Eq 5.8: |gamma - 1| below which the sensor is trusted
    gamma_min: float = 0.1
    gamma_max: float = 10.0
    dt: float = 1e-3

    def __post_init__(self) -> None:
        if self.observer not in OBSERVERS:
            raise ValueError(f"ftc.observer: expected one of {', '.join(OBSERVERS)}, "
                             f"got {self.observer!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"ftc.estimator: expected one of {', '.join(ESTIMATORS)}, "
                             f"got {self.estimator!r}")
        for name in ("compensate", "schedule_input", "coriolis", "coast_gravity",
                     "loop_on_sensor"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ftc.{name}: expected true or false, got {getattr(self, name)!r}")
        if isinstance(self.decimation, bool) or not isinstance(self.decimation, int) or not (
                1 <= self.decimation <= 1000):
            raise ValueError(f"ftc.decimation: expected an integer in [1, 1000], "
                             f"got {self.decimation!r}")
        floats = [f.name for f in fields(self) if f.type in ("float", float)]
        for name in floats:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"ftc.{name}: expected a finite number, got {v!r}")
            if name in ("grace", "coast", "span_position", "span_velocity", "max_hold",
                        "coast_bias", "healthy_position", "healthy_velocity",
                        "kinematic_gate", "kinematic_hold", "loop_blend",
                        "kinematic_settle", "guard"):
                if v < 0.0:
                    raise ValueError(f"ftc.{name}: expected >= 0, got {v}")
            elif v <= 0.0:
                raise ValueError(f"ftc.{name}: expected > 0, got {v}")
        for name in ("memory", "memory_velocity"):
            if getattr(self, name) <= self.decimation * self.dt:
                raise ValueError(f"ftc.{name}: must be longer than one estimator sample "
                                 f"({self.decimation * self.dt} s), got {getattr(self, name)}")
        if not 0.0 < self.gamma_min < 1.0 < self.gamma_max:
            raise ValueError("ftc.gamma_min / gamma_max: expected 0 < gamma_min < 1 < gamma_max")
        if isinstance(self.healthy_samples, bool) or not isinstance(self.healthy_samples, int) or (
                self.healthy_samples < 1):
            raise ValueError(f"ftc.healthy_samples: expected an integer >= 1, got "
                             f"{self.healthy_samples!r}")
        if isinstance(self.kinematic_persist, bool) or not isinstance(
                self.kinematic_persist, int) or self.kinematic_persist < 1:
            raise ValueError(f"ftc.kinematic_persist: expected an integer >= 1, got "
                             f"{self.kinematic_persist!r}")
        if isinstance(self.pinv_window, bool) or not isinstance(self.pinv_window, int) or (
                self.pinv_window < 1):
            raise ValueError(f"ftc.pinv_window: expected an integer >= 1, got "
                             f"{self.pinv_window!r}")

    def forgetting(self, velocity: bool = False) -> float:
        """lambda per estimator sample for the memory T0 (Eq 5.9: T0 = 1 / (1 - lambda))."""
        return 1.0 - 1.0 / self.memory_samples(velocity)

    def memory_samples(self, velocity: bool = False) -> float:
        return (self.memory_velocity if velocity else self.memory) / (self.decimation * self.dt)


def _zero(_q: float) -> float:
    return 0.0


class FtcAxis:
    """The FTC of one axis: two virtual sensors, two observers, two estimators.

    After :meth:`step`: ``q_ctrl``, ``v_ctrl`` (what the controller uses), ``q_hat``,
    ``qd_hat`` (fault-free estimates), ``yv_q``, ``yv_qd`` (virtual sensors) and the estimates
    ``gamma_q``, ``offset_q``, ``gamma_qd``, ``offset_qd`` (properties of the estimators).
    """

    __slots__ = ("full", "pos", "est_q", "est_qd", "_grav_f", "_grav_p", "_dec", "_ph_q",
                 "_ph_v", "_grace", "_comp", "_thr", "_dt", "k", "q_ctrl", "v_ctrl", "q_hat",
                 "qd_hat", "yv_q", "yv_qd", "_coast_n", "_coast", "_above", "_thr_q", "_p",
                 "_nq", "_nv", "_sqx", "_sqy", "_svx", "_svy", "active", "damping", "b", "_hsnap",
                 "_cb", "_cq", "_cv", "_coast_grav", "_kg", "_klam", "_kn", "_kin",
                 "kin_residual", "_yq_prev", "_los", "_w", "_wstep", "_dist", "kinest",
                 "_ksettle", "_kpersist", "_kc", "_gn", "fallbacks", "model_error")

    def __init__(self, observers: ObserverGains, link: int, config: FtcConfig,
                 gravity_accel: Callable[[float], float]) -> None:
        ol = observers.link(link)
        self._dist = config.observer == "disturbance"
        self.full: FullObserver | DisturbanceObserver
        self.pos: PositionObserver | DisturbanceObserver
        if self._dist:
            bw = config.observer_bandwidth
            poles = (0.75 * bw, bw, 1.25 * bw)
            lf = ol.l_full
            self.full = DisturbanceObserver(ol, poles, (float(lf[0][0]), float(lf[1][0])),
                                            config.dt)
            lp = ol.l_position
            self.pos = DisturbanceObserver(ol, poles, (float(lp[0]), float(lp[1])), config.dt)
        else:
            self.full = FullObserver(ol, config.dt)
            self.pos = PositionObserver(ol, config.dt)
        self._grav_f = gravity_accel if self.full.gravity_input else _zero
        self._grav_p = gravity_accel if self.pos.gravity_input else _zero
        bounds = (config.gamma_min, config.gamma_max)
        if config.estimator in ("rls", "kinematic"):
            hold = round(config.hold / (config.decimation * config.dt))
            mh = round(config.max_hold / (config.decimation * config.dt))
            self.est_q: FaultRls | FaultPinv = FaultRls(
                config.forgetting(False),
                config.memory_samples(False) * config.excitation_position ** 2, 1e-9, bounds,
                config.threshold_position, hold, config.reset_stiffness,
                config.residual_threshold, config.snap_position, config.span_position, mh,
                config.healthy_position, config.healthy_samples)
            self.est_qd: FaultRls | FaultPinv = FaultRls(
                config.forgetting(True),
                config.memory_samples(True) * config.excitation_velocity ** 2, 1e-9, bounds,
                config.threshold_velocity, hold, config.reset_stiffness,
                config.residual_threshold, config.snap_velocity, config.span_velocity, mh,
                config.healthy_velocity, config.healthy_samples)
        else:
            self.est_q = FaultPinv(config.pinv_window, bounds)
            self.est_qd = FaultPinv(config.pinv_window, bounds)
        # estimator "kinematic": both sensors from kinematics; est_q / est_qd only carry
        # its estimates (and episode count) to the virtual sensors and the callers
        self.kinest = (KinematicFault(config.dt, bounds, decimation=config.decimation)
                       if config.estimator == "kinematic" else None)
        self._ksettle = round(config.kinematic_settle / config.dt)
        self._kpersist = config.kinematic_persist
        self._kc = 0
        # run-away guard (estimator "rls"): the model error tolerated, rad (0: off)
        self._gn = config.guard if config.estimator == "rls" else 0.0
        self.model_error = 0.0  # largest |q_hat - yv_q| while nothing was suspected
        self.fallbacks = 0
        self._dec = config.decimation
        self._ph_q = (2 * (link - 1)) % config.decimation
        self._ph_v = (2 * (link - 1) + 1) % config.decimation
        self._grace = round(config.grace / config.dt)
        self._comp = config.compensate
        self._thr = config.residual_threshold
        self._thr_q = config.threshold_position
        self._coast_n = round(config.coast / config.dt)
        self._coast = 0
        self._above = False
        self._hsnap = 0
        # Low-pass weight of the mean correction (0: off).
        self._cb = math.exp(-config.dt / config.coast_bias) if config.coast_bias > 0.0 else 0.0
        self._cq = self._cv = 0.0
        self._coast_grav = config.coast_gravity
        self._dt = config.dt
        # Kinematic consistency of the two virtual sensors (q' = qd holds on every plant).
        self._kg = config.kinematic_gate
        self._klam = math.exp(-config.dt / config.kinematic_memory)
        self._kn = round(config.kinematic_hold / config.dt)
        self._kin = 0
        self.kin_residual = 0.0
        self._yq_prev = 0.0
        self._los = config.loop_on_sensor
        self._w = 1.0  # weight of the virtual sensor in the loop (1 - weight of q_hat)
        self._wstep = config.dt / config.loop_blend if config.loop_blend > 0.0 else 1.0
        # The model's input gain and its damping per unit torque (A22 = -b d): with the input
        # gain scheduled, b(q) (u - d v) keeps the model's steady velocity u / d.
        self.b = float(ol.b)
        self.damping = -float(ol.a[1, 1]) / self.b
        self.k = 0
        self.active = False
        self.q_ctrl = self.v_ctrl = self.q_hat = self.qd_hat = self.yv_q = self.yv_qd = 0.0
        # Previous cycle's inputs: yv_q, yv_qd, q_hat, qd_hat, grav_f, grav_p.
        self._p = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        self._nq = self._nv = 0
        self._sqx = self._sqy = self._svx = self._svy = 0.0

    @property
    def gamma_q(self) -> float:
        return self.est_q.gamma

    @property
    def offset_q(self) -> float:
        return self.est_q.offset

    @property
    def gamma_qd(self) -> float:
        return self.est_qd.gamma

    @property
    def offset_qd(self) -> float:
        return self.est_qd.offset

    def reset(self) -> None:
        """Forget everything: the next :meth:`step` starts the observers at its measurements."""
        self.k = 0
        self.active = False
        self._coast = 0
        self._above = False
        self._hsnap = 0
        self._cq = self._cv = 0.0
        self._kin = 0
        self.kin_residual = 0.0
        self._w = 1.0
        self._kc = 0
        self.model_error = 0.0
        self.fallbacks = 0
        if self.kinest is not None:
            self.kinest.reset()
        self.est_q.reset()
        self.est_qd.reset()
        self._nq = self._nv = 0
        self._sqx = self._sqy = self._svx = self._svy = 0.0

    def step(self, yq: float, yv: float, u: float, r: float = 1.0, cq: float = 0.0) -> None:
        """One cycle with the sensors (y_q, y_qd) of SYNC k and the torque u over [k-1, k].

        ``r`` = b_i(q_hat) / b_i: the input gain at the start of the cycle relative to the
        model's constant one; ``cq``: the Coriolis diagonal c_ii(q_hat, qd_hat) (N m s), a
        velocity-proportional torque like the viscous friction. Both are held over the cycle
        and enter as known inputs: ``r (u - (d + cq) v_hat) + b d v_hat`` on top of the
        model's own ``-b d v_hat``, i.e. the torque input becomes u_eff below (so the
        discretised matrices stay valid and the error poles stay where the synthesis put them;
        the velocity feedback in u_eff only moves the model's own damping pole, which the
        observer's error dynamics share with the plant)."""
        eq, ev = self.est_q, self.est_qd
        # Virtual sensors (Eq 5.4) with the current estimates.
        vq = (yq - eq.offset) / eq.gamma
        vv = (yv - ev.offset) / ev.gamma
        if self._comp:
            # Eq 5.6-5.8: trust the sensor itself while |gamma - 1| is below the threshold.
            if abs(eq.gamma - 1.0) <= self._thr:
                vq = yq
            if abs(ev.gamma - 1.0) <= self._thr:
                vv = yv
        k = self.k
        p = self._p
        # Kinematic consistency of the virtual sensors under the current estimates: the
        # position reading's increment against the velocity reading (a count difference over
        # the same cycle), leaky. On healthy sensors it is quantisation and noise only,
        # whatever the plant: the model (and its error) does not enter.
        kg = self._kg
        kr = (self._klam * self.kin_residual + (yq - self._yq_prev) / eq.gamma - self._dt * vv
              if k > 0 else 0.0)
        self._yq_prev = yq
        self.kin_residual = kr
        if kg > 0.0:
            if kr > kg or kr < -kg:
                self._kin = self._kn
            elif self._kin > 0:
                self._kin -= 1
            evidence = self._kin > 0
        else:
            evidence = True
        kin = self.kinest
        if kin is not None and k >= self._grace:
            # Kinematic estimator: a residual above the gate is an onset (within an episode
            # only once the fit has settled and the residual persists).
            above_k = kr > kg or kr < -kg
            self._kc = self._kc + 1 if above_k else 0
            # a jump (10 x the gate) needs no persistence
            onset = above_k and (not kin.open or (kin.age > self._ksettle and (
                self._kc >= self._kpersist or kr > 10.0 * kg or kr < -10.0 * kg)))
            if kin.step(yq, yv, vq, kr, onset, self._kc > 0 and kin.age > self._ksettle):
                eq.gamma, eq.offset, ev.gamma, ev.offset = kin.gq, kin.fq, kin.gv, kin.fv
                vq = (yq - eq.offset) / eq.gamma
                vv = (yv - ev.offset) / ev.gamma
            if onset:
                eq.episodes = kin.episodes
                self._kc = 0
                self.kin_residual = 0.0
        gf = self._grav_f(vq)
        full, pos = self.full, self.pos
        if k == 0:
            full.reset(vq, vv)
            pos.reset(vq, vv)
            qh, vh_prev = vq, vv
            gp = self._grav_p(qh)
        else:
            if k >= self._grace and self._coast_n:
                # Has the position sensor just jumped away from the observer's prediction?
                # Then let the observer coast on its model while the estimator identifies
                # the fault. On the rising edge only: a residual that stays large (or an
                # observer error that grows slowly past the threshold) must not keep the
                # observer away from its sensor for longer than one coast.
                res = yq - eq.gamma * (full.q + full.v * self._dt) - eq.offset
                above = res > self._thr_q or res < -self._thr_q
                if above and not self._above and evidence:
                    self._coast = self._coast_n
                self._above = above
            if self._dist:
                # Learn the model's error only while every sensor of the axis is trusted.
                track = self._coast == 0 and not eq.active and not ev.active and not (
                    kg > 0.0 and self._kin > 0)
                full.tracking = pos.tracking = track  # type: ignore[union-attr]
            d = self.damping
            uf = r * (u - (d + cq) * full.v) + d * full.v
            up = r * (u - (d + cq) * pos.v) + d * pos.v
            cb = self._cb
            if self._coast > 0:
                self._coast -= 1
                if self._coast_grav:
                    # Link 2's gravity at the observer's own (predicted) position: the virtual
                    # sensor it would otherwise be evaluated at is the one that just jumped
                    # (0.2 rad there is ~8 rad/s^2 of phantom acceleration on link 2).
                    gf = self._grav_f(full.q + full.v * self._dt)
                full.coast(uf, r * p[4], r * gf)
                if cb > 0.0:
                    # Keep applying the correction the sensors made on average just before:
                    # it balances the model's error (at rest, a torque the model does not
                    # explain), which the bare model would integrate into a drift.
                    full.q += self._cq
                    full.v += self._cv
            elif cb > 0.0:
                full.step_tracked(uf, r * p[4], r * gf, p[0], vq, p[1], vv)
                self._cq = cb * self._cq + (1.0 - cb) * full.dq
                self._cv = cb * self._cv + (1.0 - cb) * full.dv
            else:
                full.step(uf, r * p[4], r * gf, p[0], vq, p[1], vv)
            qh = full.q
            gp = self._grav_p(qh)
            pos.step(up, r * p[5], r * gp, p[2], qh)
            vh_prev = p[3]
        vh = pos.v
        p[0] = vq
        p[1] = vv
        p[2] = qh
        p[3] = vh
        p[4] = gf
        p[5] = gp
        self.yv_q = vq
        self.yv_qd = vv
        self.q_hat = qh
        self.qd_hat = vh
        self.k = k + 1
        if k < self._grace:
            self.q_ctrl = yq
            self.v_ctrl = yv
            return
        self.active = True
        if self._gn > 0.0:
            if self.fallbacks:
                # fallen back: the raw sensors, the estimators no longer run
                self.q_ctrl = yq
                self.v_ctrl = yv
                return
            suspected = self._coast > 0 or eq.active or ev.active or (kg > 0.0 and self._kin > 0)
            if not suspected:
                d = qh - vq
                if d > self.model_error or -d > self.model_error:
                    self.model_error = d if d > 0.0 else -d
            gl, gh = eq.gmin, eq.gmax
            if (suspected and self.model_error > self._gn) or not (
                    gl < eq.gamma < gh and gl < ev.gamma < gh):
                # The estimators would fit the fault against a q_hat that carries more model
                # error than a fault (or they have run to their bounds): the raw sensors are
                # better than what they would make of them.
                self.fallbacks += 1
                eq.reset()
                ev.reset()
                eq.episodes = ev.episodes = 1
                self.q_ctrl = yq
                self.v_ctrl = yv
                return
        if kin is not None:
            # plant-independent: the loop is always on the virtual sensors
            self.q_ctrl = vq
            self.v_ctrl = vv
            return
        if self._los:
            # On the sensor while nothing says it is faulty (then the FTC costs nothing on a
            # plant its model does not match: q_hat carries the model's error); on q_hat at
            # once when something does, back to the sensor gradually (no torque step).
            if self._coast == 0 and not eq.active and not (kg > 0.0 and self._kin > 0):
                w = self._w + self._wstep
                self._w = w if w < 1.0 else 1.0
            else:
                self._w = 0.0
            w = self._w
            self.q_ctrl = vq if w >= 1.0 else qh + w * (vq - qh)
        else:
            self.q_ctrl = qh
        self.v_ctrl = vv
        # Block means for the estimators, each closed at its own phase (one update per cycle).
        self._sqx += qh
        self._sqy += yq
        self._nq += 1
        self._svx += 0.5 * (vh + vh_prev)
        self._svy += yv
        self._nv += 1
        dec = self._dec
        ph = k % dec
        if ph == self._ph_q:
            if self._nq == dec:
                inv = 1.0 / dec
                eq.update(self._sqx * inv, self._sqy * inv, evidence)
                if eq.healthy_snaps != self._hsnap:
                    # The sensor was found healthy again: no reason to coast any longer.
                    self._hsnap = eq.healthy_snaps
                    self._coast = 0
            self._sqx = self._sqy = 0.0
            self._nq = 0
        if ph == self._ph_v:
            if self._nv == dec:
                inv = 1.0 / dec
                ev.update(self._svx * inv, self._svy * inv, evidence)
            self._svx = self._svy = 0.0
            self._nv = 0


class FtcPipeline:
    """FTC of the three axes (thesis Fig 5.15)."""

    __slots__ = ("config", "axes", "_k", "_r", "_sched", "_cor")

    def __init__(self, observers: ObserverGains, config: FtcConfig | None = None, *,
                 params: GimbalParams) -> None:
        from gimbal_rt.model import control_model
        from gimbal_rt.model.dynamics import coefficients

        self.config = config if config is not None else FtcConfig()
        gravity_accel2 = control_model(params).gravity_accel2  # the controller's model's
        self.axes = (FtcAxis(observers, 1, self.config, gravity_accel2),
                     FtcAxis(observers, 2, self.config, gravity_accel2),
                     FtcAxis(observers, 3, self.config, gravity_accel2))
        self._k = coefficients(params)
        self._sched = self.config.schedule_input
        self._cor = self.config.coriolis
        a1, a2, a3 = self.axes
        self._r = (1.0 / a1.b, 1.0 / a2.b, 1.0 / a3.b)

    def reset(self) -> None:
        for a in self.axes:
            a.reset()

    def step(self, yq1: float, yq2: float, yq3: float, yv1: float, yv2: float, yv3: float,
             u1: float, u2: float, u3: float) -> None:
        a1, a2, a3 = self.axes
        if self._sched and a1.k:
            # Input gains at the start of the cycle, from the fault-free estimates of the last
            # one (B does not depend on q1).
            q2, q3 = a2.q_hat, a3.q_hat
            m11, _, _, m22, _, m33 = _mass(0.0, q2, q3, self._k)
            s1, s2, s3 = self._r
            r1, r2, r3 = s1 / m11, s2 / m22, s3 / m33
            if self._cor:
                v1, v2, v3 = a1.qd_hat, a2.qd_hat, a3.qd_hat
                c = _coriolis(0.0, q2, q3, v1, v2, v3, self._k)
                a1.step(yq1, yv1, u1, r1, c[0])
                a2.step(yq2, yv2, u2, r2, c[4])
                a3.step(yq3, yv3, u3, r3, c[8])
            else:
                a1.step(yq1, yv1, u1, r1)
                a2.step(yq2, yv2, u2, r2)
                a3.step(yq3, yv3, u3, r3)
        else:
            a1.step(yq1, yv1, u1)
            a2.step(yq2, yv2, u2)
            a3.step(yq3, yv3, u3)

    @property
    def fallbacks(self) -> int:
        """Axes the run-away guard (or the kinematic estimator's) sent to the raw sensors."""
        return sum(a.fallbacks + (a.kinest.fallbacks if a.kinest is not None else 0)
                   for a in self.axes)

    def estimates(self) -> list[dict[str, float | int | str]]:
        """Current (gamma, offset) of the six sensors, axis by axis."""
        out: list[dict[str, float | int | str]] = []
        for i, a in enumerate(self.axes):
            out.append({"axis": i + 1, "sensor": "position", "gamma": a.est_q.gamma,
                        "offset": a.est_q.offset})
            out.append({"axis": i + 1, "sensor": "velocity", "gamma": a.est_qd.gamma,
                        "offset": a.est_qd.offset})
        return out
