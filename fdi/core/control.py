"""A robot's complete command: flocking (eqs. 5-7) with isolation (§4, eqs. 25-29).

``robot_command`` is the one function that turns a robot's state and its neighbour table
into its command. The robot itself calls it on the numbers it broadcasts, and a receiver
calls it on the packet (packet mode, §3.1) or on its own estimates (sensor mode, §3.2),
so a healthy robot seen through a perfect packet has a residual of exactly zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from fdi.core.barrier import barrier_decay, barrier_rows, closest_in_halfplanes
from fdi.core.flocking import (
    SCALAR_EXACT,
    SCALAR_MAX_PAIRS,
    FlockParams,
    repulsion_terms,
    sq_norm,
    sum_by_owner,
    table_input,
    table_input_small,
)
from fdi.core.isolation import (
    IsolationParams,
    command_for_velocity,
    is_flocked,
    isolation_velocity,
)
from fdi.core.kernels import compiled


@dataclass(frozen=True)
class ControlParams:
    """The law a robot runs.

    Attributes
    ----------
    flock : FlockParams
        The flocking law (eqs. 4-7).
    isolation : IsolationParams
        The isolation geometry (eqs. 25-29).
    dt : float
        Sample time T (s).
    isolate : bool
        Whether flagged robots are steered around (FDI on).
    """

    flock: FlockParams = field(default_factory=FlockParams)
    isolation: IsolationParams = field(default_factory=IsolationParams)
    dt: float = 0.01
    isolate: bool = True


@dataclass(frozen=True)
class Table:
    """Neighbour tables of several robots ("owners"), sorted by (owner, id).

    ``owner`` (m,) indexes the owners, ``nbr`` (m,) is the neighbour's id, ``p``/``v``
    (m, 2) its state as the owner knows it, ``flagged`` (m,) whether the owner has
    detected it as faulty. Flagged robots leave the alpha-neighbours (§4) but stay in the
    table, because isolation needs their positions.
    """

    owner: np.ndarray
    nbr: np.ndarray
    p: np.ndarray
    v: np.ndarray
    flagged: np.ndarray

    @staticmethod
    def empty() -> Table:
        z = np.zeros(0, dtype=np.intp)
        return Table(z, z.copy(), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=bool))

    def take(self, rows: np.ndarray) -> Table:
        return Table(self.owner[rows], self.nbr[rows], self.p.take(rows, axis=0),
                     self.v.take(rows, axis=0), self.flagged[rows])


def _trig_matches_numpy() -> bool:
    """Whether the C library's sin, cos and fmod give the bits of ``np.sin``, ``np.cos``
    and ``np.mod`` on the angles of eqs. (25)-(29): numpy's own are the C library's
    unless it has SIMD versions, which may differ in the last bit. (The numpy path's
    atan2 and asin are the C library's by construction: ``fdi.core.isolation.arctan2``.)"""
    x = np.linspace(-7.0, 7.0, 1201)
    two_pi = 2.0 * np.pi

    def mod(a: float) -> float:
        r = math.fmod(a, two_pi)
        return r + two_pi if r and r < 0.0 else (r if r else 0.0)

    pairs = ((np.sin(x), [math.sin(v) for v in x.tolist()]),
             (np.cos(x), [math.cos(v) for v in x.tolist()]),
             (np.mod(x, two_pi), [mod(v) for v in x.tolist()]))
    return all(np.array_equal(np.asarray(b).view(np.int64), a.view(np.int64)) for a, b in pairs)


ISOLATING_COMPILED = compiled is not None and SCALAR_EXACT and _trig_matches_numpy()
"""Whether :func:`robot_command` runs its isolating path (a flagged row, isolation on)
as the compiled ``robot_command_isolating``: the numpy path's operations in its order,
the same bits where this holds."""


@lru_cache(maxsize=16)
def isolation_consts(params: ControlParams) -> tuple[float, ...]:
    """The isolating path's constants as ``robot_command_isolating`` takes them: (T,
    flocked_tol, closing_mps, closing_mps^2, steer_radius, hold (rad), r_s, keep_side
    (rad), separation, squeezed radius, squeezed separation, the barrier's decay, r^2),
    each computed as the numpy path computes it."""
    iso = params.isolation
    return (params.dt, iso.flocked_tol, iso.closing_mps, iso.closing_mps**2,
            iso.steer_radius, math.radians(iso.hold_deg), iso.r_s,
            math.radians(iso.keep_side_deg), iso.separation,
            min(iso.squeezed_radius, iso.steer_radius),
            min(iso.squeezed_separation, iso.separation),
            barrier_decay(iso.barrier_rate, params.dt), params.flock.r**2)


def robot_command(
    own_p: np.ndarray,
    own_v: np.ndarray,
    table: Table,
    leader_p: np.ndarray,
    leader_v: np.ndarray,
    params: ControlParams,
) -> np.ndarray:
    """Commands (q, 2) of q robots with states ``own_p``/``own_v`` (q, 2).

    Eq. (7) over the unflagged neighbours within r; for a robot whose velocity points
    into the sector blocked by flagged robots' danger_zones, one of them within the
    security distance, the velocity override of eqs. (25)-(29) expressed as the
    acceleration that reaches it in one step; then, for every robot with a flagged robot
    in its table, the barrier filter ``keep_clear``. ``table.flagged`` marks the robots
    the owner avoids (its own flags and the ones its neighbours reported).
    """
    own_p = np.asarray(own_p, dtype=float).reshape(-1, 2)
    own_v = np.asarray(own_v, dtype=float).reshape(-1, 2)
    q = own_p.shape[0]
    any_flagged = np.count_nonzero(table.flagged) > 0
    if not any_flagged and SCALAR_EXACT and table.owner.size <= SCALAR_MAX_PAIRS:
        return table_input_small(table.owner, table.p, table.v, own_p, own_v, leader_p,
                                  leader_v, params.flock)
    if any_flagged and params.isolate and ISOLATING_COMPILED:
        out = np.empty((q, 2))
        if compiled.robot_command_isolating(table.owner, table.p, table.v, table.flagged,
                                            own_p, own_v, leader_p, leader_v, out,
                                            params.flock.kernel_consts,
                                            isolation_consts(params)):
            return out
    if any_flagged:
        alpha = ~table.flagged
        o = table.owner.compress(alpha)
        # compress/take: row gathers several times faster than [mask] / [idx] on (m, 2).
        p_nbr, v_nbr = table.p.compress(alpha, axis=0), table.v.compress(alpha, axis=0)
    else:
        o, p_nbr, v_nbr = table.owner, table.p, table.v
    dp = p_nbr - own_p.take(o, axis=0)
    if SCALAR_EXACT and o.size <= SCALAR_MAX_PAIRS:
        u = table_input_small(o, p_nbr, v_nbr, own_p, own_v, leader_p, leader_v,
                               params.flock)
    else:
        dv = v_nbr - own_v.take(o, axis=0)
        u = table_input(o, dp, dv, own_p, own_v, leader_p, leader_v, params.flock)
    if not params.isolate or not any_flagged:
        return u
    inside = sq_norm(dp) < params.flock.r**2
    flocked = is_flocked(o[inside], own_v, v_nbr[inside], q, params.isolation)
    f = table.flagged
    # A flagged robot moving with the flock keeps its neighbours off as a neighbour
    # closer than d would, and no longer draws them (docs/design.md §7.15).
    moving = f.copy()
    moving[f] = sq_norm(table.v[f]) >= params.isolation.closing_mps**2
    if np.count_nonzero(moving) > 0:
        o_m = table.owner[moving]
        u = u + sum_by_owner(o_m, repulsion_terms(table.p[moving] - own_p.take(o_m, axis=0),
                                                  params.flock), q)
    # Eq. (25) is tested on the velocity the flocking command is about to give (§7.7);
    # the override keeps the robot's speed, and at least the leader's (§7.11).
    v_flock = own_v + params.dt * u
    speed = np.maximum(np.sqrt(sq_norm(own_v)),
                       np.sqrt(sq_norm(np.asarray(leader_v, dtype=float).reshape(1, 2))))
    active, v_new = isolation_velocity(
        table.owner[f], own_p, v_flock, table.p[f], np.asarray(leader_p, dtype=float),
        flocked, q, params.isolation, speed, own_v, table.v[f],
    )
    if np.count_nonzero(active) > 0:
        u = u.copy()
        u[active] = command_for_velocity(v_new[active], own_v[active], params.dt)
    return keep_clear(u, own_p, own_v, table, params)


def keep_clear(u: np.ndarray, own_p: np.ndarray, own_v: np.ndarray, table: Table,
               params: ControlParams) -> np.ndarray:
    """The barrier filter (``fdi.core.barrier``) on the commands of the robots with a
    flagged robot in their table: they keep at least ``separation`` from every unflagged
    neighbour within r and the steering radius (r_d + margin) from every flagged robot.
    Where those conditions cannot all be met, the robot keeps ``squeezed_separation`` and
    ``squeezed_radius`` instead, or, where these cannot all be met either, the command of
    least largest violation of them."""
    iso = params.isolation
    if iso.separation <= 0.0:
        return u
    q = own_p.shape[0]
    isolating = np.bincount(table.owner[table.flagged], minlength=q) > 0
    dp = own_p.take(table.owner, axis=0) - table.p
    rows = isolating[table.owner] & (table.flagged | (sq_norm(dp) < params.flock.r**2))
    o = table.owner[rows]
    zone = table.flagged[rows]
    dv = own_v.take(o, axis=0) - table.v[rows]
    decay = barrier_decay(iso.barrier_rate, params.dt)
    dp = dp[rows]
    a, b = barrier_rows(dp, dv, np.where(zone, iso.steer_radius, iso.separation), decay,
                        params.dt)
    out, feasible = closest_in_halfplanes(u, o, a, b, q)
    squeezed = ~feasible
    if np.count_nonzero(squeezed) == 0:
        return out
    again = squeezed[o]
    a, b = barrier_rows(dp[again], dv[again],
                        np.where(zone[again], min(iso.squeezed_radius, iso.steer_radius),
                                 min(iso.squeezed_separation, iso.separation)),
                        decay, params.dt)
    tight, _ = closest_in_halfplanes(u, o[again], a, b, q)
    out[squeezed] = tight[squeezed]
    return out
