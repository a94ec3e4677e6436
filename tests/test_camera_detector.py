"""The realistic detector behind the camera (issue 12): no identities, a detection
probability falling to the footprint's edge, Poisson false alarms; and the thesis's camera
unchanged, draw for draw."""

import dataclasses
import math

import numpy as np
import pytest

from common import codec
from common.config import CameraConfig
from common.messages import UNKNOWN_TARGET, Detection
from world import camera

CAM = CameraConfig(half_width_m=(100.0, 75.0), sigma_disc_m=2.0, sigma_lens=0.02)
VEHICLE = np.array([1000.0, -200.0, 3.0, -4.0])


def at(dx, dy):
    return np.array([VEHICLE[0] + dx, VEHICLE[1] + dy, 1.0, 0.0])


def cam(**changes):
    return dataclasses.replace(CAM, **changes)


def thesis_sense(sender, step, vehicle_state, cfg, target_states, rng):
    """world.camera.sense as it was before the detector fields (commit 14612db), verbatim
    but for the names: the oracle of the thesis's camera."""
    fp = camera.footprint_of(sender, step, vehicle_state, cfg)
    detections = []
    for tid in sorted(target_states):
        pos = (float(target_states[tid][0]), float(target_states[tid][1]))
        if not camera.in_view(pos, fp.center_m, cfg):
            continue
        var = camera.detection_variance(pos, fp.center_m, cfg)
        noise = rng.standard_normal(2) * math.sqrt(var)
        detections.append(Detection(sender=sender, step=int(step), target_id=int(tid),
                                    position_m=(pos[0] + float(noise[0]), pos[1] + float(noise[1])),
                                    variance_m2=var))
    return fp, tuple(detections)


def random_targets(rng, n=12):
    return {int(t): at(*rng.uniform(-150, 150, 2)) for t in rng.choice(100, n, replace=False)}


@pytest.mark.parametrize("cfg", [CAM, cam(detection_probability_edge=1.0), cam(identities=True)])
def test_the_thesis_camera_draws_and_gives_what_it_always_did(cfg):
    setup = np.random.default_rng(1)
    for trial in range(50):
        targets = random_targets(setup)
        new, old = np.random.default_rng(trial), np.random.default_rng(trial)
        fp, dets, truth = camera.sense_with_truth("uav_2", trial, VEHICLE, cfg, targets, new)
        fp_old, dets_old = thesis_sense("uav_2", trial, VEHICLE, cfg, targets, old)
        assert fp == fp_old and len(dets) == len(dets_old) > 0
        for i, (d, o) in enumerate(zip(dets, dets_old)):
            assert (d.target_id, d.position_m, d.variance_m2, d.key) == (o.target_id, o.position_m, o.variance_m2, o.key)
            assert d.index == i
        assert truth == tuple(d.target_id for d in dets)
        assert new.bit_generator.state == old.bit_generator.state  # the same draws, no more


def test_without_identities_the_same_detections_sorted_by_position_with_their_truth():
    setup = np.random.default_rng(2)
    for trial in range(30):
        targets = random_targets(setup)
        _, ided = camera.sense("uav_0", 3, VEHICLE, CAM, targets, np.random.default_rng(trial))
        _, anon, truth = camera.sense_with_truth("uav_0", 3, VEHICLE, cam(identities=False), targets,
                                                 np.random.default_rng(trial))
        assert all(d.target_id == UNKNOWN_TARGET for d in anon)
        assert [d.index for d in anon] == list(range(len(anon)))
        assert [d.position_m for d in anon] == sorted(d.position_m for d in anon)
        assert len({d.key for d in anon}) == len(anon)
        # the detections are today's, reordered; the truth names each one's target
        by_target = {d.target_id: d for d in ided}
        assert sorted(truth) == sorted(by_target)
        for d, tid in zip(anon, truth):
            assert (d.position_m, d.variance_m2) == (by_target[tid].position_m, by_target[tid].variance_m2)


def test_detection_probability_constant_and_falling_to_the_edge():
    centre, edge, half = at(0.0, 0.0), at(99.0, 10.0), at(50.0, -37.5)  # s = 0, 0.99, 0.5
    assert camera.normalised_distance(edge[:2], VEHICLE[:2], CAM) == pytest.approx(0.99)
    n = 4000
    for cfg, expected in ((cam(detection_probability=0.6), (0.6, 0.6, 0.6)),
                          (cam(detection_probability=0.9, detection_probability_edge=0.3), (0.9, 0.3 + 0.6 * 0.01, 0.6))):
        rng = np.random.default_rng(5)
        seen = np.zeros(3)
        for _ in range(n):
            _, dets, truth = camera.sense_with_truth("uav_0", 0, VEHICLE, cfg, {0: centre, 1: edge, 2: half}, rng)
            for tid in truth:
                seen[tid] += 1
        rate = seen / n
        se = np.sqrt(np.array(expected) * (1 - np.array(expected)) / n)
        assert np.all(np.abs(rate - expected) < 5 * se), (rate, expected)


def test_false_alarms_are_poisson_uniform_in_the_footprint_with_eq_3_12_variance():
    cfg = cam(false_alarms_per_footprint=2.5)
    rng = np.random.default_rng(9)
    counts, xs, ys = [], [], []
    for k in range(3000):
        fp, dets, truth = camera.sense_with_truth("uav_1", k, VEHICLE, cfg, {}, rng)
        counts.append(len(dets))
        assert truth == tuple([UNKNOWN_TARGET] * len(dets)) and [d.index for d in dets] == list(range(len(dets)))
        for d in dets:
            assert d.target_id == UNKNOWN_TARGET and camera.in_view(d.position_m, fp.center_m, cfg)
            assert d.variance_m2 == camera.detection_variance(d.position_m, fp.center_m, cfg)
            xs.append(d.position_m[0] - VEHICLE[0])
            ys.append(d.position_m[1] - VEHICLE[1])
    counts = np.array(counts)
    assert abs(counts.mean() - 2.5) < 5 * math.sqrt(2.5 / 3000)
    assert abs(counts.var() - 2.5) < 0.25  # Poisson: variance = mean
    # uniform on [-h, h]: mean 0, variance h^2 / 3
    for v, h in ((np.array(xs), 100.0), (np.array(ys), 75.0)):
        assert abs(v.mean()) < 5 * h / math.sqrt(3 * len(v)) and v.var() == pytest.approx(h * h / 3, rel=0.05)


def test_false_alarms_come_after_the_targets_with_identities_and_mixed_in_without():
    targets = {0: at(0.0, 0.0), 1: at(-90.0, 60.0)}
    _, dets, truth = camera.sense_with_truth("uav_0", 1, VEHICLE, cam(false_alarms_per_footprint=5.0), targets,
                                             np.random.default_rng(4))
    assert truth[:2] == (0, 1) and set(truth[2:]) == {UNKNOWN_TARGET} and len(truth) > 3
    assert [d.target_id for d in dets] == list(truth)
    _, anon, truth = camera.sense_with_truth("uav_0", 1, VEHICLE, cam(false_alarms_per_footprint=5.0,
                                                                       identities=False),
                                             targets, np.random.default_rng(4))
    assert sorted(truth) == sorted(t for t in [d.target_id for d in dets])
    assert {d.target_id for d in anon} == {UNKNOWN_TARGET}


def test_same_generator_same_detections():
    cfg = cam(identities=False, detection_probability=0.8, detection_probability_edge=0.5,
              false_alarms_per_footprint=1.0)
    targets = {0: at(10.0, 5.0), 3: at(-60.0, 30.0), 7: at(80.0, -70.0)}
    runs = [camera.sense_with_truth("uav_0", 2, VEHICLE, cfg, targets, np.random.default_rng(7)) for _ in range(2)]
    assert runs[0] == runs[1]


def test_detection_reports_in_either_frame_encode():
    cfg = cam(false_alarms_per_footprint=3.0, identities=False)
    fp, dets = camera.sense("uav_3", 5, VEHICLE, cfg, {0: at(10.0, 20.0)}, np.random.default_rng(1))
    on_map = camera.detection_report("uav_3", 17, 8.5, fp, dets)
    assert on_map.frame == "map" and on_map.header.step == 17 and on_map.header.t_s == 8.5
    assert on_map.positions_m.tolist() == [list(d.position_m) for d in dets]
    assert on_map.target_ids.tolist() == [-1] * len(dets)
    in_camera = camera.detection_report("uav_3", 17, 8.5, fp, dets, frame="camera")
    np.testing.assert_allclose(in_camera.positions_m + np.array(fp.center_m), on_map.positions_m)
    for report in (on_map, in_camera, camera.detection_report("uav_3", 0, 0.0, fp, ())):
        back = codec.decode(codec.encode(report), "detections")
        assert np.array_equal(back.positions_m, report.positions_m) and back.frame == report.frame
    with pytest.raises(ValueError, match="frame"):
        camera.detection_report("uav_3", 0, 0.0, fp, dets, frame="world")
