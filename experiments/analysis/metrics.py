"""Per-step metrics and a run summary from a decoded recording.

A record is ``(t_recv_s, key, message, n_bytes)``: the recorder's receive time, the
Zenoh key, the decoded message (``common.messages``; ``None`` when it did not decode)
and the payload size. Everything here depends on message content and step only, never
on the receive time or on the order of the records: the same records in any order give
identical rows and summary, bit for bit. (The receive time is used only to choose between
two records of the same kind, sender and step with equal payload sizes, which a healthy
recording never holds.)

How it is built: one collection pass (:func:`collect`) reads the records once into a
:class:`Timeline` (per-step truths and shares, true positions, every track estimate
brought to its step, the team estimate); then each **reporter** of :data:`REPORTERS`, a
small named function of the timeline, gives its per-step columns and summary fields (a
:class:`Report`); :func:`analyse_records` combines them into one :class:`Analysis`, from
which the summary, ``metrics.csv`` and the plots are all made.

Choices, stated once:

* **Team estimate.** For each target at step ``k`` the team estimate is, among all the
  track estimates in the agents' shares of step ``k``, the one with the smallest position
  covariance trace ``tr(P[:2, :2])`` (ties: latest ``last_detection_step``, then sender
  id). An estimate older than ``k`` is first brought to ``k`` with the motion model
  (``common.motion.propagation``, ``Q`` from ``scenario.tracking``), so the smallest trace
  is also the freshest. OSPA, GOSPA and ``rmse_m`` compare the team estimates with the
  true target positions of step ``k``.
  An estimate's prediction is the agents' own (``common.motion.predict_reflected``: the
  targets' walls step by step). With camera identities a track's target id is the true
  target's; without (``agents.camera.identities = false``) a track id is its agent's own, and
  a track is some target's estimate only through the assignment below: the team estimate of
  a target is then the smallest-trace track assigned to it.
* **Assignment.** At each step with a truth, each agent's share is compared with the
  targets present then: the GOSPA assignment (alpha = 2, cut-off ``c``, order ``p``; fields
  ``gospa_c_m``, ``gospa_p``, ``gospa_alpha``) pairs tracks and targets closer than ``c``.
  From it: ``false_tracks`` per step, the agents' tracks assigned to no target (summed over
  agents); ``missed_targets``, the present targets no agent's share holds a track assigned
  to; ``gospa_agent_mean``, the mean over agents of each one's GOSPA; the time to the first
  track of a target (``time_to_first_track_s``), from its first step in the truth to the first
  step some share holds a track assigned to it (without identities a share holds confirmed
  tracks only).
* **Times to a first detection or track** are censored: a target never detected (tracked) by
  the run's end is counted (``targets_undetected_count``, ``time_to_first_detection_censored``;
  ``time_to_first_track_censored``), and ``time_to_first_detection_mean_s`` and
  ``time_to_first_track_mean_s`` are the means over the targets that were (NaN for none).
  A target's time runs from its first step in the truth (a scheduled target's appearance).
* **Identity switches.** Per agent, the track id assigned to each target at each step it
  shared. A switch is counted at step ``k`` for (agent, target) when the target is assigned
  at ``k`` and at the agent's previous assessed step, to different track ids. A step where the
  target is assigned to none of the agent's tracks breaks the chain (a lost and re-made
  track is a fragmentation, not a switch). ``identity_switches`` per step over the agents,
  in total and ``identity_switches_by_agent``.
* **NEES** is a filter-consistency check, so it is taken over *every* agent's estimates
  (each brought to step ``k``) that have a true target at ``k`` (with identities, its id's,
  however far; without, its assigned one's):
  ``e' P^-1 e`` with ``e = x_hat - x_true`` (4 states). The summary's 95 % band for the
  mean of ``N`` samples is ``chi2.ppf([0.025, 0.975], 4 N) / N`` (samples treated as
  independent, as in Bar-Shalom's consistency tests).
* **NIS** likewise from the agents' ``Share.nis`` (each own detection their filters
  applied, 2 dof): ``nis_mean``, its band ``chi2.ppf([0.025, 0.975], 2 N) / N``.
  The monitor's verdicts ``nees_consistency`` and ``nis_consistency``
  (:func:`filter_consistency`): ``"over-confident"`` above the band flags a mismatched
  filter (NIS needs no truth), ``"pessimistic"`` below, ``"consistent"`` inside.
* **Cameras** (the truth's ``detection_truth``): ``detection_probability_measured`` = the
  detections of real targets (distinct per footprint) over the present targets inside the
  footprints' rectangles; ``false_alarms`` (per step and total), ``false_alarms_per_footprint``.
* **Map divergence** at a step: mean over pairs of agents that shared that step of
  ``mean|S_a - S_b| / max(mean S_a, mean S_b, eps)`` of their map summaries; NaN with
  fewer than two agents (pairs of different summary shapes are skipped).
* **Per agent step**: traffic rates divide by the live agent-steps (sum of the roster
  sizes over the recorded truth steps; ``agents * steps`` when no truth was recorded).
  ``messages.sent`` counts the share and cmd records; ``bytes_per_agent_step`` their bytes.
* **Separation** (true positions): ``near_misses`` counts (step, pair) events closer than
  ``safety.separation_m`` (stated as ``separation_m``); ``min_separation_m`` is the least
  distance between two agents over the run, ``min_separation_pair`` and
  ``min_separation_step`` where it was first seen (pairs in id order); the per-step column
  ``min_separation_m`` is NaN at a step with fewer than two agents.
* **Safety layer** (the agents' Cmds): ``safety_interventions`` counts the (step, agent)
  commands whose input the layer changed, ``safety_interventions_by_agent`` per agent and
  ``safety_interventions_by_kind`` per flag of ``common.messages.SafetyFlags`` (``zone``,
  ``separation``, ``escape``, ``relaxed``, ``lost_link``: braking for a silent peer's reach,
  ``trapped``: inside a zone with no way out in the region; a command may carry several); the per-step column
  ``safety_interventions`` is the number of agents whose input was changed.
* **No-fly zones** (true positions, even-odd rule): ``nfz_steps`` counts (step, agent)
  events inside a zone, ``nfz_steps_by_agent`` the same per agent; the per-step column
  ``nfz_agents`` is the number of agents inside a zone.
* **Summary totals**: ``missed_deadlines`` sums ``Truth.silent`` over steps.
* **Exactness**: a run is ``exact`` when it is the one its seed defines: no agent was
  waited for in vain (``Truth.silent``) or left the roster, no agent missed a peer share it
  expected (``late``), no node's edge dropped something that may have been real and mattered
  (:func:`judge_drops`: an eviction from a known sender's queue, an operator change refused
  for a step already begun), no process was killed or restarted, and it ran in lockstep.
  ``inexact_reasons`` names what and where (see :func:`report_exactness`). Outside traffic
  dropped without changing anything (oversized, malformed, refused, stale, evicted from the
  queue of unknown senders) is ``interference``: ``{"dropped": n, "by_reason": {counter: n},
  "by_node": {node: n}}``, each message also in ``edges``.
* Undefined values are NaN in rows (an empty CSV cell) and ``null`` in the summary.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from common.config import Scenario
from common.edges import UNKNOWN, NodeEdges
from common.grid import Grid, points_in_polygon
from common.messages import Cmd, FaultChange, MissionWeights, SafetyFlags, Sense, Share, Truth
from common.motion import predict_reflected
from common.stats import chi2_ppf
from experiments.analysis.ospa import DEFAULT_C_M, DEFAULT_P, gospa, gospa_assignment, ospa

_EPS = 1e-12
NEES_DOF = 4
NIS_DOF = 2
GOSPA_ALPHA = 2

_NAT = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key putting ``uav_2`` before ``uav_10``."""
    return tuple(int(part) if i % 2 else part for i, part in enumerate(_NAT.split(str(name))))


# --------------------------------------------------------------------------- collection


def _pick(old, new):
    """Deterministic choice between two records of one (kind, sender, step)."""
    if old is None:
        return new
    return new if (new[3], new[0]) > (old[3], old[0]) else old


@dataclass
class _Counts:
    truths: dict[int, tuple] = field(default_factory=dict)              # step -> record
    shares: dict[int, dict[str, tuple]] = field(default_factory=dict)   # step -> sender -> record
    cmds: dict[int, dict[str, tuple]] = field(default_factory=dict)     # step -> sender -> record
    msg_count: dict[int, int] = field(default_factory=dict)
    msg_bytes: dict[int, int] = field(default_factory=dict)
    first_detection: dict[int, int] = field(default_factory=dict)       # target -> step
    sent: int = 0
    sent_bytes: int = 0
    share_bytes: int = 0
    undecodable: int = 0
    total: int = 0
    changes: list = field(default_factory=list)                         # operator's, in arrival order
    edges: dict[str, NodeEdges] = field(default_factory=dict)            # node -> its fullest edges record


def _count_edges(col: _Counts, msg: NodeEdges) -> None:
    """Keep a node's fullest edges record (its counters are cumulative: the last it sent)."""
    old = col.edges.get(msg.node)
    if old is None or (msg.total(), json.dumps(msg.edges, sort_keys=True)) > (
            old.total(), json.dumps(old.edges, sort_keys=True)):
        col.edges[msg.node] = msg


def _count_truth(col: _Counts, msg: Truth, rec: tuple) -> None:
    k = int(msg.header.step)
    col.truths[k] = _pick(col.truths.get(k), rec)


def _count_sent(col: _Counts, by_step: dict[int, dict[str, tuple]], msg: Share | Cmd, rec: tuple) -> None:
    """An agent's share or cmd: kept by step and sender, counted as sent."""
    k, sender = int(msg.header.step), str(msg.header.sender)
    by = by_step.setdefault(k, {})
    by[sender] = _pick(by.get(sender), rec)
    col.sent += 1
    col.sent_bytes += rec[3]


def _count_share(col: _Counts, msg: Share, rec: tuple) -> None:
    _count_sent(col, col.shares, msg, rec)
    col.share_bytes += rec[3]


def _count_cmd(col: _Counts, msg: Cmd, rec: tuple) -> None:
    _count_sent(col, col.cmds, msg, rec)


def _count_faults(col: _Counts, msg: FaultChange, rec: tuple) -> None:
    change = {"step": int(msg.header.step), "sender": str(msg.header.sender), "kind": "faults",
              "loss": msg.loss, "links": dict(sorted(msg.links.items()))}
    # the other link models' fields, when the change touched them
    if msg.params:
        change["params"] = dict(sorted(msg.params.items()))
    if msg.link_params:
        change["link_params"] = {k: dict(sorted(v.items())) for k, v in sorted(msg.link_params.items())}
    if msg.partition is not None:
        change["partition"] = [list(g) for g in msg.partition]
    col.changes.append(change)


def _count_weights(col: _Counts, msg: MissionWeights, rec: tuple) -> None:
    col.changes.append({"step": int(msg.header.step), "sender": str(msg.header.sender), "kind": "weights",
                        "weights": dict(sorted(msg.weights.items()))})


# what the collection pass keeps of each kind of message, by its type
_COUNTERS: dict[type, Callable[[_Counts, Any, tuple], None]] = {
    Truth: _count_truth, Share: _count_share, Cmd: _count_cmd, FaultChange: _count_faults,
    MissionWeights: _count_weights}


def _count_first_detections(col: _Counts, msg: Any) -> None:
    """The earliest step each target was detected at, by anyone."""
    # a detection without identity (or a false alarm) is some target's only by the truth's
    # detection_truth; with identities both say the same
    seen = []
    if isinstance(msg, (Share, Sense)):
        seen = [(int(d.target_id), int(d.step)) for d in msg.detections]
    elif isinstance(msg, Truth):
        seen = [(int(t), int(msg.header.step)) for ids in msg.detection_truth.values() for t in ids]
    for tid, s in seen:
        if tid >= 0 and (tid not in col.first_detection or s < col.first_detection[tid]):
            col.first_detection[tid] = s


def _count(records: Iterable[Sequence]) -> _Counts:
    """Every record once, kept by kind (:data:`_COUNTERS`), sender and step, with the traffic
    per step and the first detections."""
    col = _Counts()
    for index, rec in enumerate(records):
        if not isinstance(rec, (tuple, list)) or len(rec) != 4:
            raise ValueError(f"record {index} must be (t_recv_s, key, message, n_bytes), got {rec!r:.80}")
        t_recv, _key, msg, n_bytes = rec
        rec = (float(t_recv), str(_key), msg, int(n_bytes))
        if isinstance(msg, NodeEdges):  # counters only, no traffic of the run
            _count_edges(col, msg)
            continue
        col.total += 1
        if msg is None:
            col.undecodable += 1
            continue
        header = getattr(msg, "header", None)
        if header is not None:
            k = int(header.step)
            col.msg_count[k] = col.msg_count.get(k, 0) + 1
            col.msg_bytes[k] = col.msg_bytes.get(k, 0) + rec[3]
        counter = _COUNTERS.get(type(msg))
        if counter is not None:
            counter(col, msg, rec)
        _count_first_detections(col, msg)
    return col


@dataclass
class Timeline:
    """A recording read once, in step order: what every reporter reads.

    Attributes
    ----------
    steps : list of int, the recorded steps (S of them), ascending
    truths : step -> Truth; shares : step -> sender -> Share (one each)
    last_share : sender -> its share of the latest step
    agent_ids, target_ids : sorted ids (A and T of them); a_index, t_index : id -> column
    t_s : ndarray, shape (S,), the truth's sim time (``step * dt_s`` without a truth)
    agent_pos_m : ndarray, shape (S, A, 2), true agent positions (NaN where absent)
    target_state : ndarray, shape (S, T, 4), true target states (NaN where absent)
    identities : whether the cameras gave target identities (``agents.camera.identities``)
    est_row, est_target : ndarray of int, shape (N,), step row and target column of every
        track estimate in the shares (in step, sender, track order); the column is the track's
        target id's with identities, else its assigned target's, -1 for none
    est_agent, est_track : ndarray of int, shape (N,), the estimate's agent column and track id
    est_assigned : ndarray of int, shape (N,), the true target id the estimate's share was
        assigned to at its step (GOSPA assignment within ``c``), -1 for none
    est_x, est_cov : ndarray, shapes (N, 4), (N, 4, 4), each estimate brought to its step
    agent_gospa : ndarray, shape (S, A, 4), each agent's GOSPA (distance, localisation,
        missed, false) of its share's tracks against the truth (NaN without either)
    agent_counts : ndarray of int, shape (S, A, 3), the (assigned, missed, false) counts of it
    team_state, team_cov : ndarray, shapes (S, T, 4), (S, T, 4, 4), team estimates (NaN where none)
    tracked : ndarray of bool, shape (S, T), some agent had an estimate of the target
    """

    scenario: Scenario
    grid: Grid
    timing: Mapping[str, Any] | None
    c_m: float
    p: float
    counts: _Counts
    steps: list[int]
    truths: dict[int, Truth]
    shares: dict[int, dict[str, Share]]
    last_share: dict[str, Share]
    agent_ids: list[str]
    target_ids: list[int]
    a_index: dict[str, int]
    t_index: dict[int, int]
    t_s: np.ndarray
    agent_pos_m: np.ndarray
    target_state: np.ndarray
    identities: bool
    est_row: np.ndarray
    est_target: np.ndarray
    est_agent: np.ndarray
    est_track: np.ndarray
    est_assigned: np.ndarray
    est_x: np.ndarray
    est_cov: np.ndarray
    agent_gospa: np.ndarray
    agent_counts: np.ndarray
    team_state: np.ndarray
    team_cov: np.ndarray
    tracked: np.ndarray

    @property
    def target_pos_m(self) -> np.ndarray:
        """shape (S, T, 2)"""
        return self.target_state[:, :, :2]


def _identities(scenario: Scenario) -> bool:
    camera = getattr(scenario.agents, "camera", None)
    return bool(getattr(camera, "identities", True))


def _target_bounds(scenario: Scenario) -> tuple[float, float, float, float] | None:
    """The walls the targets bounce off (``world.truth.target_limits``), None without bounce."""
    if str(scenario.targets.walls) != "bounce":
        return None
    return scenario.regions[0].to_grid().bounds_m


def _ids(scenario: Scenario, truths: Mapping[int, Truth], shares: Mapping[int, Mapping[str, Share]],
         identities: bool) -> tuple[list[str], list[int]]:
    """Every agent id (naturally sorted) and target id (sorted) of the scenario and the records."""
    agent_set = set(scenario.agent_ids())
    target_set = set(scenario.target_ids())
    for tr in truths.values():
        agent_set.update(str(a) for a in tr.agent_states)
        target_set.update(int(t) for t in tr.target_states)
    for by in shares.values():
        agent_set.update(by)
        if identities:  # else track ids are the agents' own, no target's
            for sh in by.values():
                target_set.update(sh.tracks.target_ids.tolist())
    return sorted(agent_set, key=natural_key), sorted(target_set)


def _true_states(steps: list[int], truths: Mapping[int, Truth], a_index: Mapping[str, int],
                 t_index: Mapping[int, int], dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The truths as arrays: sim time, shape (S,) (``step * dt_s`` without a truth), agent
    positions, shape (S, A, 2), and target states, shape (S, T, 4) (NaN where absent)."""
    t_s = np.zeros(len(steps))
    agent_pos = np.full((len(steps), len(a_index), 2), np.nan)
    target_state = np.full((len(steps), len(t_index), 4), np.nan)
    for si, k in enumerate(steps):
        tr = truths.get(k)
        t_s[si] = float(tr.header.t_s) if tr is not None else k * dt_s
        if tr is not None:
            for a, s in tr.agent_states.items():
                agent_pos[si, a_index[str(a)]] = np.asarray(s, dtype=float)[:2]
            for t, s in tr.target_states.items():
                target_state[si, t_index[int(t)]] = np.asarray(s, dtype=float)[:4]
    return t_s, agent_pos, target_state


class _Estimates:
    """Every track estimate of the shares brought to its step, and what is made of them
    (the :class:`Timeline` fields of the same names; ``est`` holds the ``est_`` lists)."""

    def __init__(self, n_s: int, n_a: int, n_t: int):
        self.est: dict[str, list] = {name: [] for name in ("row", "target", "agent", "track", "assigned", "x", "cov")}
        self.agent_gospa = np.full((n_s, n_a, 4), np.nan)
        self.agent_counts = np.zeros((n_s, n_a, 3), dtype=int)
        self.team_state = np.full((n_s, n_t, 4), np.nan)
        self.team_cov = np.full((n_s, n_t, 4, 4), np.nan)
        self.tracked = np.zeros((n_s, n_t), dtype=bool)

    def ints(self, name: str) -> np.ndarray:
        return np.asarray(self.est[name], dtype=int)


def _brought_to_step(tab, k: int, dt_s: float, sigma_mps2: float,
                     bounds: tuple[float, float, float, float] | None) -> tuple[np.ndarray, np.ndarray]:
    """A share's track table's estimates brought to step ``k`` by the agents' own prediction:
    states, shape (R, 4), and covariances, shape (R, 4, 4)."""
    if not len(tab.target_ids):
        return np.zeros((0, 4)), np.zeros((0, 4, 4))
    return predict_reflected(tab.states, tab.covariances, k - tab.steps, dt_s, sigma_mps2, bounds)


def _estimates(steps: list[int], truths: Mapping[int, Truth], shares: Mapping[int, Mapping[str, Share]],
               a_index: Mapping[str, int], t_index: Mapping[int, int], target_state: np.ndarray,
               scenario: Scenario, identities: bool, c_m: float, p: float) -> _Estimates:
    """Each share's estimates at its step, assigned to the true targets (GOSPA within ``c_m``),
    and per target the team estimate: the smallest position trace (module docstring)."""
    out = _Estimates(len(steps), len(a_index), len(t_index))
    motion = (scenario.dt_s, scenario.tracking.accel_sigma_mps2, _target_bounds(scenario))
    for si, k in enumerate(steps):
        tr = truths.get(k)
        present = sorted(int(t) for t in tr.target_states) if tr is not None else []
        true_pos = target_state[si, [t_index[t] for t in present], :2] if present else np.zeros((0, 2))
        best: dict[int, tuple] = {}
        by = shares.get(k, {})
        for a in sorted(by, key=natural_key):
            tab = by[a].tracks
            ai = a_index[a]
            xs, covs = _brought_to_step(tab, k, *motion)
            assigned = np.full(len(tab.target_ids), -1, dtype=np.int64)
            if tr is not None:
                g, pairs = gospa_assignment(true_pos, xs[:, :2], c_m, p)
                out.agent_gospa[si, ai] = (g.distance, g.localisation, g.missed, g.false)
                out.agent_counts[si, ai] = (g.n_assigned, g.n_missed, g.n_false)
                assigned[pairs[:, 1]] = np.asarray(present, dtype=np.int64)[pairs[:, 0]]
            for r, (tid, last) in enumerate(zip(tab.target_ids.tolist(), tab.last_detection_steps.tolist())):
                x, cov = xs[r], covs[r]
                if identities:
                    ti = t_index[tid]
                else:
                    ti = t_index[int(assigned[r])] if assigned[r] >= 0 else -1
                if ti >= 0:
                    out.tracked[si, ti] = True
                    key = (float(np.trace(cov[:2, :2])), -last, natural_key(a))
                    if ti not in best or key < best[ti][0]:
                        best[ti] = (key, x, cov)
                for name, v in (("row", si), ("target", ti), ("agent", ai), ("track", tid),
                                ("assigned", int(assigned[r])), ("x", x), ("cov", cov)):
                    out.est[name].append(v)
        for ti, (_, x, cov) in best.items():
            out.team_state[si, ti] = x
            out.team_cov[si, ti] = cov
    return out


def collect(records: Iterable[Sequence], scenario: Scenario, timing: Mapping[str, Any] | None = None,
            c_m: float = DEFAULT_C_M, p: float = DEFAULT_P) -> Timeline:
    """The collection pass: the records once (:func:`_count`), then their ids, the true states
    and the estimates, into a :class:`Timeline`."""
    col = _count(records)
    identities = _identities(scenario)
    steps = sorted(set(col.truths) | set(col.shares))
    truths = {k: col.truths[k][2] for k in col.truths}
    shares = {k: {a: col.shares[k][a][2] for a in col.shares[k]} for k in col.shares}
    agent_ids, target_ids = _ids(scenario, truths, shares, identities)
    a_index = {a: i for i, a in enumerate(agent_ids)}
    t_index = {t: i for i, t in enumerate(target_ids)}
    t_s, agent_pos, target_state = _true_states(steps, truths, a_index, t_index, scenario.dt_s)
    est = _estimates(steps, truths, shares, a_index, t_index, target_state, scenario, identities, c_m, p)
    last_share = {a: sh for k in sorted(shares) for a, sh in shares[k].items()}
    return Timeline(scenario=scenario, grid=scenario.region().to_grid(), timing=timing, c_m=float(c_m),
                    p=float(p), counts=col, steps=steps, truths=truths, shares=shares, last_share=last_share,
                    agent_ids=agent_ids, target_ids=target_ids, a_index=a_index, t_index=t_index, t_s=t_s,
                    agent_pos_m=agent_pos, target_state=target_state, identities=identities,
                    est_row=est.ints("row"), est_target=est.ints("target"), est_agent=est.ints("agent"),
                    est_track=est.ints("track"), est_assigned=est.ints("assigned"),
                    est_x=np.asarray(est.est["x"]).reshape(-1, 4),
                    est_cov=np.asarray(est.est["cov"]).reshape(-1, 4, 4), agent_gospa=est.agent_gospa,
                    agent_counts=est.agent_counts, team_state=est.team_state, team_cov=est.team_cov,
                    tracked=est.tracked)


# --------------------------------------------------------------------------- helpers


def _finite_mean(values) -> float:
    a = np.asarray(list(values), dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


def _last(values: np.ndarray) -> float:
    return float(values[-1]) if len(values) else math.nan


def _json_value(v: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python, recursively."""
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def _nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``e' P^-1 e`` per sample; err shape (N, 4), cov shape (N, 4, 4); NaN where P is singular."""
    if len(err) == 0:
        return np.zeros(0)
    try:
        sol = np.linalg.solve(cov, err[..., None])[..., 0]
        # NEES = e' P^-1 e
        return np.einsum("ni,ni->n", err, sol)
    except np.linalg.LinAlgError:
        out = np.full(len(err), math.nan)
        for i in range(len(err)):
            try:
                out[i] = float(err[i] @ np.linalg.solve(cov[i], err[i]))
            except np.linalg.LinAlgError:
                pass
        return out


def _divergence(summaries: list[np.ndarray]) -> float:
    """Mean over pairs of ``mean|S_a - S_b| / max(mean S_a, mean S_b, eps)``."""
    if len(summaries) < 2:
        return math.nan
    vals = []
    for a in range(len(summaries)):
        for b in range(a + 1, len(summaries)):
            sa, sb = summaries[a], summaries[b]
            if sa.shape != sb.shape:
                continue
            denom = max(float(sa.mean()), float(sb.mean()), _EPS)
            # d_ab = mean|S_a - S_b| / max(mean S_a, mean S_b, eps)
            vals.append(float(np.abs(sa - sb).mean()) / denom)
    return float(np.mean(vals)) if vals else math.nan


def _step_ranges(steps: Iterable[int]) -> str:
    """``[4, 5, 6, 9]`` -> ``"4-6, 9"``."""
    out: list[str] = []
    run: list[int] = []
    for s in sorted(set(int(s) for s in steps)):
        if run and s == run[-1] + 1:
            run.append(s)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [s]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


# --------------------------------------------------------------------------- reporters


@dataclass(frozen=True)
class Report:
    """What one reporter gives: per-step columns (each of length S, in CSV order), summary
    fields, and arrays for the plots."""

    columns: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def report_run(tl: Timeline) -> Report:
    """What was run: scenario, team, seed, loss."""
    sc = tl.scenario
    return Report(summary={"scenario": sc.name, "agents": sc.agents.count, "agent_ids": tl.agent_ids,
                           "targets": sc.targets.count, "steps": len(tl.steps), "seed": sc.seed,
                           "loss": sc.comm.loss})


def report_coverage(tl: Timeline) -> Report:
    """Fraction of the region's cells ever inside a true footprint (``arrays["seen"]``, (ny, nx))."""
    seen = np.zeros(tl.grid.shape, dtype=bool)
    n_seen = 0
    coverage = np.zeros(len(tl.steps))
    for si, k in enumerate(tl.steps):
        tr = tl.truths.get(k)
        if tr is not None:
            for fp in sorted(tr.footprints, key=lambda f: (f.step, f.sender)):
                (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
                rows, cols = tl.grid.window(cx - hx, cx + hx, cy - hy, cy + hy)
                sub = seen[rows, cols]
                n_seen += int(sub.size - np.count_nonzero(sub))
                seen[rows, cols] = True
        coverage[si] = n_seen / seen.size
    return Report(columns={"coverage": coverage}, summary={"coverage_final": _last(coverage)},
                  arrays={"seen": seen})


def report_mission(tl: Timeline) -> Report:
    """Mission achievement (4.2): each agent's shared C_global and the team mean."""
    ma = np.full((len(tl.steps), len(tl.agent_ids)), np.nan)
    for si, k in enumerate(tl.steps):
        for a, sh in tl.shares.get(k, {}).items():
            ma[si, tl.a_index[a]] = float(sh.mission_achievement)
    team = np.array([_finite_mean(row) for row in ma], dtype=float)
    columns = {"mission_achievement_team": team}
    columns.update({f"mission_achievement_{a}": ma[:, i] for i, a in enumerate(tl.agent_ids)})
    return Report(columns=columns, summary={"mission_achievement_mean": _finite_mean(team)})


def _times_to_first(dt_s: float, spans: Mapping[int, tuple[int, int | None]]) -> tuple[dict, float, int]:
    """Time to a first event per target, censored where none came.

    ``spans``: target id -> (its reference step, the step of its first event or None). Returns
    the times (str id -> seconds, None without an event), their mean over the targets that had
    one (NaN for none) and how many had none: their times are censored at the run's end, so they
    are counted, not averaged in as if the event had come then.
    """
    times = {str(t): None if first is None else (first - ref) * dt_s for t, (ref, first) in spans.items()}
    found = [v for v in times.values() if v is not None]
    return times, float(np.mean(found)) if found else math.nan, len(times) - len(found)


def report_detections(tl: Timeline) -> Report:
    """Which targets were detected and how long after their first step in the truth (the run's
    first step for a target no truth holds): ``time_to_first_detection_mean_s`` is the mean over
    the detected targets; a target never detected is censored, counted in
    ``targets_undetected_count`` and ``time_to_first_detection_censored``, not in the mean."""
    first = tl.counts.first_detection
    k0 = tl.steps[0] if tl.steps else 0
    present = np.all(np.isfinite(tl.target_state[:, :, :2]), axis=2)
    spans: dict[int, tuple[int, int | None]] = {}
    for t in tl.target_ids:
        seen = np.flatnonzero(present[:, tl.t_index[t]])
        # a target of the scenario that no truth ever held (not there yet) is not missed
        if seen.size or t in first or not tl.truths:
            ref = tl.steps[int(seen[0])] if seen.size else k0
            spans[t] = (min(ref, first.get(t, ref)), first.get(t))
    times, mean_s, censored = _times_to_first(tl.scenario.dt_s, spans)
    return Report(summary={
        "targets_detected": sorted(first), "targets_detected_count": len(spans) - censored,
        "targets_undetected_count": censored, "time_to_first_detection_s": times,
        "time_to_first_detection_mean_s": mean_s, "time_to_first_detection_censored": censored})


def report_tracking(tl: Timeline) -> Report:
    """Team estimate against truth: tracked count, OSPA, GOSPA (and its parts), RMSE."""
    n_s = len(tl.steps)
    target_pos = tl.target_pos_m
    sq_err_all: list[np.ndarray] = []
    rmse = np.full(n_s, np.nan)
    ospa_v, gospa_v = np.full(n_s, np.nan), np.full((n_s, 4), np.nan)
    for si, k in enumerate(tl.steps):
        est_ok = np.all(np.isfinite(tl.team_state[si, :, :2]), axis=1)
        true_ok = np.all(np.isfinite(target_pos[si]), axis=1)
        both = est_ok & true_ok
        sq = np.sum((tl.team_state[si, both, :2] - target_pos[si, both]) ** 2, axis=1)
        sq_err_all.append(sq)
        if sq.size:
            rmse[si] = float(np.sqrt(sq.mean()))
        if k in tl.truths:
            x_true, x_est = target_pos[si, true_ok], tl.team_state[si, est_ok, :2]
            ospa_v[si] = ospa(x_true, x_est, tl.c_m, tl.p)
            g = gospa(x_true, x_est, tl.c_m, tl.p)
            gospa_v[si] = (g.distance, g.localisation, g.missed, g.false)
    sq_all = np.concatenate(sq_err_all) if sq_err_all else np.zeros(0)
    columns = {"n_tracked": tl.tracked.sum(axis=1).astype(int), "ospa": ospa_v, "gospa": gospa_v[:, 0],
               "gospa_loc": gospa_v[:, 1], "gospa_missed": gospa_v[:, 2], "gospa_false": gospa_v[:, 3],
               "rmse_m": rmse}
    return Report(columns=columns, summary={
        "fraction_tracked": {str(t): (float(tl.tracked[:, tl.t_index[t]].mean()) if n_s else math.nan)
                             for t in tl.target_ids},
        "tracking_rmse_m": float(np.sqrt(sq_all.mean())) if sq_all.size else math.nan,
        "ospa_mean": _finite_mean(ospa_v), "gospa_mean": _finite_mean(gospa_v[:, 0]),
        "gospa_loc_mean": _finite_mean(gospa_v[:, 1]), "gospa_missed_mean": _finite_mean(gospa_v[:, 2]),
        "gospa_false_mean": _finite_mean(gospa_v[:, 3]), "ospa_c_m": tl.c_m, "ospa_p": tl.p,
        "gospa_c_m": tl.c_m, "gospa_p": tl.p, "gospa_alpha": GOSPA_ALPHA})


def report_nees(tl: Timeline) -> Report:
    """Filter consistency of every agent's estimates with a true target (module docstring)."""
    n_s = len(tl.steps)
    of = tl.est_target >= 0
    truth = tl.target_state[tl.est_row[of], tl.est_target[of]] if of.any() else np.zeros((0, 4))
    ok = np.all(np.isfinite(truth), axis=1)
    vals = _nees(tl.est_x[of][ok] - truth[ok], tl.est_cov[of][ok])
    rows = tl.est_row[of][ok]
    nees_sum = np.bincount(rows, weights=np.nan_to_num(vals), minlength=n_s)
    nees_cnt = np.bincount(rows, weights=np.isfinite(vals).astype(float), minlength=n_s)
    per_step = np.array([nees_sum[si] / nees_cnt[si] if nees_cnt[si] else math.nan for si in range(n_s)],
                        dtype=float)
    finite = vals[np.isfinite(vals)]
    n = int(finite.size)
    band = _band(n, NEES_DOF)
    mean = float(finite.mean()) if n else math.nan
    return Report(columns={"nees_mean": per_step}, summary={
        "nees_mean": mean, "nees_samples": n, "nees_dof": NEES_DOF, "nees_band_95": band,
        "nees_inside_band": (bool(band[0] <= mean <= band[1]) if band else None),
        "nees_consistency": filter_consistency(mean, band)})


def _band(n: int, dof: int) -> list[float] | None:
    """The 95 % band of the mean of ``n`` chi-square samples of ``dof`` degrees of freedom:
    ``chi2.ppf([0.025, 0.975], dof n) / n`` (samples treated as independent;
    :func:`common.stats.chi2_ppf`, which does not import scipy.stats, whose import would be a
    large part of every run's summary)."""
    if not n:
        return None
    return [chi2_ppf(0.025, dof * n) / n, chi2_ppf(0.975, dof * n) / n]


def filter_consistency(mean: float, band: Sequence[float] | None) -> str | None:
    """The monitor's verdict on a mean NEES or NIS and its 95 % band: ``"over-confident"``
    above it (the filter's covariance smaller than its errors: a mismatched model, e.g. too
    little process noise), ``"pessimistic"`` below it, else ``"consistent"``; None without
    samples."""
    if band is None or not math.isfinite(mean):
        return None
    if mean > band[1]:
        return "over-confident"
    return "pessimistic" if mean < band[0] else "consistent"


def report_nis(tl: Timeline) -> Report:
    """Filter consistency from the agents' own innovations: the NIS of every own detection
    their filters applied (``Share.nis``, 2 dof), per step the mean over the agents' values,
    over the run the mean and its 95 % band (as NEES's)."""
    n_s = len(tl.steps)
    per_step = np.full(n_s, np.nan)
    samples: list[float] = []
    for si, k in enumerate(tl.steps):
        vals = [float(v) for a in sorted(tl.shares.get(k, {}), key=natural_key)
                for v in getattr(tl.shares[k][a], "nis", ())]
        vals = [v for v in vals if math.isfinite(v)]
        if vals:
            per_step[si] = float(np.mean(vals))
        samples.extend(vals)
    n = len(samples)
    band = _band(n, NIS_DOF)
    mean = float(np.mean(samples)) if n else math.nan
    return Report(columns={"nis_mean": per_step}, summary={
        "nis_mean": mean, "nis_samples": n, "nis_dof": NIS_DOF, "nis_band_95": band,
        "nis_inside_band": (bool(band[0] <= mean <= band[1]) if band else None),
        "nis_consistency": filter_consistency(mean, band)})


def _switches(tl: Timeline) -> tuple[np.ndarray, dict[str, int]]:
    """Track-identity switches (module docstring): per step over the agents, and per agent."""
    n_s = len(tl.steps)
    per_step = np.zeros(n_s, dtype=int)
    by_agent = {a: 0 for a in tl.agent_ids}
    # per agent: target id -> the track id assigned to it at the agent's previous assessed step
    prev: dict[int, dict[int, int]] = {}
    starts: dict[tuple[int, int], list[int]] = {}   # (step row, agent column) -> estimate rows
    for i, (si, ai) in enumerate(zip(tl.est_row.tolist(), tl.est_agent.tolist())):
        starts.setdefault((si, ai), []).append(i)
    for si, k in enumerate(tl.steps):
        if k not in tl.truths:
            continue
        for a in sorted(tl.shares.get(k, {}), key=natural_key):
            ai = tl.a_index[a]
            cur = {int(tl.est_assigned[i]): int(tl.est_track[i]) for i in starts.get((si, ai), ())
                   if tl.est_assigned[i] >= 0}
            before = prev.get(ai, {})
            n = sum(1 for t, track in cur.items() if t in before and before[t] != track)
            per_step[si] += n
            by_agent[a] = by_agent.get(a, 0) + n
            prev[ai] = cur
    return per_step, {a: by_agent[a] for a in sorted(by_agent, key=natural_key)}


def report_assignment(tl: Timeline) -> Report:
    """Each agent's tracks against the truth through the GOSPA assignment within ``c``
    (module docstring): false tracks, missed targets, identity switches, each agent's GOSPA
    and the time to the first track of each target."""
    n_s = len(tl.steps)
    assessed = np.array([k in tl.truths for k in tl.steps], dtype=bool)
    false_tracks = tl.agent_counts[:, :, 2].sum(axis=1)
    # a target is missed at a step when no agent's share holds a track assigned to it
    held = np.zeros((n_s, len(tl.target_ids)), dtype=bool)
    hit = tl.est_assigned >= 0
    held[tl.est_row[hit], [tl.t_index[int(t)] for t in tl.est_assigned[hit]]] = True
    present = np.all(np.isfinite(tl.target_state[:, :, :2]), axis=2)
    missed = (present & ~held).sum(axis=1)
    switches, by_agent = _switches(tl)
    agent_mean = np.array([_finite_mean(row) for row in tl.agent_gospa[:, :, 0]], dtype=float)
    # time to the first track: from the target's first step in the truth to the first step an
    # agent's share holds a track assigned to it; never tracked is censored (counted, not averaged)
    spans: dict[int, tuple[int, int | None]] = {}
    for t in tl.target_ids:
        ti = tl.t_index[t]
        seen = np.flatnonzero(present[:, ti])
        if seen.size:
            got = np.flatnonzero(held[:, ti])
            spans[t] = (tl.steps[int(seen[0])], tl.steps[int(got[0])] if got.size else None)
    first_track, track_mean_s, track_censored = _times_to_first(tl.scenario.dt_s, spans)
    false_col = np.where(assessed, false_tracks, 0)
    return Report(columns={"false_tracks": false_col, "missed_targets": np.where(assessed, missed, 0),
                           "identity_switches": switches, "gospa_agent_mean": agent_mean}, summary={
        "false_tracks_mean": float(false_col[assessed].mean()) if assessed.any() else math.nan,
        "missed_targets_mean": float(missed[assessed].mean()) if assessed.any() else math.nan,
        "identity_switches": int(switches.sum()), "identity_switches_by_agent": by_agent,
        "gospa_agent_mean": _finite_mean(agent_mean),
        "time_to_first_track_s": first_track, "time_to_first_track_mean_s": track_mean_s,
        "time_to_first_track_censored": track_censored})


def _in_footprint(pos: np.ndarray, fp) -> np.ndarray:
    """Which of the points (n, 2) lie in the footprint's rectangle (edges included)."""
    (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
    return (np.abs(pos[:, 0] - cx) <= hx) & (np.abs(pos[:, 1] - cy) <= hy)


def report_camera(tl: Timeline) -> Report:
    """What the cameras did, from the truth's ``detection_truth``: the measured probability of
    detection (detections of real targets over the targets inside the footprints, summed
    over agents and steps) and the false alarms, per step and per footprint. Null without
    ``detection_truth`` in the recording."""
    n_s = len(tl.steps)
    false_alarms = np.full(n_s, np.nan)
    in_view = hits = footprints = 0
    any_truth = False
    for si, k in enumerate(tl.steps):
        tr = tl.truths.get(k)
        truth_of = getattr(tr, "detection_truth", None) if tr is not None else None
        if not truth_of:
            continue
        any_truth = True
        false_alarms[si] = 0
        pos = np.array([np.asarray(s, dtype=float)[:2] for _, s in sorted(tr.target_states.items())]).reshape(-1, 2)
        for fp in tr.footprints:
            footprints += 1
            in_view += int(_in_footprint(pos, fp).sum())
            ids = truth_of.get(fp.sender, ())
            hits += len({int(t) for t in ids if int(t) >= 0})
            false_alarms[si] += sum(1 for t in ids if int(t) < 0)
    if not any_truth:
        return Report(columns={"false_alarms": false_alarms}, summary={
            "detection_probability_measured": None, "targets_in_view": None, "detections_of_targets": None,
            "false_alarms": None, "false_alarms_per_footprint": None})
    total = int(np.nansum(false_alarms))
    return Report(columns={"false_alarms": false_alarms}, summary={
        "detection_probability_measured": hits / in_view if in_view else math.nan,
        "targets_in_view": in_view, "detections_of_targets": hits, "false_alarms": total,
        "false_alarms_per_footprint": total / footprints if footprints else math.nan})


def report_maps(tl: Timeline) -> Report:
    """Map divergence between the agents' shared map summaries; each agent's last map digest."""
    div = np.full(len(tl.steps), np.nan)
    for si, k in enumerate(tl.steps):
        by = tl.shares.get(k, {})
        div[si] = _divergence([np.asarray(by[a].map_summary, dtype=float) for a in sorted(by, key=natural_key)])
    return Report(columns={"map_divergence": div}, summary={
        "map_divergence_mean": _finite_mean(div), "map_divergence_final": _last(div),
        "map_digests": {a: str(tl.last_share[a].map_digest) for a in sorted(tl.last_share, key=natural_key)}})


def _agent_steps(tl: Timeline) -> int:
    if tl.truths:
        return int(sum(len(tl.truths[k].roster) for k in tl.steps if k in tl.truths))
    return tl.scenario.agents.count * len(tl.steps)


def report_traffic(tl: Timeline) -> Report:
    """Messages and bytes per step, per agent step, and the agents' link counters."""
    col = tl.counts
    link = {"delivered": 0, "dropped": 0, "malformed": 0, "late": 0}
    for a in sorted(tl.last_share, key=natural_key):
        for name in link:
            link[name] += int(getattr(tl.last_share[a].stats, name))
    agent_steps = _agent_steps(tl)

    def per_step(v: float) -> float:
        return v / agent_steps if agent_steps else math.nan

    return Report(columns={"messages": np.array([col.msg_count.get(k, 0) for k in tl.steps], dtype=int),
                           "bytes": np.array([col.msg_bytes.get(k, 0) for k in tl.steps], dtype=int)},
                  summary={"messages": {"sent": col.sent, **link}, "records": col.total,
                           "undecodable_records": col.undecodable, "agent_steps": agent_steps,
                           "messages_per_agent_step": per_step(col.sent),
                           "bytes_per_agent_step": per_step(col.sent_bytes),
                           "share_bytes_per_agent_step": per_step(col.share_bytes)})


def report_separation(tl: Timeline) -> Report:
    """Separation of the true agent positions (module docstring): per step the least distance
    between two agents and the pairs closer than ``safety.separation_m``; over the run the
    least distance, its pair and step, and the near-miss total."""
    pos = tl.agent_pos_m
    n_s, n_a = pos.shape[:2]
    limit_m = tl.scenario.safety.separation_m
    least = np.full(n_s, np.nan)
    near = np.zeros(n_s, dtype=int)
    summary: dict[str, Any] = {"separation_m": limit_m, "near_misses": 0, "min_separation_m": math.nan,
                               "min_separation_pair": None, "min_separation_step": None}
    if n_a < 2:
        return Report(columns={"near_misses": near, "min_separation_m": least}, summary=summary)
    ia, ib = np.triu_indices(n_a, 1)
    best = (math.inf, -1, -1)   # (distance, step row, pair)
    for si in range(n_s):
        # d_ab = |r_a - r_b| over the pairs a < b; an absent agent (NaN) is in no pair
        d = np.hypot(*(pos[si, ia] - pos[si, ib]).T)
        ok = np.isfinite(d)
        if not ok.any():
            continue
        near[si] = int((d[ok] < limit_m).sum())
        pair = int(np.flatnonzero(ok)[np.argmin(d[ok])])
        least[si] = d[pair]
        if least[si] < best[0]:
            best = (float(least[si]), si, pair)
    summary["near_misses"] = int(near.sum())
    if best[1] >= 0:
        summary.update(min_separation_m=best[0], min_separation_step=int(tl.steps[best[1]]),
                       min_separation_pair=[tl.agent_ids[ia[best[2]]], tl.agent_ids[ib[best[2]]]])
    return Report(columns={"near_misses": near, "min_separation_m": least}, summary=summary)


def report_no_fly(tl: Timeline) -> Report:
    """True agent positions inside a no-fly zone: per step the number of agents inside, over
    the run the agent-steps inside, in total and per agent."""
    pos = tl.agent_pos_m
    inside = np.zeros(pos.shape[:2], dtype=bool)
    for zone in tl.scenario.no_fly_zones:
        # NaN (absent) positions are inside no polygon
        inside |= points_in_polygon(pos[..., 0], pos[..., 1], np.asarray(zone.vertices_m, float))
    per_agent = inside.sum(axis=0)
    return Report(columns={"nfz_agents": inside.sum(axis=1)},
                  summary={"nfz_steps": int(per_agent.sum()),
                           "nfz_steps_by_agent": {a: int(per_agent[tl.a_index[a]]) for a in tl.agent_ids}})


def report_roster(tl: Timeline) -> Report:
    """The world's roster per step: its size, the silent agents, who left and who came back."""
    silent = np.zeros(len(tl.steps), dtype=int)
    roster = np.zeros(len(tl.steps), dtype=int)
    lost: list[dict[str, Any]] = []
    rejoined: list[dict[str, Any]] = []
    gone: set[str] = set()   # lost and not back yet
    for si, k in enumerate(tl.steps):
        tr = tl.truths.get(k)
        if tr is None:
            continue
        silent[si] = len(tr.silent)
        roster[si] = len(tr.roster)
        # back first: an agent lost during step k was still in step k's roster
        back = sorted(gone.intersection(map(str, tr.roster)), key=natural_key)
        rejoined.extend({"agent": a, "step": k} for a in back)
        gone.difference_update(back)
        lost.extend({"agent": str(a), "step": k} for a in sorted(tr.lost, key=natural_key))
        gone.update(str(a) for a in tr.lost)
    return Report(columns={"silent": silent, "roster_size": roster},
                  summary={"missed_deadlines": int(silent.sum()), "lost_agents": lost, "rejoined_agents": rejoined})


def report_operator(tl: Timeline) -> Report:
    """Fault and weight changes sent during the run, at the step they asked for (an agent
    that received one later applies it at its next step: see its log)."""
    return Report(summary={"operator_changes": tl.counts.changes})


def report_edges(tl: Timeline) -> Report:
    """What each node's edges dropped (``common.edges``): ``edges`` = ``{node: {kind: {sender:
    {oversized, evicted, malformed, refused, stale}}}}`` (non-zero counters of the nodes that dropped
    anything: the agents, the world, the recorder, and ``recording``, what the reader refused)
    and ``edges_dropped``, their sum. A node's counters are those of its last record (a killed
    process leaves none; a restarted one's record replaces its first process's)."""
    edges = {n: tl.counts.edges[n] for n in sorted(tl.counts.edges, key=natural_key)}
    return Report(summary={"edges": {n: e.edges for n, e in edges.items() if e.edges},
                           "edges_dropped": sum(e.total() for e in edges.values())})


LAUNCHER_FIELDS = ("wall_s", "steps_per_s", "launch_s", "killed", "restarted", "cpu")


def report_launcher(tl: Timeline) -> Report:
    """The launcher's own figures (its timing record), when it was given."""
    if tl.timing is None:
        return Report()
    defaults = {"killed": [], "restarted": [], "cpu": {}}
    return Report(summary={name: tl.timing.get(name, defaults.get(name)) for name in LAUNCHER_FIELDS})


CONTROL_KINDS = ("mission_weights", "fault_change")  # the codec's kinds of operator changes


def drop_changed_the_run(kind: str, sender: str, counter: str) -> str | None:
    """Why dropping messages of ``kind`` from ``sender`` at an edge (``counter`` of
    ``common.edges.COUNTERS``) may have changed the run, or None when it changed nothing.

    A full queue of a known sender may have pushed out that sender's real messages (a share
    or a Cmd lost so is also seen as a late share or a silent agent; an operator change is
    not); an operator change refused for a step already begun reached some agents in time
    and others not. Everything else dropped was no message of the run: what failed decoding
    or a rule (a sender that is not who the key says, a Sense of a step gone, ...), was over
    its size cap, is a replay or duplicate (``stale``), or was evicted from the queue of
    unknown senders.
    """
    if counter == "evicted" and sender != UNKNOWN:
        return f"{kind} messages queued for {sender} were evicted (a flood may have pushed out real ones)"
    if counter == "refused" and kind in CONTROL_KINDS:
        return f"{kind} changes from {sender} were refused for a step already begun (agents may apply different ones)"
    return None


def judge_drops(edges: Mapping[str, Mapping[str, Mapping[str, Mapping[str, int]]]]) -> tuple[list[str], dict]:
    """Split what the nodes dropped at their edges (``{node: {kind: {sender: {counter: n}}}}``,
    the summary's ``edges``) by :func:`drop_changed_the_run`.

    Returns
    -------
    reasons : list of str
        One per (node, kind, sender, counter) that may have changed the run, with its count.
    interference : dict
        The rest: ``{"dropped": n, "by_reason": {counter: n}, "by_node": {node: n}}``
        (non-zero entries, sorted).
    """
    reasons: list[str] = []
    by_reason: dict[str, int] = {}
    by_node: dict[str, int] = {}
    for node in sorted(edges, key=natural_key):
        for kind in sorted(edges[node]):
            for sender in sorted(edges[node][kind], key=natural_key):
                for counter, n in sorted(edges[node][kind][sender].items()):
                    if n <= 0:
                        continue
                    why = drop_changed_the_run(kind, sender, counter)
                    if why is not None:
                        reasons.append(f"{node}: {n} {why}")
                    else:
                        by_reason[counter] = by_reason.get(counter, 0) + int(n)
                        by_node[node] = by_node.get(node, 0) + int(n)
    return reasons, {"dropped": sum(by_reason.values()), "by_reason": dict(sorted(by_reason.items())),
                     "by_node": by_node}


def report_exactness(tl: Timeline) -> Report:
    """``exact``, ``inexact_reasons`` and ``interference``: was this run the one its seed
    defines, or did timing (or a flood) decide something? From the truths (silent and lost
    agents), each agent's last link counters (``late``: expected peer shares missed), the
    nodes' edge counters (:func:`judge_drops`) and the launcher's record (killed and
    restarted processes, realtime mode; without a record: lockstep, nothing killed).
    Malformed and refused messages, counted in the link counters too, make no run inexact:
    they are in ``interference``.

    The silent and lost entries of an agent whose process was killed are left out: the
    crash already makes the run inexact and is named as such. So are all silent entries of a
    realtime run (nobody waits there, so "silent" only means no cmd had arrived yet).
    """
    timing = tl.timing or {}
    killed = [d for d in timing.get("killed", []) if isinstance(d, Mapping)]
    restarted = [d for d in timing.get("restarted", []) if isinstance(d, Mapping)]
    crashed = {str(d.get("agent")) for d in killed}
    reasons: list[str] = []
    if timing.get("realtime"):
        reasons.append("realtime mode: nobody waits")
    if killed:
        reasons.append("agent processes were killed on purpose (crash study): " + ", ".join(
            f"{d.get('agent')} ({d.get('why', 'killed')}) at step {d.get('step')}" for d in killed))
    if restarted:
        reasons.append("agent processes were restarted: " + ", ".join(
            f"{d.get('agent')} at step {d.get('step')}" for d in restarted))
    silent: dict[str, list[int]] = {}
    lost: list[tuple[str, int]] = []
    for k in tl.steps:
        tr = tl.truths.get(k)
        if tr is None:
            continue
        for a in () if timing.get("realtime") else tr.silent:
            if str(a) not in crashed:
                silent.setdefault(str(a), []).append(k)
        lost.extend((str(a), k) for a in tr.lost if str(a) not in crashed)
    for a in sorted(silent, key=natural_key):
        steps = silent[a]
        reasons.append(f"world gave up waiting for {a}'s cmd at step{'s' if len(steps) > 1 else ''} "
                       f"{_step_ranges(steps)}")
    if lost:
        reasons.append("agents left the roster: " + ", ".join(f"{a} at step {k}" for a, k in lost))
    for a in sorted(tl.last_share, key=natural_key):
        stats = tl.last_share[a].stats
        if stats.late:
            reasons.append(f"{a} missed {int(stats.late)} peer share{'s' if stats.late != 1 else ''} (late)")
    dropped, interference = judge_drops({n: e.edges for n, e in tl.counts.edges.items()})
    reasons += dropped
    return Report(summary={"exact": not reasons, "inexact_reasons": reasons, "interference": interference})


def report_safety(tl: Timeline) -> Report:
    """How often the agents' safety layer changed their input, from their Cmds' flags."""
    kinds = [f for f in SafetyFlags if f.value]
    per_step = np.zeros(len(tl.steps), dtype=int)
    by_agent = {a: 0 for a in tl.agent_ids}
    by_kind = {f.name.lower(): 0 for f in kinds}
    for si, k in enumerate(tl.steps):
        for sender, rec in tl.counts.cmds.get(k, {}).items():
            flags = int(rec[2].safety)
            if not flags:
                continue
            per_step[si] += 1
            by_agent[sender] = by_agent.get(sender, 0) + 1
            for f in kinds:
                by_kind[f.name.lower()] += bool(flags & f.value)
    return Report(columns={"safety_interventions": per_step},
                  summary={"safety_interventions": int(per_step.sum()),
                           "safety_interventions_by_agent": {a: by_agent[a] for a in sorted(by_agent, key=natural_key)},
                           "safety_interventions_by_kind": by_kind})


# the reporters, by name, in the order of their metrics.csv columns
REPORTERS: dict[str, Callable[[Timeline], Report]] = {
    "run": report_run,
    "coverage": report_coverage,
    "mission": report_mission,
    "detections": report_detections,
    "tracking": report_tracking,
    "nees": report_nees,
    "nis": report_nis,
    "assignment": report_assignment,
    "camera": report_camera,
    "maps": report_maps,
    "traffic": report_traffic,
    "separation": report_separation,
    "no_fly": report_no_fly,
    "safety": report_safety,
    "roster": report_roster,
    "operator": report_operator,
    "edges": report_edges,
    "launcher": report_launcher,
    "exactness": report_exactness,
}


# --------------------------------------------------------------------------- analysis


@dataclass
class Analysis:
    """A recording's metrics, computed once: what the summary, the CSV and the plots are made of.

    Attributes
    ----------
    steps : ndarray, shape (S,)
    agent_ids, target_ids : sorted ids
    agent_pos_m : ndarray, shape (S, A, 2), true agent positions (NaN where absent)
    target_pos_m : ndarray, shape (S, T, 2), true target positions (NaN where absent)
    team_state : ndarray, shape (S, T, 4), team estimates (NaN where none)
    team_cov : ndarray, shape (S, T, 4, 4)
    seen : ndarray of bool, shape (ny, nx), cells ever inside a true footprint
    columns : name -> ndarray of shape (S,), the per-step table in CSV order (``step`` and
        ``t_s`` first)
    summary : the JSON-ready run summary
    reports : reporter name -> its :class:`Report`
    c_m, p : the OSPA/GOSPA cut-off and order used
    """

    grid: Grid
    steps: np.ndarray
    agent_ids: list[str]
    target_ids: list[int]
    agent_pos_m: np.ndarray
    target_pos_m: np.ndarray
    team_state: np.ndarray
    team_cov: np.ndarray
    seen: np.ndarray
    columns: dict[str, np.ndarray]
    summary: dict[str, Any]
    reports: dict[str, Report]
    c_m: float
    p: float

    def rows(self) -> list[dict[str, Any]]:
        """The per-step table as flat dicts (Python scalars; NaN where undefined)."""
        names = list(self.columns)
        values = [np.asarray(self.columns[n]).tolist() for n in names]
        return [dict(zip(names, row)) for row in zip(*values)]


def analyse_records(records: Iterable[Sequence], scenario: Scenario, c_m: float = DEFAULT_C_M,
                    p: float = DEFAULT_P, *, timing: Mapping[str, Any] | None = None,
                    reporters: Mapping[str, Callable[[Timeline], Report]] = REPORTERS) -> Analysis:
    """Collect the records once, run every reporter, combine (see the module docstring).

    Parameters
    ----------
    records : iterable of ``(t_recv_s, key, message, n_bytes)``
    scenario : the run's resolved scenario
    c_m, p : OSPA/GOSPA cut-off (m) and order, stated in the summary
    timing : the launcher's timing record (``wall_s``, ``killed``, ``restarted``,
        ``realtime``, ...), or None for records alone
    """
    tl = collect(records, scenario, timing, c_m, p)
    n_s = len(tl.steps)
    columns: dict[str, np.ndarray] = {"step": np.asarray(tl.steps, dtype=int), "t_s": tl.t_s}
    summary: dict[str, Any] = {}
    reports: dict[str, Report] = {}
    for name, reporter in reporters.items():
        rep = reporter(tl)
        for col, values in rep.columns.items():
            if col in columns or len(values) != n_s:
                raise ValueError(f"reporter {name!r}: column {col!r} is a duplicate or not one value per step")
        for key in rep.summary:
            if key in summary:
                raise ValueError(f"reporter {name!r}: summary field {key!r} is already given by another reporter")
        columns.update(rep.columns)
        summary.update(rep.summary)
        reports[name] = rep
    seen = reports["coverage"].arrays["seen"] if "coverage" in reports else np.zeros(tl.grid.shape, dtype=bool)
    return Analysis(grid=tl.grid, steps=columns["step"], agent_ids=tl.agent_ids, target_ids=tl.target_ids,
                    agent_pos_m=tl.agent_pos_m, target_pos_m=tl.target_pos_m, team_state=tl.team_state,
                    team_cov=tl.team_cov, seen=seen, columns=columns, summary=_json_value(summary),
                    reports=reports, c_m=tl.c_m, p=tl.p)


def compute_metrics(records: Iterable[Sequence], scenario: Scenario, c_m: float = DEFAULT_C_M,
                    p: float = DEFAULT_P) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-step rows (flat dicts) and the JSON-friendly run summary of :func:`analyse_records`."""
    an = analyse_records(records, scenario, c_m, p)
    return an.rows(), an.summary


# --------------------------------------------------------------------------- output


def _csv_cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else ""
    return v


def write_rows_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """CSV of dict rows; header = union of keys in order of first appearance; NaN -> empty cell."""
    header: list[str] = []
    known: set[str] = set()
    for r in rows:
        for key in r:
            if key not in known:
                known.add(key)
                header.append(key)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for r in rows:
            w.writerow([_csv_cell(r.get(key)) for key in header])
    return p


def write_metrics_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """The per-step table (``metrics.csv``)."""
    return write_rows_csv(rows, path)


def write_summary(summary: dict[str, Any], path: str | Path) -> Path:
    """The summary as JSON, sorted keys, indent 2, NaN as null."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(_json_value(summary), sort_keys=True, indent=2, allow_nan=False) + "\n",
                 encoding="utf-8")
    return p
