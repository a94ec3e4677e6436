"""Per-step metrics and a run summary from a decoded recording.

A record is ``(t_recv_s, key, message, n_bytes)``: the recorder's receive time, the
Zenoh key, the decoded message (``common.messages``; ``None`` when it did not decode)
and the payload size. Everything here depends on message content and step only, never
on the receive time or on the order of the records: the same records in any order give
identical rows and summary, bit for bit. (The receive time is used only to choose between
two records of the same kind, sender and step with equal payload sizes, which a healthy
recording never holds.)

Choices, stated once:

* **Team estimate.** For each target at step ``k`` the team estimate is, among all the
  track estimates in the agents' shares of step ``k``, the one with the smallest position
  covariance trace ``tr(P[:2, :2])`` (ties: latest ``last_detection_step``, then sender
  id). An estimate older than ``k`` is first brought to ``k`` with the motion model
  (``x <- F^n x``, ``P <- F^n P F^n' + Q_n``, ``Q`` from ``scenario.tracking``), so the
  smallest trace is also the freshest. OSPA, GOSPA and ``rmse_m`` compare the team
  estimates with the true target positions of step ``k``.
* **NEES** is a filter-consistency check, so it is taken over *every* agent's estimates
  (each brought to step ``k``) that have a true target at ``k``:
  ``e' P^-1 e`` with ``e = x_hat - x_true`` (4 states). The summary's 95 % band for the
  mean of ``N`` samples is ``chi2.ppf([0.025, 0.975], 4 N) / N`` (samples treated as
  independent, as in Bar-Shalom's consistency tests).
* **Map divergence** at a step: mean over pairs of agents that shared that step of
  ``mean|S_a - S_b| / max(mean S_a, mean S_b, eps)`` of their map summaries; NaN with
  fewer than two agents (pairs of different summary shapes are skipped).
* **Per agent step**: traffic rates divide by the live agent-steps (sum of the roster
  sizes over the recorded truth steps; ``agents * steps`` when no truth was recorded).
  ``messages.sent`` counts the share and cmd records; ``bytes_per_agent_step`` their bytes.
* **Summary totals**: ``near_misses`` and ``nfz_violations`` count (step, pair) and
  (step, agent) events; ``missed_deadlines`` sums ``Truth.silent`` over steps.
* Undefined values are NaN in rows (an empty CSV cell) and ``null`` in the summary.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from scipy.stats import chi2

from common.config import Scenario
from common.grid import Grid, points_in_polygon
from common.messages import Cmd, FaultChange, MissionWeights, Sense, Share, Truth
from common.motion import process_noise, transition
from experiments.ospa import DEFAULT_C_M, DEFAULT_P, gospa, ospa

_EPS = 1e-12
NEES_DOF = 4

_NAT = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key putting ``uav_2`` before ``uav_10``."""
    return tuple(int(part) if i % 2 else part for i, part in enumerate(_NAT.split(str(name))))


@dataclass(frozen=True)
class StepRow:
    """The metrics of one step (every field a CSV-friendly scalar but ``mission_achievement``)."""

    step: int
    t_s: float
    coverage: float
    mission_achievement_team: float
    mission_achievement: dict[str, float]  # by agent id, NaN when that agent did not share
    n_tracked: int
    ospa: float
    gospa: float
    gospa_loc: float
    gospa_missed: float
    gospa_false: float
    rmse_m: float
    nees_mean: float
    map_divergence: float
    messages: int
    bytes: int
    near_misses: int
    nfz_violations: int
    silent: int
    roster_size: int

    def to_dict(self) -> dict[str, Any]:
        """Flat row: ``mission_achievement_<id>`` columns right after the team's."""
        out: dict[str, Any] = {"step": self.step, "t_s": self.t_s, "coverage": self.coverage,
                               "mission_achievement_team": self.mission_achievement_team}
        for a in sorted(self.mission_achievement, key=natural_key):
            out[f"mission_achievement_{a}"] = self.mission_achievement[a]
        for name in ("n_tracked", "ospa", "gospa", "gospa_loc", "gospa_missed", "gospa_false",
                     "rmse_m", "nees_mean", "map_divergence", "messages", "bytes", "near_misses",
                     "nfz_violations", "silent", "roster_size"):
            out[name] = getattr(self, name)
        return out


@dataclass
class Analysis:
    """Everything computed from a recording; plots draw from the arrays.

    Attributes
    ----------
    steps : ndarray, shape (S,)
    agent_ids, target_ids : sorted ids
    agent_pos_m : ndarray, shape (S, A, 2), true agent positions (NaN where absent)
    target_pos_m : ndarray, shape (S, T, 2), true target positions (NaN where absent)
    team_state : ndarray, shape (S, T, 4), team estimates (NaN where none)
    team_cov : ndarray, shape (S, T, 4, 4)
    seen : ndarray of bool, shape (ny, nx), cells ever inside a true footprint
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
    rows: list[StepRow] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- collection


def _pick(old, new):
    """Deterministic choice between two records of one (kind, sender, step)."""
    if old is None:
        return new
    return new if (new[3], new[0]) > (old[3], old[0]) else old


@dataclass
class _Collected:
    truths: dict[int, tuple] = field(default_factory=dict)              # step -> record
    shares: dict[int, dict[str, tuple]] = field(default_factory=dict)   # step -> sender -> record
    msg_count: dict[int, int] = field(default_factory=dict)
    msg_bytes: dict[int, int] = field(default_factory=dict)
    first_detection: dict[int, int] = field(default_factory=dict)       # target -> step
    sent: int = 0
    sent_bytes: int = 0
    share_bytes: int = 0
    undecodable: int = 0
    total: int = 0
    changes: list = field(default_factory=list)                         # operator's, in arrival order


def _collect(records: Iterable[Sequence]) -> _Collected:
    col = _Collected()
    for index, rec in enumerate(records):
        if not isinstance(rec, (tuple, list)) or len(rec) != 4:
            raise ValueError(f"record {index} must be (t_recv_s, key, message, n_bytes), got {rec!r:.80}")
        t_recv, _key, msg, n_bytes = rec
        rec = (float(t_recv), str(_key), msg, int(n_bytes))
        col.total += 1
        if msg is None:
            col.undecodable += 1
            continue
        header = getattr(msg, "header", None)
        if header is not None:
            k = int(header.step)
            col.msg_count[k] = col.msg_count.get(k, 0) + 1
            col.msg_bytes[k] = col.msg_bytes.get(k, 0) + rec[3]
        if isinstance(msg, Truth):
            k = int(msg.header.step)
            col.truths[k] = _pick(col.truths.get(k), rec)
        elif isinstance(msg, Share):
            k, sender = int(msg.header.step), str(msg.header.sender)
            by = col.shares.setdefault(k, {})
            by[sender] = _pick(by.get(sender), rec)
            col.sent += 1
            col.sent_bytes += rec[3]
            col.share_bytes += rec[3]
        elif isinstance(msg, Cmd):
            col.sent += 1
            col.sent_bytes += rec[3]
        elif isinstance(msg, FaultChange):
            col.changes.append({"step": int(msg.header.step), "sender": str(msg.header.sender), "kind": "faults",
                                "loss": msg.loss, "links": dict(sorted(msg.links.items()))})
        elif isinstance(msg, MissionWeights):
            col.changes.append({"step": int(msg.header.step), "sender": str(msg.header.sender), "kind": "weights",
                                "weights": dict(sorted(msg.weights.items()))})
        if isinstance(msg, (Share, Sense)):
            for det in msg.detections:
                tid = int(det.target_id)
                s = int(det.step)
                if tid not in col.first_detection or s < col.first_detection[tid]:
                    col.first_detection[tid] = s
    return col


# --------------------------------------------------------------------------- helpers


def _finite_mean(values) -> float:
    a = np.asarray(list(values), dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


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


class _Propagator:
    """``F^n`` and ``Q_n`` of the motion model for stale estimates, cached by ``n``."""

    def __init__(self, dt_s: float, accel_sigma_mps2: float):
        self.f, _ = transition(dt_s)
        self.q = process_noise(dt_s, accel_sigma_mps2)
        self.cache: dict[int, tuple[np.ndarray, np.ndarray]] = {0: (np.eye(4), np.zeros((4, 4)))}

    def matrices(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        if n not in self.cache:
            fp, qp = self.matrices(n - 1)
            # x_n = F x_{n-1}: F^n = F F^{n-1}, Q_n = F Q_{n-1} F' + Q
            self.cache[n] = (self.f @ fp, self.f @ qp @ self.f.T + self.q)
        return self.cache[n]

    def to_step(self, state: np.ndarray, cov: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        if n <= 0:
            return state, cov
        fn, qn = self.matrices(n)
        # x_k = F^n x, P_k = F^n P F^n' + Q_n
        return fn @ state, fn @ cov @ fn.T + qn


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


# --------------------------------------------------------------------------- analysis


def analyse_records(records: Iterable[Sequence], scenario: Scenario, c_m: float = DEFAULT_C_M,
                    p: float = DEFAULT_P) -> Analysis:
    """Rows, summary and trajectory arrays of a recording (see the module docstring)."""
    col = _collect(records)
    grid = scenario.region().to_grid()
    dt_s = scenario.dt_s
    prop = _Propagator(dt_s, scenario.tracking.accel_sigma_mps2)

    steps = sorted(set(col.truths) | set(col.shares))
    truths = {k: col.truths[k][2] for k in col.truths}
    shares = {k: {a: col.shares[k][a][2] for a in col.shares[k]} for k in col.shares}

    agent_set = set(scenario.agent_ids())
    target_set = set(scenario.target_ids())
    for tr in truths.values():
        agent_set.update(str(a) for a in tr.agent_states)
        target_set.update(int(t) for t in tr.target_states)
    for by in shares.values():
        agent_set.update(by)
        for sh in by.values():
            target_set.update(int(e.target_id) for e in sh.tracks)
    agent_ids = sorted(agent_set, key=natural_key)
    target_ids = sorted(target_set)
    a_index = {a: i for i, a in enumerate(agent_ids)}
    t_index = {t: i for i, t in enumerate(target_ids)}
    n_s, n_a, n_t = len(steps), len(agent_ids), len(target_ids)

    agent_pos = np.full((n_s, n_a, 2), np.nan)
    target_pos = np.full((n_s, n_t, 2), np.nan)
    target_full = np.full((n_s, n_t, 4), np.nan)
    team_state = np.full((n_s, n_t, 4), np.nan)
    team_cov = np.full((n_s, n_t, 4, 4), np.nan)
    tracked = np.zeros((n_s, n_t), dtype=bool)
    seen = np.zeros(grid.shape, dtype=bool)
    n_seen = 0
    coverage = np.zeros(n_s)
    t_s = np.zeros(n_s)
    ma_agent = np.full((n_s, n_a), np.nan)
    divergence = np.full(n_s, np.nan)
    silent = np.zeros(n_s, dtype=int)
    roster = np.zeros(n_s, dtype=int)
    nees_err: list[np.ndarray] = []
    nees_cov: list[np.ndarray] = []
    nees_row: list[int] = []
    lost: list[dict[str, Any]] = []
    rejoined: list[dict[str, Any]] = []
    gone: set[str] = set()   # lost and not back yet

    for si, k in enumerate(steps):
        tr = truths.get(k)
        t_s[si] = float(tr.header.t_s) if tr is not None else k * dt_s
        if tr is not None:
            for a, s in tr.agent_states.items():
                agent_pos[si, a_index[str(a)]] = np.asarray(s, dtype=float)[:2]
            for t, s in tr.target_states.items():
                target_full[si, t_index[int(t)]] = np.asarray(s, dtype=float)[:4]
            for fp in sorted(tr.footprints, key=lambda f: (f.step, f.sender)):
                (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
                rows, cols = grid.window(cx - hx, cx + hx, cy - hy, cy + hy)
                sub = seen[rows, cols]
                n_seen += int(sub.size - np.count_nonzero(sub))
                seen[rows, cols] = True
            silent[si] = len(tr.silent)
            roster[si] = len(tr.roster)
            # back first: an agent lost during step k was still in step k's roster
            back = sorted(gone.intersection(map(str, tr.roster)), key=natural_key)
            rejoined.extend({"agent": a, "step": k} for a in back)
            gone.difference_update(back)
            lost.extend({"agent": str(a), "step": k} for a in sorted(tr.lost, key=natural_key))
            gone.update(str(a) for a in tr.lost)
        coverage[si] = n_seen / seen.size

        by = shares.get(k, {})
        senders = sorted(by, key=natural_key)
        best: dict[int, tuple] = {}
        for a in senders:
            sh = by[a]
            ma_agent[si, a_index[a]] = float(sh.mission_achievement)
            for est in sh.tracks:
                tid = int(est.target_id)
                x, cov = prop.to_step(np.asarray(est.state, dtype=float),
                                      np.asarray(est.covariance, dtype=float), k - int(est.step))
                tracked[si, t_index[tid]] = True
                key = (float(np.trace(cov[:2, :2])), -int(est.last_detection_step), natural_key(a))
                if tid not in best or key < best[tid][0]:
                    best[tid] = (key, x, cov)
                truth = target_full[si, t_index[tid]]
                if np.all(np.isfinite(truth)):
                    nees_err.append(x - truth)
                    nees_cov.append(cov)
                    nees_row.append(si)
        for tid, (_, x, cov) in best.items():
            team_state[si, t_index[tid]] = x
            team_cov[si, t_index[tid]] = cov
        divergence[si] = _divergence([np.asarray(by[a].map_summary, dtype=float) for a in senders])

    target_pos[:] = target_full[:, :, :2]

    # near misses and no-fly zones, all steps at once (NaN positions never count)
    iu = np.triu_indices(n_a, 1)
    with np.errstate(invalid="ignore"):
        sep = np.linalg.norm(agent_pos[:, :, None, :] - agent_pos[:, None, :, :], axis=-1)
        near = (sep[:, iu[0], iu[1]] < scenario.near_miss_m).sum(axis=1) if n_a > 1 else np.zeros(n_s, int)
    inside = np.zeros((n_s, n_a), dtype=bool)
    for zone in scenario.no_fly_zones:
        inside |= points_in_polygon(agent_pos[..., 0], agent_pos[..., 1], np.asarray(zone.vertices_m, float))
    nfz = inside.sum(axis=1)
    finite_sep = sep[:, iu[0], iu[1]][np.isfinite(sep[:, iu[0], iu[1]])] if n_a > 1 else np.zeros(0)

    nees_vals = _nees(np.asarray(nees_err).reshape(-1, 4), np.asarray(nees_cov).reshape(-1, 4, 4))
    nees_rows = np.asarray(nees_row, dtype=int)
    nees_sum = np.bincount(nees_rows, weights=np.nan_to_num(nees_vals), minlength=n_s)
    nees_cnt = np.bincount(nees_rows, weights=np.isfinite(nees_vals).astype(float), minlength=n_s)

    rows: list[StepRow] = []
    sq_err_all: list[np.ndarray] = []
    ospa_v, gospa_v = np.full(n_s, np.nan), np.full((n_s, 4), np.nan)
    for si, k in enumerate(steps):
        have_truth = k in truths
        est_ok = np.all(np.isfinite(team_state[si, :, :2]), axis=1)
        true_ok = np.all(np.isfinite(target_pos[si]), axis=1)
        both = est_ok & true_ok
        sq = np.sum((team_state[si, both, :2] - target_pos[si, both]) ** 2, axis=1)
        sq_err_all.append(sq)
        if have_truth:
            x_true, x_est = target_pos[si, true_ok], team_state[si, est_ok, :2]
            ospa_v[si] = ospa(x_true, x_est, c_m, p)
            g = gospa(x_true, x_est, c_m, p)
            gospa_v[si] = (g.distance, g.localisation, g.missed, g.false)
        ma_row = {a: float(ma_agent[si, i]) for i, a in enumerate(agent_ids)}
        rows.append(StepRow(
            step=int(k), t_s=float(t_s[si]), coverage=float(coverage[si]),
            mission_achievement_team=_finite_mean(ma_agent[si]),
            mission_achievement=ma_row,
            n_tracked=int(tracked[si].sum()),
            ospa=float(ospa_v[si]), gospa=float(gospa_v[si, 0]), gospa_loc=float(gospa_v[si, 1]),
            gospa_missed=float(gospa_v[si, 2]), gospa_false=float(gospa_v[si, 3]),
            rmse_m=float(np.sqrt(sq.mean())) if sq.size else math.nan,
            nees_mean=float(nees_sum[si] / nees_cnt[si]) if nees_cnt[si] else math.nan,
            map_divergence=float(divergence[si]),
            messages=int(col.msg_count.get(k, 0)), bytes=int(col.msg_bytes.get(k, 0)),
            near_misses=int(near[si]), nfz_violations=int(nfz[si]),
            silent=int(silent[si]), roster_size=int(roster[si])))

    # summary
    n_steps = len(steps)
    agent_steps = int(roster.sum()) if truths else scenario.agents.count * n_steps
    last_share: dict[str, Share] = {}
    for k in sorted(shares):
        for a, sh in shares[k].items():
            last_share[a] = sh
    link = {"delivered": 0, "dropped": 0, "malformed": 0, "late": 0}
    for a in sorted(last_share, key=natural_key):
        for name in link:
            link[name] += int(getattr(last_share[a].stats, name))
    sq_all = np.concatenate(sq_err_all) if sq_err_all else np.zeros(0)
    finite_nees = nees_vals[np.isfinite(nees_vals)]
    n_nees = int(finite_nees.size)
    band = ([float(chi2.ppf(0.025, NEES_DOF * n_nees) / n_nees),
             float(chi2.ppf(0.975, NEES_DOF * n_nees) / n_nees)] if n_nees else None)
    nees_mean = float(finite_nees.mean()) if n_nees else math.nan
    k0 = steps[0] if steps else 0

    def per_step(v: float) -> float:
        return v / agent_steps if agent_steps else math.nan

    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "agents": scenario.agents.count,
        "agent_ids": agent_ids,
        "targets": scenario.targets.count,
        "steps": n_steps,
        "seed": scenario.seed,
        "loss": scenario.comm.loss,
        "coverage_final": float(coverage[-1]) if n_steps else math.nan,
        "mission_achievement_mean": _finite_mean(r.mission_achievement_team for r in rows),
        "targets_detected": sorted(col.first_detection),
        "time_to_first_detection_s": {
            str(t): ((col.first_detection[t] - k0) * dt_s if t in col.first_detection else None)
            for t in target_ids},
        "fraction_tracked": {str(t): (float(tracked[:, t_index[t]].mean()) if n_steps else math.nan)
                             for t in target_ids},
        "tracking_rmse_m": float(np.sqrt(sq_all.mean())) if sq_all.size else math.nan,
        "ospa_mean": _finite_mean(ospa_v),
        "gospa_mean": _finite_mean(gospa_v[:, 0]),
        "gospa_loc_mean": _finite_mean(gospa_v[:, 1]),
        "gospa_missed_mean": _finite_mean(gospa_v[:, 2]),
        "gospa_false_mean": _finite_mean(gospa_v[:, 3]),
        "ospa_c_m": float(c_m),
        "ospa_p": float(p),
        "nees_mean": nees_mean,
        "nees_samples": n_nees,
        "nees_dof": NEES_DOF,
        "nees_band_95": band,
        "nees_inside_band": (bool(band[0] <= nees_mean <= band[1]) if band else None),
        "map_divergence_mean": _finite_mean(divergence),
        "map_divergence_final": float(divergence[-1]) if n_steps else math.nan,
        "messages": {"sent": col.sent, **link},
        "records": col.total,
        "undecodable_records": col.undecodable,
        "agent_steps": agent_steps,
        "messages_per_agent_step": per_step(col.sent),
        "bytes_per_agent_step": per_step(col.sent_bytes),
        "share_bytes_per_agent_step": per_step(col.share_bytes),
        "near_misses": int(near.sum()),
        "min_separation_m": float(finite_sep.min()) if finite_sep.size else math.nan,
        "nfz_violations": int(nfz.sum()),
        "missed_deadlines": int(silent.sum()),
        "lost_agents": lost,
        "rejoined_agents": rejoined,
        # fault and weight changes sent during the run, at the step they asked for (an agent
        # that received one later applies it at its next step: see its log)
        "operator_changes": col.changes,
        "map_digests": {a: str(last_share[a].map_digest) for a in sorted(last_share, key=natural_key)},
    }
    return Analysis(grid=grid, steps=np.asarray(steps, dtype=int), agent_ids=agent_ids,
                    target_ids=target_ids, agent_pos_m=agent_pos, target_pos_m=target_pos,
                    team_state=team_state, team_cov=team_cov, seen=seen, rows=rows,
                    summary=_json_value(summary))


def compute_metrics(records: Iterable[Sequence], scenario: Scenario, c_m: float = DEFAULT_C_M,
                    p: float = DEFAULT_P) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-step rows (flat dicts, see :class:`StepRow`) and the JSON-friendly run summary.

    Parameters
    ----------
    records : iterable of ``(t_recv_s, key, message, n_bytes)``
    scenario : the run's resolved scenario
    c_m, p : OSPA/GOSPA cut-off (m) and order, stated in the summary
    """
    an = analyse_records(records, scenario, c_m, p)
    return [r.to_dict() for r in an.rows], an.summary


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
