"""``agent.step.step`` is the agent's step on every transport (in the spirit of PettingZoo's
``parallel_api_test``): random small scenarios and link fault models, run by the in-process
twin and by the mesh (world and agent processes over Zenoh on loopback, lockstep), give the
same bytes; and the step itself is deterministic and leaves its inputs alone.
"""

from __future__ import annotations

import pickle

import pytest

from agent.step import map_snapshot, step
from common import codec
from common.config import parse_scenario, scenario_to_dict
from common.rng import stream
from experiments.run.twin import simulate
from test_twin import assert_same_run, mesh, scenario, twin

# the link models of README "Imperfect links" (docs/scenario.md: [comm], [comm.burst], [comm.delay])
MODELS = ("bernoulli", "burst", "delay")


def random_case(seed: int, model: str):
    """A small scenario (2-4 agents, 1-3 targets, 6-15 steps) with the link model ``model``,
    its parameters drawn from ``seed``."""
    rng = stream(seed, "step-conformance", model)
    sc = scenario(agents=int(rng.integers(2, 5)), targets=int(rng.integers(1, 4)), steps=int(rng.integers(6, 16)),
                  seed=int(rng.integers(1, 1000)))
    data = scenario_to_dict(sc)
    comm = data["comm"]
    if model == "bernoulli":
        comm["loss"] = round(float(rng.uniform(0.1, 0.6)), 2)
    elif model == "burst":
        comm["burst"] = {"mean_loss": round(float(rng.uniform(0.1, 0.4)), 2),
                         "burst_steps": round(float(rng.uniform(2.0, 5.0)), 1)}
    else:
        comm["loss"] = round(float(rng.uniform(0.0, 0.3)), 2)
        comm["delay"] = {**comm["delay"], "steps": int(rng.integers(0, 3)), "jitter_steps": int(rng.integers(1, 3))}
    return parse_scenario(data, source=f"random case {seed} ({model})")


@pytest.mark.processes
@pytest.mark.parametrize("seed,model", [(1, "bernoulli"), (2, "burst"), (3, "delay")])
def test_the_mesh_and_the_twin_step_alike_on_random_cases(tmp_path, seed, model):
    sc = random_case(seed, model)
    summary, out_mesh = mesh(tmp_path, f"mesh-{model}", sc)
    twin_summary, out_twin = twin(tmp_path, f"twin-{model}", sc)
    assert summary["exact"] and twin_summary["exact"], summary["inexact_reasons"]
    # the link model acted: the case tests more than perfect links
    assert summary["messages"]["dropped"] > 0 or model == "delay"
    assert_same_run(out_mesh, out_twin)


def test_random_cases_have_the_link_models_they_claim():
    for seed in range(1, 4):
        for model in MODELS:
            sc = random_case(seed, model)
            c = sc.comm
            assert 2 <= sc.agents.count <= 4 and 1 <= sc.targets.count <= 3 and 6 <= sc.steps <= 15
            assert (c.loss > 0) == (model == "bernoulli") or model == "delay"
            assert (scenario_to_dict(sc)["comm"]["burst"] != {}) == (model == "burst")
            assert (c.delay.jitter_steps > 0) == (model == "delay")


def snapshot_bytes(state) -> bytes:
    snap = map_snapshot(state)
    return b"" if snap is None else codec.encode(snap)


@pytest.mark.parametrize("seed", range(1, 5))
def test_the_step_is_deterministic_and_leaves_its_inputs_alone(seed):
    calls = []

    def check(state, inbox):
        before = pickle.dumps((state, inbox))
        first, out_a = step(state, inbox)
        second, out_b = step(state, inbox)
        assert pickle.dumps((state, inbox)) == before, "step changed its inputs"
        assert codec.encode(out_a.share) == codec.encode(out_b.share)
        assert codec.encode(out_a.cmd) == codec.encode(out_b.cmd)
        assert (out_a.log, out_a.late) == (out_b.log, out_b.late)
        assert snapshot_bytes(first) == snapshot_bytes(second)
        assert first.receive.total == second.receive.total and first.receive.pending.keys() == second.receive.pending.keys()
        # the step is the state's next one: the old state still gives its old snapshot
        assert snapshot_bytes(state) != snapshot_bytes(first)
        calls.append(inbox.sense.header.step)

    for model in MODELS:
        sc = random_case(10 * seed, model)
        simulate(sc, f"pure-{seed}-{model}", lambda t, key, payload: None, on_agent_step=check)
    assert len(calls) >= 3 * 2 * 6  # every agent step of the three cases was checked
