"""The pure world step (world.core): roster, coasting, rejoining, silent agents, receive rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import load_scenario
from common.messages import Cmd, Header, Sense, Share
from common.rng import stream
from world import camera, core
from world import truth as W

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"


def scenario(**overrides):
    values = dict(agents=3, targets=2, steps=40, seed=13)
    values.update(overrides)
    return load_scenario(SMALL).with_overrides(**values)


def cmd(agent, k, u, sender=None, dt_s=1.0):
    return Cmd(Header(agent if sender is None else sender, k, k * dt_s), np.asarray(u, dtype=float), np.zeros(2))


def start(sc, realtime=False):
    streams = core.world_streams(sc)
    return core.new_world(sc, streams.init, realtime=realtime), streams


def step(state, streams, alive, cmds=(), alive_after=None):
    """One whole step: sense, receive ``cmds`` [(key sender, Cmd)], advance."""
    state, senses = core.sense(state, alive, streams.cameras)
    state, refused = core.receive_cmds(state, cmds)
    state, truth = core.advance(state, alive if alive_after is None else alive_after, streams.truth)
    return state, senses, truth, refused


def all_cmds(ids, k, u=(1.0, 0.5)):
    return [(a, cmd(a, k, u)) for a in ids]


def test_the_roster_is_the_sorted_live_scenario_agents_and_each_gets_its_own_sense():
    sc = scenario(agents=12, targets=1)
    state, streams = start(sc)
    ids = sc.agent_ids()
    alive = set(ids) - {"uav_3"} | {"uav_99", "intruder"}
    state, senses = core.sense(state, alive, streams.cameras)
    expected = tuple(sorted(set(ids) - {"uav_3"}))
    assert state.roster == expected and list(expected[:3]) == ["uav_0", "uav_1", "uav_10"]
    assert set(senses) == set(expected) and state.joined == ()
    for a, s in senses.items():
        assert s.agent == a and s.roster == expected and s.header == Header("world", 0, 0.0)
        assert s.footprint.sender == a and not s.final
        np.testing.assert_array_equal(s.state, state.truth.agents[a])
    assert [fp.sender for fp in state.footprints] == list(expected)
    state, truth = core.advance(state, alive, streams.truth)
    # every vehicle is in the truth, the one without a process too
    assert set(truth.agent_states) == set(ids) and truth.roster == expected
    assert truth.silent == expected and truth.lost == ()


def test_a_vehicle_coasts_while_its_agent_is_gone_and_rejoins_when_it_comes_back():
    sc = scenario()
    state, streams = start(sc)
    ids = sc.agent_ids()
    rest = [a for a in ids if a != "uav_1"]
    for k in range(3):
        state, _, truth, _ = step(state, streams, ids, all_cmds(ids, k))
        assert truth.lost == () and truth.roster == tuple(ids)
    v1 = state.truth.agents["uav_1"].copy()
    assert np.hypot(*v1[2:]) > 0  # it moves, so coasting is visible
    # gone before the sense of step 3: not in its roster, lost at step 3
    state, senses, truth, _ = step(state, streams, rest, all_cmds(rest, 3))
    assert "uav_1" not in senses and truth.roster == tuple(rest) and truth.lost == ("uav_1",)
    assert truth.silent == ()
    for k in range(4, 6):
        before = state.truth
        state, senses, truth, _ = step(state, streams, rest, all_cmds(rest, k))
        assert truth.lost == () and "uav_1" not in truth.roster
        # zero input: exactly the motion model with no input
        np.testing.assert_array_equal(state.truth.agents["uav_1"],
                                      W.step_agents({"uav_1": before.agents["uav_1"]}, {}, sc)["uav_1"])
    # back: in the roster of the very next sense, and steered again
    state, senses = core.sense(state, ids, streams.cameras)
    assert state.joined == ("uav_1",) and "uav_1" in senses and state.roster == tuple(ids)
    state, _ = core.receive_cmds(state, all_cmds(ids, 6, u=(-2.0, 0.0)))
    prev = state.truth.agents["uav_1"]
    state, truth = core.advance(state, ids, streams.truth)
    assert truth.lost == () and truth.silent == ()
    np.testing.assert_array_equal(state.truth.agents["uav_1"],
                                  W.step_agents({"uav_1": prev}, {"uav_1": np.array([-2.0, 0.0])}, sc)["uav_1"])
    state, _ = core.sense(state, ids, streams.cameras)
    assert state.joined == ()


def test_an_agent_that_leaves_during_the_wait_is_lost_in_this_step_and_coasts_despite_its_cmd():
    sc = scenario()
    state, streams = start(sc)
    ids = sc.agent_ids()
    state, senses = core.sense(state, ids, streams.cameras)
    state, _ = core.receive_cmds(state, all_cmds(ids, 0, u=(3.0, 0.0)))
    before = state.truth.agents["uav_2"]
    state, truth = core.advance(state, ["uav_0", "uav_1"], streams.truth)
    assert truth.roster == tuple(ids) and truth.lost == ("uav_2",) and truth.silent == ()
    np.testing.assert_array_equal(state.truth.agents["uav_2"],
                                  W.step_agents({"uav_2": before}, {}, sc)["uav_2"])
    assert state.truth.agents["uav_0"][2] > 0  # the others took their input


def test_a_roster_agent_without_a_cmd_is_silent_and_gets_zero_input():
    sc = scenario()
    state, streams = start(sc)
    ids = sc.agent_ids()
    state, _ = core.sense(state, ids, streams.cameras)
    assert core.waiting_for(state, ids) == tuple(ids)
    state, _ = core.receive_cmds(state, [("uav_0", cmd("uav_0", 0, (1.0, 0.0)))])
    # uav_2's process is gone: it is not waited for
    assert core.waiting_for(state, ["uav_0", "uav_1"]) == ("uav_1",)
    # a cmd of another step is no input for this one
    state, _ = core.receive_cmds(state, [("uav_1", cmd("uav_1", 5, (1.0, 0.0)))])
    assert state.ignored == 1 and core.waiting_for(state, ids) == ("uav_1", "uav_2")
    before = state.truth
    state, truth = core.advance(state, ids, streams.truth)
    assert truth.silent == ("uav_1", "uav_2") and truth.lost == ()
    expected = W.step_agents(before.agents, {"uav_0": np.array([1.0, 0.0])}, sc)
    for a in ids:
        np.testing.assert_array_equal(state.truth.agents[a], expected[a])
    # lockstep inputs do not carry over: silent again next step
    state, _, truth, _ = step(state, streams, ids)
    assert truth.silent == tuple(ids)


def test_cmds_that_break_the_receive_rule_are_refused_counted_per_sender_and_not_applied():
    sc = scenario()
    state, streams = start(sc)
    ids = sc.agent_ids()
    state, _ = core.sense(state, ids, streams.cameras)
    forged = [("uav_0", cmd("uav_0", 0, (5.0, 5.0), sender="uav_1")),   # key and header disagree
              ("uav_7", cmd("uav_7", 0, (5.0, 5.0))),                    # not a scenario agent
              (None, cmd("uav_2", 0, (5.0, 5.0))),                       # a key with no agent id
              ("uav_0", cmd("uav_0", 0, (5.0, 5.0), sender="uav_1"))]
    state, refused = core.receive_cmds(state, forged)
    assert refused == tuple(forged)
    assert state.refused == {"uav_0": 2, "uav_7": 1, core.NO_AGENT: 1}
    assert core.waiting_for(state, ids) == tuple(ids)
    state, refused = core.receive_cmds(state, all_cmds(ids, 0))
    assert refused == () and core.waiting_for(state, ids) == ()
    state, truth = core.advance(state, ids, streams.truth)
    assert truth.silent == () and state.refused == {"uav_0": 2, "uav_7": 1, core.NO_AGENT: 1}


def test_a_cmd_from_outside_the_roster_is_ignored():
    sc = scenario()
    state, streams = start(sc)
    state, _ = core.sense(state, ["uav_0", "uav_1"], streams.cameras)
    state, refused = core.receive_cmds(state, [("uav_2", cmd("uav_2", 0, (1.0, 1.0)))])
    assert refused == () and state.ignored == 1 and "uav_2" not in state.inputs


def test_an_agent_without_a_vehicle_is_not_in_the_roster():
    import dataclasses

    sc = scenario()
    state, streams = start(sc)
    agents = {a: v for a, v in state.truth.agents.items() if a != "uav_1"}
    state = dataclasses.replace(state, truth=dataclasses.replace(state.truth, agents=agents))
    state, senses = core.sense(state, sc.agent_ids(), streams.cameras)
    assert state.roster == ("uav_0", "uav_2") and "uav_1" not in senses
    # a scenario agent: its cmd is not refused, but it steers nothing
    state, refused = core.receive_cmds(state, [("uav_1", cmd("uav_1", 0, (1.0, 1.0)))])
    assert refused == () and state.ignored == 1
    state, truth = core.advance(state, sc.agent_ids(), streams.truth)
    assert set(truth.agent_states) == {"uav_0", "uav_2"} and truth.silent == ("uav_0", "uav_2")


def test_realtime_holds_the_last_input_and_forgets_it_when_the_agent_leaves():
    sc = scenario()
    state, streams = start(sc, realtime=True)
    ids = sc.agent_ids()
    state, _, truth, _ = step(state, streams, ids, [("uav_0", cmd("uav_0", 0, (1.0, 0.0)))])
    assert truth.silent == ("uav_1", "uav_2")
    # whatever step a cmd is for, the last one counts; uav_0's is held
    state, _, truth, _ = step(state, streams, ids, [("uav_1", cmd("uav_1", 0, (0.0, 1.0)))])
    assert truth.silent == ("uav_2",)
    assert set(state.inputs) == {"uav_0", "uav_1"}
    state, _, truth, _ = step(state, streams, ["uav_1", "uav_2"])
    assert truth.lost == ("uav_0",) and set(state.inputs) == {"uav_1"}
    # back without a new cmd: silent, its old input is not reused
    before = state.truth.agents["uav_0"]
    state, _, truth, _ = step(state, streams, ids)
    assert truth.silent == ("uav_0", "uav_2")
    np.testing.assert_array_equal(state.truth.agents["uav_0"], W.step_agents({"uav_0": before}, {}, sc)["uav_0"])


def test_the_protocol_order_is_enforced():
    sc = scenario()
    state, streams = start(sc)
    with pytest.raises(ValueError, match="before its sense"):
        core.advance(state, [], streams.truth)
    with pytest.raises(ValueError, match="before its sense"):
        core.receive_cmds(state, [])
    sensed, _ = core.sense(state, [], streams.cameras)
    with pytest.raises(ValueError, match="already done"):
        core.sense(sensed, [], streams.cameras)
    assert not state.sensed and state.step == 0  # the old state is untouched


def test_the_final_step_is_flagged():
    sc = scenario(steps=2)
    state, streams = start(sc)
    ids = sc.agent_ids()
    state, senses, _, _ = step(state, streams, ids, all_cmds(ids, 0))
    assert not any(s.final for s in senses.values())
    state, senses = core.sense(state, ids, streams.cameras)
    assert all(s.final for s in senses.values()) and state.step == 1


def run_world(sc, steps, alive_at=lambda k: None):
    state, streams = start(sc)
    ids = sc.agent_ids()
    out = []
    for k in range(steps):
        alive = alive_at(k) or ids
        state, senses, truth, _ = step(state, streams, alive, all_cmds(alive, k, u=(np.sin(k), np.cos(k))))
        out.append((senses, truth))
    return out


def same_truth(a, b):
    return (a.roster == b.roster and a.silent == b.silent and a.lost == b.lost and a.footprints == b.footprints
            and a.agent_states.keys() == b.agent_states.keys()
            and all(np.array_equal(a.agent_states[i], b.agent_states[i]) for i in a.agent_states)
            and all(np.array_equal(a.target_states[i], b.target_states[i]) for i in a.target_states))


def test_the_same_seed_gives_the_same_world_and_draws_the_run_streams():
    sc = scenario(targets=4)
    churn = {4: ["uav_0"], 5: ["uav_0", "uav_2"]}
    a, b = run_world(sc, 12, churn.get), run_world(sc, 12, churn.get)
    assert all(same_truth(x[1], y[1]) for x, y in zip(a, b))
    assert all(x[0][s].detections == y[0][s].detections for x, y in zip(a, b) for s in x[0])
    assert any(x[0][s].detections for x in a for s in x[0])  # the cameras saw something
    other = run_world(scenario(targets=4, seed=14), 12, churn.get)
    assert not same_truth(a[0][1], other[0][1])
    # the streams are the ones the world always used
    start_truth = W.init_truth(sc, stream(sc.seed, "world", "init"))
    for t in start_truth.agents:
        np.testing.assert_array_equal(a[0][1].agent_states[t], start_truth.agents[t])
    fp, dets = camera.sense("uav_0", 0, start_truth.agents["uav_0"], sc.agents.camera, start_truth.targets,
                            stream(sc.seed, "world", "camera", "uav_0"))
    assert a[0][0]["uav_0"].footprint == fp and a[0][0]["uav_0"].detections == dets


# --------------------------------------------------------------- the loop over world.core and agent cores

def reference_team_run(sc, steps):
    """``tests/test_core_loop.py::team_run`` as it was before world.core: the world loop by hand."""
    from agent.core import core_step, new_core

    ids = sc.agent_ids()
    tr = W.init_truth(sc, stream(sc.seed, "world", "init"))
    rng = stream(sc.seed, "world", "truth")
    cams = {a: stream(sc.seed, "world", "camera", a) for a in ids}
    cores = {a: new_core(a, sc) for a in ids}
    shares: dict[str, Share] = {}
    for k in range(steps):
        outs = {}
        for a in ids:
            st = tr.agents[a]
            fp, dets = camera.sense(a, k, st, sc.agents.camera, tr.targets, cams[a])
            sense = Sense(Header("world", k, k * sc.dt_s), a, st.copy(), fp, dets, tuple(ids))
            got = [s for b, s in sorted(shares.items()) if b != a]
            cores[a], outs[a] = core_step(cores[a], sense, got)
        shares = {a: Share(header=Header(a, k, k * sc.dt_s), region=o.region, state=tr.agents[a].copy(),
                           waypoint_m=o.waypoint_m, footprint=o.footprint, detections=o.detections, tracks=o.tracks,
                           map_step=o.map_step, map_digest=o.map_digest, map_summary=o.map_summary,
                           mission_achievement=o.mission_achievement) for a, o in outs.items()}
        yield k, tr, cores, outs
        tr = W.advance_truth(tr, {a: outs[a].u_mps2 for a in ids}, sc, rng)


def test_a_loop_over_world_core_and_agent_cores_gives_what_the_hand_written_loop_gave():
    from test_core_loop import team_run

    sc = scenario(targets=3)  # a first detection at step 21
    seen_target = False
    for (k, tr_a, _, outs_a), (_, tr_b, _, outs_b) in zip(team_run(sc, 30), reference_team_run(sc, 30)):
        for a in tr_a.agents:
            np.testing.assert_array_equal(tr_a.agents[a], tr_b.agents[a])
        for t in tr_a.targets:
            np.testing.assert_array_equal(tr_a.targets[t], tr_b.targets[t])
        for a in outs_a:
            oa, ob = outs_a[a], outs_b[a]
            np.testing.assert_array_equal(oa.u_mps2, ob.u_mps2)
            np.testing.assert_array_equal(oa.waypoint_m, ob.waypoint_m)
            assert (oa.map_digest, oa.footprint, oa.detections) == (ob.map_digest, ob.footprint, ob.detections)
            seen_target |= bool(oa.detections)
    assert k == 29 and seen_target
