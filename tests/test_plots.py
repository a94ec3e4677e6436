import numpy as np
import pytest
from PIL import Image

from common.config import AgentsConfig, NoFlyZone, RegionConfig, Scenario, TargetsConfig
from experiments.bench_metrics import synthetic_records
from experiments.metrics import analyse_records
from experiments.plots import (COST_TERM_ORDER, FIGURE_SIZES_PX, MAP_BOX, covariance_ellipse, estimates_figure,
                               plot_run, trajectories_figure)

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


def _region_scenario(size_m, grid):
    """SCEN on another region, with a zone and the agents' paths in it."""
    w, h = size_m
    zone = NoFlyZone("zone", ((-0.1 * w, -0.1 * h), (0.1 * w, -0.1 * h), (0.1 * w, 0.1 * h), (-0.1 * w, 0.1 * h)))
    return Scenario(name="shape", steps=12, regions=(RegionConfig(name="main", center_m=(0.0, 0.0), size_m=size_m,
                                                                  grid=grid),),
                    agents=AgentsConfig(count=12), targets=TargetsConfig(count=2), no_fly_zones=(zone,))


def _extent(fig, artist):
    return artist.get_window_extent(fig.canvas.get_renderer())


@pytest.mark.parametrize("size_m, grid", [((300.0, 2400.0), (6, 48)),     # tall: 1 : 8
                                          ((4000.0, 250.0), (80, 5))])    # wide: 16 : 1
def test_tall_and_wide_regions_keep_their_aspect_a_centred_title_and_the_legend_off_the_map(size_m, grid):
    sc = _region_scenario(size_m, grid)
    an = analyse_records(synthetic_records(sc, seed=3, summary_blocks=(1, 2)), sc)
    # legend entries: the agents on the trajectories, the targets on the estimates
    for fig, entries in ((trajectories_figure(an, sc, None), 12), (estimates_figure(an, sc), 2)):
        fig.canvas.draw()
        ax = fig.axes[0]
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        box = _extent(fig, ax)
        # one metre is as long on x as on y: the box has the data's shape
        assert ax.get_aspect() == 1.0
        assert box.height / box.width == pytest.approx((y1 - y0) / (x1 - x0), rel=0.01)
        # the map fills its box along its long side, centred
        fw, fh = fig.bbox.width, fig.bbox.height
        bl, bb, bw, bh = MAP_BOX
        along = (box.height, bh * fh) if size_m[1] > size_m[0] else (box.width, bw * fw)
        assert along[0] == pytest.approx(along[1], rel=0.01)
        assert (box.x0 + box.x1) / 2 == pytest.approx((bl + bw / 2) * fw, abs=1.0)
        assert (box.y0 + box.y1) / 2 == pytest.approx((bb + bh / 2) * fh, abs=1.0)
        title = _extent(fig, ax.title)
        assert ax.title.get_text() and (title.x0 + title.x1) / 2 == pytest.approx((box.x0 + box.x1) / 2, abs=1.0)
        assert title.x0 >= 0 and title.x1 <= fw and title.y0 >= box.y1 and title.y1 <= fh
        # the legend is the figure's, outside the map (and its colour bar), inside the figure
        assert ax.get_legend() is None and len(fig.legends) == 1
        legend = _extent(fig, fig.legends[0])
        for other in fig.axes:
            assert not legend.overlaps(_extent(fig, other))
        assert legend.x0 >= box.x1 and legend.x1 <= fw and legend.y0 >= 0 and legend.y1 <= fh
        assert len(fig.legends[0].get_texts()) == entries
