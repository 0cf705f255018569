"""When a robot's sensor mode stands down, and which neighbours it must not judge.

Sensor mode (§3.2) reconstructs a neighbour's command from the robot's own tracks, and
those tracks lag every sudden manoeuvre. Isolation (§4) makes exactly such manoeuvres: a
robot that flags a faulty one turns onto a tangent of its danger_zone in one tick, and
the flock rings for seconds after. :class:`StandDown` keeps what a group of robots needs
to know to hold its sensor-mode alarms in those seconds (docs/design.md §5.10):

- the robots its neighbours avoid, as their packets tell (``told``: (robot, reporter,
  flagged) triples), of those the ones the neighbours flagged by their own alarms
  (``heard``) and the ones they avoid on reports (``passed_on``); the robots at least
  ``avoid_quorum`` of them avoid (``told_quorum_keys``: its own stand-down starts), of
  those the ones at least one flagged by its own alarm (``quorum_keys``: it avoids them
  too), and the robots flagged by at least ``unjudged_quorum`` reporters nobody reported
  (``reported_keys``);
- every robot it has suspected so far, by its own alarm or by a quorum
  (``suspected_keys``), and when each robot last had a new suspect;
- when each robot last commanded far from the leader's acceleration or tracked a
  neighbour accelerating far from it (its flock rings), and until which tick its own
  hard command makes its neighbours' tracks of it lag (``busy_until``);
- when each reporter last reported a new flag (it may be steering around a zone).

Keys are ``pair_keys(robot, other)`` (``fdi.core.keyed``), sorted.
"""

from __future__ import annotations

import numpy as np

from fdi.agent.params import FDIParams
from fdi.core.flocking import sq_norm
from fdi.core.keyed import align, contains, key_observer, pair_keys, union_keys
from fdi.core.packets import ROBOT_ID_LIMIT

_EMPTY = np.zeros(0, dtype=np.int64)


def _robot_flagged(triples: np.ndarray) -> np.ndarray:
    """``pair_keys(robot, flagged)`` of (robot, reporter, flagged) triple keys."""
    lim = ROBOT_ID_LIMIT
    return pair_keys(triples // (lim * lim), triples % lim)


def _robot_reporter(triples: np.ndarray) -> np.ndarray:
    """``pair_keys(robot, reporter)`` of (robot, reporter, flagged) triple keys."""
    lim = ROBOT_ID_LIMIT
    return pair_keys(triples // (lim * lim), (triples // lim) % lim)


def _quorum(triples: np.ndarray, quorum: int) -> np.ndarray:
    """The (robot, flagged) pair keys that at least ``quorum`` reporters of ``triples``
    ((robot, reporter, flagged) keys, unique) avoid."""
    uniq, counts = np.unique(_robot_flagged(triples), return_counts=True)
    return uniq[counts >= quorum]


class StandDown:
    """The stand-down bookkeeping of robots ``ids`` (sorted), with ``params``."""

    def __init__(self, ids: np.ndarray, params: FDIParams) -> None:
        self.ids = ids
        self.params = params
        q = ids.size
        self.busy_until = np.full(q, -1, dtype=np.int64)
        self.heard = _EMPTY.copy()
        self.told = _EMPTY.copy()
        self.passed_on = _EMPTY.copy()
        self.passed_hops = _EMPTY.copy()
        self.quorum_hops = _EMPTY.copy()
        self.quorum_keys = _EMPTY.copy()
        self.told_quorum_keys = _EMPTY.copy()
        self.reported_keys = _EMPTY.copy()
        self.suspected_keys = _EMPTY.copy()
        self.rearm_keys = _EMPTY.copy()
        self.reporter_keys = _EMPTY.copy()
        self.reporter_t = np.zeros(0)
        self.last_suspect_t = np.full(q, -np.inf)
        self.last_agitated_t = np.full(q, -np.inf)

    def local_index(self, robot_ids: np.ndarray) -> np.ndarray:
        return self.ids.searchsorted(robot_ids)

    def hear(self, robot: np.ndarray, reporter: np.ndarray, flagged: np.ndarray,
             hops: np.ndarray, t: float) -> None:
        """Packets told ``robot`` (ids) that ``reporter`` avoids ``flagged`` (ids), on its
        own alarm where ``hops`` is 0, on reports ``hops`` robots away elsewhere. Every
        one tells that the reporter may be steering; a quorum needs a report from fewer
        than ``report_hops`` away."""
        keep = (flagged != robot) & (reporter < ROBOT_ID_LIMIT) & (flagged < ROBOT_ID_LIMIT)
        if np.count_nonzero(keep) == 0:
            return
        lim = ROBOT_ID_LIMIT
        triples = (robot[keep] * lim + reporter[keep]) * lim + flagged[keep]
        hops = np.asarray(hops, dtype=np.int64)[keep]
        told = np.unique(triples)
        fresh = told[~contains(self.told, told)]
        if fresh.size:
            who = np.unique(_robot_reporter(fresh))
            keys = np.concatenate([who, self.reporter_keys])  # new first: np.unique
            times = np.concatenate([np.full(who.size, t), self.reporter_t])  # keeps it
            self.reporter_keys, first = np.unique(keys, return_index=True)
            self.reporter_t = times[first]
            self.told = union_keys(self.told, fresh)
            self.told_quorum_keys = _quorum(self.told, self.params.avoid_quorum)
        first_hand = hops == 0
        own = np.unique(triples[first_hand])
        own = own[~contains(self.heard, own)]
        if own.size:
            self.heard = union_keys(self.heard, own)
        changed = self._pass_on(triples[~first_hand], hops[~first_hand])
        if own.size or changed:
            self._recount()

    def _pass_on(self, triples: np.ndarray, hops: np.ndarray) -> bool:
        """Record the latest hop count of each triple avoided on reports; whether any
        changed."""
        if triples.size == 0:
            return False
        order = np.lexsort((hops, triples))
        triples, first = np.unique(triples[order], return_index=True)
        hops = hops[order][first]
        idx, known = align(self.passed_on, triples)
        same = known & (self.passed_hops[idx] == hops) if self.passed_on.size else known
        if same.all():
            return False
        if np.count_nonzero(known) > 0:
            self.passed_hops[idx[known]] = hops[known]
        if np.count_nonzero(~known) > 0:
            keys = np.concatenate([self.passed_on, triples[~known]])
            vals = np.concatenate([self.passed_hops, hops[~known]])
            order = np.argsort(keys, kind="stable")
            self.passed_on, self.passed_hops = keys[order], vals[order]
        return True

    def avoids_on_reports(self, robot: np.ndarray, reporter: np.ndarray, other: np.ndarray
                          ) -> np.ndarray:
        """(m,) bool: whether ``reporter``'s packets told ``robot`` it avoids ``other`` on
        its own neighbours' reports (a row with ``hops`` > 0)."""
        if self.passed_on.size == 0:
            return np.zeros(np.shape(robot), dtype=bool)
        lim = ROBOT_ID_LIMIT
        return contains(self.passed_on,
                        (np.asarray(robot, dtype=np.int64) * lim + reporter) * lim + other)

    def distrust(self, keys: np.ndarray) -> None:
        """Forget what the robots of ``keys`` (``pair_keys(robot, reporter)``) heard from
        those reporters: the robot has flagged the reporter itself since."""
        if keys.size == 0 or (self.heard.size == 0 and self.passed_on.size == 0):
            return
        keys = np.unique(keys)
        gone_heard = contains(keys, _robot_reporter(self.heard))
        gone_passed = contains(keys, _robot_reporter(self.passed_on))
        if np.count_nonzero(gone_heard) > 0 or np.count_nonzero(gone_passed) > 0:
            self.heard = self.heard[~gone_heard]
            self.passed_on = self.passed_on[~gone_passed]
            self.passed_hops = self.passed_hops[~gone_passed]
            self._recount()

    def _recount(self) -> None:
        """The quorums of what was heard, and how many robots away each is from the
        nearest own alarm it rests on."""
        reports = np.concatenate([self.heard, self.passed_on])
        hops = np.concatenate([np.zeros(self.heard.size, dtype=np.int64), self.passed_hops])
        order = np.lexsort((hops, reports))
        reports, first = np.unique(reports[order], return_index=True)
        hops = hops[order][first]
        # Per (robot, flagged): its reporters and the least hop count among them. The
        # triples are in (robot, reporter, flagged) order, so (robot, flagged) is sorted
        # again, by hops within each, before its blocks are read.
        pairs = _robot_flagged(reports)
        order = np.lexsort((hops, pairs))
        pairs, hops = pairs[order], hops[order]
        uniq, start, counts = np.unique(pairs, return_index=True, return_counts=True)
        nearest = hops[start]
        ok = (counts >= self.params.avoid_quorum) & (nearest < self.params.report_hops)
        self.quorum_keys = uniq[ok]
        self.quorum_hops = nearest[ok] + 1
        # Reports from a reporter that is itself reported do not count here: a faulty
        # robot's own FDI flags healthy robots.
        own = _robot_flagged(self.heard)
        sound = ~contains(np.unique(own), _robot_reporter(self.heard))
        ok_r, n_ok = np.unique(own[sound], return_counts=True)
        self.reported_keys = ok_r[n_ok >= self.params.unjudged_quorum]

    def hops_of(self, keys: np.ndarray) -> np.ndarray:
        """(m,) int: per key of ``keys``, how many robots away the nearest own alarm of its
        quorum is (1: a neighbour's); 1 for a key without a quorum (a robot avoided on
        one report, docs/design.md §7.12)."""
        idx, known = align(self.quorum_keys, keys)
        return np.where(known, self.quorum_hops[idx] if self.quorum_keys.size else 0, 1)

    def new_suspects(self, suspect_keys: np.ndarray) -> np.ndarray:
        """Record ``suspect_keys`` (the robot's own flags and quorum flags on its tracks)
        and return those not suspected before."""
        new = suspect_keys[~contains(self.suspected_keys, suspect_keys)]
        self.suspected_keys = union_keys(self.suspected_keys, suspect_keys)
        return new

    def rearm_on(self, suspect_keys: np.ndarray, t: float) -> None:
        """Start the stand-down of every robot with a suspect (tracked, or a quorum flag
        beyond its sensing range) or with a robot a quorum of its neighbours avoids, not
        counted before."""
        seen = union_keys(union_keys(suspect_keys, self.quorum_keys), self.told_quorum_keys)
        new = seen[~contains(self.rearm_keys, seen)]
        if new.size:
            self.rearm_keys = union_keys(self.rearm_keys, new)
            self.last_suspect_t[self.local_index(key_observer(new))] = t

    def note_commands(self, k: int, t: float, u: np.ndarray, a_leader: np.ndarray | float
                      ) -> None:
        """The robots' own commands ``u`` (q, 2) at tick ``k``; ``a_leader`` is the
        leader's acceleration (m/s^2)."""
        hard_sq = self.params.manoeuvre_mps2**2
        hard = sq_norm(u) > hard_sq
        if np.count_nonzero(hard) > 0:
            self.busy_until[hard] = k + self.params.manoeuvre_hold_ticks
        agitated = sq_norm(u - a_leader) > hard_sq
        if np.count_nonzero(agitated) > 0:
            self.last_agitated_t[agitated] = t

    def note_ringing(self, t: float, observer: np.ndarray, acc: np.ndarray,
                     near: np.ndarray, nis: np.ndarray, a_leader: np.ndarray | float) -> None:
        """The tracks of this tick: ``observer`` (local index), estimated acceleration
        ``acc`` (m, 2), whether the target is within r (``near``) and the smoothed NIS.
        A robot with a near track, not lost, accelerating more than ``ringing_mps2`` from
        the leader's acceleration is in a ringing flock at ``t``."""
        prm = self.params
        if observer.size == 0 or not np.isfinite(prm.ringing_mps2):
            return
        hard = near & (nis <= prm.lost_nis) & (sq_norm(acc - a_leader) > prm.ringing_mps2**2)
        if np.count_nonzero(hard) > 0:
            self.last_agitated_t[observer[hard]] = t

    def busy(self, k: int) -> np.ndarray:
        """(q,) bool: whose own hard command still makes its neighbours' tracks lag."""
        return k <= self.busy_until

    def sensor_armed(self, keys: np.ndarray, owner_local: np.ndarray, t: float,
                     lost: np.ndarray) -> np.ndarray:
        """(m,) bool: links ``keys`` (owned by local robots ``owner_local``) whose
        sensor-mode alarms count at time ``t``. ``lost``: links whose own track has lost
        the neighbour (they stay armed)."""
        prm = self.params
        if self.reporter_keys.size:
            rows, known = align(self.reporter_keys, keys)
            steering = known & (t - self.reporter_t[rows] < prm.sensor_rearm_s)
        else:
            steering = np.zeros(keys.size, dtype=bool)
        calm = t - np.maximum(self.last_suspect_t, self.last_agitated_t)[owner_local]
        return (t >= prm.sensor_arm_after_s) & (
            ((calm >= prm.sensor_rearm_s) & ~steering) | lost)
