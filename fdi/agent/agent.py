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
   A held step (the sender's actuator applied an older command, §3.7) is judged against
   the command of the tick its packet says was applied;
4. per link, the mode: packet when the link's PLR estimate is at most m, sensor when not
   (or as forced by ``detect``); an evaluation above that mode's threshold flags j for
   good (eqs. 11-12);
5. its own command: flocking over the unflagged neighbours plus isolation from the
   flagged ones (``robot_command``), and the packet it broadcasts with exactly the
   numbers that command came from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi.agent.linkplr import GroupPLR
from fdi.agent.params import AgentParams
from fdi.agent.standdown import StandDown
from fdi.core.control import Table, robot_command
from fdi.core.flocking import finite_rows, sq_norm
from fdi.core.kernels import SMALL_ROWS, compiled
from fdi.core.keyed import (
    align,
    block_pairs,
    contains,
    increasing,
    key_observer,
    key_other,
    pair_keys,
    union_keys,
)
from fdi.core.links import MODE_PACKET, MODE_SENSOR, LinkDiag
from fdi.core.packets import ROBOT_ID_LIMIT, Inbox, Packets
from fdi.core.plr import imperfect_given
from fdi.core.residuals import ENERGY_TAU, ConsecutiveResidual, WindowBank
from fdi.core.sensing import Observation
from fdi.core.tracking import RelativeTracker, reading_variance

_NO_LINKS = LinkDiag.empty()  # what a tick without FDI reports
_NO_INBOX = Inbox.empty()  # what a tick with no packets takes
_USABLE_REJECTS = ("not_for_me", "own_packet", "nonfinite", "future_tick")
_OLDEST = np.iinfo(np.int64).max  # the age of a robot's own row in its sensor model

HOLD_DEPTH = 4
"""Ticks of commands a robot keeps of its own and of each sender (docs/design.md §3.7): a
held command older than this is a hole in packet mode."""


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



class AgentGroup:
    """Robots ``ids`` (sorted, unique). Never sees ground truth: only ``Observation`` and
    the ``Inbox`` of packets the radio delivered."""

    def __init__(self, ids: list[int] | np.ndarray, params: AgentParams | None = None) -> None:
        ids = np.asarray(ids, dtype=np.intp)
        if ids.ndim != 1 or np.any(np.diff(ids) <= 0):
            raise ValueError("agent ids must be a sorted list of unique ints")
        self.ids = ids
        self._consecutive = bool(ids.size > 0 and np.all(np.diff(ids) == 1))
        self.params = params or AgentParams()
        params = self.params
        if params.fdi.enabled and not params.fdi.resolved():
            raise ValueError("the FDI thresholds are not set: build AgentParams with "
                             "RunConfig.agent_params(), which takes them from the "
                             "calibration file")
        self.control = params.control
        self.tracker = RelativeTracker(params.tracker, with_nis=params.fdi.enabled)
        self.u_hist = np.zeros((HOLD_DEPTH, ids.size, 2))  # own commands, tick t in t % D
        self.u_hist_tick = np.full(HOLD_DEPTH, -1, dtype=np.int64)
        self.u_applied = np.zeros((ids.size, 2))  # own command applied in the last step
        self.applied_tick = np.full(ids.size, -1, dtype=np.int64)  # and its tick
        self.seq = np.zeros(ids.size, dtype=np.int64)
        self.flagged_keys = np.zeros(0, dtype=np.int64)  # (robot, neighbour) it flagged
        self.judged_keys = np.zeros(0, dtype=np.int64)  # links that ever had an evaluation
        self.standdown = StandDown(ids, params.fdi)
        self.packet_gen = ConsecutiveResidual(params.dt, depth=HOLD_DEPTH)
        self.sensor_gen = ConsecutiveResidual(params.dt)
        self.packet_bank = WindowBank(params.fdi.window("packet"))
        self.sensor_bank = WindowBank(params.fdi.window("sensor"))
        self.plr = GroupPLR(ids, params.fdi.plr)
        self.leader_hist: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.rejected: dict[str, int] = {}
        # Off by default. On: each tick's ``(owner, nbr, evaluation / threshold)`` per
        # link in ``scores``, for calibrating thresholds to a false-alarm rate.
        self.keep_scores = False
        self.scores: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._prepared: _Prepared | None = None  # a tick's packet side, done ahead
        self._plan_of: Any = None  # the params.fdi that _plan was formed for
        self._plan: tuple[tuple[str, ...], np.ndarray, bool] = ((), np.zeros((0, 2)), False)

    def local_index(self, robot_ids: np.ndarray) -> np.ndarray:
        return self.ids.searchsorted(robot_ids)

    def _reject(self, reason: str, count: int) -> None:
        if count:
            self.rejected[reason] = self.rejected.get(reason, 0) + int(count)

    # ------------------------------------------------------------------ inbox
    def _usable(self, inbox: Inbox, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """Deliveries this group can use, as ``(receiver local index, packet index)``: to
        one of its robots, from another robot, finite, one per link, stamped before
        ``tick``."""
        if inbox.dst.size == 0:
            z = np.zeros(0, dtype=np.intp)
            return z, z.copy()
        packets = inbox.packets
        dst = np.asarray(inbox.dst, dtype=np.intp)
        pkt = np.asarray(inbox.pkt, dtype=np.intp)
        if compiled is not None and dst.size <= SMALL_ROWS:
            receiver, pkt, in_order = self._usable_compiled(dst, pkt, packets, tick)
            if in_order:  # one packet per link, in link order (an rx batch)
                return receiver, pkt
            return self._newest_per_link(receiver, pkt, packets)
        receiver = np.minimum(self.local_index(dst), self.ids.size - 1)
        mine = self.ids[receiver] == dst
        self._reject("not_for_me", int(np.count_nonzero(~mine)))
        src = packets.src[pkt]
        own = src == dst
        self._reject("own_packet", int(np.count_nonzero(mine & own)))
        finite = finite_rows(packets.p[pkt]) & finite_rows(packets.v[pkt])
        table = packets.table
        if table.owner.size:
            bad_rows = ~(finite_rows(table.p) & finite_rows(table.v))
            bad_pkt = np.bincount(table.owner[bad_rows], minlength=packets.size) > 0
            finite &= ~bad_pkt[pkt]
        self._reject("nonfinite", int(np.count_nonzero(mine & ~own & ~finite)))
        late = packets.tick[pkt] >= tick
        self._reject("future_tick", int(np.count_nonzero(mine & ~own & finite & late)))
        ok = mine & ~own & finite & ~late
        receiver, pkt = receiver[ok], pkt[ok]
        if increasing(pair_keys(self.ids[receiver], packets.src[pkt])):
            return receiver, pkt  # one packet per link, in link order (an rx batch)
        return self._newest_per_link(receiver, pkt, packets)

    def _usable_compiled(self, dst: np.ndarray, pkt: np.ndarray, packets: Packets, tick: int
                         ) -> tuple[np.ndarray, np.ndarray, bool]:
        """:meth:`_usable`'s checks in the compiled kernel (``fdi.core._kernels.usable``):
        the kept ``(receiver, pkt)`` in delivery order, the same rejects counted, and
        whether their link keys are strictly increasing."""
        receiver, kept = np.empty(dst.size, dtype=np.intp), np.empty(dst.size, dtype=np.intp)
        counts = np.zeros(4, dtype=np.int64)
        table = packets.table
        n, in_order = compiled.usable(self.ids, dst, pkt, packets.src, packets.p, packets.v,
                                      packets.tick, table.owner, table.p, table.v, tick,
                                      receiver, kept, counts)
        for reason, count in zip(_USABLE_REJECTS, counts.tolist(), strict=True):
            self._reject(reason, count)
        return receiver[:n], kept[:n], in_order

    def _newest_per_link(self, receiver: np.ndarray, pkt: np.ndarray, packets: Packets
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Of usable deliveries, the newest packet of each link, in link order; the
        others are counted as duplicates."""
        keys = pair_keys(self.ids[receiver], packets.src[pkt])
        order = np.lexsort((-packets.tick[pkt], keys))  # per link, newest packet first
        keys, receiver, pkt = keys[order], receiver[order], pkt[order]
        first = np.ones(keys.size, dtype=bool)
        first[1:] = keys[1:] != keys[:-1]
        self._reject("duplicate", int(np.count_nonzero(~first)))
        return receiver[first], pkt[first]

    # ------------------------------------------------------------------ tick
    def prepare(self, k: int, inbox: Inbox) -> None:
        """The packet side of tick ``k`` ahead of its observation: the deliveries of
        ``inbox`` it can use, their PLR counts, the windows that close at ``k`` with
        their EM refits, and the packet-mode residuals of the step k-2 -> k-1. None of
        it depends on tick k's readings, so ``prepare(k, inbox)`` then
        ``act(obs_k)`` gives what ``act(obs_k, inbox)`` gives, bit for bit; the flags
        the packets report are heard in ``act``, at the observation's time. A real-time
        agent prepares when its packets arrive, before its readings do
        (docs/design.md §3.3). An ``act`` on a later tick first hears what was prepared,
        then takes its own inbox."""
        if self._prepared is not None:
            raise ValueError(f"tick {self._prepared.tick} is prepared and not acted on yet")
        if not self.params.fdi.enabled:
            return
        receiver, pkt = self._usable(inbox, k)
        self._count_and_compare(k, receiver, pkt, inbox.packets)
        self._prepared = _Prepared(k, receiver, pkt, inbox.packets)

    def act(self, obs: Observation, inbox: Inbox | None = None) -> AgentOutput:
        params = self.params
        fdi = params.fdi
        if obs.robots.shape != self.ids.shape or np.count_nonzero(obs.robots != self.ids):
            obs = obs.for_robots(self.ids)
        k = int(obs.tick)
        # Observers are members (for_robots above): with consecutive ids (the simulator's
        # whole flock, an agent process's one robot) the local index is an offset.
        owner = (obs.observer - self.ids[0] if self._consecutive
                 else self.local_index(obs.observer))
        z = obs.relative_positions()
        var = reading_variance(obs.range_m, params.noise.range_sigma,
                               params.noise.bearing_sigma)
        applied = self._own_applied(k, obs.applied_ticks())
        self.tracker.update(owner, obs.target, z, var, self.u_applied.take(owner, axis=0),
                            params.dt)
        self.leader_hist[k] = (np.asarray(obs.leader_p, float), np.asarray(obs.leader_v, float))
        for old in [t for t in self.leader_hist if t < k - 4]:
            del self.leader_hist[old]

        tracker = self.tracker
        dist2 = sq_norm(tracker.dp)
        if fdi.enabled:
            table, hops, alarms, links = self._detect_and_table(
                k, obs, z, inbox or _NO_INBOX, dist2)
        else:
            # Nobody is ever flagged without FDI: the table is the tracks within r, and
            # only their states are formed.
            rows = self._table_rows(dist2, np.zeros(dist2.size, dtype=bool))
            o = tracker.observer.take(rows)
            table = Table(o, tracker.target.take(rows),
                          obs.own_p.take(o, axis=0) + tracker.dp.take(rows, axis=0),
                          obs.own_v.take(o, axis=0) + tracker.dv.take(rows, axis=0),
                          np.zeros(rows.size, dtype=bool))
            alarms, links = np.zeros((0, 2), dtype=np.int64), _NO_LINKS
            hops = None
        leader_p, leader_v = self.leader_hist[k]
        u = robot_command(obs.own_p, obs.own_v, table, leader_p, leader_v, self.control)
        self.u_hist[k % HOLD_DEPTH] = u
        self.u_hist_tick[k % HOLD_DEPTH] = k
        if fdi.enabled:
            before = self.leader_hist.get(k - 1)
            a_leader = (leader_v - before[1]) / params.dt if before is not None else 0.0
            self.standdown.note_commands(k, float(obs.t), u, a_leader)
            self.standdown.note_ringing(float(obs.t), tracker.observer, tracker.acc,
                                        dist2 < params.flock.r**2, tracker.nis, a_leader)
        packets = Packets(self.ids.astype(np.int64), self.seq.copy(),
                          np.full(self.ids.size, k, dtype=np.int64), obs.own_p, obs.own_v, table,
                          applied, hops)
        self.seq += 1
        return AgentOutput(k, self.ids, u, packets, alarms, links, dict(self.rejected))

    def _own_applied(self, k: int, applied: np.ndarray) -> np.ndarray:
        """Each robot's own command its actuator applied in the step k-1 -> k, from the
        applied ticks the world reported (docs/design.md §3.7), into ``self.u_applied``;
        returns the ticks. A tick in the future is taken as k - 1 (``applied_future``); a
        held command no longer kept is taken to be the one applied before
        (``applied_unknown``); -1 is no command yet, zero."""
        if self.ids.size == 1:
            return self._own_applied_one(k, int(applied[0]))
        future = applied >= k
        self._reject("applied_future", int(np.count_nonzero(future)))
        a = np.where(future, k - 1, applied).astype(np.int64)
        slot = a % HOLD_DEPTH
        found = (a >= 0) & (self.u_hist_tick[slot] == a)
        same = a == self.applied_tick
        self._reject("applied_unknown", int(np.count_nonzero((a >= 0) & ~found & ~same)))
        kept = np.where((a >= 0)[:, None], self.u_applied, 0.0)
        self.u_applied = np.where(found[:, None],
                                  self.u_hist[slot, np.arange(self.ids.size)], kept)
        self.applied_tick = a
        return a

    def _own_applied_one(self, k: int, a: int) -> np.ndarray:
        """:meth:`_own_applied` of a group of one robot (an agent process), in Python
        scalars: the same rules, the same numbers."""
        if a >= k:
            self._reject("applied_future", 1)
            a = k - 1
        slot = a % HOLD_DEPTH
        found = a >= 0 and int(self.u_hist_tick[slot]) == a
        if a >= 0 and not found and a != int(self.applied_tick[0]):
            self._reject("applied_unknown", 1)
        if found:
            self.u_applied = self.u_hist[slot, :1].copy()
        elif a < 0:
            self.u_applied = np.zeros((1, 2))
        self.applied_tick = np.array([a], dtype=np.int64)
        return self.applied_tick

    def _detect_and_table(self, k: int, obs: Observation, z: np.ndarray, inbox: Inbox,
                          dist2: np.ndarray
                          ) -> tuple[Table, np.ndarray | None, np.ndarray, LinkDiag]:
        """FDI for the tick (``_detect``), then the neighbour table the command and the
        packet are made from, flagged robots included, and the packet's hop count per
        table row (``Packets.hops``; None: no row is flagged)."""
        tracker = self.tracker
        t_owner = tracker.observer
        tracks = Tracks(t_owner, pair_keys(self.ids[t_owner], tracker.target),
                        obs.own_p.take(t_owner, axis=0) + tracker.dp,
                        obs.own_v.take(t_owner, axis=0) + tracker.dv, dist2)
        alarms, links = self._detect(k, obs, inbox, tracks)
        # Avoided: the robot's own flags, the ones a quorum of trusted neighbours
        # reported, and a robot at rest within r that fewer reported and that it has
        # never been able to judge (it has only just met it: §7.12).
        r = self.control.flock.r
        flagged = contains(self.avoided_keys(), tracks.keys)
        new_met = (contains(self.standdown.reported_keys, tracks.keys)
                   & ~contains(self.judged_keys, tracks.keys) & (dist2 < r * r) & ~flagged)
        P = tracks.p
        # Own command: eq. (7) over unavoided neighbours within r, isolation (§4) from
        # avoided ones (they stay in the table because isolation needs them). An avoided
        # robot's danger_zone is placed from this tick's reading, not its track (§7.6).
        # Its velocity is the one its latest packet reported, if that is recent; where
        # the track agrees with it, the track places the zone (§7.15).
        V = tracks.v
        c = (flagged | new_met).nonzero()[0]
        if c.size:
            v_c, agree = self._reported_velocity(k, tracks.keys[c], V.take(c, axis=0))
            met = new_met[c]
            keep = ~met | (sq_norm(v_c) < self.control.isolation.closing_mps**2)
            f, v_f, agree = c[keep], v_c[keep], agree[keep]
            flagged[f] = True
            V = V.copy()
            V[f] = v_f
            g = f[~agree]
            z_g = z.take(g, axis=0)
            P[g] = obs.own_p.take(t_owner[g], axis=0) + z_g  # P, dist2: this tick's own
            dist2[g] = sq_norm(z_g)
        rows = self._table_rows(dist2, flagged)
        table = Table(t_owner[rows], tracker.target[rows], P.take(rows, axis=0),
                      V.take(rows, axis=0), flagged[rows])
        hops = None
        if np.count_nonzero(table.flagged) > 0:
            row_keys = tracks.keys[rows]
            hops = np.where(table.flagged & ~contains(self.flagged_keys, row_keys),
                            self.standdown.hops_of(row_keys), 0)
        return table, hops, alarms, links

    def _reported_velocity(self, k: int, keys: np.ndarray, v_track: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Velocities of the links ``keys`` for the table (m, 2): the one the other
        robot's latest packet reported where that packet is at most ``report_age_s`` old
        at tick k (one tick of radio delay included), its track ``v_track`` elsewhere;
        and (m,) where a recent report and the track agree within ``track_agree_mps``."""
        iso = self.control.isolation
        gen = self.packet_gen
        if gen.keys.size == 0:
            return v_track, np.zeros(keys.size, dtype=bool)
        idx, known = align(gen.keys, keys)
        oldest = k - 1 - round(iso.report_age_s / self.params.dt)
        recent = known & (gen.tick.take(idx) >= oldest)
        v_rep = gen.v.take(idx, axis=0)
        agree = recent & (sq_norm(v_rep - v_track) <= iso.track_agree_mps**2)
        return np.where(recent[:, None], v_rep, v_track), agree

    def _table_rows(self, dist2: np.ndarray, flagged: np.ndarray) -> np.ndarray:
        r = self.control.flock.r
        r_t = self.control.isolation.table_radius
        return ((~flagged & (dist2 < r * r)) | (flagged & (dist2 < r_t * r_t))).nonzero()[0]

    def avoided_keys(self) -> np.ndarray:
        """(robot, other) keys of the robots each robot steers around: its own flags and
        the robots a quorum of its neighbours reported."""
        return union_keys(self.flagged_keys, self.standdown.quorum_keys)

    # ------------------------------------------------------------------ FDI
    def _detect(self, k: int, obs: Observation, inbox: Inbox, tracks: Tracks
                ) -> tuple[np.ndarray, LinkDiag]:
        """Residuals of tick k in both modes, then the tick's alarms and link diagnostics."""
        t = float(obs.t)
        flagged = contains(self.flagged_keys, tracks.keys)
        self._packet_residuals(k, inbox, t)
        suspected = flagged | contains(self.standdown.quorum_keys, tracks.keys)
        self._purge_near_new_suspects(tracks.keys[suspected], tracks)
        self.standdown.rearm_on(tracks.keys[suspected], t)
        self._sensor_residuals(k, obs, tracks, suspected)
        return self._judge(t, tracks)

    def _packet_residuals(self, k: int, inbox: Inbox, t: float) -> None:
        """The packets of tick k-1 (§3.1): flags they report, PLR counts, and packet-mode
        residuals from the sender's own reconstructed command."""
        prep, self._prepared = self._prepared, None
        if prep is not None:
            if prep.tick > k:
                raise ValueError(f"tick {prep.tick} is prepared, not tick {k}")
            self._hear_flags(prep.receiver, prep.pkt, prep.packets, t)
            if prep.tick == k:
                if inbox.dst.size:
                    raise ValueError(f"tick {k} is prepared: act takes no other inbox")
                return
        receiver, pkt = self._usable(inbox, k)
        self._hear_flags(receiver, pkt, inbox.packets, t)
        self._count_and_compare(k, receiver, pkt, inbox.packets)

    def _count_and_compare(self, k: int, receiver: np.ndarray, pkt: np.ndarray,
                           packets: Packets) -> None:
        """Usable deliveries ``(receiver, pkt)`` of ``packets`` at tick k: PLR counts and
        windows, then the packet-mode residuals of the senders' ticks k-1."""
        # ``_usable`` leaves one packet per link and tick
        self.plr.count(pair_keys(self.ids[receiver], packets.src[pkt]), packets.seq[pkt])
        self.plr.tick(k)
        prev = k - 1
        fresh = packets.tick[pkt] == prev
        self._reject("stale_tick", int(np.count_nonzero(~fresh)))
        receiver, pkt = receiver[fresh], pkt[fresh]
        keys = pair_keys(self.ids[receiver], packets.src[pkt])
        if pkt.size and prev in self.leader_hist:
            # One delivery per packet (a single robot's inbox) needs no np.unique.
            uniq, inv = (pkt, None) if increasing(pkt) else np.unique(pkt, return_inverse=True)
            # Every packet of the inbox, once and in order (an rx batch): no re-indexing.
            sub = packets if uniq.size == packets.size else packets.take(uniq)
            leader_p, leader_v = self.leader_hist[prev]
            u_model = robot_command(sub.p, sub.v, sub.table, leader_p, leader_v, self.control)
            if inv is not None:
                u_model = u_model[inv]
            v_reported = packets.v[pkt]
            applied = packets.applied[pkt]
        else:
            keys = np.zeros(0, dtype=np.int64)
            u_model = np.zeros((0, 2))
            v_reported = np.zeros((0, 2))
            applied = np.zeros(0, dtype=np.int64)
        # The step prev-1 -> prev is judged against the command of the tick the sender's
        # packet of prev says its actuator applied (docs/design.md §3.7).
        present, r = self.packet_gen.update(keys, prev, v_reported, u_model, applied)
        self.packet_bank.align(self.packet_gen.keys)
        self.packet_bank.push(prev - 1, present, r)

    def _sensor_residuals(self, k: int, obs: Observation, tracks: Tracks,
                          suspected: np.ndarray) -> None:
        """Sensor mode (§3.2): j and the robots around j as i tracks them."""
        keys, u_model = self._sensor_model(k, obs, tracks, suspected)
        rows = align(tracks.keys, keys)[0]
        present, r = self.sensor_gen.update(keys, k, tracks.v[rows], u_model)
        self.sensor_bank.align(self.sensor_gen.keys)
        self.sensor_bank.push(k - 1, present, r)

    def _judge(self, t: float, tracks: Tracks) -> tuple[np.ndarray, LinkDiag]:
        """Per link: the mode (§3.3), the evaluations (eq. 9) and new alarms (eqs. 11-12).

        A link alarms on its mode's valid windows, and, unless the evaluation is
        ``mean``, on eq. (9)'s energy over the whole window tau (holes counting zero)
        before the window reaches ``min_fill``: the packet residuals that arrived in
        either mode (``adaptive`` detection; packet mode only when it is forced), the
        sensor ones in sensor mode (docs/design.md §5.2)."""
        fdi = self.params.fdi
        keys = union_keys(self.packet_gen.keys, self.sensor_gen.keys)
        evaluations, thresholds, adaptive_last = self._alarm_plan()
        jp = self._evaluate_on(self.packet_bank, keys, *evaluations)
        js = self._evaluate_on(self.sensor_bank, keys, *evaluations)
        j_packet, j_sensor = jp[0], js[0]  # the primary evaluation
        owner_local = self.local_index(key_observer(keys))
        nbr = key_other(keys)
        plr = self.plr.estimates(keys)
        if fdi.detect == "packet":
            mode = np.full(keys.size, MODE_PACKET)
        elif fdi.detect == "sensor":
            mode = np.full(keys.size, MODE_SENSOR)
        else:
            mode = np.where(imperfect_given(plr, fdi.plr), MODE_SENSOR, MODE_PACKET)
        rows, known = align(tracks.keys, keys)
        lost = (known & (self.tracker.nis[rows] > fdi.lost_nis) if tracks.keys.size
                else known)
        sensor_armed = self.standdown.sensor_armed(keys, owner_local, t, lost)
        is_packet = mode == MODE_PACKET
        if compiled is not None and keys.size <= SMALL_ROWS and not self.keep_scores:
            alarm = np.empty(keys.size, dtype=bool)
            compiled.link_alarms(jp, js, is_packet, sensor_armed, thresholds, adaptive_last,
                                 alarm)
        else:
            tests = [(is_packet, jp[e], js[e], *thresholds[e].tolist())
                     for e in range(len(evaluations))]
            if adaptive_last:
                tests[-1] = (is_packet | (jp[-1] > thresholds[-1, 0]), *tests[-1][1:])
            alarm = self._over(*tests[0], sensor_armed)
            for test in tests[1:]:
                alarm |= self._over(*test, sensor_armed)
        if self.keep_scores:
            score = self._ratio(*tests[0], sensor_armed)
            for test in tests[1:]:
                score = np.maximum(score, self._ratio(*test, sensor_armed))
            self.scores = (self.ids[owner_local], nbr, score)
        valid = keys[(j_packet >= 0.0) | (j_sensor >= 0.0)]
        unseen = valid[~contains(self.judged_keys, valid)]
        if unseen.size:
            self.judged_keys = union_keys(self.judged_keys, unseen)
        already = contains(self.flagged_keys, keys)
        new = alarm & ~already
        if np.count_nonzero(new) > 0:
            self.flagged_keys = union_keys(self.flagged_keys, keys[new])
            self.standdown.distrust(keys[new])
            alarms = np.stack([self.ids[owner_local[new]], nbr[new]], axis=1).astype(np.int64)
        else:
            alarms = np.zeros((0, 2), dtype=np.int64)
        diag = LinkDiag(self.ids[owner_local], nbr, mode.astype(np.intp), plr, j_packet,
                        j_sensor, already | new)
        return alarms, diag

    def _alarm_plan(self) -> tuple[tuple[str, ...], np.ndarray, bool]:
        """The tests of eq. (11) under the current detection parameters: the evaluations
        (the primary first; ``energy`` where the evaluation is ``combined``; eq. (9) over
        tau unless it is ``mean``), their (packet, sensor) thresholds (E, 2), and whether
        the last test also takes a link over its packet threshold as in packet mode
        (``adaptive``). Formed again only when ``params.fdi`` is another object."""
        fdi = self.params.fdi
        if self._plan_of is not fdi:
            combined = fdi.evaluation == "combined"
            partial = fdi.evaluation != "mean"
            evaluations = ((fdi.primary_evaluation,) + ("energy",) * combined
                           + (ENERGY_TAU,) * partial)
            energy_names = (("packet_energy", "sensor_energy") if combined
                            else ("packet", "sensor"))
            rows = [(fdi.alarm_threshold("packet"), fdi.alarm_threshold("sensor"))]
            rows += [tuple(fdi.alarm_threshold(n) for n in energy_names)] * (combined + partial)
            table = np.array(rows)
            table.flags.writeable = False
            self._plan = (evaluations, table, partial and fdi.detect == "adaptive")
            self._plan_of = fdi
        return self._plan

    def _hear_flags(self, receiver: np.ndarray, pkt: np.ndarray, packets: Packets, t: float
                    ) -> None:
        """Tell the stand-down which robots the senders of these packets avoid, and which
        of them they flagged by their own alarms (a quorum needs one of those), leaving
        out senders the receiver avoids itself."""
        rows = packets.table.flagged.nonzero()[0]
        if rows.size == 0 or pkt.size == 0:
            return
        d, r = np.nonzero(pkt[:, None] == packets.table.owner[rows][None, :])
        robot = self.ids[receiver[d]].astype(np.int64)
        reporter = packets.src[pkt[d]].astype(np.int64)
        trusted = ~contains(self.avoided_keys(), pair_keys(robot, reporter))
        rows = rows[r[trusted]]
        hops = (np.zeros(rows.size, dtype=np.int64) if packets.hops is None
                else packets.hops[rows])
        self.standdown.hear(robot[trusted], reporter[trusted],
                            packets.table.nbr[rows].astype(np.int64), hops, t)

    @staticmethod
    def _in_force(is_packet: np.ndarray, j_packet: np.ndarray, j_sensor: np.ndarray,
                  th_packet: float, th_sensor: float, sensor_armed: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Per link, the evaluation of the link's mode and its threshold (inf where
        sensor mode is not armed)."""
        j = np.where(is_packet, j_packet, j_sensor)
        th = np.where(is_packet, th_packet, np.where(sensor_armed, th_sensor, np.inf))
        return j, th

    @classmethod
    def _over(cls, *args: Any) -> np.ndarray:
        """Eq. (11) per link, in the link's mode; -1 (no valid window) never alarms."""
        j, th = cls._in_force(*args)
        return (j >= 0) & (j > th)

    @classmethod
    def _ratio(cls, *args: Any) -> np.ndarray:
        """Per link, the evaluation in force over its threshold (``_over`` alarms where
        this exceeds 1); 0 where no window is valid or sensor mode is not armed."""
        j, th = cls._in_force(*args)
        return np.where(j >= 0, j / th, 0.0)

    def _purge_near_new_suspects(self, suspect_keys: np.ndarray, tracks: Tracks) -> None:
        """When robot i first suspects f, the neighbours of f may have been steering
        around it for a few ticks already, before i knew: empty i's sensor windows of
        every j near f, so those manoeuvres are not judged as faults."""
        new = self.standdown.new_suspects(suspect_keys)
        bank = self.sensor_bank
        if new.size == 0 or bank.keys.size == 0:
            return
        suspect_rows, _ = align(tracks.keys, new)  # suspects are tracks
        reach = self.params.isolation.r_s + self.params.fdi.sensor_margin_m
        bank_owner, bank_nbr = key_observer(bank.keys), key_other(bank.keys)
        rows_j, known_j = align(tracks.keys, bank.keys)
        for m in range(new.size):
            observer, p_f = key_observer(new[m:m + 1])[0], tracks.p[suspect_rows[m]]
            mine = known_j & (bank_owner == observer) & (bank_nbr != key_other(new[m:m + 1])[0])
            d = tracks.p[rows_j] - p_f
            near = mine & (sq_norm(d) < reach * reach)
            if np.count_nonzero(near) > 0:
                bank.clear(near.nonzero()[0])

    @staticmethod
    def _evaluate_on(bank: WindowBank, keys: np.ndarray, *evaluations: str) -> np.ndarray:
        """The bank's ``evaluations`` on ``keys`` (a superset of its links), one row each;
        -1 where none."""
        if bank.keys.size == 0:
            return np.full((len(evaluations), keys.size), -1.0)
        return bank.evaluate_known(*align(bank.keys, keys), evaluations)

    def _sensor_model(self, k: int, obs: Observation, tracks: Tracks, flagged: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """u'_j (eqs. 15-17) for every tracked j within r that i has tracked long enough:
        ``robot_command`` on i's estimate of j's state and of j's neighbours (i's other
        tracks within r of j, and i itself). j is taken to avoid a neighbour that
        ``flagged`` marks (per track: i's own flags and its quorums) or that j's packets
        told i it avoids on its neighbours' reports. A tick where i's picture of j's
        neighbourhood is unreliable is a hole (nan) instead (docs/design.md §5.9)."""
        params = self.params
        fdi = params.fdi
        tracker = self.tracker
        q = self.ids.size
        t_owner = tracks.owner
        m = t_owner.size
        # Augmented per-observer blocks: i's tracks plus i itself. The rows stay in that
        # order (tracks, then each robot); ``order`` sorts them by (observer, id), and
        # only observer and id are gathered into it.
        aug_observer = np.concatenate([t_owner, np.arange(q)])
        aug_id = np.concatenate([tracker.target, self.ids])
        order = np.lexsort((aug_id, aug_observer))
        s_observer, s_id = aug_observer[order], aug_id[order]
        # j's neighbours lie within r of j, so within |p_j - p_i| + r of i: only a j well
        # inside r has its whole neighbourhood inside i's sensing range 2r.
        r, r_t = params.flock.r, params.isolation.table_radius
        d2_own = tracks.dist2
        modelled = ((d2_own < r**2) & (tracker.age >= fdi.min_track_age)
                    & (d2_own < (r - fdi.sensor_margin_m) ** 2))
        owners = np.concatenate([modelled, np.zeros(q, dtype=bool)])[order].nonzero()[0]
        if owners.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        if compiled is not None and m + q <= SMALL_ROWS:
            return self._sensor_model_compiled(k, obs, tracks, flagged, order, s_observer,
                                               s_id, owners)
        aug_p = np.concatenate([tracks.p, obs.own_p])
        aug_v = np.concatenate([tracks.v, obs.own_v])
        aug_flag = np.concatenate([flagged, np.zeros(q, dtype=bool)])
        sizes = np.bincount(aug_observer, minlength=q)
        starts = sizes.cumsum() - sizes
        row_owner, member = block_pairs(starts, sizes, s_observer[owners])
        keep = member != owners[row_owner]
        row_owner, member = row_owner[keep], member[keep]
        owners_c, member_c = order[owners], order[member]
        d2 = sq_norm(aug_p[member_c] - aug_p[owners_c[row_owner]])
        f = aug_flag[member_c] | self.standdown.avoids_on_reports(
            self.ids[s_observer[owners[row_owner]]], s_id[owners[row_owner]], s_id[member])
        keep = (~f & (d2 < r * r)) | (f & (d2 < r_t * r_t))
        row_owner, member, member_c = row_owner[keep], member[keep], member_c[keep]
        table = Table(row_owner, s_id[member], aug_p[member_c], aug_v[member_c],
                      aug_flag[member_c])
        leader_p, leader_v = self.leader_hist[k]
        u_model = robot_command(aug_p[owners_c], aug_v[owners_c], table, leader_p, leader_v,
                                self.control)
        # Holes: a neighbour of j within r_s of a robot i has flagged (it may be steering
        # around it), one i has only just started tracking, one manoeuvring hard (i itself
        # after a hard command of its own), or one whose track is not following it.
        n_owners = owners.size
        near_flagged = np.bincount(row_owner[f[keep]], minlength=n_owners) > 0
        age = np.concatenate([tracker.age, np.full(q, _OLDEST)])
        young = np.bincount(row_owner[age[member_c] < fdi.min_track_age],
                            minlength=n_owners) > 0
        aug_acc = np.concatenate([tracker.acc, np.zeros((q, 2))])
        self_busy = np.concatenate([np.zeros(m, dtype=bool), self.standdown.busy(k)])
        hard = (sq_norm(aug_acc[member_c]) > fdi.manoeuvre_mps2**2) | self_busy[member_c]
        aug_nis = np.concatenate([tracker.nis, np.zeros(q)])
        hard |= aug_nis[member_c] > fdi.lag_nis
        busy = np.bincount(row_owner[hard], minlength=n_owners) > 0
        u_model[near_flagged | young | busy] = np.nan
        keys = pair_keys(self.ids[s_observer[owners]], s_id[owners])
        return keys, u_model

    def _sensor_model_compiled(self, k: int, obs: Observation, tracks: Tracks,
                               flagged: np.ndarray, order: np.ndarray, s_observer: np.ndarray,
                               s_id: np.ndarray, owners: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_sensor_model` from its ``owners`` on, its tables and holes built by the
        compiled kernel (``fdi.core._kernels.sensor_table``): the same rows in the same
        order, the same numbers."""
        params = self.params
        fdi, tracker = params.fdi, self.tracker
        r, r_t = params.flock.r, params.isolation.table_radius
        n_own = owners.size
        cap = n_own * order.size
        t_owner, t_nbr = np.empty(cap, dtype=np.int64), np.empty(cap, dtype=np.int64)
        t_p, t_v, t_flag = np.empty((cap, 2)), np.empty((cap, 2)), np.empty(cap, dtype=bool)
        o_p, o_v, hole = np.empty((n_own, 2)), np.empty((n_own, 2)), np.empty(n_own, dtype=bool)
        n = compiled.sensor_table(
            order, s_observer, s_id, owners, self.ids, tracks.p, tracks.v, flagged,
            tracker.age, tracker.acc, tracker.nis, obs.own_p, obs.own_v, self.standdown.busy(k),
            self.standdown.passed_on, t_owner, t_nbr, t_p, t_v, t_flag, o_p, o_v, hole,
            (r * r, r_t * r_t, fdi.min_track_age, fdi.manoeuvre_mps2**2, fdi.lag_nis,
             ROBOT_ID_LIMIT))
        table = Table(t_owner[:n], t_nbr[:n], t_p[:n], t_v[:n], t_flag[:n])
        leader_p, leader_v = self.leader_hist[k]
        u_model = robot_command(o_p, o_v, table, leader_p, leader_v, self.control)
        u_model[hole] = np.nan
        return pair_keys(self.ids[s_observer[owners]], s_id[owners]), u_model


@dataclass(frozen=True)
class _Prepared:
    """A tick whose packet side :meth:`AgentGroup.prepare` has done: the usable
    deliveries ``(receiver, pkt)`` of ``packets``, whose flags are still to be heard."""

    tick: int
    receiver: np.ndarray
    pkt: np.ndarray
    packets: Packets


@dataclass
class Tracks:
    """A group's tracks this tick, in the tracker's order: owner (local index), link key
    (owner id, target id), estimated position and velocity, squared distance to the
    owner."""

    owner: np.ndarray
    keys: np.ndarray
    p: np.ndarray
    v: np.ndarray
    dist2: np.ndarray
