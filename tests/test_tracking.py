"""Target filters (thesis 3.8) and covariance intersection, against hand-computed numbers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from scipy.stats import chi2

from agent.tracking import kalman as T
from common.config import TrackingConfig
from common.messages import Detection, TrackEstimate, TrackTable
from common.motion import predict_gaussian, predict_reflected
from reference.kalman_reference import inv2

CFG = TrackingConfig(accel_sigma_mps2=0.3, init_velocity_sigma_mps=10.0)


def det(step, tid, x, y, var=4.0, sender="uav_0"):
    return Detection(sender=sender, step=step, target_id=tid, position_m=(x, y), variance_m2=var)


def random_spd(rng, n=4, scale=1.0):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + 0.05 * np.eye(n))


# --------------------------------------------------------------------------- Kalman equations


def test_first_detection_creates_the_track_prior():
    bank = T.update(T.TrackBank(), [det(3, 7, 10.0, 20.0, var=4.0)], CFG, 1.0)
    t = bank.tracks[7]
    assert bank.step == 3 and t.step == 3 and t.last_detection_step == 3
    np.testing.assert_array_equal(t.x, [10.0, 20.0, 0.0, 0.0])
    np.testing.assert_array_equal(t.P, np.diag([4.0, 4.0, 100.0, 100.0]))


def test_predict_and_update_match_hand_computed_numbers():
    # prior x = [10, 20, 0, 0], P = diag(4, 4, 100, 100); dt = 1, sigma_a = 0.3
    bank = T.update(T.TrackBank(), [det(0, 1, 10.0, 20.0, var=4.0)], CFG, 1.0)
    bank = T.predict_to(bank, 1, CFG, 1.0)
    t = bank.tracks[1]
    q = 0.09
    # per axis: P = F P F' + Q with F = [[1, 1], [0, 1]], Q = q [[1/4, 1/2], [1/2, 1]]
    pxx, pxv, pvv = 4.0 + 100.0 + q / 4, 100.0 + q / 2, 100.0 + q
    np.testing.assert_allclose(t.P[[0, 0, 2], [0, 2, 2]], [pxx, pxv, pvv], rtol=1e-12)
    np.testing.assert_allclose(t.P[[1, 1, 3], [1, 3, 3]], [pxx, pxv, pvv], rtol=1e-12)
    assert t.P[0, 1] == 0.0 and t.P[0, 3] == 0.0
    np.testing.assert_array_equal(t.x, [10.0, 20.0, 0.0, 0.0])

    bank = T.update(bank, [det(1, 1, 12.0, 19.0, var=4.0)], CFG, 1.0)
    t = bank.tracks[1]
    s = pxx + 4.0                       # S = H P H' + R
    kx, kv = pxx / s, pxv / s           # K = P H' S^-1
    # x = x + K (z - H x): residuals +2 in x, -1 in y
    np.testing.assert_allclose(t.x, [10.0 + 2 * kx, 20.0 - kx, 2 * kv, -kv], rtol=1e-12)
    # P = (I - K H) P: [[pxx - kx pxx, pxv - kx pxv], [., pvv - kv pxv]]
    np.testing.assert_allclose(t.P[[0, 0, 2], [0, 2, 2]], [pxx * (1 - kx), pxv * (1 - kx), pvv - kv * pxv],
                               rtol=1e-10)
    assert t.last_detection_step == 1 and t.applied == {("uav_0", 0, 1), ("uav_0", 1, 1)}


def test_covariance_stays_symmetric_positive_definite_over_long_runs():
    rng = np.random.default_rng(4)
    bank = T.TrackBank()
    truth = np.array([0.0, 0.0, 3.0, -2.0])
    f = np.array([[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    for k in range(3000):
        truth = f @ truth
        if k == 0 or rng.random() < 0.3:
            var = float(rng.choice([0.01, 4.0, 400.0]))
            z = truth[:2] + rng.normal(scale=np.sqrt(var), size=2)
            bank = T.update(bank, [det(k, 0, z[0], z[1], var=var)], CFG, 1.0)
        bank = T.predict_to(bank, k + 1, CFG, 1.0)
        p = bank.tracks[0].P
        assert np.array_equal(p, p.T), k
        assert np.linalg.eigvalsh(p)[0] > 0, k


def test_nees_is_inside_the_95_percent_chi_square_band():
    """200 Monte Carlo runs x 50 steps; truth from the filter's own model (F, Q = sigma^2 B B')."""
    runs, steps, dt = 200, 50, 1.0
    rng = np.random.default_rng(2024)
    f = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    b = np.array([[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]])
    var = rng.uniform(1.0, 25.0, size=(steps, runs))
    seen = rng.random((steps, runs)) < 0.7
    seen[0] = True
    truth = np.zeros((runs, 4))
    truth[:, 2:] = rng.normal(scale=CFG.init_velocity_sigma_mps, size=(runs, 2))
    bank = T.TrackBank()
    nees = np.zeros(steps)
    for k in range(steps):
        if k > 0:
            truth = truth @ f.T + rng.normal(scale=CFG.accel_sigma_mps2, size=(runs, 2)) @ b.T
            bank = T.predict_to(bank, k, CFG, dt)
        z = truth[:, :2] + rng.normal(size=(runs, 2)) * np.sqrt(var[k])[:, None]
        bank = T.update(bank, [det(k, i, z[i, 0], z[i, 1], var=var[k, i]) for i in range(runs) if seen[k, i]],
                        CFG, dt)
        e = np.array([bank.tracks[i].x - truth[i] for i in range(runs)])
        p = np.array([bank.tracks[i].P for i in range(runs)])
        nees[k] = np.mean(np.einsum("ri,ri->r", e, np.linalg.solve(p, e[..., None])[..., 0]))
    lo, hi = chi2.ppf([0.025, 0.975], 4 * runs) / runs
    inside = (nees >= lo) & (nees <= hi)
    # 95 % band per step: expect ~2.5 of 50 outside by chance; allow 6
    assert inside.sum() >= steps - 6, (nees, lo, hi)
    assert lo <= nees.mean() <= hi


def test_each_detection_key_is_applied_once_and_old_ones_are_skipped():
    bank = T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0)], CFG, 1.0)
    bank = T.update(bank, [det(1, 0, 1.0, 0.0), det(1, 0, 1.0, 0.0, sender="uav_1")], CFG, 1.0)
    before = bank.tracks[0]
    again = T.update(bank, [det(1, 0, 1.0, 0.0), det(1, 0, 1.0, 0.0, sender="uav_1")], CFG, 1.0)
    assert again.duplicates == 2 and again.tracks[0] is before
    bank = T.predict_to(bank, 3, CFG, 1.0)
    late = T.update(bank, [det(2, 0, 2.0, 0.0, sender="uav_2")], CFG, 1.0)
    assert late.out_of_sequence == 1
    np.testing.assert_array_equal(late.tracks[0].x, bank.tracks[0].x)


def test_detection_of_a_later_step_predicts_the_whole_bank_first():
    bank = T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0), det(0, 1, 50.0, 50.0)], CFG, 1.0)
    out = T.update(bank, [det(2, 0, 1.0, 1.0)], CFG, 1.0)
    assert out.step == 2 and out.tracks[0].step == 2 and out.tracks[1].step == 2
    ref = T.predict_to(bank, 2, CFG, 1.0)
    np.testing.assert_array_equal(out.tracks[1].P, ref.tracks[1].P)


def test_new_target_seen_at_an_older_step_is_created_and_predicted_to_the_bank():
    bank = T.predict_to(T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0)], CFG, 1.0), 4, CFG, 1.0)
    out = T.update(bank, [det(2, 9, 5.0, 5.0, sender="uav_1")], CFG, 1.0)
    t = out.tracks[9]
    assert t.step == 4 and t.last_detection_step == 2
    ref = T.predict_to(T.update(T.TrackBank(), [det(2, 9, 5.0, 5.0, sender="uav_1")], CFG, 1.0), 4, CFG, 1.0)
    np.testing.assert_array_equal(t.P, ref.tracks[9].P)


def test_applied_keys_are_bounded():
    bank = T.TrackBank()
    for k in range(40):
        bank = T.update(bank, [det(k, 0, float(k), 0.0), det(k, 0, float(k), 0.0, sender="uav_1")], CFG, 1.0)
    steps = {key[1] for key in bank.tracks[0].applied}
    assert min(steps) >= 39 - T.KEY_MEMORY_STEPS and len(bank.tracks[0].applied) <= 2 * (T.KEY_MEMORY_STEPS + 1)


def test_filters_do_not_run_backwards():
    with pytest.raises(ValueError, match="predict back"):
        T.predict_to(T.TrackBank(step=5), 4, CFG, 1.0)


# --------------------------------------------------------------------------- covariance intersection


def test_ci_satisfies_its_defining_equations_and_minimises_the_trace():
    rng = np.random.default_rng(7)
    for _ in range(200):
        pa, pb = random_spd(rng, scale=rng.uniform(0.1, 10)), random_spd(rng, scale=rng.uniform(0.1, 10))
        xa, xb = rng.normal(size=4), rng.normal(size=4)
        x, p, w = T.covariance_intersection(xa, pa, xb, pb)
        assert 0.0 <= w <= 1.0
        ia, ib = np.linalg.inv(pa), np.linalg.inv(pb)
        info = w * ia + (1 - w) * ib
        np.testing.assert_allclose(np.linalg.inv(p), info, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(x, np.linalg.solve(info, w * ia @ xa + (1 - w) * ib @ xb), rtol=1e-7, atol=1e-9)
        assert np.trace(p) <= min(np.trace(pa), np.trace(pb)) * (1 + 1e-12)

        def tr(v):
            return np.trace(np.linalg.inv(v * ia + (1 - v) * ib))

        best = minimize_scalar(tr, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-10})
        grid = min(tr(v) for v in np.linspace(0, 1, 201))
        assert np.trace(p) <= min(best.fun, grid) * (1 + 1e-9)


def test_ci_never_claims_the_independent_fusion_information():
    rng = np.random.default_rng(8)
    for _ in range(200):
        pa, pb = random_spd(rng), random_spd(rng, scale=rng.uniform(0.1, 10))
        _, p, _ = T.covariance_intersection(np.zeros(4), pa, np.zeros(4), pb)
        independent = np.linalg.inv(np.linalg.inv(pa) + np.linalg.inv(pb))
        assert np.linalg.eigvalsh(p - independent)[0] >= -1e-9 * np.trace(p)


def test_ci_is_consistent_for_any_cross_correlation():
    """For joint error covariances [[Pa, Pab], [Pab', Pb]], the fused error covariance is <= P."""
    rng = np.random.default_rng(9)
    for _ in range(300):
        j = random_spd(rng, n=8, scale=rng.uniform(0.1, 5))
        if rng.random() < 0.3:  # fully correlated: the same errors
            j = np.block([[j[:4, :4], j[:4, :4]], [j[:4, :4], j[:4, :4]]])
        pa, pb = j[:4, :4], j[4:, 4:]
        _, p, w = T.covariance_intersection(np.zeros(4), pa, np.zeros(4), pb)
        m = np.hstack([w * p @ np.linalg.inv(pa), (1 - w) * p @ np.linalg.inv(pb)])
        actual = m @ j @ m.T
        assert np.linalg.eigvalsh(p - actual)[0] >= -1e-8 * np.trace(p)


def test_ci_end_points_return_the_inputs():
    pa = np.diag([1.0, 1.0, 2.0, 2.0])
    pb = 3.0 * pa
    x, p, w = T.covariance_intersection(np.ones(4), pa, np.zeros(4), pb)
    assert w == 1.0
    np.testing.assert_array_equal(p, pa)
    np.testing.assert_array_equal(x, np.ones(4))
    x, p, w = T.covariance_intersection(np.ones(4), pb, np.zeros(4), pa)
    assert w == 0.0
    np.testing.assert_array_equal(x, np.zeros(4))


def test_ci_rejects_non_positive_definite():
    with pytest.raises(ValueError, match="positive definite"):
        T.covariance_intersection(np.zeros(4), -np.eye(4), np.zeros(4), np.eye(4))


# --------------------------------------------------------------------------- fuse


def estimate(tid, step, x, p, last=None):
    return TrackEstimate(target_id=tid, step=step, state=np.asarray(x, float), covariance=np.asarray(p, float),
                         last_detection_step=step if last is None else last)


def test_fuse_adopts_a_peer_track_predicted_to_our_step():
    bank = T.TrackBank(step=5)
    e = estimate(3, 4, [1.0, 2.0, 1.0, 0.0], np.diag([4.0, 4.0, 1.0, 1.0]))
    out = T.fuse(bank, [TrackTable.of([e])], CFG, 1.0)
    ref = T.predict_to(T.TrackBank(tracks={3: T.Track(3, e.state, e.covariance, 4, 4)}, step=4), 5, CFG, 1.0)
    t = out.tracks[3]
    assert t.step == 5 and t.last_detection_step == 4
    np.testing.assert_allclose(t.x, [2.0, 2.0, 1.0, 0.0])
    np.testing.assert_allclose(t.P, ref.tracks[3].P, rtol=1e-12)


def test_fuse_with_a_dominated_estimate_keeps_our_track():
    bank = T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0), det(0, 0, 1.0, 0.0, sender="b")], CFG, 1.0)
    ours = bank.tracks[0]
    worse = estimate(0, 0, ours.x + 1.0, ours.P * 2.0, last=0)
    same = estimate(0, 0, ours.x, ours.P, last=0)
    out = T.fuse(bank, [TrackTable.of([worse]), TrackTable.of([same])], CFG, 1.0)
    np.testing.assert_array_equal(out.tracks[0].x, ours.x)
    np.testing.assert_array_equal(out.tracks[0].P, ours.P)


def test_fuse_with_a_better_estimate_shrinks_our_covariance_consistently():
    bank = T.predict_to(T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0)], CFG, 1.0), 10, CFG, 1.0)
    ours = bank.tracks[0]
    better = estimate(0, 10, [3.0, 0.0, 0.0, 0.0], np.diag([1.0, 1.0, 1.0, 1.0]), last=9)
    out = T.fuse(bank, [TrackTable.of([better])], CFG, 1.0)
    t = out.tracks[0]
    x, p, _ = T.covariance_intersection(ours.x, ours.P, better.state, better.covariance)
    np.testing.assert_allclose(t.P, p)
    np.testing.assert_allclose(t.x, x)
    assert np.trace(t.P) < np.trace(ours.P) and t.last_detection_step == 9


def test_fuse_skips_estimates_from_after_the_bank():
    bank = T.TrackBank(step=2)
    out = T.fuse(bank, [TrackTable.of([estimate(0, 3, np.zeros(4), np.eye(4))])], CFG, 1.0)
    assert out.estimates_ahead == 1 and not out.tracks


def test_estimates_are_copies_sorted_by_target():
    bank = T.update(T.TrackBank(), [det(0, 5, 0.0, 0.0), det(0, 2, 1.0, 1.0)], CFG, 1.0)
    es = T.estimates(bank)
    assert type(es) is TrackTable and es.target_ids.tolist() == [2, 5] and es.steps.tolist() == [0, 0]
    assert es.last_detection_steps.tolist() == [0, 0]
    np.testing.assert_array_equal(es.states[0], bank.tracks[2].x)
    np.testing.assert_array_equal(es.covariances[1], bank.tracks[5].P)
    es.states[0, 0] = 99.0
    es.covariances[0, 0, 0] = 99.0
    assert bank.tracks[2].x[0] == 1.0 and bank.tracks[2].P[0, 0] == 4.0
    empty = T.estimates(T.TrackBank())
    assert len(empty) == 0 and empty.states.shape == (0, 4) and empty.covariances.shape == (0, 4, 4)


def test_bank_prediction_is_filterpys_predict():
    from filterpy.kalman import KalmanFilter

    from common.motion import process_noise, transition
    rng = np.random.default_rng(11)
    x, p = rng.normal(size=4), random_spd(rng)
    bank = T.TrackBank({0: T.Track(0, x, p, 0, 0)}, step=0)
    out = T.predict_to(bank, 3, CFG, 0.5).tracks[0]
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F, _ = transition(0.5)
    kf.Q = process_noise(0.5, CFG.accel_sigma_mps2)
    kf.x, kf.P = x.copy(), p.copy()
    for _ in range(3):
        kf.predict()
    np.testing.assert_allclose(out.x, kf.x, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(out.P, kf.P, rtol=1e-12, atol=1e-12)


def test_dominance_test_matches_eigenvalues():
    rng = np.random.default_rng(12)
    pa = np.array([random_spd(rng) for _ in range(300)])
    pb = pa + np.array([random_spd(rng) * rng.uniform(-0.2, 1.0) for _ in range(300)])
    # half of them with the model's block structure (no x-y coupling)
    block = np.zeros((4, 4), dtype=bool)
    block[np.ix_([0, 2], [0, 2])] = block[np.ix_([1, 3], [1, 3])] = True
    pa[:150] *= block
    pb[:150] *= block
    expect = np.linalg.eigvalsh(pb - pa)[:, 0] >= -T.DOMINANCE_RTOL * (np.trace(pa, axis1=1, axis2=2)
                                                                      + np.trace(pb, axis1=1, axis2=2))
    np.testing.assert_array_equal(T._dominated(pa, pb), expect)
    assert 0 < expect[:150].sum() < 150 and 0 < expect[150:].sum() < 150


def test_fuse_of_a_table_made_of_array_likes():
    bank = T.TrackBank(step=1)
    out = T.fuse(bank, [TrackTable.of([TrackEstimate(4, 1, [1.0, 2.0, 0.0, 0.0], np.eye(4).tolist(), 1)])], CFG, 1.0)
    np.testing.assert_array_equal(out.tracks[4].x, [1.0, 2.0, 0.0, 0.0])


def test_fuse_of_no_tables_or_empty_ones_changes_nothing():
    bank = T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0)], CFG, 1.0)
    assert T.fuse(bank, [], CFG, 1.0) is bank
    assert T.fuse(bank, [TrackTable.empty(), TrackTable.empty()], CFG, 1.0) is bank


def _fuse_one_by_one(bank, estimates, cfg, dt_s):
    """fuse as a plain loop over the estimates in order (the reference of the table version).

    The estimates used are predicted in one batch, as fuse does: a stacked matrix product
    rounds differently in the last bit from one of a single matrix."""
    ahead = bank.estimates_ahead
    lost_m2 = 2.0 * cfg.drop_position_sigma_m ** 2
    used = []
    for e in estimates:
        before = bank.tracks.get(e.target_id)
        if before is not None and e.last_detection_step <= before.last_detection_step:
            continue  # brings no detection we lack (judged against the bank as it came in)
        if e.step > bank.step:
            ahead += 1
            continue
        used.append(e)
    if not used:
        return dataclasses.replace(bank, estimates_ahead=ahead)
    xs, ps = predict_reflected(np.array([e.state for e in used]), np.array([e.covariance for e in used]),
                               np.array([bank.step - e.step for e in used]), dt_s, cfg.accel_sigma_mps2, None)
    tracks = dict(bank.tracks)
    for e, xb, pb in zip(used, xs, ps):
        t = tracks.get(e.target_id)
        if t is None:
            if pb[0, 0] + pb[1, 1] <= lost_m2:
                tracks[e.target_id] = T.Track(e.target_id, xb, pb, bank.step, e.last_detection_step)
            continue
        last = max(t.last_detection_step, e.last_detection_step)
        if not T._dominated(t.P[None], pb[None])[0]:
            x, p, _ = T.covariance_intersection(t.x, t.P, xb, pb)
            tracks[e.target_id] = T.Track(t.target_id, x, p, t.step, last, t.applied)
        elif last > t.last_detection_step:
            tracks[e.target_id] = T.Track(t.target_id, t.x, t.P, t.step, last, t.applied)
    return dataclasses.replace(bank, tracks=tracks, estimates_ahead=ahead)


def test_fuse_of_tables_is_the_estimate_by_estimate_fusion_bit_for_bit():
    rng = np.random.default_rng(21)
    kinds = {"ci": 0, "dominated": 0, "adopted": 0, "ahead": 0, "stale": 0}
    for trial in range(40):
        step = 10
        dets = [det(int(rng.integers(3, 11)), tid, *rng.uniform(0, 100, 2)) for tid in range(4)]
        bank = T.predict_to(T.update(T.TrackBank(), dets, CFG, 1.0), step, CFG, 1.0)
        tables = []
        for peer in range(int(rng.integers(1, 4))):
            es = []
            for tid in rng.permutation(7)[:int(rng.integers(0, 6))].tolist():
                est_step = int(rng.integers(7, 12))
                ours = bank.tracks.get(tid)
                if ours is not None and rng.random() < 0.5:  # near ours: often dominated
                    x, p = ours.x + rng.normal(0, 0.5, 4), ours.P * rng.uniform(0.5, 2.0)
                else:
                    x, p = rng.normal(0, 50, 4), random_spd(rng, scale=rng.uniform(0.5, 200))
                es.append(estimate(tid, est_step, x, p, last=est_step - int(rng.integers(0, 4))))
            tables.append(TrackTable.of(es))
        flat = [e for t in tables for e in t]
        out = T.fuse(bank, tables, CFG, 1.0)
        ref = _fuse_one_by_one(bank, flat, CFG, 1.0)
        assert out.estimates_ahead == ref.estimates_ahead and sorted(out.tracks) == sorted(ref.tracks)
        for tid, t in ref.tracks.items():
            o = out.tracks[tid]
            assert (o.step, o.last_detection_step, o.applied) == (t.step, t.last_detection_step, t.applied)
            assert o.x.tobytes() == t.x.tobytes() and o.P.tobytes() == t.P.tobytes(), (trial, tid)
        for e in flat:
            ours = bank.tracks.get(e.target_id)
            if ours is not None and e.last_detection_step <= ours.last_detection_step:
                kinds["stale"] += 1
            elif e.step > step:
                kinds["ahead"] += 1
            elif ours is None:
                kinds["adopted"] += 1
            elif out.tracks[e.target_id].P.tobytes() == ours.P.tobytes():
                kinds["dominated"] += 1
            else:
                kinds["ci"] += 1
    assert min(kinds.values()) >= 5, kinds


# --------------------------------------------------------------------------- walls and deletion


def test_predicted_mean_bounces_off_the_walls_with_the_reflected_covariance():
    bank = T.TrackBank(tracks={0: T.Track(0, np.array([95.0, 50.0, 10.0, 1.0]),
                                          np.array([[4.0, 0.5, 2.0, 0.1], [0.5, 4.0, 0.2, 1.0],
                                                    [2.0, 0.2, 1.0, 0.05], [0.1, 1.0, 0.05, 1.0]]), 0, 0)},
                       step=0)
    bounds = (0.0, 100.0, 0.0, 80.0)
    free = T.predict_to(bank, 1, CFG, 1.0).tracks[0]
    walled = T.predict_to(bank, 1, CFG, 1.0, bounds_m=bounds).tracks[0]
    # free flight ends at x = 105: reflected to 95 with vx negated, y untouched
    assert free.x[0] == pytest.approx(105.0)
    np.testing.assert_allclose(walled.x, [95.0, free.x[1], -free.x[2], free.x[3]])
    j = np.diag([-1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(walled.P, j @ free.P @ j.T)
    assert np.all(np.linalg.eigvalsh(walled.P) > 0)


def test_a_track_too_uncertain_is_deleted_and_counted():
    cfg = dataclasses.replace(CFG, drop_position_sigma_m=20.0)
    bank = T.update(T.TrackBank(), [det(0, 0, 0.0, 0.0), det(0, 1, 50.0, 0.0)], cfg, 1.0)
    # a fresh track's velocity is uncertain (init_velocity_sigma_mps): it soon is lost unseen
    steps = 0
    while 0 in bank.tracks:
        steps += 1
        bank = T.predict_to(bank, steps, cfg, 1.0)
        assert steps < 100
    t_sigma = CFG.init_velocity_sigma_mps
    assert steps <= int(np.ceil(20.0 / t_sigma)) + 1
    assert bank.lost == 2 and not bank.tracks


def test_a_peers_lost_track_is_not_adopted():
    cfg = dataclasses.replace(CFG, drop_position_sigma_m=20.0)
    lost = estimate(5, 3, [0.0, 0.0, 0.0, 0.0], np.diag([900.0, 900.0, 1.0, 1.0]))
    fresh = estimate(6, 3, [0.0, 0.0, 0.0, 0.0], np.diag([9.0, 9.0, 1.0, 1.0]))
    bank = T.fuse(T.TrackBank(step=3), [TrackTable.of([lost, fresh])], cfg, 1.0)
    assert 5 not in bank.tracks and 6 in bank.tracks


# --------------------------------------------------------------------------- fast paths


def test_update_equals_a_fresh_filterpy_filter_bit_for_bit():
    # the functional update computes exactly what a new KalmanFilter computes with the same
    # 2x2 inverse (filterpy's inv hook), and numpy's inverse agrees to rounding
    from filterpy.kalman import KalmanFilter

    bank = T.update(T.TrackBank(), [det(0, 1, 10.0, 20.0, var=4.0), det(0, 2, -5.0, 3.0, var=9.0)], CFG, 0.5)
    bank = T.predict_to(bank, 2, CFG, 0.5)
    before = {tid: (t.x.copy(), t.P.copy()) for tid, t in bank.tracks.items()}
    out = T.update(bank, [det(2, 1, 11.0, 19.5, var=2.0), det(2, 2, -4.0, 3.5, var=25.0, sender="uav_1")], CFG, 0.5)
    for tid, z, var in ((1, (11.0, 19.5), 2.0), (2, (-4.0, 3.5), 25.0)):
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
        kf.inv = inv2
        kf.x, kf.P = before[tid]
        kf.update(np.array(z), R=var)
        np.testing.assert_array_equal(out.tracks[tid].x, kf.x)
        np.testing.assert_array_equal(out.tracks[tid].P, 0.5 * (kf.P + kf.P.T))
        ref = KalmanFilter(dim_x=4, dim_z=2)
        ref.H = kf.H
        ref.x, ref.P = before[tid]
        ref.update(np.array(z), R=var)
        np.testing.assert_allclose(out.tracks[tid].x, ref.x, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(out.tracks[tid].P, ref.P, rtol=1e-13, atol=1e-13)


def test_predict_to_with_walls_and_loss_equals_track_by_track():
    rng = np.random.default_rng(5)
    bounds = (0.0, 100.0, 0.0, 50.0)
    tracks = {}
    for tid, (x, vx) in enumerate([(50.0, 1.0), (99.0, 8.0), (1.0, -9.0), (30.0, 0.0)]):
        p = random_spd(rng, scale=2.0)
        p[[0, 0, 1, 1, 2, 3], [1, 3, 0, 2, 3, 1]] = 0.0  # no x-y coupling, symmetric
        p[[1, 3, 0, 2, 3, 1], [0, 0, 1, 1, 2, 3]] = 0.0
        if tid == 3:
            p[0, 0] = p[1, 1] = 1e9  # lost after prediction
        tracks[tid] = T.Track(tid, np.array([x, 25.0 + tid, vx, -0.5]), p + 10 * np.eye(4), 4, 4)
    bank = T.TrackBank(tracks=tracks, step=4, lost=2)
    out = T.predict_to(bank, 6, CFG, 0.5, bounds_m=bounds)
    # track by track: the one prediction on that row alone, then the loss test
    ref = {tid: predict_reflected(t.x[None], t.P[None], 2, 0.5, CFG.accel_sigma_mps2, bounds)
           for tid, t in tracks.items()}
    limit = 2.0 * CFG.drop_position_sigma_m ** 2
    ref = {tid: (x[0], p[0]) for tid, (x, p) in ref.items() if p[0, 0, 0] + p[0, 1, 1] <= limit}
    assert list(out.tracks) == list(ref) == [0, 1, 2]
    assert out.lost == 3 and out.step == 6
    for tid in ref:
        np.testing.assert_array_equal(out.tracks[tid].x, ref[tid][0])
        np.testing.assert_array_equal(out.tracks[tid].P, ref[tid][1])
        assert out.tracks[tid].step == 6
    assert out.tracks[1].x[0] <= 100.0 and out.tracks[1].x[2] < 0  # bounced off x_max
    assert out.tracks[2].x[0] >= 0.0 and out.tracks[2].x[2] > 0    # bounced off x_min


def test_the_catch_up_inside_an_update_and_fusion_bounce_as_predict_to():
    bounds = (0.0, 100.0, 0.0, 80.0)
    p0 = np.diag([4.0, 4.0, 1.0, 1.0])
    bank = T.TrackBank(tracks={0: T.Track(0, np.array([95.0, 50.0, 10.0, 1.0]), p0, 0, 0)}, step=0)
    want = T.predict_to(bank, 1, CFG, 1.0, bounds_m=bounds).tracks[0]
    # 95 + 10 = 105: reflected to 95, vx inverted
    np.testing.assert_allclose(want.x, [95.0, 51.0, -10.0, 1.0])
    # a detection of step 1 of another target predicts the bank there first
    caught = T.update(bank, [det(1, 5, 10.0, 10.0)], CFG, 1.0, bounds_m=bounds).tracks[0]
    np.testing.assert_array_equal(caught.x, want.x)
    np.testing.assert_array_equal(caught.P, want.P)
    assert T.update(bank, [det(1, 5, 10.0, 10.0)], CFG, 1.0).tracks[0].x[0] == pytest.approx(105.0)
    # a peer's estimate of step 0 adopted by a bank at step 1 is predicted the same way
    table = TrackTable.of([TrackEstimate(0, 0, np.array([95.0, 50.0, 10.0, 1.0]), p0, 0)])
    adopted = T.fuse(T.TrackBank(step=1), [table], CFG, 1.0, bounds_m=bounds).tracks[0]
    np.testing.assert_array_equal(adopted.x, want.x)
    np.testing.assert_array_equal(adopted.P, want.P)


def test_update_reports_the_nis_of_the_detections_it_applied():
    p0 = np.diag([4.0, 4.0, 1.0, 1.0])
    bank = T.TrackBank(tracks={0: T.Track(0, np.zeros(4), p0, 0, 0), 1: T.Track(1, np.zeros(4), p0, 0, 0)}, step=0)
    # y = (2, 2), S = P_pos + R = 8 I: NIS = y' S^-1 y = 8 / 8; y = (0, 4): 16 / 8
    out = T.update(bank, [det(0, 1, 0.0, 4.0), det(0, 0, 2.0, 2.0), det(0, 7, 1.0, 1.0)], CFG, 1.0)
    assert out.nis == pytest.approx((1.0, 2.0))  # in (step, sender, id) order; a new track has none
    # a repeat is skipped and reports nothing; no detections clear the last update's values
    assert T.update(out, [det(0, 0, 2.0, 2.0)], CFG, 1.0).nis == ()
    assert T.update(out, [], CFG, 1.0).nis == ()
