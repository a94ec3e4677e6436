"""Batched fast paths against the per-item reference code they replace on the hot path.

The filters' measurement update batched over targets (``agent.tracking.kalman``): the same
arithmetic per row, so the results are compared bit for bit with the one-at-a-time
reference (and with filterpy's ``KalmanFilter.update``, the reference filter).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.tracking import kalman as T
from common.config import TrackingConfig
from common.messages import Detection
from reference.kalman_reference import inv2, update_naive

CFG = TrackingConfig(accel_sigma_mps2=0.3, init_velocity_sigma_mps=10.0)
BOUNDS = (0.0, 400.0, 0.0, 300.0)


def _spd(rng, m):
    a = rng.normal(size=(m, 4, 4))
    p = a @ np.swapaxes(a, -1, -2) * rng.uniform(0.1, 100.0, size=(m, 1, 1)) + np.eye(4)
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def _bank_equal(a: T.TrackBank, b: T.TrackBank) -> None:
    assert sorted(a.tracks) == sorted(b.tracks)
    for tid in a.tracks:
        ta, tb = a.tracks[tid], b.tracks[tid]
        np.testing.assert_array_equal(ta.x, tb.x)
        np.testing.assert_array_equal(ta.P, tb.P)
        assert (ta.step, ta.last_detection_step, ta.applied) == (tb.step, tb.last_detection_step, tb.applied)
    assert (a.step, a.duplicates, a.out_of_sequence, a.lost, a.nis) == (b.step, b.duplicates, b.out_of_sequence,
                                                                         b.lost, b.nis)


def _bank_of(x, p, step=5):
    """A bank of one track per row of ``x`` (m, 4), ``p`` (m, 4, 4), target ids 0 .. m - 1."""
    return T.TrackBank(tracks={i: T.Track(i, x[i], p[i], step, step) for i in range(len(x))}, step=step)


def test_update_of_many_targets_is_filterpys_update_bit_for_bit():
    # one detection per target: alone one at a time, from three on in one batch
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(3)
    quiet = dataclasses.replace(CFG, nis_action="none")
    for m in (1, 2, 3, 7, 20):
        x, p = rng.normal(scale=100.0, size=(m, 4)), _spd(rng, m)
        z, var = rng.normal(scale=100.0, size=(m, 2)), rng.uniform(0.5, 50.0, size=m)
        dets = [Detection("uav_0", 5, i, (float(z[i, 0]), float(z[i, 1])), float(var[i])) for i in range(m)]
        out = T.update(_bank_of(x, p), dets, quiet, 0.5)
        nis = []
        for i in range(m):
            kf = KalmanFilter(dim_x=4, dim_z=2)
            kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
            kf.inv = inv2
            kf.x, kf.P = x[i].copy(), p[i].copy()
            kf.update(z[i], R=float(var[i]))
            np.testing.assert_array_equal(out.tracks[i].x, kf.x)
            np.testing.assert_array_equal(out.tracks[i].P, 0.5 * (kf.P + kf.P.T))
            nis.append(float(kf.y @ kf.SI @ kf.y))
        np.testing.assert_allclose(out.nis, nis, rtol=1e-12)


def test_update_rejects_a_singular_innovation_covariance():
    for m in (1, 3):
        dets = [Detection("uav_0", 5, i, (0.0, 0.0), 1.0 if i else 0.0) for i in range(m)]
        with pytest.raises(ValueError, match="positive definite"):
            T.update(_bank_of(np.zeros((m, 4)), np.zeros((m, 4, 4))), dets, CFG, 0.5)


_det = st.tuples(st.integers(0, 3), st.integers(0, 5), st.integers(0, 7),
                 st.floats(0.0, 400.0), st.floats(0.0, 300.0), st.floats(0.5, 40.0))


@settings(max_examples=60, deadline=None)
@given(first=st.lists(_det, max_size=30), second=st.lists(_det, max_size=30))
def test_update_in_rounds_equals_the_one_at_a_time_reference(first, second):
    # several senders and steps, repeats (duplicates), new targets, later steps that predict
    # the bank first, and a second batch with older steps (out of sequence)
    def dets(rows, step0):
        return [Detection(f"uav_{s}", step0 + k, tid, (x, y), var) for k, s, tid, x, y, var in rows]

    fast = T.update(T.TrackBank(), dets(first, 2), CFG, 0.5, bounds_m=BOUNDS)
    ref = update_naive(T.TrackBank(), dets(first, 2), CFG, 0.5, bounds_m=BOUNDS)
    _bank_equal(fast, ref)
    fast = T.update(T.predict_to(fast, 6, CFG, 0.5, bounds_m=BOUNDS), dets(second, 4), CFG, 0.5, bounds_m=BOUNDS)
    ref = update_naive(T.predict_to(ref, 6, CFG, 0.5, bounds_m=BOUNDS), dets(second, 4), CFG, 0.5,
                         bounds_m=BOUNDS)
    _bank_equal(fast, ref)


def test_update_of_many_targets_applies_each_detection_once_in_order():
    rng = np.random.default_rng(5)
    dets = [Detection(f"uav_{s}", 3, tid, tuple(rng.uniform(0, 300, 2)), 4.0) for s in range(3) for tid in range(6)]
    bank = T.update(T.TrackBank(), dets[:6], CFG, 0.5)
    fast = T.update(bank, dets + dets[:4], CFG, 0.5)
    ref = update_naive(bank, dets + dets[:4], CFG, 0.5)
    _bank_equal(fast, ref)
    # 6 first detections made the tracks; the repeats of them and the 4 extra copies are duplicates
    assert fast.duplicates == 10 and len(fast.nis) == 12


# --------------------------------------------------------------------------- knowledge map


def test_flush_is_the_masked_store_bit_for_bit():
    from agent import knowledge as K

    rng = np.random.default_rng(6)
    v = (rng.normal(size=(37, 53)) * np.logspace(-45, 2, 37)[:, None]).astype(np.float32)
    v[0, :4] = [np.float32(-0.0), np.float32(K.FLUSH_BELOW), np.nextafter(np.float32(K.FLUSH_BELOW), 0),
                np.float32(np.inf)]
    v[1, :3] = [1e-40, -1e-40, np.finfo(np.float32).tiny]  # subnormals and the smallest normal
    ref = v.copy()
    ref[ref < K.FLUSH_BELOW] = 0.0
    K._flush(v)
    np.testing.assert_array_equal(v.view(np.int32), ref.view(np.int32))  # +0.0, never -0.0
    assert (v >= 0).all()


def test_summary_is_the_block_means_of_the_map():
    from agent import knowledge as K
    from common.config import RegionConfig

    rng = np.random.default_rng(7)
    for grid, blocks in (((160, 100), (16, 10)), ((53, 37), (5, 4)), ((16, 10), (16, 10))):
        kmap = K.new_map(RegionConfig(grid=grid))
        kmap = K.KnowledgeMap(kmap.region, kmap.grid, rng.random(kmap.grid.shape).astype(np.float32), 0)
        s = K.summary(kmap, blocks)
        ny, nx = kmap.grid.shape
        ex, ey = (np.arange(blocks[0] + 1) * nx) // blocks[0], (np.arange(blocks[1] + 1) * ny) // blocks[1]
        ref = np.array([[kmap.values[ey[i]:ey[i + 1], ex[j]:ex[j + 1]].astype(np.float64).mean()
                         for j in range(blocks[0])] for i in range(blocks[1])])
        assert s.shape == ref.shape
        np.testing.assert_allclose(s, ref, rtol=1e-13)



def test_summary_of_equal_bands_in_one_reduce_is_the_band_loop_bit_for_bit():
    from agent import knowledge as K
    from common.config import RegionConfig

    rng = np.random.default_rng(9)
    for grid, blocks in (((160, 100), (16, 10)), ((48, 30), (5, 6)), ((16, 10), (16, 10))):
        kmap = K.new_map(RegionConfig(grid=grid))
        v = (rng.random(kmap.grid.shape) ** 6 * 1e3).astype(np.float32)
        fast = K.summary(K.KnowledgeMap(kmap.region, kmap.grid, v, 0), blocks)
        # a non-contiguous view of the same values takes the band-by-band loop
        strided = np.zeros((v.shape[0], 2 * v.shape[1]), dtype=np.float32)[:, ::2]
        strided[...] = v
        assert kmap.grid.shape[0] % blocks[1] == 0 and not strided.flags.c_contiguous
        loop = K.summary(K.KnowledgeMap(kmap.region, kmap.grid, strided, 0), blocks)
        np.testing.assert_array_equal(fast, loop)

# --------------------------------------------------------------------------- planner


def test_gaussian_columns_are_the_capped_exponential_bit_for_bit():
    from agent.control import controller as C

    rng = np.random.default_rng(8)
    centres = np.linspace(0.0, 2400.0, 1600)
    means = np.concatenate([rng.uniform(-100.0, 2500.0, 30), [centres[3]]])
    sigmas = np.concatenate([rng.uniform(1.5, 300.0, 30), [1.5]])
    # the capped formula it replaces: exp(-min(z^2 / 2, 700))
    z = (centres[:, None] - means[None, :]) / sigmas[None, :]
    ref = np.exp(-np.minimum(0.5 * z * z, C._EXP_ARG_CAP64))
    got = C._gauss_cols(centres, means, sigmas)
    np.testing.assert_array_equal(got, ref)
    assert (got > 0).all() and got.max() == 1.0


def test_exp_sum_at_cells_is_the_columns_entry_bit_for_bit():
    from agent.control import controller as C

    rng = np.random.default_rng(11)
    centres = np.linspace(0.75, 2399.25, 1600)
    xs32 = centres.astype(np.float32)
    pos, half = rng.uniform(-50.0, 2450.0, 7), rng.uniform(20.0, 80.0, 7)
    t, c = np.geomspace(1e-6, 3.0, 9), rng.uniform(0.1, 2.0, 9)
    full = np.empty((len(centres), len(t) * len(pos)), dtype=np.float32, order="F")
    C._exp_sum_columns(centres, pos, half, t, c, full)
    idx = np.minimum(rng.integers(0, len(centres), size=(len(pos), 40)), len(centres) - 1)
    got = C._exp_sum_at(xs32, idx, pos, half, t, c)
    ref = full[idx[:, :, None], np.arange(len(t))[None, None, :] * len(pos) + np.arange(len(pos))[:, None, None]]
    assert got.shape == (len(pos), 40, len(t))
    np.testing.assert_array_equal(got.view(np.int32), ref.view(np.int32))
    np.testing.assert_array_equal(C._exp_sum_at(xs32, idx, pos, half, t, None) * c.astype(np.float32), got)

def test_far_field_is_the_wide_terms_sum_to_its_stated_error():
    from agent.control import controller as C
    from common.grid import Grid

    grid = Grid.from_region((0.0, 1000.0), (2400.0, 1500.0), (800, 500))
    rng = np.random.default_rng(9)
    # agents inside, on the edge and just outside; cameras as small as the criterion admits
    pos = np.vstack([rng.uniform((0, 1000), (2400, 2500), size=(9, 2)), [[0.0, 1000.0], [2500.0, 900.0]]])
    hw = rng.uniform((50.0, 40.0), (150.0, 120.0), size=(len(pos), 2))
    t, c, _ = C.inverse_exp_sum(C._repulsion_ratio(grid, pos, hw))
    n_w = C._wide_terms(grid, t, hw)
    assert n_w >= 4
    sigma = hw.min(axis=0) / np.sqrt(2.0 * t[n_w - 1])
    assert (np.array([2400.0, 1500.0]) <= C._FAR_SPAN_SIGMAS * sigma + grid.dx_m).all()
    k = C._FAR_DEGREE + 1
    out_x, out_y = np.empty((grid.nx, k)), np.empty((grid.ny, k))
    C._far_field(grid, pos, hw, t[:n_w], c[:n_w], out_x, out_y)
    xs, ys = grid.x_centers_m, grid.y_centers_m
    exact = np.zeros(grid.shape)
    for (px, py), (hx, hy) in zip(pos, hw):
        for m in range(n_w):
            exact += c[m] * np.outer(np.exp(-t[m] * ((ys - py) / hy) ** 2), np.exp(-t[m] * ((xs - px) / hx) ** 2))
    assert np.abs(out_y @ out_x.T - exact).max() <= C.FARFIELD_ATOL * len(pos)


def test_far_field_is_off_on_small_grids_and_for_few_agents():
    from agent.control import controller as C
    from common.grid import Grid

    small = Grid.from_region((0.0, 1000.0), (2400.0, 1500.0), (160, 100))
    big = Grid.from_region((0.0, 1000.0), (2400.0, 1500.0), (800, 500))
    hw = np.full((19, 2), 100.0)
    t, _, _ = C.inverse_exp_sum(10)
    assert C._wide_terms(small, t, hw) == 0
    assert C._wide_terms(big, t, hw) > 0
    # one agent's wide terms fill fewer columns than the basis: not merged
    assert C._wide_terms(big, t, hw[:1]) == 0


def test_predict_states_all_inside_shortcut_is_the_per_row_wall_test():
    from agent.control import controller as C
    from common.motion import MotionLimits, WallMode, predict, propagation

    rng = np.random.default_rng(10)
    bounds = (0.0, 400.0, 0.0, 300.0)
    fn, _ = propagation(1.0, 12, 0.0)
    for walls in (WallMode.BOUNCE, WallMode.STOP):
        inside = np.column_stack([rng.uniform(50, 350, 8), rng.uniform(50, 250, 8), rng.normal(0, 1, (8, 2))])
        got = C.predict_states(inside, 12, 1.0, walls, bounds)
        np.testing.assert_array_equal(got, inside @ fn.T)  # nothing meets a wall: F^n x
        # one row that ends outside, one that starts outside: redone step by step
        mixed = inside.copy()
        mixed[2] = [390.0, 150.0, 5.0, 0.0]
        mixed[5] = [-5.0, 100.0, 1.0, 0.0]
        got, free = C.predict_states(mixed, 12, 1.0, walls, bounds), mixed @ fn.T
        for i in range(len(mixed)):
            free_limits = MotionLimits(math.inf, math.inf, walls, bounds)   # nothing speeds up
            ref = predict(mixed[i], 12.0, 1.0, free_limits) if i in (2, 5) else free[i]
            np.testing.assert_array_equal(got[i], ref)
        assert bounds[0] <= got[2, 0] <= bounds[1]
    assert C.predict_states(np.zeros((0, 4)), 12, 1.0, WallMode.BOUNCE, bounds).shape == (0, 4)


# --------------------------------------------------------------------------- records


def test_quick_constructors_build_the_dataclasses_own_objects():
    import dataclasses

    import pytest

    from agent import core, receive
    from common.messages import LinkStats
    from common.config import load_scenario
    from common.records import build, evolve

    x, p = np.arange(4.0), np.eye(4)
    args = (3, x, p, 7, 6, frozenset({("a", 6, 3)}), (1.5,), (6, 1.0, 2.0, 4.0), None)
    names = ("target_id", "x", "P", "step", "last_detection_step", "applied", "nis", "last_z", "modes")
    fast, ref = build(T.Track, **dict(zip(names, args))), T.Track(*args)
    assert type(fast) is T.Track and vars(fast) == vars(ref)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.step = 8
    bank = T.TrackBank(tracks={3: ref}, step=7, duplicates=2)
    moved = evolve(bank, step=8, lost=1)
    assert vars(moved) == vars(dataclasses.replace(bank, step=8, lost=1)) and bank.step == 7
    with pytest.raises(TypeError, match="no field"):
        evolve(bank, stepp=8)
    wp, u = x[:2], np.zeros(2)
    rec = build(core.PeerRecord, step=4, state=x, waypoint_m=wp, half_width_m=(50.0, 40.0), u_mps2=u)
    assert type(rec) is core.PeerRecord and vars(rec) == vars(core.PeerRecord(4, x, wp, (50.0, 40.0), u))
    with pytest.raises(TypeError, match="exactly the fields"):
        build(core.PeerRecord, step=4, state=x, waypoint_m=wp, half_width_m=(50.0, 40.0))
    stats = build(LinkStats, delivered=3, dropped=1, malformed=0, late=2)
    assert type(stats) is LinkStats and stats == LinkStats(3, 1, 0, 2)
    default = Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "default.toml"
    rs = receive.new_state("uav_0", load_scenario(default), realtime=False)
    assert vars(evolve(rs, step=5, total=stats)) == vars(dataclasses.replace(rs, step=5, total=stats))
