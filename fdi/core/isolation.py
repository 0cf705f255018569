"""Fault isolation: steering a healthy robot around a faulty robot's dangerous zone (§4).

A healthy robot i that has flagged robot f keeps f out of its alpha-neighbours and, when
its velocity points into f's *dangerous zone* (the disc of radius ``r_d`` around f) while
f is within the security distance ``r_s``, overrides its velocity (eqs. 25-29):

* ``dp = p_f - p_i`` is the vector to the faulty robot, ``dt_1``/``dt_2`` the two tangent
  vectors from i to the dangerous zone, ``d_gamma = p_gamma - p_i`` the vector to the
  leader. With ``det[a, b] = a_x b_y - a_y b_x``, eq. (25) ``det[dt_1, v] < 0 and
  det[dt_2, v] > 0`` says v lies strictly between the tangents, so ``dt_1`` is the
  counter-clockwise (left) tangent, ``dp`` rotated by ``+alpha``, and ``dt_2`` the
  clockwise one, ``alpha = arcsin(r_d / |dp|)``.
* Flocked robots (§4.2) and the leader-behind case of not-yet-flocked robots (§4.1, Z_1,
  eq. 26) turn onto a tangent at unchanged speed (eq. 27); a not-yet-flocked robot whose
  leader is not behind the zone (Z_2, eq. 28) turns towards the leader at unchanged speed
  (eq. 29).

Every rule is elementwise over the rows of flagged robots, then reduced per owner, so an
owner's result is bit-identical whether it is computed alone or in a batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fdi.core.flocking import sq_norm

FloatArray = np.ndarray
IntArray = np.ndarray
BoolArray = np.ndarray


@dataclass(frozen=True)
class IsolationParams:
    """Geometry of the isolation rule (§4, eqs. 25-29); why these values:
    docs/design.md §7.

    Attributes
    ----------
    r_d : float
        The dangerous distance (m), 6 (§5): the radius of the danger_zone around a
        flagged robot.
    r_s : float
        The security distance of eqs. (27)/(29) (m): the override applies while
        ``|dp| <= r_s``. 8.4, the communication range r.
    flocked_tol : float
        "Flocks have been formed" (§4.2) when every neighbour's velocity is within this
        of the robot's own (m/s), 0.5.
    hold_deg : float
        Widening of eq. (25)'s cone when deciding whether the override applies
        (degrees), 2: a robot on a tangent stays on it.
    margin : float
        Added to r_d for the tangents (m), 0.2: the error of the reading the zone is
        placed from.
    """

    r_d: float = 6.0
    r_s: float = 8.4
    flocked_tol: float = 0.5
    hold_deg: float = 2.0
    margin: float = 0.2

    @property
    def steer_radius(self) -> float:
        """The radius the tangents of eqs. (25)-(29) are drawn to: r_d + margin."""
        return self.r_d + self.margin

    def __post_init__(self) -> None:
        if not (0.0 < self.r_d < self.r_s):
            raise ValueError(f"need 0 < r_d < r_s, got r_d={self.r_d}, r_s={self.r_s}")
        if not self.flocked_tol >= 0.0:
            raise ValueError(f"need flocked_tol >= 0, got {self.flocked_tol}")
        if not 0.0 <= self.margin < self.r_s - self.r_d:
            raise ValueError(f"need 0 <= margin < r_s - r_d, got {self.margin}")
        if not 0.0 <= self.hold_deg < 45.0:
            raise ValueError(f"need 0 <= hold_deg < 45, got {self.hold_deg}")


def _det(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise ``det[a, b] = a_x b_y - a_y b_x`` (> 0 when b is counter-clockwise of a)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _norm(z: FloatArray) -> FloatArray:
    return np.sqrt(sq_norm(z))


def _unit(z: FloatArray, n: FloatArray) -> FloatArray:
    """``z / n`` row-wise, 0 where ``n == 0`` (never NaN)."""
    safe = np.where(n > 0.0, n, 1.0)
    return np.where((n > 0.0)[:, None], z / safe[:, None], 0.0)


def _between_tangents(dt_1: FloatArray, dt_2: FloatArray, w: FloatArray) -> BoolArray:
    """Eq. (25): w points strictly between the tangents ``dt_1`` and ``dt_2``."""
    return (_det(dt_1, w) < 0.0) & (_det(dt_2, w) > 0.0)


def tangents(dp: FloatArray, r_d: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unit tangent vectors ``dt_1`` (left), ``dt_2`` (right) to the danger_zone, and ``|dp|``.

    ``dt_1 = R(+alpha) dp/|dp|``, ``dt_2 = R(-alpha) dp/|dp|`` with ``sin alpha = r_d/|dp|``
    (Fig. 2). Inside the zone (``|dp| <= r_d``) no tangent exists; we take the limit
    ``alpha = 90 deg`` (tangents perpendicular to dp, eq. 25 becomes "v has a component
    towards the faulty robot"). Where ``dp = 0`` both are 0, so eq. (25) never holds.
    """
    dist = _norm(dp)
    u = _unit(dp, dist)
    sin_a = np.minimum(r_d / np.where(dist > 0.0, dist, 1.0), 1.0)
    cos_a = np.sqrt(1.0 - sin_a * sin_a)
    perp = np.stack([-u[:, 1], u[:, 0]], axis=1)  # u rotated by +90 deg
    dt_1 = cos_a[:, None] * u + sin_a[:, None] * perp
    dt_2 = cos_a[:, None] * u - sin_a[:, None] * perp
    return dt_1, dt_2, dist


def is_flocked(
    owner: IntArray,
    v_owner: FloatArray,
    v_nbr: FloatArray,
    n_owners: int,
    params: IsolationParams,
) -> BoolArray:
    """(n_owners,) bool: whether each owner "has formed flocks" (§4.2).

    ``owner`` (m,) indexes 0..n_owners-1, ``v_owner`` (n_owners, 2) the owners' velocities,
    ``v_nbr`` (m, 2) the velocities of their (unflagged, within r) neighbours. Owner q is
    flocked when every neighbour's velocity is within ``params.flocked_tol`` (Euclidean) of
    ``v_owner[q]`` ("the same velocity as all its neighbours"). An owner with no neighbours
    is *not* flocked: a lone robot belongs to no flock, and its goal is the leader, so it
    follows the leader rule of §4.1. A NaN velocity counts as a mismatch.
    """
    owner = np.asarray(owner, dtype=np.intp).reshape(-1)
    v_owner = np.asarray(v_owner, dtype=float).reshape(-1, 2)
    v_nbr = np.asarray(v_nbr, dtype=float).reshape(-1, 2)
    spread = _norm(v_nbr - v_owner[owner])
    mismatch = ~(spread <= params.flocked_tol)
    n_nbr = np.bincount(owner, minlength=n_owners)
    n_mismatch = np.bincount(owner[mismatch], minlength=n_owners)
    return (n_nbr > 0) & (n_mismatch == 0)


def isolation_velocity(
    owner: IntArray,
    p_i: FloatArray,
    v_i: FloatArray,
    p_f: FloatArray,
    p_gamma: FloatArray,
    flocked: BoolArray,
    n_owners: int,
    params: IsolationParams,
) -> tuple[BoolArray, FloatArray]:
    """The velocity override of eqs. (25)-(29) for ``n_owners`` healthy robots.

    ``owner`` (f,) says whose flagged robot each row is, ``p_i``/``v_i`` (n_owners, 2) the
    owners' states, ``p_f`` (f, 2) the flagged robots' positions as the owner knows them,
    ``p_gamma`` (2,) the leader's position, ``flocked`` (n_owners,) from ``is_flocked``.

    Returns ``active`` (n_owners,): some danger_zone lies ahead, i.e. v_i is strictly
    between its tangents (eq. 25) and ``|dp| <= r_s`` (the condition of eqs. 27/29), and
    ``v_new`` (n_owners, 2), the overriding velocity where active and ``v_i`` elsewhere.

    Choices where the paper is ambiguous:

    * Norms: eqs. (27)/(29) write ``||.||_sigma``; the sigma-norm (eq. 4) is not
      homogeneous, so ``||v||_sigma dt/||dt||_sigma`` would not keep the speed. We read
      them as Euclidean norms, so ``|v_new| = |v_i|`` and the test is ``|dp| <= r_s``.
    * Flocked (§4.2, eq. 27): the tangent on v's side of dp, ``dt_1`` if
      ``det[dp, v] > 0``, ``dt_2`` if ``< 0``; head-on (``det[dp, v] == 0``, which eq. 27
      leaves open) turns onto ``dt_1`` (left).
    * Not flocked (§4.1): the leader is the reference. If ``d_gamma`` lies between the
      tangents (leader behind the zone, Z_1: eq. 26 and its mirror image), the robot takes
      the tangent on the leader's side, ``dt_1`` if ``det[dp, d_gamma] > 0`` (eq. 26), else
      ``dt_2`` ("the least deviation possible from the leader"); the literal v-conditions
      of eq. 27 would make the leader irrelevant. On a tie (``det[dp, d_gamma] == 0``) it
      falls back to the flocked choice. Otherwise (Z_2; eq. 28 as printed describes a
      region behind the robot, we take it as "d_gamma not between the tangents") the
      robot turns towards the leader at unchanged speed, eq. (29) with ``p_gamma - p_i``
      (the printed ``p_i - p_gamma`` points away from the leader, against the text "turn
      ... to the leader's orientation"). That direction is outside the tangent cone, so
      the ray misses the zone. If the robot sits on the leader (``d_gamma = 0``) it uses
      the flocked choice.
    * Several flagged robots ahead of one owner: the nearest (smallest ``|dp|``; exact
      ties broken by the smaller ``dp`` x, then y, so the result does not depend on row
      order) sets the override; the paper treats a single faulty robot.
    * Degenerate input: zero velocity or ``dp = 0`` fail the strict inequalities of
      eq. (25) and give no override; inside the zone the tangents are perpendicular to dp
      (see ``tangents``); ``f = 0`` gives no override. No NaN arises from these.

    Every new velocity lies on a tangent line of the zone or outside the tangent cone, so a
    robot outside the zone that re-applies the override each step never enters it.
    """
    owner = np.asarray(owner, dtype=np.intp).reshape(-1)
    p_i = np.asarray(p_i, dtype=float).reshape(-1, 2)
    v_i = np.asarray(v_i, dtype=float).reshape(-1, 2)
    p_f = np.asarray(p_f, dtype=float).reshape(-1, 2)
    p_gamma = np.asarray(p_gamma, dtype=float).reshape(2)
    flocked = np.asarray(flocked, dtype=bool).reshape(-1)

    active = np.zeros(n_owners, dtype=bool)
    v_new = v_i.copy()
    if owner.size == 0:
        return active, v_new

    v = v_i[owner]
    dp = p_f - p_i[owner]  # vector to the faulty robot (Fig. 2)
    dt_1, dt_2, dist = tangents(dp, params.steer_radius)
    c, s_ = math.cos(math.radians(params.hold_deg)), math.sin(math.radians(params.hold_deg))
    wide_1 = np.stack([c * dt_1[:, 0] - s_ * dt_1[:, 1], s_ * dt_1[:, 0] + c * dt_1[:, 1]], 1)
    wide_2 = np.stack([c * dt_2[:, 0] + s_ * dt_2[:, 1], -s_ * dt_2[:, 0] + c * dt_2[:, 1]], 1)
    # eq. (25) with the hold band, and r_s
    ahead = _between_tangents(wide_1, wide_2, v) & (dist <= params.r_s)
    rows = np.flatnonzero(ahead)
    if rows.size == 0:
        return active, v_new

    # nearest danger_zone ahead per owner: sort by (owner, |dp|, dp_x, dp_y), keep the first
    order = rows[np.lexsort((dp[rows, 1], dp[rows, 0], dist[rows], owner[rows]))]
    first = np.r_[True, owner[order][1:] != owner[order][:-1]]
    sel = order[first]
    q = owner[sel]

    v, dp, dt_1, dt_2 = v[sel], dp[sel], dt_1[sel], dt_2[sel]
    speed = _norm(v)[:, None]
    # eq. (27): the tangent on v's side of dp (head-on -> dt_1)
    v_side_left = _det(dp, v) >= 0.0

    d_gamma = p_gamma[None, :] - p_i[q]  # vector to the leader
    leader_side = _det(dp, d_gamma)
    behind = _between_tangents(dt_1, dt_2, d_gamma)  # Z_1 (eq. 26 and its mirror)
    to_leader = ~flocked[q] & ~behind & (_norm(d_gamma) > 0.0)  # Z_2 (eq. 28)
    left = np.where(~flocked[q] & behind & (leader_side != 0.0), leader_side > 0.0,
                    v_side_left)
    tangent = np.where(left[:, None], dt_1, dt_2)
    # eq. (29) toward the leader, else eq. (27) along the tangent, both at speed |v_i|
    direction = np.where(to_leader[:, None], _unit(d_gamma, _norm(d_gamma)), tangent)

    direction = _clear_of_other_zones(q, direction, v_i, p_i, p_f, owner, dist, d_gamma,
                                      flocked, params)
    active[q] = True
    v_new[q] = speed * direction
    return active, v_new


def _clear_of_other_zones(q: IntArray, direction: FloatArray, v_i: FloatArray,
                          p_i: FloatArray, p_f: FloatArray, owner: IntArray,
                          dist: FloatArray, d_gamma: FloatArray, flocked: BoolArray,
                          params: IsolationParams) -> FloatArray:
    """Where two dangerous zones lie close together (two robots stopped side by side),
    the tangent of the nearest one can point into the other, and re-choosing every tick
    makes the robot chatter between the two and drift into both. The paper treats one
    zone; with several within r_s we keep the chosen direction if it is clear of every
    zone's tangent cone, else take, among all those zones' tangents, a clear one closest
    to the reference (the leader when not flocked, the velocity when flocked). If no
    tangent is clear the original choice stands."""
    near = np.flatnonzero(dist <= params.r_s)
    if near.size == 0:
        return direction
    slot = np.full(v_i.shape[0], -1)
    slot[q] = np.arange(q.size)
    near = near[slot[owner[near]] >= 0]
    counts = np.bincount(owner[near], minlength=v_i.shape[0])
    multi = np.flatnonzero(counts[q] >= 2)
    if multi.size == 0:
        return direction
    direction = direction.copy()
    for m in multi:  # owners with two or more zones near: rare, a handful per run
        o = q[m]
        rows = near[owner[near] == o]
        dp = p_f[rows] - p_i[o]
        t1, t2, _ = tangents(dp, params.steer_radius)

        def clear(w: FloatArray, t1: FloatArray = t1, t2: FloatArray = t2) -> FloatArray:
            return ~_between_tangents(t1[None], t2[None], w[:, None]).any(axis=1)

        if clear(direction[m:m + 1])[0]:
            continue
        cand = np.concatenate([t1, t2])
        free = clear(cand)
        if not free.any():
            continue
        ref = d_gamma[m] if not flocked[o] and _norm(d_gamma[m:m + 1])[0] > 0 else v_i[o]
        score = cand[free] @ ref
        direction[m] = cand[free][int(np.argmax(score))]
    return direction


def command_for_velocity(v_new: FloatArray, v_i: FloatArray, dt: float) -> FloatArray:
    """The acceleration that reaches ``v_new`` from ``v_i`` in one step: ``(v_new - v_i)/dt``."""
    return (np.asarray(v_new, dtype=float) - np.asarray(v_i, dtype=float)) / dt
