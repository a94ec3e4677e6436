"""The agent's receive rules (agent.receive): expected peers, counting, control steps, Sense acceptance."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from agent import receive as R
from agent.core import core_step, new_core, new_workspace, with_weights
from common import codec
from common.config import CommChange, load_scenario
from common.faults import (LinkFaults, LinkParams, Partition, burst_lost, burst_params, burst_state, delay_of,
                           delivered, in_range, params_of)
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
    # it arrives now, twice: already counted (stale: outside the link counters)
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 0))] * 2)
    assert rs.links["uav_2"] == LinkStats(late=1) and rs.stale == {"uav_2": 2}
    # a repeat (a replay) of a delivered share: that (step, sender) is counted already
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 0))])
    assert rs.links["uav_1"] == LinkStats(delivered=1) and rs.stale == {"uav_1": 1, "uav_2": 2}
    # step 2 without uav_2 in the roster: its share of step 1 is nobody's expected one, and
    # counts late when it comes after step 2 consumed step 1, once however often it comes
    rs, _, _ = step(rs, sc, 2, roster=["uav_0", "uav_1"])
    assert rs.links["uav_2"] == LinkStats(late=1) and rs.links["uav_1"] == LinkStats(delivered=2)
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 1))])
    rs = R.stash(rs, [("uav_2", share(sc, "uav_2", 1))])
    assert rs.links["uav_2"] == LinkStats(late=2) and rs.stale["uav_2"] == 3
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
    assert core.params.planner.weights.target_attraction == 2.0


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


# --------------------------------------------------------------------------- the link models in the rules (issue 11)


def with_faults(sc, me, realtime=False, **kw):
    return dataclasses.replace(R.new_state(me, sc, realtime=realtime), faults=LinkFaults(**kw))


def placed_share(sc, sender, k, xy):
    s = share(sc, sender, k)
    return dataclasses.replace(s, state=np.array([xy[0], xy[1], 0.0, 0.0]))


def placed_sense(sc, agent, k, xy, roster=None):
    return dataclasses.replace(sense(sc, agent, k, roster), state=np.array([xy[0], xy[1], 0.0, 0.0]))


def rules_step(rs, sc, k, arrivals, xy=(0.0, 1000.0), now_s=None):
    rs = R.stash(rs, arrivals, now_s)
    rs, s = R.take_sense(rs, [placed_sense(sc, rs.me, k, xy)])
    rs, _ = R.begin_step(rs, s)
    rs, out = R.consume(rs, now_s)
    return rs, out


def test_delay_in_lockstep_hands_a_share_of_step_j_to_the_core_at_j_plus_1_plus_d():
    sc = scenario(agents=3)
    for d in (0, 1, 2, 5):
        rs = with_faults(sc, "uav_0", params=LinkParams(delay_steps=d))
        got = {}
        for k in range(20):
            rs, out = rules_step(rs, sc, k, [(p, share(sc, p, k - 1)) for p in ("uav_1", "uav_2")] if k else [])
            for m in out:
                got[(m.header.step, m.header.sender)] = k
        # every share of steps 0..18 used exactly at step j + 1 + d, none lost, none late
        assert got == {(j, p): j + 1 + d for j in range(19 - d) for p in ("uav_1", "uav_2")}
        assert rs.total == LinkStats(delivered=2 * (19 - d))
        assert rs.delayed_total == (2 * 19 if d else 0) and rs.delayed == ({"uav_1": 19, "uav_2": 19} if d else {})
        assert len(rs.held) == 2 * d


def test_jittered_delay_per_share_is_the_models_draw():
    sc = scenario(agents=2)
    p = LinkParams(delay_steps=1, delay_jitter_steps=3)
    rs = with_faults(sc, "uav_0", params=p)
    got = {}
    for k in range(40):
        rs, out = rules_step(rs, sc, k, [("uav_1", share(sc, "uav_1", k - 1))] if k else [])
        got.update({m.header.step: k for m in out})
    want = {j: j + 1 + delay_of(sc.seed, "uav_1", "uav_0", j, p) for j in range(39)}
    assert got == {j: k for j, k in want.items() if k < 40}
    assert len(set(want.values())) > 1 and {k - j - 1 for j, k in want.items()} <= {1, 2, 3, 4}


def test_gilbert_elliott_in_the_rules_is_the_pure_chain_and_not_waited_for():
    sc = scenario(agents=3, seed=4)
    p = LinkParams(**burst_params(0.3, 4.0))
    rs = with_faults(sc, "uav_0", params=p)
    for k in range(60):
        rs = R.stash(rs, [(q, share(sc, q, k - 1)) for q in ("uav_1", "uav_2")] if k else [])
        rs, s = R.take_sense(rs, [sense(sc, "uav_0", k)])
        rs, _ = R.begin_step(rs, s)
        want = {q for q in ("uav_1", "uav_2") if k and not burst_lost(
            sc.seed, q, "uav_0", k - 1, p, burst_state(sc.seed, q, "uav_0", k - 1, p))}
        assert rs.expected == want
        rs, out = R.consume(rs)
        assert {m.header.sender for m in out} == want
    assert rs.burst["uav_1"][0] == 58  # the memo: one step of the chain per step
    assert 0 < rs.total.dropped < rs.total.delivered


def test_range_in_the_rules_uses_the_positions_the_two_shared():
    sc = scenario(agents=2, seed=8)
    p = LinkParams(range_d50_m=500.0, range_width_m=150.0, range_cutoff_m=800.0)
    rs = with_faults(sc, "uav_0", params=p)
    got, want, far = [], [], []
    for k in range(150):
        me = (0.0, 10.0 * k)                  # our position at step k
        peer_xy = (6.0 * k, 10.0 * (k - 1))  # the peer's at k - 1
        rs, out = rules_step(rs, sc, k, [("uav_1", placed_share(sc, "uav_1", k - 1, peer_xy))] if k else [], xy=me)
        if k:
            # the distance at the share's step: our position of step k - 1
            d = math.hypot(peer_xy[0] - 0.0, peer_xy[1] - 10.0 * (k - 1))
            want.append(in_range(sc.seed, "uav_1", "uav_0", k - 1, p, d))
            got.append(bool(out))
            if d > 800.0:
                far.append(bool(out))
    assert got == want and any(got) and not all(got)
    assert far and not any(far)  # beyond the cut-off: nothing
    assert rs.expected == {"uav_1"}  # the range model needs the share: lockstep waits for it


def test_bandwidth_in_the_rules_drops_a_share_over_the_budget():
    sc = scenario(agents=3)
    rs = with_faults(sc, "uav_0", params=LinkParams(bandwidth_bytes_per_step=1000))
    rs, _ = rules_step(rs, sc, 0, [])
    rs, out = rules_step(rs, sc, 1, [("uav_1", share(sc, "uav_1", 0), 1000), ("uav_2", share(sc, "uav_2", 0), 1001)])
    assert [m.header.sender for m in out] == ["uav_1"]
    assert rs.links["uav_2"] == LinkStats(dropped=1) and rs.links["uav_1"] == LinkStats(delivered=1)


def test_partitions_drop_exactly_the_cross_group_links_in_their_window():
    sc = scenario(agents=4)
    part = Partition((("uav_0", "uav_1"), ("uav_2", "uav_3")), from_step=5, to_step=10)
    ids = sc.agent_ids()
    for me in ids:
        rs = with_faults(sc, me, partitions=(part,))
        got = set()
        for k in range(15):
            rs, out = rules_step(rs, sc, k, [(p, share(sc, p, k - 1)) for p in ids if p != me] if k else [])
            got |= {(m.header.step, m.header.sender) for m in out}
        cut = {(j, p) for j in range(5, 10) for p in ids if (p in ("uav_0", "uav_1")) != (me in ("uav_0", "uav_1"))}
        assert got == {(j, p) for j in range(14) for p in ids if p != me} - cut
        assert rs.total.dropped == len(cut) == 10


LIVE_CHANGES = {
    "burst": dict(params={"burst_p_gb": 1.0, "burst_p_bg": 0.0}),   # bad from the change on, for good
    "range": dict(params={"range_d50_m": 1.0}),                     # nobody in range
    "bandwidth": dict(params={"bandwidth_bytes_per_step": 10}),
    "partition": dict(partition=(("uav_0",), ("uav_1",), ("uav_2",), ("uav_3",))),
    "delay": dict(params={"delay_steps": 3}),
    "per_link": dict(link_params={"*>*": {"delay_steps": 3}}),
}


@pytest.mark.parametrize("model", sorted(LIVE_CHANGES))
def test_a_live_change_of_each_model_takes_effect_at_its_step_on_every_agent(model):
    sc = scenario(agents=4)
    ids = sc.agent_ids()
    change = FaultChange(Header("operator", 6, 6.0), **LIVE_CHANGES[model])
    for me in ids:
        rs = R.new_state(me, sc, realtime=False)
        used = {}
        for k in range(12):
            if k == 2:  # the operator's change arrives early, for step 6
                rs = R.stash_control(rs, [change])
            arrivals = [(p, placed_share(sc, p, k - 1, (500.0, 500.0)), 2000) for p in ids if p != me] if k else []
            rs, out = rules_step(rs, sc, k, arrivals)
            used.update({(m.header.step, m.header.sender): k for m in out})
        # up to the shares of step 4 (used at step 5) nothing changed; from step 6 on (the shares of
        # step 5) the new model holds: lost, or 3 steps late
        for j in range(11):
            for p in ids:
                if p == me:
                    continue
                if j < 5:
                    assert used.get((j, p)) == j + 1, (me, j, p)
                elif model in ("delay", "per_link"):
                    assert used.get((j, p), 99) == j + 4 or j + 4 >= 12, (me, j, p, used.get((j, p)))
                else:
                    assert (j, p) not in used, (me, j, p)


def test_realtime_wall_clock_delay_holds_until_the_time():
    sc = scenario(agents=2)
    rs = with_faults(sc, "uav_0", realtime=True, params=LinkParams(delay_wall_s=0.5))
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 3))], now_s=100.0)
    rs, s = R.take_sense(rs, [sense(sc, "uav_0", 4)])
    rs, _ = R.begin_step(rs, s)
    rs, out = R.consume(rs, now_s=100.2)
    assert out == () and rs.delayed_total == 1 and rs.total.delivered == 0
    rs, s = R.take_sense(rs, [sense(sc, "uav_0", 5)])
    rs, _ = R.begin_step(rs, s)
    rs, out = R.consume(rs, now_s=100.5)
    assert [m.header.step for m in out] == [3] and rs.total.delivered == 1 and rs.total.late == 0


def test_scenario_models_reach_the_rules():
    sc = load_scenario(DEFAULT)
    from common.config import parse_scenario, scenario_to_dict
    data = scenario_to_dict(sc)
    data["comm"].update({"delay": {"steps": 2}, "burst": {"mean_loss": 0.1, "burst_steps": 2.0},
                         "overrides": [{"link": "uav_0>*", "range": {"d50_m": 300.0}}],
                         "partitions": [{"groups": [["uav_0"]], "from_step": 3, "to_step": 7}],
                         "changes": [{"step": 9, "bandwidth": {"bytes_per_step": 500}}]})
    sc = parse_scenario(data)
    rs = R.new_state("uav_1", sc, realtime=False)
    assert rs.faults.params.delay_steps == 2 and rs.faults.params.burst_p_bg == 0.5
    assert params_of(rs.faults, "uav_0", "uav_1").range_d50_m == 300.0
    assert rs.faults.partitions == (Partition((("uav_0",),), 3, 7),)
    assert [c.params for c in rs.control] == [{"bandwidth_bytes_per_step": 500}]


def test_with_every_new_model_off_decisions_are_bernoulli_exactly():
    sc = scenario(agents=4, loss=0.35, seed=21)
    rs = R.new_state("uav_0", sc, realtime=False)
    assert rs.faults.params == LinkParams() and rs.faults.partitions == () and not rs.faults.link_params
    for k in range(30):
        rs, out = rules_step(rs, sc, k, [(p, share(sc, p, k - 1), 10 ** 6) for p in sc.agent_ids()[1:]] if k else [])
        assert {m.header.sender for m in out} == {p for p in sc.agent_ids()[1:] if k and delivered(
            rs.faults, sc.seed, p, "uav_0", k - 1)}
    assert rs.delayed_total == 0 and rs.burst == {}


@pytest.mark.parametrize("model", ["loss", "burst", "partition", "delay", "range"])
def test_consume_takes_begin_steps_decisions_as_a_fresh_decision_would(model):
    """fate reuses begin_step's decisions of the content-free models (``ReceiveState.decided``):
    the same fate as deciding again, for every candidate and step, under each model."""
    sc = scenario(agents=5, seed=3)
    kw = {"loss": dict(loss=0.4), "burst": dict(params=LinkParams(**burst_params(0.3, 3.0))),
          "partition": dict(partitions=(Partition((("uav_0", "uav_1"), ("uav_2", "uav_3", "uav_4")), 4, 9),)),
          "delay": dict(params=LinkParams(delay_steps=1, delay_jitter_steps=2)),
          "range": dict(params=LinkParams(range_d50_m=150.0, range_width_m=40.0))}[model]
    rs = with_faults(sc, "uav_0", **kw)
    fates = set()
    for k in range(30):
        rs = R.stash(rs, [(p, placed_share(sc, p, k - 1, (100.0 * i, 1000.0))) for i, p in
                          enumerate(sc.agent_ids()) if p != "uav_0"] if k else [])
        rs, s = R.take_sense(rs, [placed_sense(sc, "uav_0", k, (0.0, 1000.0))])
        rs, _ = R.begin_step(rs, s)
        assert rs.decided[0] == k - 1 and set(rs.decided[2]) == rs.candidates
        fresh = dataclasses.replace(rs, decided=())
        for (j, p), msg in sorted(rs.pending.items()):
            got = R.fate(rs, p, msg, None, R._Chains(rs))
            assert got == R.fate(fresh, p, msg, None, R._Chains(fresh)), (k, p)
            fates.add(got)
        rs, _ = R.consume(rs)
    assert len(fates) > 1 and (model == "delay") != (None in fates)  # the model decided both ways


def test_settled_keys_are_forgotten_after_the_memory_and_a_replay_is_stale_either_way():
    sc = scenario(agents=2)
    rs = R.new_state("uav_0", sc, realtime=False)
    for k in range(R.SETTLED_MEMORY_STEPS + 5):
        rs, _, _ = step(rs, sc, k)
    assert min(rs.settled) > rs.consumed_step - R.SETTLED_MEMORY_STEPS
    assert all(isinstance(s, frozenset) for s in rs.settled.values())
    total = rs.total
    remembered, forgotten = rs.consumed_step - 1, rs.consumed_step - R.SETTLED_MEMORY_STEPS
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", remembered))] * 2)
    assert rs.total == total and rs.stale == {"uav_1": 2}  # delivered at its step: settled
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", forgotten))] * 2)
    assert rs.total == total and rs.stale == {"uav_1": 4}  # forgotten: nothing of it is waited for
    assert (forgotten, "uav_1") not in rs.pending
    # a replay of the whole run so far changes none of what the core is given next
    replayed = R.stash(rs, [("uav_1", share(sc, "uav_1", k)) for k in range(rs.consumed_step + 1)])
    assert replayed.total == total and replayed.pending == rs.pending
    assert replayed.stale == {"uav_1": 4 + rs.consumed_step + 1}
    assert R.consume(R.begin_step(replayed, sense(sc, "uav_0", rs.step + 1))[0])[1] == ()


def test_realtime_counts_nothing_stale():
    sc = scenario(agents=2)
    rs = R.new_state("uav_0", sc, realtime=True)
    rs, _, _ = step(rs, sc, 0)
    rs, shares, _ = step(rs, sc, 1)
    rs = R.stash(rs, [("uav_1", share(sc, "uav_1", 0))])
    assert rs.stale == {}
