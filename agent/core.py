"""The pure agent step: what one UAV does with one step's sensing and its peers' shares.

The Zenoh node (``agent.node``) calls :func:`core_step` once per step ``k`` with the world's
:class:`~common.messages.Sense` of step ``k`` and the peers' :class:`~common.messages.Share`
messages that the receive rules (``agent.receive``) delivered, and publishes the
:class:`StepOutput` as its ``Share`` and ``Cmd``. Everything given to the core is trusted: the
messages satisfy the decode contract of ``common.codec`` and the receive rules decided that
they apply to this agent (the Sense is ours and after our step; shares are peers' of our
team and region, own shares never reach the core). Nothing is re-validated here.

The core holds no mutable state: the planner's scratch memory
(:class:`agent.control.controller.Workspace`) is the caller's, passed to each :func:`core_step`
(without one, each call allocates its own: same results).

Order inside step ``k`` (with no loss every agent then holds a bit-identical knowledge map)
-----------------------------------------------------------------------------------------
1. Knowledge (thesis 3.7): the consolidated map holds every footprint up to step ``k - 2``;
   it is advanced to ``k - 1`` with the footprints of step ``k - 1``: our own (kept from the
   last step) and the peers' from their shares of ``k - 1``, applied sorted by
   ``(step, sender)`` (:func:`agent.knowledge.advance`).
2. Tracking (thesis 3.8): the peers' detections of ``k - 1``, then ``predict_to(k)``, then our
   own detections of ``k``, then covariance intersection of the peers' track estimates
   (sorted by sender). With ``camera.identities = false`` the detections carry no target id
   and ``agent.tracking.tracker`` does the same in the same order, associating detections to its own
   tracks and peers' tracks to its own; only its confirmed tracks are shared and planned on.
3. Planning (thesis 4.1-4.3) on the consolidated map, with the peers' last known states
   (predicted to step ``k``, then ``horizon_s`` ahead by the controller) and waypoints.
   The mission achievement shared is the mean of ``C_global = K + C_targets`` (eq. 4.10)
   over the consolidated map and the tracks as the plan predicted them. The waypoint
   follower steers around the zones (``agent.control.route``) when one stands in the way.
4. Safety (``agent.control.safety``): the plan's input passes the safety layer, against the zones,
   the border and each remembered peer's braking segment (its state of step ``k`` from its
   share of ``k - 1``: state and commanded input); the ``Cmd`` carries what the layer did.

Performance note: the planner's one large operation is a float32 BLAS matrix product; run
agent processes with ``OPENBLAS_NUM_THREADS=1`` (several agents share the cores, and a
multi-threaded BLAS then waits for descheduled threads; docs/benchmarks.md has the figure).

Shares of other steps
---------------------
- A share of step ``k - 1`` is the normal case.
- Late shares (step ``< k - 1``, e.g. delayed) and earlier footprints a share carries again
  (``Share.extra_footprints``: retransmitted or repaired): a footprint of a step the map
  already holds goes in exactly, as if on time (``agent.knowledge.add_late``), once
  (``AgentCore.held`` remembers whose footprint of each of the last ``HELD_WINDOW_STEPS`` steps
  the map holds); older ones are skipped and counted in ``AgentCore.late_footprints``. Their
  detections go to the filter, which skips those older than its tracks (counted in the
  track bank); their track estimates are fused (predicted to ``k``) -- this is how lost or
  late detections still reach the tracks. Their state and waypoint update the peer's record
  if they are newer.
- Early shares (step ``>= k``, a peer running ahead in realtime mode) are kept whole and
  processed at the step where they are ``k - 1`` (at most ``MAX_DEFERRED`` of them; more are
  dropped and counted in ``deferred_dropped``).
- A peer not heard from this step keeps its last record (predicted from its age) for
  ``PEER_MEMORY_STEPS`` steps in the plan, or until it leaves the roster; the safety layer
  keeps it until it leaves the roster (``safety.lost_link = "hold"``: its reach, see
  ``agent.control.separation``).
- A duplicate footprint (same ``(step, sender)``) is applied once.
- ``comm.retransmit_steps = R``: each share carries our own footprints of the last ``R``
  steps, so a burst shorter than ``R`` loses nothing. ``comm.repair``: each share also says
  which footprints of the window the map holds (``Share.held``) and carries, for the peers
  whose last share showed them lacking, the footprints we hold (anti-entropy, pushed in the
  share: see :func:`_repair_outputs`). With no loss neither changes a bit of any map.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np

from agent import knowledge
from agent.control import controller
from agent.control import route
from agent.control import safety
from agent.control import separation
from agent.tracking import tracker
from agent.tracking import kalman as tracking
from agent.control.controller import BaseMap, Maps, Own, Peer, PlanConfig, Target, Workspace
from agent.knowledge import KnowledgeMap
from agent.tracking.tracker import TrackerState
from agent.tracking.kalman import TrackBank
from common.config import CameraConfig, KnowledgeConfig, ProximityConfig, RegionConfig, Scenario, TrackingConfig
from common.messages import HELD_WINDOW_STEPS, Cmd, Footprint, Header, LinkStats, Sense, Share, TrackTable
from common.motion import MotionLimits, WallMode, step_batch
from common.records import build, evolve

PEER_MEMORY_STEPS = 10   # forget a silent peer after this many steps
ALL_SENDERS = None       # a held entry meaning "every footprint of that step" (an adopted map)
MAX_REPAIR_FOOTPRINTS = 64  # peers' footprints a share carries for peers that lack them
MAX_DEFERRED = 64        # early shares kept for later steps
SUMMARY_BLOCKS = (16, 10)


@dataclass(frozen=True)
class AgentParams:
    """What an agent takes from the scenario (:func:`params_of`; no field has a default of its
    own: the defaults are the scenario schema's). ``planner``: the controller's weights, gains
    and the rest of its parameters, built once."""

    agent_id: str
    dt_s: float
    region: RegionConfig
    limits: MotionLimits
    camera: CameraConfig
    knowledge: KnowledgeConfig
    tracking: TrackingConfig
    planner: PlanConfig
    separation_m: float
    peer_max_speed_mps: tuple[tuple[str, float], ...]
    retransmit_steps: int
    repair: bool
    lost_link: str
    lost_link_after_steps: int
    proximity: ProximityConfig


@dataclass(frozen=True)
class PeerRecord:
    """The newest share of one peer: its state, input and waypoint at ``step``, its camera half widths."""

    step: int
    state: np.ndarray
    waypoint_m: np.ndarray
    half_width_m: tuple[float, float]
    u_mps2: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass(frozen=True, eq=False)
class AgentCore:
    """One agent's whole state between steps (immutable by convention).

    Attributes
    ----------
    params : AgentParams
    knowledge : KnowledgeMap
        The consolidated map: every footprint up to step ``step - 1``.
    tracks : TrackBank
        The identity-known filters (``camera.identities``; empty otherwise).
    tracker : TrackerState
        The tracker without identities (``camera.identities = false``; empty otherwise).
    waypoint_m, last_u_mps2 : ndarray, shape (2,)
        Last plan's waypoint and input.
    state : ndarray, shape (4,)
        Own state at ``step`` (as sensed).
    base : BaseMap
        The region's base map (computed once).
    safety : SafetyGeometry or None
        The region's zones and border for the safety layer (computed once; None: no layer).
    route : RouteMap or None
        The zones' visibility graph the waypoint follower steers by (computed once; None:
        straight at the waypoint, the thesis's follower).
    step : int
        Last step computed; -1 before the first.
    own_footprint : Footprint or None
        Our footprint of ``step``, consolidated at the next step.
    peers : dict sender -> PeerRecord
    deferred : tuple of Share
        Early shares kept for later steps.
    late_footprints, deferred_dropped, duplicate_footprints, repaired_footprints : int
        Counters (cumulative): footprints too old to add (before the held window), early
        shares beyond ``MAX_DEFERRED``, footprints the map already held, footprints added late.
    held : dict step -> frozenset of sender ids (or ``ALL_SENDERS``)
        Whose footprint of each of the last ``HELD_WINDOW_STEPS`` steps the map holds, so a
        footprint that comes again (retransmitted, repaired, duplicated) is added once.
    footprint_log : dict step -> dict sender -> Footprint
        The footprints the map holds of the last ``HELD_WINDOW_STEPS`` steps, kept when a
        share may carry them again (``comm.retransmit_steps`` > 0: our own; ``comm.repair``:
        everyone's).
    first_step : int
        The agent's first step (-1 before it): a roster peer never heard from holds it for
        ``agent.control.safety.UNHEARD_HOLD_STEPS`` steps from there.
    proximity : dict vehicle id -> ProximityReport
        The newest proximity report of each vehicle (``[agents.proximity]``; empty without).
    """

    params: AgentParams
    knowledge: KnowledgeMap
    tracks: TrackBank
    waypoint_m: np.ndarray
    last_u_mps2: np.ndarray
    base: BaseMap
    safety: safety.SafetyGeometry | None = None
    route: route.RouteMap | None = None
    state: np.ndarray = field(default_factory=lambda: np.zeros(4))
    step: int = -1
    own_footprint: Footprint | None = None
    peers: dict = field(default_factory=dict)
    deferred: tuple = ()
    late_footprints: int = 0
    deferred_dropped: int = 0
    duplicate_footprints: int = 0
    first_step: int = -1
    held: dict = field(default_factory=dict)
    repaired_footprints: int = 0
    footprint_log: dict = field(default_factory=dict)
    tracker: TrackerState = field(default_factory=TrackerState)
    proximity: dict = field(default_factory=dict)

    @property
    def agent_id(self) -> str:
        return self.params.agent_id


@dataclass(frozen=True, eq=False)
class StepOutput:
    """Everything the node publishes for step ``k``: the ``Share`` content and the ``Cmd``.

    Attributes
    ----------
    region : str
    footprint : Footprint
        Our footprint of step ``k``.
    detections : tuple of Detection
        Our detections of step ``k``.
    tracks : TrackTable
        Our track estimates at step ``k``, sorted by target id (without identities: our
        confirmed tracks, by our track id).
    waypoint_m, u_mps2 : ndarray, shape (2,)
        The waypoint, and the input after the safety layer.
    u_nominal_mps2 : ndarray, shape (2,)
        The cost-map controller's input before the safety layer.
    safety_flags : int
        :class:`~common.messages.SafetyFlags` of the step (0: the layer left the input alone).
    extra_footprints : tuple of Footprint
        Earlier footprints the share carries again (``Share.extra_footprints``).
    held : tuple of (sender, mask)
        What the map holds, for peers that repair (``Share.held``; empty without ``comm.repair``).
    nis : tuple of float
        The normalised innovation squared ``y^T S^-1 y`` of each own detection of step ``k``
        the filters applied (``Share.nis``, for the metrics' NIS band).
    map_step : int
        Last step the consolidated map holds (``k - 1``).
    map_digest : str
    map_summary : ndarray, shape (by, bx)
    mission_achievement : float
        Mean of ``C_global`` (thesis 4.2).
    """

    region: str
    footprint: Footprint
    detections: tuple
    tracks: TrackTable
    waypoint_m: np.ndarray
    u_mps2: np.ndarray
    map_step: int
    map_digest: str
    map_summary: np.ndarray
    mission_achievement: float
    u_nominal_mps2: np.ndarray | None = None
    safety_flags: int = 0
    extra_footprints: tuple = ()
    held: tuple = ()
    nis: tuple = ()


# --------------------------------------------------------------------------- construction


def _agent_index(scenario: Scenario, agent_id: str) -> int:
    ids = scenario.agent_ids()
    if agent_id not in ids:
        raise ValueError(f"agent id {agent_id!r} is not in the scenario's team {ids}")
    return ids.index(agent_id)


def params_of(agent_id: str, scenario: Scenario) -> AgentParams:
    """The scenario's settings for one agent (its speed from ``agents.speed_of``)."""
    a = scenario.agents
    region = scenario.region(a.region)
    limits = MotionLimits(max_speed_mps=a.speed_of(_agent_index(scenario, agent_id)), max_accel_mps2=a.max_accel_mps2,
                          walls=WallMode(a.walls), bounds_m=region.to_grid().bounds_m)
    speeds = tuple((aid, a.speed_of(i)) for i, aid in enumerate(scenario.agent_ids()) if aid != agent_id)
    return AgentParams(agent_id=agent_id, dt_s=scenario.dt_s, region=region, limits=limits, camera=a.camera,
                       knowledge=scenario.knowledge, tracking=scenario.tracking,
                       planner=controller.plan_config(scenario.weights, scenario.controller, scenario.dt_s,
                                                      scenario.tracking, a.camera),
                       separation_m=scenario.safety.separation_m,
                       peer_max_speed_mps=speeds, retransmit_steps=scenario.comm.retransmit_steps,
                       repair=scenario.comm.repair, lost_link=scenario.safety.lost_link,
                       lost_link_after_steps=scenario.safety.lost_link_after_steps, proximity=a.proximity)


def new_core(agent_id: str, scenario: Scenario) -> AgentCore:
    """An agent that has seen nothing yet (empty map and tracks, waypoint at the region centre)."""
    p = params_of(agent_id, scenario)
    kmap = knowledge.new_map(p.region)
    grid = kmap.grid
    base = controller.base_map(grid, p.region.center_m, scenario.no_fly_zones)
    controller.warm_up(grid, p.camera.half_width_m)
    zones = [z.vertices_m for z in scenario.no_fly_zones]
    geom = safety.geometry(zones, grid.bounds_m)
    # corners pushed out by the separation (the "inflated by the separation"), at
    # least the layer's margin so that corners never sit where the layer refuses to fly
    clearance = max(p.separation_m, safety.margin_m(p.limits, p.dt_s) + safety.ZONE_MARGIN_M)
    routes = route.route_map(zones, grid.bounds_m, clearance) if zones else None
    return AgentCore(params=p, knowledge=kmap, tracks=TrackBank(), waypoint_m=np.array(grid.center_m),
                     last_u_mps2=np.zeros(2), base=base, safety=geom, route=routes)


def new_workspace(core: AgentCore) -> Workspace:
    """Scratch memory for :func:`core_step` of this core's grid (the caller owns and reuses it)."""
    return Workspace(core.knowledge.grid)


def with_weights(core: AgentCore, weights: Mapping[str, float]) -> AgentCore:
    """The core with some cost weights changed (mixed-initiative control, thesis 4.4).

    ``weights`` maps :class:`~common.config.CostWeights` field names to finite values >= 0 (the
    decode contract of ``MissionWeights``).
    """
    changes = {name: float(value) for name, value in weights.items()}
    p = core.params
    return replace(core, params=replace(p, planner=replace(p.planner, weights=replace(p.planner.weights, **changes))))


def with_recovered_map(core: AgentCore, values, map_step: int) -> AgentCore:
    """The core of an agent that joins a run late (or restarts) holding a peer's consolidated
    knowledge map instead of an empty one (DESIGN: the ``map`` queryable, late join / recovery).

    With the map of step ``k - 1`` adopted before its first step ``k``, the agent consolidates
    the same footprints as its peers from then on: with no loss its map is bit-identical to
    theirs. ``agent.receive.map_usable`` decides first that the snapshot is of our region and
    grid (its values are finite and non-negative by the decode contract).

    Parameters
    ----------
    values : array_like, shape (ny, nx)
        Knowledge on the core's grid (float32 on the grid, as the peer holds it).
    map_step : int
        Last step whose footprints the map holds.

    Raises
    ------
    ValueError
        When the core has stepped: only a new agent adopts a peer's map.
    """
    if core.step >= 0:
        raise ValueError(f"agent {core.agent_id!r} is at step {core.step}: only a new agent adopts a peer's map")
    km = core.knowledge
    # the adopted map holds every footprint of its steps: none may be added again
    held = {s: ALL_SENDERS for s in range(int(map_step) - HELD_WINDOW_STEPS + 1, int(map_step) + 1) if s >= 0}
    return replace(core, knowledge=KnowledgeMap(region=km.region, grid=km.grid,
                                                values=np.ascontiguousarray(values, dtype=knowledge.DTYPE),
                                                step=int(map_step)), held=held)


# --------------------------------------------------------------------------- the step


def _consolidate(core: AgentCore, kmap: KnowledgeMap, footprints: list[Footprint], k: int
                 ) -> tuple[KnowledgeMap, dict, list[Footprint], int, int, int]:
    """Advance the map to ``k - 1`` with the footprints of the steps it does not hold yet, and
    add those of steps it holds but never had, exactly (``knowledge.add_late``).

    Returns the map, the new held record (step -> senders whose footprint of that step the
    map holds, the last ``HELD_WINDOW_STEPS`` steps), the footprints it applied, and the counts
    of footprints skipped as too old, duplicates, and added late.
    """
    held = core.held
    too_old = dup = 0
    by_key: dict[tuple[int, str], Footprint] = {}
    late: dict[tuple[int, str], Footprint] = {}
    oldest = k - HELD_WINDOW_STEPS
    for fp in footprints:
        key = fp.order_key
        if fp.step > kmap.step:
            if key in by_key:
                dup += 1
            else:
                by_key[key] = fp
        elif fp.step < oldest:
            too_old += 1
        else:
            have = held.get(fp.step, frozenset())
            if have is ALL_SENDERS or fp.sender in have or key in late:
                dup += 1
            else:
                late[key] = fp
    cfg = core.params.knowledge
    ordered = sorted(by_key.items())
    for s in sorted({key[0] for key in by_key}):
        kmap = knowledge.advance(kmap, [fp for key, fp in ordered if key[0] == s], cfg, s)
    if k - 1 > kmap.step:
        kmap = knowledge.advance(kmap, [], cfg, k - 1)
    if late:
        kmap = knowledge.add_late(kmap, late.values(), cfg)
    new_held = {s: senders for s, senders in held.items() if s >= oldest}
    # the senders added per step, in first-seen order, then one union per step (not one per footprint)
    added: dict[int, list[str]] = {}
    for s, sender in list(by_key) + list(late):
        added.setdefault(s, []).append(sender)
    for s, senders in added.items():
        have = new_held.get(s, frozenset())
        if have is not ALL_SENDERS:
            new_held[s] = have.union(senders)
    return kmap, new_held, list(by_key.values()) + list(late.values()), too_old, dup, len(late)


def _peer_list(core: AgentCore, peers: dict[str, PeerRecord], k: int) -> list[Peer]:
    """``(state at k, waypoint, half width)`` of every remembered peer, sorted by id.

    A record of step ``s`` is predicted ``k - s`` steps with zero input (its input is not shared).
    """
    p = core.params
    ids = sorted(peers)
    if not ids:
        return []
    states = np.array([peers[i].state for i in ids])
    ages = [k - peers[i].step for i in ids]
    if min(ages) == max(ages):
        # the usual case, every record of the last step: one prediction of all rows
        states = controller.predict_states(states, int(ages[0]), p.dt_s, p.limits.walls, p.limits.bounds_m)
    else:
        ages = np.array(ages)
        for age in np.unique(ages):
            on = ages == age
            states[on] = controller.predict_states(states[on], int(age), p.dt_s, p.limits.walls, p.limits.bounds_m)
    return [Peer(states[n], peers[i].waypoint_m, peers[i].half_width_m) for n, i in enumerate(ids)]


def core_step(core: AgentCore, sense: Sense, peer_shares: Sequence[Share], workspace: Workspace | None = None
              ) -> tuple[AgentCore, StepOutput]:
    """One step ``k = sense.header.step`` of the agent (see the module docstring for the order).

    Parameters
    ----------
    core : AgentCore
    sense : Sense
        The world's sensing of step ``k`` for this agent, ``k`` after ``core.step``
        (``agent.receive.take_sense`` decides).
    peer_shares : sequence of Share
        The peers' shares to apply (``agent.receive.consume``: normally those of step ``k - 1``,
        sorted by ``(step, sender)``, never our own).
    workspace : Workspace, optional
        The planner's scratch memory for this grid (:func:`new_workspace`), owned by the caller
        and reused between steps; None allocates one for this call. Results are the same.

    Returns
    -------
    (AgentCore, StepOutput)
    """
    k = int(sense.header.step)
    p = core.params
    roster = set(sense.roster)
    # early shares wait for their step
    now: list[Share] = []
    deferred: list[Share] = []
    for sh in sorted(list(core.deferred) + list(peer_shares), key=lambda s: (s.header.step, s.header.sender)):
        (deferred if sh.header.step >= k else now).append(sh)
    dropped = core.deferred_dropped + max(0, len(deferred) - MAX_DEFERRED)
    deferred = deferred[:MAX_DEFERRED]

    # 1. knowledge: footprints of k - 1 (own and peers'), older ones only if not consolidated
    footprints = [sh.footprint for sh in now]
    if core.own_footprint is not None:
        footprints.append(core.own_footprint)
    footprints.extend(fp for sh in now for fp in sh.extra_footprints)
    kmap, held, applied, late, dup, repaired = _consolidate(core, core.knowledge, footprints, k)
    log = _footprint_log(core, applied, k)
    extra, held_masks = _repair_outputs(core, log, held, now, k)

    # 2. tracking: peers' detections (k - 1), predict to k, own detections (k), fuse estimates
    dt = p.dt_s
    bounds = core.knowledge.grid.bounds_m
    bank, trk = core.tracks, core.tracker
    if p.camera.identities:
        # identities known: one filter per target id (agent.tracking.kalman)
        bank = tracking.update(bank, [d for sh in now for d in sh.detections], p.tracking, dt, bounds_m=bounds)
        bank = tracking.predict_to(bank, k, p.tracking, dt, bounds_m=bounds)
        bank = tracking.update(bank, sense.detections, p.tracking, dt, bounds_m=bounds)
        nis = bank.nis
        bank = tracking.fuse(bank, [sh.tracks for sh in now], p.tracking, dt, bounds_m=bounds)
        targets = [Target(t.x, t.P) for _, t in sorted(bank.tracks.items())]
        table = tracking.estimates(bank)
    else:
        # no identities: association, M-of-N, track-to-track association (agent.tracking.tracker)
        trk, nis = tracker.step(trk, k, sense.footprint, sense.detections,
                                [(sh.footprint, sh.detections) for sh in now],
                                [(sh.header.sender, sh.tracks) for sh in now], p.tracking, p.camera, dt, bounds)
        targets = tracker.targets(trk)
        table = tracker.estimates(trk)

    # 3. peers: newest record per peer, forget the silent and the gone
    peers = dict(core.peers)
    for sh in now:
        rec = peers.get(sh.header.sender)
        if rec is None or sh.header.step > rec.step:
            hx, hy = sh.footprint.half_width_m
            peers[sh.header.sender] = build(PeerRecord, step=int(sh.header.step), state=sh.state,
                                                     waypoint_m=sh.waypoint_m, half_width_m=(float(hx), float(hy)),
                                                     u_mps2=sh.u_mps2)
    # the planner forgets a silent peer; with lost_link = "hold" the safety layer never does
    peers = {pid: r for pid, r in peers.items()
             if (p.lost_link == separation.LOST_LINK_HOLD or k - r.step <= PEER_MEMORY_STEPS)
             and (not roster or pid in roster)}

    # the newest proximity report of each vehicle (the safety layer's, never the planner's)
    near = core.proximity
    if sense.proximity:
        near = dict(near)
        for rep in sense.proximity:
            if rep.vehicle not in near or rep.step > near[rep.vehicle].step:
                near[rep.vehicle] = rep

    # 4. plan on the consolidated map
    state = np.asarray(sense.state, dtype=float)
    result = controller.plan(Own(state, p.limits, core.last_u_mps2), _peer_list(core, _remembered(peers, k), k), targets,
                             Maps(kmap.values, core.base, core.route), p.planner, workspace=workspace)
    # mission achievement (4.2, eq. 4.10): mean C_global = mean K + mean C_targets
    achievement = float(np.sum(kmap.values, dtype=np.float64)) / kmap.values.size + result.targets_mean

    # 5. the safety layer between the controller's input and the command
    first = k if core.first_step < 0 else core.first_step
    safe = _safe_input(core, result.u_mps2, state, peers, near, roster, k, first)
    out = StepOutput(region=kmap.region, footprint=sense.footprint, detections=tuple(sense.detections),
                     tracks=table, waypoint_m=result.waypoint_m, u_mps2=safe.u_mps2,
                     map_step=kmap.step, map_digest=knowledge.digest(kmap),
                     map_summary=knowledge.summary(kmap, SUMMARY_BLOCKS), mission_achievement=achievement,
                     u_nominal_mps2=result.u_mps2, safety_flags=safe.flags, extra_footprints=extra,
                     held=held_masks, nis=nis)
    new = evolve(core, knowledge=kmap, tracks=bank, tracker=trk, waypoint_m=result.waypoint_m,
                          last_u_mps2=safe.u_mps2, state=state, step=k, own_footprint=sense.footprint, peers=peers,
                          deferred=tuple(deferred),
                          late_footprints=core.late_footprints + late, deferred_dropped=dropped,
                          duplicate_footprints=core.duplicate_footprints + dup, first_step=first, held=held,
                          repaired_footprints=core.repaired_footprints + repaired, footprint_log=log,
                          proximity=near)
    return new, out


def _footprint_log(core: AgentCore, applied: Sequence[Footprint], k: int) -> dict:
    """The footprint log after step ``k``'s consolidation: every applied footprint with
    ``comm.repair``, our own with ``comm.retransmit_steps``, none otherwise."""
    p = core.params
    if not p.repair and p.retransmit_steps <= 0:
        return {}
    oldest = k - HELD_WINDOW_STEPS
    log = {s: by for s, by in core.footprint_log.items() if s >= oldest}
    for fp in applied:
        if p.repair or fp.sender == p.agent_id:
            if fp.step not in log or log[fp.step] is core.footprint_log.get(fp.step):
                log[fp.step] = dict(log.get(fp.step, {}))
            log[fp.step][fp.sender] = fp
    return log


def _repair_outputs(core: AgentCore, log: dict, held: dict, now: Sequence[Share], k: int
                    ) -> tuple[tuple[Footprint, ...], tuple[tuple[str, int], ...]]:
    """What this step's share carries again, and its held masks.

    - Retransmission: our own footprints of steps ``k - retransmit_steps .. k - 1``.
    - Repair (anti-entropy): each peer's share of ``k - 1`` says, per team member, which
      footprints of the window its map holds; we carry the ones we hold and it lacks (oldest
      first, at most ``MAX_REPAIR_FOOTPRINTS``, only of steps it can still take). Pushing them
      in the share instead of fetching them from a queryable keeps lockstep deterministic
      (they travel, and are lost, exactly as shares are) and costs no round trip.
    """
    p = core.params
    me = p.agent_id
    extra: dict[tuple[int, str], Footprint] = {}
    for s in range(max(0, k - p.retransmit_steps), k):
        fp = log.get(s, {}).get(me)
        if fp is not None:
            extra[fp.order_key] = fp
    masks: tuple[tuple[str, int], ...] = ()
    if p.repair:
        team = sorted({me, *dict(p.peer_max_speed_mps)})
        base = k - HELD_WINDOW_STEPS
        bits = {a: 0 for a in team}
        for s, senders in held.items():
            if base <= s < k:
                for a in (team if senders is ALL_SENDERS else senders):
                    if a in bits:
                        bits[a] |= 1 << (s - base)
        masks = tuple((a, bits[a]) for a in team)
        wanted: dict[tuple[int, str], Footprint] = {}
        for sh in now:
            peer_base = sh.header.step - HELD_WINDOW_STEPS
            theirs = dict(sh.held)
            # steps the peer held a mask for, that it can still take when our share arrives
            for s in range(max(peer_base, k - HELD_WINDOW_STEPS + 1), sh.header.step):
                for sender, fp in log.get(s, {}).items():
                    if sender != sh.header.sender and not (theirs.get(sender, 0) >> (s - peer_base)) & 1:
                        wanted.setdefault(fp.order_key, fp)
        for key in sorted(wanted)[:MAX_REPAIR_FOOTPRINTS]:
            extra.setdefault(key, wanted[key])
    return tuple(extra[key] for key in sorted(extra)), masks


def peer_contingencies(core: AgentCore, peers: Mapping[str, PeerRecord], k: int) -> safety.PeerSet:
    """What the safety layer knows of each remembered peer at step ``k``, sorted by id.

    A record of step ``s`` holds the peer's state and commanded input, so its state of step
    ``s + 1`` is known exactly: eq. 3.10 and the peer's speed bound, the truth's step
    (``common.motion.step_batch``) inside the region (the layer keeps every vehicle off the
    walls), batched over the peers. From then on it may have gone ``v_max (k - s - 1) dt`` anywhere.
    """
    if not peers:
        return safety.PeerSet((), np.zeros((0, 4)), np.zeros(0))
    p = core.params
    dt = p.dt_s
    ids = sorted(peers)
    recs = [peers[i] for i in ids]
    x = np.array([r.state for r in recs], dtype=float)
    u = np.array([r.u_mps2 for r in recs], dtype=float)
    speeds = dict(p.peer_max_speed_mps)
    vmax = np.array([speeds.get(i, p.limits.max_speed_mps) for i in ids])
    # x_{s+1} = F x_s + B u_s (3.10), then the speed bound
    nxt = step_batch(x, u, dt, vmax)
    ages = np.array([k - r.step - 1 for r in recs])
    grown = vmax * np.maximum(ages, 0) * dt
    return safety.PeerSet(tuple(ids), nxt, grown)


def _remembered(peers: Mapping[str, PeerRecord], k: int) -> dict:
    """The peers the planner knows of: heard from within ``PEER_MEMORY_STEPS`` steps."""
    if all(k - r.step <= PEER_MEMORY_STEPS for r in peers.values()):
        return peers
    return {pid: r for pid, r in peers.items() if k - r.step <= PEER_MEMORY_STEPS}


def _safe_input(core: AgentCore, u_nominal: np.ndarray, state: np.ndarray, peers: Mapping[str, PeerRecord],
                near: Mapping, roster: set, k: int, first: int) -> safety.SafeInput:
    if core.safety is None:
        return safety.SafeInput(u_nominal)
    p = core.params
    sound = p.lost_link == separation.LOST_LINK_HOLD
    near = {pid: rep for pid, rep in near.items() if pid != p.agent_id} if sound else {}
    # a roster peer never heard from holds us (set operations: the team may be large): for
    # the first steps, or with lost_link = "hold" while it stays unheard (it may be anywhere);
    # a proximity report says where it is
    unheard = not (roster - {p.agent_id}) <= (peers.keys() | near.keys() if near else peers.keys())
    hold = unheard and (sound or k - first < safety.UNHEARD_HOLD_STEPS)
    contingencies = peer_contingencies(core, peers, k)
    lines = None
    reach = separation.EMPTY
    speeds = dict(p.peer_max_speed_mps)
    if sound and len(contingencies):
        contingencies, reach = separation.split_peers(contingencies, {pid: r.step for pid, r in peers.items()}, k,
                                                      p.lost_link_after_steps, speeds, p.limits, p.dt_s)
    if near:
        # a silent or unheard peer (or a vehicle without an agent): the smaller of its discs
        sensed = separation.proximity_reach(near, k, p.proximity.position_bound_m, p.proximity.velocity_bound_mps,
                                            speeds, p.limits, p.dt_s)
        reach = separation.tightest(reach, sensed, skip=frozenset(contingencies.agent_ids))
    if len(reach):
        lines = separation.reach_lines(state, reach, p.limits, p.dt_s, p.separation_m)
    return safety.filter_input(u_nominal, state, p.agent_id, contingencies, core.safety, p.limits, p.dt_s,
                               p.separation_m, hold=hold, reach_lines=lines)


def share_of(out: StepOutput, header: Header, state: np.ndarray, stats: LinkStats = LinkStats()) -> Share:
    """The ``Share`` an agent publishes for a step: what :func:`core_step` output, our sensed
    ``state`` (shape (4,)) and our receive path's cumulative ``stats``."""
    return Share(header=header, region=out.region, state=state, waypoint_m=out.waypoint_m,
                 footprint=out.footprint, detections=out.detections, tracks=out.tracks, map_step=out.map_step,
                 map_digest=out.map_digest, map_summary=out.map_summary,
                 mission_achievement=out.mission_achievement, stats=stats, u_mps2=out.u_mps2,
                 extra_footprints=out.extra_footprints, held=out.held, nis=out.nis)


def cmd_of(out: StepOutput, header: Header) -> Cmd:
    """The ``Cmd`` an agent sends the world for a step: the input (after the safety layer), the
    waypoint of its plan, and what the layer did (the controller's input when it changed it)."""
    nominal = out.u_nominal_mps2 if out.safety_flags else None
    return Cmd(header=header, u_mps2=out.u_mps2, waypoint_m=out.waypoint_m, u_nominal_mps2=nominal,
               safety=int(out.safety_flags))


def cost_terms_of(core: AgentCore) -> dict[str, np.ndarray]:
    """The cost terms of the agent's current situation, for plots and map queries.

    Unweighted terms ``base, region, targets, agents, waypoints, deviation`` plus ``local``
    (``C_local``, eq. 4.14) and ``global`` (``C_global``, eq. 4.10), each ``(ny, nx)`` float64,
    computed in float64 (``agent.control.controller.cost_terms``) from the consolidated map, the
    tracks, the own state and the remembered peers at the core's step.
    """
    p = core.params
    grid = core.knowledge.grid
    state = core.state if core.step >= 0 else np.array([*grid.center_m, 0.0, 0.0])
    k = max(core.step, 0)
    if p.camera.identities:
        targets = [Target(t.x, t.P) for _, t in sorted(core.tracks.tracks.items())]
    else:
        targets = tracker.targets(core.tracker)
    terms = controller.cost_terms(Own(state, p.limits, core.last_u_mps2), _peer_list(core, _remembered(core.peers, k), k), targets,
                                  Maps(core.knowledge.values, core.base, core.route), p.planner)
    terms["local"] = controller.local_cost(terms, p.planner.weights)
    terms["global"] = terms["region"] + terms["targets"]
    return terms
