"""The team's cameras at once (:func:`world.camera.sense_team`, what the world core calls) are
bit for bit one :func:`world.camera.sense_with_truth` per sender, the reference: the same
footprints, detections and truths, and the same draws from each sender's Generator."""

import dataclasses
import math

import numpy as np
import pytest

from common.config import CameraConfig
from common.rng import stream
from world import camera

CAM = CameraConfig(half_width_m=(100.0, 75.0), sigma_disc_m=2.0, sigma_lens=0.02)

CAMERAS = {
    "thesis": CAM,
    "falloff": dataclasses.replace(CAM, detection_probability=0.9, detection_probability_edge=0.3),
    "edge_only": dataclasses.replace(CAM, detection_probability=1.0, detection_probability_edge=0.5),
    "clutter": dataclasses.replace(CAM, false_alarms_per_footprint=2.5),
    "anonymous": dataclasses.replace(CAM, identities=False, detection_probability=0.8, false_alarms_per_footprint=1.0),
    "no_lens": dataclasses.replace(CAM, half_width_m=(60.0, 60.0), sigma_lens=0.0),
}


def team(rng, n_agents, n_targets, spread_m=400.0):
    """Random vehicles and targets in a square of ``spread_m``, some targets exactly on a
    footprint's border (closed: seen) or just outside it."""
    ids = [f"uav_{i}" for i in range(n_agents)]
    vehicles = {a: np.array([*rng.uniform(-spread_m, spread_m, 2), 3.0, -1.0]) for a in ids}
    targets = {}
    for t in rng.choice(10 * n_targets + 1, n_targets, replace=False).tolist():
        x = np.array([*rng.uniform(-spread_m, spread_m, 2), 1.0, 0.0])
        if ids and rng.random() < 0.3:
            c = vehicles[ids[int(rng.integers(len(ids)))]]
            hx, hy = CAM.half_width_m
            x[:2] = c[:2] + rng.choice([-1.0, 1.0], 2) * [hx, hy * rng.choice([1.0, 0.5, 1.0 + 1e-12])]
        targets[t] = x
    return ids, vehicles, targets


def assert_same(got, ref):
    fp, dets, truth = got
    fp_ref, dets_ref, truth_ref = ref
    assert fp == fp_ref and truth == truth_ref
    assert len(dets) == len(dets_ref)
    for d, r in zip(dets, dets_ref):
        assert d == r
        # the same bits (== would take -0.0 for 0.0) and Python numbers, as the reference's
        assert [math.copysign(1.0, v) for v in d.position_m] == [math.copysign(1.0, v) for v in r.position_m]
        assert type(d.variance_m2) is float and all(type(v) is float for v in d.position_m)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_the_team_at_once_is_each_camera_alone(name):
    cfg = CAMERAS[name]
    setup = np.random.default_rng(7)
    detections = 0
    for trial in range(40):
        ids, vehicles, targets = team(setup, int(setup.integers(0, 12)), int(setup.integers(0, 30)))
        mine = {a: stream(trial, "camera", a) for a in ids}
        ref = {a: stream(trial, "camera", a) for a in ids}
        got = camera.sense_team(ids, trial, vehicles, cfg, targets, mine)
        assert list(got) == ids
        for a in ids:
            expected = camera.sense_with_truth(a, trial, vehicles[a], cfg, targets, ref[a])
            assert_same(got[a], expected)
            detections += len(expected[1])
            assert mine[a].random() == ref[a].random()  # the same draws, no more
    assert detections > 50


def test_one_generator_shared_by_two_senders_draws_in_the_reference_order():
    cfg = CAMERAS["anonymous"]
    ids, vehicles, targets = team(np.random.default_rng(3), 3, 40, spread_m=150.0)
    shared, shared_ref = np.random.default_rng(5), np.random.default_rng(5)
    got = camera.sense_team(ids, 1, vehicles, cfg, targets, {a: shared for a in ids})
    for a in ids:
        assert_same(got[a], camera.sense_with_truth(a, 1, vehicles[a], cfg, targets, shared_ref))
    assert shared.random() == shared_ref.random()


def test_no_senders_or_no_targets():
    assert camera.sense_team([], 0, {}, CAM, {1: np.zeros(4)}, {}) == {}
    rng = np.random.default_rng(0)
    fp, dets, truth = camera.sense_team(["uav_0"], 4, {"uav_0": np.zeros(4)}, CAM, {}, {"uav_0": rng})["uav_0"]
    assert fp == camera.footprint_of("uav_0", 4, np.zeros(4), CAM) and dets == () and truth == ()


@pytest.mark.parametrize("vehicle, targets, match", [
    (np.zeros(4), {4: np.zeros(3)}, "target 4"),
    (np.zeros(4), {2: np.array([0.0, 0.0, math.nan, 0.0])}, "target 2"),
    ([1.0, 2.0], {}, "vehicle 'uav_1'"),
    (np.array([math.inf, 0.0, 0.0, 0.0]), {}, "vehicle 'uav_1'"),
])
def test_a_bad_state_is_refused_as_by_the_one_camera_function(vehicle, targets, match):
    vehicles = {"uav_0": np.zeros(4), "uav_1": vehicle}
    rngs = {a: np.random.default_rng(0) for a in vehicles}
    with pytest.raises(ValueError, match=match):
        camera.sense_team(["uav_1", "uav_0"], 0, vehicles, CAM, targets, rngs)
