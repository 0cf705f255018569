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
from fdi.core.kernels import compiled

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
    keep_side_deg : float
        A robot whose velocity is within this of an edge of the blocked sector keeps to
        that edge (degrees), 10.
    margin : float
        Added to r_d for the tangents (m), 0.2: the error of the reading the zone is
        placed from.
    separation : float
        While a robot has a flagged robot in its table, its command keeps it at least this
        far from every other robot (m), 4 (``fdi.core.barrier``); 0 turns the filter off.
    squeezed_separation, squeezed_radius : float
        Where a robot's command cannot keep ``separation`` from every neighbour and
        ``steer_radius`` from every flagged robot at once, the filter tries these
        clearances instead (m; each at most its first one), 3.6 and 5.6: the
        safe-isolation limits d / 2 and r_d - 0.5 with 0.1 m to spare. Where these
        cannot all be met either, the command of least violation of them is kept.
    barrier_rate : float
        The barrier's rate (1/s), 10: ``h`` may shrink by ``1 - exp(-rate T)`` a tick
        (``fdi.core.barrier.barrier_decay``), how late the filter lets a robot close in.
    closing_mps : float
        The zone of a flagged robot moving at least this fast blocks a heading only
        while the robot closes on it faster than this (m/s), 2: eq. (25)'s cone is the
        collision cone of a robot at rest; one that moves with the flock pushes its
        neighbours off instead (``fdi.core.flocking.repulsion_terms``), and the barrier
        keeps them clear of it.
    report_age_s : float
        A flagged robot's velocity in the table is the one its latest packet reported, if
        that packet is at most this old (s), 0.1; its track's otherwise (the track lags a
        stop by ~0.5 s).
    track_agree_mps : float
        Where a recent report and a flagged robot's track agree within this (m/s), the
        track places its zone, the reading elsewhere (§7.6), 1.
    """

    r_d: float = 6.0
    r_s: float = 8.4
    flocked_tol: float = 0.5
    hold_deg: float = 2.0
    keep_side_deg: float = 10.0
    margin: float = 0.2
    separation: float = 4.0
    squeezed_separation: float = 3.6
    squeezed_radius: float = 5.6
    barrier_rate: float = 10.0
    closing_mps: float = 2.0
    report_age_s: float = 0.1
    track_agree_mps: float = 1.0

    @property
    def steer_radius(self) -> float:
        """The radius the tangents of eqs. (25)-(29) are drawn to: r_d + margin."""
        return self.r_d + self.margin

    @property
    def table_radius(self) -> float:
        """Flagged robots within this are kept in a robot's table: their cones can join a
        blocked sector whose nearest zone lies within r_s (r_s + steer_radius)."""
        return self.r_s + self.steer_radius

    def __post_init__(self) -> None:
        if not (0.0 < self.r_d < self.r_s):
            raise ValueError(f"need 0 < r_d < r_s, got r_d={self.r_d}, r_s={self.r_s}")
        if not self.flocked_tol >= 0.0:
            raise ValueError(f"need flocked_tol >= 0, got {self.flocked_tol}")
        if not 0.0 <= self.margin < self.r_s - self.r_d:
            raise ValueError(f"need 0 <= margin < r_s - r_d, got {self.margin}")
        if not 0.0 <= self.hold_deg < 45.0:
            raise ValueError(f"need 0 <= hold_deg < 45, got {self.hold_deg}")
        for name in ("closing_mps", "report_age_s", "track_agree_mps", "squeezed_separation",
                     "squeezed_radius"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"need {name} >= 0, got {getattr(self, name)}")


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


def arctan2(y: FloatArray, x: FloatArray) -> FloatArray:
    """``np.arctan2(y, x)`` (rad) for 1-D float arrays with the C library's ``atan2``
    bits: numpy's SIMD version (AVX-512) differs from it in the last bit, and the
    compiled isolating command (``robot_command_isolating``) calls the C library, so a
    build with kernels and one without give the same numbers (docs/design.md §9.8). The
    kernel ``libm_angles`` where built, ``math.atan2`` per element otherwise."""
    y, x = np.asarray(y, dtype=float), np.asarray(x, dtype=float)
    if compiled is None:
        return np.array([math.atan2(b, a) for b, a in zip(y.tolist(), x.tolist(), strict=True)],
                        dtype=float)
    out = np.empty(y.shape)
    compiled.libm_angles(0, y, x, out)
    return out


def arcsin(s: FloatArray) -> FloatArray:
    """``np.arcsin(s)`` (rad) for a 1-D float array with the C library's ``asin`` bits
    (as :func:`arctan2`); NaN outside [-1, 1], as numpy."""
    s = np.asarray(s, dtype=float)
    if compiled is None:
        return np.array([math.asin(v) if -1.0 <= v <= 1.0 else math.nan for v in s.tolist()],
                        dtype=float)
    out = np.empty(s.shape)
    compiled.libm_angles(1, s, s, out)
    return out


def _wrap(angle: FloatArray) -> FloatArray:
    """Angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def blocked_sector(owner: IntArray, w: FloatArray, dp: FloatArray, n_owners: int,
                   params: IsolationParams, v_f: FloatArray | None = None
                   ) -> tuple[BoolArray, FloatArray, FloatArray]:
    """The sector of headings blocked by danger_zones that contains heading ``w``.

    Each flagged robot's zone (radius ``steer_radius``) blocks the headings between its
    tangents, ``[c - alpha, c + alpha]`` around the bearing c of ``dp`` (eq. 25's cone).
    Where the cones of several zones overlap, they block one sector together: the union of
    the cones connected to those that contain ``w`` (widened by ``hold_deg``). The sector
    counts (eq. 25 holds) when one of its zones lies within r_s (eqs. 27/29). With the
    flagged robots' velocities ``v_f``, the zone of a robot moving at ``closing_mps`` or
    more takes part only while ``w`` closes on it faster than that.

    Parameters
    ----------
    owner : (f,) int array
        Whose flagged robot each row is.
    w : (n_owners, 2) array
        The heading tested (the velocity the flocking command would give).
    dp : (f, 2) array
        Vector from the owner to the flagged robot (m).
    n_owners : int
        Number of owners.
    params : IsolationParams
        Zone radius, hold band, r_s and the closing speed.
    v_f : (f, 2) array, optional
        The flagged robots' velocities (m/s); None: at rest.

    Returns
    -------
    active : (n_owners,) bool
        ``w`` points into a sector with a zone within r_s.
    lo, hi : (n_owners,) float arrays
        The sector's edges as angles relative to ``w`` (rad, ``lo <= 0 <= hi``): ``w``
        rotated by ``hi`` is the left (counter-clockwise, dt_1) edge, by ``lo`` the right
        (dt_2) edge. Meaningful where active.
    """
    phi_w = arctan2(w[:, 1], w[:, 0])
    dist = _norm(dp)
    half = arcsin(np.minimum(params.steer_radius / np.where(dist > 0.0, dist, 1.0), 1.0))
    c = _wrap(arctan2(dp[:, 1], dp[:, 0]) - phi_w[owner])
    hold = math.radians(params.hold_deg)
    ok = (dist > 0.0) & (_norm(w)[owner] > 0.0)
    if v_f is not None:
        rel = w[owner] - v_f
        closing = (rel[:, 0] * dp[:, 0] + rel[:, 1] * dp[:, 1]) / np.where(dist > 0.0, dist, 1.0)
        moving = sq_norm(v_f) >= params.closing_mps**2
        ok &= ~moving | (closing > params.closing_mps)
    start, end = c - half, c + half
    seed = ok & (start - hold < 0.0) & (end + hold > 0.0)
    lo = np.zeros(n_owners)
    hi = np.zeros(n_owners)
    np.minimum.at(lo, owner[seed], start[seed])
    np.maximum.at(hi, owner[seed], end[seed])
    inside = seed
    has_seed = np.zeros(n_owners, dtype=bool)
    has_seed[owner[seed]] = True
    for _ in range(int(np.count_nonzero(ok))):  # each pass adds every cone touching the sector
        inside = ok & has_seed[owner] & (start <= hi[owner]) & (end >= lo[owner])
        new_lo, new_hi = lo.copy(), hi.copy()
        np.minimum.at(new_lo, owner[inside], start[inside])
        np.maximum.at(new_hi, owner[inside], end[inside])
        if np.count_nonzero(new_lo != lo) == 0 and np.count_nonzero(new_hi != hi) == 0:
            break
        lo, hi = new_lo, new_hi
    near = inside & (dist <= params.r_s)
    active = np.zeros(n_owners, dtype=bool)
    active[owner[near]] = True
    return active, lo, hi


def _rotate(w: FloatArray, angle: FloatArray) -> FloatArray:
    """Unit vectors of ``w`` rotated by ``angle`` (rad); 0 where ``w`` is 0."""
    unit = _unit(w, _norm(w))
    c, s_ = np.cos(angle), np.sin(angle)
    return np.stack([c * unit[:, 0] - s_ * unit[:, 1], s_ * unit[:, 0] + c * unit[:, 1]], 1)


def isolation_velocity(
    owner: IntArray,
    p_i: FloatArray,
    v_i: FloatArray,
    p_f: FloatArray,
    p_gamma: FloatArray,
    flocked: BoolArray,
    n_owners: int,
    params: IsolationParams,
    speed: FloatArray | None = None,
    v_side: FloatArray | None = None,
    v_f: FloatArray | None = None,
) -> tuple[BoolArray, FloatArray]:
    """The velocity override of eqs. (25)-(29) for ``n_owners`` healthy robots.

    ``owner`` (f,) says whose flagged robot each row is, ``p_i``/``v_i`` (n_owners, 2) the
    owners' positions and the velocity tested, ``p_f`` (f, 2) the flagged robots'
    positions as the owner knows them, ``p_gamma`` (2,) the leader's position,
    ``flocked`` (n_owners,) from ``is_flocked``, ``speed`` (n_owners,) the speed the
    override keeps (``|v_i|`` if None), ``v_f`` (f, 2) the flagged robots' velocities
    (``blocked_sector``; None: at rest).

    Returns ``active`` (n_owners,): v_i points into the sector blocked by the danger_zones
    within r_s (eq. 25, ``blocked_sector``), and ``v_new`` (n_owners, 2), the overriding
    velocity where active and ``v_i`` elsewhere.

    The readings of eqs. (25)-(29) (docs/design.md §7.1-7.2):

    * Norms are Euclidean, so ``|v_new| = speed`` and the test is ``|dp| <= r_s``.
    * Flocked (§4.2, eq. 27): the sector's edge on v's side of its bisector, the left
      (dt_1) edge on a tie. With one zone the bisector is dp: eq. (27)'s
      ``det[dp, v] > 0`` takes dt_1.
    * Not flocked (§4.1): the leader is the reference. If ``d_gamma`` lies in the sector
      (leader behind the zones, Z_1, eq. 26), the edge on the leader's side; otherwise
      (Z_2, eq. 28) towards the leader, eq. (29) with ``p_gamma - p_i``, a direction
      outside the sector. A robot on the leader uses the flocked rule.
    * Several zones: their overlapping cones block one sector together, so the robot
      steers around the whole group instead of from the tangent of one zone into
      another.
    * Degenerate input: zero velocity or ``dp = 0`` give no override; inside a zone the
      cone is the half-plane towards it. No NaN arises.
    """
    owner = np.asarray(owner, dtype=np.intp).reshape(-1)
    p_i = np.asarray(p_i, dtype=float).reshape(-1, 2)
    v_i = np.asarray(v_i, dtype=float).reshape(-1, 2)
    p_f = np.asarray(p_f, dtype=float).reshape(-1, 2)
    p_gamma = np.asarray(p_gamma, dtype=float).reshape(2)
    flocked = np.asarray(flocked, dtype=bool).reshape(-1)
    v_new = v_i.copy()
    if owner.size == 0:
        return np.zeros(n_owners, dtype=bool), v_new

    dp = p_f - p_i[owner]  # vector to the faulty robot (Fig. 2)
    active, lo, hi = blocked_sector(owner, v_i, dp, n_owners, params, v_f)
    q = active.nonzero()[0]
    if q.size == 0:
        return active, v_new
    lo, hi, w = lo[q], hi[q], v_i[q]
    mid = 0.5 * (lo + hi)
    d_gamma = p_gamma[None, :] - p_i[q]
    a_gamma = _wrap(arctan2(d_gamma[:, 1], d_gamma[:, 0]) - arctan2(w[:, 1], w[:, 0]))
    has_gamma = _norm(d_gamma) > 0.0
    behind = has_gamma & (lo < a_gamma) & (a_gamma < hi)  # Z_1 (eq. 26)
    to_leader = ~flocked[q] & ~behind & has_gamma  # Z_2 (eqs. 28-29)
    leader_left = a_gamma >= mid
    vs = v_i[q] if v_side is None else np.asarray(v_side, dtype=float)[q]
    a_v = _wrap(arctan2(vs[:, 1], vs[:, 0]) - arctan2(w[:, 1], w[:, 0]))
    rule = np.where(~flocked[q] & behind, leader_left, a_v >= mid)
    keep_side = math.radians(params.keep_side_deg)
    on_left, on_right = np.abs(a_v - hi) <= keep_side, np.abs(a_v - lo) <= keep_side
    left = np.where(on_left, True, np.where(on_right, False, rule))
    edge = _rotate(w, np.where(left, hi, lo))
    direction = np.where(to_leader[:, None], _unit(d_gamma, _norm(d_gamma)), edge)
    keep = _norm(w) if speed is None else np.asarray(speed, dtype=float)[q]
    v_new[q] = keep[:, None] * direction
    return active, v_new


def command_for_velocity(v_new: FloatArray, v_i: FloatArray, dt: float) -> FloatArray:
    """The acceleration that reaches ``v_new`` from ``v_i`` in one step: ``(v_new - v_i)/dt``."""
    return (np.asarray(v_new, dtype=float) - np.asarray(v_i, dtype=float)) / dt
