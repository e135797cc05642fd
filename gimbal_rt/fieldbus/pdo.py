"""The PDOs of the master: their mapping from the EDS, and the TPDO1s judged as measurements.

Owns :func:`map_pdos` (the CiA 301 procedure: CST RPDO1 or CSP RPDO2, the other RPDO invalid,
TPDO1, TPDO2, TPDO3 for the simulated truth, each checked against what the master decodes)
and :class:`Tpdo1Tracker`: per node the measurement (``q``, ``qd``, ``fresh``), the SYNC it
answers, the debt of answers, the plausibility bound and the candidate track, the TPDO1s
missing in a row, and the counters of the ones not used. Must not send (map_pdos writes
through the SDO client it is given) nor know the CiA-402 phase.

Frames matched to their SYNC: each TPDO1 carries the counter of the SYNC its sample was latched
at (0x2051). Only one of the SYNC just sent is used (``fresh``); one of an earlier SYNC (a drive
answering late, after the next SYNC went out) is ``stale``: counted, not used, the cycle
bridges that node (as for a missing TPDO1), and it pays that SYNC's answer off the node's
debt. One whose counter this master never sent (0: the answer to a SYNC without a counter, a
foreign one; above the overflow value; above the highest counter sent so far) answers no SYNC
of ours: a spoof sign, ``unsent_counter``, not used and not taken as a sign of life. A frame a
whole multiple of ``sync_overflow`` SYNCs late has the current counter: the plausibility bound
is what still stands in its way (at 1 kHz and 240, 240 ms late: a stall the health limits see).

A TPDO1 whose position jumps further than the last one used allows (:func:`accel_bound`) is
not used (the cycle bridges it), nor is one beyond one per SYNC sent (``duplicate``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import can
import numpy as np
from numpy.typing import NDArray

from gimbal_rt.fieldbus.latch import CauseLatch
from gimbal_rt.fieldbus.nmt import BootWatch
from gimbal_rt.fieldbus.sdo import MasterError
from gimbal_rt.fieldbus.sync import SyncProducer
from gimbal_rt.hardware import Cause, CauseKind
from protocol.cia301 import COB_INVALID
from protocol.eds import Dictionary
from protocol.pdo import (
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    Codec,
    PdoLayout,
    compile_codec,
    layout_from_dictionary,
)
from protocol.scaling import Scaling

__all__ = ["PLAUSIBLE_ACCEL_FACTOR", "PLAUSIBLE_COUNTS", "RX_SLACK", "Tpdo1Tracker",
           "accel_bound", "accel_bound_cached", "map_pdos"]

#: TPDO1 plausibility: encoder counts added to the bound (quantisation, noise, a late latch).
PLAUSIBLE_COUNTS = 8
#: ... and the factor on the torque-limited acceleration (Coriolis, model error, another plant).
PLAUSIBLE_ACCEL_FACTOR = 2.0
#: Periods the TPDO1 bound may add for answers received since the last one used, beyond the
#: SYNC intervals (a drive answering a backlog of SYNCs in a burst)
RX_SLACK = 8

#: The decoders of one TPDO: COB-ID -> (node index, codec).
Decoders = dict[int, tuple[int, Codec]]


def accel_bound(tau_max: Sequence[float], params: object | None = None) -> tuple[float, ...]:
    """The largest |qdd_i| (rad/s^2) the gimbal can have with |tau_j| <= ``tau_max[j]`` (N m),
    over a grid of the poses that matter (q2, q3; the mass matrix does not depend on q1):
    max over q of (|M(q)^-1| tau_max + |M(q)^-1 g(q)|)_i, times PLAUSIBLE_ACCEL_FACTOR. From
    gimbal_rt.model (``params``: its GimbalParams, None for the defaults), imported here only."""
    from gimbal_rt.model.dynamics import gravity_torque, mass_matrix
    from gimbal_rt.model.params import GimbalParams

    p = params if isinstance(params, GimbalParams) else None
    tau: NDArray[np.float64] = np.abs(np.asarray(tau_max, dtype=np.float64))
    best: NDArray[np.float64] = np.zeros(3)
    grid = np.linspace(-math.pi, math.pi, 25)
    for q2 in grid:
        for q3 in grid:
            q = (0.0, float(q2), float(q3))
            m_inv = np.asarray(np.linalg.inv(mass_matrix(q, p)), dtype=np.float64)
            g: NDArray[np.float64] = np.asarray(gravity_torque(q, p), dtype=np.float64)
            best = np.maximum(best, np.abs(m_inv).dot(tau) + np.abs(m_inv.dot(g)))
    return tuple(float(x) * PLAUSIBLE_ACCEL_FACTOR for x in best)


@functools.lru_cache(maxsize=8)
def accel_bound_cached(tau_max: tuple[float, ...]) -> tuple[float, ...]:
    return accel_bound(tau_max)


def map_pdos(node: int, i: int, d: Dictionary, write: Callable[[int, int, int, int, str], None],
             csp: bool, truth_pdo: bool, rpdo_deadline_ms: int, rpdo: can.Message,
             tpdo1: Decoders, tpdo2: Decoders, tpdo3: Decoders) -> list[PdoLayout]:
    """Write the PDOs of node ``node`` (index ``i``) as the EDS defines them (the CiA 301
    procedure): CST RPDO1 or CSP RPDO2 (the other RPDO invalid), TPDO1, TPDO2 (TPDO3 with
    ``truth_pdo``). Sets ``rpdo``'s id and adds the TPDOs' decoders."""
    w = write
    out = []
    rx_used = 2 if csp else 1
    rx_unused = 1 if csp else 2
    unused = layout_from_dictionary(d, True, rx_unused)
    w(node, RPDO_COMM + rx_unused - 1, 1, unused.cob_id | COB_INVALID, "map")
    pdos = [(True, rx_used), (False, 1), (False, 2)]
    if truth_pdo:
        pdos.append((False, 3))
    for receive, number in pdos:
        lay = layout_from_dictionary(d, receive, number)
        if receive or number == 3:
            lay = replace(lay, valid=True)
        comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
        mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
        w(node, comm, 1, lay.cob_id | COB_INVALID, "map")
        w(node, comm, 2, lay.transmission_type, "map")
        if not receive:
            w(node, comm, 3, lay.inhibit_time, "map")
            w(node, comm, 5, lay.event_timer, "map")
        elif rpdo_deadline_ms:
            w(node, comm, 5, rpdo_deadline_ms, "map")
        w(node, mapping, 0, 0, "map")
        for k, obj in enumerate(lay.objects, start=1):
            w(node, mapping, k, obj.value, "map")
        w(node, mapping, 0, len(lay.objects), "map")
        w(node, comm, 1, lay.cob_id, "map")
        st = compile_codec(lay.objects, d)
        where = f"node {node}, map, 0x{mapping:04X}"
        if receive:
            want = [0x6040, 0x607A] if csp else [0x6040, 0x6071]
            if [o.index for o in lay.objects] != want:
                raise MasterError(f"{where}: {lay.name} must map controlword + target "
                                  f"{'position' if csp else 'torque'} (EDS)")
            rpdo.arbitration_id = lay.cob_id
        elif number == 1:
            if [o.index for o in lay.objects] != [0x6064, 0x2052, 0x2051]:
                raise MasterError(f"{where}: TPDO1 must map position actual, velocity "
                                  f"actual (24 bit) + the SYNC counter of the sample")
            tpdo1[lay.cob_id] = (i, st)
        elif number == 3:
            if [o.index for o in lay.objects] != [0x2041]:
                raise MasterError(f"{where}: TPDO3 must map the simulated true position")
            tpdo3[lay.cob_id] = (i, st)
        else:
            if [o.index for o in lay.objects] != [0x6041, 0x6077]:
                raise MasterError(f"{where}: TPDO2 must map statusword + torque actual")
            tpdo2[lay.cob_id] = (i, st)
        out.append(lay)
    return out


class Tpdo1Tracker:
    """The TPDO1s of ``nodes`` as measurements (index i = position in ``nodes``); ``sync``
    gives the SYNC count and counters, ``boots`` the boot-ups being judged."""

    def __init__(self, nodes: Sequence[int], cycle: float, max_missed: int,
                 sync: SyncProducer, boots: BootWatch, latch: CauseLatch) -> None:
        n = len(nodes)
        self.nodes = tuple(nodes)
        self.q = [0.0] * n
        self.qd = [0.0] * n
        self.fresh = [False] * n  # TPDO1 of this cycle received
        self.missed = 0  # TPDO1s that did not arrive in their cycle
        self.miss_run = [0] * n
        self.pos_raw = [0] * n  # last position actual, counts (CSP hold target)
        # Frames that cannot be the drives' (module docstring), counted per node.
        self.implausible = [0] * n  # TPDO1s not used: a jump no torque could make
        self.duplicate = [0] * n  # TPDO1s beyond one per SYNC (not used)
        self.stale = [0] * n  # TPDO1s of an earlier SYNC than the last one sent (not used)
        self.unsent_counter = [0] * n  # TPDO1s with a SYNC counter never sent (not used)
        self._sync = sync
        self._boots = boots
        self._latch = latch
        self._max_missed = max_missed
        self.pos_f = [0.0] * n
        self._vel_f = [0.0] * n
        self._acc_k = [-1] * n  # SYNC interval of the last TPDO1 used (-1: none since start)
        self._acc_q = [0.0] * n  # its position (rad)
        self._acc_v = [0.0] * n  # the speed the next one's bound assumes (_set_acc_v)
        self._dt = cycle
        self._cand_k = [-1] * n  # a TPDO1 not used, of an interval with none used (-1: none)
        self._cand_q = [0.0] * n
        self._cand_qd = [0.0] * n
        self._cand_pos = [0] * n
        self._cand_vq = [0.0] * n
        self._cand_n = [0] * n  # intervals in a row of one such frame each, agreeing
        self.rx_k = [-1] * n  # SYNC interval of the last TPDO1 received, used or not
        # TPDO1s the node owes: +1 per SYNC sent, -1 per TPDO1 used; a TPDO1 when it owes none
        # is a duplicate. At most max_missed + 1 (a lagging drive's backlog: more stops it
        # anyway), and one forgiven per SYNC after one it answered (answers that were lost,
        # not late), so that lost frames do not open the door for good.
        self._owed = [0] * n
        self._owed_max = max_missed + 1
        self._rx_n = [0] * n  # TPDO1s received since the last one used
        self.accel = [0.0] * n  # rad/s^2 (0: no check), set at start-up
        self._margin = [0.0] * n  # rad: PLAUSIBLE_COUNTS
        self._vlim = [math.inf] * n  # rad/s: twice the drive's maximum speed 0x2020:01 (EDS)

    def set_scaling(self, i: int, sc: Scaling, vmax: float) -> None:
        """Node ``i``'s units (0x608F..0x6091) and speed bound; its measurements start afresh."""
        self.pos_f[i] = sc.rad_per_count
        self._vel_f[i] = sc.rad_s_per_unit
        self._margin[i] = PLAUSIBLE_COUNTS * sc.rad_per_count
        self._vlim[i] = vmax
        self.restart(i)

    def restart(self, i: int) -> None:
        """Node ``i``'s next TPDO1 is checked afresh (no last one used, no candidate)."""
        self._acc_k[i] = -1
        self._cand_k[i] = -1

    def next_sync(self) -> None:
        """Before SYNC ``k``: nothing fresh yet, one more answer owed per node."""
        fresh = self.fresh
        owed = self._owed
        owed_max = self._owed_max
        run = self.miss_run
        for i in range(len(fresh)):
            fresh[i] = False
            if run[i] == 0 and owed[i] >= 2:
                owed[i] -= 1  # answered last time, still owing more: one lost, forgiven
            if owed[i] < owed_max:
                owed[i] += 1

    def check(self, limit: int, watching: bool) -> None:
        """After SYNC ``k``'s answers: the candidate tracks, the TPDO1s missing in a row (the
        cause after ``limit``, when ``watching``)."""
        fresh = self.fresh
        run = self.miss_run
        cand_n = self._cand_n
        k = self._sync.k
        for i, ok in enumerate(fresh):
            if not ok and cand_n[i] >= 2 and self._cand_k[i] == k:
                self._retrack(i)  # it makes this SYNC's measurement fresh
                ok = True
            if ok:
                run[i] = 0
                continue
            self.missed += 1
            run[i] += 1
            if watching and run[i] >= limit and self._latch.cause is None:
                node = self.nodes[i]
                self._latch.cause = Cause(CauseKind.TPDO_MISSING,
                                          f"node {node}: {run[i]} TPDO1 missing in a row",
                                          node=node, count=run[i])

    def on_tpdo1(self, i: int, pos: int, vel: int, cnt: int) -> None:
        """A TPDO1: used (``q``, ``qd``, ``fresh``) if it answers the SYNC just sent (its
        counter ``cnt``), the node owes one (one per SYNC) and it is plausible after the last
        one used (docs/fieldbus.md), else counted and dropped (stale: an earlier SYNC's). The
        dropped ones of intervals where nothing was used are a candidate track: two intervals
        in a row of one frame each that agree with each other are the drive's own sensor that
        moved (a sensor fault, the FTC's business), and :meth:`check` uses the second."""
        sync = self._sync
        if cnt != sync.cnt and (cnt == 0 or cnt > sync.cnt_top):
            self.unsent_counter[i] += 1  # answers no SYNC of ours: no sign of life either
            return
        k = sync.k
        self.rx_k[i] = k
        self._boots.alive(i)  # it answers SYNCs after a boot-up: it did not restart
        if cnt != sync.cnt:
            self.stale[i] += 1
            if self._owed[i] > 1:  # that SYNC's answer came, late; this one's is still owed
                self._owed[i] -= 1
            return
        rx_n = self._rx_n
        r = rx_n[i] = rx_n[i] + 1
        owed = self._owed
        if owed[i] <= 0:  # the drive answers each SYNC once: this one answers none
            self.duplicate[i] += 1
            return
        q = pos * self.pos_f[i]
        qd = vel * self._vel_f[i]
        ka = self._acc_k[i]
        # Periods since the last one used: the SYNC intervals, or more when its answers come
        # in a burst (a lagging drive: each answer in order is one period on), at most
        # RX_SLACK more (a flood of frames must not widen the bound without end).
        n = k - ka
        if r > n:
            n = r if r < n + RX_SLACK else n + RX_SLACK
        if n < 1:
            n = 1
        t = n * self._dt
        if ka >= 0:
            q0 = self._acc_q[i]
            if self.accel[i] and not self._plausible(i, q, qd, q0, self._acc_v[i], n):
                self._reject(i, k, q, qd, pos)
                return
            w = (q - q0) / t
        else:
            w = 0.0
        self._set_acc_v(i, qd, w)
        self.qd[i] = qd
        self._accept(i, k, q, pos)

    def _set_acc_v(self, i: int, qd: float, vq: float) -> None:
        """The speed the next TPDO1's bound assumes: the larger of the velocity reported and
        the one of the last two positions (a velocity sensor fault must not narrow it), capped
        at the speed bound."""
        v = qd if qd >= 0.0 else -qd
        w = vq if vq >= 0.0 else -vq
        if w > v:
            v = w
        vlim = self._vlim[i]
        self._acc_v[i] = v if v < vlim else vlim

    def _reject(self, i: int, k: int, q: float, qd: float, pos: int) -> None:
        """A TPDO1 not used (implausible): counted, and the candidate track it may start or
        continue (see on_tpdo1)."""
        self.implausible[i] += 1
        kc = self._cand_k[i]
        if kc == k:  # two in one interval: at least one is not the drive's
            self._cand_n[i] = 0
        elif kc == k - 1 and self._cand_n[i] and self._plausible(
                i, q, qd, self._cand_q[i], abs(self._cand_qd[i]), 1):
            self._cand_n[i] += 1
            self._cand_vq[i] = (q - self._cand_q[i]) / self._dt
        else:
            self._cand_n[i] = 1
        self._cand_k[i] = k
        self._cand_q[i] = q
        self._cand_qd[i] = qd
        self._cand_pos[i] = pos

    def _retrack(self, i: int) -> None:
        """The candidate track is the drive's (see on_tpdo1): its last frame is this SYNC's."""
        k = self._sync.k
        q = self._cand_q[i]
        qd = self.qd[i] = self._cand_qd[i]
        self._set_acc_v(i, qd, self._cand_vq[i])  # along the new track, not across the jump
        self._cand_n[i] = 0
        self._accept(i, k, q, self._cand_pos[i])

    def _accept(self, i: int, k: int, q: float, pos: int) -> None:
        """Node ``i``'s position of SYNC ``k`` is used: the next TPDO1 is checked from it."""
        self._cand_k[i] = -1
        self._owed[i] -= 1
        self._rx_n[i] = 0
        self._acc_k[i] = k
        self._acc_q[i] = q
        self.pos_raw[i] = pos
        self.q[i] = q
        self.fresh[i] = True

    def _plausible(self, i: int, q: float, qd: float, q0: float, v0: float, n: int) -> bool:
        """|q - q0| <= v0 t + a_max t^2 / 2 + PLAUSIBLE_COUNTS counts over t = n periods (v0
        capped at the speed bound), and |qd| within the speed bound."""
        vlim = self._vlim[i]
        if not -vlim <= qd <= vlim:
            return False
        t = n * self._dt
        v = v0 if v0 < vlim else vlim
        dq = q - q0
        return -(bound := v * t + 0.5 * self.accel[i] * t * t + self._margin[i]) <= dq <= bound
