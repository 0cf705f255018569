"""Safety of a run: how close robots came, and whether the flock re-formed.

Isolation (§4) must keep healthy robots out of a faulty robot's danger_zone without making
them collide with each other or trapping them. These functions read a run's trajectories
(``(K, n, 2)`` positions and velocities, one row per tick) and its alarms, and report:

- the closest approach between two healthy robots;
- the closest approach of a healthy robot to a faulty one after that healthy robot's own
  first alarm on it (what its isolation is responsible for), and after the faulty robot's
  first detection by anyone;
- how far a healthy robot closed in on a faulty one after its own alarm below where the
  alarm found it (an alarm raised already inside the clearance is a late detection; a
  robot that gets closer after it is an isolation that failed);
- the time from a reference instant (the last fault onset or detection) until the healthy
  robots' velocity spread is back under a level for good;
- the healthy robots' speeds at the end.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_CHUNK_PAIRS = 4_000_000  # (ticks x pairs) evaluated at once


@dataclass(frozen=True)
class Approach:
    """A closest approach: ``distance_m`` between robots ``a`` and ``b`` at time ``t_s``
    (``inf`` and ``None`` when no pair was ever watched)."""

    distance_m: float
    t_s: float | None = None
    a: int | None = None
    b: int | None = None


@dataclass(frozen=True)
class SafetyReport:
    """Safety figures of one run.

    Attributes
    ----------
    healthy : Approach
        Closest approach between two healthy robots from ``since_s`` on (m).
    faulty_after_own_alarm : Approach
        Closest approach of a healthy robot ``a`` to a faulty robot ``b`` after ``a``'s
        own first alarm on ``b`` (m).
    faulty_after_detection : Approach
        Closest approach of any healthy robot to a faulty robot after that faulty robot's
        first alarm by any healthy robot (m).
    closing_after_own_alarm_m : float
        The most a healthy robot came closer to a faulty robot after its own first alarm
        on it than the lesser of ``clearance_m`` and its distance at that alarm (m); 0
        when every robot kept at least that far (:func:`closing_after`).
    spread_recovery_s : float | None
        Seconds from ``since_s`` until the healthy velocity spread (largest distance of a
        velocity from the mean, m/s) stays under ``spread_level`` to the end; 0 if it
        never exceeds it, None if it is above it at the end.
    final_speeds_mps : tuple[float, ...]
        Each healthy robot's speed at the last tick (m/s), in id order.
    final_speed_error : float
        Largest relative deviation of a healthy robot's final speed from
        ``leader_speed`` (nan without a leader speed).
    """

    healthy: Approach
    faulty_after_own_alarm: Approach
    faulty_after_detection: Approach
    closing_after_own_alarm_m: float
    spread_recovery_s: float | None
    final_speeds_mps: tuple[float, ...]
    final_speed_error: float


def closest_pair(t: np.ndarray, p: np.ndarray, members: np.ndarray, since_s: float = -np.inf
                 ) -> Approach:
    """Closest approach between any two robots of ``members`` (ids) over the ticks with
    ``t >= since_s``; ``p`` is ``(K, n, 2)``."""
    members = np.asarray(members, dtype=np.intp)
    rows = np.flatnonzero(np.asarray(t) >= since_s)
    if members.size < 2 or rows.size == 0:
        return Approach(float("inf"))
    a, b = np.triu_indices(members.size, k=1)
    return _closest(t, p, rows, members[a], members[b])


def closest_after(t: np.ndarray, p: np.ndarray, a: np.ndarray, b: np.ndarray,
                  start_s: np.ndarray) -> Approach:
    """Closest approach over pairs ``(a[m], b[m])``, each from its own ``start_s[m]`` on."""
    a = np.asarray(a, dtype=np.intp)
    b = np.asarray(b, dtype=np.intp)
    start_s = np.asarray(start_s, dtype=float)
    t = np.asarray(t, dtype=float)
    if a.size == 0:
        return Approach(float("inf"))
    first = np.searchsorted(t, start_s, side="left")
    rows = np.flatnonzero(t >= start_s.min())
    if rows.size == 0:
        return Approach(float("inf"))
    return _closest(t, p, rows, a, b, first)


def closing_after(t: np.ndarray, p: np.ndarray, a: np.ndarray, b: np.ndarray,
                  start_s: np.ndarray, clearance_m: float) -> float:
    """For pairs ``(a[m], b[m])`` watched from ``start_s[m]`` on: the largest
    ``min(clearance_m, d_m(start)) - min_{k >= start} d_m(k)`` over the pairs, at least 0,
    where ``d_m(start)`` is the pair's distance at its first tick at or after its start
    (m). 0 when no pair is watched."""
    a = np.asarray(a, dtype=np.intp)
    b = np.asarray(b, dtype=np.intp)
    t = np.asarray(t, dtype=float)
    first = np.searchsorted(t, np.asarray(start_s, dtype=float), side="left")
    watched = first < t.size
    if not watched.any():
        return 0.0
    a, b, first = a[watched], b[watched], first[watched]
    lo = int(first.min())
    d = p[lo:, a] - p[lo:, b]
    dist = np.hypot(d[..., 0], d[..., 1])
    cols = np.arange(a.size)
    at_alarm = dist[first - lo, cols]
    after = np.where(np.arange(lo, t.size)[:, None] >= first[None, :], dist, np.inf)
    shortfall = np.minimum(clearance_m, at_alarm) - after.min(axis=0)
    return float(max(0.0, shortfall.max()))


def _closest(t: np.ndarray, p: np.ndarray, rows: np.ndarray, a: np.ndarray, b: np.ndarray,
             first: np.ndarray | None = None) -> Approach:
    """Smallest ``|p[k, a] - p[k, b]|`` over ticks ``rows`` and pairs (a, b), a pair only
    from tick ``first[pair]`` on."""
    best = (np.inf, None, None, None)
    step = max(1, _CHUNK_PAIRS // max(1, a.size))
    for lo in range(0, rows.size, step):
        ks = rows[lo:lo + step]
        d = p[ks][:, a] - p[ks][:, b]
        dist = np.hypot(d[..., 0], d[..., 1])
        if first is not None:
            dist = np.where(ks[:, None] >= first[None, :], dist, np.inf)
        at = int(np.argmin(dist))
        ki, m = divmod(at, a.size)
        if dist[ki, m] < best[0]:
            best = (float(dist[ki, m]), float(t[ks[ki]]), int(a[m]), int(b[m]))
    if not np.isfinite(best[0]):
        return Approach(float("inf"))
    return Approach(*best)


def first_alarms(alarms: Sequence[tuple[float, int, int]], faulty: Sequence[int],
                 healthy: np.ndarray) -> dict[tuple[int, int], float]:
    """``{(by, on): t}``: each healthy robot's first alarm on each faulty robot, from
    ``(t, by, on)`` alarm records."""
    faulty_set = {int(f) for f in faulty}
    out: dict[tuple[int, int], float] = {}
    for t, by, on in alarms:
        by, on = int(by), int(on)
        if on in faulty_set and healthy[by] and (by, on) not in out:
            out[(by, on)] = float(t)
    return out


def velocity_spread_series(v: np.ndarray, members: np.ndarray) -> np.ndarray:
    """(K,) largest distance of a member's velocity from the members' mean (m/s)."""
    vm = np.asarray(v)[:, np.asarray(members, dtype=np.intp)]
    if vm.shape[1] == 0:
        return np.zeros(vm.shape[0])
    dev = vm - vm.mean(axis=1, keepdims=True)
    return np.hypot(dev[..., 0], dev[..., 1]).max(axis=1)


def recovery_time(t: np.ndarray, spread: np.ndarray, since_s: float, level: float = 1.0
                  ) -> float | None:
    """Seconds from ``since_s`` until ``spread`` stays below ``level`` to the end: 0 if it
    is never at or above it from ``since_s`` on, None if it is at the last tick."""
    t = np.asarray(t, dtype=float)
    after = t >= since_s
    high = np.flatnonzero(after & (np.asarray(spread) >= level))
    if high.size == 0:
        return 0.0
    last = int(high[-1])
    if last + 1 >= t.size:
        return None
    return float(t[last + 1] - since_s)


def safety_report(t: np.ndarray, p: np.ndarray, v: np.ndarray, healthy: np.ndarray,
                  alarms: Sequence[tuple[float, int, int]], since_s: float,
                  leader_speed: float | None = None, spread_level: float = 1.0,
                  clearance_m: float = 5.5) -> SafetyReport:
    """The safety figures of a run.

    Parameters
    ----------
    t : (K,) array
        Time of each tick (s).
    p, v : (K, n, 2) arrays
        True positions (m) and velocities (m/s) at each tick.
    healthy : (n,) bool array
        Robots without an injected fault.
    alarms : sequence of (t, by, on)
        Every alarm of the run: robot ``by`` flagged robot ``on`` at time ``t``.
    since_s : float
        Reference instant (s) for the healthy approach and the spread recovery, e.g. the
        last fault onset or the last detection.
    leader_speed : float, optional
        The virtual leader's speed (m/s), for ``final_speed_error``.
    spread_level : float
        Velocity spread (m/s) the flock must be back under.
    clearance_m : float
        The distance (m) a healthy robot keeps from a faulty robot it has flagged: r_d = 6
        less what it covers before its alarm takes effect, 5.5 (``closing_after``).
    """
    healthy = np.asarray(healthy, dtype=bool)
    ids = np.arange(healthy.size)
    good, bad = ids[healthy], ids[~healthy]
    t = np.asarray(t, dtype=float)
    firsts = first_alarms(alarms, bad.tolist(), healthy)
    if firsts:
        by, on = np.array(list(firsts)).T
        starts = np.array(list(firsts.values()))
        own = closest_after(t, p, by, on, starts)
        closing = closing_after(t, p, by, on, starts, clearance_m)
    else:
        own = Approach(float("inf"))
        closing = 0.0
    detected: dict[int, float] = {}
    for (_, on), ts in firsts.items():
        detected[on] = min(ts, detected.get(on, np.inf))
    if detected:
        f = np.array(list(detected), dtype=np.intp)
        a = np.repeat(good, f.size)
        b = np.tile(f, good.size)
        start = np.tile(np.array([detected[x] for x in f.tolist()]), good.size)
        anyone = closest_after(t, p, a, b, start)
    else:
        anyone = Approach(float("inf"))
    spread = velocity_spread_series(v, good)
    speeds = np.hypot(v[-1, good, 0], v[-1, good, 1]) if t.size else np.zeros(0)
    if leader_speed and speeds.size:
        err = float(np.max(np.abs(speeds - leader_speed)) / leader_speed)
    else:
        err = float("nan")
    return SafetyReport(
        healthy=closest_pair(t, p, good, since_s),
        faulty_after_own_alarm=own,
        faulty_after_detection=anyone,
        closing_after_own_alarm_m=closing,
        spread_recovery_s=recovery_time(t, spread, since_s, spread_level),
        final_speeds_mps=tuple(float(s) for s in speeds),
        final_speed_error=err,
    )
