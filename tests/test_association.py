"""Gating, GNN and JPDA (agent.tracking.association) against closed forms and brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.stats import chi2

from agent.tracking import association as A

SETTINGS = settings(derandomize=True, max_examples=150, deadline=None)


def test_gate_threshold_is_the_chi_square_quantile():
    for p in (0.5, 0.9, 0.99, 0.999):
        assert A.gate_threshold(p, 2) == pytest.approx(chi2.ppf(p, 2), rel=1e-12)
        assert A.gate_threshold(p, 4) == pytest.approx(chi2.ppf(p, 4), rel=1e-12)
    with pytest.raises(ValueError, match="gate probability"):
        A.gate_threshold(1.0)


@SETTINGS
@given(st.floats(1e-4, 1 - 1e-4), st.integers(1, 3000))
def test_the_gate_is_scipys_quantile_for_every_even_dof(p, half_dof):
    assert A.gate_threshold(p, 2 * half_dof) == pytest.approx(chi2.ppf(p, 2 * half_dof), rel=1e-10)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.integers(1, 5))
def test_innovations_are_the_mahalanobis_distance(seed, t, m):
    rng = np.random.default_rng(seed)
    zhat = rng.normal(0, 10, (t, 2))
    a = rng.normal(size=(t, 2, 2))
    hph = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(2)
    z = rng.normal(0, 10, (m, 2))
    r = rng.uniform(0.5, 4, m)[:, None, None] * np.eye(2)
    inn = A.innovations(zhat, hph, z, r)
    for i in range(t):
        for j in range(m):
            y = z[j] - zhat[i]
            s = hph[i] + r[j]
            assert inn.d2[i, j] == pytest.approx(y @ np.linalg.solve(s, y), rel=1e-9)
            assert inn.log_det_s[i, j] == pytest.approx(math.log(np.linalg.det(s)), rel=1e-9, abs=1e-12)


def brute_force_gnn(d2, gated):
    """Every partial matching of gated pairs: the most pairs, then the least summed cost."""
    t, m = d2.shape
    best = (0, 0.0)
    for perm in itertools.permutations(list(range(m)) + [-1] * t, t):
        pairs = [(i, j) for i, j in enumerate(perm) if j >= 0 and gated[i, j]]
        if len({j for _, j in pairs}) != len(pairs):
            continue
        score = (len(pairs), sum(d2[i, j] for i, j in pairs))
        if score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
            best = score
    return best


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.integers(1, 4), st.floats(0.2, 1.0))
def test_gnn_is_the_brute_force_optimum(seed, t, m, density):
    rng = np.random.default_rng(seed)
    d2 = rng.uniform(0, 10, (t, m))
    gated = rng.random((t, m)) < density
    pairs = A.gnn(d2, gated)
    assert all(gated[i, j] for i, j in pairs)
    assert len({i for i, _ in pairs}) == len(pairs) == len({j for _, j in pairs})
    n, cost = brute_force_gnn(d2, gated)
    assert len(pairs) == n
    assert sum(d2[i, j] for i, j in pairs) == pytest.approx(cost, abs=1e-9)


def test_gnn_of_nothing_gated_is_empty():
    assert A.gnn(np.ones((2, 3)), np.zeros((2, 3), dtype=bool)) == []
    assert A.gnn(np.zeros((0, 3)), np.zeros((0, 3), dtype=bool)) == []


def test_clusters_are_the_connected_components():
    g = np.array([[1, 1, 0, 0],
                  [0, 1, 0, 0],
                  [0, 0, 0, 1],
                  [0, 0, 0, 0]], dtype=bool)
    got = [(r.tolist(), c.tolist()) for r, c in A.clusters(g)]
    assert got == [([0, 1], [0, 1]), ([2], [3])]


def one_by_one(d2, log_det, pd=0.9, pg=0.99, lam=1e-4):
    inn = A.Innovations(y=np.zeros((1, 1, 2)), s=np.zeros((1, 1, 2, 2)), d2=np.array([[d2]]),
                        log_det_s=np.array([[log_det]]))
    return A.jpda(inn, np.array([[True]]), np.array([pd]), pg, lam)


@pytest.mark.parametrize("d2, pd, lam", [(0.5, 0.9, 1e-4), (8.0, 0.9, 1e-4), (2.0, 0.5, 1e-2), (0.0, 1.0, 1e-6)])
def test_jpda_one_track_one_detection_is_the_closed_form(d2, pd, lam):
    pg, det_s = 0.99, 9.0
    w = one_by_one(d2, math.log(det_s), pd, pg, lam)
    # beta = (Pd N / lambda) / (Pd N / lambda + 1 - Pd Pg), N = exp(-d2/2) / (2 pi sqrt det S)
    n = math.exp(-0.5 * d2) / (2 * math.pi * math.sqrt(det_s))
    a = pd * n / lam
    assert w.beta[0, 0] == pytest.approx(a / (a + 1 - pd * pg), rel=1e-12)
    assert w.beta[0, 0] + w.beta_miss[0] == pytest.approx(1.0, abs=1e-15)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 8), st.integers(1, 6))
def test_jpda_weights_sum_to_one_and_match_event_enumeration(seed, t, m):
    rng = np.random.default_rng(seed)
    zhat = rng.uniform(0, 30, (t, 2))
    hph = rng.uniform(1, 9, t)[:, None, None] * np.eye(2)
    z = rng.uniform(0, 30, (m, 2))
    r = np.full(m, 2.0)[:, None, None] * np.eye(2)
    inn = A.innovations(zhat, hph, z, r)
    gated = A.gate(inn.d2, A.gate_threshold(0.99))
    pd = rng.uniform(0.5, 1.0, t)
    lam = 1e-3
    w = A.jpda(inn, gated, pd, 0.99, lam)
    assert w.fallbacks == 0
    np.testing.assert_allclose(w.beta.sum(axis=1) + w.beta_miss, 1.0, atol=1e-12)
    assert (w.beta.sum(axis=0) <= 1.0 + 1e-12).all()
    assert (w.beta[~gated] == 0.0).all() and (w.beta >= 0).all()
    # the same marginals from a plain enumeration over all tracks at once (no clusters)
    weights = {}
    for perm in itertools.product(*[[-1] + np.flatnonzero(gated[i]).tolist() for i in range(t)]):
        used = [j for j in perm if j >= 0]
        if len(used) != len(set(used)):
            continue
        lw = 1.0
        for i, j in enumerate(perm):
            if j < 0:
                lw *= 1 - pd[i] * 0.99
            else:
                n = math.exp(-0.5 * inn.d2[i, j] - inn.log_det_s[i, j] / 2) / (2 * math.pi)
                lw *= pd[i] * n / lam
        weights[perm] = lw
    total = sum(weights.values())
    beta = np.zeros((t, m))
    for perm, lw in weights.items():
        for i, j in enumerate(perm):
            if j >= 0:
                beta[i, j] += lw / total
    np.testing.assert_allclose(w.beta, beta, rtol=1e-9, atol=1e-12)


def test_jpda_falls_back_to_gnn_for_a_big_cluster_and_counts_it():
    t = A.JPDA_MAX_DETECTIONS + 1
    zhat = np.array([[float(i), 0.0] for i in range(t)])
    hph = np.repeat(np.eye(2)[None] * 4.0, t, axis=0)
    z = zhat + 0.1
    inn = A.innovations(zhat, hph, z, np.repeat(np.eye(2)[None], t, axis=0))
    gated = A.gate(inn.d2, A.gate_threshold(0.99))
    assert len(A.clusters(gated)) == 1
    w = A.jpda(inn, gated, np.full(t, 0.9), 0.99, 1e-4)
    assert w.fallbacks == 1
    hard = np.zeros((t, t))
    for i, j in A.gnn(inn.d2, gated):
        hard[i, j] = 1.0
    np.testing.assert_array_equal(w.beta, hard)
    np.testing.assert_array_equal(w.beta_miss, 1.0 - hard.sum(axis=1))
