"""The robot's software as a pure state machine: observation + inbox in, command out.

``AgentGroup`` holds any set of robots. The simulator runs every robot in one group (so
a tick is a handful of vector operations), an agent process runs a group of one; each
robot only ever uses its own readings and the packets that reached it, and every
reduction runs per robot in table order, so a robot's numbers do not depend on which
group it is in (the emulator is bit-for-bit the simulator).

One tick of robot i (paper §3-§4):

1. track every robot it senses (relative Kalman filter per target, ``fdi.core.tracking``);
2. take the packets that reached it (sent at tick k-1, §3.1) and count their sequence
   numbers for the PLR estimate of each link (§3.3);
3. residuals per neighbour j (eq. 8) in both modes, always: packet mode reconstructs
   u'_j from j's packet with the very function j runs (``robot_command``) and measures
   u^m_j from j's consecutive reported velocities (§3.1); sensor mode does the same from
   i's own tracks of j and of the robots around j (§3.2). Both feed sliding windows;
4. per link, the mode: packet when the link's PLR estimate is at most m, sensor when not
   (or as forced by ``detect``); an evaluation above that mode's threshold flags j for
   good (eqs. 11-12);
5. its own command: flocking over the unflagged neighbours plus isolation from the
   flagged ones (``robot_command``), and the packet it broadcasts with exactly the
   numbers that command came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fdi.agent.packet import Inbox, Packets
from fdi.core.control import ControlParams, Table, robot_command
from fdi.core.flocking import FlockParams
from fdi.core.isolation import IsolationParams
from fdi.core.keyed import align, key_observer, key_other, pair_keys
from fdi.core.plr import PLREstimator, PLRParams, SeqCounter
from fdi.core.residuals import EVALUATIONS, ConsecutiveResidual, WindowBank, WindowParams
from fdi.core.sensing import NoiseParams, Observation
from fdi.core.tracking import RelativeTracker, TrackerParams, reading_variance

DETECT_MODES = ("adaptive", "packet", "sensor")
MODE_PACKET, MODE_SENSOR = 0, 1


@dataclass(frozen=True)
class FDIParams:
    """Detection settings (paper §3).

    ``detect``: ``adaptive`` (per link by PLR, §3.3), or ``packet`` / ``sensor`` forced.
    ``evaluation``: ``mean`` (norm of the windowed mean residual vector, the default:
    measurement noise telescopes away) or ``energy`` (eq. 9 read literally).
    ``packet_window``: 50 ticks (0.5 s); ``sensor_window``: 100 ticks (1 s) because the
    sensor-mode reconstruction is far noisier (see ``fdi calibrate``).
    ``threshold_packet``/``threshold_sensor`` (m/s^2): J_th per mode (eq. 10), normally
    from the calibrated file ``fdi/data/thresholds.json``; ``inf`` never alarms.
    ``min_track_age``: ticks a sensor track must have lived before its residuals count
    (a fresh track's velocity is the prior, not a measurement).
    """

    enabled: bool = True
    detect: str = "adaptive"
    evaluation: str = "mean"
    packet_window: WindowParams = field(default_factory=lambda: WindowParams(50))
    sensor_window: WindowParams = field(default_factory=lambda: WindowParams(100))
    threshold_packet: float = float("inf")
    threshold_sensor: float = float("inf")
    min_track_age: int = 50
    plr: PLRParams = field(default_factory=PLRParams)

    def __post_init__(self) -> None:
        if self.detect not in DETECT_MODES:
            raise ValueError(f"detect must be one of {DETECT_MODES}, got {self.detect!r}")
        if self.evaluation not in EVALUATIONS:
            raise ValueError(f"evaluation must be one of {EVALUATIONS}, got {self.evaluation!r}")
        if not (self.threshold_packet > 0 and self.threshold_sensor > 0):
            raise ValueError("thresholds must be > 0")


@dataclass(frozen=True)
class AgentParams:
    """What a robot's software is configured with: the flocking law, its sensors'
    datasheet noise (to weight readings), its tracker, isolation, FDI and the sample
    time."""

    flock: FlockParams = field(default_factory=FlockParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    isolation: IsolationParams = field(default_factory=IsolationParams)
    fdi: FDIParams = field(default_factory=FDIParams)
    dt: float = 0.01

    @property
    def control(self) -> ControlParams:
        return ControlParams(flock=self.flock, isolation=self.isolation, dt=self.dt,
                             isolate=self.fdi.enabled)


@dataclass(frozen=True)
class LinkDiag:
    """Per monitored link (robot id ``owner`` watching neighbour ``nbr``), sorted by
    (owner, nbr): the mode in force, the PLR estimate (nan if none), both evaluations
    (``-1`` where the window is not yet valid) and whether ``nbr`` is flagged."""

    owner: np.ndarray
    nbr: np.ndarray
    mode: np.ndarray
    plr: np.ndarray
    j_packet: np.ndarray
    j_sensor: np.ndarray
    flagged: np.ndarray

    @staticmethod
    def empty() -> LinkDiag:
        z = np.zeros(0, dtype=np.intp)
        f = np.zeros(0)
        return LinkDiag(z, z.copy(), z.copy(), f, f.copy(), f.copy(), np.zeros(0, dtype=bool))


@dataclass(frozen=True)
class AgentOutput:
    """One tick's output of a group: commands (q, 2) in the group's robot order, the
    packets (one per robot, §3.1) carrying the state each command came from, the new
    alarms ``(by, on)`` of this tick and the per-link diagnostics."""

    tick: int
    robots: np.ndarray
    u: np.ndarray
    packets: Packets
    alarms: np.ndarray
    links: LinkDiag
    rejected: dict[str, int]


def block_pairs(starts: np.ndarray, sizes: np.ndarray, owners_block: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """For each owner (in ``owners_block`` order, a block index each), every member
    index of its block: ``(owner_rep, member)`` with owners in order, members ascending."""
    counts = sizes[owners_block]
    total = int(counts.sum())
    owner_rep = np.repeat(np.arange(owners_block.size), counts)
    first = np.cumsum(counts) - counts
    member = np.arange(total) - np.repeat(first, counts) + np.repeat(starts[owners_block], counts)
    return owner_rep, member


class AgentGroup:
    """Robots ``ids`` (sorted, unique). Never sees ground truth: only ``Observation`` and
    the ``Inbox`` of packets the radio delivered."""

    def __init__(self, ids: list[int] | np.ndarray, params: AgentParams | None = None) -> None:
        ids = np.asarray(ids, dtype=np.intp)
        if ids.ndim != 1 or np.any(np.diff(ids) <= 0):
            raise ValueError("agent ids must be a sorted list of unique ints")
        self.ids = ids
        self.params = params or AgentParams()
        prm = self.params
        self.control = prm.control
        self.tracker = RelativeTracker(prm.tracker)
        self.u_prev = np.zeros((ids.size, 2))
        self.seq = np.zeros(ids.size, dtype=np.int64)
        # FDI state, keyed by (robot id, neighbour id)
        self.flagged_keys = np.zeros(0, dtype=np.int64)
        self.packet_gen = ConsecutiveResidual(prm.dt)
        self.sensor_gen = ConsecutiveResidual(prm.dt)
        self.packet_bank = WindowBank(prm.fdi.packet_window)
        self.sensor_bank = WindowBank(prm.fdi.sensor_window)
        # One PLR estimator per robot: its refit queue is the robot's own, so a robot's
        # estimates do not depend on the group it runs in.
        self.plr = [PLREstimator(prm.fdi.plr) for _ in ids]
        self.seqs = [SeqCounter() for _ in ids]
        self.leader_hist: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.rejected: dict[str, int] = {}

    def local_index(self, robot_ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.ids, robot_ids)

    def _reject(self, reason: str, count: int) -> None:
        if count:
            self.rejected[reason] = self.rejected.get(reason, 0) + int(count)

    # ------------------------------------------------------------------ inbox
    def _usable(self, inbox: Inbox, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """Deliveries (dst local index, packet index) this group can use: to one of its
        robots, from another robot, finite, one per (dst, src), stamped before ``tick``."""
        if inbox.dst.size == 0:
            z = np.zeros(0, dtype=np.intp)
            return z, z.copy()
        pk = inbox.packets
        dst = np.asarray(inbox.dst, dtype=np.intp)
        e = np.asarray(inbox.pkt, dtype=np.intp)
        loc = np.minimum(self.local_index(dst), self.ids.size - 1)
        mine = self.ids[loc] == dst
        self._reject("not_for_me", int((~mine).sum()))
        src = pk.src[e]
        own = src == dst
        self._reject("own_packet", int((mine & own).sum()))
        finite = np.isfinite(pk.p[e]).all(axis=1) & np.isfinite(pk.v[e]).all(axis=1)
        if pk.table.owner.size:
            bad_rows = ~(np.isfinite(pk.table.p).all(axis=1) & np.isfinite(pk.table.v).all(axis=1))
            bad_pkt = np.bincount(pk.table.owner[bad_rows], minlength=pk.size) > 0
            finite &= ~bad_pkt[e]
        self._reject("nonfinite", int((mine & ~own & ~finite).sum()))
        late = pk.tick[e] >= tick
        self._reject("future_tick", int((mine & ~own & finite & late).sum()))
        ok = mine & ~own & finite & ~late
        loc, e = loc[ok], e[ok]
        keys = pair_keys(self.ids[loc], pk.src[e])
        order = np.lexsort((-pk.tick[e], keys))  # per link, newest packet first
        keys, loc, e = keys[order], loc[order], e[order]
        first = np.ones(keys.size, dtype=bool)
        first[1:] = keys[1:] != keys[:-1]
        self._reject("duplicate", int((~first).sum()))
        return loc[first], e[first]

    # ------------------------------------------------------------------ tick
    def act(self, obs: Observation, inbox: Inbox | None = None) -> AgentOutput:
        prm = self.params
        fdi = prm.fdi
        if obs.robots.shape != self.ids.shape or np.any(obs.robots != self.ids):
            obs = obs.for_robots(self.ids)
        k = int(obs.tick)
        owner = self.local_index(obs.observer)
        z = obs.relative_positions()
        var = reading_variance(obs.range_m, prm.noise.range_sigma, prm.noise.bearing_sigma)
        self.tracker.update(owner, obs.target, z, var, self.u_prev[owner], prm.dt)
        self.leader_hist[k] = (np.asarray(obs.leader_p, float), np.asarray(obs.leader_v, float))
        for old in [t for t in self.leader_hist if t < k - 4]:
            del self.leader_hist[old]

        tr = self.tracker
        t_owner = tr.observer
        t_ids = self.ids[t_owner]
        P = obs.own_p[t_owner] + tr.dp
        V = obs.own_v[t_owner] + tr.dv
        dist2 = np.einsum("ik,ik->i", tr.dp, tr.dp)
        t_keys = pair_keys(t_ids, tr.target)
        flagged = self._is_flagged(t_keys)

        alarms = np.zeros((0, 2), dtype=np.int64)
        links = LinkDiag.empty()
        if fdi.enabled:
            alarms, links = self._detect(k, obs, inbox or Inbox.empty(), t_owner, P, V, dist2,
                                         flagged)
            flagged = self._is_flagged(t_keys)

        # Own command: eq. (7) over unflagged neighbours within r, isolation (§4) from
        # flagged ones within r_s (they stay in the table because isolation needs them).
        rows = self._table_rows(dist2, flagged)
        table = Table(t_owner[rows], tr.target[rows], P[rows], V[rows], flagged[rows])
        lp, lv = self.leader_hist[k]
        u = robot_command(obs.own_p, obs.own_v, table, lp, lv, self.control)
        self.u_prev = u
        packets = Packets(self.ids.astype(np.int64), self.seq.copy(),
                          np.full(self.ids.size, k, dtype=np.int64), obs.own_p, obs.own_v, table)
        self.seq += 1
        return AgentOutput(k, self.ids, u, packets, alarms, links, dict(self.rejected))

    def _table_rows(self, dist2: np.ndarray, flagged: np.ndarray) -> np.ndarray:
        r = self.control.flock.r
        r_s = self.control.isolation.r_s
        return np.flatnonzero((~flagged & (dist2 < r * r)) | (flagged & (dist2 < r_s * r_s)))

    def _is_flagged(self, keys: np.ndarray) -> np.ndarray:
        if self.flagged_keys.size == 0:
            return np.zeros(keys.size, dtype=bool)
        return align(self.flagged_keys, keys)[1]

    # ------------------------------------------------------------------ FDI
    def _detect(self, k: int, obs: Observation, inbox: Inbox, t_owner: np.ndarray,
                P: np.ndarray, V: np.ndarray, dist2: np.ndarray, flagged: np.ndarray
                ) -> tuple[np.ndarray, LinkDiag]:
        prm = self.params
        fdi = prm.fdi
        ctrl = self.control

        # --- packets of tick k-1 (§3.1): PLR counts, packet-mode residuals
        loc, e = self._usable(inbox, k)
        pk = inbox.packets
        src = pk.src[e]
        for q in range(self.ids.size):
            mine = loc == q
            self.seqs[q].on_packets(src[mine], pk.seq[e][mine])
        if k > 0 and k % fdi.plr.window_ticks == 0:
            for q in range(self.ids.size):
                keys, sent, recv = self.seqs[q].close_window()
                self.plr[q].observe(keys, sent, recv)
        else:
            for est in self.plr:
                est.refit_pending(fdi.plr.refit_budget)

        prev = k - 1
        fresh = pk.tick[e] == prev
        self._reject("stale_tick", int((~fresh).sum()))
        loc, e = loc[fresh], e[fresh]
        p_keys = pair_keys(self.ids[loc], pk.src[e])
        if e.size and prev in self.leader_hist:
            uniq, inv = np.unique(e, return_inverse=True)
            sub = pk.take(uniq)
            lp, lv = self.leader_hist[prev]
            u_model = robot_command(sub.p, sub.v, sub.table, lp, lv, ctrl)[inv]
            v_rep = pk.v[e]
        else:
            p_keys = np.zeros(0, dtype=np.int64)
            u_model = np.zeros((0, 2))
            v_rep = np.zeros((0, 2))
        present, r = self.packet_gen.update(p_keys, prev, v_rep, u_model)
        self.packet_bank.align(self.packet_gen.keys)
        self.packet_bank.push(prev - 1, present, r)

        # --- sensor mode (§3.2): j and the robots around j as i tracks them
        s_keys, s_u = self._sensor_model(k, obs, t_owner, P, V, dist2, flagged)
        s_rows = align(pair_keys(self.ids[t_owner], self.tracker.target), s_keys)[0]
        present, r = self.sensor_gen.update(s_keys, k, V[s_rows], s_u)
        self.sensor_bank.align(self.sensor_gen.keys)
        self.sensor_bank.push(k - 1, present, r)

        # --- evaluation, mode, alarms (eqs. 9-12)
        keys = np.union1d(self.packet_gen.keys, self.sensor_gen.keys)
        j_packet = self._evaluate_on(self.packet_bank, keys)
        j_sensor = self._evaluate_on(self.sensor_bank, keys)
        owner_loc = self.local_index(key_observer(keys))
        nbr = key_other(keys)
        plr = np.full(keys.size, np.nan)
        imperfect = np.zeros(keys.size, dtype=bool)
        for q in range(self.ids.size):
            mine = owner_loc == q
            if mine.any():
                plr[mine] = self.plr[q].estimate(nbr[mine])
                imperfect[mine] = self.plr[q].imperfect(nbr[mine])
        if fdi.detect == "packet":
            mode = np.full(keys.size, MODE_PACKET)
        elif fdi.detect == "sensor":
            mode = np.full(keys.size, MODE_SENSOR)
        else:
            mode = np.where(imperfect, MODE_SENSOR, MODE_PACKET)
        j_eval = np.where(mode == MODE_PACKET, j_packet, j_sensor)
        th = np.where(mode == MODE_PACKET, fdi.threshold_packet, fdi.threshold_sensor)
        alarm = (j_eval >= 0) & (j_eval > th)
        already = self._is_flagged(keys)
        new = alarm & ~already
        if new.any():
            self.flagged_keys = np.union1d(self.flagged_keys, keys[new])
        alarms = np.stack([self.ids[owner_loc[new]], nbr[new]], axis=1).astype(np.int64)
        diag = LinkDiag(self.ids[owner_loc], nbr, mode.astype(np.intp), plr, j_packet,
                        j_sensor, already | new)
        return alarms, diag

    def _evaluate_on(self, bank: WindowBank, keys: np.ndarray) -> np.ndarray:
        """The bank's evaluation on ``keys`` (a superset of its links); -1 where none."""
        out = np.full(keys.size, -1.0)
        if bank.keys.size == 0:
            return out
        j, valid = bank.evaluate(self.params.fdi.evaluation)
        idx, known = align(bank.keys, keys)
        ok = known & valid[idx]
        out[ok] = j[idx[ok]]
        return out

    def _sensor_model(self, k: int, obs: Observation, t_owner: np.ndarray, P: np.ndarray,
                      V: np.ndarray, dist2: np.ndarray, flagged: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """u'_j (eqs. 15-17) for every tracked j within r that i has tracked long enough:
        ``robot_command`` on i's estimate of j's state and of j's neighbours (i's other
        tracks within r of j, and i itself), with i's own flags."""
        prm = self.params
        tr = self.tracker
        q = self.ids.size
        # Augmented per-observer blocks: i's tracks plus i itself, sorted by (observer, id).
        a_obs = np.concatenate([t_owner, np.arange(q)])
        a_id = np.concatenate([tr.target, self.ids])
        a_P = np.concatenate([P, obs.own_p])
        a_V = np.concatenate([V, obs.own_v])
        a_flag = np.concatenate([flagged, np.zeros(q, dtype=bool)])
        is_self = np.concatenate([np.zeros(t_owner.size, dtype=bool), np.ones(q, dtype=bool)])
        age = np.concatenate([tr.age, np.zeros(q, dtype=np.int64)])
        near = np.concatenate([dist2 < prm.flock.r**2, np.zeros(q, dtype=bool)])
        order = np.lexsort((a_id, a_obs))
        a_obs, a_id, a_P, a_V = a_obs[order], a_id[order], a_P[order], a_V[order]
        a_flag, is_self, age, near = a_flag[order], is_self[order], age[order], near[order]
        owners = np.flatnonzero(near & ~is_self & (age >= prm.fdi.min_track_age))
        if owners.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        sizes = np.bincount(a_obs, minlength=q)
        starts = np.cumsum(sizes) - sizes
        o_rep, member = block_pairs(starts, sizes, a_obs[owners])
        keep = member != owners[o_rep]
        o_rep, member = o_rep[keep], member[keep]
        d = a_P[member] - a_P[owners[o_rep]]
        d2 = np.einsum("ik,ik->i", d, d)
        r, r_s = prm.flock.r, prm.isolation.r_s
        f = a_flag[member]
        keep = (~f & (d2 < r * r)) | (f & (d2 < r_s * r_s))
        o_rep, member = o_rep[keep], member[keep]
        table = Table(o_rep, a_id[member], a_P[member], a_V[member], a_flag[member])
        lp, lv = self.leader_hist[k]
        u_model = robot_command(a_P[owners], a_V[owners], table, lp, lv, self.control)
        keys = pair_keys(self.ids[a_obs[owners]], a_id[owners])
        return keys, u_model
