"""The identity-known filter bank's NIS monitor and IMM option (issue 12 item 3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from agent.tracking import tracker as TR
from agent.tracking import kalman as T
from common.config import TrackingConfig
from common.messages import Detection, TrackTable
from common.motion import predict_reflected, process_noise, transition
from reference.kalman_reference import inv2, update_naive

CFG = TrackingConfig()                                   # monitor on: nis_action "reinit"
OFF = dataclasses.replace(CFG, nis_action="none")        # today's bank
DELETE = dataclasses.replace(CFG, nis_action="delete")
IMM = dataclasses.replace(CFG, filter="imm", nis_action="none")
F, B = transition(1.0)
VAR = 4.0


def det(step, tid, z, var=VAR, sender="uav_0"):
    return Detection(sender=sender, step=step, target_id=tid, position_m=(float(z[0]), float(z[1])), variance_m2=var)


def jump_run(cfg, steps=60, jump=30, seed=3):
    """One target at (5, 0) m/s whose velocity jumps to (5, 25) m/s at ``jump``; the bank after
    each step and the detections."""
    rng = np.random.default_rng(seed)
    truth = np.array([0.0, 0.0, 5.0, 0.0])
    bank, banks, zs, truths = T.TrackBank(), [], [], []
    for k in range(steps):
        if k == jump:
            truth = truth + np.array([0.0, 0.0, 0.0, 25.0])
        if k:
            truth = F @ truth
        z = truth[:2] + rng.normal(0.0, 2.0, 2)
        bank = T.update(T.predict_to(bank, k, cfg, 1.0), [det(k, 0, z)], cfg, 1.0)
        banks.append(bank)
        zs.append(z)
        truths.append(truth.copy())
    return banks, zs, truths


# --------------------------------------------------------------------------- monitor


def test_a_velocity_jump_re_initialises_the_track_at_its_last_detection():
    banks, zs, truths = jump_run(CFG)
    fired = [k for k in range(1, len(banks)) if banks[k].reinitialised > banks[k - 1].reinitialised]
    assert banks[29].reinitialised == 0
    assert fired and 30 <= fired[0] <= 34
    k = fired[0]
    t = banks[k].tracks[0]
    # x = [z, 0, 0], P = diag(R, R, v0^2, v0^2), a fresh window
    np.testing.assert_array_equal(t.x, [zs[k][0], zs[k][1], 0.0, 0.0])
    np.testing.assert_array_equal(t.P, np.diag([VAR, VAR, 100.0, 100.0]))
    assert t.nis == () and t.last_detection_step == k and banks[k].nis_deleted == 0
    # it settles on the new velocity and stays
    assert banks[-1].reinitialised == banks[-20].reinitialised
    np.testing.assert_allclose(banks[-1].tracks[0].x[2:], [5.0, 25.0], atol=1.5)
    # without the monitor the low-noise filter is still far off ten steps after the jump
    off, _, _ = jump_run(OFF)
    assert off[-1].reinitialised == 0

    def err(bs, k):
        return np.linalg.norm(bs[k].tracks[0].x[:2] - truths[k][:2])

    assert err(banks, 40) < 0.5 * err(off, 40)


def test_the_delete_action_deletes_and_the_next_detection_starts_afresh():
    banks, zs, _ = jump_run(DELETE)
    fired = [k for k in range(1, len(banks)) if banks[k].nis_deleted > banks[k - 1].nis_deleted]
    assert fired and 30 <= fired[0] <= 34 and banks[-1].reinitialised == 0
    k = fired[0]
    assert 0 not in banks[k].tracks
    np.testing.assert_array_equal(banks[k + 1].tracks[0].x, [zs[k + 1][0], zs[k + 1][1], 0.0, 0.0])


def test_a_deleted_track_is_not_brought_back_by_a_peers_estimate_without_a_newer_detection():
    banks, _, _ = jump_run(DELETE)
    k = next(k for k in range(1, len(banks)) if banks[k].nis_deleted)
    bank = banks[k]
    assert bank.deleted_at == {0: k}

    def table(last):
        return TrackTable(target_ids=np.array([0]), steps=np.array([last]), last_detection_steps=np.array([last]),
                          states=np.array([[0.0, 0.0, 5.0, 0.0]]), covariances=(10.0 * np.eye(4))[None])

    assert 0 not in T.fuse(bank, [table(k)], DELETE, 1.0).tracks
    assert 0 in T.fuse(T.predict_to(bank, k + 1, DELETE, 1.0), [table(k + 1)], DELETE, 1.0).tracks


def monte_carlo(truth_accel_sigma_mps2, cfg=CFG, targets=40, steps=150, seed=11):
    """``targets`` independent targets in one bank; the NIS of every update, the updates made
    with a full window (the monitor's checks) and the re-initialisations."""
    rng = np.random.default_rng(seed)
    truth = np.hstack([rng.uniform(-500, 500, (targets, 2)), rng.normal(0.0, 5.0, (targets, 2))])
    bank, nis, checks = T.TrackBank(), [], 0
    for k in range(steps):
        if k:
            truth = truth @ F.T + rng.normal(0.0, truth_accel_sigma_mps2, (targets, 2)) @ B.T
        z = truth[:, :2] + rng.normal(0.0, 2.0, (targets, 2))
        bank = T.predict_to(bank, k, cfg, 1.0)
        checks += sum(len(t.nis) >= cfg.nis_window - 1 for t in bank.tracks.values())
        bank = T.update(bank, [det(k, i, z[i]) for i in range(targets)], cfg, 1.0)
        nis.extend(bank.nis)
    return np.array(nis), checks, bank.reinitialised


def test_a_matched_model_is_left_alone_and_its_nis_is_inside_the_band():
    nis, checks, reinit = monte_carlo(CFG.accel_sigma_mps2)
    # the sum of n consistent NIS is chi2(2 n): its 95 % band over n
    lo, hi = chi2.ppf([0.025, 0.975], 2 * len(nis))
    assert lo / len(nis) <= nis.mean() <= hi / len(nis)
    # the 99 % two-sided band's upper side: 0.5 % of a consistent filter's checks fire
    assert reinit <= 0.015 * checks


def test_a_mismatched_model_is_caught():
    nis, checks, reinit = monte_carlo(3.0)
    assert nis.mean() > chi2.ppf(0.975, 2 * len(nis)) / len(nis)
    assert reinit >= 0.1 * checks
    # the re-initialised filters are consistent again more often than the unmonitored ones
    off, _, _ = monte_carlo(3.0, OFF)
    assert nis.mean() < off.mean()


def test_monitor_off_and_kf_is_todays_update_bit_for_bit():
    # today's update is a fresh filterpy KalmanFilter per target with the closed-form inverse
    # (tests/test_tracking.py); here over many steps, several senders and the batch path
    from filterpy.kalman import KalmanFilter
    rng = np.random.default_rng(5)
    bank = T.TrackBank()
    ref: dict[int, KalmanFilter] = {}
    on = T.TrackBank()
    for k in range(25):
        bank = T.predict_to(bank, k, OFF, 1.0)
        on = T.predict_to(on, k, CFG, 1.0)
        for kf in ref.values():
            kf.x, kf.P = predict_reflected(kf.x[None], kf.P[None], 1, 1.0, OFF.accel_sigma_mps2, None)
            kf.x, kf.P = kf.x[0], kf.P[0]
        # constant-velocity targets, detections with their own variances (the monitor keeps quiet)
        dets = []
        for tid in range(5):
            for s in ("uav_0", "uav_1"):
                var = float(rng.uniform(1, 9))
                if rng.random() < 0.8:
                    dets.append(det(k, tid, np.array([10.0 * tid + k, 20.0 * tid]) + rng.normal(0, np.sqrt(var), 2),
                                    var=var, sender=s))
        bank = T.update(bank, dets, OFF, 1.0)
        on = T.update(on, dets, CFG, 1.0)
        for d in sorted(dets, key=lambda d: (d.sender, d.target_id)):
            if d.target_id not in ref:
                kf = ref[d.target_id] = KalmanFilter(dim_x=4, dim_z=2)
                kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
                kf.inv = inv2
                t0 = T.new_track(d, OFF)
                kf.x, kf.P = t0.x.copy(), t0.P.copy()
                continue
            kf = ref[d.target_id]
            kf.update(np.array(d.position_m), R=d.variance_m2)
            kf.P = 0.5 * (kf.P + kf.P.T)
        for tid, t in bank.tracks.items():
            np.testing.assert_array_equal(t.x, ref[tid].x)
            np.testing.assert_array_equal(t.P, ref[tid].P)
            assert t.nis == () and t.last_z == () and t.modes is None
            # the monitor, while it does not fire, leaves the numbers alone
            np.testing.assert_array_equal(on.tracks[tid].x, t.x)
            np.testing.assert_array_equal(on.tracks[tid].P, t.P)
    assert bank.reinitialised == bank.nis_deleted == 0 and on.reinitialised == 0


def test_update_agrees_with_the_one_at_a_time_reference_with_the_monitor_and_imm():
    for cfg in (CFG, dataclasses.replace(CFG, filter="imm")):
        rng = np.random.default_rng(8)
        a = b = T.TrackBank()
        for k in range(40):
            a, b = T.predict_to(a, k, cfg, 1.0), T.predict_to(b, k, cfg, 1.0)
            v = 5.0 if k < 20 else 40.0     # a jump: the monitor fires
            dets = [det(k, tid, (v * k + rng.normal(0, 2), 50.0 * tid + rng.normal(0, 2)), sender=s)
                    for tid in range(4) for s in ("uav_0", "uav_1")]
            a, b = T.update(a, dets, cfg, 1.0), update_naive(b, dets, cfg, 1.0)
            assert a.nis == b.nis and a.reinitialised == b.reinitialised
            for tid in a.tracks:
                np.testing.assert_array_equal(a.tracks[tid].x, b.tracks[tid].x)
                np.testing.assert_array_equal(a.tracks[tid].P, b.tracks[tid].P)
                assert a.tracks[tid].nis == b.tracks[tid].nis
        assert a.reinitialised > 0


# --------------------------------------------------------------------------- IMM


def test_imm_bank_equals_filterpys_imm_estimator_and_the_trackers_functions():
    from filterpy.kalman import IMMEstimator, KalmanFilter
    rng = np.random.default_rng(2)
    truth = np.array([10.0, -5.0, 1.0, 2.0])
    z = truth[:2] + rng.normal(0, 2.0, 2)
    bank = T.update(T.TrackBank(), [det(0, 4, z)], IMM, 1.0)
    t0 = bank.tracks[4]
    np.testing.assert_array_equal(t0.modes.mu, [0.5, 0.5])
    filters = []
    for s in IMM.imm_accel_sigma_mps2:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x, kf.P, kf.F, kf.Q = t0.x.copy(), t0.P.copy(), F.copy(), process_noise(1.0, s)
        kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
        kf.R = VAR * np.eye(2)
        filters.append(kf)
    q = IMM.imm_switch_probability
    ref = IMMEstimator(filters, np.array([0.5, 0.5]), np.array([[1.0 - q, q], [q, 1.0 - q]]))  # symmetric switching
    modes = t0.modes
    for k in range(1, 40):
        truth = F @ truth + B @ rng.normal(0, 3.0 if 15 <= k < 25 else 0.1, 2)
        z = truth[:2] + rng.normal(0, 2.0, 2)
        bank = T.update(T.predict_to(bank, k, IMM, 1.0), [det(k, 4, z)], IMM, 1.0)
        t = bank.tracks[4]
        ref.predict()
        ref.update(z)
        np.testing.assert_allclose(t.modes.mu, ref.mu, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(t.x, ref.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(t.P, ref.P, rtol=1e-8, atol=1e-9)
        # the tracker's IMM functions, the same numbers bit for bit
        modes = TR.imm_update(TR.imm_predict(modes, 1, 1.0, IMM.imm_accel_sigma_mps2, IMM.imm_switch_probability),
                              z, VAR)
        x, p = TR.imm_combine(modes)
        np.testing.assert_array_equal(t.modes.x, modes.x)
        np.testing.assert_array_equal(t.modes.mu, modes.mu)
        np.testing.assert_array_equal(t.x, x)
        np.testing.assert_array_equal(t.P, p)
    assert ref.mu[1] > 0.0


def test_imm_fusion_is_ci_on_the_combined_estimate_then_both_models_set_to_it():
    bank = T.TrackBank()
    for k in range(4):
        bank = T.update(T.predict_to(bank, k, IMM, 1.0), [det(k, 0, (5.0 * k, 0.0))], IMM, 1.0)
    bank = T.predict_to(bank, 4, IMM, 1.0)
    t = bank.tracks[0]
    # a peer's estimate of step 4 with a detection of step 4 we lack, better in x, worse in y
    xb = t.x + np.array([3.0, -2.0, 0.5, 0.0])
    pb = np.diag([1.0, 50.0, 0.2, 40.0])
    table = TrackTable(target_ids=np.array([0]), steps=np.array([4]), last_detection_steps=np.array([4]),
                       states=xb[None], covariances=pb[None])
    out = T.fuse(bank, [table], IMM, 1.0).tracks[0]
    x, p, w = T.covariance_intersection(t.x, t.P, xb, pb)
    assert 0.0 < w < 1.0
    np.testing.assert_allclose(out.x, x, rtol=1e-12)
    np.testing.assert_allclose(out.P, p, rtol=1e-12)
    np.testing.assert_array_equal(out.modes.mu, t.modes.mu)
    for i in range(2):
        np.testing.assert_array_equal(out.modes.x[i], out.x)
        np.testing.assert_array_equal(out.modes.P[i], out.P)
    # a peer's track adopted by an IMM bank gets both models at it, equal probabilities
    other = dataclasses.replace(table, target_ids=np.array([9]))
    new = T.fuse(bank, [other], IMM, 1.0).tracks[9]
    np.testing.assert_array_equal(new.modes.mu, [0.5, 0.5])
    np.testing.assert_array_equal(new.modes.x[1], xb)


def test_imm_re_initialisation_starts_the_models_afresh():
    cfg = dataclasses.replace(CFG, filter="imm", imm_accel_sigma_mps2=(0.1, 0.5))
    banks, zs, _ = jump_run(cfg)
    fired = [k for k in range(1, len(banks)) if banks[k].reinitialised > banks[k - 1].reinitialised]
    assert fired
    t = banks[fired[0]].tracks[0]
    np.testing.assert_array_equal(t.modes.mu, [0.5, 0.5])
    np.testing.assert_array_equal(t.x, [zs[fired[0]][0], zs[fired[0]][1], 0.0, 0.0])


@pytest.mark.parametrize("cfg", [OFF, IMM])
def test_estimates_of_a_monitored_or_imm_bank_are_the_combined_estimates(cfg):
    banks, _, _ = jump_run(cfg, steps=10)
    table = T.estimates(banks[-1])
    np.testing.assert_array_equal(table.states[0], banks[-1].tracks[0].x)
    np.testing.assert_array_equal(table.covariances[0], banks[-1].tracks[0].P)
