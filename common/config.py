"""Scenario files: TOML (stdlib ``tomllib``) into frozen dataclasses.

Every field has a default from the thesis (main.m, Environment.m, AgentController.m,
scaled by main.m's factor x = 10); a file only states what it changes. Unknown
tables or keys, wrong types and out-of-range values raise :class:`ScenarioError`,
whose message names the file, the dotted field and the offending value, before
anything starts.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import tomli_w

from common.faults import check_probability, parse_link
from common.grid import Grid


class ScenarioError(ValueError):
    """A scenario file (or override) that cannot be run: names file, field and value."""

    def __init__(self, source: str, field_path: str, problem: str, value: Any = None):
        self.source, self.field_path, self.problem, self.value = source, field_path, problem, value
        shown = "" if value is None else f" (got {value!r})"
        super().__init__(f"{source}: {field_path}: {problem}{shown}")


@dataclass(frozen=True)
class RegionConfig:
    """A rectangular region with its own grid (thesis 5.2, Fig. 5.5)."""

    name: str = "main"
    center_m: tuple[float, float] = (0.0, 1000.0)
    size_m: tuple[float, float] = (2400.0, 1500.0)
    grid: tuple[int, int] = (160, 100)  # (nx, ny)

    def to_grid(self) -> Grid:
        return Grid.from_region(self.center_m, self.size_m, self.grid)


@dataclass(frozen=True)
class NoFlyZone:
    """A polygon the agents must not enter (rectangles are stored as 4 vertices)."""

    name: str
    vertices_m: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class CameraConfig:
    """Downward camera (thesis 3.6): rectangular field of view and eq. 3.12 noise."""

    half_width_m: tuple[float, float] = (100.0, 75.0)
    sigma_disc_m: float = 2.0
    sigma_lens: float = 0.02  # metres of std per metre from the optical centre


@dataclass(frozen=True)
class AgentsConfig:
    """The team. ``max_speed_mps`` is cycled over agents (main.m: agent i gets (i+2)*10 m/s)."""

    count: int = 4
    max_speed_mps: tuple[float, ...] = (30.0, 40.0, 50.0)
    max_accel_mps2: float = 5.0
    walls: str = "stop"
    start: str = "random"  # "random" or "list"
    start_positions_m: tuple[tuple[float, float], ...] = ()
    region: str = "main"
    camera: CameraConfig = field(default_factory=CameraConfig)

    def speed_of(self, index: int) -> float:
        return self.max_speed_mps[index % len(self.max_speed_mps)]


@dataclass(frozen=True)
class RouteConfig:
    """A scripted target route: visit the waypoints in order at ``speed_mps``."""

    waypoints_m: tuple[tuple[float, float], ...]
    speed_mps: float = 8.0
    loop: bool = True


@dataclass(frozen=True)
class TargetsConfig:
    """Targets (thesis 3.4). Random: velocity random walk, bouncing off walls."""

    count: int = 3
    mode: str = "random"  # "random" or "scripted"
    max_speed_mps: tuple[float, ...] = (5.0, 10.0, 15.0)
    accel_sigma_mps2: float = 0.1
    walls: str = "bounce"
    routes: tuple[RouteConfig, ...] = ()

    def speed_of(self, index: int) -> float:
        return self.max_speed_mps[index % len(self.max_speed_mps)]


@dataclass(frozen=True)
class KnowledgeConfig:
    """Knowledge map dynamics (eq. 3.14/3.15)."""

    alpha_fading: float = 0.99
    blur_sigma_m: float = 5.0


@dataclass(frozen=True)
class TrackingConfig:
    """Kalman filter settings (3.8)."""

    accel_sigma_mps2: float = 0.3
    init_velocity_sigma_mps: float = 10.0
    drop_position_sigma_m: float = 150.0  # a track this uncertain is lost: deleted (thesis silent)


@dataclass(frozen=True)
class ControllerGains:
    """Waypoint follower (eq. 4.1-4.7) and prediction horizon (4.3)."""

    feedback_gain: float = 0.4
    velocity_gain: float = 2.0
    gradient_gain: float = 2000.0
    horizon_s: float = 5.0
    velocity_feedforward: bool = False


@dataclass(frozen=True)
class CostWeights:
    """Cost-map weights, defaults from AgentController.m (appendix A.4)."""

    target_attraction: float = 4.0
    region_exploration: float = 1.0
    agent_repulsion: float = 1.0
    waypoint_repulsion: float = 3.0
    state_deviation: float = 3.0
    base_multiplier: float = 3.0


@dataclass(frozen=True)
class CommChange:
    """A scheduled change of the link faults: from ``step`` on (as ``swarmtrack inject`` does
    during a run, but written in the scenario, so that sweeps repeat it).

    Attributes
    ----------
    step : int
        First step at which the change holds (shares of ``step - 1`` on).
    loss : float or None
        New default loss of every link; None keeps it.
    links : tuple of (pattern, loss)
        Per-link overrides merged over the current ones; pattern ``"sender>receiver"``
        with ``*`` on either side.
    """

    step: int
    loss: float | None = None
    links: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class CommConfig:
    """Imperfect communication and lockstep waits.

    ``loss`` is every link's loss probability, ``links`` per-link overrides
    (``(("uav_0>*", 1.0),)``: nothing uav_0 sends arrives), ``changes`` scheduled changes.
    """

    loss: float = 0.0
    share_wait_s: float = 2.0
    cmd_wait_s: float = 3.0
    links: tuple[tuple[str, float], ...] = ()
    changes: tuple[CommChange, ...] = ()


@dataclass(frozen=True)
class Crash:
    """A scheduled crash of one agent's process, carried out by the launcher: SIGKILL when the
    run reaches ``step``, and with ``restart_step`` a new process for the agent then (it
    rejoins with a peer's map; see ``swarmtrack run``'s README section on crashes).
    """

    agent: str
    step: int
    restart_step: int | None = None


@dataclass(frozen=True)
class Scenario:
    """A whole run's configuration."""

    name: str = "default"
    dt_s: float = 1.0
    steps: int = 200
    seed: int = 1
    near_miss_m: float = 30.0
    regions: tuple[RegionConfig, ...] = (RegionConfig(),)
    no_fly_zones: tuple[NoFlyZone, ...] = ()
    agents: AgentsConfig = field(default_factory=AgentsConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    knowledge: KnowledgeConfig = field(default_factory=KnowledgeConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    controller: ControllerGains = field(default_factory=ControllerGains)
    weights: CostWeights = field(default_factory=CostWeights)
    comm: CommConfig = field(default_factory=CommConfig)
    crashes: tuple[Crash, ...] = ()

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

    def with_overrides(self, **changes: Any) -> "Scenario":
        """Apply command-line overrides (``agents``, ``targets``, ``steps``, ``seed``, ``loss``),
        validating the result like a file."""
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
        return parse_scenario(scenario_to_dict(s), source="command line")


def agent_id(index: int) -> str:
    """Canonical agent id of the index-th agent: ``uav_<index>``."""
    return f"uav_{index}"


# --------------------------------------------------------------------------- parsing


class _Table:
    """A TOML table being read: tracks the dotted path and rejects unknown keys."""

    def __init__(self, source: str, path: str, data: Any):
        if not isinstance(data, dict):
            raise ScenarioError(source, path or "<top>", "must be a table", data)
        self.source, self.path, self.data, self.used = source, path, data, set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def err(self, key: str, problem: str, value: Any = None) -> ScenarioError:
        return ScenarioError(self.source, self._name(key), problem, value)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def number(self, key: str, default: float, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(key, "must be a number", v)
        v = float(v)
        if not math.isfinite(v):
            raise self.err(key, "must be finite", v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.err(key, f"must be {'>' if lo_open else '>='} {lo}", v)
        if hi is not None and v > hi:
            raise self.err(key, f"must be <= {hi}", v)
        return v

    def integer(self, key: str, default: int, lo: int | None = None) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, "must be an integer", v)
        if lo is not None and v < lo:
            raise self.err(key, f"must be >= {lo}", v)
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(key, "must be true or false", v)
        return v

    def string(self, key: str, default: str, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str) or not v:
            raise self.err(key, "must be a non-empty string", v)
        if choices is not None and v not in choices:
            raise self.err(key, f"must be one of {', '.join(choices)}", v)
        return v

    def vector(self, key: str, default: tuple, n: int, positive: bool = False) -> tuple[float, ...]:
        v = self.raw(key, default)
        if not isinstance(v, (list, tuple)) or len(v) != n or any(
                isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) for e in v):
            raise self.err(key, f"must be a list of {n} finite numbers", v)
        if positive and any(e <= 0 for e in v):
            raise self.err(key, "must be positive", v)
        return tuple(float(e) for e in v)

    def numbers(self, key: str, default: tuple, positive: bool = False) -> tuple[float, ...]:
        """A number or a non-empty list of numbers."""
        v = self.raw(key, default)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, (list, tuple)) or not v or any(
                isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) for e in v):
            raise self.err(key, "must be a number or a non-empty list of numbers", v)
        if positive and any(e <= 0 for e in v):
            raise self.err(key, "must be positive", v)
        return tuple(float(e) for e in v)

    def points(self, key: str, default: tuple, min_len: int = 0) -> tuple[tuple[float, float], ...]:
        v = self.raw(key, default)
        ok = isinstance(v, (list, tuple)) and all(
            isinstance(p, (list, tuple)) and len(p) == 2 and all(
                not isinstance(e, bool) and isinstance(e, (int, float)) and math.isfinite(e) for e in p)
            for p in v)
        if not ok:
            raise self.err(key, "must be a list of [x, y] pairs of finite numbers", v)
        if len(v) < min_len:
            raise self.err(key, f"needs at least {min_len} points", v)
        return tuple((float(p[0]), float(p[1])) for p in v)

    def table(self, key: str) -> "_Table":
        self.used.add(key)
        return _Table(self.source, self._name(key), self.data.get(key, {}))

    def tables(self, key: str) -> list["_Table"]:
        self.used.add(key)
        v = self.data.get(key, [])
        if not isinstance(v, list):
            raise self.err(key, "must be an array of tables ([[...]])", v)
        return [_Table(self.source, f"{self._name(key)}[{i}]", e) for i, e in enumerate(v)]

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.err(extra[0], "unknown field", self.data[extra[0]])


def _links(t: _Table) -> tuple[tuple[str, float], ...]:
    """``links = { "sender>receiver" = loss, ... }`` as sorted pairs."""
    v = t.raw("links", {})
    if not isinstance(v, dict):
        raise t.err("links", 'must be a table of "sender>receiver" = loss (ids or * on either side)', v)
    out = []
    for pattern, loss in v.items():
        try:
            parse_link(pattern)
        except ValueError as exc:
            raise t.err("links", str(exc), pattern) from None
        try:
            out.append((pattern, check_probability(loss, "a link's loss")))
        except ValueError as exc:
            raise t.err(f"links.{pattern}", str(exc)) from None
    return tuple(sorted(out))


def _walls(t: _Table, default: str) -> str:
    return t.string("walls", default, ("bounce", "stop", "none"))


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Build and validate a :class:`Scenario` from parsed TOML data."""
    d = Scenario()
    top = _Table(source, "", data)

    run = top.table("run")
    name = run.string("name", d.name)
    dt_s = run.number("dt_s", d.dt_s, lo=0.0, lo_open=True)
    steps = run.integer("steps", d.steps, lo=1)
    seed = run.integer("seed", d.seed, lo=0)
    near_miss_m = run.number("near_miss_m", d.near_miss_m, lo=0.0)
    run.done()

    regions = []
    region_tables = top.tables("regions") if top.has("regions") else []
    for rt in region_tables:
        grid = rt.raw("grid", list(RegionConfig().grid))
        if not (isinstance(grid, list) and len(grid) == 2 and all(
                isinstance(g, int) and not isinstance(g, bool) and g >= 2 for g in grid)):
            raise rt.err("grid", "must be [nx, ny], integers >= 2", grid)
        regions.append(RegionConfig(name=rt.string("name", "main"),
                                    center_m=rt.vector("center_m", RegionConfig().center_m, 2),
                                    size_m=rt.vector("size_m", RegionConfig().size_m, 2, positive=True),
                                    grid=(grid[0], grid[1])))
        rt.done()
    if not regions:
        regions = [RegionConfig()]
    names = [r.name for r in regions]
    if len(set(names)) != len(names):
        raise ScenarioError(source, "regions", "region names must be unique", names)

    zones = []
    for i, zt in enumerate(top.tables("no_fly_zones")):
        kind = zt.string("kind", "rect", ("rect", "polygon"))
        zname = zt.string("name", f"nfz_{i}")
        if kind == "rect":
            cx, cy = zt.vector("center_m", (0.0, 0.0), 2)
            sx, sy = zt.vector("size_m", (1.0, 1.0), 2, positive=True)
            verts = ((cx - sx / 2, cy - sy / 2), (cx + sx / 2, cy - sy / 2),
                     (cx + sx / 2, cy + sy / 2), (cx - sx / 2, cy + sy / 2))
        else:
            verts = zt.points("vertices_m", (), min_len=3)
        zt.done()
        zones.append(NoFlyZone(name=zname, vertices_m=verts))

    at = top.table("agents")
    da = AgentsConfig()
    ct = at.table("camera")
    camera = CameraConfig(half_width_m=ct.vector("half_width_m", da.camera.half_width_m, 2, positive=True),
                          sigma_disc_m=ct.number("sigma_disc_m", da.camera.sigma_disc_m, lo=0.0, lo_open=True),
                          sigma_lens=ct.number("sigma_lens", da.camera.sigma_lens, lo=0.0))
    ct.done()
    agents = AgentsConfig(count=at.integer("count", da.count, lo=1),
                          max_speed_mps=at.numbers("max_speed_mps", da.max_speed_mps, positive=True),
                          max_accel_mps2=at.number("max_accel_mps2", da.max_accel_mps2, lo=0.0, lo_open=True),
                          walls=_walls(at, da.walls),
                          start=at.string("start", da.start, ("random", "list")),
                          start_positions_m=at.points("start_positions_m", da.start_positions_m),
                          region=at.string("region", regions[0].name),
                          camera=camera)
    if agents.region not in names:
        raise at.err("region", f"names no region (have {', '.join(names)})", agents.region)
    if agents.start == "list" and len(agents.start_positions_m) < agents.count:
        raise at.err("start_positions_m", f"needs one position per agent ({agents.count})",
                     list(agents.start_positions_m))
    at.done()

    tt = top.table("targets")
    dtg = TargetsConfig()
    routes = []
    for rt in tt.tables("routes"):
        routes.append(RouteConfig(waypoints_m=rt.points("waypoints_m", (), min_len=1),
                                  speed_mps=rt.number("speed_mps", 8.0, lo=0.0, lo_open=True),
                                  loop=rt.boolean("loop", True)))
        rt.done()
    targets = TargetsConfig(count=tt.integer("count", dtg.count, lo=0),
                            mode=tt.string("mode", dtg.mode, ("random", "scripted")),
                            max_speed_mps=tt.numbers("max_speed_mps", dtg.max_speed_mps, positive=True),
                            accel_sigma_mps2=tt.number("accel_sigma_mps2", dtg.accel_sigma_mps2, lo=0.0),
                            walls=_walls(tt, dtg.walls),
                            routes=tuple(routes))
    if targets.mode == "scripted" and len(targets.routes) < targets.count:
        raise tt.err("routes", f"scripted mode needs one route per target ({targets.count})", len(routes))
    tt.done()

    kt = top.table("knowledge")
    knowledge = KnowledgeConfig(alpha_fading=kt.number("alpha_fading", 0.99, lo=0.0, hi=1.0),
                                blur_sigma_m=kt.number("blur_sigma_m", 5.0, lo=0.0))
    kt.done()

    trt = top.table("tracking")
    tracking = TrackingConfig(
        accel_sigma_mps2=trt.number("accel_sigma_mps2", TrackingConfig.accel_sigma_mps2, lo=0.0, lo_open=True),
        init_velocity_sigma_mps=trt.number("init_velocity_sigma_mps",
                                           TrackingConfig.init_velocity_sigma_mps, lo=0.0, lo_open=True),
        drop_position_sigma_m=trt.number("drop_position_sigma_m", TrackingConfig.drop_position_sigma_m,
                                         lo=0.0, lo_open=True))
    trt.done()

    gt = top.table("controller")
    g0 = ControllerGains()
    gains = ControllerGains(feedback_gain=gt.number("feedback_gain", g0.feedback_gain, lo=0.0),
                            velocity_gain=gt.number("velocity_gain", g0.velocity_gain, lo=0.0),
                            gradient_gain=gt.number("gradient_gain", g0.gradient_gain, lo=0.0),
                            horizon_s=gt.number("horizon_s", g0.horizon_s, lo=0.0),
                            velocity_feedforward=gt.boolean("velocity_feedforward", g0.velocity_feedforward))
    gt.done()

    wt = top.table("weights")
    w0 = CostWeights()
    weights = CostWeights(**{f.name: wt.number(f.name, getattr(w0, f.name), lo=0.0)
                             for f in dataclasses.fields(CostWeights)})
    wt.done()

    cmt = top.table("comm")
    c0 = CommConfig()
    changes = []
    for ct in cmt.tables("changes"):
        if not ct.has("step"):
            raise ct.err("step", "is required (the first step the change holds)")
        step = ct.integer("step", 0, lo=0)
        loss = ct.raw("loss", None)
        if loss is not None:
            loss = ct.number("loss", 0.0, lo=0.0, hi=1.0)
        links = _links(ct)
        if loss is None and not links:
            raise ct.err("loss", "a change needs a loss, links or both", None)
        ct.done()
        changes.append(CommChange(step=step, loss=loss, links=links))
    comm = CommConfig(loss=cmt.number("loss", c0.loss, lo=0.0, hi=1.0),
                      share_wait_s=cmt.number("share_wait_s", c0.share_wait_s, lo=0.0, lo_open=True),
                      cmd_wait_s=cmt.number("cmd_wait_s", c0.cmd_wait_s, lo=0.0, lo_open=True),
                      links=_links(cmt), changes=tuple(sorted(changes, key=lambda c: c.step)))
    cmt.done()

    crashes = []
    team = [agent_id(i) for i in range(agents.count)]
    for ct in top.tables("crashes"):
        who = ct.string("agent", "")
        if who not in team:
            raise ct.err("agent", f"is not in the team ({', '.join(team)})", who)
        if not ct.has("step"):
            raise ct.err("step", "is required (the step at which the process is killed)")
        step = ct.integer("step", 1, lo=1)
        if step >= steps:
            raise ct.err("step", f"must be before the run's last step ({steps - 1})", step)
        restart = ct.raw("restart_step", None)
        if restart is not None:
            restart = ct.integer("restart_step", 0, lo=step + 1)
            if restart >= steps:
                raise ct.err("restart_step", f"must be before the run's last step ({steps - 1})", restart)
        ct.done()
        crashes.append(Crash(agent=who, step=step, restart_step=restart))
    top.done()

    return Scenario(name=name, dt_s=dt_s, steps=steps, seed=seed, near_miss_m=near_miss_m,
                    regions=tuple(regions), no_fly_zones=tuple(zones), agents=agents, targets=targets,
                    knowledge=knowledge, tracking=tracking, controller=gains, weights=weights, comm=comm,
                    crashes=tuple(sorted(crashes, key=lambda c: (c.step, c.agent))))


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
    def lists(v: Any) -> Any:
        if isinstance(v, tuple):
            return [lists(e) for e in v]
        return v

    out: dict[str, Any] = {
        "run": {"name": s.name, "dt_s": s.dt_s, "steps": s.steps, "seed": s.seed,
                "near_miss_m": s.near_miss_m},
        "regions": [{"name": r.name, "center_m": lists(r.center_m), "size_m": lists(r.size_m),
                     "grid": lists(r.grid)} for r in s.regions],
        "no_fly_zones": [{"kind": "polygon", "name": z.name, "vertices_m": lists(z.vertices_m)}
                         for z in s.no_fly_zones],
    }
    a = s.agents
    out["agents"] = {"count": a.count, "max_speed_mps": lists(a.max_speed_mps),
                     "max_accel_mps2": a.max_accel_mps2, "walls": a.walls, "start": a.start,
                     "start_positions_m": lists(a.start_positions_m), "region": a.region,
                     "camera": {k: lists(v) for k, v in dataclasses.asdict(a.camera).items()}}
    t = s.targets
    out["targets"] = {"count": t.count, "mode": t.mode, "max_speed_mps": lists(t.max_speed_mps),
                      "accel_sigma_mps2": t.accel_sigma_mps2, "walls": t.walls,
                      "routes": [{"waypoints_m": lists(r.waypoints_m), "speed_mps": r.speed_mps,
                                  "loop": r.loop} for r in t.routes]}
    for key, obj in (("knowledge", s.knowledge), ("tracking", s.tracking), ("controller", s.controller),
                     ("weights", s.weights)):
        out[key] = dataclasses.asdict(obj)
    c = s.comm
    out["comm"] = {"loss": c.loss, "share_wait_s": c.share_wait_s, "cmd_wait_s": c.cmd_wait_s,
                   "links": dict(c.links),
                   "changes": [{"step": ch.step, **({} if ch.loss is None else {"loss": ch.loss}),
                                "links": dict(ch.links)} for ch in c.changes]}
    if not out["comm"]["changes"]:
        del out["comm"]["changes"]
    if s.crashes:
        out["crashes"] = [{"agent": c.agent, "step": c.step,
                           **({} if c.restart_step is None else {"restart_step": c.restart_step})}
                          for c in s.crashes]
    if not out["no_fly_zones"]:
        del out["no_fly_zones"]
    if not out["targets"]["routes"]:
        del out["targets"]["routes"]
    return out


def dump_scenario(s: Scenario, path: str | Path) -> None:
    """Write the resolved scenario as TOML that :func:`load_scenario` reads back equal."""
    Path(path).write_text(tomli_w.dumps(scenario_to_dict(s)), encoding="utf-8")
