"""The agent's receive rules (agent.receive): expected peers, counting, control steps, Sense acceptance."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agent import receive as R
from agent.core import core_step, new_core, new_workspace, with_weights
from common import codec
from common.config import CommChange, load_scenario
from common.faults import LinkFaults, delivered
from common.messages import FaultChange, Footprint, Header, LinkStats, MapSnapshot, MissionWeights, Sense, Share

DEFAULT = Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "default.toml"


def scenario(agents=4, loss=0.0, seed=7):
    return load_scenario(DEFAULT).with_overrides(agents=agents, targets=0, seed=seed, loss=loss)


def region_of(sc):
    return sc.region().name


def sense(sc, agent, k, roster=None, sender="world"):
    fp = Footprint(agent, k, (0.0, 1000.0), sc.agents.camera.half_width_m, sc.agents.camera.sigma_disc_m,
                   sc.agents.camera.sigma_lens)
    ids = tuple(sc.agent_ids()) if roster is None else tuple(roster)
    return Sense(Header(sender, k, float(k)), agent, np.array([0.0, 1000.0, 0.0, 0.0]), fp, (), ids)


def share(sc, sender, k, region=None, header_sender=None):
    fp = Footprint(sender, k, (100.0, 900.0), sc.agents.camera.half_width_m, sc.agents.camera.sigma_disc_m,
                   sc.agents.camera.sigma_lens)
    return Share(Header(header_sender or sender, k, float(k)), region or region_of(sc), np.array([100.0, 900.0, 0, 0]),
                 np.array([100.0, 900.0]), fp, (), (), k - 1, "", np.zeros((10, 16)), 0.0)


def step(rs, sc, k, roster=None, arrivals=None):
    """One step of the rules with every peer's share of k - 1 (or ``arrivals``) stashed first."""
    ids = sc.agent_ids() if roster is None else roster
    if arrivals is None:
        arrivals = [(p, share(sc, p, k - 1)) for p in ids if p != rs.me] if k else []
    rs = R.stash(rs, arrivals)
    rs, s = R.take_sense(rs, [sense(sc, rs.me, k, ids)])
    assert s is not None
    rs, weights = R.begin_step(rs, s)
    rs, shares = R.consume(rs)
    return rs, shares, weights


# --------------------------------------------------------------------------- expected peers


def test_expected_peers_are_in_both_rosters_and_delivered_by_the_fault_model():
    sc = scenario(agents=5)
    faults = LinkFaults(loss=0.0, links={"uav_3>uav_0": 1.0})
    rs = dataclasses.replace(R.new_state("uav_0", sc, realtime=False), faults=faults)
    rs, _ = R.begin_step(rs, sense(sc, "uav_0", 0, ["uav_0", "uav_1", "uav_2", "uav_3"]))
    assert rs.candidates == rs.expected == frozenset()  # step 0: no shares of step -1
    rs, _ = R.begin_step(rs, sense(sc, "uav_0", 1, ["uav_0", "uav_1", "uav_3", "uav_4"]))
    # uav_2 left, uav_4 joined (no share of step 0), uav_3's link drops everything
    assert rs.candidates == {"uav_1", "uav_3"} and rs.expected == {"uav_1"}
    assert R.missing(rs) == {"uav_1"}
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 0))])
    assert R.missing(rs) == frozenset()
    # a step that does not follow ours (late join, gap): no previous roster, nobody expected
    rs, _ = R.begin_step(rs, sense(sc, "uav_0", 5))
    assert rs.candidates == rs.expected == frozenset()


def test_realtime_expects_nobody():
    sc = scenario()
    rs = R.new_state("uav_0", sc, realtime=True)
    rs, _ = R.begin_step(rs, sense(sc, "uav_0", 0))
    rs, _ = R.begin_step(rs, sense(sc, "uav_0", 1))
    assert rs.expected == frozenset() and R.missing(rs) == frozenset()


# --------------------------------------------------------------------------- counting


def test_delivered_and_dropped_follow_the_seeded_fault_model_exactly():
    sc = scenario(agents=5, loss=0.4, seed=11)
    rs = R.new_state("uav_0", sc, realtime=False)
    peers = sc.agent_ids()[1:]
    want = {p: LinkStats() for p in peers}
    for k in range(40):
        rs, shares, _ = step(rs, sc, k)
        got = {(s.header.step, s.header.sender) for s in shares}
        assert got == {(k - 1, p) for p in peers if k and delivered(rs.faults, sc.seed, p, "uav_0", k - 1)}
        assert [(s.header.step, s.header.sender) for s in shares] == sorted(got)
        for p in peers:
            if k:
                ok = delivered(rs.faults, sc.seed, p, "uav_0", k - 1)
                want[p] = dataclasses.replace(want[p], delivered=want[p].delivered + ok,
                                              dropped=want[p].dropped + (not ok))
    assert R.link_stats(rs) == want
    total = rs.total
    assert total.delivered + total.dropped == 39 * 4 and total.late == total.malformed == 0
    assert 0.4 * 156 - 25 < total.dropped < 0.4 * 156 + 25


def test_a_dropped_peer_counts_as_dropped_whether_or_not_its_share_arrived():
    sc = scenario(agents=3)
    faults = LinkFaults(links={"uav_2>uav_0": 1.0})
    base = dataclasses.replace(R.new_state("uav_0", sc, realtime=False), faults=faults)
    base, _, _ = step(base, sc, 0)
    arrived, _, _ = step(base, sc, 1)
    absent, _, _ = step(base, sc, 1, arrivals=[("uav_1", share(sc, "uav_1", 0))])
    for rs in (arrived, absent):
        assert rs.links["uav_2"] == LinkStats(dropped=1) and rs.links["uav_1"] == LinkStats(delivered=1)
    # and when it turns up afterwards it is not counted again
    later = R.stash(absent, [("uav_2", share(sc, "uav_2", 0))])
    assert later.links["uav_2"] == LinkStats(dropped=1)


def test_late_is_a_missing_expected_share_or_one_after_its_step_counted_once():
    sc = scenario(agents=3)
    rs = R.new_state("uav_0", sc, realtime=False)
    rs, _, _ = step(rs, sc, 0)
    # uav_2's share of step 0 is not there when step 1 consumes it
    rs, shares, _ = step(rs, sc, 1, arrivals=[("uav_1", share(sc, "uav_1", 0))])
    assert [s.header.sender for s in shares] == ["uav_1"]
    assert rs.links["uav_2"] == LinkStats(late=1) and rs.total == LinkStats(delivered=1, late=1)
    # it arrives now, twice: already counted
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 0))] * 2)
    assert rs.links["uav_2"] == LinkStats(late=1)
    # a repeat of a delivered share: that (step, sender) is counted already
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 0))])
    assert rs.links["uav_1"] == LinkStats(delivered=1)
    # step 2 without uav_2 in the roster: its share of step 1 is nobody's expected one, and
    # counts late when it comes after step 2 consumed step 1, once however often it comes
    rs, _, _ = step(rs, sc, 2, roster=["uav_0", "uav_1"])
    assert rs.links["uav_2"] == LinkStats(late=1) and rs.links["uav_1"] == LinkStats(delivered=2)
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 1))])
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 1))])
    assert rs.links["uav_2"] == LinkStats(late=2)
    # a stashed share older than the consumed step (after a gap) is late too, and not given
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 3))])
    rs, _ = R.begin_step(rs, sense(sc, "uav_0", 5))
    rs, shares = R.consume(rs)
    assert shares == () and rs.links["uav_1"] == LinkStats(delivered=2, late=1)
    assert rs.total.late == 3


def test_stash_drops_what_the_agent_cannot_apply():
    sc = scenario(agents=3)
    rs = R.new_state("uav_0", sc, realtime=False)
    rs = R.stash(rs, [
        ("uav_0", share(sc, "uav_0", 0)),                        # own: ignored, not counted
        ("uav_1", None),                                         # failed decoding
        ("uav_1", share(sc, "uav_2", 0)),                        # key names another sender
        ("uav_9", share(sc, "uav_9", 0)),                        # not in the team
        ("uav_2", share(sc, "uav_2", 0, region="elsewhere")),    # another region
        ("uav_2", share(sc, "uav_2", 0)),                        # fine
    ])
    assert rs.links == {"uav_1": LinkStats(malformed=2), "uav_9": LinkStats(malformed=1),
                        "uav_2": LinkStats(malformed=1)}
    assert list(rs.pending) == [(0, "uav_2")]
    # one sender cannot hold more than PENDING_PER_SENDER waiting shares: its newest steps go
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", k)) for k in range(R.PENDING_PER_SENDER + 3)])
    waiting = sorted(k for k in rs.pending if k[1] == "uav_1")
    assert waiting == [(k, "uav_1") for k in range(R.PENDING_PER_SENDER)]
    assert rs.links["uav_1"].malformed == 2 + 3


def test_realtime_consumes_everything_up_to_the_step_and_nothing_is_late():
    sc = scenario(agents=3)
    rs = R.new_state("uav_0", sc, realtime=True)
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 4)), ("uav_2", share(sc, "uav_2", 2)),
                      ("uav_1", share(sc, "uav_1", 9))])
    rs, s = R.take_sense(rs, [sense(sc, "uav_0", 5)])
    rs, _ = R.begin_step(rs, s)
    rs, shares = R.consume(rs)
    assert [(x.header.step, x.header.sender) for x in shares] == [(2, "uav_2"), (4, "uav_1")]
    assert list(rs.pending) == [(9, "uav_1")] and rs.total == LinkStats(delivered=2)
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 1))])
    assert rs.total.late == 0 and (1, "uav_2") in rs.pending


# --------------------------------------------------------------------------- control


def weights(step, sender, **w):
    return MissionWeights(Header(sender, step, float(step)), dict(w))


def test_control_changes_apply_at_their_step_in_step_then_sender_order():
    sc = scenario(agents=3)
    rs = R.new_state("uav_0", sc, realtime=False)
    rs = R.stash_control(rs, [weights(3, "op_b", target_attraction=2.0), weights(3, "op_a", target_attraction=1.0),
                              weights(2, "op_z", region_exploration=5.0),
                              FaultChange(Header("op", 2, 2.0), links={"uav_1>uav_0": 1.0})])
    applied = {}
    for k in range(5):
        rs, _, ws = step(rs, sc, k)
        applied[k] = [(w.header.step, w.header.sender) for w in ws]
        if k == 2:
            # the fault change holds from step 2 on: uav_1's share of step 1 is not waited for
            assert rs.expected == {"uav_2"} and rs.links["uav_1"].dropped == 1
    assert applied == {0: [], 1: [], 2: [(2, "op_z")], 3: [(3, "op_a"), (3, "op_b")], 4: []}
    core = new_core("uav_0", sc)
    for w in (weights(3, "op_a", target_attraction=1.0), weights(3, "op_b", target_attraction=2.0)):
        core = with_weights(core, w.weights)
    assert core.params.weights.target_attraction == 2.0


def test_a_control_change_for_a_step_already_begun_is_dropped_in_lockstep_only():
    sc = scenario(agents=2)
    rs = R.new_state("uav_0", sc, realtime=False)
    rs, _, _ = step(rs, sc, 0)
    rs, _, _ = step(rs, sc, 1)
    rs = R.stash_control(rs, [weights(1, "op", agent_repulsion=2.0), weights(0, "op", agent_repulsion=2.0), None,
                              share(sc, "uav_1", 0)])
    assert rs.control == () and rs.links == {"operator": LinkStats(malformed=4), "uav_1": LinkStats(delivered=1)}
    rt = R.new_state("uav_0", sc, realtime=True)
    rt, _ = R.begin_step(rt, sense(sc, "uav_0", 7))
    rt = R.stash_control(rt, [weights(1, "op", agent_repulsion=2.0)])
    rt, ws = R.begin_step(rt, sense(sc, "uav_0", 8))
    assert len(ws) == 1 and rt.total.malformed == 0


def test_scheduled_link_changes_of_the_scenario_take_the_operators_path():
    sc = scenario(agents=2)
    sc = dataclasses.replace(sc, comm=dataclasses.replace(sc.comm, changes=(CommChange(step=3, loss=1.0),)))
    rs = R.new_state("uav_0", sc, realtime=False)
    assert [(c.header.sender, c.header.step) for c in rs.control] == [("scenario", 3)]
    for k in range(5):
        rs, shares, _ = step(rs, sc, k)
        assert rs.faults.loss == (1.0 if k >= 3 else sc.comm.loss)
        assert len(shares) == (1 if 1 <= k < 3 else 0)


# --------------------------------------------------------------------------- Sense, maps


def test_sense_is_taken_only_for_me_from_the_world_after_my_step():
    sc = scenario(agents=2)
    rs = R.new_state("uav_0", sc, realtime=False)
    rs, s = R.take_sense(rs, [sense(sc, "uav_1", 0), sense(sc, "uav_0", 0, sender="uav_1"), None])
    assert s is None and rs.links == {"world": LinkStats(malformed=3)}
    rs, s = R.take_sense(rs, [sense(sc, "uav_0", 1), sense(sc, "uav_0", 2)])
    assert s.header.step == 2 and rs.total.malformed == 3   # the older one is superseded, not counted
    rs, _ = R.begin_step(rs, s)
    rs, s = R.take_sense(rs, [sense(sc, "uav_0", 2), sense(sc, "uav_0", 1)])
    assert s is None and rs.total.malformed == 5
    assert R.sense_applies(rs, sense(sc, "uav_0", 3))


def test_a_peer_map_must_be_of_our_region_and_grid_and_of_the_step_before():
    sc = scenario(agents=2)
    rs = R.new_state("uav_0", sc, realtime=False)
    shape = sc.region().to_grid().shape

    def snap(region=region_of(sc), shape=shape, step=4):
        return MapSnapshot(Header("uav_1", step + 1, 0.0), region, step, "", np.zeros(shape))
    assert R.map_usable(rs, snap(), shape) and R.map_ready(rs, snap(), 5)
    assert not R.map_usable(rs, snap(region="elsewhere"), shape)
    assert not R.map_usable(rs, snap(shape=(shape[0] - 1, shape[1])), shape)
    assert not R.map_ready(rs, snap(step=3), 5)
    assert R.map_ready(R.new_state("uav_0", sc, realtime=True), snap(step=3), 5)


def test_unknown_counter_is_refused():
    with pytest.raises(ValueError, match="unknown link counter"):
        R.count(R.new_state("uav_0", scenario(), False), "uav_1", "lost")


# --------------------------------------------------------------------------- the call order, as a twin drives it


def run_team(sc, steps, shuffle=None):
    """Agents driven by the documented call order, every message through encode/decode.

    ``shuffle(k, agent, arrivals)`` reorders and batches the arrivals (as the mesh might).
    """
    ids = sc.agent_ids()
    cores = {a: new_core(a, sc) for a in ids}
    ws = {a: new_workspace(cores[a]) for a in ids}
    rss = {a: R.new_state(a, sc, realtime=False) for a in ids}
    wire: dict[str, bytes] = {}
    published = []
    for k in range(steps):
        new_wire = {}
        for i, a in enumerate(ids):
            rs = rss[a]
            arrivals = [(b, codec.decode(p, "share")) for b, p in sorted(wire.items()) if b != a]
            batches = shuffle(k, a, arrivals) if shuffle else [arrivals]
            for batch in batches:
                rs = R.stash(rs, batch)
            st = np.array([200.0 * i - 300.0, 900.0 + 10 * k, 3.0, 0.0])
            s = dataclasses.replace(sense(sc, a, k), state=st,
                                    footprint=dataclasses.replace(sense(sc, a, k).footprint, center_m=tuple(st[:2])))
            rs, s = R.take_sense(rs, [codec.decode(codec.encode(s), "sense")])
            rs, wts = R.begin_step(rs, s)
            assert not R.missing(rs)
            rs, shares = R.consume(rs)
            cores[a], out = core_step(cores[a], s, shares, ws[a])
            msg = Share(Header(a, k, s.header.t_s), out.region, s.state, out.waypoint_m, out.footprint,
                        out.detections, out.tracks, out.map_step, out.map_digest, out.map_summary,
                        out.mission_achievement, stats=rs.total)
            new_wire[a] = codec.encode(msg)
            rss[a] = rs
        wire = new_wire
        published.append(dict(wire))
    return published, rss


def test_the_documented_call_order_is_deterministic_whatever_the_arrival_order():
    sc = scenario(agents=4, loss=0.3, seed=5)
    plain, rss = run_team(sc, 8)

    def scrambled(k, agent, arrivals):
        arrivals = arrivals[::-1]
        return [arrivals[:1], [], arrivals[1:]] + [arrivals]   # duplicates too
    again, rss2 = run_team(sc, 8, scrambled)
    assert plain == again
    for a in sc.agent_ids():
        assert R.link_stats(rss[a]) == R.link_stats(rss2[a])
        t = rss[a].total
        assert t.delivered + t.dropped == 7 * 3 and t.late == t.malformed == 0
