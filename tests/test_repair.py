"""Information that is late but not lost (issue 11, item 2): exact late footprints, retransmission
and anti-entropy repair, in the pure closed loop (tests/test_core_loop.py's ``team_run``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import agent.core as core_module
from agent import knowledge
from agent.receive import new_state
from common.config import load_scenario, parse_scenario, scenario_to_dict
from common.faults import partitioned
from test_core_loop import team_run

DEFAULT = Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "default.toml"
SPLIT, HEAL = 40, 80
REPAIRED_WITHIN_STEPS = 20


def partitioned_scenario(sc):
    """``sc`` with a 50/50 partition from SPLIT to HEAL (``[[comm.partitions]]``) and the rule
    that drops shares across it: the receive rules' own fault model (``common.faults``)."""
    data = scenario_to_dict(sc)
    data["comm"]["partitions"] = [{"groups": [["uav_0", "uav_1"], ["uav_2", "uav_3"]],
                                   "from_step": SPLIT, "to_step": HEAL}]
    sc = parse_scenario(data, "partition")
    faults = new_state("uav_0", sc, False).faults
    return sc, lambda sender, receiver, step: partitioned(faults, sender, receiver, step)


def fly(sc, steps: int, drop, *, repair: bool = False, retransmit_steps: int = 0):
    """Per step after the first: the largest relative difference between an agent's map and
    the map of every footprint the team took (what each map holds with no loss), and the
    cores at the end."""
    def make(agent_id, scenario):
        c = core_module.new_core(agent_id, scenario)
        return dataclasses.replace(c, params=dataclasses.replace(c.params, repair=repair,
                                                                 retransmit_steps=retransmit_steps))
    union = knowledge.new_map(sc.region())
    previous: list = []
    divergence = {}
    for k, _, cores, outs in team_run(sc, steps, drop=drop, make_core=make):
        if k >= 1:
            union = knowledge.advance(union, previous, sc.knowledge, k - 1)
            scale = float(union.values.max())
            divergence[k] = max(float(np.abs(c.knowledge.values - union.values).max()) for c in cores.values()) / scale
        previous = [o.footprint for o in outs.values()]
    return divergence, cores


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(DEFAULT).with_overrides(agents=4, targets=2, seed=3)


def test_without_loss_repair_changes_nothing(scenario):
    plain, a = fly(scenario, 30, lambda s, r, k: False)
    repaired, b = fly(scenario, 30, lambda s, r, k: False, repair=True, retransmit_steps=5)
    assert plain == repaired and all(v <= knowledge.KNOWLEDGE_RTOL for v in plain.values())
    assert [knowledge.digest(c.knowledge) for c in a.values()] == [knowledge.digest(c.knowledge) for c in b.values()]
    assert all(c.repaired_footprints == 0 for c in b.values())


def test_a_healed_partition_is_repaired_and_without_repair_the_divergence_stays(scenario):
    """Measured (seed 3, 4 agents): without repair the divergence is 0.88 at the heal and still
    0.44 twenty steps later; with repair every map is within KNOWLEDGE_RTOL of the no-loss map
    four steps after it, each agent having added the other group's 80 footprints late."""
    steps = HEAL + REPAIRED_WITHIN_STEPS + 5
    sc, partition = partitioned_scenario(scenario)
    assert partition("uav_0", "uav_2", SPLIT) and not partition("uav_0", "uav_1", SPLIT)
    assert not partition("uav_0", "uav_2", SPLIT - 1) and not partition("uav_0", "uav_2", HEAL)
    without, _ = fly(sc, steps, partition)
    with_repair, cores = fly(sc, steps, partition, repair=True)
    assert without[HEAL - 1] > 0.1 and with_repair[HEAL - 1] > 0.1
    assert min(without[k] for k in range(HEAL, steps)) > 100 * knowledge.KNOWLEDGE_RTOL
    healed = [k for k in range(HEAL, steps) if all(with_repair[j] <= knowledge.KNOWLEDGE_RTOL for j in range(k, steps))]
    assert healed and healed[0] <= HEAL + REPAIRED_WITHIN_STEPS
    missed = (HEAL - SPLIT) * 2   # the other group's two agents
    assert all(c.repaired_footprints == missed for c in cores.values())
    # tracks are fused again: every agent holds every target the team tracks
    tracked = [set(c.tracks.tracks) for c in cores.values()]
    assert all(t == set.union(*tracked) for t in tracked)


def test_bursts_shorter_than_the_retransmission_lose_nothing(scenario):
    """Each directed link drops bursts of 1-7 steps at random; shares carry the sender's last 8
    footprints: every map ends equal to the no-loss map within KNOWLEDGE_RTOL."""
    rng = np.random.default_rng(5)
    ids = scenario.agent_ids()
    bursts = {(s, r): set() for s in ids for r in ids if s != r}
    for link in bursts:
        k = int(rng.integers(2, 10))
        while k < 50:
            length = int(rng.integers(1, 8))
            bursts[link].update(range(k, k + length))
            k += length + int(rng.integers(1, 12))
    divergence, cores = fly(scenario, 60, lambda s, r, k: k in bursts[(s, r)], retransmit_steps=8)
    # the share after a burst brings its footprints; it is consumed the step after it was sent
    after = max(max(b) for b in bursts.values()) + 2
    assert after < 60 and max(divergence[k] for k in range(after, 60)) <= knowledge.KNOWLEDGE_RTOL
    assert sum(c.repaired_footprints for c in cores.values()) > 20
    lossy, _ = fly(scenario, 60, lambda s, r, k: k in bursts[(s, r)])
    assert lossy[59] > 100 * knowledge.KNOWLEDGE_RTOL


def test_the_twin_repairs_a_healed_partition_through_the_codec_and_the_receive_rules(tmp_path):
    """The same in whole runs (``experiments.run.twin``: every share through encode/decode and the
    receive rules' partition): the agents' final maps end equal within KNOWLEDGE_RTOL with
    repair, and stay apart without it."""
    import uuid

    from experiments.run.launcher import RunOptions
    from experiments.run.twin import run_in_process

    base = load_scenario(DEFAULT).with_overrides(agents=4, targets=2, seed=3, steps=HEAL + 15)
    finals = {}
    for repair in (False, True):
        sc, _ = partitioned_scenario(base)
        data = scenario_to_dict(sc)
        data["comm"]["repair"] = repair
        sc = parse_scenario(data, "partition")
        run = f"repair-{repair}-{uuid.uuid4().hex[:6]}"
        summary = run_in_process(RunOptions(scenario=sc, run=run, out_dir=tmp_path / run, progress=False,
                                            plots=False))
        with np.load(tmp_path / run / "final_maps.npz") as maps:
            values = [maps[name] for name in sorted(maps.files) if name.startswith("uav_")]
        scale = max(float(v.max()) for v in values)
        finals[repair] = max(float(np.abs(a - b).max()) for a in values for b in values) / scale
        assert summary["exact"] is True
    assert finals[True] <= 2 * knowledge.KNOWLEDGE_RTOL
    assert finals[False] > 100 * knowledge.KNOWLEDGE_RTOL
