"""Camera model (thesis 3.6, eq. 3.12): field of view, noise variance, determinism."""

import math

import numpy as np
import pytest

from common.config import CameraConfig
from common.rng import stream
from world import camera

# non-square field of view: 100 m half width along x, 75 m along y
CAM = CameraConfig(half_width_m=(100.0, 75.0), sigma_disc_m=2.0, sigma_lens=0.02)
VEHICLE = np.array([1000.0, -200.0, 3.0, -4.0])


def at(dx, dy):
    return np.array([VEHICLE[0] + dx, VEHICLE[1] + dy, 1.0, 0.0])


def test_footprint_is_centred_on_the_vehicle():
    fp = camera.footprint_of("uav_3", 7, VEHICLE, CAM)
    assert fp.sender == "uav_3" and fp.step == 7
    assert fp.center_m == (1000.0, -200.0)
    assert fp.half_width_m == (100.0, 75.0)
    assert (fp.sigma_disc_m, fp.sigma_lens) == (2.0, 0.02)


def test_detection_variance_hand_values():
    # 2^2 + 0.02^2 * (30^2 + 40^2) = 4 + 0.0004 * 2500 = 5
    assert camera.detection_variance((130.0, 40.0), (100.0, 0.0), CAM) == pytest.approx(5.0, rel=1e-12)
    assert camera.detection_variance((100.0, 0.0), (100.0, 0.0), CAM) == pytest.approx(4.0, rel=1e-12)
    lens_only = CameraConfig(sigma_disc_m=1.0, sigma_lens=0.5)
    # 1 + 0.25 * (3^2 + 4^2) = 7.25
    assert camera.detection_variance((3.0, -4.0), (0.0, 0.0), lens_only) == pytest.approx(7.25, rel=1e-12)


def test_field_of_view_is_the_non_square_rectangle():
    targets = {
        0: at(90.0, 70.0),     # inside
        1: at(70.0, 90.0),     # outside: y beyond 75 (axis mix-up would see it)
        2: at(100.0, -75.0),   # on the corner: closed rectangle, seen
        3: at(-100.5, 0.0),    # just outside along x
        4: at(0.0, 0.0),       # under the vehicle
        5: at(-99.0, -74.0),   # inside
    }
    _, dets = camera.sense("uav_0", 1, VEHICLE, CAM, targets, np.random.default_rng(0))
    assert [d.target_id for d in dets] == [0, 2, 4, 5]


def test_detections_sorted_by_id_and_carry_true_position_variance():
    targets = {9: at(10.0, 0.0), 2: at(-50.0, 20.0), 5: at(0.0, -30.0)}
    fp, dets = camera.sense("uav_1", 4, VEHICLE, CAM, targets, np.random.default_rng(3))
    assert [d.target_id for d in dets] == [2, 5, 9]
    for d in dets:
        assert d.sender == "uav_1" and d.step == 4 and d.key == ("uav_1", 4, d.target_id)
        true = targets[d.target_id]
        assert d.variance_m2 == pytest.approx(camera.detection_variance(true[:2], fp.center_m, CAM))
        assert d.position_m != (true[0], true[1])  # noise was added
        assert math.hypot(d.position_m[0] - true[0], d.position_m[1] - true[1]) < 6 * math.sqrt(d.variance_m2)


def test_same_seed_same_detections_and_only_seen_targets_draw():
    targets = {0: at(10.0, 5.0), 1: at(500.0, 0.0), 2: at(-20.0, 30.0)}
    a = camera.sense("uav_0", 2, VEHICLE, CAM, targets, stream(7, "world", "camera", "uav_0"))
    b = camera.sense("uav_0", 2, VEHICLE, CAM, targets, stream(7, "world", "camera", "uav_0"))
    c = camera.sense("uav_0", 2, VEHICLE, CAM, targets, stream(8, "world", "camera", "uav_0"))
    assert a == b
    assert a[1] != c[1]
    # the unseen target 1 draws nothing: removing it leaves the numbers unchanged
    without = {k: v for k, v in targets.items() if k != 1}
    assert camera.sense("uav_0", 2, VEHICLE, CAM, without, stream(7, "world", "camera", "uav_0")) == a


def test_noise_statistics_match_eq_3_12():
    off = (60.0, -50.0)
    var = 4.0 + 0.0004 * (60.0 ** 2 + 50.0 ** 2)  # 6.44 m^2
    rng = np.random.default_rng(12)
    errs = []
    for _ in range(4000):
        _, (d,) = camera.sense("uav_0", 0, VEHICLE, CAM, {0: at(*off)}, rng)
        errs.append((d.position_m[0] - VEHICLE[0] - off[0], d.position_m[1] - VEHICLE[1] - off[1]))
    errs = np.array(errs)
    assert np.abs(errs.mean(axis=0)).max() < 4 * math.sqrt(var / 4000)
    # sample variance per axis within ~5 standard errors (se = var * sqrt(2/n))
    np.testing.assert_allclose(errs.var(axis=0), [var, var], atol=5 * var * math.sqrt(2 / 4000))
    assert abs(np.corrcoef(errs.T)[0, 1]) < 0.1


def test_bad_states_are_refused():
    with pytest.raises(ValueError, match="shape"):
        camera.footprint_of("uav_0", 0, [1.0, 2.0], CAM)
    with pytest.raises(ValueError, match="finite"):
        camera.footprint_of("uav_0", 0, [1.0, math.nan, 0.0, 0.0], CAM)
    with pytest.raises(ValueError, match="target 4"):
        camera.sense("uav_0", 0, VEHICLE, CAM, {4: np.zeros(3)}, np.random.default_rng(0))
