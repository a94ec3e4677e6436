"""Scenario files: TOML (stdlib ``tomllib``) into frozen dataclasses, the schema declared once.

Each field of the dataclasses below carries its metadata once (:func:`_f`): unit, bounds or
allowed values, a one-line description and where its default comes from -- the thesis with
its section and file (``thesis 4.1, AgentController.m``) or ``ours`` with the reason. One
generic reader (:class:`_Walk`) walks the dataclasses and the TOML data together; the
rules that tie fields to each other follow it in :func:`parse_scenario`.
:func:`scenario_to_dict` is the same walk backwards (:func:`dump_scenario` writes it as TOML).
The field reference ``docs/scenario.md`` is generated from the same metadata by
:mod:`common.scenario_doc`, which is also the command line that checks a file.

A file states only what it changes. Unknown tables or keys (with a "did you mean" for a
misspelt one), wrong types and out-of-range values raise :class:`ScenarioError`, whose
message names the file, the dotted field (``[i]`` for the i-th of an array of tables) and
the offending value, before anything starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
import tomllib
import types
import typing
from dataclasses import MISSING, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np
import tomli_w

from common.faults import ModelError, check_probability, model_params, parse_link
from common.grid import Grid, points_in_polygon, polygon_overlaps_rect, zone_clearance_m
from common.messages import HELD_WINDOW_STEPS
from common.motion import WallMode

WALLS = tuple(m.value for m in WallMode)
LOST_LINK_MODES = ("hold", "none")   # safety.lost_link (agent/control/separation.py)


class ScenarioError(ValueError):
    """A scenario file (or override) that cannot be run: names file, field and value."""

    def __init__(self, source: str, field_path: str, problem: str, value: Any = None,
                 hint: str | None = None):
        self.source, self.field_path, self.problem, self.value = source, field_path, problem, value
        shown = "" if value is None else f" (got {value!r})"
        super().__init__(f"{source}: {field_path}: {problem}{shown}" + (f"; {hint}" if hint else ""))


def did_you_mean(word: str, known: typing.Iterable[str]) -> str | None:
    """``"did you mean 'x'?"`` for the closest of ``known`` to a misspelt ``word``, else None."""
    close = difflib.get_close_matches(str(word), sorted(known), n=1)
    return f"did you mean {close[0]!r}?" if close else None


def _f(default: Any = MISSING, *, doc: str, src: str, unit: str = "", factory: Any = None,
       **rules: Any) -> Any:
    """A dataclass field with its schema metadata.

    ``doc`` one line; ``src`` where the default comes from (``"thesis <section>, <file>"``
    or ``"ours: <reason>"``). Rules: ``ge``/``gt``/``le`` bounds (of each element for lists),
    ``choices``, ``min_len`` (points), ``table`` (the TOML table a top-level field lives in),
    ``form`` (a TOML-side dataclass with ``build``/``unbuild``), ``default_doc`` (the
    default in words when it is not a plain value).
    """
    meta = {"doc": doc, "src": src, "unit": unit, **rules}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _ours(reason: str) -> str:
    return f"ours: {reason}"


@dataclass(frozen=True)
class RegionConfig:
    """A rectangular region with its own grid (thesis 3.1, 5.2). The first region is the
    standard one: random targets start in it."""

    name: str = _f("main", doc="name the agents' `region` refers to", src=_ours("a label"))
    center_m: tuple[float, float] = _f((0.0, 1000.0), unit="m", doc="centre (x, y)",
                                       src="thesis A.1, main.m: RegionCenter = x*[0;100], x = 10")
    size_m: tuple[float, float] = _f((2400.0, 1500.0), unit="m", gt=0.0, doc="extent (x, y)",
                                     src="thesis A.1, main.m: RegionSize = x*150*[1.6;1], x = 10")
    grid: tuple[int, int] = _f((160, 100), unit="cells", ge=2, doc="cells (nx, ny)",
                               src="thesis 3.1: 160x100 'a good balance' (main.m's 20 m GridStep "
                                   "would give 120x75)")

    def to_grid(self) -> Grid:
        return Grid.from_region(self.center_m, self.size_m, self.grid)


@dataclass(frozen=True)
class NoFlyZone:
    """A polygon the agents must not enter (a file's rectangles are stored as 4 vertices);
    targets are not bound by zones."""

    name: str
    vertices_m: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class NoFlyZoneInput:
    """A no-fly zone as a file writes it: `kind = "rect"` with `center_m` and `size_m`, or
    `kind = "polygon"` with `vertices_m` (3 or more distinct corners, not all on one line;
    the inside is decided by the even-odd rule). Agents never plan a waypoint
    into one and the safety layer keeps setpoints out (thesis 4.2 names no-fly zones in the
    base map; it builds none)."""

    kind: str = _f("rect", choices=("rect", "polygon"), doc="shape of the zone",
                   src=_ours("the common case"))
    name: str | None = _f(None, default_doc='"nfz_<i>"', doc="label in logs and plots",
                          src=_ours("its index in the file"))
    center_m: tuple[float, float] = _f((0.0, 0.0), unit="m", doc="rect only: centre (x, y)",
                                       src=_ours("no zone in the thesis"))
    size_m: tuple[float, float] = _f((1.0, 1.0), unit="m", gt=0.0, doc="rect only: extent (x, y)",
                                     src=_ours("no zone in the thesis"))
    vertices_m: tuple[tuple[float, float], ...] = _f(
        (), unit="m", doc="polygon only: corners [[x, y], ...] in order",
        src=_ours("no zone in the thesis"))

    def build(self, index: int, raw: dict, fail: Callable[..., ScenarioError]) -> NoFlyZone:
        """The zone as vertices; ``raw`` the table as the file states it, ``fail(key, problem, value)``."""
        wrong = sorted(set(raw) & ({"vertices_m"} if self.kind == "rect" else {"center_m", "size_m"}))
        if wrong:
            raise fail(wrong[0], f"is not a field of a kind = {self.kind!r} zone", raw[wrong[0]])
        name = self.name if self.name is not None else f"nfz_{index}"
        if self.kind == "polygon":
            shown = raw.get("vertices_m", [])
            if len(set(self.vertices_m)) < 3:
                raise fail("vertices_m", "needs at least 3 distinct points", shown)
            corners = np.asarray(self.vertices_m, dtype=float)
            # zero area <=> every corner on one line <=> the centred corners have rank < 2
            sv = np.linalg.svd(corners - corners.mean(axis=0), compute_uv=False)
            if sv[1] <= 1e-9 * sv[0]:
                raise fail("vertices_m", "has zero area (its points lie on one line)", shown)
            return NoFlyZone(name=name, vertices_m=self.vertices_m)
        (cx, cy), (sx, sy) = self.center_m, self.size_m
        return NoFlyZone(name=name, vertices_m=((cx - sx / 2, cy - sy / 2), (cx + sx / 2, cy - sy / 2),
                                                (cx + sx / 2, cy + sy / 2), (cx - sx / 2, cy + sy / 2)))

    @staticmethod
    def unbuild(zone: NoFlyZone) -> dict:
        """The TOML table of a zone (as a polygon) that :meth:`build` reads back equal."""
        return {"kind": "polygon", "name": zone.name, "vertices_m": [list(p) for p in zone.vertices_m]}


@dataclass(frozen=True)
class CameraConfig:
    """Downward camera of every agent (thesis 3.6): a rectangular field of view around the
    vehicle and the noise of eq. 3.12, `Var = sigma_disc^2 + sigma_lens^2 |r - r_center|^2`.
    The Sensor class is not in the thesis's appendix: none of these values is the thesis's."""

    half_width_m: tuple[float, float] = _f(
        (100.0, 75.0), unit="m", gt=0.0, doc="half widths (x, y) of the field of view",
        src=_ours("Sensor.m is not in the thesis (Environment.m scales its FieldOfView by x = 10)"))
    sigma_disc_m: float = _f(2.0, unit="m", gt=0.0, doc="discretisation noise sigma_disc (eq. 3.12)",
                             src=_ours("not in the thesis (Environment.m scales DiscretizationError by x)"))
    sigma_lens: float = _f(0.02, unit="m/m", ge=0.0,
                           doc="lens noise sigma_lens: std per metre from the optical centre (eq. 3.12)",
                           src=_ours("not in the thesis"))
    identities: bool = _f(True, doc="detections carry the true target id (false: -1, the agents associate "
                                    "them; false alarms never carry one)",
                          src="thesis 3.6: image processing is perfect and gives the identity")
    detection_probability: float = _f(
        1.0, gt=0.0, le=1.0, doc="probability of detecting a target in view, at the footprint's centre",
        src="thesis 3.6: every target in view is detected")
    detection_probability_edge: float | None = _f(
        None, ge=0.0, le=1.0, default_doc="the centre's value",
        doc="probability at the footprint's edge, linear in the normalised distance "
            "max(abs(dx) / hx, abs(dy) / hy) from the centre's value",
        src=_ours("no fall-off unless asked for"))
    false_alarms_per_footprint: float = _f(
        0.0, ge=0.0, le=50.0, doc="Poisson mean of false alarms per footprint and step, placed uniformly in it "
                                  "(variance eq. 3.12 at their position, target id -1; needs identities = false)",
        src="thesis 3.6: no false alarms (at most 50 keeps a Sense and a Share within their size caps)")

    def detection_probability_at(self, normalised_distance: np.ndarray | float) -> np.ndarray | float:
        """P_D at a normalised distance ``max(|dx|/hx, |dy|/hy)`` in [0, 1] from the centre."""
        edge = self.detection_probability if self.detection_probability_edge is None \
            else self.detection_probability_edge
        # P_D(s) = P_D,centre + (P_D,edge - P_D,centre) s
        return self.detection_probability + (edge - self.detection_probability) * normalised_distance


@dataclass(frozen=True)
class ProximityConfig:
    """An independent proximity sense, as real vehicles carry (ADS-B In, FLARM, Remote ID
    receivers, a short-range radar): every `update_every_steps` steps each agent's `Sense`
    reports every other vehicle within `range_m` (true distance), its position and velocity
    with Gaussian noise, each report lost with `drop_probability`. The safety layer takes a
    reported position within `bound_sigmas * position_sigma_m` of the truth (the stated
    noise bound) and uses a report where a peer's share is stale or missing (docs/safety.md).
    Reports are used with `safety.lost_link = "hold"` only."""

    enabled: bool = _f(False, doc="the world sends proximity reports in each Sense",
                       src=_ours("off: the thesis's agents know each other only from their shares"))
    range_m: float = _f(1000.0, unit="m", gt=0.0, doc="vehicles within this true distance are reported",
                        src=_ours("a FLARM-class receiver at low altitude; ADS-B In reaches further"))
    update_every_steps: int = _f(1, ge=1, unit="steps", doc="reports at the steps that are a multiple of this",
                                 src=_ours("ADS-B and FLARM send about once a second"))
    position_sigma_m: float = _f(3.0, unit="m", ge=0.0, doc="std of each reported position coordinate",
                                 src=_ours("GNSS-based position reports (ADS-B NACp 9 is 30 m at 95 %)"))
    velocity_sigma_mps: float = _f(0.5, unit="m/s", ge=0.0, doc="std of each reported velocity coordinate",
                                   src=_ours("GNSS velocity (ADS-B NACv 2 is 3 m/s at 95 %)"))
    drop_probability: float = _f(0.0, ge=0.0, le=1.0, doc="probability that one report is lost, on its own",
                                 src=_ours("none unless asked for"))
    bound_sigmas: float = _f(4.0, gt=0.0, le=10.0,
                             doc="the agents take a report's position within bound_sigmas * position_sigma_m "
                                 "of the truth and its velocity within bound_sigmas * velocity_sigma_mps "
                                 "(4: exceeded by one report in 3000)",
                             src=_ours("P(|error| > k sigma) = exp(-k^2 / 2) for a 2-d Gaussian"))

    @property
    def position_bound_m(self) -> float:
        """The stated noise bound of a reported position, ``bound_sigmas * position_sigma_m``."""
        return self.bound_sigmas * self.position_sigma_m

    @property
    def velocity_bound_mps(self) -> float:
        """The stated noise bound of a reported velocity, ``bound_sigmas * velocity_sigma_mps``."""
        return self.bound_sigmas * self.velocity_sigma_mps


@dataclass(frozen=True)
class AgentsConfig:
    """The team: `count` agents with ids `uav_0`, `uav_1`, ... They start at rest, at random
    (at least `safety.separation_m` from every no-fly zone and from each other) or, with
    `start = "list"`, at `start_positions_m`, one [x, y] per agent, inside the agents' region
    and outside every no-fly zone unless `allow_start_in_zone = true`. Random starts need
    room: a square lattice of spacing `safety.separation_m` over the region must hold
    `count` points that far from every zone (the world falls back to such points when
    random draws do not find room), else the scenario is refused before anything starts."""

    count: int = _f(4, ge=1, doc="team size", src=_ours("main.m asks for it at run time"))
    max_speed_mps: tuple[float, ...] = _f(
        (30.0, 40.0, 50.0), unit="m/s", gt=0.0, doc="speed bound (norm), cycled over the agents",
        src="thesis A.1, main.m: agent i gets (i+2)*x m/s, x = 10; cycled (ours; main.m's 4th "
            "agent would get 60)")
    max_accel_mps2: float = _f(5.0, unit="m/s^2", gt=0.0, doc="input bound (norm, thesis 3.3.4)",
                               src="thesis A.2, Environment.m addAgent: InputBounds = x*0.5")
    walls: str = _f("stop", choices=WALLS, doc="at the region border (thesis 3.3.4)",
                    src="thesis A.2, Environment.m addAgent: BounceOffWalls = false, StopAtWalls")
    start: str = _f("random", choices=("random", "list"), doc="where the agents start",
                    src="thesis A.3, MovingObject.m randomState (uniform); at rest and apart: ours")
    start_positions_m: tuple[tuple[float, float], ...] = _f(
        (), unit="m", doc='start = "list": one [x, y] per agent, in id order',
        src=_ours("only used with start = \"list\""))
    allow_start_in_zone: bool = _f(False, doc='start = "list": a start inside a no-fly zone is '
                                              'meant (an error otherwise)',
                                   src=_ours("a start inside a zone is almost always a mistake"))
    region: str = _f("main", default_doc="the first region's name",
                     doc="name of the region the agents search",
                     src="thesis A.2, Environment.m: agents use Environment.Region, the first")
    camera: CameraConfig = _f(factory=CameraConfig, doc="the agents' camera", src="see [agents.camera]")
    proximity: ProximityConfig = _f(factory=ProximityConfig, doc="the agents' proximity sense",
                                    src="see [agents.proximity]")

    def speed_of(self, index: int) -> float:
        return self.max_speed_mps[index % len(self.max_speed_mps)]


@dataclass(frozen=True)
class RouteConfig:
    """A scripted target route: the target starts on the first waypoint and visits them in
    order at `speed_mps`, back to the first when `loop`, otherwise it stops on the last.
    Waypoints may lie inside no-fly zones (the zones bind the agents, not the targets). The
    thesis (3.4) mentions programmed routes without a format."""

    waypoints_m: tuple[tuple[float, float], ...] = _f(unit="m", min_len=1, doc="[[x, y], ...]",
                                                      src="required")
    speed_mps: float = _f(8.0, unit="m/s", ge=0.0, doc="speed along the route (0: the target stays on the "
                                                         "first waypoint)",
                          src=_ours("within the random targets' 5-15 m/s"))
    loop: bool = _f(True, doc="return to the first waypoint after the last", src=_ours("patrols"))


@dataclass(frozen=True)
class TargetSchedule:
    """When one target exists (the thesis's framework adds and deletes objects while it
    runs): from `appear_step` until before `leave_step`. A target that is not present is in
    no Truth and never detected; it moves all the same (its path does not depend on the
    schedule). A target without an entry is present for the whole run."""

    target: int = _f(ge=0, doc="target id (0 .. targets.count - 1), at most one entry each", src="required")
    appear_step: int = _f(0, unit="step", ge=0, doc="first step at which the target is present",
                          src=_ours("present from the start"))
    leave_step: int | None = _f(None, unit="step", ge=1, default_doc="never leaves",
                                doc="first step at which it is gone (after appear_step)",
                                src=_ours("present to the end"))


@dataclass(frozen=True)
class TargetsConfig:
    """Targets (thesis 3.4), ids 0, 1, ... `mode = "random"`: a velocity random walk that
    bounces off the walls. `mode = "scripted"`: target i follows the i-th `[[targets.routes]]`.
    A speed bound of 0 (random) or a route speed of 0 (scripted) makes a static target."""

    count: int = _f(3, ge=0, doc="number of targets", src=_ours("main.m asks for it at run time"))
    mode: str = _f("random", choices=("random", "scripted"), doc="how the targets move",
                   src="thesis 3.4, MovingObject.m randomState")
    max_speed_mps: tuple[float, ...] = _f(
        (5.0, 10.0, 15.0), unit="m/s", ge=0.0, doc="speed bound (norm), cycled over the targets (0: static)",
        src="thesis A.1, main.m: target i gets i/2*x m/s, x = 10; cycled (ours)")
    accel_sigma_mps2: float = _f(
        0.1, unit="m/s^2", ge=0.0, doc="white acceleration noise of the truth, applied as B a",
        src="thesis A.2, Environment.m addTarget: Noise = x*0.01*dt on the velocity")
    walls: str = _f("bounce", choices=WALLS, doc="at the region border (thesis 3.3.4)",
                    src="thesis 3.4, MovingObject.m: BounceOffWalls = true")
    routes: tuple[RouteConfig, ...] = _f((), doc='mode = "scripted": one route per target',
                                         src=_ours("only used in scripted mode"))
    schedule: tuple[TargetSchedule, ...] = _f((), doc="when targets appear and leave ([[targets.schedule]])",
                                              src=_ours("every target present for the whole run"))

    def speed_of(self, index: int) -> float:
        return self.max_speed_mps[index % len(self.max_speed_mps)]


@dataclass(frozen=True)
class KnowledgeConfig:
    """Knowledge map dynamics, `K_k = alpha_fading * blur(K_{k-1}) + sum of 1/Var` (thesis 3.7,
    eq. 3.14/3.15). The thesis names both parameters but its RegionEstimator is not in the
    appendix: their values are ours."""

    alpha_fading: float = _f(0.99, ge=0.0, le=1.0, doc="fading factor per step (eq. 3.15)",
                             src=_ours("not in the thesis; knowledge halves in about 70 steps"))
    blur_sigma_m: float = _f(5.0, unit="m", ge=0.0, doc="std of the Gaussian blur kernel per step "
                                                        "(eq. 3.14); 0 = no blur",
                             src=_ours("not in the thesis; a third of a 15 m cell"))


@dataclass(frozen=True)
class TrackingConfig:
    """Kalman filter per target (thesis 3.8) and when a track counts as lost."""

    accel_sigma_mps2: float = _f(
        0.1, unit="m/s^2", gt=0.0, doc="the filter's white acceleration noise (Q of eq. 3.17)",
        src="thesis 6.2 (perfect modelling: the estimated target's model is the true target's) and 3.8.1: "
            "the truth's 0.1 (`targets.accel_sigma_mps2`); a mismatched filter is a scenario choice")
    init_velocity_sigma_mps: float = _f(10.0, unit="m/s", gt=0.0,
                                        doc="prior velocity std of a new track",
                                        src=_ours("thesis silent; the targets' speeds are 5-15 m/s"))
    drop_position_sigma_m: float = _f(150.0, unit="m", gt=0.0,
                                      doc="a track whose position std grows past this is deleted",
                                      src=_ours("thesis silent; ten grid cells"))
    associator: str = _f("gnn", choices=("gnn", "jpda"),
                         doc="without camera identities: global nearest neighbour or joint probabilistic "
                             "data association",
                         src=_ours("GNN, the simpler (thesis 6.4 leaves data association open)"))
    gate_probability: float = _f(0.99, gt=0.0, lt=1.0,
                                 doc="chi-square gate on the innovation: probability a true detection passes",
                                 src=_ours("the usual 99 % gate (Stone Soup, Bar-Shalom)"))
    track_management: str = _f(
        "existence", choices=("existence", "m_of_n"),
        doc="without camera identities: confirm and delete tracks on an existence probability updated at each "
            "look that covered the track (IPDA-like, Pd-weighted), or M-of-N over looks (confirm_m, confirm_n, "
            "delete_misses)",
        src=_ours("measured (docs/tracking.md): M-of-N deleted targets seen on 1-3 looks of a passing camera "
                  "before a second pass; the team confirmed none on the schema defaults"))
    confirm_existence: float = _f(0.98, gt=0.0, lt=1.0,
                                  doc="track_management = \"existence\": a track is confirmed once its existence "
                                      "probability reaches this",
                                  src=_ours("measured on `clutter`, seeds 1-3: 0.95 let three false alarms in a row confirm a "
                                            "track (0.15 false tracks per step on seed 1), 0.98 keeps 0.03, 0.99 "
                                            "confirmed no target on seed 1 (docs/tracking.md)"))
    delete_existence: float = _f(0.01, gt=0.0, lt=1.0,
                                 doc="track_management = \"existence\": a track is deleted once its existence "
                                     "probability falls below this",
                                 src=_ours("a false alarm's track dies at its first miss in `clutter`"))
    max_existence: float = _f(0.999, gt=0.0, lt=1.0,
                              doc="track_management = \"existence\": cap of the existence probability, so that "
                                  "a target gone is deleted after a few looks",
                              src=_ours("3 misses with P_D 1, about 6 with P_D 0.9"))
    birth_density_per_m2: float = _f(1e-6, unit="1/m^2", gt=0.0,
                                     doc="track_management = \"existence\": density of targets not yet tracked; a "
                                         "new track's existence is its share against the clutter density",
                                     src=_ours("about 3.6 targets over the default 2400 x 1500 m region"))
    confirm_m: int = _f(4, ge=1, doc="track_management = \"m_of_n\": a tentative track is confirmed after confirm_m "
                                     "hits in its last confirm_n looks (steps at which a footprint covered it)",
                        src=_ours("measured on `clutter` (1 false alarm per footprint), 3 seeds: 4 of 6 keeps "
                                  "0.4-1.2 false tracks in the team, 3 of 5 keeps 6-7"))
    confirm_n: int = _f(6, ge=1, doc="window of the M-of-N confirmation (>= confirm_m)", src=_ours("4 of 6"))
    delete_misses: int = _f(4, unit="steps", ge=1,
                            doc="track_management = \"m_of_n\": a track is deleted after this many consecutive "
                                "steps predicted inside a footprint without an associated detection; both: a peer's "
                                "track is adopted only if detected within this many steps",
                            src=_ours("a few frames: with P_D 0.9, 4 misses in a row have P 1e-4"))
    nis_window: int = _f(10, unit="steps", ge=1, doc="steps of the moving NIS average per track",
                         src=_ours("Bar-Shalom's sliding-window test"))
    nis_band_probability: float = _f(0.99, gt=0.0, lt=1.0,
                                     doc="two-sided chi-square band of the NIS average; outside it the track "
                                         "gets nis_action",
                                     src=_ours("a 99 % band: few false alarms of the monitor"))
    nis_action: str = _f("reinit", choices=("reinit", "delete", "none"),
                         doc="what happens to a track whose NIS average leaves its band (with and without "
                             "identities); \"none\": no monitor",
                         src=_ours("re-initialise: keep the target, drop the wrong covariance; with identities "
                                   "it never fires on `default` (bit for bit), GOSPA -3..6 % with 60 m/s targets"))
    filter: str = _f("kf", choices=("kf", "imm"),
                     doc="Kalman filter (thesis 3.8), or an IMM of two constant-velocity models",
                     src="thesis 3.8: one Kalman filter per target")
    imm_accel_sigma_mps2: tuple[float, float] = _f(
        (0.1, 3.0), unit="m/s^2", gt=0.0, doc="IMM: process noise of the low and the high model [low, high]",
        src=_ours("low: the truth's 0.1; high: manoeuvres of a few m/s^2"))
    imm_switch_probability: float = _f(0.05, ge=0.0, le=1.0, doc="IMM: probability per step of switching model",
                                       src=_ours("a manoeuvre every ~20 steps"))
    clutter_density_per_m2: float | None = _f(
        None, unit="1/m^2", ge=0.0, default_doc="camera false alarms / footprint area",
        doc="JPDA: false-alarm density", src=_ours("the camera's own clutter model"))


@dataclass(frozen=True)
class ControllerGains:
    """Waypoint follower `u = K (r_wp - r - K_vel v) - K_grad grad J` (thesis 4.1, eq.
    4.1-4.7) and the prediction horizon (4.3)."""

    feedback_gain: float = _f(0.4, unit="1/s^2", ge=0.0, doc="K (eq. 4.1)",
                              src="thesis 4.1 eq. 4.5, AgentController.m FeedbackGain")
    velocity_gain: float = _f(2.0, unit="s", ge=0.0, doc="K_vel (eq. 4.1)",
                              src="thesis 4.1 eq. 4.6, AgentController.m VelocityGain")
    gradient_gain: float = _f(2000.0, ge=0.0, doc="K_grad on the local cost gradient (eq. 4.3)",
                              src="thesis 4.1 eq. 4.7, AgentController.m CostGradientGain")
    horizon_s: float = _f(5.0, unit="s", ge=0.0, doc="how far ahead moving objects are predicted",
                          src="thesis 4.3 and 6.4, AgentController.m PredictTime")
    velocity_feedforward: bool = _f(False, doc="follow the waypoint's velocity (eq. 4.2 instead of 4.1)",
                                    src="thesis 4.1 eq. 4.1, AgentController.m defineAgentInput")
    target_amplitude: str = _f("mean", choices=("norm", "mean"),
                               doc="amplitude of eq. 4.9: \"norm\" = sqrt(|sigma_state|) as printed, "
                                   "\"mean\" = sqrt(mean sigma_state) as the text says",
                               src="thesis 4.2 eq. 4.9 and the text above it")
    tracked_sigma_fraction: float = _f(1.0 / 3.0, ge=0.0,
                                       doc="a target whose predicted position sigmas are at most this fraction of "
                                           "the own camera's half widths is tracked well enough and does not "
                                           "attract (0: no gate; 1/3: 3 sigma inside the footprint)",
                                       src=_ours("the team otherwise circles the targets it knows: four static "
                                                 "targets in 1200 x 800 m, 3 agents, 200 steps, seeds 1-4: all four "
                                                 "found on 4 of 4 seeds with 1/3, on 1 of 4 with 0"))


@dataclass(frozen=True)
class CostWeights:
    """Cost-map weights alpha_i of eq. 4.14 (thesis 4.2); an operator can change them during
    a run (4.4, `swarmtrack inject --weight`)."""

    target_attraction: float = _f(4.0, ge=0.0, doc="pull of the predicted targets (eq. 4.9)",
                                  src="thesis A.4, AgentController.m TargetAttraction")
    region_exploration: float = _f(1.0, ge=0.0, doc="cost of explored cells, K (eq. 4.8)",
                                   src="thesis A.4, AgentController.m RegionExploration")
    agent_repulsion: float = _f(1.0, ge=0.0, doc="push from the other agents (eq. 4.11)",
                                src="thesis A.4, AgentController.m AgentRepulsion")
    waypoint_repulsion: float = _f(3.0, ge=0.0, doc="push from the other agents' waypoints (eq. 4.12)",
                                   src="thesis A.4, AgentController.m WaypointRepulsion")
    state_deviation: float = _f(3.0, ge=0.0, doc="travel-time cost (eq. 4.13)",
                                src="thesis A.4, AgentController.m StateDeviation")
    base_multiplier: float = _f(3.0, ge=0.0, doc="base map: distance from the centre, no-fly zones",
                                src="thesis A.4, AgentController.m BaseMultiplier")


@dataclass(frozen=True)
class SafetyConfig:
    """How close the agents may come to each other. `separation_m` is the one near-miss
    distance: the agents' safety layer (`agent/control/safety.py`) keeps every pair at least this far
    apart, two agents closer than it are a near miss (summary `near_misses`), random starts
    keep it from each other and from the no-fly zones, and listed starts must keep it from
    each other. `run.near_miss_m`, its old name, is still read (give one of the two).
    `lost_link` says what keeps it when shares are lost (docs/safety.md)."""

    separation_m: float = _f(30.0, unit="m", ge=0.0,
                             doc="the near-miss distance between agents: the safety layer keeps agents this "
                                 "far apart and starts keep it",
                             src=_ours("DESIGN's near-miss distance (thesis silent; two grid cells)"))
    lost_link: str = _f("hold", choices=LOST_LINK_MODES,
                        doc="what an agent does about a peer silent for lost_link_after_steps steps or more: "
                            "`hold` keeps clear of every place the peer can be since it was last heard and "
                            "brakes when that reach meets it (docs/safety.md), `none` bisects against the "
                            "grown set and forgets the peer after 10 silent steps (no guarantee)",
                        src=_ours("the only choice that keeps separation_m whatever the links do"))
    lost_link_after_steps: int = _f(1, ge=1, unit="steps",
                                    doc="steps without a peer's share after which lost_link applies (1: from "
                                        "the first lost share, the guarantee; more tolerates short losses "
                                        "with the grown bisector, unproved)",
                                    src=_ours("1: separation_m holds for every link schedule"))


@dataclass(frozen=True)
class BurstConfig:
    """Gilbert-Elliott dropout (two-state Markov, Zhou et al., J. Commun. 7(6), 2012), per
    directed link, on top of `loss`: give `mean_loss` with `burst_steps` (a Gilbert chain
    that loses every share in the bad state; `burst_steps = 1 / (1 - mean_loss)` is
    independent loss, and `mean_loss` can be at most `burst_steps / (1 + burst_steps)`), or
    any of the four probabilities. Off by default. `common/faults.py` states the draws."""

    mean_loss: float | None = _f(None, ge=0.0, le=1.0, default_doc="none (the probabilities)",
                                 doc="stationary share of lost shares, with burst_steps",
                                 src=_ours("bursty loss is off unless asked for"))
    burst_steps: float | None = _f(None, unit="steps", ge=1.0, default_doc="none (the probabilities)",
                                   doc="mean length of a run of lost shares, with mean_loss",
                                   src=_ours("bursty loss is off unless asked for"))
    p_gb: float | None = _f(None, ge=0.0, le=1.0, default_doc="`0.0`", doc="P(good -> bad) per step",
                            src=_ours("0: never bad, the model is off"))
    p_bg: float | None = _f(None, ge=0.0, le=1.0, default_doc="`1.0`", doc="P(bad -> good) per step",
                            src=_ours("the Gilbert model"))
    loss_good: float | None = _f(None, ge=0.0, le=1.0, default_doc="`0.0`",
                                 doc="loss probability in the good state", src=_ours("the Gilbert model"))
    loss_bad: float | None = _f(None, ge=0.0, le=1.0, default_doc="`1.0`",
                                doc="loss probability in the bad state", src=_ours("the Gilbert model"))

    def params(self) -> dict:
        """The ``common.faults.LinkParams`` fields of this model (ModelError when inconsistent)."""
        return model_params("burst", {k: v for k, v in dataclasses.asdict(self).items() if v is not None})


@dataclass(frozen=True)
class DelayConfig:
    """Delay of a delivered share. Lockstep: a share of step k, normally used at step k + 1,
    is used at step k + 1 + d with d = `steps` plus a uniform integer in [0, `jitter_steps`]
    drawn per share (the agents' late-share path; counted per agent as delayed).
    Realtime: held `steps` of the receiver's steps and at least `wall_s` seconds after it
    arrived (lockstep ignores `wall_s`: its time is the step)."""

    steps: int = _f(0, unit="steps", ge=0, doc="fixed delay", src=_ours("no delay unless asked for"))
    jitter_steps: int = _f(0, unit="steps", ge=0, doc="plus a uniform random integer in [0, jitter_steps]",
                           src=_ours("no delay unless asked for"))
    wall_s: float = _f(0.0, unit="s", ge=0.0, doc="realtime only: hold a share this long after it arrived",
                       src=_ours("no delay unless asked for"))

    def params(self) -> dict:
        return model_params("delay", dataclasses.asdict(self))


@dataclass(frozen=True)
class RangeConfig:
    """Range-dependent reception `P = 1 / (1 + exp((d - d50_m) / width_m))`, nothing beyond
    `cutoff_m`; `d` is the distance between the receiver's own position at the share's step
    and the position the sender shared. Off while `d50_m = 0`."""

    d50_m: float = _f(0.0, unit="m", ge=0.0, doc="distance of 50 % reception (0: off)",
                      src=_ours("the thesis's radio reaches everywhere"))
    width_m: float = _f(0.0, unit="m", ge=0.0, doc="width w of the fall-off (0: a step at d50_m)",
                        src=_ours("off with d50_m"))
    cutoff_m: float = _f(0.0, unit="m", ge=0.0, doc="no reception beyond this distance (0: none)",
                         src=_ours("off with d50_m"))

    def params(self) -> dict:
        return model_params("range", dataclasses.asdict(self))


@dataclass(frozen=True)
class BandwidthConfig:
    """A byte budget per directed link and step: a share whose encoded payload is larger is
    dropped whole (an agent sends one share per step; nothing is cut from it)."""

    bytes_per_step: int = _f(0, unit="bytes", ge=0, doc="budget per link and step (0: none)",
                             src=_ours("the thesis's links have no limit"))

    def params(self) -> dict:
        return model_params("bandwidth", dataclasses.asdict(self))


_MODEL_TABLES = ("burst", "delay", "range", "bandwidth")


def _models_given(obj: Any) -> dict:
    """The LinkParams fields of the model tables ``obj`` states (its non-None ones)."""
    out: dict = {}
    for name in _MODEL_TABLES:
        table = getattr(obj, name)
        if table is not None:
            out.update(table.params())
    return out


@dataclass(frozen=True)
class CommOverride:
    """Link models of the links matching `link` (an id or `*` on either side; the most
    specific pattern wins, model by model): each table stated replaces that model on
    those links (its unstated fields at their defaults)."""

    link: str = _f(doc='"sender>receiver"', src="required")
    burst: BurstConfig | None = _f(None, default_doc="the links' default", doc="Gilbert-Elliott, as [comm.burst]",
                                   src=_ours("none"))
    delay: DelayConfig | None = _f(None, default_doc="the links' default", doc="delay, as [comm.delay]",
                                   src=_ours("none"))
    range: RangeConfig | None = _f(None, default_doc="the links' default", doc="range, as [comm.range]",
                                   src=_ours("none"))
    bandwidth: BandwidthConfig | None = _f(None, default_doc="the links' default",
                                           doc="bandwidth, as [comm.bandwidth]", src=_ours("none"))

    def params(self) -> dict:
        return _models_given(self)


def _link_params(overrides: tuple[CommOverride, ...]) -> dict:
    """``pattern -> LinkParams fields`` of overrides (a later entry of one pattern wins)."""
    out: dict = {}
    for o in overrides:
        out[o.link] = {**out.get(o.link, {}), **o.params()}
    return out


@dataclass(frozen=True)
class PartitionConfig:
    """Groups of agents that cannot hear each other (agents in no group form one more
    group), from `from_step` until it heals at `to_step`: the shares of steps
    `from_step <= step < to_step` between two groups are lost."""

    groups: tuple[tuple[str, ...], ...] = _f(doc="[[agent ids], ...]", src="required")
    from_step: int = _f(0, unit="step", ge=0, doc="first step whose shares are cut", src=_ours("from the start"))
    to_step: int | None = _f(None, unit="step", ge=0, default_doc="never heals",
                             doc="first step whose shares pass again", src=_ours("a partition holds unless healed"))


@dataclass(frozen=True)
class CommChange:
    """A scheduled change of the link faults from `step` on (as `swarmtrack inject` during a
    run, but in the file, so that sweeps repeat it); changes are applied in step order and
    need a `loss`, `links`, a model table or `overrides`. A model table replaces that model
    on every link that has no per-link override of it."""

    step: int = _f(ge=0, doc="first step at which the change holds (shares of step - 1 on)",
                   src="required")
    loss: float | None = _f(None, ge=0.0, le=1.0, default_doc="keep the current one",
                            doc="new loss probability of every link", src=_ours("a change may touch links only"))
    links: tuple[tuple[str, float], ...] = _f((), doc="per-link losses merged over the current ones",
                                              src=_ours("none"))
    burst: BurstConfig | None = _f(None, default_doc="keep the current one", doc="Gilbert-Elliott of every link",
                                   src=_ours("none"))
    delay: DelayConfig | None = _f(None, default_doc="keep the current one", doc="delay of every link",
                                   src=_ours("none"))
    range: RangeConfig | None = _f(None, default_doc="keep the current one", doc="range model of every link",
                                   src=_ours("none"))
    bandwidth: BandwidthConfig | None = _f(None, default_doc="keep the current one",
                                           doc="bandwidth of every link", src=_ours("none"))
    overrides: tuple[CommOverride, ...] = _f((), doc="per-link models merged over the current ones "
                                                     "([[comm.changes.overrides]])", src=_ours("none"))

    def params(self) -> dict:
        return _models_given(self)

    def link_params(self) -> dict:
        return _link_params(self.overrides)


@dataclass(frozen=True)
class CommConfig:
    """Imperfect communication (the thesis's is perfect) and the lockstep waits. `links`
    maps `"sender>receiver"` patterns, an id or `*` on either side, to a loss probability:
    `links = { "uav_0>*" = 1.0 }` means nothing uav_0 sends arrives. Beyond that independent
    (Bernoulli) loss, the link models `[comm.burst]`, `[comm.delay]`, `[comm.range]` and
    `[comm.bandwidth]` hold for every link, `[[comm.overrides]]` per link, and
    `[[comm.partitions]]` split the team; all are decided in the receiver's path from the
    run's seed (`common/faults.py`), so lockstep runs stay reproducible."""

    loss: float = _f(0.0, ge=0.0, le=1.0, doc="loss probability of every link",
                     src=_ours("the thesis's communication is perfect"))
    share_wait_s: float = _f(
        30.0, unit="s", gt=0.0, doc="stall limit: the longest a lockstep step waits for a live "
                                    "peer's share (a peer whose process is gone is not waited for; "
                                    "a run that gives up is reported as not exact)",
        src=_ours("long enough for a loaded 2-core machine; it only bounds a stall"))
    cmd_wait_s: float = _f(
        30.0, unit="s", gt=0.0, doc="stall limit: the longest the world waits for a live agent's cmd "
                                    "(an agent whose process is gone is not waited for; a run that "
                                    "gives up is reported as not exact)",
        src=_ours("as share_wait_s"))
    links: tuple[tuple[str, float], ...] = _f((), doc='per-link losses: { "sender>receiver" = loss }',
                                              src=_ours("none"))
    changes: tuple[CommChange, ...] = _f((), doc="scheduled changes ([[comm.changes]])", src=_ours("none"))
    burst: BurstConfig = _f(factory=BurstConfig, doc="Gilbert-Elliott dropout of every link", src="see [comm.burst]")
    delay: DelayConfig = _f(factory=DelayConfig, doc="delay of every link", src="see [comm.delay]")
    range: RangeConfig = _f(factory=RangeConfig, doc="range model of every link", src="see [comm.range]")
    bandwidth: BandwidthConfig = _f(factory=BandwidthConfig, doc="byte budget of every link",
                                    src="see [comm.bandwidth]")
    overrides: tuple[CommOverride, ...] = _f((), doc="per-link models ([[comm.overrides]])", src=_ours("none"))
    partitions: tuple[PartitionConfig, ...] = _f((), doc="scheduled partitions ([[comm.partitions]])",
                                                 src=_ours("none"))
    retransmit_steps: int = _f(0, ge=0, le=HELD_WINDOW_STEPS - 1, unit="steps",
                               doc="each share carries its sender's own footprints of this many steps "
                                   "before it, so a loss burst shorter than that loses no footprint",
                               src=_ours("the thesis's links lose nothing; 0 keeps shares as small as before"))
    repair: bool = _f(False, doc="anti-entropy: shares say which footprints of the last 62 steps their sender's "
                                 "map holds and carry those a peer was seen to lack, so maps that missed "
                                 "footprints (a healed partition, a long burst) become equal again",
                      src=_ours("off, so studies of loss without repair stay as they were"))

    def params(self) -> dict:
        """The ``common.faults.LinkParams`` fields of every link."""
        return _models_given(self)

    def link_params(self) -> dict:
        return _link_params(self.overrides)


@dataclass(frozen=True)
class Crash:
    """A scheduled crash of one agent's process, carried out by the launcher: SIGKILL when the
    run reaches `step`, and with `restart_step` a new process for the agent then, which
    rejoins with a peer's knowledge map."""

    agent: str = _f(doc="agent id, one of the team", src="required")
    step: int = _f(ge=1, doc="step at which the process is killed, before the run's last",
                   src="required")
    restart_step: int | None = _f(None, default_doc="no restart",
                                  doc="step at which a new process starts, after step and before "
                                      "the run's last", src=_ours("a crash is for good unless stated"))


@dataclass(frozen=True)
class Scenario:
    """A whole run's configuration."""

    name: str = _f("default", table="run", doc="scenario name, the start of run folder names",
                   src=_ours("a label"))
    dt_s: float = _f(1.0, table="run", unit="s", gt=0.0, doc="time step",
                     src="thesis 3.2, main.m TimeStepDuration")
    steps: int = _f(200, table="run", ge=1, doc="number of steps of a run",
                    src=_ours("a short study run (main.m's EndTime is 20000 s)"))
    seed: int = _f(1, table="run", ge=0, doc="seed of every random stream of the run",
                   src=_ours("the thesis draws from MATLAB's global generator"))
    regions: tuple[RegionConfig, ...] = _f((RegionConfig(),), default_doc="one region, the [[regions]] defaults",
                                           doc="the regions ([[regions]])", src="thesis A.1, main.m")
    no_fly_zones: tuple[NoFlyZone, ...] = _f((), form=NoFlyZoneInput, doc="zones the agents keep out of",
                                             src=_ours("the thesis builds none"))
    agents: AgentsConfig = _f(factory=AgentsConfig, doc="the team", src="see [agents]")
    safety: SafetyConfig = _f(factory=SafetyConfig, doc="separation between agents", src="see [safety]")
    targets: TargetsConfig = _f(factory=TargetsConfig, doc="the targets", src="see [targets]")
    knowledge: KnowledgeConfig = _f(factory=KnowledgeConfig, doc="knowledge map", src="see [knowledge]")
    tracking: TrackingConfig = _f(factory=TrackingConfig, doc="target filters", src="see [tracking]")
    controller: ControllerGains = _f(factory=ControllerGains, doc="controller gains", src="see [controller]")
    weights: CostWeights = _f(factory=CostWeights, doc="cost-map weights", src="see [weights]")
    comm: CommConfig = _f(factory=CommConfig, doc="communication faults and waits", src="see [comm]")
    crashes: tuple[Crash, ...] = _f((), doc="scheduled process crashes ([[crashes]])", src=_ours("none"))

    def region(self, name: str | None = None) -> RegionConfig:
        """The region called ``name`` (default: the agents' region)."""
        wanted = self.agents.region if name is None else name
        for r in self.regions:
            if r.name == wanted:
                return r
        raise KeyError(wanted)

    def agent_ids(self) -> list[str]:
        return [agent_id(i) for i in range(self.agents.count)]

    def target_ids(self) -> list[int]:
        return list(range(self.targets.count))

    def with_overrides(self, source: str = "command line", **changes: Any) -> "Scenario":
        """Apply command-line overrides (``agents``, ``targets``, ``steps``, ``seed``, ``loss``),
        validating the result like a file; errors name ``source``."""
        s = self
        if changes.get("agents") is not None:
            s = dataclasses.replace(s, agents=dataclasses.replace(s.agents, count=changes["agents"]))
        if changes.get("targets") is not None:
            s = dataclasses.replace(s, targets=dataclasses.replace(s.targets, count=changes["targets"]))
        if changes.get("steps") is not None:
            s = dataclasses.replace(s, steps=changes["steps"])
        if changes.get("seed") is not None:
            s = dataclasses.replace(s, seed=changes["seed"])
        if changes.get("loss") is not None:
            s = dataclasses.replace(s, comm=dataclasses.replace(s.comm, loss=changes["loss"]))
        return parse_scenario(scenario_to_dict(s), source=source)


def agent_id(index: int) -> str:
    """Canonical agent id of the index-th agent: ``uav_<index>``."""
    return f"uav_{index}"


# --------------------------------------------------------------------------- the schema walk


@lru_cache(maxsize=None)
def schema_fields(cls: type) -> tuple[tuple[dataclasses.Field, Any], ...]:
    """``(field, resolved type)`` of a schema dataclass, in declaration order."""
    hints = typing.get_type_hints(cls)
    return tuple((f, hints[f.name]) for f in dataclasses.fields(cls))


def toml_shape(tp: Any) -> tuple[str, Any]:
    """What a type is in TOML: ``(kind, detail)``, kind one of ``optional``, ``table``, ``tables``
    (an array of tables), ``numbers``, ``points``, ``links``, ``groups``, ``vector``, ``scalar``."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return "optional", next(a for a in args if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return "table", tp
    if typing.get_origin(tp) is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            el = args[0]
            if dataclasses.is_dataclass(el):
                return "tables", el
            if el is float:
                return "numbers", float
            if typing.get_args(el) == (float, float):
                return "points", float
            if typing.get_args(el) == (str, float):
                return "links", float
            if typing.get_origin(el) is tuple and typing.get_args(el) == (str, Ellipsis):
                return "groups", str
        elif len(set(args)) == 1:
            return "vector", args
    if tp in (bool, int, float, str):
        return "scalar", tp
    raise TypeError(f"no TOML form for {tp!r}")


def join_path(path: str, key: str) -> str:
    """The dotted name of ``key`` in the table at ``path`` (``""``: the top)."""
    return f"{path}.{key}" if path else key


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _bound_problem(v: float, meta: dict, each: bool = False) -> str | None:
    """Which bound of ``meta`` ``v`` breaks, in words, or None."""
    for key, ok, op in (("gt", lambda b: v > b, ">"), ("ge", lambda b: v >= b, ">="),
                        ("lt", lambda b: v < b, "<"), ("le", lambda b: v <= b, "<=")):
        if key in meta and not ok(meta[key]):
            if each and key == "gt" and meta[key] == 0:
                return "must be positive"
            return f"{'every element ' if each else ''}must be {op} {meta[key]}"
    return None


class _Walk:
    """One reading of TOML data against the schema; every error names ``source``."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, problem: str, value: Any = None, hint: str | None = None) -> ScenarioError:
        return ScenarioError(self.source, path, problem, value, hint)

    def table(self, cls: type, data: Any, path: str) -> Any:
        """Read a TOML table into ``cls``: unknown keys first (a typo explains the rest)."""
        if not isinstance(data, dict):
            raise self.fail(path or "<top>", "must be a table", data)
        groups: dict[str | None, dict[str, tuple[dataclasses.Field, Any]]] = {}
        for f, tp in schema_fields(cls):
            groups.setdefault(f.metadata.get("table"), {})[f.name] = (f, tp)
        holders = {None: (data, path)}
        for t in groups:
            if t is not None:
                sub = data.get(t, {})
                if not isinstance(sub, dict):
                    raise self.fail(join_path(path, t), "must be a table", sub)
                holders[t] = (sub, join_path(path, t))
        top_known = set(groups.get(None, {})) | {t for t in groups if t is not None}
        for t, (holder, hpath) in holders.items():
            known = top_known if t is None else set(groups[t])
            hints = known | ({f"{g}.{k}" for g in groups if g is not None for k in groups[g]} if t is None else set())
            for key in holder:
                if key not in known:
                    raise self.fail(join_path(hpath, key), "unknown field", holder[key], did_you_mean(key, hints))
        values = {}
        for t, fields_of in groups.items():
            holder, hpath = holders[t]
            for name, (f, tp) in fields_of.items():
                if name in holder:
                    values[name] = self.value(tp, holder[name], join_path(hpath, name), f.metadata)
                elif f.default is MISSING and f.default_factory is MISSING:
                    raise self.fail(join_path(hpath, name), f"is required ({f.metadata['doc']})")
        return cls(**values)

    def value(self, tp: Any, v: Any, path: str, meta: dict) -> Any:
        kind, detail = toml_shape(tp)
        if kind == "optional":
            return self.value(detail, v, path, meta)
        if kind == "table":
            return self.table(detail, v, path)
        if kind == "tables":
            if not isinstance(v, list):
                raise self.fail(path, "must be an array of tables ([[...]])", v)
            form = meta.get("form")
            if form is None:
                return tuple(self.table(detail, e, f"{path}[{i}]") for i, e in enumerate(v))
            out = []
            for i, e in enumerate(v):
                where = f"{path}[{i}]"
                spec = self.table(form, e, where)
                out.append(spec.build(i, e, lambda key, problem, value=None, _w=where:
                                      self.fail(join_path(_w, key), problem, value)))
            return tuple(out)
        if kind == "links":
            return self.links(v, path)
        if kind == "groups":
            if not isinstance(v, list) or not v or not all(
                    isinstance(g, list) and g and all(isinstance(a, str) and a for a in g) for g in v):
                raise self.fail(path, "must be a non-empty list of non-empty lists of agent ids", v)
            return tuple(tuple(g) for g in v)
        if kind == "scalar":
            return self.scalar(detail, v, path, meta)
        if kind == "vector":
            n, el = len(detail), detail[0]
            ok = isinstance(v, list) and len(v) == n and all(
                (isinstance(e, int) and not isinstance(e, bool)) if el is int else _is_number(e) for e in v)
            if not ok:
                raise self.fail(path, f"must be a list of {n} {'integers' if el is int else 'finite numbers'}", v)
            out = tuple(el(e) for e in v)
        elif kind == "numbers":
            v = [v] if _is_number(v) else v
            if not isinstance(v, list) or not v or not all(_is_number(e) for e in v):
                raise self.fail(path, "must be a number or a non-empty list of numbers", v)
            out = tuple(float(e) for e in v)
        else:  # points
            if not isinstance(v, list) or not all(
                    isinstance(p, list) and len(p) == 2 and all(_is_number(e) for e in p) for p in v):
                raise self.fail(path, "must be a list of [x, y] pairs of finite numbers", v)
            if len(v) < meta.get("min_len", 0):
                raise self.fail(path, f"needs at least {meta['min_len']} points", v)
            return tuple((float(p[0]), float(p[1])) for p in v)
        problems = [p for p in (_bound_problem(e, meta, each=True) for e in out) if p]
        if problems:
            raise self.fail(path, problems[0], v)
        return out

    def scalar(self, tp: type, v: Any, path: str, meta: dict) -> Any:
        if tp is bool:
            if not isinstance(v, bool):
                raise self.fail(path, "must be true or false", v)
            return v
        if tp is str:
            if not isinstance(v, str) or not v:
                raise self.fail(path, "must be a non-empty string", v)
            choices = meta.get("choices")
            if choices is not None and v not in choices:
                raise self.fail(path, f"must be one of {', '.join(choices)}", v, did_you_mean(v, choices))
            return v
        if tp is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise self.fail(path, "must be an integer", v)
        if tp is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(path, "must be a number", v)
            if not math.isfinite(v):
                raise self.fail(path, "must be finite", v)
            v = float(v)
        problem = _bound_problem(v, meta)
        if problem:
            raise self.fail(path, problem, v)
        return v

    def links(self, v: Any, path: str) -> tuple[tuple[str, float], ...]:
        """``{ "sender>receiver" = loss, ... }`` as sorted pairs."""
        if not isinstance(v, dict):
            raise self.fail(path, 'must be a table of "sender>receiver" = loss (ids or * on either side)', v)
        out = []
        for pattern, loss in v.items():
            try:
                parse_link(pattern)
            except ValueError as exc:
                raise self.fail(path, str(exc), pattern) from None
            try:
                out.append((pattern, check_probability(loss, "a link's loss")))
            except ValueError as exc:
                raise self.fail(f"{path}.{pattern}", str(exc)) from None
        return tuple(sorted(out))


def _to_toml(obj: Any) -> dict:
    """The TOML table of a schema dataclass (the walk of :class:`_Walk` backwards)."""
    out: dict[str, Any] = {}
    for f, tp in schema_fields(type(obj)):
        v = getattr(obj, f.name)
        if v is None:
            continue  # TOML has no null: an absent optional field reads back as None
        kind, _ = toml_shape(tp)
        if kind == "optional":
            kind, _ = toml_shape(toml_shape(tp)[1])
        if kind == "table":
            v = _to_toml(v)
        elif kind == "tables":
            if not v:
                continue
            form = f.metadata.get("form")
            v = [form.unbuild(e) if form else _to_toml(e) for e in v]
        elif kind == "links":
            v = dict(v)
        elif isinstance(v, tuple):
            v = [list(e) if isinstance(e, tuple) else e for e in v]
        table = f.metadata.get("table")
        (out.setdefault(table, {}) if table else out)[f.name] = v
    return out


# --------------------------------------------------------------------------- space

# the start lattice has at most about this many points (a finer one only costs time)
_LATTICE_POINTS = 2 ** 16


def start_lattice_m(scenario: "Scenario") -> np.ndarray:
    """The points random starts fall back to, shape (N, 2).

    A square lattice centred on the agents' region, of spacing ``safety.separation_m``
    (coarser when that would give more than about 65 000 points), keeping the points at
    least ``separation_m`` from every no-fly zone: any of them are far enough apart, so
    the team fits when ``N >= agents.count``.
    """
    grid = scenario.region().to_grid()
    x0, x1, y0, y1 = grid.bounds_m
    width, height = x1 - x0, y1 - y0
    margin = scenario.safety.separation_m
    spacing = max(margin, math.sqrt(width * height / _LATTICE_POINTS))
    axes = []
    for lo, hi, extent in ((x0, x1, width), (y0, y1, height)):
        m = int(math.floor(extent / spacing + 1e-9)) + 1
        axes.append(np.clip((lo + hi) / 2 + (np.arange(m) - (m - 1) / 2) * spacing, lo, hi))
    xs, ys = (g.ravel() for g in np.meshgrid(*axes))
    keep = np.ones(xs.shape, dtype=bool)
    for zone in scenario.no_fly_zones:
        keep &= zone_clearance_m(xs, ys, zone.vertices_m) >= margin
    return np.column_stack([xs[keep], ys[keep]])


def start_room_problem(scenario: "Scenario") -> str | None:
    """Why the team cannot start at random (field ``agents.count``), or None when it can."""
    room = len(start_lattice_m(scenario))
    if room >= scenario.agents.count:
        return None
    return (f"{scenario.agents.count} agents do not fit at random starts in region {scenario.agents.region!r} "
            f"at least safety.separation_m = {scenario.safety.separation_m:g} m from each other and from the "
            f"no-fly zones (room for {room}); make the region larger, the team or the separation smaller, "
            'or give start = "list"')


# What one agent holds of its grid at the peak of a step, per cell: its knowledge map and the
# blur's buffers (float32), the base map and the cost map's float64 terms with their coordinate
# meshes and temporaries, and the launcher's copy of its final map (an upper bound: tracemalloc
# of a one-agent in-process run peaks at about 260 bytes per cell; tests/test_validation.py).
AGENT_BYTES_PER_CELL = 320


def memory_need_bytes(scenario: "Scenario", agents: int) -> int:
    """Estimated bytes the grid-sized arrays of ``agents`` agents (and the world and launcher
    around them) need at once on one machine: cells of the agents' region times
    :data:`AGENT_BYTES_PER_CELL` per agent."""
    nx, ny = scenario.region().grid
    return int(nx) * int(ny) * AGENT_BYTES_PER_CELL * max(int(agents), 1)


def available_memory_bytes() -> int | None:
    """This machine's available memory (``MemAvailable`` of /proc/meminfo), None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key == "MemAvailable":
                return int(rest.split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _bytes_text(n: float) -> str:
    return f"{n / 2 ** 30:.1f} GiB" if n >= 2 ** 30 else f"{n / 2 ** 20:.1f} MiB"


def memory_problem(scenario: "Scenario", agents: int, available_bytes: int | None) -> str | None:
    """Why the maps of ``agents`` agents do not fit in ``available_bytes`` (field: the agents'
    region's ``grid``), or None when they fit or the memory is unknown."""
    need = memory_need_bytes(scenario, agents)
    if available_bytes is None or need <= available_bytes:
        return None
    nx, ny = scenario.region().grid
    who = "one agent" if agents == 1 else f"{agents} agents on one machine"
    return (f"the maps of {who} on {nx} x {ny} cells need about {need} bytes ({_bytes_text(need)}; "
            f"{AGENT_BYTES_PER_CELL} bytes per cell and agent), more than the {available_bytes} bytes "
            f"({_bytes_text(available_bytes)}) this machine has available (MemAvailable)")


def _check_space(sc: "Scenario", walk: "_Walk") -> None:
    """The rules about space: zones outside the region or leaving the agents no cell, starts in
    zones, room."""
    a = sc.agents
    grid = sc.region(a.region).to_grid()
    for i, zone in enumerate(sc.no_fly_zones):
        if not polygon_overlaps_rect(zone.vertices_m, grid.bounds_m):
            x0, x1, y0, y1 = grid.bounds_m
            raise walk.fail(f"no_fly_zones[{i}]", f"lies entirely outside region {a.region!r} (x {x0:g}..{x1:g}, "
                                                  f"y {y0:g}..{y1:g}): it keeps the agents out of nothing",
                            zone.name, "move it into the region or remove it")
    xs, ys = grid.mesh()
    covered = np.zeros(grid.shape, dtype=bool)
    for zone in sc.no_fly_zones:
        covered |= points_in_polygon(xs, ys, np.asarray(zone.vertices_m, dtype=float))
    if covered.all():
        raise walk.fail("no_fly_zones", f"cover every cell of region {a.region!r} ({grid.nx}x{grid.ny} cells): "
                                        "the agents have nowhere to fly", [z.name for z in sc.no_fly_zones])
    if a.start == "list" and not a.allow_start_in_zone:
        for i, (x, y) in enumerate(a.start_positions_m[:a.count]):
            for zone in sc.no_fly_zones:
                if points_in_polygon(np.array([x]), np.array([y]), np.asarray(zone.vertices_m, dtype=float))[0]:
                    raise walk.fail(f"agents.start_positions_m[{i}]",
                                    f"is inside no-fly zone {zone.name!r}", [x, y],
                                    "set agents.allow_start_in_zone = true to start there on purpose")
    if a.start == "list":
        starts = np.asarray(a.start_positions_m[:a.count], dtype=float).reshape(-1, 2)
        for i in range(len(starts)):
            for j in range(i):
                gap = float(np.hypot(*(starts[i] - starts[j])))
                if gap < sc.safety.separation_m:
                    raise walk.fail(f"agents.start_positions_m[{i}]",
                                    f"is {gap:g} m from agents.start_positions_m[{j}], closer than "
                                    f"safety.separation_m = {sc.safety.separation_m:g} m (the safety layer "
                                    "keeps agents that far apart from the start on)", [float(c) for c in starts[i]],
                                    "move the starts apart or lower safety.separation_m")
    if a.start == "random":
        problem = start_room_problem(sc)
        if problem:
            raise walk.fail("agents.count", problem, a.count)


def _check_comm(c: CommConfig, team: list[str], walk: "_Walk") -> None:
    """The rules of ``[comm]`` across fields: consistent link models (``common.faults``),
    link patterns, changes that change something, partitions of team members."""
    def models(obj: Any, where: str, call: Callable[[], Any]) -> None:
        try:
            call()
        except ModelError as exc:
            table, _, key = exc.field.partition(".")
            raw = getattr(getattr(obj, table, None), key, None) if key else None
            raise walk.fail(join_path(where, exc.field), exc.problem, raw) from None

    def in_team(pattern: str, where: str) -> None:
        for side in parse_link(pattern):
            if side != "*" and side not in team:
                raise walk.fail(where, f"{side!r} is not in the team ({', '.join(team)})", pattern,
                                did_you_mean(side, team))

    for where, links in [("comm.links", c.links)] + [(f"comm.changes[{i}].links", ch.links)
                                                     for i, ch in enumerate(c.changes)]:
        for pattern, _ in links:
            in_team(pattern, where)
    models(c, "comm", c.params)
    for where, overrides in [("comm.overrides", c.overrides)] + [
            (f"comm.changes[{i}].overrides", ch.overrides) for i, ch in enumerate(c.changes)]:
        for j, o in enumerate(overrides):
            try:
                parse_link(o.link)
            except ValueError as exc:
                raise walk.fail(f"{where}[{j}].link", str(exc)) from None
            in_team(o.link, f"{where}[{j}].link")
            if not o.params():
                raise walk.fail(f"{where}[{j}]", "an override needs at least one model table "
                                "(burst, delay, range, bandwidth)", o.link)
            models(o, f"{where}[{j}]", o.params)
    for i, ch in enumerate(c.changes):
        models(ch, f"comm.changes[{i}]", ch.params)
        if ch.loss is None and not ch.links and not ch.params() and not ch.overrides:
            raise walk.fail(f"comm.changes[{i}].loss", "a change needs a loss, links or both (or a model table, or overrides)")
    for i, part in enumerate(c.partitions):
        where = f"comm.partitions[{i}]"
        seen: set[str] = set()
        for g in part.groups:
            for who in g:
                if who not in team:
                    raise walk.fail(f"{where}.groups", f"{who!r} is not in the team ({', '.join(team)})",
                                    [list(x) for x in part.groups], did_you_mean(who, team))
                if who in seen:
                    raise walk.fail(f"{where}.groups", f"{who!r} is in two groups", [list(x) for x in part.groups])
                seen.add(who)
        if part.to_step is not None and part.to_step <= part.from_step:
            raise walk.fail(f"{where}.to_step", f"must be after from_step ({part.from_step})", part.to_step)


def _old_names(data: dict, walk: "_Walk") -> dict:
    """``data`` with ``run.near_miss_m`` (the old name of ``safety.separation_m``) moved there."""
    run = data.get("run")
    if not isinstance(run, dict) or "near_miss_m" not in run:
        return data
    safety = data.get("safety", {})
    if isinstance(safety, dict) and "separation_m" in safety:
        raise walk.fail("run.near_miss_m", "is the old name of safety.separation_m: give only one",
                        run["near_miss_m"])
    meta = next(f.metadata for f, _ in schema_fields(SafetyConfig) if f.name == "separation_m")
    value = walk.scalar(float, run["near_miss_m"], "run.near_miss_m", meta)
    moved = {**data, "run": {k: v for k, v in run.items() if k != "near_miss_m"}}
    moved["safety"] = {**(safety if isinstance(safety, dict) else {}), "separation_m": value}
    return moved


# --------------------------------------------------------------------------- scenarios


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Build and validate a :class:`Scenario` from parsed TOML data.

    The schema walk checks every field on its own; the rules below tie fields together.
    """
    walk = _Walk(source)
    sc = walk.table(Scenario, _old_names(data, walk) if isinstance(data, dict) else data, "")
    if not sc.regions:
        sc = dataclasses.replace(sc, regions=(RegionConfig(),))
    names = [r.name for r in sc.regions]
    if len(set(names)) != len(names):
        raise walk.fail("regions", "region names must be unique", names)

    a = sc.agents
    if "region" not in (data.get("agents") or {}):
        a = dataclasses.replace(a, region=names[0])
    if a.region not in names:
        raise walk.fail("agents.region", f"names no region (have {', '.join(names)})", a.region,
                        did_you_mean(a.region, names))
    if a.start == "list":
        if len(a.start_positions_m) < a.count:
            raise walk.fail("agents.start_positions_m", f"needs one position per agent ({a.count})",
                            [list(p) for p in a.start_positions_m])
        x0, x1, y0, y1 = sc.region(a.region).to_grid().bounds_m
        for i, (x, y) in enumerate(a.start_positions_m[:a.count]):
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                raise walk.fail(f"agents.start_positions_m[{i}]",
                                f"is outside region {a.region!r} (x {x0}..{x1}, y {y0}..{y1})", [x, y])

    t = sc.targets
    if t.mode == "scripted" and len(t.routes) < t.count:
        raise walk.fail("targets.routes", f"scripted mode needs one route per target ({t.count})", len(t.routes))
    scheduled: set[int] = set()
    for i, entry in enumerate(t.schedule):
        where = f"targets.schedule[{i}]"
        if entry.target >= t.count:
            raise walk.fail(f"{where}.target", f"is not a target id (0 .. {t.count - 1}: targets.count = {t.count})",
                            entry.target)
        if entry.target in scheduled:
            raise walk.fail(f"{where}.target", "has two schedule entries", entry.target)
        scheduled.add(entry.target)
        if entry.leave_step is not None and entry.leave_step <= entry.appear_step:
            raise walk.fail(f"{where}.leave_step", f"must be after appear_step ({entry.appear_step})",
                            entry.leave_step)

    tr = sc.tracking
    cam = a.camera
    if cam.identities and cam.false_alarms_per_footprint > 0:
        # a false alarm has no target id (-1): only the tracker without identities can take it
        raise walk.fail("agents.camera.false_alarms_per_footprint",
                        "needs agents.camera.identities = false (false alarms carry no target id)",
                        cam.false_alarms_per_footprint, hint="set identities = false, or no false alarms")
    if tr.confirm_m > tr.confirm_n:
        raise walk.fail("tracking.confirm_m", f"must be <= confirm_n ({tr.confirm_n})", tr.confirm_m)
    if not tr.delete_existence < tr.confirm_existence < tr.max_existence:
        raise walk.fail("tracking.confirm_existence", f"must lie between delete_existence ({tr.delete_existence}) "
                        f"and max_existence ({tr.max_existence})", tr.confirm_existence)
    low, high = tr.imm_accel_sigma_mps2
    if not low < high:
        raise walk.fail("tracking.imm_accel_sigma_mps2", "must be [low, high] with low < high", [low, high])

    if a.proximity.enabled and sc.safety.lost_link != "hold":
        raise walk.fail("agents.proximity.enabled", 'needs safety.lost_link = "hold" (the reports feed its '
                        'reach rule)', True, f"safety.lost_link is {sc.safety.lost_link!r}")

    team = [agent_id(i) for i in range(a.count)]
    _check_comm(sc.comm, team, walk)

    for i, c in enumerate(sc.crashes):
        where = f"crashes[{i}]"
        if c.agent not in team:
            raise walk.fail(f"{where}.agent", f"is not in the team ({', '.join(team)})", c.agent)
        if c.step >= sc.steps:
            raise walk.fail(f"{where}.step", f"must be before the run's last step ({sc.steps - 1})", c.step)
        if c.restart_step is not None and c.restart_step <= c.step:
            raise walk.fail(f"{where}.restart_step", f"must be >= {c.step + 1} (after the crash)", c.restart_step)
        if c.restart_step is not None and c.restart_step >= sc.steps:
            raise walk.fail(f"{where}.restart_step", f"must be before the run's last step ({sc.steps - 1})",
                            c.restart_step)

    problem = memory_problem(dataclasses.replace(sc, agents=a), 1, available_memory_bytes())
    if problem:  # before _check_space, whose own arrays are of the grid's size
        raise walk.fail(f"regions[{names.index(a.region)}].grid", problem, list(sc.region(a.region).grid),
                        "make the grid coarser")
    _check_space(dataclasses.replace(sc, agents=a), walk)

    comm = dataclasses.replace(sc.comm, changes=tuple(sorted(sc.comm.changes, key=lambda c: c.step)))
    return dataclasses.replace(sc, agents=a, comm=comm,
                               crashes=tuple(sorted(sc.crashes, key=lambda c: (c.step, c.agent))))


def exit_code_of(prog: str, body: Callable[[], int]) -> int:
    """Run a command's body; a bad scenario ends it with exit code 2 and one line on stderr
    that names the file, the field and the value (no traceback)."""
    try:
        return body()
    except ScenarioError as exc:
        print(f"{prog}: bad scenario: {exc}", file=sys.stderr)
        return 2


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; errors name the file, field and value."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(str(p), "<file>", f"cannot be read: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(p), "<file>", f"is not valid TOML: {exc}") from exc
    return parse_scenario(data, source=str(p))


def scenario_to_dict(s: Scenario) -> dict:
    """The TOML data of a scenario; ``parse_scenario(scenario_to_dict(s)) == s``."""
    return _to_toml(s)


def dump_scenario(s: Scenario, path: str | Path) -> None:
    """Write the resolved scenario as TOML that :func:`load_scenario` reads back equal."""
    Path(path).write_text(tomli_w.dumps(scenario_to_dict(s)), encoding="utf-8")
