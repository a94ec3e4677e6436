"""The pure questions the agent node asks ``agent.step`` around a step: whom lockstep waits
for, whether a step joins late, what a late joiner does with a peer's map."""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.step import joins_late, map_snapshot, new_state, offer_map, stash, step, waiting_for
from common.config import parse_scenario, scenario_to_dict
from common.messages import FaultChange, Header, MissionWeights
from experiments.run.twin import simulate
from test_twin import scenario


def captured(sc, agent="uav_0"):
    """Each ``(state, inbox)`` the twin hands ``agent``'s steps, by step."""
    seen = {}

    def keep(state, inbox):
        if state.me == agent:
            seen[inbox.sense.header.step] = (state, inbox)

    simulate(sc, "step-questions", lambda t, key, payload: None, on_agent_step=keep)
    return seen


def test_lockstep_waits_for_the_expected_shares_not_yet_stashed():
    sc = scenario(agents=3, steps=4)
    state, inbox = captured(sc)[2]
    sense = inbox.sense
    assert waiting_for(state, sense) == {"uav_1", "uav_2"}
    assert waiting_for(state, sense, gone=frozenset({"uav_2"})) == {"uav_1"}
    one = stash(state, [a for a in inbox.shares if a[0] == "uav_1"])
    assert waiting_for(one, sense) == {"uav_2"}
    assert waiting_for(stash(state, inbox.shares), sense) == frozenset()
    # a share the step consumes without having it was expected: it counts late
    _, out = step(one, dataclasses.replace(inbox, shares=()))
    assert out.late == {"uav_2"} and out.share.stats.late == 1


def test_lockstep_does_not_wait_for_a_share_the_fault_model_drops():
    data = scenario_to_dict(scenario(agents=3, steps=4))
    data["comm"]["links"] = {"uav_2>uav_0": 1.0}
    state, inbox = captured(parse_scenario(data))[2]
    assert waiting_for(state, inbox.sense) == {"uav_1"}
    _, out = step(stash(state, inbox.shares), inbox)
    assert out.late == frozenset() and out.share.stats.dropped >= 1


def test_a_late_joiner_adopts_a_peer_map_of_the_step_before_only():
    sc = scenario(agents=2, steps=4)
    peer_state, peer_inbox = captured(sc, "uav_1")[3]
    peer_after, _ = step(peer_state, peer_inbox)
    snap = map_snapshot(peer_after)  # uav_1 after step 3: the map of step 2
    _, inbox = captured(sc)[3]
    fresh = new_state("uav_0", sc, False)
    assert joins_late(fresh, inbox.sense)
    assert not joins_late(fresh, dataclasses.replace(inbox.sense, header=dataclasses.replace(inbox.sense.header,
                                                                                          step=0)))
    again, verdict = offer_map(fresh, "uav_1", snap, 4)  # lockstep at 4 needs the map of step 3
    assert verdict == "not ready" and again is fresh
    other_grid = dataclasses.replace(snap, knowledge=np.zeros((4, 4), dtype=snap.knowledge.dtype))
    refused, verdict = offer_map(fresh, "uav_1", other_grid, 3)
    assert verdict == "unusable" and refused.receive.links["uav_1"].malformed == 1
    adopted, verdict = offer_map(fresh, "uav_1", snap, 3)
    assert verdict == "adopted" and adopted.core.knowledge.step == 2
    np.testing.assert_array_equal(adopted.core.knowledge.values, snap.knowledge)


def test_operator_changes_in_the_inbox_apply_at_their_step_and_are_logged():
    sc = scenario(agents=3, steps=4)
    state, inbox = captured(sc)[2]
    weights = MissionWeights(header=Header("operator", 2, 2.0), weights={"target_attraction": 2.0})
    later = MissionWeights(header=Header("operator", 3, 3.0), weights={"target_attraction": 5.0})
    cut = FaultChange(header=Header("operator", 2, 2.0), loss=1.0)
    after, out = step(state, dataclasses.replace(inbox, controls=(weights, later, cut)))
    assert out.log == ("step 2: fault model now " + str(after.receive.faults),
                       "step 2: new weights {'target_attraction': 2.0} from operator")
    assert after.receive.faults.loss == 1.0 and after.core.params.planner.weights.target_attraction == 2.0
    assert out.share.stats.dropped == state.receive.total.dropped + 2  # both peers' shares of step 1 cut
    _, plain = step(state, inbox)
    assert plain.log == () and plain.share.stats.dropped == state.receive.total.dropped
