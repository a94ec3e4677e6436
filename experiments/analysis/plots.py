"""Plots of one run (PNG, GIF) drawn off-screen with matplotlib's Agg canvas.

Figures use no pyplot state: each is a ``matplotlib.figure.Figure`` on its own
``FigureCanvasAgg``, saved at a fixed size (:data:`FIGURE_SIZES_PX`, ``DPI`` dots per
inch, never ``bbox_inches="tight"``) so that the pixel size of every file is known.

Maps (trajectories, estimates, the animation) keep the region's aspect and are as large
as the figure allows (:func:`_lay_out_map`): the legend goes right of the map (and its
colour bar) or below it, whichever leaves the larger map, outside the map so that it never
hides a zone or a target. Everything drawn on a map has a legend entry; a no-fly zone is
named there (not on the map, where its name would sit on targets and paths). A target is
drawn only while it is present: a target that left ends at its departure step, marked
where it left.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse, Patch, Polygon, Rectangle

from common.config import Scenario
from experiments.analysis.metrics import Analysis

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

# pixels kept around a map for its tick and axis labels, its title, its colour bar (with
# ticks and label) and between the map and its legend
MARGIN_PX = {"left": 80, "right": 10, "bottom": 48, "top": 34, "colorbar": 92, "gap": 14}
LEGEND_FONTSIZE = 8
# one hatch per zone, so that the legend tells the zones apart
ZONE_HATCHES = ("//", "\\\\", "xx", "..", "++", "--", "||", "oo")
TARGET_COLOR = "orange"
LEFT_COLOR = "0.55"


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


def _frame_region(ax, an: Analysis, scenario: Scenario) -> list[tuple[Any, str]]:
    """The region's border and its no-fly zones (above a background image), the limits and the
    equal aspect; returns the zones' legend entries (handle, label), each zone by name."""
    x0, x1, y0, y1 = _extent(an)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="k", linewidth=1.0))
    entries = []
    for i, zone in enumerate(scenario.no_fly_zones):
        # an opaque edge and hatch on a light fill: visible on any colour map
        patch = ax.add_patch(Polygon(np.asarray(zone.vertices_m, float), closed=True,
                                     facecolor=(1.0, 1.0, 1.0, 0.45), edgecolor="red", linewidth=1.5,
                                     hatch=ZONE_HATCHES[i % len(ZONE_HATCHES)], zorder=2.5))
        entries.append((patch, f"no-fly zone {zone.name}"))
    pad_x, pad_y = 0.03 * (x1 - x0), 0.03 * (y1 - y0)
    ax.set_xlim(x0 - pad_x, x1 + pad_x)
    ax.set_ylim(y0 - pad_y, y1 + pad_y)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return entries


def _legend_size_px(fig: Figure, handles, labels, ncol: int) -> tuple[float, float]:
    legend = fig.legend(handles, labels, ncol=ncol, fontsize=LEGEND_FONTSIZE)
    box = legend.get_window_extent(fig.canvas.get_renderer())
    legend.remove()
    return box.width, box.height


def _lay_out_map(fig: Figure, ax, entries: Sequence[tuple[Any, str]], im=None, colorbar_label: str = "") -> None:
    """Place the map ``ax`` (its limits and equal aspect set), its colour bar (of ``im``, when
    given) and the legend of ``entries`` ((handle, label) of each kind of thing drawn), so that
    the map is as large as the figure allows.

    The legend goes right of the map and colour bar, its top level with the map's, or below
    the map, centred, whichever leaves the larger map; the group is centred in the figure.
    """
    w, h = fig.bbox.width, fig.bbox.height
    m = MARGIN_PX
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    aspect = (x1 - x0) / (y1 - y0)
    cbar = m["colorbar"] if im is not None else 0
    # the colour bar's label is centred on the bar: on a short map it reaches below (and above) it
    reach = _text_length_px(fig, colorbar_label) / 2 + 4 if im is not None else 0.0
    handles, labels = [e[0] for e in entries], [e[1] for e in entries]
    n = len(handles)
    free_w, free_h = w - m["left"] - m["right"] - cbar, h - m["top"] - m["bottom"]
    options = []  # (where, ncol, legend w, legend h, box w, box h): the box the map must fit in
    if n:
        ncol = 1
        lw, lh = _legend_size_px(fig, handles, labels, ncol)
        while lh > free_h and ncol < n:
            ncol += 1
            lw, lh = _legend_size_px(fig, handles, labels, ncol)
        options.append(("right", ncol, lw, lh, free_w - m["gap"] - lw, free_h))
        ncol = n
        lw, lh = _legend_size_px(fig, handles, labels, ncol)
        while lw > w - m["left"] - m["right"] and ncol > 1:
            ncol -= 1
            lw, lh = _legend_size_px(fig, handles, labels, ncol)
        room = h - m["top"] - m["gap"] - lh
        options.append(("below", ncol, lw, lh, free_w, min(room - m["bottom"], 2 * (room - reach))))
    else:
        options.append(("none", 0, 0.0, 0.0, free_w, free_h))

    def map_px(opt):
        map_w = max(1.0, min(opt[4], opt[5] * aspect))
        return map_w, map_w / aspect

    where, ncol, lw, lh, _, _ = best = max(options, key=lambda o: map_px(o)[0] * map_px(o)[1])
    map_w, map_h = map_px(best)
    if where == "below":
        under = max(m["bottom"], reach - map_h / 2)  # from the map's bottom edge to the legend's gap
        spare = h - (m["top"] + map_h + under + m["gap"] + lh)
        left, bottom = m["left"] + (free_w - map_w) / 2, spare / 2 + lh + m["gap"] + under
    elif where == "right":
        left = m["left"] + (free_w - m["gap"] - lw - map_w) / 2
        bottom = m["bottom"] + (free_h - map_h) / 2
    else:
        left, bottom = m["left"] + (free_w - map_w) / 2, m["bottom"] + (free_h - map_h) / 2
    ax.set_position((left / w, bottom / h, map_w / w, map_h / h))
    ax.set_anchor("C")
    if im is not None:
        fig.colorbar(im, cax=fig.add_axes(((left + map_w + 12) / w, bottom / h, 15 / w, map_h / h)),
                     label=colorbar_label)
    if where == "right":
        fig.legend(handles, labels, loc="upper left", ncol=ncol, fontsize=LEGEND_FONTSIZE, borderaxespad=0.0,
                   bbox_to_anchor=((left + map_w + cbar + m["gap"]) / w, (bottom + map_h) / h))
    elif where == "below":
        fig.legend(handles, labels, loc="upper center", ncol=ncol, fontsize=LEGEND_FONTSIZE, borderaxespad=0.0,
                   bbox_to_anchor=((left + map_w / 2) / w, (bottom - under) / h))


def _text_length_px(fig: Figure, text: str) -> float:
    """How long ``text`` is in pixels at the default font size."""
    if not text:
        return 0.0
    t = fig.text(0.0, 0.0, text)
    length = t.get_window_extent(fig.canvas.get_renderer()).width
    t.remove()
    return length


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


def _last_truth_row(an: Analysis) -> int:
    """The last step row at which the truth placed anything (-1 for none)."""
    rows = np.flatnonzero(np.isfinite(an.agent_pos_m).all(axis=2).any(axis=1)
                          | np.isfinite(an.target_pos_m).all(axis=2).any(axis=1))
    return int(rows[-1]) if rows.size else -1


def _present(an: Analysis) -> np.ndarray:
    """Where each target is in the truth: bool, shape (S, T)."""
    return np.isfinite(an.target_pos_m).all(axis=2)


def _departures(an: Analysis) -> dict[int, int]:
    """Target column -> the row of its last present step, for the targets that left before
    the truth's last step."""
    present, end = _present(an), _last_truth_row(an)
    out = {}
    for j in range(present.shape[1]):
        rows = np.flatnonzero(present[:, j])
        if rows.size and rows[-1] < end:
            out[j] = int(rows[-1])
    return out


def _entry(label: str, marker: str = "", linestyle: str = "none", **style) -> tuple[Line2D, str]:
    """A legend entry (handle, label) for a style drawn on a map, in neutral colours."""
    return Line2D([], [], marker=marker, linestyle=linestyle, **style), label


def _mark_targets(ax, an: Analysis, colors: Sequence | None = None) -> list[tuple[Any, str]]:
    """Each target where it is at the end (X, in its colour or orange), or, for one that left,
    where it left (a grey X edged in its colour, labelled with the step it left at), with its
    id; returns the legend entries of the kinds drawn."""
    present, gone = _present(an), _departures(an)
    kinds = set()
    for j, t in enumerate(an.target_ids):
        rows = np.flatnonzero(present[:, j])
        if not rows.size:
            continue
        xy = an.target_pos_m[rows[-1], j]
        face = colors[j] if colors is not None else TARGET_COLOR
        if j in gone:
            kinds.add("left")
            ax.plot(*xy, "X", color=LEFT_COLOR, markersize=8, markeredgecolor=face, markeredgewidth=1.5, zorder=4)
            text = f"T{t} left at step {int(an.steps[rows[-1]]) + 1}"
        else:
            kinds.add("end")
            ax.plot(*xy, "X", color=face, markersize=9, markeredgecolor="k", zorder=4)
            text = f"T{t}"
        ax.annotate(text, xy, textcoords="offset points", xytext=(6, -10), fontsize=8, zorder=4,
                    bbox={"boxstyle": "round,pad=0.15", "facecolor": "white", "alpha": 0.7, "linewidth": 0})
    entries = []
    if "end" in kinds:
        entries.append(_entry("target at the end", "X", color=TARGET_COLOR if colors is None else "0.3",
                              markersize=9, markeredgecolor="k"))
    if "left" in kinds:
        entries.append(_entry("target that left, where it left", "X", color=LEFT_COLOR, markersize=8,
                              markeredgecolor="k"))
    return entries


def _present_only(an: Analysis, values: np.ndarray) -> np.ndarray:
    """``values`` (S, T, 2) with NaN wherever the target is not in the truth."""
    return np.where(_present(an)[:, :, None], values, np.nan)


def plot_trajectories(an: Analysis, scenario: Scenario, final_maps: dict[str, np.ndarray] | None,
                      path: Path) -> Path:
    """Agent and target paths over the final knowledge map (or coverage), with no-fly zones."""
    return _save(trajectories_figure(an, scenario, final_maps), path)


def trajectories_figure(an: Analysis, scenario: Scenario, final_maps: dict[str, np.ndarray] | None) -> Figure:
    """The figure of :func:`plot_trajectories`."""
    fig = _figure("trajectories")
    ax = fig.add_axes((0.1, 0.1, 0.8, 0.8))
    im, label = _background(ax, an, final_maps)
    entries = []
    for i, (a, color) in enumerate(zip(an.agent_ids, _colors(len(an.agent_ids)))):
        xy = an.agent_pos_m[:, i]
        ok = np.all(np.isfinite(xy), axis=1)
        if not ok.any():
            continue
        entries.append((ax.plot(xy[:, 0], xy[:, 1], "-", color=color, linewidth=1.2)[0], a))
        first, last = xy[ok][0], xy[ok][-1]
        ax.plot(*first, "o", color=color, markersize=5)
        ax.plot(*last, "^", color=color, markersize=7, markeredgecolor="k")
    if entries:
        entries += [_entry("agent start", "o", color="0.4", markersize=5),
                    _entry("agent end", "^", color="0.4", markersize=7, markeredgecolor="k")]
    target_xy = _present_only(an, an.target_pos_m)
    for j in range(len(an.target_ids)):
        ax.plot(target_xy[:, j, 0], target_xy[:, j, 1], "--", color="k", linewidth=1.0)
    if np.isfinite(target_xy).any():
        entries.append(_entry("target path (truth)", linestyle="--", color="k", linewidth=1.0))
    entries += _mark_targets(ax, an)
    entries += _frame_region(ax, an, scenario)
    ax.set_title(f"{scenario.name}: trajectories ({len(an.steps)} steps)")
    _lay_out_map(fig, ax, entries, im, label)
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
    """The figure of :func:`plot_estimates`: each target in its colour (a static one is its X),
    its team estimate only while it is in the truth."""
    fig = _figure("estimates")
    ax = fig.add_axes((0.1, 0.1, 0.8, 0.8))
    colors = _colors(max(len(an.target_ids), 1))
    chosen = _sample_steps(len(an.steps), samples)
    truth = _present_only(an, an.target_pos_m)
    est = _present_only(an, an.team_state[:, :, :2])
    entries, estimated = [], False
    for j, t in enumerate(an.target_ids):
        color = colors[j]
        if not np.isfinite(truth[:, j]).any():
            continue
        ax.plot(truth[:, j, 0], truth[:, j, 1], "-", color=color, linewidth=1.0)
        entries.append((Line2D([], [], marker="X", color=color, markeredgecolor="k", linewidth=1.0), f"target {t}"))
        ax.plot(est[:, j, 0], est[:, j, 1], ":", color=color, linewidth=1.0)
        rows = [si for si in chosen if np.all(np.isfinite(est[si, j]))]
        for si in rows:
            ax.add_patch(covariance_ellipse(est[si, j], an.team_cov[si, j, :2, :2], 2.0, facecolor=color,
                                            edgecolor=color, alpha=0.35 if si == rows[-1] else 0.15))
            ax.plot(*est[si, j], "+", color=color, markersize=6)
        estimated = estimated or bool(rows)
    if entries:
        entries.append(_entry("truth path", linestyle="-", color="0.3", linewidth=1.0))
    if estimated:
        entries += [_entry("team estimate (+ sampled)", "+", linestyle=":", color="0.3", linewidth=1.0),
                    (Patch(facecolor="0.3", alpha=0.3, edgecolor="0.3"), "2-sigma ellipse")]
    entries += _mark_targets(ax, an, colors)
    entries += _frame_region(ax, an, scenario)
    ax.set_title(f"{scenario.name}: team estimates with 2-sigma ellipses at {len(chosen)} steps")
    _lay_out_map(fig, ax, entries)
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


def _animation(an: Analysis, scenario: Scenario):
    """The animation's figure and ``show(row, title)``, which puts it at step row ``row``: each
    agent's trail, its head and its id; each present target (X, its id) and its team estimate
    (+); the legend and the zones."""
    fig = _figure("animation")
    ax = fig.add_axes((0.1, 0.1, 0.8, 0.8))
    entries = _frame_region(ax, an, scenario)
    agent_colors = _colors(len(an.agent_ids))
    trails = [ax.plot([], [], "-", color=c, linewidth=1.0)[0] for c in agent_colors]
    heads = [ax.plot([], [], "^", color=c, markersize=6, markeredgecolor="k")[0] for c in agent_colors]
    tags = [ax.annotate(a, (0.0, 0.0), textcoords="offset points", xytext=(5, 4), fontsize=7, color="k",
                        visible=False) for a in an.agent_ids]
    tdots = ax.plot([], [], "X", color=TARGET_COLOR, markersize=8, markeredgecolor="k", linestyle="none", zorder=4)[0]
    ttags = [ax.annotate(f"T{t}", (0.0, 0.0), textcoords="offset points", xytext=(6, -10), fontsize=7,
                         visible=False) for t in an.target_ids]
    edots = ax.plot([], [], "+", color="k", markersize=8, linestyle="none", zorder=4)[0]
    entries = ([(Line2D([], [], marker="^", color=c, markeredgecolor="k", markersize=6), a)
                for a, c in zip(an.agent_ids, agent_colors)]
               + [_entry("target (truth)", "X", color=TARGET_COLOR, markersize=8, markeredgecolor="k"),
                  _entry("team estimate", "+", color="k", markersize=8)] + entries)
    title = ax.set_title("")
    _lay_out_map(fig, ax, entries)
    truth = _present_only(an, an.target_pos_m)
    est = _present_only(an, an.team_state[:, :, :2])

    def show(row: int | None, text: str) -> None:
        for i in range(len(an.agent_ids)):
            xy = an.agent_pos_m[: row + 1, i] if row is not None else np.zeros((0, 2))
            trails[i].set_data(xy[:, 0], xy[:, 1])
            ok = xy[np.all(np.isfinite(xy), axis=1)]
            heads[i].set_data(ok[-1:, 0], ok[-1:, 1])
            here = row is not None and bool(np.all(np.isfinite(an.agent_pos_m[row, i])))
            tags[i].set_visible(here)
            if here:
                tags[i].xy = tuple(an.agent_pos_m[row, i])
        if row is not None:
            tdots.set_data(truth[row, :, 0], truth[row, :, 1])
            edots.set_data(est[row, :, 0], est[row, :, 1])
            for j, tag in enumerate(ttags):
                here = bool(np.all(np.isfinite(truth[row, j])))
                tag.set_visible(here)
                if here:
                    tag.xy = tuple(truth[row, j])
        title.set_text(text)

    return fig, show


def animation_frame(an: Analysis, scenario: Scenario, row: int) -> Figure:
    """The animation's figure at step row ``row`` (what :func:`animate_run` draws for that step)."""
    fig, show = _animation(an, scenario)
    show(row, f"step {int(an.steps[row])}")
    return fig


def animate_run(an: Analysis, scenario: Scenario, path: Path, frames: int) -> Path:
    """An animated GIF of exactly ``frames`` frames over evenly spaced steps.

    Each frame carries its own frame number, so no two frames are identical (Pillow merges
    identical consecutive GIF frames, which would change the count).
    """
    if frames <= 0:
        raise ValueError(f"animate_frames must be > 0 to write a GIF, got {frames}")
    n = len(an.steps)
    picks = np.round(np.linspace(0, max(n - 1, 0), frames)).astype(int)
    fig, show = _animation(an, scenario)
    writer = PillowWriter(fps=10)
    with writer.saving(fig, str(path), dpi=DPI):
        for f, si in enumerate(picks):
            if n:
                show(int(si), f"frame {f + 1}/{frames}  step {int(an.steps[si])}  "
                              f"coverage {an.columns['coverage'][si]:.2f}")
            else:
                show(None, f"frame {f + 1}/{frames}  (no steps recorded)")
            writer.grab_frame()
    return path


def plot_run(run_dir: str | Path, an: Analysis, scenario: Scenario,
             final_maps: dict[str, np.ndarray] | None = None, cost_terms: dict | None = None,
             animate_frames: int = 0, *, cost_title: str = "") -> list[Path]:
    """Write the run's figures into ``run_dir`` and return their paths.

    ``an`` is the run's :func:`experiments.analysis.metrics.analyse_records` result, the one its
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
