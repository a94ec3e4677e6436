import dataclasses
import json
import math
import random

import numpy as np
import pytest
from scipy.stats import chi2

from common.config import AgentsConfig, NoFlyZone, RegionConfig, SafetyConfig, Scenario, TargetsConfig
from common.messages import (Cmd, Detection, Footprint, Header, LinkStats, Sense, Share, TrackEstimate,
                             TrackTable, Truth)
from experiments.bench.metrics import synthetic_records
from common.edges import UNKNOWN, NodeEdges
from experiments.analysis.metrics import (REPORTERS, LAUNCHER_FIELDS, Report, analyse_records, compute_metrics,
                                          drop_changed_the_run, judge_drops, write_metrics_csv, write_summary)

# 5 x 3 cells of 1 m: x centres 0.5 .. 4.5, y centres 0.5 .. 2.5
TINY = Scenario(
    regions=(RegionConfig(name="main", center_m=(2.5, 1.5), size_m=(5.0, 3.0), grid=(5, 3)),),
    agents=AgentsConfig(count=2), targets=TargetsConfig(count=1), safety=SafetyConfig(separation_m=1.0),
    no_fly_zones=(NoFlyZone("zone", ((3.0, 0.0), (5.0, 0.0), (5.0, 1.0), (3.0, 1.0))),))


def fp(sender, step, center, half):
    return Footprint(sender, step, center, half, 2.0, 0.02)


def truth(k, agents, targets=None, fps=(), silent=(), lost=()):
    states = {a: np.array([x, y, 0.0, 0.0]) for a, (x, y) in agents.items()}
    tstates = {t: np.asarray(s, float) for t, s in (targets or {}).items()}
    roster = tuple(sorted(agents))
    return (0.1 * k, "swarmtrack/t/world/truth",
            Truth(Header("world", k, float(k)), states, tstates, tuple(fps), roster, tuple(silent), tuple(lost)),
            100)


def share(agent, k, tracks=(), summary=None, ma=0.0, stats=LinkStats(), detections=(), digest="d", n_bytes=50):
    summ = np.ones((2, 3)) if summary is None else np.asarray(summary, float)
    f = fp(agent, k, (0.5, 0.5), (0.1, 0.1))
    msg = Share(Header(agent, k, float(k)), "main", np.zeros(4), np.zeros(2), f, tuple(detections),
                TrackTable.of(tracks), k, digest, summ, float(ma), stats)
    return (0.1 * k + 0.01, f"swarmtrack/t/agent/{agent}/share", msg, n_bytes)


def est(tid, step, state, cov=None, last=0):
    return TrackEstimate(tid, step, np.asarray(state, float), np.eye(4) if cov is None else np.asarray(cov, float),
                         last)


def row_at(rows, step):
    return next(r for r in rows if r["step"] == step)


def test_coverage_rises_and_matches_hand_count_on_non_square_grid():
    far = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, far, fps=[fp("uav_0", 0, (1.0, 1.0), (0.6, 0.6))]),          # 2 cols x 2 rows
            truth(1, far, fps=[fp("uav_1", 1, (4.5, 2.5), (0.2, 1.2))]),          # 1 col x 2 rows
            truth(2, far, fps=[fp("uav_0", 2, (1.0, 1.0), (0.6, 0.6))]),          # nothing new
            truth(3, far, fps=[fp("uav_1", 3, (2.5, 0.5), (2.1, 0.1))])]          # 5 cols x 1 row (2 seen)
    rows, summary = compute_metrics(recs, TINY)
    assert [r["coverage"] for r in rows] == [4 / 15, 6 / 15, 6 / 15, 9 / 15]
    assert summary["coverage_final"] == 9 / 15
    an = analyse_records(recs, TINY)
    expected = np.array([[1, 1, 1, 1, 1],
                         [1, 1, 0, 0, 1],
                         [0, 0, 0, 0, 1]], dtype=bool)
    assert an.seen.shape == (3, 5)
    assert np.array_equal(an.seen, expected)


def test_map_divergence_zero_for_identical_and_hand_value_otherwise():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5), "uav_2": (2.5, 2.5)}
    scen = dataclasses.replace(TINY, agents=dataclasses.replace(TINY.agents, count=3))
    same = [truth(0, agents)] + [share(a, 0, summary=np.full((2, 3), 0.3)) for a in agents]
    rows, summary = compute_metrics(same, scen)
    assert rows[0]["map_divergence"] == 0.0
    assert summary["map_divergence_final"] == 0.0
    # pairs (1,1) -> 0, (1,2) -> 1/2, (1,2) -> 1/2: mean 1/3
    diff = [truth(0, agents), share("uav_0", 0, summary=np.ones((2, 3))),
            share("uav_1", 0, summary=np.ones((2, 3))), share("uav_2", 0, summary=2 * np.ones((2, 3)))]
    rows, _ = compute_metrics(diff, scen)
    assert rows[0]["map_divergence"] == pytest.approx(1 / 3, rel=1e-12)
    # a single agent has no pair: undefined
    rows, summary = compute_metrics([truth(0, agents), share("uav_0", 0)], scen)
    assert math.isnan(rows[0]["map_divergence"])
    assert summary["map_divergence_mean"] is None


def test_nees_of_perfect_and_known_estimates():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    target = {0: [1.0, 2.0, 0.5, -0.5]}
    perfect = [truth(0, agents, target), share("uav_0", 0, [est(0, 0, target[0])])]
    rows, summary = compute_metrics(perfect, TINY)
    assert rows[0]["nees_mean"] == 0.0
    assert rows[0]["rmse_m"] == 0.0 and rows[0]["ospa"] == 0.0 and rows[0]["gospa"] == 0.0
    assert summary["nees_samples"] == 1
    # off by 1 m in x with variance 4: NEES 1/4; off by 2 m/s in vx with variance 1: 4
    off = [truth(0, agents, target),
           share("uav_0", 0, [est(0, 0, [2.0, 2.0, 0.5, -0.5], np.diag([4.0, 4.0, 1.0, 1.0]))]),
           share("uav_1", 0, [est(0, 0, [1.0, 2.0, 2.5, -0.5], np.diag([9.0, 9.0, 1.0, 1.0]))])]
    rows, summary = compute_metrics(off, TINY)
    assert rows[0]["nees_mean"] == pytest.approx((0.25 + 4.0) / 2)
    assert summary["nees_samples"] == 2
    lo, hi = chi2.ppf(0.025, 8) / 2, chi2.ppf(0.975, 8) / 2
    assert summary["nees_band_95"] == [pytest.approx(lo), pytest.approx(hi)]
    assert (round(lo, 3), round(hi, 3)) == (1.090, 8.767)  # chi2(8) 2.5 % and 97.5 % points / 2
    assert summary["nees_inside_band"] is True
    # the team estimate is the smaller position covariance (uav_0's): 1 m off
    assert rows[0]["rmse_m"] == pytest.approx(1.0)
    assert rows[0]["ospa"] == pytest.approx(1.0)


def test_stale_estimate_is_brought_to_the_step():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(2, agents, {0: [2.0, 1.0, 1.0, 0.0]}),
            share("uav_0", 2, [est(0, 0, [0.0, 1.0, 1.0, 0.0])])]  # estimate of step 0, moving 1 m/s
    rows, _ = compute_metrics(recs, TINY)
    assert rows[0]["rmse_m"] == pytest.approx(0.0, abs=1e-12)


def test_ospa_with_a_missed_target_and_tracked_counts():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    scen = dataclasses.replace(TINY, targets=dataclasses.replace(TINY.targets, count=2))
    targets = {0: [0.0, 0.0, 0, 0], 1: [10.0, 0.0, 0, 0]}
    recs = [truth(0, agents, targets), share("uav_0", 0, [est(0, 0, [3.0, 4.0, 0, 0])]),
            truth(1, agents, targets), share("uav_1", 1, [est(1, 1, [10.0, 0.0, 0, 0]), est(0, 1, [0, 0, 0, 0])])]
    rows, summary = compute_metrics(recs, scen)
    assert rows[0]["n_tracked"] == 1 and rows[1]["n_tracked"] == 2
    assert rows[0]["ospa"] == pytest.approx(math.sqrt((25 + 100.0 ** 2) / 2))
    assert rows[0]["gospa"] == pytest.approx(math.sqrt(25 + 100.0 ** 2 / 2))
    assert rows[0]["gospa_missed"] == 5000.0 and rows[0]["gospa_false"] == 0.0
    assert rows[0]["gospa_loc"] == pytest.approx(25.0)
    assert rows[1]["ospa"] == 0.0
    assert summary["fraction_tracked"] == {"0": 1.0, "1": 0.5}
    assert summary["tracking_rmse_m"] == pytest.approx(math.sqrt(25 / 3))
    assert summary["ospa_c_m"] == 100.0 and summary["ospa_p"] == 2.0


def test_near_misses_and_no_fly_violations():
    recs = [truth(0, {"uav_0": (1.0, 2.0), "uav_1": (1.5, 2.0)}),      # 0.5 m apart: near miss
            truth(1, {"uav_0": (1.0, 2.0), "uav_1": (2.5, 2.0)}),      # 1.5 m apart
            truth(2, {"uav_0": (4.0, 0.5), "uav_1": (3.5, 0.5)}),      # both in the zone, 0.5 m apart
            truth(3, {"uav_0": (4.0, 1.5), "uav_1": (1.0, 1.0)})]      # just outside the zone
    rows, summary = compute_metrics(recs, TINY)
    assert [r["near_misses"] for r in rows] == [1, 0, 1, 0]
    assert [r["nfz_agents"] for r in rows] == [0, 0, 2, 0]
    assert [r["min_separation_m"] for r in rows] == pytest.approx([0.5, 1.5, 0.5, math.hypot(3.0, 0.5)])
    assert summary["near_misses"] == 2 and summary["nfz_steps"] == 2
    assert summary["nfz_steps_by_agent"] == {"uav_0": 1, "uav_1": 1}
    assert summary["separation_m"] == 1.0
    # two steps share the least distance: the first is reported
    assert summary["min_separation_m"] == pytest.approx(0.5)
    assert (summary["min_separation_step"], summary["min_separation_pair"]) == (0, ["uav_0", "uav_1"])
    assert "nfz_violations" not in summary and "nfz_violations" not in rows[0]


def test_least_separation_names_its_pair_and_step_and_skips_absent_agents():
    sc = dataclasses.replace(TINY, agents=AgentsConfig(count=3))
    recs = [truth(0, {"uav_0": (0.5, 0.5), "uav_1": (2.5, 0.5), "uav_2": (4.5, 2.5)}),
            truth(1, {"uav_0": (0.5, 0.5), "uav_2": (0.5, 1.2)}),                      # uav_1 absent
            truth(2, {"uav_0": (0.5, 0.5)}),                                           # one agent: no pair
            truth(3, {"uav_0": (4.5, 0.5), "uav_1": (3.5, 0.5), "uav_2": (4.5, 0.9)})]  # 3 in the zone
    an = analyse_records(recs, sc)
    col = an.columns["min_separation_m"]
    assert col[:2] == pytest.approx([2.0, 0.7]) and math.isnan(col[2]) and col[3] == pytest.approx(0.4)
    assert an.columns["near_misses"].tolist() == [0, 1, 0, 1]
    assert an.columns["nfz_agents"].tolist() == [0, 0, 0, 3]
    s = an.summary
    assert s["min_separation_m"] == pytest.approx(0.4)
    assert (s["min_separation_step"], s["min_separation_pair"]) == (3, ["uav_0", "uav_2"])
    assert s["near_misses"] == 2
    assert s["nfz_steps"] == 3 and s["nfz_steps_by_agent"] == {"uav_0": 1, "uav_1": 1, "uav_2": 1}
    # the per-step column is an empty cell where there is no pair
    assert an.rows()[2]["min_separation_m"] != an.rows()[2]["min_separation_m"]


def test_one_agent_has_no_separation(tmp_path):
    sc = dataclasses.replace(TINY, agents=AgentsConfig(count=1))
    recs = [truth(k, {"uav_0": (0.5 + k, 0.5)}) for k in range(5)]   # steps 3, 4 inside the zone
    an = analyse_records(recs, sc)
    assert np.isnan(an.columns["min_separation_m"]).all() and an.columns["near_misses"].tolist() == [0] * 5
    s = an.summary
    assert s["min_separation_m"] is None and s["min_separation_pair"] is None and s["min_separation_step"] is None
    assert s["nfz_steps"] == 2 and s["nfz_steps_by_agent"] == {"uav_0": 2}
    lines = write_metrics_csv(an.rows(), tmp_path / "m.csv").read_text().splitlines()
    at = lines[0].split(",").index("min_separation_m")
    assert all(line.split(",")[at] == "" for line in lines[1:])
    summary = json.loads(write_summary(s, tmp_path / "s.json").read_text())
    assert summary["min_separation_m"] is None and summary["nfz_steps_by_agent"] == {"uav_0": 2}


def test_mission_achievement_messages_stats_and_detections():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    det = Detection("uav_1", 2, 0, (1.0, 1.0), 4.0)
    recs = [truth(0, agents), share("uav_0", 0, ma=0.2, n_bytes=40), share("uav_1", 0, ma=0.4, n_bytes=60),
            (0.05, "swarmtrack/t/agent/uav_0/cmd", Cmd(Header("uav_0", 0, 0.0), np.zeros(2), np.zeros(2)), 10),
            truth(1, agents, silent=("uav_1",)), share("uav_0", 1, ma=0.3, stats=LinkStats(5, 1, 0, 2), digest="a1"),
            truth(2, agents, lost=("uav_1",)),
            share("uav_1", 2, ma=0.6, stats=LinkStats(7, 0, 1, 0), detections=(det,), digest="b2"),
            (0.3, "swarmtrack/t/world/sense/uav_1",
             Sense(Header("world", 2, 2.0), "uav_1", np.zeros(4), fp("uav_1", 2, (1, 1), (1, 1)), (det,), ()), 30)]
    rows, summary = compute_metrics(recs, TINY)
    assert [r["mission_achievement_team"] for r in rows] == [pytest.approx(0.3), 0.3, 0.6]
    assert rows[0]["mission_achievement_uav_1"] == 0.4
    assert math.isnan(rows[1]["mission_achievement_uav_1"])
    assert summary["mission_achievement_mean"] == pytest.approx(0.4)
    assert [r["messages"] for r in rows] == [4, 2, 3]
    assert [r["bytes"] for r in rows] == [210, 150, 180]
    assert [r["silent"] for r in rows] == [0, 1, 0] and rows[0]["roster_size"] == 2
    assert summary["messages"] == {"sent": 5, "delivered": 12, "dropped": 1, "malformed": 1, "late": 2}
    assert summary["agent_steps"] == 6
    assert summary["messages_per_agent_step"] == pytest.approx(5 / 6)
    assert summary["share_bytes_per_agent_step"] == pytest.approx(200 / 6)
    assert summary["bytes_per_agent_step"] == pytest.approx(210 / 6)
    assert summary["targets_detected"] == [0]
    assert summary["time_to_first_detection_s"] == {"0": 2.0}
    assert summary["lost_agents"] == [{"agent": "uav_1", "step": 2}]
    assert summary["map_digests"] == {"uav_0": "a1", "uav_1": "b2"}
    assert summary["missed_deadlines"] == 1


def test_shuffled_records_and_jittered_receive_times_give_identical_output():
    scen = dataclasses.replace(Scenario(), steps=30, agents=dataclasses.replace(Scenario().agents, count=4))
    records = synthetic_records(scen, seed=3)
    rows, summary = compute_metrics(records, scen)
    shuffled = list(records)
    random.Random(5).shuffle(shuffled)
    jitter = np.random.default_rng(1).uniform(0.0, 0.5, len(shuffled))
    shuffled = [(t + j, key, msg, n) for (t, key, msg, n), j in zip(shuffled, jitter)]
    rows2, summary2 = compute_metrics(shuffled, scen)
    assert repr(rows2) == repr(rows)
    assert json.dumps(summary2, sort_keys=True) == json.dumps(summary, sort_keys=True)
    assert [r["step"] for r in rows] == list(range(30))
    assert 0.0 < rows[0]["coverage"] <= rows[-1]["coverage"] <= 1.0
    assert all(b["coverage"] >= a["coverage"] for a, b in zip(rows, rows[1:]))


def test_csv_and_summary_files(tmp_path):
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, agents), share("uav_0", 0, ma=0.25), truth(1, agents)]
    rows, summary = compute_metrics(recs, TINY)
    csv_path = write_metrics_csv(rows, tmp_path / "metrics.csv")
    lines = csv_path.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:6] == ["step", "t_s", "coverage", "mission_achievement_team",
                          "mission_achievement_uav_0", "mission_achievement_uav_1"]
    assert len(lines) == 3
    first = dict(zip(header, lines[1].split(",")))
    assert first["mission_achievement_uav_0"] == "0.25" and first["mission_achievement_uav_1"] == ""
    path = write_summary(summary, tmp_path / "summary.json")
    text = path.read_text()
    back = json.loads(text)
    assert back["ospa_mean"] == 0.0 and back["nees_mean"] is None
    assert list(back) == sorted(back)
    assert "NaN" not in text


def test_bad_record_is_named():
    with pytest.raises(ValueError, match="record 1"):
        compute_metrics([truth(0, {"uav_0": (0, 0)}), ("only", "three", None)], TINY)


def test_a_clean_lockstep_run_is_exact():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, agents), share("uav_0", 0, stats=LinkStats(0, 0, 0, 0)), share("uav_1", 0),
            truth(1, agents), share("uav_0", 1, stats=LinkStats(1, 3, 0, 0)), share("uav_1", 1)]
    _, summary = compute_metrics(recs, TINY)  # dropped shares (simulated loss) keep a run exact
    assert summary["exact"] is True and summary["inexact_reasons"] == []
    timing = {"wall_s": 1.0, "killed": [], "restarted": [], "realtime": False}
    assert analyse_records(recs, TINY, timing=timing).summary["exact"] is True


def test_inexact_reasons_name_what_and_where():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5), "uav_2": (2.5, 2.5)}
    scen = dataclasses.replace(TINY, agents=dataclasses.replace(TINY.agents, count=3))
    recs = [truth(0, agents), truth(1, agents, silent=("uav_2",)), truth(2, agents, silent=("uav_2",)),
            truth(3, agents), truth(4, agents, silent=("uav_2",)), truth(5, agents, lost=("uav_1",)),
            share("uav_0", 5, stats=LinkStats(9, 0, 2, 3)), share("uav_2", 5, stats=LinkStats(9, 0, 0, 1))]
    _, summary = compute_metrics(recs, scen)
    assert summary["exact"] is False
    assert summary["inexact_reasons"] == [
        "world gave up waiting for uav_2's cmd at steps 1-2, 4",
        "agents left the roster: uav_1 at step 5",
        "uav_0 missed 3 peer shares (late)",
        "uav_2 missed 1 peer share (late)",
    ]
    assert summary["interference"] == {"dropped": 0, "by_reason": {}, "by_node": {}}


def edges_record(node, edges, k=0):
    return (0.1 * k + 0.02, f"swarmtrack/t/edges/{node}", NodeEdges(node, edges), 30)


def test_outside_traffic_that_changed_nothing_is_interference_not_inexact():
    """Issue 29, item 4: one refused forged Sense, garbage on a share key, a replay: the run is
    still the one its seed defines (each agent's link counters count the malformed ones too)."""
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, agents), share("uav_0", 0), share("uav_1", 0), truth(1, agents),
            share("uav_0", 1, stats=LinkStats(1, 0, 2, 0)), share("uav_1", 1, stats=LinkStats(1, 0, 1, 0)),
            edges_record("uav_0", {"sense": {"world": {"refused": 1}}, "share": {UNKNOWN: {"malformed": 1},
                                                                                 "uav_1": {"stale": 3}}}),
            edges_record("uav_1", {"share": {UNKNOWN: {"malformed": 1, "evicted": 4}}}),
            edges_record("recording", {"share": {"uav_1": {"malformed": 1}}})]
    summary = analyse_records(recs, TINY, timing={"realtime": False}).summary
    assert summary["exact"] is True, summary["inexact_reasons"]
    assert summary["interference"] == {"dropped": 11, "by_reason": {"evicted": 4, "malformed": 3, "refused": 1,
                                                                    "stale": 3},
                                       "by_node": {"uav_0": 5, "uav_1": 5, "recording": 1}}
    assert summary["edges"]["uav_0"]["share"]["uav_1"] == {"stale": 3}


def test_a_drop_that_may_have_mattered_makes_the_run_inexact():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, agents), share("uav_0", 0), truth(1, agents),
            edges_record("uav_0", {"share": {"uav_1": {"evicted": 5, "malformed": 2}},
                                   "mission_weights": {"operator": {"refused": 1}}})]
    summary = analyse_records(recs, TINY).summary
    assert summary["exact"] is False
    assert summary["inexact_reasons"] == [
        "uav_0: 1 mission_weights changes from operator were refused for a step already begun "
        "(agents may apply different ones)",
        "uav_0: 5 share messages queued for uav_1 were evicted (a flood may have pushed out real ones)"]
    assert summary["interference"] == {"dropped": 2, "by_reason": {"malformed": 2}, "by_node": {"uav_0": 2}}


@pytest.mark.parametrize("kind, sender, counter, changed", [
    ("share", "uav_1", "evicted", True), ("cmd", "uav_1", "evicted", True), ("fault_change", "operator", "evicted", True),
    ("share", UNKNOWN, "evicted", False), ("mission_weights", "operator", "refused", True),
    ("fault_change", UNKNOWN, "refused", True), ("mission_weights", "operator", "malformed", False),
    ("sense", "world", "refused", False), ("share", "uav_1", "refused", False), ("share", "uav_1", "stale", False),
    ("share", "uav_1", "oversized", False), ("cmd", "uav_1", "malformed", False), ("map", "uav_1", "refused", False)])
def test_which_drops_may_change_a_run(kind, sender, counter, changed):
    assert (drop_changed_the_run(kind, sender, counter) is not None) == changed
    reasons, interference = judge_drops({"n": {kind: {sender: {counter: 2}}}})
    assert len(reasons) == changed and interference["dropped"] == (0 if changed else 2)


def test_a_crash_study_is_inexact_once_and_realtime_is_named():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, agents), truth(1, agents, silent=("uav_1",)), truth(2, agents, lost=("uav_1",))]
    timing = {"killed": [{"agent": "uav_1", "step": 2, "why": "killed by SIGKILL"}],
              "restarted": [{"agent": "uav_1", "step": 4, "pid": 1}]}
    reasons = analyse_records(recs, TINY, timing=timing).summary["inexact_reasons"]
    # the killed agent's silence and loss are the crash itself, not named again
    assert reasons == ["agent processes were killed on purpose (crash study): uav_1 (killed by SIGKILL) at step 2",
                       "agent processes were restarted: uav_1 at step 4"]
    realtime = analyse_records(recs[:2], TINY, timing={"realtime": True}).summary  # silent: nobody waited
    assert realtime["exact"] is False and realtime["inexact_reasons"] == ["realtime mode: nobody waits"]


def test_reporters_give_the_columns_in_csv_order_and_timing_only_when_given():
    agents = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}
    recs = [truth(0, agents), share("uav_0", 0), truth(1, agents)]
    an = analyse_records(recs, TINY)
    expected = ["step", "t_s"] + [c for rep in an.reports.values() for c in rep.columns]
    assert list(an.columns) == expected == list(an.rows()[0])
    assert list(an.reports) == list(REPORTERS)
    assert all(len(v) == 2 for v in an.columns.values())
    assert not set(LAUNCHER_FIELDS) & set(an.summary)
    timed = analyse_records(recs, TINY, timing={"wall_s": 2.5}).summary
    assert timed["wall_s"] == 2.5 and timed["killed"] == [] and timed["cpu"] == {} and timed["launch_s"] is None


def test_two_reporters_giving_one_field_is_an_error():
    twice = dict(REPORTERS, again=lambda tl: Report(summary={"coverage_final": 0.0}))
    with pytest.raises(ValueError, match="'again'.*coverage_final"):
        analyse_records([], TINY, reporters=twice)
    col = dict(REPORTERS, short=lambda tl: Report(columns={"extra": np.zeros(len(tl.steps) + 1)}))
    with pytest.raises(ValueError, match="'short'.*extra"):
        analyse_records([truth(0, {"uav_0": (0, 0)})], TINY, reporters=col)


# --------------------------------------------------------------------------- assignment, switches, consistency

from common.config import CameraConfig  # noqa: E402

BLIND = dataclasses.replace(TINY, agents=dataclasses.replace(TINY.agents, camera=CameraConfig(identities=False)),
                            targets=TargetsConfig(count=2))
FAR = {"uav_0": (0.5, 2.5), "uav_1": (4.5, 2.5)}


def test_identity_switches_false_tracks_missed_and_first_track_by_hand():
    # no identities: track ids are uav_0's own; c = 1 m
    t0, t1 = [1.0, 1.0, 0.0, 0.0], [4.0, 1.0, 0.0, 0.0]
    recs = []
    tracks = {0: [], 1: [est(5, 1, t0)], 2: [est(5, 2, t0)], 3: [est(6, 3, t0), est(9, 3, [2.5, 2.5, 0, 0])],
              4: [], 5: [est(7, 5, t0), est(8, 5, t1)], 6: [est(8, 6, t0), est(7, 6, t1)]}
    for k, tr in tracks.items():
        recs.append(truth(k, FAR, {0: t0, 1: t1}))
        recs.append(share("uav_0", k, tr))
    rows, summary = compute_metrics(recs, BLIND, c_m=1.0)
    by = {r["step"]: r for r in rows}
    # 5 -> 5 same; 5 -> 6 a switch at 3; gap at 4 (no switch at 5); 7/8 -> 8/7 two switches at 6
    assert [by[k]["identity_switches"] for k in range(7)] == [0, 0, 0, 1, 0, 0, 2]
    assert summary["identity_switches"] == 3 and summary["identity_switches_by_agent"] == {"uav_0": 3, "uav_1": 0}
    assert [by[k]["false_tracks"] for k in range(7)] == [0, 0, 0, 1, 0, 0, 0]
    assert [by[k]["missed_targets"] for k in range(7)] == [2, 1, 1, 1, 2, 0, 0]
    assert summary["time_to_first_track_s"] == {"0": 1.0, "1": 5.0}
    assert summary["time_to_first_track_mean_s"] == pytest.approx(3.0)
    assert summary["gospa_c_m"] == 1.0 and summary["gospa_p"] == 2.0 and summary["gospa_alpha"] == 2
    # the team estimate of a target is the track assigned to it, whatever its id
    assert by[6]["rmse_m"] == 0.0 and by[6]["n_tracked"] == 2
    # with identities the same shares: ids 5-9 are not the targets', so they are no team estimate,
    # but the assignment still finds the same tracks
    rows_id, summary_id = compute_metrics(recs, dataclasses.replace(BLIND, agents=TINY.agents), c_m=1.0)
    assert summary_id["identity_switches"] == 3
    assert {r["step"]: r["n_tracked"] for r in rows_id}[6] == 2  # ids 7 and 8 tracked as themselves


def test_a_never_tracked_target_is_censored_not_averaged_as_tracked_at_the_end():
    recs = [truth(k, FAR, {0: [1.0, 1.0, 0.0, 0.0]} if k < 2 else {0: [1.0, 1.0, 0.0, 0.0], 1: [4.0, 1.0, 0, 0]})
            for k in range(4)]
    recs += [share("uav_0", k, [est(3, k, [1.0, 1.0, 0.0, 0.0])]) for k in range(4)]
    _, summary = compute_metrics(recs, BLIND)
    # target 1 appears at step 2 and is never tracked: counted as censored, the mean is target 0's
    assert summary["time_to_first_track_s"] == {"0": 0.0, "1": None}
    assert summary["time_to_first_track_mean_s"] == 0.0
    assert summary["time_to_first_track_censored"] == 1


def test_an_undetected_target_is_censored_and_a_late_one_counts_from_its_appearance():
    """Target 0 there from step 0, first seen at step 2; target 1 appears at step 2, seen at 3;
    target 2 there all along and never seen; target 3 of the scenario never appears (not missed)."""
    fps = [fp("uav_0", 0, (1.0, 1.0), (1.0, 1.0))]
    seen_at = {2: (0,), 3: (1,)}
    records = []
    for k in range(5):
        states = {0: [1.0, 1.0, 0, 0], 2: [9.0, 9.0, 0, 0]} | ({1: [1.5, 1.0, 0, 0]} if k >= 2 else {})
        t, key, msg, n = truth(k, FAR, states, fps=fps)
        records.append((t, key, dataclasses.replace(msg, detection_truth={"uav_0": seen_at.get(k, ())}), n))
    _, summary = compute_metrics(records, dataclasses.replace(TINY, targets=TargetsConfig(count=4)))
    assert summary["targets_detected"] == [0, 1]
    assert summary["time_to_first_detection_s"] == {"0": 2.0, "1": 1.0, "2": None}
    assert summary["targets_detected_count"] == 2 and summary["targets_undetected_count"] == 1
    assert summary["time_to_first_detection_mean_s"] == pytest.approx(1.5)   # over the detected only
    assert summary["time_to_first_detection_censored"] == 1
    _, none = compute_metrics(records[:2], TINY)   # targets 0 and 2 there, neither seen yet
    assert none["time_to_first_detection_mean_s"] is None and none["time_to_first_detection_censored"] == 2


def _consistency_records(scale, n_steps=60, seed=0):
    """Per step two targets, each agent's estimate = truth + e, e ~ N(0, P) with P = scale * C."""
    rng = np.random.default_rng(seed)
    c = np.array([[4.0, 0.0, 1.0, 0.0], [0.0, 2.0, 0.0, 0.5], [1.0, 0.0, 1.0, 0.0], [0.0, 0.5, 0.0, 0.5]])
    recs = []
    for k in range(n_steps):
        tgt = {0: np.array([1.0, 1.0, 0.1, 0.0]), 1: np.array([4.0, 2.0, 0.0, 0.1])}
        recs.append(truth(k, FAR, tgt))
        for a in FAR:
            recs.append(share(a, k, [est(t, k, s + rng.multivariate_normal(np.zeros(4), c), scale * c)
                                     for t, s in tgt.items()]))
    return recs


def test_nees_band_holds_a_consistent_set_and_rejects_a_scaled_one():
    _, ok = compute_metrics(_consistency_records(1.0), TINY)
    assert ok["nees_samples"] == 240 and ok["nees_inside_band"] is True
    assert ok["nees_band_95"][0] < 4.0 < ok["nees_band_95"][1] and ok["nees_consistency"] == "consistent"
    _, over = compute_metrics(_consistency_records(0.25), TINY)  # claims 4x less variance than it has
    assert over["nees_inside_band"] is False and over["nees_mean"] > over["nees_band_95"][1]
    assert over["nees_consistency"] == "over-confident"
    _, under = compute_metrics(_consistency_records(4.0), TINY)
    assert under["nees_inside_band"] is False and under["nees_mean"] < under["nees_band_95"][0]
    assert under["nees_consistency"] == "pessimistic"


def test_nis_band_from_the_shares():
    rng = np.random.default_rng(2)

    def recs(scale):
        out = []
        for k in range(50):
            out.append(truth(k, FAR))
            for a in FAR:
                t, key, msg, n = share(a, k)
                out.append((t, key, dataclasses.replace(msg, nis=tuple(scale * rng.chisquare(2, 3))), n))
        return out

    rows, ok = compute_metrics(recs(1.0), TINY)
    assert ok["nis_samples"] == 300 and ok["nis_dof"] == 2 and ok["nis_inside_band"] is True
    lo, hi = chi2.ppf(0.025, 600) / 300, chi2.ppf(0.975, 600) / 300
    assert ok["nis_band_95"] == [pytest.approx(lo), pytest.approx(hi)]
    assert all(np.isfinite(r["nis_mean"]) for r in rows)
    _, bad = compute_metrics(recs(3.0), TINY)
    assert bad["nis_inside_band"] is False and bad["nis_consistency"] == "over-confident"
    assert ok["nis_consistency"] == "consistent"
    _, none = compute_metrics([truth(0, FAR), share("uav_0", 0)], TINY)
    assert none["nis_samples"] == 0 and none["nis_band_95"] is None and none["nis_inside_band"] is None
    assert none["nis_consistency"] is None


def test_camera_figures_from_the_detection_truth():
    fps = [fp("uav_0", 0, (1.0, 1.0), (1.0, 1.0)), fp("uav_1", 0, (4.0, 1.0), (1.0, 1.0))]
    t, key, msg, n = truth(0, FAR, {0: [1.0, 1.0, 0, 0], 1: [1.5, 1.5, 0, 0], 2: [4.0, 1.0, 0, 0]}, fps=fps)
    # uav_0 sees targets 0 and 1 and detects 0 plus two false alarms; uav_1 sees 2, detects it
    msg = dataclasses.replace(msg, detection_truth={"uav_0": (-1, 0, -1), "uav_1": (2,)})
    rows, summary = compute_metrics([(t, key, msg, n)], TINY)
    assert summary["targets_in_view"] == 3 and summary["detections_of_targets"] == 2
    assert summary["detection_probability_measured"] == pytest.approx(2 / 3)
    assert summary["false_alarms"] == 2 and summary["false_alarms_per_footprint"] == pytest.approx(1.0)
    assert rows[0]["false_alarms"] == 2
    _, plain = compute_metrics([truth(0, FAR)], TINY)
    assert plain["detection_probability_measured"] is None and plain["false_alarms"] is None


def test_detections_without_identity_count_for_the_target_the_truth_names():
    """``targets_detected`` and the time to first detection read whose detection it was from the
    truth's ``detection_truth`` (-1: a false alarm), since a detection without identity says none."""
    fps = [fp("uav_0", 0, (1.0, 1.0), (1.0, 1.0))]
    states = {0: [1.0, 1.0, 0, 0], 1: [9.0, 9.0, 0, 0]}
    t, key, msg, n = truth(0, FAR, states, fps=fps)
    t1, key1, msg1, n1 = truth(1, FAR, states, fps=fps)
    records = [(t, key, dataclasses.replace(msg, detection_truth={"uav_0": (-1,)}), n),
               (t1, key1, dataclasses.replace(msg1, detection_truth={"uav_0": (-1, 0)}), n1)]
    _, summary = compute_metrics(records, TINY)
    assert summary["targets_detected"] == [0]
    assert summary["time_to_first_detection_s"]["0"] == pytest.approx(1.0 * TINY.dt_s)
    assert summary["time_to_first_detection_s"]["1"] is None


@pytest.mark.processes
def test_the_bands_are_scipy_stats_quantiles_to_the_bit_without_importing_it():
    """``_band`` is ``chi2.ppf`` of ``common.stats``: past its closed form's degrees of freedom
    as scipy.stats computes it (``2 gammaincinv(k / 2, p)``), to the bit, below within rounding;
    and the run's analysis never imports scipy.stats."""
    import subprocess
    import sys

    from common.stats import CLOSED_FORM_MAX_DOF
    from experiments.analysis.metrics import _band

    rng = np.random.default_rng(7)
    for n, dof in [(1, 2), (1, 4), (3, 2), *((int(n), int(d)) for n, d in zip(rng.integers(1, 50000, 200),
                                                                                rng.integers(1, 9, 200)))]:
        want = [float(chi2.ppf(0.025, dof * n) / n), float(chi2.ppf(0.975, dof * n) / n)]
        if dof * n > CLOSED_FORM_MAX_DOF:
            assert _band(n, dof) == want
        else:
            assert _band(n, dof) == pytest.approx(want, rel=1e-12)
    assert _band(0, 4) is None
    code = ("import sys, experiments.analysis.metrics, experiments.run.launcher, experiments.analysis.plots; "
            "print('scipy.stats' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "False"
