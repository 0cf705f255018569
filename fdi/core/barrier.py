"""A safety filter on a robot's command: discrete-time barriers solved as a 2-D QP.

While a robot steers around danger_zones (§4) it keeps its distance to every other robot
it knows of. The world steps semi-implicitly (eq. 2, ``fdi.core.dynamics.step``), so robot
i's command ``u_i`` at tick k moves it to ``p_i + T v_i + T^2 u_i`` at k+1. For another
robot o, assumed to hold its velocity (``u_o = 0``: i does not count on o to give way),
the predicted offset is ``z + T^2 u_i`` with ``z = dp + T dv``, ``dp = p_i - p_o``,
``dv = v_i - v_o``. The barrier ``h = |dp| - D`` must decay at most geometrically,
``h(k+1) >= (1 - gamma) h(k)`` (the discrete-time barrier condition; Agrawal and Sreenath,
"Discrete control barrier functions for safety-critical control of discrete systems",
RSS 2017). Its half-plane on the tangent of the disc ``|x| >= D_k`` at the predicted
point, ``z/|z| . (z + T^2 u_i) >= D + (1 - gamma)(|dp| - D)``, is linear in ``u_i`` and
lies inside the condition, so a command that meets it meets the condition exactly, with
no discretisation error whatever the command's size. Where both robots of a pair meet it,
their distance shrinks by at most ``2 gamma h`` a tick, so it still never crosses D.

The filtered command is the one closest to the nominal command that meets every
condition, ``min |u - u_nom|^2  s.t.  a_k . u >= b_k``: a quadratic program in the plane,
solved exactly (:func:`closest_in_halfplanes`). Wang, Ames and Egerstedt, "Safety barrier
certificates for collisions-free multirobot systems" (IEEE T-RO 2017), use the same
construction for a team of robots in continuous time.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from fdi.core.flocking import sq_norm

FloatArray = np.ndarray
IntArray = np.ndarray
BoolArray = np.ndarray


def barrier_decay(rate: float, dt: float) -> float:
    """The barrier's decay per tick ``gamma = 1 - exp(-rate T)`` for a rate (1/s) and the
    sample time T (s): ``h`` may shrink as fast as ``exp(-rate t)``."""
    return 1.0 - math.exp(-rate * dt)


def barrier_rows(dp: FloatArray, dv: FloatArray, clearance: FloatArray, decay: float,
                 dt: float) -> tuple[FloatArray, FloatArray]:
    """The condition ``a . u_i >= b`` of each pair (rows of ``dp = p_i - p_o``,
    ``dv = v_i - v_o``: (m, 2)) for a clearance ``clearance`` (m,) (m), the decay per tick
    ``decay`` (``barrier_decay``) and the sample time ``dt`` (s). ``a`` is the unit
    vector of the predicted offset (of ``dp`` where that is 0; 0 where both are), ``b``
    in m/s^2."""
    z = dp + dt * dv
    nz = np.sqrt(sq_norm(z))
    nd = np.sqrt(sq_norm(dp))
    use_z = nz > 0.0
    base = np.where(use_z[:, None], z, dp)
    nb = np.where(use_z, nz, nd)
    safe = np.where(nb > 0.0, nb, 1.0)
    a = np.where((nb > 0.0)[:, None], base / safe[:, None], 0.0)
    along = a[:, 0] * z[:, 0] + a[:, 1] * z[:, 1]
    target = clearance + (1.0 - decay) * (nd - clearance)
    return a, (target - along) / (dt * dt)


def closest_in_halfplanes(u_nom: FloatArray, owner: IntArray, a: FloatArray, b: FloatArray,
                          n_owners: int) -> tuple[FloatArray, BoolArray]:
    """``argmin |u - u_nom[q]|^2`` subject to ``a_k . u >= b_k`` for every row k of owner q.

    The feasible set is a convex polygon in the plane, so the solution is ``u_nom[q]``
    itself, its projection onto one constraint line, or the intersection of two: every
    candidate is formed and the nearest feasible one kept (ties to the first in the order
    ``u_nom``, projections, intersections by row pairs). Where the rows cannot all be met,
    the command of least largest violation (per unit of ``|a_k|``; :func:`_least_violation`)
    nearest ``u_nom`` is kept. Rows with ``a_k = 0`` are left out. The answer of an owner
    depends on its own rows only.

    Parameters
    ----------
    u_nom : (n_owners, 2) array
        The nominal commands.
    owner : (m,) int array
        Whose constraint each row is, sorted.
    a, b : (m, 2), (m,) arrays
        The constraints.
    n_owners : int
        Number of owners.

    Returns
    -------
    u : (n_owners, 2) array
        The filtered commands (``u_nom`` where it meets every constraint).
    feasible : (n_owners,) bool array
        Whether every constraint of the owner is met.
    """
    u = np.array(u_nom, dtype=float, copy=True)
    feasible = np.ones(n_owners, dtype=bool)
    norm = np.sqrt(sq_norm(a))
    keep = norm > 0.0
    owner, a, b, norm = owner[keep], a[keep], b[keep], norm[keep]
    if owner.size == 0:
        return u, feasible
    n = a / norm[:, None]
    c = b / norm
    slack = n[:, 0] * u[owner, 0] + n[:, 1] * u[owner, 1] - c
    violated = np.bincount(owner[slack < 0.0], minlength=n_owners) > 0
    q = violated.nonzero()[0]
    if q.size == 0:
        return u, feasible
    sel = violated[owner]
    owner, n, c = owner[sel], n[sel], c[sel]
    local = q.searchsorted(owner)
    counts = np.bincount(local, minlength=q.size)
    M = int(counts.max())
    slot = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
    N = np.zeros((q.size, M, 2))
    C = np.zeros((q.size, M))
    valid = np.zeros((q.size, M), dtype=bool)
    N[local, slot] = n
    C[local, slot] = c
    valid[local, slot] = True
    u0 = u[q]
    pick, worst = _nearest(u0, N, C, valid)
    bad = worst > 0.0
    if np.count_nonzero(bad) > 0:
        # No command meets every row: the least largest violation t* (an LP in (u, t)),
        # then the command nearest the nominal one among those that reach it.
        Nb, Cb, vb, ub = N[bad], C[bad], valid[bad], u0[bad]
        best, t_star = _least_violation(ub, Nb, Cb, vb)
        relaxed, short = _nearest(ub, Nb, Cb - t_star[:, None], vb)
        pick[bad] = np.where((short <= 0.0)[:, None], relaxed, best)
    u[q] = pick
    feasible[q] = ~bad
    return u, feasible


def _shortfall(cand: FloatArray, N: FloatArray, C: FloatArray, valid: BoolArray,
               tol: FloatArray | float = 0.0) -> FloatArray:
    """Per candidate (q, K, 2), the most it falls short of one of its owner's rows
    ``N . u >= C`` by more than ``tol`` (negative where it meets them all)."""
    lhs = (cand[:, :, None, 0] * N[:, None, :, 0]) + (cand[:, :, None, 1] * N[:, None, :, 1])
    return np.where(valid[:, None, :], C[:, None, :] - lhs - tol, -np.inf).max(axis=2)


def _violations(cand: FloatArray, N: FloatArray, C: FloatArray, valid: BoolArray
                ) -> FloatArray:
    """Per candidate (q, K, 2), how far it falls short of its owner's rows at worst (0
    where it meets them all, up to a relative 1e-9)."""
    tol = 1e-9 * (1.0 + np.abs(np.where(valid, C, 0.0)))
    return np.maximum(_shortfall(cand, N, C, valid, tol[:, None, :]), 0.0)


def _nearest(u0: FloatArray, N: FloatArray, C: FloatArray, valid: BoolArray
             ) -> tuple[FloatArray, FloatArray]:
    """The exact 2-D QP of each owner (rows (q, M) of unit normals ``N`` and offsets
    ``C``, ``valid`` marking the real ones): the nearest feasible candidate among ``u0``,
    its projections onto each line and the intersections of each pair of lines, and its
    shortfall (0 when feasible; else the least among the candidates)."""
    q, M = C.shape
    along = N[..., 0] * u0[:, None, 0] + N[..., 1] * u0[:, None, 1]
    proj = u0[:, None, :] + (C - along)[..., None] * N
    i, j = np.triu_indices(M, k=1)
    det = N[:, i, 0] * N[:, j, 1] - N[:, i, 1] * N[:, j, 0]
    ok_det = valid[:, i] & valid[:, j] & (np.abs(det) > 1e-12)
    safe = np.where(ok_det, det, 1.0)
    ix = (C[:, i] * N[:, j, 1] - C[:, j] * N[:, i, 1]) / safe
    iy = (N[:, i, 0] * C[:, j] - N[:, j, 0] * C[:, i]) / safe
    cand = np.concatenate([u0[:, None, :], proj, np.stack([ix, iy], axis=-1)], axis=1)
    cand_ok = np.concatenate([np.ones((q, 1), dtype=bool), valid, ok_det], axis=1)
    cand = np.where(cand_ok[..., None], cand, 0.0)
    worst = np.where(cand_ok, _violations(cand, N, C, valid), np.inf)
    dist2 = sq_norm(cand - u0[:, None, :])
    best_worst = worst.min(axis=1)
    score = np.where(worst == best_worst[:, None], dist2, np.inf)
    pick = np.argmin(score, axis=1)
    return cand[np.arange(q), pick], best_worst


def _least_violation(u0: FloatArray, N: FloatArray, C: FloatArray, valid: BoolArray
                     ) -> tuple[FloatArray, FloatArray]:
    """``min_u max_k (C_k - N_k . u)`` for each owner, the LP ``min t s.t. N_k . u + t >=
    C_k`` in (u, t): a command that reaches it and t*.

    The LP's optimum lies on a vertex where three rows hold with equality, or, where the
    normals of the binding rows are opposite (the problem is one-dimensional along them),
    anywhere on the line where two rows are violated equally. The candidates are every
    triple's vertex and ``u0``'s projection onto every pair's line of equal violation;
    the least largest violation among them is the LP's."""
    q, M = C.shape
    cands = [u0[:, None, :]]
    oks = [np.ones((q, 1), dtype=bool)]
    i, j = np.triu_indices(M, k=1)
    dn = N[:, i] - N[:, j]  # the line dn . u = C_i - C_j
    dc = C[:, i] - C[:, j]
    n2 = sq_norm(dn.reshape(-1, 2)).reshape(dc.shape)
    ok = valid[:, i] & valid[:, j] & (n2 > 1e-12)
    along = dn[..., 0] * u0[:, None, 0] + dn[..., 1] * u0[:, None, 1]
    step = np.where(ok, (dc - along) / np.where(ok, n2, 1.0), 0.0)
    cands.append(u0[:, None, :] + step[..., None] * dn)
    oks.append(ok)
    if M >= 3:
        a, b, c = np.array(list(itertools.combinations(range(M), 3)), dtype=np.intp).T
        # [N_a 1; N_b 1; N_c 1] [u; t] = [C_a; C_b; C_c]: subtract row a, then Cramer's
        # rule on the 2 x 2 system (N_b - N_a) . u = C_b - C_a, (N_c - N_a) . u = C_c - C_a
        ab, ac = N[:, b] - N[:, a], N[:, c] - N[:, a]
        cb, cc = C[:, b] - C[:, a], C[:, c] - C[:, a]
        det = ab[..., 0] * ac[..., 1] - ac[..., 0] * ab[..., 1]
        ok = valid[:, a] & valid[:, b] & valid[:, c] & (np.abs(det) > 1e-12)
        safe = np.where(ok, det, 1.0)
        ux = (cb * ac[..., 1] - cc * ab[..., 1]) / safe
        uy = (ab[..., 0] * cc - ac[..., 0] * cb) / safe
        cands.append(np.stack([ux, uy], axis=-1))
        oks.append(ok)
    cand = np.concatenate(cands, axis=1)
    cand_ok = np.concatenate(oks, axis=1)
    cand = np.where(cand_ok[..., None], cand, 0.0)
    short = np.where(cand_ok, _shortfall(cand, N, C, valid), np.inf)
    pick = np.argmin(short, axis=1)
    rows = np.arange(q)
    return cand[rows, pick], short[rows, pick]
