"""Unknown-input observers (UIO): the distributed baseline ``uio`` of the paper's Figs. 5-6.

The paper compares its scheme with "a scheme based on the unknown input observer ...
each robot has one observer corresponding to a neighbour" (its ref. [13], likely Shames,
Teixeira, Sandberg and Johansson, "Distributed fault detection for interconnected
second-order systems", Automatica 2011). This module has the observer from its
equations (Chen and Patton, *Robust Model-Based Fault Diagnosis*, 1999, ch. 3) for any
small linear system, and :class:`FlockUIOBank`, the same observer for every
(robot, neighbour) pair of a flock, vectorised.

The discrete-time system with unknown input ``d`` and fault ``f``::

    x(k+1) = A x(k) + B u(k) + E d(k) + B_f f(k),      y(k) = C x(k)

and the full-order UIO::

    z(k+1) = F z(k) + T B u(k) + K y(k),      x^(k) = z(k) + H y(k)
    H = E (C E)^+,   T = I - H C,   A1 = T A,   F = A1 - K1 C,   K = K1 + F H

It exists when rank(C E) = rank(E) (then (H C - I) E = 0) and F is stable; its error
``e = x - x^`` obeys ``e(k+1) = F e(k) + T B_f f(k)``: ``d`` is decoupled, and the
residual ``r = y - C x^`` is zero without a fault once ``e`` has died out. A fault is
visible only where ``T B_f != 0``, i.e. rank(C [E, B_f]) > rank(C E).

**The pitfall.** For robot i watching neighbour j, everything i does not see of j's
neighbourhood (the robots two hops away) enters j's acceleration: modelled as an
unknown input through B (``E = B``, the very channel of an actuator fault, ``B_f = B``)
the decoupling gives ``T B = 0`` and the residual is blind to every fault of j
(``design_uio`` reports ``detectable = False``; ``tests/test_uio.py`` checks it).

**What the bank decouples instead.** The observer of pair (i, j) holds the *states* of
j's neighbours (linearising the gradient term of eq. 5 at the estimate; the
velocity-consensus term is already linear) and treats *their* accelerations, which
depend on robots further away, as the unknown input: ``E`` is the B block of each
neighbour, ``B_f`` the B block of j, C measures every robot's position (i's tracks).
With the deadbeat gain ``K1 = A1 C^+`` the observer reduces, exactly, to:

- each neighbour's velocity is the difference of its tracked positions (the decoupled
  directions carry no model): ``v^_l(k) = (y_l(k) - y_l(k-1)) / T``;
- j's prediction runs the flocking law on those estimates:
  ``u~_j(k) = u'_j(y_j(k), v^_j(k), {y_l(k), v^_l(k)})`` (eq. 7 at the linearisation
  point), ``y^_j(k+1) = y_j(k) + T v^_j(k) + T^2 u~_j(k)``, ``v^_j(k+1) = v^_j(k) +
  T u~_j(k)`` (semi-implicit, as the dynamics);
- the residual is j's position innovation, in m/s^2: ``r_j(k+1) = (y_j(k+1) -
  y^_j(k+1)) / T^2``; the neighbours' rows of ``y - C x^`` are identically zero.

``tests/test_uio.py`` checks that one step of the bank equals :class:`UIO` built from the
linearised matrices. Where j's neighbourhood is not all seen (j farther than ``r -
margin`` from i, so a neighbour of j may lie beyond i's sensing range 2r, or a neighbour
tracked too briefly to have a velocity) the unseen part enters through B_j again and the
rank condition fails: that pair has no residual for the tick, and the bank counts it
(``rank_failures``). A fault only such pairs could see is a missed detection, not an
exclusion. Residual (i, j) is insensitive to every other robot's fault (their
accelerations are the decoupled input), so an alarm on it isolates j: the dedicated
form of the generalised observer scheme.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from fdi.core.control import ControlParams, Table, robot_command
from fdi.core.flocking import FlockParams, sq_norm
from fdi.core.isolation import IsolationParams
from fdi.core.keyed import align, block_pairs, pair_keys

RANK_TOL = 1e-9


def rank(M: np.ndarray, tol: float = RANK_TOL) -> int:
    """Numerical rank: singular values above ``tol`` times the largest (0 for empty)."""
    M = np.atleast_2d(np.asarray(M, dtype=float))
    if M.size == 0:
        return 0
    s = np.linalg.svd(M, compute_uv=False)
    return int((s > tol * max(s[0], 1e-300)).sum()) if s.size else 0


@dataclass(frozen=True)
class UIODesign:
    """The gains of a UIO and its rank conditions.

    ``exists``: rank(C E) = rank(E) and the spectral radius of F is below 1.
    ``detectable``: rank(C [E, B_f]) > rank(C E) (the fault moves the residual).
    """

    H: np.ndarray
    T: np.ndarray
    F: np.ndarray
    K: np.ndarray
    rank_e: int
    rank_ce: int
    rank_ce_bf: int
    spectral_radius: float

    @property
    def exists(self) -> bool:
        return self.rank_ce == self.rank_e and self.spectral_radius < 1.0

    @property
    def detectable(self) -> bool:
        return self.rank_ce_bf > self.rank_ce


def design_uio(A: np.ndarray, C: np.ndarray, E: np.ndarray, Bf: np.ndarray,
               gain: str = "riccati", q: float = 1.0, r: float = 1.0) -> UIODesign:
    """The UIO of (A, C) decoupling ``E`` (Chen and Patton, Thm. 3.2, discrete time).

    ``gain``: how K1 makes F = A1 - K1 C stable. ``riccati``: the steady-state Kalman
    gain of (A1, C) for process covariance ``q I`` and measurement covariance ``r I``
    (scipy.linalg.solve_discrete_are), stable whenever (C, A1) is detectable;
    ``deadbeat``: K1 = A1 C^+, which puts every measured direction's error to zero in
    one step (F = A1 (I - C^+ C)), stable when the unmeasured dynamics are.
    """
    A = np.asarray(A, dtype=float)
    C = np.atleast_2d(np.asarray(C, dtype=float))
    nx = A.shape[0]
    E = np.asarray(E, dtype=float).reshape(nx, -1)
    Bf = np.asarray(Bf, dtype=float).reshape(nx, -1)
    CE = C @ E
    H = E @ np.linalg.pinv(CE) if E.shape[1] else np.zeros((nx, C.shape[0]))
    T = np.eye(nx) - H @ C
    A1 = T @ A
    if gain == "deadbeat":
        K1 = A1 @ np.linalg.pinv(C)
    elif gain == "riccati":
        ny = C.shape[0]
        P = scipy.linalg.solve_discrete_are(A1.T, C.T, q * np.eye(nx), r * np.eye(ny))
        K1 = A1 @ P @ C.T @ np.linalg.inv(C @ P @ C.T + r * np.eye(ny))
    else:
        raise ValueError(f"gain must be 'riccati' or 'deadbeat', got {gain!r}")
    F = A1 - K1 @ C
    K = K1 + F @ H
    rho = float(np.max(np.abs(np.linalg.eigvals(F)))) if nx else 0.0
    return UIODesign(H, T, F, K, rank(E), rank(CE), rank(C @ np.hstack([E, Bf])), rho)


class UIO:
    """A UIO running on a system ``(A, B, C)`` with design ``design``.

    ``step(y, u)`` takes y(k) and u(k), returns the residual r(k) = y(k) - C x^(k) and
    advances z to k+1.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, design: UIODesign,
                 z0: np.ndarray | None = None) -> None:
        self.A = np.asarray(A, dtype=float)
        self.B = np.asarray(B, dtype=float).reshape(self.A.shape[0], -1)
        self.C = np.atleast_2d(np.asarray(C, dtype=float))
        self.d = design
        self.z = np.zeros(self.A.shape[0]) if z0 is None else np.asarray(z0, dtype=float)

    def estimate(self, y: np.ndarray) -> np.ndarray:
        """x^(k) = z(k) + H y(k)."""
        return self.z + self.d.H @ np.asarray(y, dtype=float)

    def step(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        r = y - self.C @ self.estimate(y)
        self.z = self.d.F @ self.z + self.d.T @ self.B @ np.atleast_1d(u) + self.d.K @ y
        return r


@dataclass(frozen=True)
class UIOParams:
    """The flock bank's settings.

    Attributes
    ----------
    flock : FlockParams
        The flocking law the observed robots run (eqs. 4-7).
    dt : float
        Sample time T (s).
    margin_m : float
        Pair (i, j) is watched only while j is within r minus this of i (m), so every
        neighbour of j lies inside i's sensing range 2r (else the rank condition
        fails, see the module docstring).
    min_track_age : int
        Ticks a robot must have been tracked before its position history counts.
    settle_ticks : int
        Ticks after a pair starts before its residuals count (its velocity estimate's
        error decays by the law's own damping, ~0.6 per tick).
    """

    flock: FlockParams = field(default_factory=FlockParams)
    dt: float = 0.01
    margin_m: float = 1.0
    min_track_age: int = 50
    settle_ticks: int = 20


def _gather(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]``, or zeros shaped like it when ``a`` is empty (``align`` gives index 0
    for keys it does not know)."""
    if a.shape[0] == 0:
        return np.zeros((idx.size, *a.shape[1:]), dtype=a.dtype)
    return a[idx]


class FlockUIOBank:
    """One UIO per (robot i, neighbour j), for every robot of a flock at once.

    Per tick, ``step`` takes each robot's tracks of the robots it senses (their
    estimated world positions: the measurements y) and its own localisation, and
    returns the residual of every pair whose prediction from the last tick stands. Pair
    and track state is keyed by ``pair_keys(i, j)``.
    """

    def __init__(self, params: UIOParams | None = None) -> None:
        self.params = params or UIOParams()
        self.control = ControlParams(flock=self.params.flock, isolation=IsolationParams(),
                                     dt=self.params.dt, isolate=False)
        self.track_keys = np.zeros(0, dtype=np.int64)
        self.track_y = np.zeros((0, 2))
        self.keys = np.zeros(0, dtype=np.int64)  # pairs with a prediction for next tick
        self.v_hat = np.zeros((0, 2))
        self.y_pred = np.zeros((0, 2))
        self.age = np.zeros(0, dtype=np.int64)
        self.rank_failures = 0  # pair-ticks whose rank condition failed
        self.pair_ticks = 0

    def step(self, observer: np.ndarray, target: np.ndarray, y: np.ndarray,
             track_age: np.ndarray, own_ids: np.ndarray, own_p: np.ndarray,
             own_v: np.ndarray, leader_p: np.ndarray, leader_v: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """One tick. ``observer`` (m,) robot ids and ``target`` (m,) sorted by
        (observer, target); ``y`` (m, 2) the tracked positions; ``own_ids`` (q,) sorted,
        with ``own_p``/``own_v`` (q, 2). Returns ``(keys, r)``: the pairs with a residual
        this tick and r (m/s^2)."""
        prm = self.params
        T = prm.dt
        observer = np.asarray(observer, dtype=np.int64)
        target = np.asarray(target, dtype=np.int64)
        tkeys = pair_keys(observer, target)
        # residuals of last tick's predictions (eq. above: position innovation / T^2)
        idx, seen = align(tkeys, self.keys)
        ok = seen & (self.age >= prm.settle_ticks)
        r_keys = self.keys[ok]
        r = (y[idx[ok]] - self.y_pred[ok]) / (T * T)
        # decoupled velocities: differences of consecutive tracked positions
        pidx, had = align(self.track_keys, tkeys)
        v_l = np.where(had[:, None], (y - _gather(self.track_y, pidx)) / T, np.nan)
        self.track_keys, self.track_y = tkeys, y.copy()
        # pairs: j within r of i and tracked long enough
        own_loc = np.searchsorted(own_ids, observer)
        d2 = sq_norm(y - own_p[own_loc])
        r2 = prm.flock.r ** 2
        pair = np.flatnonzero((d2 < r2) & (track_age >= prm.min_track_age))
        # members of each pair's model: i's other tracks within r of y_j, and i itself
        sizes = np.bincount(own_loc, minlength=own_ids.size)
        starts = np.cumsum(sizes) - sizes
        o_rep, member = block_pairs(starts, sizes, own_loc[pair])
        keep = (member != pair[o_rep]) & (sq_norm(y[member] - y[pair[o_rep]]) < r2)
        o_rep, member = o_rep[keep], member[keep]
        unseen = (np.bincount(o_rep[~np.isfinite(v_l[member, 0])
                                    | (track_age[member] < prm.min_track_age)],
                              minlength=pair.size) > 0) | (
            d2[pair] >= (prm.flock.r - prm.margin_m) ** 2)
        self.pair_ticks += int(pair.size)
        self.rank_failures += int(unseen.sum())
        good = ~unseen
        # the pair's velocity estimate: carried over, or started from a difference
        keys = tkeys[pair]
        cidx, cont = align(self.keys, keys)
        v_j = np.where(cont[:, None], _gather(self.v_hat, cidx), v_l[pair])
        age = np.where(cont, _gather(self.age, cidx) + 1, 0)
        good &= np.isfinite(v_j[:, 0])
        # table: each good pair's seen neighbours and i itself (own localisation)
        gp = np.flatnonzero(good)
        remap = np.full(pair.size, -1)
        remap[gp] = np.arange(gp.size)
        m_keep = good[o_rep]
        t_owner = remap[o_rep[m_keep]]
        t_id = target[member[m_keep]]
        t_p = y[member[m_keep]]
        t_v = v_l[member[m_keep]]
        i_loc = own_loc[pair[gp]]
        self_in = sq_norm(own_p[i_loc] - y[pair[gp]]) < r2
        s_idx = np.flatnonzero(self_in)
        t_owner = np.concatenate([t_owner, s_idx])
        t_id = np.concatenate([t_id, own_ids[i_loc[s_idx]]])
        t_p = np.concatenate([t_p, own_p[i_loc[s_idx]]])
        t_v = np.concatenate([t_v, own_v[i_loc[s_idx]]])
        order = np.lexsort((t_id, t_owner))
        table = Table(t_owner[order], t_id[order], t_p[order], t_v[order],
                      np.zeros(order.size, dtype=bool))
        y_j = y[pair[gp]]
        v_jg = v_j[gp]
        u = robot_command(y_j, v_jg, table, leader_p, leader_v, self.control)
        self.keys = keys[gp]
        self.y_pred = y_j + T * v_jg + T * T * u
        self.v_hat = v_jg + T * u
        self.age = age[gp]
        return r_keys, r
