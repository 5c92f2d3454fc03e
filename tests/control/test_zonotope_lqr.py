"""Zonotopes against vertex enumeration, sampling and LPs; LQR against Riccati iteration."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tubempc.control.lqr import dlqr
from tubempc.control.zonotope import DIRECT_FACET_SUBSETS, Zonotope, _det, box_tube_support
from tubempc.vehicle import nominal_model

finite = st.floats(-3.0, 3.0, allow_nan=False)


def _vertices(z):
    """All c + G xi with xi in {-1, 1}^m (the zonotope's vertices are among them)."""
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=z.G.shape[1])))
    return z.c + signs @ z.G.T


def zonotopes(n):
    return st.builds(lambda c, G: Zonotope(c, G), arrays(float, n, elements=finite),
                     st.integers(1, 5).flatmap(lambda m: arrays(float, (n, m), elements=finite)))


@settings(max_examples=60, deadline=None)
@given(zonotopes(2), arrays(float, 2, elements=finite))
def test_support_equals_vertex_enumeration_2d(z, a):
    assert z.support(a) == pytest.approx(np.max(_vertices(z) @ a), abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(zonotopes(4), arrays(float, 4, elements=finite), arrays(float, (4, 4), elements=finite))
def test_linear_map_and_sum_supports_4d(z, a, M):
    mapped = z.linear_map(M)
    assert mapped.support(a) == pytest.approx(np.max(_vertices(z) @ (M.T @ a)), abs=1e-8)
    both = z.minkowski_sum(mapped)
    assert both.support(a) == pytest.approx(z.support(a) + mapped.support(a), abs=1e-8)


@settings(max_examples=30, deadline=None)
@given(zonotopes(3))
def test_interval_hull_is_support_along_axes(z):
    lo, hi = z.interval_hull()
    for i in range(3):
        e = np.eye(3)[i]
        assert hi[i] == pytest.approx(np.max(_vertices(z) @ e), abs=1e-9)
        assert lo[i] == pytest.approx(np.min(_vertices(z) @ e), abs=1e-9)


def test_sampled_points_are_inside_by_lp_and_support():
    rng = np.random.default_rng(1)
    z = Zonotope(rng.normal(size=3), rng.normal(size=(3, 6)))
    pts = z.c + rng.uniform(-1, 1, size=(200, 6)) @ z.G.T
    assert z.contains(pts[:20]).all()
    dirs = rng.normal(size=(50, 3))
    assert (pts @ dirs.T <= np.array([z.support(d) for d in dirs]) + 1e-12).all()
    outside = z.c + 1.01 * np.diag(z.interval_hull()[1] - z.c)  # beyond the hull corners
    assert not z.contains(outside).any()


def _gauge(z, x):
    """min t s.t. x - c = G xi, |xi| <= t: an LP of another form than `contains_by_lp`."""
    from scipy.optimize import linprog

    m = z.G.shape[1]
    cost = np.zeros(m + 1)
    cost[-1] = 1.0
    rows = np.vstack((np.hstack((np.eye(m), -np.ones((m, 1)))),
                      np.hstack((-np.eye(m), -np.ones((m, 1))))))
    A_eq = np.hstack((z.G, np.zeros((len(x), 1))))
    res = linprog(cost, A_ub=rows, b_ub=np.zeros(2 * m), A_eq=A_eq, b_eq=x - z.c,
                  bounds=[(None, None)] * m + [(0, None)], method="highs")
    return res.fun if res.status == 0 else np.inf


@pytest.mark.parametrize("n, m", [(2, 3), (3, 5), (4, 4), (4, 9), (4, 16)])
def test_facet_membership_equals_an_lp_gauge(n, m):
    """Points with gauge 1 -+ 1e-6 or further are classified as the LP classifies them; the
    facet offsets are the support function along the normals."""
    rng = np.random.default_rng(n * 100 + m)
    z = Zonotope(rng.normal(size=n), rng.normal(size=(n, m)))
    V, h = z.facets
    np.testing.assert_allclose(h, [z.support(v) - v @ z.c for v in V], rtol=1e-12)
    lo, hi = z.interval_hull()
    pts = np.vstack((rng.uniform(lo, hi, size=(150, n)),  # mostly outside
                     z.c + rng.uniform(-1.05, 1.05, size=(150, m)) @ z.G.T))  # mostly inside
    gauges = np.array([_gauge(z, p) for p in pts])
    clear = np.abs(gauges - 1.0) > 1e-6
    assert clear.sum() > 250 and 0.2 < (gauges < 1).mean() < 0.8
    np.testing.assert_array_equal(z.contains(pts)[clear], gauges[clear] <= 1.0)
    np.testing.assert_array_equal(z.contains_by_lp(pts[:40])[clear[:40]],
                                  gauges[:40][clear[:40]] <= 1.0)


@pytest.mark.parametrize("n, m", [(4, 24), (4, 80), (3, 70)])
def test_sandwich_membership_equals_an_lp_gauge(n, m):
    """With too many generators for the direct facet test, `contains` (hull, enclosing and
    enclosed zonotopes, LPs for the rest) classifies points as the gauge LP does, on points
    spread across the boundary; the facet test of the whole zonotope agrees as well."""
    rng = np.random.default_rng(n * 1000 + m)
    G = rng.normal(size=(n, m)) * 0.9 ** np.arange(m)  # decaying, as A_K^j W
    z = Zonotope(rng.normal(size=n), G)
    assert math.comb(m, n - 1) > DIRECT_FACET_SUBSETS
    d = rng.normal(size=(300, n))  # directions, scaled to gauges 0.5 .. 1.5
    gauges = rng.uniform(0.5, 1.5, size=300)
    pts = z.c + d * (gauges / np.array([_gauge(z, z.c + v) for v in d]))[:, None]
    clear = np.abs(gauges - 1.0) > 1e-6
    got = z.contains(pts)
    np.testing.assert_array_equal(got[clear], gauges[clear] <= 1.0)
    V, h = z.facets
    np.testing.assert_array_equal(got[clear], (np.abs((pts - z.c) @ V.T) <= h).all(axis=1)[clear])


@settings(max_examples=30, deadline=None)
@given(zonotopes(3), st.sampled_from([1.0, 1.5, 2.0]))
def test_inner_is_enclosed_and_reduce_encloses(z, order):
    """`inner` lies inside (support never larger, its vertices pass the LP) and `reduce`
    outside (support never smaller)."""
    inner, outer = z.inner(order), z.reduce(order)
    assert inner.G.shape[1] <= max(int(np.floor(order * 3)), 1)
    for a in np.random.default_rng(0).normal(size=(30, 3)):
        assert inner.support(a) <= z.support(a) + 1e-9 <= outer.support(a) + 2e-9
    if inner.G.shape[1] <= 6:
        assert z.contains_by_lp(_vertices(inner), tol=1e-7).all()


def test_vertices_of_a_zonotope_with_duplicate_generators_are_inside():
    """Hypothesis found it: HiGHS' presolve (merging the two equal generators) called two of
    these vertices infeasible; every vertex c + G xi, xi in {-1, 1}^m, is inside."""
    G = np.array([[0.0, 0.0, 0.0, -2.0, -2.0], [-2.0, -2.0, -2.0, 1.5, -2.0],
                  [0.0, -2.0, -2.0, -2.0, -2.0]])
    z = Zonotope(np.zeros(3), G)
    assert z.contains_by_lp(_vertices(z), tol=1e-9).all()
    assert z.contains(_vertices(z)).all()
    assert not z.contains_by_lp(1.01 * _vertices(z)[[0, -1]]).any()  # beyond the extreme ones


def test_closed_form_determinants_equal_numpy():
    M = np.random.default_rng(3).normal(size=(50, 3, 3))
    for d in (1, 2, 3):
        np.testing.assert_allclose(_det(M[:, :d, :d]), np.linalg.det(M[:, :d, :d]),
                                   rtol=1e-12, atol=1e-12)


def test_degenerate_zonotopes_fall_back_to_the_lp():
    flat = Zonotope(np.zeros(3), np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    assert flat.facets is None
    np.testing.assert_array_equal(flat.contains(np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.1]])),
                                  [True, False])


@settings(max_examples=30, deadline=None)
@given(zonotopes(2), st.sampled_from([1.0, 1.5, 2.0]))
def test_reduction_encloses_the_original(z, order):
    r = z.reduce(order)
    assert r.G.shape[1] == min(z.G.shape[1], int(np.floor(order * 2)))
    for a in np.random.default_rng(0).normal(size=(30, 2)):
        assert r.support(a) >= z.support(a) - 1e-9


def test_box_tube_support_equals_enumeration_and_contains_trajectories():
    M = nominal_model(22.2)
    K, _ = dlqr(M.A_d, M.B_d, np.diag([10.0, 10.0, 1.0, 1.0]), np.array([[100.0]]))
    A_K = M.A_d + M.B_d @ K
    w_bar = np.array([0.01, 0.003, 0.02, 0.03])
    powers = [np.linalg.matrix_power(A_K, j) for j in range(4)]
    tube = Zonotope.box(w_bar)
    for P in powers[1:]:
        tube = tube.minkowski_sum(Zonotope.box(w_bar).linear_map(P))
    rng = np.random.default_rng(2)
    for a in rng.normal(size=(10, 4)):
        assert box_tube_support(powers, w_bar, a) == pytest.approx(
            np.max(_vertices(tube) @ a), rel=1e-12, abs=1e-14)
    # x~+ = A_K x~ + w, w drawn from W (vertices included): the 4-step error stays in the tube.
    a_dirs = rng.normal(size=(20, 4))
    h = np.array([box_tube_support(powers, w_bar, a) for a in a_dirs])
    for _ in range(10_000 // 4):
        x = np.zeros(4)
        for _ in range(4):
            w = w_bar * (rng.choice([-1.0, 1.0], 4) if rng.random() < 0.5
                         else rng.uniform(-1, 1, 4))
            x = A_K @ x + w
        assert (a_dirs @ x <= h + 1e-12).all()


@pytest.mark.parametrize("v_x", [16.7, 22.2, 33.3])
def test_dlqr_matches_riccati_iteration(v_x):
    M = nominal_model(v_x)
    Q, R = np.diag([10.0, 10.0, 1.0, 1.0]), np.array([[100.0]])
    K, P = dlqr(M.A_d, M.B_d, Q, R)
    X = Q.copy()  # independent: iterate the Riccati difference equation to its fixed point
    for _ in range(20000):
        G = M.B_d.T @ X @ M.A_d
        X_new = Q + M.A_d.T @ X @ M.A_d - G.T @ np.linalg.solve(R + M.B_d.T @ X @ M.B_d, G)
        if np.max(np.abs(X_new - X)) < 1e-12 * np.max(np.abs(X)):
            X = X_new
            break
        X = X_new
    np.testing.assert_allclose(P, X, rtol=1e-8)
    K_iter = -np.linalg.solve(R + M.B_d.T @ X @ M.B_d, M.B_d.T @ X @ M.A_d)
    np.testing.assert_allclose(K, K_iter, rtol=1e-7)
    assert max(abs(np.linalg.eigvals(M.A_d + M.B_d @ K))) < 1.0
