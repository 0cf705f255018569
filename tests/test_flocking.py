"""The flocking law (eqs. 4-7) against closed forms and its own properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.core.dynamics import step
from fdi.core.flocking import (
    SCALAR_EXACT,
    SCALAR_MAX_PAIRS,
    FlockParams,
    adjacency,
    bump,
    control_input,
    control_input_dense,
    control_input_one,
    neighbour_pairs,
    over_rows,
    pair_terms,
    phi,
    phi_alpha,
    sigma_grad,
    sigma_norm,
    sigma_norm_scalar,
    sq_norm,
    table_input,
    table_input_python,
    table_input_small,
    times_rows,
)
from fdi.core.kernels import COMPILED

P = FlockParams()
coord = st.floats(-20, 20, allow_nan=False)


def test_paper_defaults() -> None:
    assert (P.d, P.r, P.eps, P.a, P.b, P.h) == (7.0, 8.4, 0.1, 5.0, 5.0, 0.2)
    assert math.isclose(P.c2_alpha, 2 * math.sqrt(P.c1_alpha))
    assert math.isclose(P.c2_gamma, 2 * math.sqrt(P.c1_gamma))


def test_phi_alpha_zero_at_lattice_distance() -> None:
    assert abs(phi_alpha(np.array([P.d_alpha]), P)[0]) < 1e-12
    # repulsive inside d, attractive between d and r
    s_in = sigma_norm_scalar(6.0, P.eps)
    s_out = sigma_norm_scalar(8.0, P.eps)
    assert phi_alpha(np.array([s_in]), P)[0] < 0 < phi_alpha(np.array([s_out]), P)[0]


def test_phi_closed_form_even_sigmoid() -> None:
    z = np.linspace(-5, 5, 101)
    np.testing.assert_allclose(phi(z, 5.0, 5.0), 5.0 * z / np.sqrt(1 + z * z), atol=1e-15)


def test_bump_values() -> None:
    np.testing.assert_array_equal(bump(np.array([0.0, 0.1, 0.19999]), 0.2), [1.0, 1.0, 1.0])
    assert bump(np.array([1.0]), 0.2)[0] == 0.0
    assert bump(np.array([1.5, 7.0]), 0.2).tolist() == [0.0, 0.0]
    assert math.isclose(bump(np.array([0.6]), 0.2)[0], 0.5, abs_tol=1e-15)


@given(st.floats(0.0, 1.5), st.floats(0.05, 0.95))
def test_bump_continuous_and_bounded(x: float, h: float) -> None:
    delta = 1e-7
    a, b = bump(np.array([x, x + delta]), h)
    assert 0.0 <= a <= 1.0
    # Lipschitz with constant pi / (2 (1 - h)) on its ramp, flat elsewhere.
    assert abs(a - b) <= math.pi / (2 * (1 - h)) * delta + 1e-15


@given(coord, coord)
def test_sigma_norm_gradient_matches_finite_differences(x: float, y: float) -> None:
    z = np.array([x, y])
    g = sigma_grad(z, P.eps)
    h = 1e-6
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    fd = np.array([
        (sigma_norm(z + ex, P.eps) - sigma_norm(z - ex, P.eps)) / (2 * h),
        (sigma_norm(z + ey, P.eps) - sigma_norm(z - ey, P.eps)) / (2 * h),
    ])
    np.testing.assert_allclose(g, fd, atol=1e-6)



@given(st.lists(st.tuples(st.floats(-1e150, 1e150, allow_nan=False),
                          st.floats(-1e150, 1e150, allow_nan=False)), max_size=40))
def test_sq_norm_is_the_einsum_it_replaces_bit_for_bit(rows: list[tuple[float, float]]) -> None:
    z = np.array(rows, dtype=float).reshape(-1, 2)
    assert np.array_equal(sq_norm(z), np.einsum("ik,ik->i", z, z))
    assert np.array_equal(sq_norm(z[::-1]), np.einsum("ik,ik->i", z[::-1], z[::-1]))


finite = st.floats(-1e150, 1e150, allow_nan=False)


@given(st.lists(st.tuples(finite, finite, finite), max_size=40),
       st.lists(finite, min_size=3, max_size=3))
def test_row_scaling_is_the_broadcast_it_replaces_bit_for_bit(
        rows: list[tuple[float, float, float]], outer: list[float]) -> None:
    a = np.array(rows, dtype=float).reshape(-1, 3)
    z, s = a[:, :2], a[:, 2]
    with np.errstate(all="ignore"):
        assert np.array_equal(times_rows(s, z), s[:, None] * z, equal_nan=True)
        assert np.array_equal(over_rows(z, s), z / s[:, None], equal_nan=True)
        # Leading axes broadcast: (3, m) scalars times (m, 2) vectors, as the tracker uses.
        k = np.array(outer)[:, None] * s[None, :]
        assert np.array_equal(times_rows(k, z), k[:, :, None] * z, equal_nan=True)

def test_no_interaction_at_or_beyond_r() -> None:
    dp = np.array([[P.r, 0.0], [0.0, 8.5], [30.0, 1.0]])
    dv = np.ones_like(dp) * 3.0
    np.testing.assert_array_equal(pair_terms(dp, dv, P), 0.0)
    assert adjacency(dp, P).tolist() == [0.0, 0.0, 0.0]
    # Two robots 8.5 m apart feel only the leader.
    p = np.array([[0.0, 0.0], [8.5, 0.0]])
    v = np.array([[1.0, 0.0], [-1.0, 2.0]])
    u = control_input(p, v, np.zeros(2), np.zeros(2), P)
    lone0 = control_input_one(p[0], v[0], np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(2),
                              np.zeros(2), P)
    np.testing.assert_array_equal(u[0], lone0)


@given(coord, coord, coord, coord, coord, coord, coord, coord)
@settings(max_examples=200)
def test_alpha_terms_of_a_pair_are_equal_and_opposite(x1: float, y1: float, x2: float,
                                                      y2: float, a: float, b: float,
                                                      c: float, d: float) -> None:
    dp = np.array([[x2 - x1, y2 - y1]])
    dv = np.array([[c - a, d - b]])
    ij = pair_terms(dp, dv, P)
    ji = pair_terms(-dp, -dv, P)
    np.testing.assert_allclose(ij, -ji, atol=1e-12)


def test_two_robots_settle_at_lattice_distance() -> None:
    # Without the leader nothing confines the pair: from deep inside d (< 6.2 m with
    # these gains) the repulsion throws them past r, where the law no longer acts.
    prm = FlockParams(c1_gamma=0.0, c2_gamma=0.0)
    for start in (6.5, 7.5, 8.0, 8.3):
        p = np.array([[0.0, 0.0], [start, 0.0]])
        v = np.zeros((2, 2))
        for _ in range(3000):
            u = control_input(p, v, np.zeros(2), np.zeros(2), prm)
            p, v = step(p, v, u, 0.01)
        assert abs(np.linalg.norm(p[1] - p[0]) - prm.d) < 1e-3, start
        assert np.abs(v).max() < 1e-3


def test_kdtree_law_equals_dense_law() -> None:
    rng = np.random.default_rng(7)
    p = rng.uniform(0, 40, (60, 2))
    v = rng.normal(0, 3, (60, 2))
    pg, vg = np.array([20.0, 20.0]), np.array([16.0, 0.0])
    np.testing.assert_allclose(control_input(p, v, pg, vg, P),
                               control_input_dense(p, v, pg, vg, P), atol=1e-10)


def test_per_robot_form_is_bit_identical_to_the_batch() -> None:
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 25, (30, 2))
    v = rng.normal(0, 2, (30, 2))
    pg, vg = np.array([10.0, 10.0]), np.array([16.0, 0.0])
    batch = control_input(p, v, pg, vg, P)
    i, j = neighbour_pairs(p, P.r)
    for r in range(30):
        nb = j[i == r]
        one = control_input_one(p[r], v[r], p[nb], v[nb], pg, vg, P)
        assert np.array_equal(one, batch[r]), r


def test_libm_cosine_is_numpy_s_here() -> None:
    # Where it is not, robot_command falls back to the numpy law; on the machines the
    # project runs on (glibc, no AVX-512 cosine) the fast path is in use.
    assert SCALAR_EXACT


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 4), st.integers(0, SCALAR_MAX_PAIRS), st.integers(0, 2**32 - 1),
       st.floats(0.5, 12.0))
def test_scalar_law_is_the_numpy_law_bit_for_bit(q: int, m: int, seed: int,
                                                  spread: float) -> None:
    rng = np.random.default_rng(seed)
    params = FlockParams()
    p = rng.uniform(0, spread, size=(q, 2))
    v = rng.normal(size=(q, 2))
    owner = np.sort(rng.integers(0, q, size=m))
    # Neighbours in the ramp, on the lattice, at and beyond r: every branch of rho_h.
    dist = rng.choice([rng.uniform(0, 1.5 * params.r), params.r, params.d, 0.0], size=m)
    ang = rng.uniform(0, 2 * np.pi, size=m)
    p_nbr = p[owner] + np.stack([dist * np.cos(ang), dist * np.sin(ang)], axis=1)
    v_nbr = rng.normal(size=(m, 2))
    lp, lv = rng.uniform(-20, 20, size=2), rng.normal(size=2)
    want = table_input(owner, p_nbr - p[owner], v_nbr - v[owner], p, v, lp, lv, params)
    for law in (table_input_python, table_input_small):
        got = law(owner, p_nbr, v_nbr, p, v, lp, lv, params)
        assert got.shape == want.shape == (q, 2)
        assert np.array_equal(got.view(np.int64), want.view(np.int64)), law.__name__


def test_the_compiled_kernels_are_built_and_in_use() -> None:
    # The install builds fdi.core._kernels; the law for small tables is then the kernel.
    assert COMPILED
    from fdi.core.kernels import compiled as _kernels

    params = FlockParams()
    owner = np.array([0, 0, 1])
    p, v = np.array([[0.0, 0.0], [3.0, 1.0]]), np.array([[1.0, 0.0], [0.5, 0.5]])
    p_nbr, v_nbr = np.array([[5.0, 1.0], [0.0, 40.0], [9.0, 1.5]]), np.zeros((3, 2))
    out = np.full((2, 2), np.nan)
    _kernels.table_input(owner, p_nbr, v_nbr, p, v, [2.0, 2.0], [1.0, 1.0], out,
                         params.kernel_consts)
    want = table_input_python(owner, p_nbr, v_nbr, p, v, np.array([2.0, 2.0]),
                              np.array([1.0, 1.0]), params)
    assert np.array_equal(out, want)
    # Strided views give the same numbers as their contiguous copies.
    wide = np.zeros((3, 4))
    wide[:, ::2] = p_nbr
    out2 = np.empty((2, 2))
    _kernels.table_input(owner, wide[:, ::2], v_nbr, p, v, [2.0, 2.0], [1.0, 1.0], out2,
                         params.kernel_consts)
    assert np.array_equal(out2, want)


@pytest.mark.parametrize("change", ["owner_range", "owner_dtype", "shape", "consts"])
def test_the_kernel_refuses_bad_arguments_with_a_clear_error(change: str) -> None:
    from fdi.core.kernels import compiled as _kernels

    params = FlockParams()
    args = [np.array([0, 1]), np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)),
            np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.empty((2, 2)),
            params.kernel_consts]
    if change == "owner_range":
        args[0] = np.array([0, 2])
    elif change == "owner_dtype":
        args[0] = np.array([0.0, 1.0])
    elif change == "shape":
        args[1] = np.zeros((3, 2))
    else:
        args[8] = params.kernel_consts[:-1]
    with pytest.raises((ValueError, TypeError)):
        _kernels.table_input(*args)


def test_neighbour_pairs_sorted_directed_open_ball() -> None:
    p = np.array([[0.0, 0.0], [8.4, 0.0], [1.0, 0.0], [50.0, 50.0]])
    i, j = neighbour_pairs(p, 8.4)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 2), (1, 2), (2, 0), (2, 1)]


def test_neighbour_list_gives_the_k_d_tree_pairs_tick_after_tick() -> None:
    # Robots moving (and accelerating) like a forming flock: the Verlet list must give
    # exactly neighbour_pairs' answer at every tick while rebuilding only now and then.
    from fdi.core.flocking import NeighbourList, neighbour_pairs

    rng = np.random.default_rng(11)
    n, radius = 300, 16.8
    p = rng.uniform(0.0, 160.0, size=(n, 2))
    v = rng.normal(0.0, 8.0, size=(n, 2))
    nl = NeighbourList(radius)
    for _ in range(300):
        v += rng.normal(0.0, 3.0, size=(n, 2)) * 0.01
        p = p + v * 0.01
        i, j = nl.pairs(p)
        i0, j0 = neighbour_pairs(p, radius)
        assert np.array_equal(i, i0) and np.array_equal(j, j0)
    assert 10 <= nl.rebuilds <= 150  # rebuilt on movement, not every tick
    # a jump larger than the skin forces a rebuild at once
    before = nl.rebuilds
    p = p + 5.0
    p[0] += 30.0
    i, j = nl.pairs(p)
    assert nl.rebuilds == before + 1
    assert np.array_equal(np.stack([i, j]), np.stack(neighbour_pairs(p, radius)))
