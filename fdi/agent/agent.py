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

from dataclasses import dataclass

import numpy as np

from fdi.agent.params import AgentParams
from fdi.core.control import Table, robot_command
from fdi.core.flocking import sq_norm
from fdi.core.keyed import align, key_observer, key_other, pair_keys
from fdi.core.links import MODE_PACKET, MODE_SENSOR, LinkDiag
from fdi.core.packets import ROBOT_ID_LIMIT, Inbox, Packets
from fdi.core.plr import PLREstimator, imperfect_given
from fdi.core.residuals import ConsecutiveResidual, WindowBank
from fdi.core.sensing import Observation
from fdi.core.seqcount import SeqCounter
from fdi.core.tracking import RelativeTracker, reading_variance

# What a tick without FDI reports (made once: building it cost ~10 us a tick).
_NO_LINKS = LinkDiag.empty()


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
        self._consecutive = bool(ids.size > 0 and np.all(np.diff(ids) == 1))
        self.params = params or AgentParams()
        prm = self.params
        if prm.fdi.enabled and not prm.fdi.resolved():
            raise ValueError("the FDI thresholds are not set: build AgentParams with "
                             "RunConfig.agent_params(), which takes them from the "
                             "calibration file")
        self.control = prm.control
        self.tracker = RelativeTracker(prm.tracker, with_nis=prm.fdi.enabled)
        self.u_prev = np.zeros((ids.size, 2))
        # last tick whose sensor residuals are holes because the robot itself manoeuvred
        self.own_busy_until = np.full(ids.size, -1, dtype=np.int64)
        self.seq = np.zeros(ids.size, dtype=np.int64)
        # FDI state, keyed by (robot id, neighbour id)
        self.flagged_keys = np.zeros(0, dtype=np.int64)
        # (robot, reporter, f): reporter's packet said it had flagged f. Never used for
        # the robot's own decisions (those are its own detections, §3), only to know which
        # neighbours may be steering around a dangerous zone (see ``_sensor_model``).
        self.heard = np.zeros(0, dtype=np.int64)
        self.heard_flagged_keys = np.zeros(0, dtype=np.int64)  # (robot, f) with a quorum
        self.suspected_keys = np.zeros(0, dtype=np.int64)  # flagged or heard, so far
        self.rearm_keys = np.zeros(0, dtype=np.int64)  # suspects counted for sensor_rearm_s
        # (robot, reporter) keys, sorted, and when the reporter last reported a new flag
        self.reporter_keys = np.zeros(0, dtype=np.int64)
        self.reporter_t = np.zeros(0)
        self.last_suspect_t = np.full(ids.size, -np.inf)  # when each robot last had a new one
        self.last_agitated_t = np.full(ids.size, -np.inf)  # ... last commanded hard
        self.packet_gen = ConsecutiveResidual(prm.dt)
        self.sensor_gen = ConsecutiveResidual(prm.dt)
        self.packet_bank = WindowBank(prm.fdi.window("packet"))
        self.sensor_bank = WindowBank(prm.fdi.window("sensor"))
        # One PLR estimator per robot: its refit queue is the robot's own, so a robot's
        # estimates do not depend on the group it runs in.
        self.plr = [PLREstimator(prm.fdi.plr) for _ in ids]
        # every estimator's (link keys, estimates), for one look-up a tick (see
        # _plr_estimates); None until read after a change of links
        self._plr_table: tuple[np.ndarray, np.ndarray] | None = None
        self._plr_seg = np.zeros(1, dtype=np.int64)
        self.seqs = SeqCounter()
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
        # Observers are members (for_robots above): with consecutive ids (the simulator's
        # whole flock, an agent process's one robot) the local index is an offset.
        owner = (obs.observer - self.ids[0] if self._consecutive
                 else self.local_index(obs.observer))
        z = obs.relative_positions()
        var = reading_variance(obs.range_m, prm.noise.range_sigma, prm.noise.bearing_sigma)
        self.tracker.update(owner, obs.target, z, var, self.u_prev.take(owner, axis=0), prm.dt)
        self.leader_hist[k] = (np.asarray(obs.leader_p, float), np.asarray(obs.leader_v, float))
        for old in [t for t in self.leader_hist if t < k - 4]:
            del self.leader_hist[old]

        tr = self.tracker
        t_owner = tr.observer
        dist2 = sq_norm(tr.dp)
        if fdi.enabled:
            table, alarms, links = self._detect_and_table(k, obs, z, inbox or Inbox.empty(),
                                                          dist2)
        else:
            # Nobody is ever flagged without FDI: the table is the tracks within r, and
            # only their states are formed.
            rows = self._table_rows(dist2, np.zeros(dist2.size, dtype=bool))
            o = t_owner.take(rows)
            table = Table(o, tr.target.take(rows),
                          obs.own_p.take(o, axis=0) + tr.dp.take(rows, axis=0),
                          obs.own_v.take(o, axis=0) + tr.dv.take(rows, axis=0),
                          np.zeros(rows.size, dtype=bool))
            alarms, links = np.zeros((0, 2), dtype=np.int64), _NO_LINKS
        lp, lv = self.leader_hist[k]
        u = robot_command(obs.own_p, obs.own_v, table, lp, lv, self.control)
        self.u_prev = u
        if fdi.enabled:
            self._note_own_manoeuvre(k, float(obs.t), u)
        packets = Packets(self.ids.astype(np.int64), self.seq.copy(),
                          np.full(self.ids.size, k, dtype=np.int64), obs.own_p, obs.own_v, table)
        self.seq += 1
        return AgentOutput(k, self.ids, u, packets, alarms, links, dict(self.rejected))

    def _detect_and_table(self, k: int, obs: Observation, z: np.ndarray, inbox: Inbox,
                          dist2: np.ndarray) -> tuple[Table, np.ndarray, LinkDiag]:
        """FDI for the tick (``_detect``), then the neighbour table the command and the
        packet are made from, flagged robots included."""
        tr = self.tracker
        t_owner = tr.observer
        P = obs.own_p.take(t_owner, axis=0) + tr.dp
        V = obs.own_v.take(t_owner, axis=0) + tr.dv
        t_keys = pair_keys(self.ids[t_owner], tr.target)
        alarms, links = self._detect(k, obs, inbox, t_owner, t_keys, P, V, dist2,
                                     self._is_flagged(t_keys))
        flagged = self._is_flagged(t_keys)
        # Own command: eq. (7) over unflagged neighbours within r, isolation (§4) from
        # flagged ones within r_s (they stay in the table because isolation needs them).
        if flagged.any():
            # A flagged robot's dangerous zone is placed from this tick's reading, not its
            # track: a fault (a robot stopping dead at 16 m/s) is the very motion a
            # filter tuned to a flock lags behind, by up to ~1 m for a few tenths of a
            # second, and a zone that far off lets healthy robots into the real one. The
            # reading is unbiased and ~5 cm off at 6 m (0.5 deg bearing).
            f = np.flatnonzero(flagged)
            z_f = z.take(f, axis=0)
            P[f] = obs.own_p.take(t_owner[f], axis=0) + z_f  # P, dist2: this tick's own
            dist2[f] = sq_norm(z_f)
        rows = self._table_rows(dist2, flagged)
        table = Table(t_owner[rows], tr.target[rows], P.take(rows, axis=0),
                      V.take(rows, axis=0), flagged[rows])
        return table, alarms, links

    def _note_own_manoeuvre(self, k: int, t: float, u: np.ndarray) -> None:
        """Remember hard commands of the robots' own (``manoeuvre_hold_ticks``) and
        commands far from the leader's acceleration (``sensor_rearm_s``)."""
        fdi = self.params.fdi
        hard = sq_norm(u) > fdi.manoeuvre_mps2**2
        if hard.any():
            self.own_busy_until[hard] = k + fdi.manoeuvre_hold_ticks
        now, before = self.leader_hist[k], self.leader_hist.get(k - 1)
        a_gamma = (now[1] - before[1]) / self.params.dt if before is not None else 0.0
        agitated = sq_norm(u - a_gamma) > fdi.manoeuvre_mps2**2
        if agitated.any():
            self.last_agitated_t[agitated] = t

    def _table_rows(self, dist2: np.ndarray, flagged: np.ndarray) -> np.ndarray:
        r = self.control.flock.r
        r_s = self.control.isolation.r_s
        return np.flatnonzero((~flagged & (dist2 < r * r)) | (flagged & (dist2 < r_s * r_s)))

    def _is_flagged(self, keys: np.ndarray) -> np.ndarray:
        return self._in(self.flagged_keys, keys)

    @staticmethod
    def _in(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
        if sorted_keys.size == 0:
            return np.zeros(keys.size, dtype=bool)
        return align(sorted_keys, keys)[1]

    def _hear_flags(self, loc: np.ndarray, e: np.ndarray, pk: Packets, t: float) -> None:
        """Remember which robots the senders of these packets had flagged."""
        rows = np.flatnonzero(pk.table.flagged)
        if rows.size == 0 or e.size == 0:
            return
        d, r = np.nonzero(e[:, None] == pk.table.owner[rows][None, :])
        robot = self.ids[loc[d]].astype(np.int64)
        reporter = pk.src[e[d]].astype(np.int64)
        f = pk.table.nbr[rows[r]].astype(np.int64)
        keep = (f != robot) & (reporter < ROBOT_ID_LIMIT) & (f < ROBOT_ID_LIMIT)
        if not keep.any():
            return
        triples = np.unique((robot[keep] * ROBOT_ID_LIMIT + reporter[keep]) * ROBOT_ID_LIMIT
                            + f[keep])
        fresh = triples[~np.isin(triples, self.heard, assume_unique=True)]
        if fresh.size:
            # A reporter with a new flag may be turning onto a tangent (eqs. 25-29)
            # around a robot this one cannot see: remember when (``sensor_rearm_s``).
            who = np.unique(pair_keys(fresh // (ROBOT_ID_LIMIT * ROBOT_ID_LIMIT),
                                      (fresh // ROBOT_ID_LIMIT) % ROBOT_ID_LIMIT))
            keys = np.concatenate([who, self.reporter_keys])  # new first: np.unique
            times = np.concatenate([np.full(who.size, t), self.reporter_t])  # keeps it
            self.reporter_keys, first = np.unique(keys, return_index=True)
            self.reporter_t = times[first]
        self.heard = np.union1d(self.heard, triples)
        # A robot counts as suspected once two different robots reported flagging it: a
        # faulty robot's own detector sees everyone move "wrongly" and flags them all,
        # and one such voice must not silence the residuals of its whole neighbourhood.
        pairs = (self.heard // (ROBOT_ID_LIMIT * ROBOT_ID_LIMIT)) * (1 << 32) + (
            self.heard % ROBOT_ID_LIMIT)
        uniq, counts = np.unique(pairs, return_counts=True)
        self.heard_flagged_keys = uniq[counts >= 2]

    # ------------------------------------------------------------------ FDI
    def _detect(self, k: int, obs: Observation, inbox: Inbox, t_owner: np.ndarray,
                t_keys: np.ndarray, P: np.ndarray, V: np.ndarray, dist2: np.ndarray,
                flagged: np.ndarray) -> tuple[np.ndarray, LinkDiag]:
        prm = self.params
        fdi = prm.fdi
        ctrl = self.control

        # --- packets of tick k-1 (§3.1): PLR counts, packet-mode residuals
        loc, e = self._usable(inbox, k)
        pk = inbox.packets
        self._hear_flags(loc, e, pk, float(obs.t))
        # One counter for every link of the group (``_usable`` leaves one packet per link
        # and tick).
        self.seqs.on_packets(pair_keys(self.ids[loc], pk.src[e]), pk.seq[e])
        if k > 0 and k % fdi.plr.window_ticks == 0:
            keys, sent, recv = self.seqs.close_window()
            src = key_other(keys)
            cut = np.searchsorted(self.local_index(key_observer(keys)),
                                  np.arange(self.ids.size + 1))
            for q in range(self.ids.size):
                a, b = cut[q], cut[q + 1]
                self.plr[q].observe(src[a:b], sent[a:b], recv[a:b])
            self._plr_table = None  # new links, new estimates: rebuilt when next read
        else:
            refitted = [q for q, est in enumerate(self.plr)
                        if est.refit_pending(fdi.plr.refit_budget)]
            if refitted and self._plr_table is not None:
                self._refresh_plr_table(refitted)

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
        suspected = flagged | self._in(self.heard_flagged_keys, t_keys)
        self._purge_near_new_suspects(t_keys[suspected], t_keys, P)
        # Sensor mode stands down after a new suspect, tracked or not: a robot others
        # flagged beyond i's sensing range still has neighbours steering around it.
        seen = np.union1d(t_keys[suspected], self.heard_flagged_keys)
        new_seen = seen[~self._in(self.rearm_keys, seen)]
        if new_seen.size:
            self.rearm_keys = np.union1d(self.rearm_keys, new_seen)
            self.last_suspect_t[self.local_index(key_observer(new_seen))] = float(obs.t)
        s_keys, s_u = self._sensor_model(k, obs, t_owner, P, V, dist2, suspected)
        s_rows = align(t_keys, s_keys)[0]
        present, r = self.sensor_gen.update(s_keys, k, V[s_rows], s_u)
        self.sensor_bank.align(self.sensor_gen.keys)
        self.sensor_bank.push(k - 1, present, r)

        # --- evaluation, mode, alarms (eqs. 9-12)
        keys = np.union1d(self.packet_gen.keys, self.sensor_gen.keys)
        primary = "mean" if fdi.evaluation == "combined" else fdi.evaluation
        j_packet = self._evaluate_on(self.packet_bank, keys, primary)
        j_sensor = self._evaluate_on(self.sensor_bank, keys, primary)
        owner_loc = self.local_index(key_observer(keys))
        nbr = key_other(keys)
        plr = self._plr_estimates(keys)
        imperfect = imperfect_given(plr, fdi.plr)
        if fdi.detect == "packet":
            mode = np.full(keys.size, MODE_PACKET)
        elif fdi.detect == "sensor":
            mode = np.full(keys.size, MODE_SENSOR)
        else:
            mode = np.where(imperfect, MODE_SENSOR, MODE_PACKET)
        # Sensor mode judges a formed flock only (``FDIParams.sensor_rearm_s``): from
        # sensor_arm_after_s, and not within sensor_rearm_s of the observer's newest
        # suspect or hard command, nor of a neighbour's newly reported flag. Its suspects,
        # and links whose own track has lost j (smoothed NIS beyond lost_nis: j did
        # something a calm flock never does, such as stopping dead), stay armed.
        t_rows, t_known = align(t_keys, keys)
        lost = t_known & (self.tracker.nis[t_rows] > fdi.lost_nis) if t_keys.size else t_known
        r_rows, r_known = align(self.reporter_keys, keys)
        steering = r_known & (obs.t - self.reporter_t[r_rows] < fdi.sensor_rearm_s) \
            if self.reporter_keys.size else r_known
        sensor_armed = (obs.t >= fdi.sensor_arm_after_s) & ((
            (obs.t - np.maximum(self.last_suspect_t, self.last_agitated_t)[owner_loc]
             >= fdi.sensor_rearm_s) & ~steering)
            | self._in(self.suspected_keys, keys) | lost)
        is_packet = mode == MODE_PACKET
        alarm = self._over(is_packet, j_packet, j_sensor, fdi.alarm_threshold("packet"),
                           fdi.alarm_threshold("sensor"), sensor_armed)
        if fdi.evaluation == "combined":
            alarm |= self._over(is_packet, self._evaluate_on(self.packet_bank, keys, "energy"),
                                self._evaluate_on(self.sensor_bank, keys, "energy"),
                                fdi.alarm_threshold("packet_energy"),
                                fdi.alarm_threshold("sensor_energy"),
                                sensor_armed)
        already = self._is_flagged(keys)
        new = alarm & ~already
        if new.any():
            self.flagged_keys = np.union1d(self.flagged_keys, keys[new])
        alarms = np.stack([self.ids[owner_loc[new]], nbr[new]], axis=1).astype(np.int64)
        diag = LinkDiag(self.ids[owner_loc], nbr, mode.astype(np.intp), plr, j_packet,
                        j_sensor, already | new)
        return alarms, diag

    def _plr_estimates(self, keys: np.ndarray) -> np.ndarray:
        """Each link's PLR estimate (nan if its robot's estimator has none), from the
        group's table of every estimator's links: one vectorised look-up instead of one
        call per robot. The table changes only when windows close or a refit runs."""
        if self._plr_table is None:
            parts = [est.table() for est in self.plr]
            self._plr_seg = np.cumsum([0] + [p[0].size for p in parts])
            self._plr_table = (
                np.concatenate([pair_keys(np.full(p[0].size, i), p[0])
                                for i, p in zip(self.ids.tolist(), parts, strict=True)]
                               + [np.zeros(0, dtype=np.int64)]),
                np.concatenate([p[1] for p in parts] + [np.zeros(0)]))
        table_keys, table_est = self._plr_table
        idx, known = align(table_keys, keys)
        out = np.full(keys.size, np.nan)
        out[known] = table_est[idx[known]]
        return out

    def _refresh_plr_table(self, robots: list[int]) -> None:
        """New estimates of robots whose refits ran (their links are the same)."""
        assert self._plr_table is not None
        table_est = self._plr_table[1]
        for q in robots:
            _, est = self.plr[q].table()
            a, b = self._plr_seg[q], self._plr_seg[q + 1]
            if est.size != b - a:  # cannot happen between windows; rebuild to be safe
                self._plr_table = None
                return
            table_est[a:b] = est

    @staticmethod
    def _over(is_packet: np.ndarray, j_packet: np.ndarray, j_sensor: np.ndarray,
              th_packet: float, th_sensor: float, sensor_armed: np.ndarray) -> np.ndarray:
        """Eq. (11) per link, in the link's mode; -1 (no valid window) never alarms."""
        j = np.where(is_packet, j_packet, j_sensor)
        th = np.where(is_packet, th_packet, np.where(sensor_armed, th_sensor, np.inf))
        return (j >= 0) & (j > th)

    def _purge_near_new_suspects(self, suspect_keys: np.ndarray, t_keys: np.ndarray,
                                 P: np.ndarray) -> None:
        """When robot i first suspects f, the neighbours of f may have been steering
        around it for a few ticks already, before i knew: empty i's sensor windows of
        every j near f, so those manoeuvres are not judged as faults."""
        new = suspect_keys[~self._in(self.suspected_keys, suspect_keys)]
        self.suspected_keys = np.union1d(self.suspected_keys, suspect_keys)
        bank = self.sensor_bank
        if new.size == 0 or bank.keys.size == 0:
            return
        fi, _ = align(t_keys, new)  # suspects are tracks (they come from t_keys)
        reach = self.params.isolation.r_s + self.params.fdi.sensor_margin_m
        b_obs, b_j = key_observer(bank.keys), key_other(bank.keys)
        rows_j, known_j = align(t_keys, bank.keys)
        for k in range(new.size):
            obs_id, p_f = key_observer(new[k:k + 1])[0], P[fi[k]]
            mine = known_j & (b_obs == obs_id) & (b_j != key_other(new[k:k + 1])[0])
            d = P[rows_j] - p_f
            near = mine & (sq_norm(d) < reach * reach)
            if near.any():
                bank.clear(np.flatnonzero(near))

    def _evaluate_on(self, bank: WindowBank, keys: np.ndarray, evaluation: str) -> np.ndarray:
        """The bank's evaluation on ``keys`` (a superset of its links); -1 where none."""
        out = np.full(keys.size, -1.0)
        if bank.keys.size == 0:
            return out
        j, valid = bank.evaluate(evaluation)
        idx, known = align(bank.keys, keys)
        ok = known & valid[idx]
        out[ok] = j[idx[ok]]
        return out

    def _sensor_model(self, k: int, obs: Observation, t_owner: np.ndarray, P: np.ndarray,
                      V: np.ndarray, dist2: np.ndarray, flagged: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """u'_j (eqs. 15-17) for every tracked j within r that i has tracked long enough:
        ``robot_command`` on i's estimate of j's state and of j's neighbours (i's other
        tracks within r of j, and i itself). ``flagged`` (per track) is i's guess of j's
        flags: i's own plus those it heard of in packets."""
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
        age = np.concatenate([tr.age, np.full(q, np.iinfo(np.int64).max)])  # i knows itself
        near = np.concatenate([dist2 < prm.flock.r**2, np.zeros(q, dtype=bool)])
        order = np.lexsort((a_id, a_obs))
        a_obs, a_id, a_P, a_V = a_obs[order], a_id[order], a_P[order], a_V[order]
        a_flag, is_self, age, near = a_flag[order], is_self[order], age[order], near[order]
        owners = np.flatnonzero(near & ~is_self & (age >= prm.fdi.min_track_age))
        # j's neighbours lie within r of j, so within |p_j - p_i| + r of i: only a j well
        # inside r has its whole neighbourhood inside i's sensing range 2r.
        a_d2 = np.concatenate([dist2, np.zeros(q)])[order]
        owners = owners[a_d2[owners] < (prm.flock.r - prm.fdi.sensor_margin_m) ** 2]
        if owners.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        sizes = np.bincount(a_obs, minlength=q)
        starts = np.cumsum(sizes) - sizes
        o_rep, member = block_pairs(starts, sizes, a_obs[owners])
        keep = member != owners[o_rep]
        o_rep, member = o_rep[keep], member[keep]
        d = a_P[member] - a_P[owners[o_rep]]
        d2 = sq_norm(d)
        r, r_s = prm.flock.r, prm.isolation.r_s
        f = a_flag[member]
        keep = (~f & (d2 < r * r)) | (f & (d2 < r_s * r_s))
        o_rep, member = o_rep[keep], member[keep]
        table = Table(o_rep, a_id[member], a_P[member], a_V[member], a_flag[member])
        lp, lv = self.leader_hist[k]
        u_model = robot_command(a_P[owners], a_V[owners], table, lp, lv, self.control)
        # A neighbour within r_s of a robot i has flagged may be steering around it
        # (eqs. 25-29): its override hinges on its own flags and its own view of the
        # dangerous zone, which i can only guess, so those ticks are holes, not residuals.
        near_flagged = np.bincount(o_rep[f[keep]], minlength=owners.size) > 0
        # A neighbour of j that i has only just started tracking (it entered i's sensing
        # range 2r, or its track restarted at the edge of it) has no velocity estimate
        # yet: i's picture of j's neighbourhood is incomplete, so that tick is a hole too.
        young = np.bincount(o_rep[age[member] < prm.fdi.min_track_age],
                            minlength=owners.size) > 0
        # A neighbour of j manoeuvring hard (steering around a zone, or faulty itself)
        # is tracked with a lag that the flocking law's stiffness turns into a large
        # error in u'_j: a hole as well. j's own acceleration never causes a hole.
        # i itself counts as manoeuvring for a while after a hard command of its own
        # (``manoeuvre_hold_ticks``): j's tracker of i lags i's velocity jump.
        a_acc = np.concatenate([tr.acc, np.zeros((q, 2))])[order]
        self_busy = np.concatenate([np.zeros(t_owner.size, dtype=bool),
                                    k <= self.own_busy_until])[order]
        hard = (sq_norm(a_acc[member]) > prm.fdi.manoeuvre_mps2**2) | self_busy[member]
        # A neighbour of j whose track is not following it (its smoothed normalised
        # innovation is beyond anything a calm flock gives) carries a velocity error of
        # metres per second, which the consensus term of eq. (5) turns into tens of
        # m/s^2 in u'_j: a hole as well. j's own track is left out of this rule: a
        # faulty j is exactly the robot whose track lags.
        a_nis = np.concatenate([tr.nis, np.zeros(q)])[order]
        hard |= a_nis[member] > prm.fdi.lag_nis
        busy = np.bincount(o_rep[hard], minlength=owners.size) > 0
        u_model[near_flagged | young | busy] = np.nan
        keys = pair_keys(self.ids[a_obs[owners]], a_id[owners])
        return keys, u_model
