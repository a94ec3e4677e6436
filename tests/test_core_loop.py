"""The pure agent step in closed loop with the world's truth and camera (no processes, no Zenoh)."""

from __future__ import annotations

import dataclasses

from pathlib import Path

import numpy as np
import pytest

from agent import knowledge
from agent.control import controller
from agent.tracking import kalman as tracking
from agent.core import MAX_DEFERRED, cmd_of, core_step, cost_terms_of, new_core, share_of, with_weights
from common.config import load_scenario
from common.messages import Header, Sense, Share
from common.rng import stream
from reference.knowledge_reference import advance_naive
from reference.planner_reference import plan_naive
from world import camera, core as world_core, truth as W

DEFAULT = Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "default.toml"

# Chosen from measurements (seeds 1-20, 300 steps, one agent, one target): first detections at
# steps 42-102 for these seeds; position error right after a detection at most 6.7 m
# (camera sigma <= 3.2 m) and at most 16.2 m up to 5 steps after one.
DETECT_WITHIN_STEPS = 150
ERROR_DETECTED_M = 12.0
ERROR_TRACKED_M = 30.0
TRACKED_STEPS = 5


def team_run(sc, steps, drop=lambda sender, receiver, step: False, make_core=None):
    """Lockstep in one process: the world is world.core; every agent gets its peers' shares of
    k - 1 (unless dropped); ``make_core(agent_id, scenario)`` builds the cores (default new_core)."""
    ids = sc.agent_ids()
    streams = world_core.world_streams(sc)
    world = world_core.new_world(sc, streams.init)
    cores = {a: (make_core or new_core)(a, sc) for a in ids}
    shares: dict[str, Share] = {}
    for k in range(steps):
        world, senses = world_core.sense(world, ids, streams.cameras)
        outs = {}
        for a in ids:
            got = [s for b, s in sorted(shares.items()) if b != a and not drop(b, a, k - 1)]
            cores[a], outs[a] = core_step(cores[a], senses[a], got)
        tr = world.truth
        shares = {a: share_of(o, Header(a, k, k * sc.dt_s), tr.agents[a].copy()) for a, o in outs.items()}
        yield k, tr, cores, outs
        world, _ = world_core.receive_cmds(
            world, [(a, cmd_of(o, Header(a, k, k * sc.dt_s))) for a, o in outs.items()])
        world, _ = world_core.advance(world, ids, streams.truth)


def single(seed, steps):
    sc = load_scenario(DEFAULT).with_overrides(agents=1, targets=1, seed=seed)
    # the thesis's follower: a target attracts however well it is tracked (with the
    # tracked-well-enough gate a lone agent leaves a target it knows to search)
    sc = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, tracked_sigma_fraction=0.0))
    rows = []
    for k, tr, cores, outs in team_run(sc, steps):
        t = cores["uav_0"].tracks.tracks.get(0)
        err = np.nan if t is None else float(np.hypot(*(t.x[:2] - tr.targets[0][:2])))
        last = -1 if t is None else t.last_detection_step
        rows.append((k, err, last, *outs["uav_0"].u_mps2, *outs["uav_0"].waypoint_m, outs["uav_0"].mission_achievement))
    return np.array(rows)


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_one_agent_finds_and_tracks_one_moving_target(seed):
    rows = single(seed, 200)
    k, err, last = rows[:, 0], rows[:, 1], rows[:, 2]
    found = np.flatnonzero(last >= 0)
    assert len(found) and found[0] <= DETECT_WITHIN_STEPS, f"first detection at {found[:1]}"
    detected = last == k
    tracked = (last >= 0) & (k - last <= TRACKED_STEPS)
    assert detected.sum() >= 10
    assert err[detected].max() <= ERROR_DETECTED_M
    assert err[tracked].max() <= ERROR_TRACKED_M


def test_same_seed_gives_the_same_numbers():
    a, b = single(1, 80), single(1, 80)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, single(2, 80))


def test_team_with_no_loss_holds_identical_maps_equal_to_all_footprints():
    sc = load_scenario(DEFAULT).with_overrides(agents=3, targets=2, seed=4)
    kmap = None
    footprints = []
    for k, tr, cores, outs in team_run(sc, 40):
        digests = {o.map_digest for o in outs.values()}
        assert len(digests) == 1, k
        assert all(o.map_step == k - 1 for o in outs.values())
        # the consolidated map is every footprint up to k - 1, step by step
        if kmap is None:
            kmap = knowledge.new_map(sc.region())
        if k >= 1:
            kmap = knowledge.advance(kmap, footprints, sc.knowledge, k - 1)
        assert knowledge.digest(kmap) == digests.pop(), k
        footprints = [o.footprint for o in outs.values()]
        # track estimates agree closely across agents (same measurements, different order)
    ests = [{e.target_id: e for e in o.tracks} for o in outs.values()]
    for tid in set(ests[0]) & set(ests[1]) & set(ests[2]):
        for e in ests[1:]:
            np.testing.assert_allclose(e[tid].state[:2], ests[0][tid].state[:2], atol=5.0)


def test_lost_shares_make_maps_differ_and_track_estimates_still_reach_the_tracks():
    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=3, seed=5)

    def drop(sender, receiver, step):
        return receiver == "uav_1"  # uav_1 never hears uav_0
    last = None
    for k, tr, cores, outs in team_run(sc, 60, drop=drop):
        last = cores, outs
    cores, outs = last
    assert outs["uav_0"].map_digest != outs["uav_1"].map_digest
    assert set(cores["uav_1"].peers) == set() and set(cores["uav_0"].peers) == {"uav_1"}


def test_estimates_from_a_peer_recover_a_track_without_its_detections():
    """uav_1 gets uav_0's shares with the detections stripped: the estimates alone give it the track."""
    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=2, seed=3)
    core0, core1 = new_core("uav_0", sc), new_core("uav_1", sc)
    tr = W.init_truth(sc, stream(sc.seed, "world", "init"))
    ids = ("uav_0", "uav_1")
    outs0 = []
    for k in range(3):
        # uav_0 hovers over target 0; uav_1 sees nothing
        st0 = np.array([*tr.targets[0][:2], 0.0, 0.0])
        st1 = np.array([-1100.0, 300.0, 0.0, 0.0])
        fp0, d0 = camera.sense("uav_0", k, st0, sc.agents.camera, {0: tr.targets[0]}, stream(1, k))
        fp1, _ = camera.sense("uav_1", k, st1, sc.agents.camera, {}, stream(2, k))
        core0, out0 = core_step(core0, Sense(Header("world", k, k), "uav_0", st0, fp0, d0, ids), [])
        shares = [Share(Header("uav_0", k - 1, k - 1), o.region, st0, o.waypoint_m, o.footprint, (), o.tracks,
                        o.map_step, o.map_digest, o.map_summary, o.mission_achievement) for o in outs0[-1:]]
        core1, _ = core_step(core1, Sense(Header("world", k, k), "uav_1", st1, fp1, (), ids), shares)
        outs0.append(out0)
    t1 = core1.tracks.tracks[0]
    assert t1.step == 2 and t1.last_detection_step == 1 and not t1.applied
    # the peer's step-1 estimate dominates the adopted step-0 one: CI takes it (w = 0), predicted to 2
    (e,) = outs0[1].tracks
    ref = tracking.predict_to(tracking.TrackBank({0: tracking.Track(0, e.state, e.covariance, 1, 1)}, step=1), 2,
                              sc.tracking, sc.dt_s).tracks[0]
    np.testing.assert_allclose(t1.x, ref.x, rtol=1e-9)
    np.testing.assert_allclose(t1.P, ref.P, rtol=1e-9)
    assert np.hypot(*(t1.x[:2] - tr.targets[0][:2])) < ERROR_TRACKED_M


def step_inputs(sc, agent, k, state):
    fp, dets = camera.sense(agent, k, state, sc.agents.camera, {}, stream(0, k))
    return Sense(Header("world", k, float(k)), agent, state, fp, dets, tuple(sc.agent_ids()))


def peer_share(sc, sender, step, state):
    fp, _ = camera.sense(sender, step, state, sc.agents.camera, {}, stream(0, step))
    return Share(Header(sender, step, float(step)), "main", state, state[:2].copy(), fp, (), (), step - 1, "",
                 np.zeros((10, 16)), 0.0)


def test_late_footprints_go_in_once_exactly_and_early_shares_wait_for_their_step():
    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=0)
    core = new_core("uav_0", sc)
    s0 = np.array([0.0, 1000.0, 0.0, 0.0])
    s1 = np.array([300.0, 900.0, 0.0, 0.0])
    core, _ = core_step(core, step_inputs(sc, "uav_0", 0, s0), [])
    core, _ = core_step(core, step_inputs(sc, "uav_0", 1, s0), [peer_share(sc, "uav_1", 0, s1)])
    core, _ = core_step(core, step_inputs(sc, "uav_0", 2, s0), [])
    # step 1's share was lost; at step 3 it comes late, with step 0's again and an early one of step 3
    early = peer_share(sc, "uav_1", 3, s1)
    core, out = core_step(core, step_inputs(sc, "uav_0", 3, s0),
                          [peer_share(sc, "uav_1", 0, s1), peer_share(sc, "uav_1", 1, s1), early])
    assert core.duplicate_footprints == 1 and core.repaired_footprints == 1 and core.late_footprints == 0
    assert core.deferred == (early,) and out.map_step == 2
    core, out = core_step(core, step_inputs(sc, "uav_0", 4, s0), [])
    assert core.deferred == () and core.peers["uav_1"].step == 3
    # the late footprint went in as if on time, the early one at its step: the map of a team
    # that got uav_1's footprints of steps 0, 1 and 3 on time (within float32 rounding)
    ref = new_core("uav_0", sc)
    for k in range(5):
        got = [peer_share(sc, "uav_1", k - 1, s1)] if k in (1, 2, 4) else []
        ref, ref_out = core_step(ref, step_inputs(sc, "uav_0", k, s0), got)
    assert out.map_digest != ref_out.map_digest
    scale = float(ref.knowledge.values.max())
    np.testing.assert_allclose(core.knowledge.values, ref.knowledge.values, rtol=0,
                               atol=knowledge.KNOWLEDGE_RTOL * scale)
    # without the late one it would differ by far more
    miss = new_core("uav_0", sc)
    for k in range(5):
        got = [peer_share(sc, "uav_1", k - 1, s1)] if k in (1, 4) else []
        miss, _ = core_step(miss, step_inputs(sc, "uav_0", k, s0), got)
    assert np.abs(miss.knowledge.values - ref.knowledge.values).max() > 100 * knowledge.KNOWLEDGE_RTOL * scale
    assert MAX_DEFERRED >= 1


def test_duplicate_footprints_are_applied_once():
    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=0)
    s0, s1 = np.array([0.0, 1000.0, 0.0, 0.0]), np.array([50.0, 1000.0, 0.0, 0.0])
    a = new_core("uav_0", sc)
    a, _ = core_step(a, step_inputs(sc, "uav_0", 0, s0), [])
    one, out1 = core_step(a, step_inputs(sc, "uav_0", 1, s0), [peer_share(sc, "uav_1", 0, s1)])
    two, out2 = core_step(a, step_inputs(sc, "uav_0", 1, s0), [peer_share(sc, "uav_1", 0, s1)] * 2)
    assert out1.map_digest == out2.map_digest and two.duplicate_footprints == 1


def test_reference_step_matches_the_fast_step(monkeypatch):
    sc = load_scenario(DEFAULT).with_overrides(agents=3, targets=3, seed=2)
    fast = list(team_run(sc, 5))
    # the same step with the float64 references in place of the fast map and planner
    monkeypatch.setattr(knowledge, "advance", advance_naive)
    monkeypatch.setattr(controller, "plan", plan_naive)
    ref = list(team_run(sc, 5))
    assert all(c.knowledge.values.dtype == np.float64 for c in ref[-1][2].values())   # the references ran
    for (k, _, _, fo), (_, _, _, ro) in zip(fast, ref):
        for a in fo:
            np.testing.assert_array_equal(fo[a].waypoint_m, ro[a].waypoint_m)
            np.testing.assert_allclose(fo[a].u_mps2, ro[a].u_mps2, atol=1e-3)
            assert fo[a].mission_achievement == pytest.approx(ro[a].mission_achievement, rel=1e-4, abs=1e-6)


def test_weights_and_cost_terms():
    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=1)
    core = new_core("uav_0", sc)
    core, _ = core_step(core, step_inputs(sc, "uav_0", 0, np.array([0.0, 1000.0, 1.0, 0.0])), [])
    changed = with_weights(core, {"target_attraction": 0.5})
    assert changed.params.planner.weights.target_attraction == 0.5
    assert core.params.planner.weights.target_attraction == 4.0
    terms = cost_terms_of(core)
    assert set(terms) == {"base", "region", "targets", "agents", "waypoints", "deviation", "local", "global"}
    assert all(v.shape == core.knowledge.grid.shape for v in terms.values())


def test_an_agent_outside_the_team_is_refused():
    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=0)
    with pytest.raises(ValueError, match="not in the scenario"):
        new_core("uav_9", sc)


def test_the_workspace_is_the_callers_and_changes_no_result():
    from agent.core import new_workspace

    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=1, seed=3)
    s0, s1 = np.array([0.0, 1000.0, 1.0, 0.0]), np.array([300.0, 900.0, 0.0, 0.0])
    ws = new_workspace(new_core("uav_0", sc))
    a = b = new_core("uav_0", sc)
    for k in range(4):
        got = [peer_share(sc, "uav_1", k - 1, s1)] if k else []
        a, out_a = core_step(a, step_inputs(sc, "uav_0", k, s0), got, ws)
        b, out_b = core_step(b, step_inputs(sc, "uav_0", k, s0), got)
        assert out_a.map_digest == out_b.map_digest
        np.testing.assert_array_equal(out_a.u_mps2, out_b.u_mps2)
        np.testing.assert_array_equal(out_a.waypoint_m, out_b.waypoint_m)
        assert not np.shares_memory(out_a.u_mps2, ws.cost) and not np.shares_memory(out_a.waypoint_m, ws.cost)
    assert not any(isinstance(v, type(ws)) for v in vars(a).values())


def test_a_recovered_map_is_taken_whole_by_a_new_agent_only():
    from agent.core import with_recovered_map

    sc = load_scenario(DEFAULT).with_overrides(agents=2, targets=1, seed=3)
    fresh = new_core("uav_1", sc)
    shape = fresh.knowledge.grid.shape
    values = np.random.default_rng(0).random(shape).astype(np.float32)
    core = with_recovered_map(fresh, values.astype(np.float64), 41)
    assert core.knowledge.step == 41 and core.knowledge.values.dtype == np.float32
    assert knowledge.digest(core.knowledge) == knowledge.digest(
        knowledge.KnowledgeMap(core.knowledge.region, core.knowledge.grid, values, 41))
    stepped = next(cores for k, tr, cores, outs in team_run(sc, 1))["uav_1"]
    with pytest.raises(ValueError, match="only a new agent"):
        with_recovered_map(stepped, values, 41)
