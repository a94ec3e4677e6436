"""Plots of one run (PNG, GIF) drawn off-screen with matplotlib's Agg canvas.

Figures use no pyplot state: each is a ``matplotlib.figure.Figure`` on its own
``FigureCanvasAgg``, saved at a fixed size (:data:`FIGURE_SIZES_PX`, ``DPI`` dots per
inch, never ``bbox_inches="tight"``) so that the pixel size of every file is known.

Maps (trajectories, estimates, the animation) keep the region's aspect: the map's axes
sit centred in a fixed box of the figure (:data:`MAP_BOX`) and shrink to the region's
shape, so a tall or a wide region keeps its proportions and its title stays centred over
it; the colour bar hugs the map, and the legend goes in a column right of the box
(:data:`LEGEND_X`), outside the map, so that it never hides a zone or a target.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse, Polygon, Rectangle

from common.config import Scenario
from experiments.metrics import Analysis

DPI = 100
FIGURE_SIZES_PX: dict[str, tuple[int, int]] = {  # (width, height)
    "trajectories": (1000, 640),
    "estimates": (1000, 640),
    "mission": (900, 600),
    "ospa": (900, 450),
    "cost_map": (1600, 800),
    "animation": (800, 512),
}

# Thesis Fig. 4.3 panels (a)-(h); unknown term names follow, sorted.
COST_TERM_ORDER = ("base", "mission_achievement", "exploration", "targets", "agents",
                   "state_deviation", "waypoints", "total")
COST_TERM_TITLES = {
    "base": "(a) base map", "mission_achievement": "(b) mission achievement",
    "exploration": "(c) region exploration", "targets": "(d) target uncertainty",
    "agents": "(e) agent repulsion", "state_deviation": "(f) travel time / state deviation",
    "waypoints": "(g) waypoint repulsion", "total": "(h) total cost",
}


# left, bottom, width, height (figure fractions) of the box a map is centred in; with no
# legend the map may use the whole width
MAP_BOX = (0.07, 0.08, 0.62, 0.82)
MAP_BOX_WIDE = (0.08, 0.08, 0.84, 0.82)
# the legend's left edge (figure fraction), right of the map box and its colour bar
LEGEND_X = 0.80


def _figure(name: str) -> Figure:
    w, h = FIGURE_SIZES_PX[name]
    fig = Figure(figsize=(w / DPI, h / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, format="png")
    return path


def _extent(an: Analysis) -> tuple[float, float, float, float]:
    return an.grid.bounds_m


def _frame_region(ax, an: Analysis, scenario: Scenario) -> None:
    x0, x1, y0, y1 = _extent(an)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="k", linewidth=1.0))
    for zone in scenario.no_fly_zones:
        ax.add_patch(Polygon(np.asarray(zone.vertices_m, float), closed=True, facecolor="red", alpha=0.25,
                             edgecolor="red", hatch="//", label=None))
        cx, cy = np.mean(np.asarray(zone.vertices_m, float), axis=0)
        ax.text(cx, cy, zone.name, color="darkred", ha="center", va="center", fontsize=8)
    pad_x, pad_y = 0.03 * (x1 - x0), 0.03 * (y1 - y0)
    ax.set_xlim(x0 - pad_x, x1 + pad_x)
    ax.set_ylim(y0 - pad_y, y1 + pad_y)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _map_axes(fig: Figure, legend_column: bool = True):
    """An axes for a map, centred in its box (see :data:`MAP_BOX`)."""
    ax = fig.add_axes(MAP_BOX if legend_column else MAP_BOX_WIDE)
    ax.set_anchor("C")
    return ax


def _colorbar_beside(fig: Figure, ax, im, label: str) -> None:
    """A colour bar as tall as the map, just right of it (after the map took its aspect)."""
    ax.apply_aspect()
    pos = ax.get_position()
    fig.colorbar(im, cax=fig.add_axes((pos.x1 + 0.012, pos.y0, 0.015, pos.height)), label=label)


def _legend_outside(fig: Figure, ax) -> None:
    """The map's legend in the column right of the map box (see :data:`LEGEND_X`), its top level
    with the map's (a wide region's map sits low in its box)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.apply_aspect()
        fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(LEGEND_X, ax.get_position().y1),
                   fontsize=7, ncol=max(1, math.ceil(len(handles) / 25)), borderaxespad=0.0)


def _check_map(name: str, values: Any, shape: tuple[int, int]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected a map of shape {shape} (ny, nx), got {a.shape}")
    return a


def _background(ax, an: Analysis, final_maps: dict[str, np.ndarray] | None):
    if final_maps:
        agent = sorted(final_maps)[0]
        values = _check_map(f"final_maps[{agent!r}]", final_maps[agent], an.grid.shape)
        label = f"knowledge map of {agent}"
        cmap = "viridis"
    else:
        values, label, cmap = an.seen.astype(float), "coverage (cells seen)", "Greys"
    im = ax.imshow(values, origin="lower", extent=_extent(an), cmap=cmap, interpolation="nearest",
                   alpha=0.85)
    return im, label


def _colors(n: int):
    from matplotlib import colormaps
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def plot_trajectories(an: Analysis, scenario: Scenario, final_maps: dict[str, np.ndarray] | None,
                      path: Path) -> Path:
    """Agent and target paths over the final knowledge map (or coverage), with no-fly zones."""
    return _save(trajectories_figure(an, scenario, final_maps), path)


def trajectories_figure(an: Analysis, scenario: Scenario, final_maps: dict[str, np.ndarray] | None) -> Figure:
    """The figure of :func:`plot_trajectories`."""
    fig = _figure("trajectories")
    ax = _map_axes(fig)
    im, label = _background(ax, an, final_maps)
    for i, (a, color) in enumerate(zip(an.agent_ids, _colors(len(an.agent_ids)))):
        xy = an.agent_pos_m[:, i]
        ok = np.all(np.isfinite(xy), axis=1)
        if not ok.any():
            continue
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, linewidth=1.2, label=a)
        first, last = xy[ok][0], xy[ok][-1]
        ax.plot(*first, "o", color=color, markersize=5)
        ax.plot(*last, "^", color=color, markersize=7, markeredgecolor="k")
    for j, t in enumerate(an.target_ids):
        xy = an.target_pos_m[:, j]
        ok = np.all(np.isfinite(xy), axis=1)
        if not ok.any():
            continue
        ax.plot(xy[:, 0], xy[:, 1], "--", color="k", linewidth=1.0)
        ax.plot(*xy[ok][-1], "X", color="orange", markersize=8, markeredgecolor="k")
        ax.annotate(f"T{t}", xy[ok][-1], textcoords="offset points", xytext=(5, 5), fontsize=8)
    _frame_region(ax, an, scenario)
    _colorbar_beside(fig, ax, im, label)
    ax.set_title(f"{scenario.name}: trajectories ({len(an.steps)} steps; o start, ^ end, X target)")
    _legend_outside(fig, ax)
    return fig


def covariance_ellipse(mean_xy: Sequence[float], cov_xy: np.ndarray, n_sigma: float = 2.0,
                       **kwargs: Any) -> Ellipse:
    """The ``n_sigma`` ellipse of a 2-D Gaussian (cov shape (2, 2)) as a matplotlib patch."""
    vals, vecs = np.linalg.eigh(0.5 * (cov_xy + cov_xy.T))
    vals = np.clip(vals, 0.0, None)
    # principal axis: the eigenvector of the largest eigenvalue (eigh sorts ascending)
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    return Ellipse(tuple(mean_xy), width=2 * n_sigma * math.sqrt(vals[1]),
                   height=2 * n_sigma * math.sqrt(vals[0]), angle=angle, **kwargs)


def _sample_steps(n: int, k: int) -> np.ndarray:
    if n == 0 or k <= 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.round(np.linspace(0, n - 1, min(n, k))).astype(int))


def plot_estimates(an: Analysis, scenario: Scenario, path: Path, samples: int = 12) -> Path:
    """True target paths and team estimates with 2-sigma position ellipses at sampled steps."""
    return _save(estimates_figure(an, scenario, samples), path)


def estimates_figure(an: Analysis, scenario: Scenario, samples: int = 12) -> Figure:
    """The figure of :func:`plot_estimates`."""
    fig = _figure("estimates")
    ax = _map_axes(fig)
    colors = _colors(max(len(an.target_ids), 1))
    chosen = _sample_steps(len(an.steps), samples)
    for j, t in enumerate(an.target_ids):
        color = colors[j]
        xy = an.target_pos_m[:, j]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, linewidth=1.0, label=f"target {t} truth")
        est = an.team_state[:, j, :2]
        ax.plot(est[:, 0], est[:, 1], ":", color=color, linewidth=1.0)
        for si in chosen:
            if not np.all(np.isfinite(an.team_state[si, j, :2])):
                continue
            last = si == chosen[-1]
            ax.add_patch(covariance_ellipse(an.team_state[si, j, :2], an.team_cov[si, j, :2, :2], 2.0,
                                            facecolor=color, edgecolor=color,
                                            alpha=0.35 if last else 0.15))
            ax.plot(*an.team_state[si, j, :2], "+", color=color, markersize=6)
    _frame_region(ax, an, scenario)
    ax.set_title("team estimates (+, dotted) with 2-sigma ellipses; truth solid")
    _legend_outside(fig, ax)
    return fig


def plot_mission(an: Analysis, path: Path) -> Path:
    """Mission achievement (team and per agent) and coverage over time."""
    fig = _figure("mission")
    ax1 = fig.add_subplot(2, 1, 1)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    t = an.columns["t_s"]
    for a, color in zip(an.agent_ids, _colors(len(an.agent_ids))):
        ax1.plot(t, an.columns[f"mission_achievement_{a}"], "-", color=color, linewidth=0.7, alpha=0.7, label=a)
    ax1.plot(t, an.columns["mission_achievement_team"], "-k", linewidth=2.0, label="team mean")
    ax1.set_ylabel("mean of C_global")
    ax1.set_title("mission achievement (thesis 4.2)")
    ax1.legend(loc="best", fontsize=7, ncol=3)
    ax1.grid(True, alpha=0.3)
    ax2.plot(t, an.columns["coverage"], "-b", linewidth=1.5)
    ax2.set_ylim(0.0, 1.0)
    ax2.set_ylabel("coverage (fraction of cells seen)")
    ax2.set_xlabel("t [s]")
    ax2.grid(True, alpha=0.3)
    fig.subplots_adjust(hspace=0.35)
    return _save(fig, path)


def plot_ospa(an: Analysis, path: Path) -> Path:
    """OSPA and GOSPA of the team estimates over time (with the analysis's cut-off and order)."""
    c_m, p = an.c_m, an.p
    fig = _figure("ospa")
    ax = fig.add_subplot(1, 1, 1)
    t = an.columns["t_s"]
    ax.plot(t, an.columns["ospa"], "-", label="OSPA")
    ax.plot(t, an.columns["gospa"], "-", label="GOSPA (alpha = 2)")
    ax.axhline(c_m, color="grey", linestyle="--", linewidth=0.8, label=f"cut-off c = {c_m:g} m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"tracking error of the team estimate (c = {c_m:g} m, p = {p:g})")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)
    return _save(fig, path)


def plot_cost_terms(terms: dict[str, np.ndarray], grid_shape: tuple[int, int],
                    extent: tuple[float, float, float, float], path: Path, title: str = "") -> Path:
    """The cost-map panels of thesis Fig. 4.3, one per term (each of shape (ny, nx))."""
    if not terms:
        raise ValueError("cost_terms is empty: nothing to draw")
    names = [n for n in COST_TERM_ORDER if n in terms] + sorted(n for n in terms if n not in COST_TERM_ORDER)
    ncols = 4
    nrows = max(2, math.ceil(len(names) / ncols))
    fig = _figure("cost_map")
    for i, name in enumerate(names):
        values = _check_map(f"cost_terms[{name!r}]", terms[name], grid_shape)
        ax = fig.add_subplot(nrows, ncols, i + 1)
        im = ax.imshow(values, origin="lower", extent=extent, cmap="viridis", interpolation="nearest")
        fig.colorbar(im, ax=ax, shrink=0.75)
        ax.set_title(COST_TERM_TITLES.get(name, name), fontsize=9)
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.04, right=0.97, bottom=0.05, top=0.9, wspace=0.3, hspace=0.3)
    return _save(fig, path)


def animate_run(an: Analysis, scenario: Scenario, path: Path, frames: int) -> Path:
    """An animated GIF of exactly ``frames`` frames over evenly spaced steps.

    Each frame carries its own frame number, so no two frames are identical (Pillow merges
    identical consecutive GIF frames, which would change the count).
    """
    if frames <= 0:
        raise ValueError(f"animate_frames must be > 0 to write a GIF, got {frames}")
    n = len(an.steps)
    picks = np.round(np.linspace(0, max(n - 1, 0), frames)).astype(int)
    fig = _figure("animation")
    ax = _map_axes(fig, legend_column=False)
    _frame_region(ax, an, scenario)
    agent_colors = _colors(len(an.agent_ids))
    trails = [ax.plot([], [], "-", color=c, linewidth=1.0)[0] for c in agent_colors]
    heads = [ax.plot([], [], "^", color=c, markersize=6, markeredgecolor="k")[0] for c in agent_colors]
    tdots = ax.plot([], [], "X", color="orange", markersize=8, markeredgecolor="k", linestyle="none")[0]
    edots = ax.plot([], [], "+", color="k", markersize=8, linestyle="none")[0]
    title = ax.set_title("")
    writer = PillowWriter(fps=10)
    with writer.saving(fig, str(path), dpi=DPI):
        for f, si in enumerate(picks):
            for i in range(len(an.agent_ids)):
                xy = an.agent_pos_m[: si + 1, i] if n else np.zeros((0, 2))
                trails[i].set_data(xy[:, 0], xy[:, 1])
                heads[i].set_data(xy[-1:, 0], xy[-1:, 1])
            if n:
                tdots.set_data(an.target_pos_m[si, :, 0], an.target_pos_m[si, :, 1])
                edots.set_data(an.team_state[si, :, 0], an.team_state[si, :, 1])
                step = int(an.steps[si])
                cov = an.columns["coverage"][si]
                title.set_text(f"frame {f + 1}/{frames}  step {step}  coverage {cov:.2f}")
            else:
                title.set_text(f"frame {f + 1}/{frames}  (no steps recorded)")
            writer.grab_frame()
    return path


def plot_run(run_dir: str | Path, an: Analysis, scenario: Scenario,
             final_maps: dict[str, np.ndarray] | None = None, cost_terms: dict | None = None,
             animate_frames: int = 0, *, cost_title: str = "") -> list[Path]:
    """Write the run's figures into ``run_dir`` and return their paths.

    ``an`` is the run's :func:`experiments.metrics.analyse_records` result, the one its
    summary was made from. Files: ``trajectories.png``, ``estimates.png``, ``mission.png``,
    ``ospa.png``, and ``cost_map.png`` when ``cost_terms`` (name -> (ny, nx)) is given,
    ``animation.gif`` when ``animate_frames > 0``.
    """
    if isinstance(animate_frames, bool) or not isinstance(animate_frames, int) or animate_frames < 0:
        raise ValueError(f"animate_frames must be an integer >= 0, got {animate_frames!r}")
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    # check every map before drawing anything
    for agent, values in sorted((final_maps or {}).items()):
        _check_map(f"final_maps[{agent!r}]", values, an.grid.shape)
    for name, values in sorted((cost_terms or {}).items()):
        _check_map(f"cost_terms[{name!r}]", values, an.grid.shape)
    paths = [plot_trajectories(an, scenario, final_maps, out / "trajectories.png"),
             plot_estimates(an, scenario, out / "estimates.png"),
             plot_mission(an, out / "mission.png"),
             plot_ospa(an, out / "ospa.png")]
    if cost_terms:
        paths.append(plot_cost_terms(cost_terms, an.grid.shape, an.grid.bounds_m, out / "cost_map.png",
                                     title=f"{scenario.name}: cost map terms (thesis Fig. 4.3){cost_title}"))
    if animate_frames > 0:
        paths.append(animate_run(an, scenario, out / "animation.gif", animate_frames))
    return paths
