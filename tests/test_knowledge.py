"""Knowledge map (thesis 3.7, eq. 3.13-3.15) against hand-computed values on non-square grids."""

import numpy as np
import pytest

from agent import knowledge as kn
from reference.knowledge_reference import advance_naive
from common.config import KnowledgeConfig, RegionConfig
from common.messages import Footprint

# x0 = 0, y0 = 0, dx = 10 m, dy = 20 m, nx = 7 columns, ny = 4 rows.
# Cell centres: x = 5, 15, ..., 65; y = 10, 30, 50, 70.
SMALL = RegionConfig(name="small", center_m=(35.0, 40.0), size_m=(70.0, 80.0), grid=(7, 4))
NO_CHANGE = KnowledgeConfig(alpha_fading=1.0, blur_sigma_m=0.0)


def fp(sender="uav_0", step=0, center=(27.0, 52.0), half=(13.0, 15.0), sd=2.0, sl=0.1):
    return Footprint(sender=sender, step=step, center_m=center, half_width_m=half,
                     sigma_disc_m=sd, sigma_lens=sl)


def test_new_map_is_zero_with_grid_shape():
    m = kn.new_map(SMALL)
    assert m.values.shape == (4, 7) and m.step == -1 and m.region == "small"
    assert not m.values.any()


def test_footprint_gain_hits_the_right_rows_and_cols():
    # x in [14, 40] -> centres 15, 25, 35 (cols 1..3); y in [37, 67] -> centre 50 (row 2)
    rows, cols, gain = kn.footprint_gain(SMALL.to_grid(), fp())
    assert (rows, cols) == (slice(2, 3), slice(1, 4))
    # Var = 4 + 0.01 (dx^2 + dy^2), dy = -2, dx = -12, -2, 8
    expected = 1.0 / np.array([[4 + 0.01 * 148, 4 + 0.01 * 8, 4 + 0.01 * 68]])
    np.testing.assert_allclose(gain, expected, rtol=1e-12)


@pytest.mark.parametrize("fn", [kn.advance, advance_naive])
def test_advance_adds_gain_only_inside_footprint(fn):
    m = fn(kn.new_map(SMALL), [fp()], NO_CHANGE, 0)
    expected = np.zeros((4, 7))
    expected[2, 1:4] = 1.0 / np.array([5.48, 4.08, 4.68])
    np.testing.assert_allclose(m.values, expected, rtol=1e-6, atol=0)
    assert m.step == 0


def test_footprint_border_is_closed():
    # centre 35, half width 20: centres 15 and 55 lie exactly on the border and count
    rows, cols, _ = kn.footprint_gain(SMALL.to_grid(), fp(center=(35.0, 30.0), half=(20.0, 0.0)))
    assert (rows, cols) == (slice(1, 2), slice(1, 6))


def test_footprint_partly_outside_adds_overlap_and_outside_adds_nothing():
    g = SMALL.to_grid()
    rows, cols, gain = kn.footprint_gain(g, fp(center=(-5.0, 75.0), half=(12.0, 10.0)))
    # x in [-17, 7] -> col 0; y in [65, 85] -> row 3
    assert (rows, cols) == (slice(3, 4), slice(0, 1))
    np.testing.assert_allclose(gain, [[1.0 / (4 + 0.01 * (100 + 25))]])
    m = kn.advance(kn.new_map(SMALL), [fp(center=(500.0, 52.0)), fp("uav_1", center=(27.0, -90.0))],
                   NO_CHANGE, 0)
    assert not m.values.any()


@pytest.mark.parametrize("vector", [True, False])
def test_footprint_cells_match_naive_mask_on_awkward_cells(vector):
    # cell sizes 0.1 m and 0.3 m are not exact binary fractions; borders on centres
    reg = RegionConfig(center_m=(0.35, 0.45), size_m=(0.7, 0.9), grid=(7, 3))
    g = reg.to_grid()
    x, y = g.mesh()
    rng = np.random.default_rng(5)
    for _ in range(300):
        c = (float(rng.choice(g.x_centers_m)), float(rng.choice(g.y_centers_m)))
        h = (float(rng.integers(0, 4)) * 0.1, float(rng.integers(0, 2)) * 0.3)
        mask = (np.abs(x - c[0]) <= h[0]) & (np.abs(y - c[1]) <= h[1])
        rows, cols, _ = kn.footprint_gain(g, fp(center=c, half=h))
        windowed = np.zeros_like(mask)
        windowed[rows, cols] = True
        assert np.array_equal(windowed, mask)
        added = np.zeros(g.shape, dtype=np.float32)
        kn._add_gains(added, g, [fp(center=c, half=h)], vector=vector)
        assert np.array_equal(added > 0, mask)


def test_blur_of_a_point_on_non_square_cells():
    # dx = 10, dy = 20, blur 5 m: sigma 0.5 cells along x (radius 2), 0.25 along y (radius 1)
    reg = RegionConfig(center_m=(45.0, 50.0), size_m=(90.0, 100.0), grid=(9, 5))
    cfg = KnowledgeConfig(alpha_fading=0.5, blur_sigma_m=5.0)
    start = kn.KnowledgeMap("main", reg.to_grid(), np.zeros((5, 9), dtype=np.float32), 0)
    start.values[2, 4] = 1.0
    wx = np.exp(-2.0 * np.arange(-2, 3) ** 2.0)
    wx /= wx.sum()
    wy = np.exp(-8.0 * np.arange(-1, 2) ** 2.0)
    wy /= wy.sum()
    expected = np.zeros((5, 9))
    expected[1:4, 2:7] = 0.5 * np.outer(wy, wx)
    for fn in (kn.advance, advance_naive):
        got = fn(start, [], cfg, 1).values
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-12)
    # wider along x than along y, as the cells are narrower along x
    assert got[2, 5] > got[3, 4] > 0


def test_blur_reflects_at_the_border():
    reg = RegionConfig(center_m=(45.0, 50.0), size_m=(90.0, 100.0), grid=(9, 5))
    cfg = KnowledgeConfig(alpha_fading=1.0, blur_sigma_m=5.0)
    start = kn.KnowledgeMap("main", reg.to_grid(), np.zeros((5, 9), dtype=np.float32), 0)
    start.values[2, 0] = 1.0
    w = np.exp(-2.0 * np.arange(0, 3) ** 2.0)
    w /= w[0] + 2 * w[1] + 2 * w[2]
    wy = np.exp(-8.0 * np.arange(-1, 2) ** 2.0)
    wy /= wy.sum()
    # reflect: column 0 gets w0 + w1, column 1 gets w1 + w2, column 2 gets w2
    expected = np.zeros((5, 9))
    expected[1:4, 0:3] = np.outer(wy, [w[0] + w[1], w[1] + w[2], w[2]])
    got = kn.advance(start, [], cfg, 1).values
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-12)
    assert got.sum() == pytest.approx(1.0, rel=1e-6)


# blur widths that exercise each implementation: none, shifted adds, correlate1d, DCT
BLURS = [0.0, 5.0, 12.0, 40.0]
GRID = RegionConfig(name="main", center_m=(100.0, -50.0), size_m=(600.0, 460.0), grid=(60, 23))


def test_blur_widths_cover_every_path():
    g = GRID.to_grid()
    methods = [kn.decay_method(g, KnowledgeConfig(blur_sigma_m=s)) for s in BLURS]
    assert methods == ["fade", "shift", "correlate", "dct"]


def random_footprints(rng, grid, step, n, sender_prefix="uav_"):
    return [fp(f"{sender_prefix}{i}", step,
               (float(rng.uniform(grid.x0_m - 60, grid.x1_m + 60)), float(rng.uniform(grid.y0_m - 60, grid.y1_m + 60))),
               (float(rng.uniform(5, 60)), float(rng.uniform(5, 45))), 2.0, float(rng.uniform(0, 0.05)))
            for i in range(n)]


@pytest.mark.parametrize("sigma", BLURS)
def test_fast_matches_naive(sigma):
    cfg = KnowledgeConfig(alpha_fading=0.97, blur_sigma_m=sigma)
    rng = np.random.default_rng(11)
    g = GRID.to_grid()
    fast = naive = kn.new_map(GRID)
    for k in range(25):
        fps = random_footprints(rng, g, k, 6)
        fast, naive = kn.advance(fast, fps, cfg, k), advance_naive(naive, fps, cfg, k)
        scale = float(naive.values.max())
        assert np.abs(fast.values - naive.values).max() <= kn.KNOWLEDGE_RTOL * scale
    assert scale > 0


@pytest.mark.parametrize("sigma", BLURS)
def test_no_footprints_fades_mass_and_max(sigma):
    cfg = KnowledgeConfig(alpha_fading=0.9, blur_sigma_m=sigma)
    rng = np.random.default_rng(2)
    m = kn.advance(kn.new_map(GRID), random_footprints(rng, GRID.to_grid(), 0, 8), cfg, 0)
    mass, peak = float(m.values.sum(dtype=np.float64)), float(m.values.max())
    for k in range(1, 30):
        m = kn.advance(m, [], cfg, k)
        assert m.values.min() >= 0.0
        new_mass, new_peak = float(m.values.sum(dtype=np.float64)), float(m.values.max())
        assert new_mass == pytest.approx(0.9 * mass, rel=1e-5)  # reflect edges: blur keeps mass
        assert new_peak <= peak
        mass, peak = new_mass, new_peak


def test_knowledge_stays_non_negative_with_wide_blur_of_sparse_map():
    cfg = KnowledgeConfig(alpha_fading=0.99, blur_sigma_m=40.0)
    m = kn.advance(kn.new_map(GRID), [fp(center=(100.0, -50.0), half=(10.0, 10.0))], cfg, 0)
    for k in range(1, 6):
        m = kn.advance(m, [], cfg, k)
        assert m.values.min() >= 0.0


def test_gain_paths_are_bit_identical():
    rng = np.random.default_rng(4)
    g = GRID.to_grid()
    base = rng.uniform(0, 1, g.shape).astype(np.float32)
    fps = sorted(random_footprints(rng, g, 3, 12), key=lambda f: f.order_key)
    a, b = base.copy(), base.copy()
    kn._add_gains(a, g, fps, vector=True)
    kn._add_gains(b, g, fps, vector=False)
    assert np.array_equal(a, b) and not np.array_equal(a, base)


def test_arrival_order_does_not_change_the_digest():
    cfg = KnowledgeConfig(alpha_fading=0.95, blur_sigma_m=12.0)
    rng = np.random.default_rng(8)
    g = GRID.to_grid()
    # many footprints on one spot with different gains: float32 sums depend on the order
    stack = [fp(f"uav_{i}", 1, (100.0, -50.0), (40.0, 30.0), float(rng.uniform(1.0, 3.0)), 0.01)
             for i in range(10)]
    a = b = kn.advance(kn.new_map(GRID), random_footprints(rng, g, 0, 5), cfg, 0)
    forward, backward = a.values.copy(), a.values.copy()
    kn._add_gains(forward, g, stack)
    kn._add_gains(backward, g, stack[::-1])
    assert not np.array_equal(forward, backward)  # the data are order-sensitive
    for k in range(1, 5):
        fps = stack if k == 1 else random_footprints(rng, g, k, 5) + random_footprints(rng, g, k - 1, 5, "peer_")
        for order in (fps[::-1], [fps[i] for i in rng.permutation(len(fps))]):
            assert kn.digest(kn.advance(a, fps, cfg, k)) == kn.digest(kn.advance(b, order, cfg, k))
        a, b = kn.advance(a, fps, cfg, k), kn.advance(b, fps[::-1], cfg, k)
    c = kn.advance(b, [fp("uav_0", 5, (100.0, -50.0))], cfg, 5)
    assert kn.digest(kn.advance(a, [], cfg, 5)) != kn.digest(c)


def test_digest_is_bit_exact_and_shape_aware():
    g = SMALL.to_grid()
    v = np.arange(28, dtype=np.float32).reshape(4, 7)
    d = kn.digest(kn.KnowledgeMap("small", g, v, 0))
    assert d == kn.digest(kn.KnowledgeMap("small", g, v.copy(), 0))
    assert d == kn.digest(kn.KnowledgeMap("small", g, v.astype(np.float64), 0))  # wire round trip
    assert len(d) == 32 and int(d, 16) >= 0
    w = v.copy()
    w[3, 6] = np.nextafter(w[3, 6], np.float32(np.inf))
    assert kn.digest(kn.KnowledgeMap("small", g, w, 0)) != d
    flipped = RegionConfig(center_m=(40.0, 35.0), size_m=(80.0, 70.0), grid=(4, 7)).to_grid()
    assert kn.digest(kn.KnowledgeMap("small", flipped, v.reshape(7, 4), 0)) != d


def test_advance_leaves_input_untouched_and_multi_step_equals_single_steps():
    cfg = KnowledgeConfig(alpha_fading=0.9, blur_sigma_m=5.0)
    m0 = kn.advance(kn.new_map(GRID), [fp(center=(100.0, -50.0), half=(30.0, 20.0))], cfg, 3)
    before = m0.values.copy()
    jump = kn.advance(m0, [], cfg, 6)
    steps = kn.advance(kn.advance(kn.advance(m0, [], cfg, 4), [], cfg, 5), [], cfg, 6)
    assert np.array_equal(m0.values, before)
    assert jump.step == 6 and kn.digest(jump) == kn.digest(steps)


def test_bad_advances_are_refused():
    cfg = KnowledgeConfig()
    m = kn.advance(kn.new_map(SMALL), [fp(step=2)], cfg, 2)
    with pytest.raises(ValueError, match="cannot advance"):
        kn.advance(m, [], cfg, 2)
    with pytest.raises(ValueError, match="same"):
        kn.advance(m, [fp(step=3), fp(step=3, center=(1.0, 1.0))], cfg, 3)
    with pytest.raises(ValueError, match="after"):
        kn.advance(m, [fp(step=4)], cfg, 3)
    with pytest.raises(ValueError, match="shape"):
        kn.KnowledgeMap("small", SMALL.to_grid(), np.zeros((7, 4)), 0)


def test_change_region_starts_fresh_and_other_regions_footprints_add_nothing():
    cfg = KnowledgeConfig()
    m = kn.advance(kn.new_map(SMALL), [fp()], cfg, 4)
    assert kn.change_region(m, SMALL) is m
    far = RegionConfig(name="far", center_m=(1000.0, 1000.0), size_m=(300.0, 100.0), grid=(30, 5))
    f = kn.change_region(m, far)
    assert f.region == "far" and f.values.shape == (5, 30) and f.step == 4 and not f.values.any()
    f = kn.advance(f, [fp(step=5)], cfg, 5)  # the footprint lies in the small region only
    assert not f.values.any()


def test_summary_block_means_on_uneven_blocks():
    v = np.arange(28, dtype=np.float32).reshape(4, 7)
    s = kn.summary(kn.KnowledgeMap("small", SMALL.to_grid(), v, 0), blocks=(3, 2))
    # x edges 0, 2, 4, 7; y edges 0, 2, 4
    expected = np.array([[v[0:2, 0:2].mean(), v[0:2, 2:4].mean(), v[0:2, 4:7].mean()],
                         [v[2:4, 0:2].mean(), v[2:4, 2:4].mean(), v[2:4, 4:7].mean()]])
    assert s.shape == (2, 3)
    np.testing.assert_allclose(s, expected)
    default = kn.summary(kn.new_map(RegionConfig()))
    assert default.shape == (10, 16)
    with pytest.raises(ValueError, match="blocks"):
        kn.summary(kn.KnowledgeMap("small", SMALL.to_grid(), v, 0), blocks=(8, 2))
