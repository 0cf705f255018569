"""Olfati-Saber flocking with a virtual leader (paper eqs. 4-7).

Everything here is pure numpy. The law is written once, over a *table* of directed
(owner, neighbour) pairs: ``owner`` indexes the robot whose input is being computed and
``dp = p_j - p_i``, ``dv = v_j - v_i`` are the neighbour's relative state. The same
function serves the simulator (a table of every robot's true neighbours, built with a
k-d tree), an agent computing its own input from what it sensed, and an agent
reconstructing a neighbour's input from that neighbour's packet. Sums over neighbours
use ``np.bincount``, which accumulates in table order, so one robot's input comes out
bit-identical whether it is computed alone or inside a batch of many.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fdi.core.kernels import compiled

FloatArray = np.ndarray
IntArray = np.ndarray


@dataclass(frozen=True)
class FlockParams:
    """Parameters of the flocking law (paper eqs. 4-7, §5); the gains: docs/design.md §8.1.

    Attributes
    ----------
    d : float
        Desired spacing of the lattice (m), 7 (§5).
    r : float
        Communication and interaction range (m), 8.4 = 1.2 d (§5; the sensing range is
        2 r, §3.2).
    eps : float
        Sigma-norm parameter of eq. (4), 0.1.
    a, b : float
        Action function phi's parameters, 5 and 5 (Olfati-Saber 2006).
    h : float
        Bump function rho_h's parameter, 0.2.
    c1_alpha, c2_alpha : float
        Gains of eq. (5): gradient (1/s^2 per sigma-norm unit) and velocity consensus
        (1/s), 20 and 2 sqrt(20).
    c1_gamma, c2_gamma : float
        Gains of eq. (6): navigation towards the leader (m/s^2 at saturation) and
        velocity matching (1/s), 40 and 2 sqrt(40).
    """

    d: float = 7.0
    r: float = 8.4
    eps: float = 0.1
    a: float = 5.0
    b: float = 5.0
    h: float = 0.2
    c1_alpha: float = 20.0
    c2_alpha: float = 2.0 * math.sqrt(20.0)
    c1_gamma: float = 40.0
    c2_gamma: float = 2.0 * math.sqrt(40.0)

    def __post_init__(self) -> None:
        if not (self.d > 0 and self.r > self.d):
            raise ValueError(f"need 0 < d < r, got d={self.d}, r={self.r}")
        if not (self.eps > 0 and 0 < self.h < 1 and 0 < self.a <= self.b):
            raise ValueError("need eps > 0, 0 < h < 1 and 0 < a <= b")

    @cached_property
    def r_alpha(self) -> float:
        """Interaction range in sigma-norm units."""
        return float(sigma_norm_scalar(self.r, self.eps))

    @cached_property
    def d_alpha(self) -> float:
        """Lattice spacing in sigma-norm units."""
        return float(sigma_norm_scalar(self.d, self.eps))

    @cached_property
    def kernel_consts(self) -> tuple[float, ...]:
        """The law's constants as the compiled :func:`table_input_python` takes them:
        (eps, r^2, h, r_alpha, d_alpha, |a - b| / sqrt(4ab), a + b, a - b, 1 - h,
        c1_alpha, c2_alpha, c1_gamma, c2_gamma)."""
        a, b = self.a, self.b
        return (self.eps, self.r * self.r, self.h, self.r_alpha, self.d_alpha,
                abs(a - b) / math.sqrt(4.0 * a * b), a + b, a - b, 1.0 - self.h,
                self.c1_alpha, self.c2_alpha, self.c1_gamma, self.c2_gamma)


def sq_norm(z: FloatArray) -> FloatArray:
    """||z||^2 over the last axis of planar vectors (..., 2): x*x + y*y, in that order,
    the same numbers as ``einsum("...k,...k->...", z, z)`` (docs/design.md §9.4)."""
    s = z * z
    return np.add(s[..., 0], s[..., 1])


def finite_rows(z: FloatArray) -> np.ndarray:
    """(m,) bool: which planar vectors of ``z`` (m, 2) are finite
    (``np.isfinite(z).all(axis=1)``, as one ufunc reduction)."""
    return np.logical_and.reduce(np.isfinite(z), axis=1)


def times_rows(s: FloatArray, z: FloatArray) -> FloatArray:
    """``s[..., None] * z``: every planar vector of ``z`` (..., m, 2) times its scalar of
    ``s`` (..., m), leading axes broadcast; the same numbers, each axis done as one
    strided operation (docs/design.md §9.4)."""
    z = np.asarray(z, dtype=float)
    out = np.empty(np.broadcast_shapes((*np.shape(s), 2), z.shape))
    np.multiply(s, z[..., 0], out=out[..., 0])
    np.multiply(s, z[..., 1], out=out[..., 1])
    return out


def over_rows(z: FloatArray, s: FloatArray) -> FloatArray:
    """``z / s[..., None]``, computed as ``times_rows`` is (the same numbers)."""
    z = np.asarray(z, dtype=float)
    out = np.empty(np.broadcast_shapes((*np.shape(s), 2), z.shape))
    np.divide(z[..., 0], s, out=out[..., 0])
    np.divide(z[..., 1], s, out=out[..., 1])
    return out


def sigma_norm_scalar(dist: FloatArray | float, eps: float) -> FloatArray:
    """Eq. (4) applied to a Euclidean length."""
    dist = np.asarray(dist, dtype=float)
    return (np.sqrt(1.0 + eps * dist * dist) - 1.0) / eps


def sigma_norm(z: FloatArray, eps: float) -> FloatArray:
    """Eq. (4): ||z||_sigma = (sqrt(1 + eps ||z||^2) - 1) / eps, over the last axis."""
    z = np.asarray(z, dtype=float)
    sq = np.einsum("...k,...k->...", z, z)
    return (np.sqrt(1.0 + eps * sq) - 1.0) / eps


def sigma_grad(z: FloatArray, eps: float) -> FloatArray:
    """Gradient of the sigma-norm, n_ij = z / sqrt(1 + eps ||z||^2) (the n_ij of eq. 5)."""
    z = np.asarray(z, dtype=float)
    sq = np.einsum("...k,...k->...", z, z)
    return z / np.sqrt(1.0 + eps * sq)[..., None]


def sigma_1(z: FloatArray) -> FloatArray:
    """sigma_1(z) = z / sqrt(1 + ||z||^2) over the last axis of planar vectors (eq. 6)."""
    z = np.asarray(z, dtype=float)
    return over_rows(z, np.sqrt(1.0 + sq_norm(z)))


def bump(z: FloatArray, h: float) -> FloatArray:
    """Bump function rho_h: 1 on [0, h), a cosine ramp to 0 on [h, 1], 0 beyond."""
    z = np.asarray(z, dtype=float)
    ramp = 0.5 * (1.0 + np.cos(np.pi * (z - h) / (1.0 - h)))
    return np.where(z < h, 1.0, np.where(z <= 1.0, ramp, 0.0)) * (z >= 0)


def phi(z: FloatArray, a: float, b: float) -> FloatArray:
    """Uneven sigmoid phi(z) = ((a+b) sigma_1(z+c) + (a-b)) / 2, c = |a-b| / sqrt(4ab)."""
    c = abs(a - b) / math.sqrt(4.0 * a * b)
    zc = np.asarray(z, dtype=float) + c
    return 0.5 * ((a + b) * zc / np.sqrt(1.0 + zc * zc) + (a - b))


def phi_alpha(s: FloatArray, params: FlockParams) -> FloatArray:
    """Action function phi_alpha(s) = rho_h(s / r_alpha) phi(s - d_alpha), s a sigma-norm."""
    return bump(s / params.r_alpha, params.h) * phi(s - params.d_alpha, params.a, params.b)


def adjacency(dp: FloatArray, params: FlockParams) -> FloatArray:
    """a_ij = rho_h(||p_j - p_i||_sigma / r_alpha), zero beyond r."""
    return bump(sigma_norm(dp, params.eps) / params.r_alpha, params.h)


def pair_terms(dp: FloatArray, dv: FloatArray, params: FlockParams) -> FloatArray:
    """Per-pair summands of eq. (5): gradient term plus velocity-consensus term.

    Pairs at or beyond ``r`` (eq. 3's open ball) contribute exactly zero.
    """
    # ||z||^2 and sqrt(1 + eps ||z||^2) once for the sigma-norm (eq. 4), its gradient
    # n_ij and the range test: the same numbers sigma_norm / sigma_grad give.
    sq = sq_norm(dp)
    root = np.sqrt(1.0 + params.eps * sq)
    s = (root - 1.0) / params.eps
    inside = sq < params.r * params.r
    rho = bump(s / params.r_alpha, params.h)  # a_ij; phi_alpha = rho * phi(s - d_alpha)
    phi_a = rho * phi(s - params.d_alpha, params.a, params.b)
    grad = times_rows(params.c1_alpha * phi_a, over_rows(dp, root))
    terms = grad + times_rows(params.c2_alpha * rho, dv)
    terms[~inside] = 0.0
    return terms


def repulsion_terms(dp: FloatArray, params: FlockParams) -> FloatArray:
    """Per-pair repulsive part of eq. (5)'s gradient term, c1_alpha min(phi_alpha, 0)
    n_ij: a neighbour closer than d pushes, one beyond d does not pull; zero at or beyond
    ``r``."""
    sq = sq_norm(dp)
    root = np.sqrt(1.0 + params.eps * sq)
    s = (root - 1.0) / params.eps
    phi_a = np.minimum(bump(s / params.r_alpha, params.h) * phi(s - params.d_alpha, params.a,
                                                                  params.b), 0.0)
    terms = times_rows(params.c1_alpha * phi_a, over_rows(dp, root))
    terms[~(sq < params.r * params.r)] = 0.0
    return terms


def sum_by_owner(owner: IntArray, terms: FloatArray, n_owners: int) -> FloatArray:
    """Sum (m, 2) pair terms into (n_owners, 2), accumulating in table order."""
    out = np.empty((n_owners, 2))
    out[:, 0] = np.bincount(owner, weights=terms[:, 0], minlength=n_owners)
    out[:, 1] = np.bincount(owner, weights=terms[:, 1], minlength=n_owners)
    return out


def alpha_input(
    owner: IntArray, dp: FloatArray, dv: FloatArray, n_owners: int, params: FlockParams
) -> FloatArray:
    """Eq. (5) for every owner of a neighbour table."""
    owner = np.asarray(owner, dtype=np.intp)
    if owner.size == 0:
        return np.zeros((n_owners, 2))
    return sum_by_owner(owner, pair_terms(dp, dv, params), n_owners)


def gamma_input(
    p: FloatArray, v: FloatArray, p_gamma: FloatArray, v_gamma: FloatArray, params: FlockParams
) -> FloatArray:
    """Eq. (6): navigational feedback toward the virtual leader (gamma agent)."""
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    return -params.c1_gamma * sigma_1(p - p_gamma) - params.c2_gamma * (v - v_gamma)


def table_input(
    owner: IntArray,
    dp: FloatArray,
    dv: FloatArray,
    p: FloatArray,
    v: FloatArray,
    p_gamma: FloatArray,
    v_gamma: FloatArray,
    params: FlockParams,
) -> FloatArray:
    """Eq. (7), u' = u_alpha + u_gamma, for owners with states ``p, v`` (n_owners, 2)."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    return alpha_input(owner, dp, dv, p.shape[0], params) + gamma_input(
        p, v, p_gamma, v_gamma, params
    )


SCALAR_MAX_PAIRS = 48
"""Largest table (pairs) :func:`robot_command` computes with :func:`table_input_small`."""


def _libm_matches_numpy() -> bool:
    """Whether ``math.cos`` gives ``np.cos``'s bits on the bump's ramp (it does where
    numpy's float64 cosine is the C library's; a SIMD cosine may differ in the last bit,
    and then the scalar law is not used)."""
    x = np.linspace(0.0, math.pi, 1001)
    return bool(np.array_equal(np.cos(x), np.array([math.cos(v) for v in x.tolist()])))


SCALAR_EXACT = _libm_matches_numpy()
"""Whether :func:`table_input_small` gives :func:`table_input`'s bits on this machine."""



def table_input_small(owner: IntArray, p_nbr: FloatArray, v_nbr: FloatArray, p: FloatArray,
                      v: FloatArray, p_gamma: FloatArray, v_gamma: FloatArray,
                      params: FlockParams) -> FloatArray:
    """Eq. (7) for a small table, one pair at a time: :func:`table_input_python`'s
    operations, compiled (``fdi.core._kernels.table_input``) where ``COMPILED``.
    The same bits as :func:`table_input` where :data:`SCALAR_EXACT`."""
    if compiled is None:
        return table_input_python(owner, p_nbr, v_nbr, p, v, p_gamma, v_gamma, params)
    out = np.empty((p.shape[0], 2))
    compiled.table_input(owner, p_nbr, v_nbr, p, v, p_gamma, v_gamma, out,
                         params.kernel_consts)
    return out


def table_input_python(owner: IntArray, p_nbr: FloatArray, v_nbr: FloatArray, p: FloatArray,
                       v: FloatArray, p_gamma: FloatArray, v_gamma: FloatArray,
                       params: FlockParams) -> FloatArray:
    """Eq. (7) for a small table in Python floats: :func:`table_input` of
    ``dp = p_nbr - p[owner]``, ``dv = v_nbr - v[owner]``, with the same operations in
    the same order (sums in table order, as ``np.bincount``), so the same bits where
    :data:`SCALAR_EXACT`. The reference of the compiled kernel."""
    p_l, v_l = p.tolist(), v.tolist()
    q = len(p_l)
    acc = [[0.0, 0.0] for _ in range(q)]
    eps, r2, h = params.eps, params.r * params.r, params.h
    r_alpha, d_alpha, a, b = params.r_alpha, params.d_alpha, params.a, params.b
    c1, c2 = params.c1_alpha, params.c2_alpha
    c = abs(a - b) / math.sqrt(4.0 * a * b)
    ab_sum, ab_diff, one_h, pi = a + b, a - b, 1.0 - h, np.pi
    sqrt, cos = math.sqrt, math.cos
    for o, (px, py), (vx, vy) in zip(owner.tolist(), p_nbr.tolist(), v_nbr.tolist(),
                                      strict=True):
        (ox, oy), (wx, wy) = p_l[o], v_l[o]
        dx, dy = px - ox, py - oy
        sq = dx * dx + dy * dy
        if sq < r2:
            root = sqrt(1.0 + eps * sq)
            s_ = (root - 1.0) / eps
            z = s_ / r_alpha
            if z < h:
                rho = 1.0
            elif z <= 1.0:
                rho = 0.5 * (1.0 + cos(pi * (z - h) / one_h))
            else:
                rho = 0.0
            rho = rho * (1.0 if z >= 0 else 0.0)
            zc = (s_ - d_alpha) + c
            phi_a = rho * (0.5 * (ab_sum * zc / sqrt(1.0 + zc * zc) + ab_diff))
            g, k = c1 * phi_a, c2 * rho
            tx = g * (dx / root) + k * (vx - wx)
            ty = g * (dy / root) + k * (vy - wy)
        else:
            tx = ty = 0.0
        row = acc[o]
        row[0] += tx
        row[1] += ty
    gx, gy = (float(x) for x in np.asarray(p_gamma, dtype=float).reshape(2))
    ux, uy = (float(x) for x in np.asarray(v_gamma, dtype=float).reshape(2))
    c1g, c2g = params.c1_gamma, params.c2_gamma
    out = np.empty((q, 2))
    for i in range(q):
        (x, y), (vx, vy) = p_l[i], v_l[i]
        zx, zy = x - gx, y - gy
        root = sqrt(1.0 + (zx * zx + zy * zy))
        row = acc[i]
        out[i, 0] = row[0] + (-c1g * (zx / root) - c2g * (vx - ux))
        out[i, 1] = row[1] + (-c1g * (zy / root) - c2g * (vy - uy))
    return out


def neighbour_pairs(p: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """Directed pairs (i, j), i != j, with ||p_j - p_i|| < radius, sorted by (i, j).

    A k-d tree keeps this O(n log n); the sort makes the table order canonical.
    """
    # Imported on first use: an agent process never searches neighbours and does not
    # load scipy (docs/design.md §9.2).
    from scipy.spatial import cKDTree

    p = np.asarray(p, dtype=float)
    if p.shape[0] < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    # An unbalanced tree without node compaction (docs/design.md §9.2). query_pairs
    # keeps distances <= its radius; eq. (3) is an open ball, hence the next float below
    # ``radius``.
    pairs = cKDTree(p, balanced_tree=False, compact_nodes=False).query_pairs(
        np.nextafter(radius, 0.0), output_type="ndarray")
    if pairs.size == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    a, b = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    n = np.int64(p.shape[0])
    keys = np.sort(np.concatenate([a * n + b, b * n + a]))
    i, j = np.divmod(keys, n)
    return i.astype(np.intp), j.astype(np.intp)


class NeighbourList:
    """``neighbour_pairs(p, radius)`` for positions that move a little each tick: a
    Verlet list. The k-d tree runs at ``radius + skin`` and its sorted pairs are kept;
    each call filters them by the exact distance, and the tree is rebuilt only once some
    robot has moved more than ``skin / 2`` since (then no pair now within ``radius`` can
    be missing: it was within ``radius + skin`` at the build). The result is the pair set
    ``neighbour_pairs`` gives, in the same order (both keep distances < ``radius``; they
    could only disagree on a pair within rounding of ``radius`` itself, where the tree's
    arithmetic and ours may round differently).

    ``skin``: the margin of the kept list (m), 2; the rebuild rate and the list's
    length it gives: docs/design.md §9.2.
    """

    def __init__(self, radius: float, skin: float = 2.0) -> None:
        if not (radius > 0 and skin > 0):
            raise ValueError("radius and skin must be > 0")
        self.radius = float(radius)
        self.skin = float(skin)
        self._p0: FloatArray | None = None
        self._i = np.zeros(0, dtype=np.intp)
        self._j = np.zeros(0, dtype=np.intp)
        self.rebuilds = 0

    def pairs(self, p: FloatArray) -> tuple[IntArray, IntArray]:
        i, j, _, _ = self.pairs_with_offsets(p)
        return i, j

    def pairs_with_offsets(
        self, p: FloatArray
    ) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
        """``(i, j, p_j - p_i, ||p_j - p_i||^2)`` of the pairs within ``radius``: the
        filter computes the offsets anyway, and sensing needs them."""
        p = np.asarray(p, dtype=float)
        p0 = self._p0
        if p0 is None or p0.shape != p.shape:
            stale = True
        else:
            moved = p - p0
            stale = not float(np.max(sq_norm(moved), initial=0.0)) \
                <= (0.5 * self.skin) ** 2  # also True on NaN
        if stale:
            self._i, self._j = neighbour_pairs(p, self.radius + self.skin)
            self._p0 = p.copy()
            self.rebuilds += 1
        i, j = self._i, self._j
        d = p.take(j, axis=0) - p.take(i, axis=0)
        sq = sq_norm(d)
        keep = sq < self.radius * self.radius
        return i.compress(keep), j.compress(keep), d.compress(keep, axis=0), sq.compress(keep)


def control_input(
    p: FloatArray,
    v: FloatArray,
    p_gamma: FloatArray,
    v_gamma: FloatArray,
    params: FlockParams,
) -> FloatArray:
    """Eq. (7) for every robot from the true states of all robots within ``r``: (n, 2)."""
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    i, j = neighbour_pairs(p, params.r)
    dp = p.take(j, axis=0) - p.take(i, axis=0)
    dv = v.take(j, axis=0) - v.take(i, axis=0)
    return table_input(i, dp, dv, p, v, p_gamma, v_gamma, params)


def control_input_one(
    p_i: FloatArray,
    v_i: FloatArray,
    p_nbrs: FloatArray,
    v_nbrs: FloatArray,
    p_gamma: FloatArray,
    v_gamma: FloatArray,
    params: FlockParams,
) -> FloatArray:
    """Eq. (7) for one robot from the states it knows of its neighbours: (2,).

    Robots in ``p_nbrs`` at or beyond ``r`` are ignored, as eq. (3) says.
    """
    p_nbrs = np.asarray(p_nbrs, dtype=float).reshape(-1, 2)
    v_nbrs = np.asarray(v_nbrs, dtype=float).reshape(-1, 2)
    p_i = np.asarray(p_i, dtype=float).reshape(1, 2)
    v_i = np.asarray(v_i, dtype=float).reshape(1, 2)
    owner = np.zeros(p_nbrs.shape[0], dtype=np.intp)
    return table_input(
        owner, p_nbrs - p_i, v_nbrs - v_i, p_i, v_i, p_gamma, v_gamma, params
    )[0]


def control_input_dense(
    p: FloatArray,
    v: FloatArray,
    p_gamma: FloatArray,
    v_gamma: FloatArray,
    params: FlockParams,
) -> FloatArray:
    """The same law over dense n x n arrays: a reference for tests and benchmarks only."""
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    dp = p[None, :, :] - p[:, None, :]
    dv = v[None, :, :] - v[:, None, :]
    s = sigma_norm(dp, params.eps)
    sq = np.einsum("ijk,ijk->ij", dp, dp)
    inside = (sq < params.r * params.r) & ~np.eye(p.shape[0], dtype=bool)
    grad = params.c1_alpha * (phi_alpha(s, params))[..., None] * sigma_grad(dp, params.eps)
    cons = params.c2_alpha * bump(s / params.r_alpha, params.h)[..., None] * dv
    u_alpha = np.where(inside[..., None], grad + cons, 0.0).sum(axis=1)
    return u_alpha + gamma_input(p, v, p_gamma, v_gamma, params)
