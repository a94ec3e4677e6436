import numpy as np
import pytest
from PIL import Image

from common.config import AgentsConfig, NoFlyZone, RegionConfig, Scenario, TargetsConfig
from experiments.bench_metrics import synthetic_records
from experiments.metrics import analyse_records
from experiments.plots import COST_TERM_ORDER, FIGURE_SIZES_PX, covariance_ellipse, plot_run

# a non-square grid so that a transposed map fails the shape check
SCEN = Scenario(name="plots", steps=15,
                regions=(RegionConfig(name="main", center_m=(0.0, 500.0), size_m=(1200.0, 600.0), grid=(24, 12)),),
                agents=AgentsConfig(count=3), targets=TargetsConfig(count=2),
                no_fly_zones=(NoFlyZone("box", ((100.0, 400.0), (300.0, 400.0), (300.0, 600.0), (100.0, 600.0))),))


@pytest.fixture(scope="module")
def records():
    """The analysis of a synthetic recording (what plot_run draws from)."""
    return analyse_records(synthetic_records(SCEN, seed=2, summary_blocks=(3, 4)), SCEN)


def _size(path):
    with Image.open(path) as im:
        return im.size


def _not_blank(path):
    with Image.open(path) as im:
        a = np.asarray(im.convert("L"), dtype=float)
    return a.std() > 1.0


def test_run_figures_have_fixed_sizes(tmp_path, records):
    grid = SCEN.region().to_grid()
    maps = {"uav_1": np.ones(grid.shape), "uav_0": np.linspace(0, 1, grid.nx * grid.ny).reshape(grid.shape)}
    terms = {name: np.random.default_rng(i).random(grid.shape) for i, name in enumerate(COST_TERM_ORDER)}
    paths = plot_run(tmp_path / "run", records, SCEN, final_maps=maps, cost_terms=terms)
    names = [p.name for p in paths]
    assert names == ["trajectories.png", "estimates.png", "mission.png", "ospa.png", "cost_map.png"]
    for p in paths:
        assert p.parent == tmp_path / "run"
        assert p.stat().st_size > 1000
        assert _size(p) == FIGURE_SIZES_PX[p.stem]
        assert _not_blank(p)


def test_without_maps_or_terms_and_empty_recording(tmp_path, records):
    paths = plot_run(tmp_path, records, SCEN)
    assert [p.name for p in paths] == ["trajectories.png", "estimates.png", "mission.png", "ospa.png"]
    assert _size(paths[0]) == FIGURE_SIZES_PX["trajectories"]
    empty = plot_run(tmp_path / "empty", analyse_records([], SCEN), SCEN, animate_frames=2)
    assert [_size(p) for p in empty[:4]] == [FIGURE_SIZES_PX[p.stem] for p in empty[:4]]


@pytest.mark.parametrize("frames", [1, 20])  # 20 > 15 recorded steps: steps repeat, frames do not merge
def test_gif_has_exactly_the_frames_asked(tmp_path, records, frames):
    paths = plot_run(tmp_path, records, SCEN, animate_frames=frames)
    gif = paths[-1]
    assert gif.name == "animation.gif"
    with Image.open(gif) as im:
        assert im.n_frames == frames
        assert im.size == FIGURE_SIZES_PX["animation"]


def test_bad_inputs_are_named(tmp_path, records):
    grid = SCEN.region().to_grid()
    with pytest.raises(ValueError, match=r"cost_terms\['total'\].*\(12, 24\)"):
        plot_run(tmp_path, records, SCEN, cost_terms={"total": np.zeros((24, 12))})
    with pytest.raises(ValueError, match="final_maps"):
        plot_run(tmp_path, records, SCEN, final_maps={"uav_0": np.zeros((grid.nx, grid.ny))})
    with pytest.raises(ValueError, match="animate_frames"):
        plot_run(tmp_path, records, SCEN, animate_frames=-1)


def test_two_sigma_ellipse_axes():
    cov = np.array([[9.0, 0.0], [0.0, 4.0]])
    e = covariance_ellipse((1.0, 2.0), cov, 2.0)
    assert (e.width, e.height) == pytest.approx((12.0, 8.0))
    assert e.angle % 180.0 == pytest.approx(0.0)
    rot = covariance_ellipse((0.0, 0.0), np.array([[4.0, 0.0], [0.0, 9.0]]), 2.0)
    assert (rot.width, rot.height) == pytest.approx((12.0, 8.0))
    assert rot.angle % 180.0 == pytest.approx(90.0)
