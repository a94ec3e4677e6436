import math

import numpy as np
import pytest

from experiments.analysis.ospa import gospa, ospa, ospa_result

EMPTY = np.zeros((0, 2))


def test_both_empty_is_zero():
    assert ospa(EMPTY, EMPTY) == 0.0
    g = gospa([], [])
    assert (g.distance, g.localisation, g.missed, g.false) == (0.0, 0.0, 0.0, 0.0)


def test_one_empty_conventions():
    pts = [[0.0, 0.0], [5.0, 5.0], [10.0, 0.0]]
    assert ospa(pts, EMPTY, c_m=100.0, p=2) == 100.0
    assert ospa(EMPTY, pts, c_m=40.0, p=1) == 40.0
    # (c^p / 2 * n)^(1/p) = sqrt(5000 * 3)
    g = gospa(pts, EMPTY, c_m=100.0, p=2)
    assert g.distance == pytest.approx(math.sqrt(15000.0), rel=1e-12)
    assert (g.n_missed, g.n_false, g.missed, g.false) == (3, 0, 15000.0, 0.0)
    g = gospa(EMPTY, pts[:2], c_m=100.0, p=2)
    assert g.distance == pytest.approx(100.0, rel=1e-12)
    assert (g.n_missed, g.n_false) == (0, 2)


def test_one_missed_target():
    truth = [[0.0, 0.0], [10.0, 0.0]]
    est = [[3.0, 4.0]]  # 5 m from the first target, sqrt(65) from the second
    # OSPA: ((5^2 + 100^2 * 1) / 2)^(1/2)
    assert ospa(truth, est) == pytest.approx(math.sqrt((25.0 + 10000.0) / 2.0), rel=1e-12)
    g = gospa(truth, est)
    # GOSPA: (5^2 + 100^2 / 2)^(1/2)
    assert g.distance == pytest.approx(math.sqrt(25.0 + 5000.0), rel=1e-12)
    assert g.localisation == pytest.approx(25.0)
    assert (g.missed, g.false, g.n_assigned, g.n_missed, g.n_false) == (5000.0, 0.0, 1, 1, 0)
    assert (g.c_m, g.p) == (100.0, 2.0)


def test_cut_off_reached():
    truth, est = [[0.0, 0.0]], [[200.0, 0.0]]
    assert ospa(truth, est, c_m=100.0) == pytest.approx(100.0)
    g = gospa(truth, est, c_m=100.0)
    assert g.distance == pytest.approx(100.0)
    assert (g.n_assigned, g.n_missed, g.n_false) == (0, 1, 1)
    assert g.localisation == 0.0 and g.missed == 5000.0 and g.false == 5000.0
    # below the cut-off the pair is assigned
    g = gospa(truth, [[60.0, 80.0]], c_m=101.0)
    assert (g.n_assigned, g.localisation) == (1, pytest.approx(10000.0))


def test_two_by_two_needs_optimal_assignment():
    # greedy nearest-first pairs (3,0)-(2,0) then (0,0)-(6,0): 1 + 36; optimal: 4 + 9
    truth = [[0.0, 0.0], [3.0, 0.0]]
    est = [[2.0, 0.0], [6.0, 0.0]]
    assert ospa(truth, est, p=2) == pytest.approx(math.sqrt(13.0 / 2.0), rel=1e-12)
    assert ospa(truth, est, p=1) == pytest.approx(2.5, rel=1e-12)
    g = gospa(truth, est, p=2)
    assert g.distance == pytest.approx(math.sqrt(13.0), rel=1e-12)
    assert (g.n_assigned, g.n_missed, g.n_false) == (2, 0, 0)
    r = ospa_result(truth, est, c_m=100.0, p=2)
    assert r.localisation == pytest.approx(6.5) and r.cardinality == 0.0
    assert (r.c_m, r.p) == (100.0, 2.0)


def _random_set(rng, max_n=5, spread=150.0):
    return rng.uniform(-spread, spread, size=(int(rng.integers(0, max_n + 1)), 2))


def test_metric_properties_on_random_sets():
    rng = np.random.default_rng(7)
    for _ in range(200):
        x, y, z = _random_set(rng), _random_set(rng), _random_set(rng)
        c, p = float(rng.uniform(10.0, 200.0)), float(rng.choice([1.0, 2.0, 3.0]))
        assert ospa(x, x, c, p) == 0.0
        assert gospa(x, x, c, p).distance == 0.0
        if len(x):
            moved = x.copy()
            moved[0, 0] += 0.5
            assert ospa(x, moved, c, p) > 0.0
            assert gospa(x, moved, c, p).distance > 0.0
        assert ospa(x, y, c, p) == pytest.approx(ospa(y, x, c, p), rel=1e-12, abs=1e-12)
        assert gospa(x, y, c, p).distance == pytest.approx(gospa(y, x, c, p).distance, rel=1e-12, abs=1e-12)
        assert ospa(x, z, c, p) <= ospa(x, y, c, p) + ospa(y, z, c, p) + 1e-9
        assert gospa(x, z, c, p).distance <= gospa(x, y, c, p).distance + gospa(y, z, c, p).distance + 1e-9
        assert 0.0 <= ospa(x, y, c, p) <= c + 1e-12
        g = gospa(x, y, c, p)
        assert g.distance ** p == pytest.approx(g.localisation + g.missed + g.false, rel=1e-9, abs=1e-9)
        assert g.n_assigned + g.n_missed == len(x) and g.n_assigned + g.n_false == len(y)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="shape"):
        ospa([[1.0, 2.0, 3.0]], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="cut-off"):
        ospa([[0.0, 0.0]], [[1.0, 1.0]], c_m=0.0)
    with pytest.raises(ValueError, match="order p"):
        gospa([[0.0, 0.0]], [[1.0, 1.0]], p=0.5)
    with pytest.raises(ValueError, match="non-finite"):
        gospa([[np.nan, 0.0]], [[1.0, 1.0]])


def test_gospa_closed_forms_and_its_assignment():
    from experiments.analysis.ospa import gospa_assignment
    c, p = 10.0, 2.0
    # one target, one track at d < c: localisation d^p, nothing missed or false
    g, pairs = gospa_assignment([[0.0, 0.0]], [[3.0, 4.0]], c, p)
    assert (g.distance, g.localisation, g.missed, g.false) == pytest.approx((5.0, 25.0, 0.0, 0.0))
    assert pairs.tolist() == [[0, 0]]
    # at d >= c: one missed and one false, c^p / 2 each; no pair
    g, pairs = gospa_assignment([[0.0, 0.0]], [[30.0, 40.0]], c, p)
    assert (g.localisation, g.missed, g.false) == pytest.approx((0.0, 50.0, 50.0))
    assert g.distance == pytest.approx(10.0) and pairs.shape == (0, 2)
    # two targets, three tracks (one far): sum of d^p + c^p / 2 per missed and false point
    g, pairs = gospa_assignment([[0.0, 0.0], [100.0, 0.0]], [[101.0, 0.0], [0.0, 2.0], [50.0, 50.0]], c, 1.0)
    assert (g.localisation, g.missed, g.false, g.n_false) == pytest.approx((3.0, 0.0, 5.0, 1))
    assert sorted(pairs.tolist()) == [[0, 1], [1, 0]]
    assert gospa([[0.0, 0.0]], [[3.0, 4.0]], c, p) == gospa_assignment([[0.0, 0.0]], [[3.0, 4.0]], c, p)[0]
