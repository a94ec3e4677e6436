import dataclasses

import numpy as np
import pytest
from matplotlib.image import AxesImage
from matplotlib.patches import Ellipse, Polygon
from PIL import Image

from common.config import AgentsConfig, NoFlyZone, RegionConfig, Scenario, TargetsConfig
from experiments.bench.metrics import synthetic_records
from experiments.analysis.metrics import analyse_records
from experiments.analysis.plots import (COST_TERM_ORDER, FIGURE_SIZES_PX, covariance_ellipse, estimates_figure, plot_run,
                               trajectories_figure)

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


def _legend_texts(fig):
    assert len(fig.legends) == 1
    return [t.get_text() for t in fig.legends[0].get_texts()]


def _map_checks(fig, long_side_fraction):
    """The map keeps its aspect, fills the figure along its long side, has its title centred
    over it, and the legend is outside every axes (tick and axis labels included), inside the figure."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    ax = fig.axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    box = _extent(fig, ax)
    # one metre is as long on x as on y: the box has the data's shape
    assert ax.get_aspect() == 1.0
    assert box.height / box.width == pytest.approx((y1 - y0) / (x1 - x0), rel=0.01)
    fw, fh = fig.bbox.width, fig.bbox.height
    assert max(box.width / fw, box.height / fh) >= long_side_fraction
    title = _extent(fig, ax.title)
    assert ax.title.get_text() and (title.x0 + title.x1) / 2 == pytest.approx((box.x0 + box.x1) / 2, abs=1.0)
    assert title.x0 >= 0 and title.x1 <= fw and title.y0 >= box.y1 and title.y1 <= fh
    assert ax.get_legend() is None and len(fig.legends) == 1
    legend = _extent(fig, fig.legends[0])
    for other in fig.axes:   # the map, its colour bar: their boxes, titles, ticks and labels
        parts = [_extent(fig, other), other.xaxis.get_tightbbox(renderer), other.yaxis.get_tightbbox(renderer)]
        if other.title.get_text():
            parts.append(_extent(fig, other.title))
        assert not any(legend.overlaps(p) for p in parts if p is not None)
    assert legend.x0 >= 0 and legend.x1 <= fw and legend.y0 >= 0 and legend.y1 <= fh
    return box


@pytest.mark.parametrize("size_m, grid", [((300.0, 2400.0), (6, 48)),     # tall: 1 : 8
                                          ((4000.0, 250.0), (80, 5))])    # wide: 16 : 1
def test_tall_and_wide_regions_keep_their_aspect_a_centred_title_and_the_legend_off_the_map(size_m, grid):
    sc = _region_scenario(size_m, grid)
    an = analyse_records(synthetic_records(sc, seed=3, summary_blocks=(1, 2)), sc)
    traj, est = trajectories_figure(an, sc, None), estimates_figure(an, sc)
    for fig in (traj, est):
        _map_checks(fig, 0.75)
    assert [f"uav_{i}" for i in range(12)] == [t for t in _legend_texts(traj) if t.startswith("uav_")]
    assert {"target 0", "target 1"} <= set(_legend_texts(est))


def test_a_map_of_the_default_regions_shape_fills_most_of_its_figure():
    """2400 x 1500 m (the default region): the map, not blank paper, takes most of the figure."""
    sc = _region_scenario((2400.0, 1500.0), (48, 30))
    an = analyse_records(synthetic_records(sc, seed=3, summary_blocks=(1, 2)), sc)
    for fig in (trajectories_figure(an, sc, None), estimates_figure(an, sc)):
        box = _map_checks(fig, 0.75)
        assert box.width * box.height >= 0.5 * fig.bbox.width * fig.bbox.height


def _static_and_departed(records, leave_row=9):
    """The synthetic run with target 0 static and target 1 gone from ``leave_row + 1`` on (its
    team estimate still there: the agents coast their tracks)."""
    pos = records.target_pos_m.copy()
    pos[:, 0] = pos[0, 0]
    pos[leave_row + 1:, 1] = np.nan
    return dataclasses.replace(records, target_pos_m=pos)


def _points(fig):
    """Every point a line or marker of the map draws, and every ellipse centre: (n, 2)."""
    ax = fig.axes[0]
    pts = [np.asarray(line.get_xydata(), float).reshape(-1, 2) for line in ax.lines]
    pts += [np.asarray([p.center]) for p in ax.patches if isinstance(p, Ellipse)]
    pts = np.concatenate(pts)
    return pts[np.all(np.isfinite(pts), axis=1)]


def test_a_static_target_is_drawn_and_a_departed_one_ends_where_it_left(records):
    an = _static_and_departed(records)
    est = estimates_figure(an, SCEN)
    traj = trajectories_figure(an, SCEN, None)
    for fig in (est, traj):
        ax = fig.axes[0]
        # the static target has a marker at its place (a line of zero length shows nothing)
        assert any(line.get_marker() not in ("None", "", None) and
                   np.allclose(np.asarray(line.get_xydata(), float).reshape(-1, 2), an.target_pos_m[0, 0])
                   for line in ax.lines)
        # nothing of target 1 after it left: no truth point, and (estimates) no estimate either
        pts = _points(fig)
        after = np.concatenate([records.target_pos_m[10:, 1], an.team_state[10:, 1, :2]])
        assert not any(np.any(np.all(np.isclose(pts, p), axis=1)) for p in after)
        assert np.any(np.all(np.isclose(pts, an.target_pos_m[9, 1]), axis=1))   # its path reaches step 9
        texts = [t.get_text() for t in ax.texts]
        assert "T1 left at step 10" in texts and "T0" in texts
        assert "target that left, where it left" in _legend_texts(fig)
    # its team estimate is drawn up to its last step
    assert np.any(np.all(np.isclose(_points(est), an.team_state[9, 1, :2]), axis=1))


def test_every_kind_of_thing_drawn_on_a_map_is_in_its_legend(records):
    traj = _legend_texts(trajectories_figure(records, SCEN, None))
    assert traj == ["uav_0", "uav_1", "uav_2", "agent start", "agent end", "target path (truth)",
                    "target at the end", "no-fly zone box"]
    est = _legend_texts(estimates_figure(records, SCEN))
    assert est == ["target 0", "target 1", "truth path", "team estimate (+ sampled)", "2-sigma ellipse",
                   "target at the end", "no-fly zone box"]


def test_a_zone_stands_out_over_the_knowledge_map_and_is_named_in_the_legend_not_on_the_map(records):
    grid = SCEN.region().to_grid()
    fig = trajectories_figure(records, SCEN, {"uav_0": np.ones(grid.shape)})
    ax = fig.axes[0]
    (zone,) = [p for p in ax.patches if isinstance(p, Polygon)]
    (image,) = [i for i in ax.get_children() if isinstance(i, AxesImage)]
    assert zone.get_zorder() > image.get_zorder()
    assert zone.get_edgecolor()[3] == 1.0 and zone.get_hatch()
    assert "box" not in [t.get_text() for t in ax.texts]


def test_an_animation_frame_has_a_legend_and_each_agents_id_at_its_head(records):
    from experiments.analysis.plots import animation_frame

    row = 7
    fig = animation_frame(records, SCEN, row)
    _map_checks(fig, 0.75)
    legend = _legend_texts(fig)
    assert legend[:3] == ["uav_0", "uav_1", "uav_2"] and "no-fly zone box" in legend
    assert {"target (truth)", "team estimate"} <= set(legend)
    tags = {t.get_text(): t.xy for t in fig.axes[0].texts if t.get_visible()}
    for i, a in enumerate(records.agent_ids):
        assert tags[a] == pytest.approx(tuple(records.agent_pos_m[row, i]))
    for j, t in enumerate(records.target_ids):
        assert tags[f"T{t}"] == pytest.approx(tuple(records.target_pos_m[row, j]))
