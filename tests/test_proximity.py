"""The proximity sense (``[agents.proximity]``, world/proximity.py) and the separation it
buys when the links fail (agent/control/separation.py's ``proximity_reach``, docs/safety.md).

The team flies in one process (tests/test_safe_flight.py's ``fly``) under the random link
schedules of tests/test_separation.py; separation is checked exactly along each step's path.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent.control import safety
from agent.control.separation import proximity_reach
from common.config import ScenarioError, load_scenario, parse_scenario
from common.messages import ProximityReport
from common.motion import MotionLimits, WallMode, step as motion_step
from experiments.run.launcher import RunOptions, launch
from experiments.run.twin import run_in_process
from world import core as world_core
from world.proximity import sense_proximity
from test_safe_flight import FAST, SLACK_M, arc, fly, scenario
from test_separation import (SEPARATION_M, crowded_team, exact_watch, least_distance_on_step, link_schedule,
                             never_healing_partition)

SEEDS = st.integers(0, 2 ** 32 - 1)
DATA = Path(__file__).parent / "data"


def with_proximity(sc, **fields):
    """``sc`` with the proximity sense on (``fields`` of ``[agents.proximity]`` changed)."""
    prox = dataclasses.replace(sc.agents.proximity, **{"enabled": True, **fields})
    return dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, proximity=prox))


# --------------------------------------------------------------------------- the scenario table


def test_the_table_is_read_and_checked():
    sc = parse_scenario({"agents": {"proximity": {"enabled": True, "range_m": 500.0, "drop_probability": 0.25}}})
    assert sc.agents.proximity.enabled and sc.agents.proximity.range_m == 500.0
    assert sc.agents.proximity.position_bound_m == sc.agents.proximity.bound_sigmas * sc.agents.proximity.position_sigma_m
    assert not parse_scenario({}).agents.proximity.enabled
    for table, field in (({"range_m": 0.0}, "range_m"), ({"drop_probability": 1.5}, "drop_probability"),
                         ({"position_sigma_m": -1.0}, "position_sigma_m"), ({"update_every_steps": 0}, "update_every_steps"),
                         ({"rnge_m": 5.0}, "rnge_m")):
        with pytest.raises(ScenarioError, match=rf"lab\.toml: agents\.proximity\.{field}"):
            parse_scenario({"agents": {"proximity": table}}, "lab.toml")
    with pytest.raises(ScenarioError, match="agents.proximity.enabled: needs safety.lost_link"):
        parse_scenario({"agents": {"proximity": {"enabled": True}}, "safety": {"lost_link": "none"}}, "lab.toml")


# --------------------------------------------------------------------------- what the world reports


def test_reports_are_of_the_other_vehicles_in_range_with_their_noise_and_losses():
    states = {"uav_0": np.array([0.0, 0.0, 1.0, 0.0]), "uav_1": np.array([300.0, 0.0, 0.0, 2.0]),
              "uav_2": np.array([0.0, 301.0, 0.0, 0.0]), "uav_3": np.array([-100.0, 0.0, 5.0, 5.0])}
    sc = with_proximity(parse_scenario({}), range_m=300.0, position_sigma_m=2.0, velocity_sigma_mps=0.5)
    cfg = sc.agents.proximity
    rngs = {a: np.random.default_rng(i) for i, a in enumerate(states)}
    got = sense_proximity(["uav_0", "uav_3"], 4, states, cfg, rngs)
    assert [r.vehicle for r in got["uav_0"]] == ["uav_1", "uav_3"]      # uav_2 is 301 m away
    assert [r.vehicle for r in got["uav_3"]] == ["uav_0"]                # the others 317 m, 400 m
    assert all(r.step == 4 for rs in got.values() for r in rs)
    # the noise: many draws have the stated standard deviations and no bias
    errs = []
    rng = {"uav_0": np.random.default_rng(9)}
    for k in range(2000):
        (r1, r3) = sense_proximity(["uav_0"], k, states, cfg, rng)["uav_0"]
        errs.append([*np.subtract(r1.position_m, states["uav_1"][:2]), *np.subtract(r1.velocity_mps, states["uav_1"][2:])])
    errs = np.array(errs)
    np.testing.assert_allclose(errs.std(0), [2.0, 2.0, 0.5, 0.5], rtol=0.08)
    assert np.all(np.abs(errs.mean(0)) < 4 * errs.std(0) / math.sqrt(len(errs)))
    # losses on their own, and reports only every update_every_steps steps
    lossy = dataclasses.replace(cfg, drop_probability=0.3, update_every_steps=3)
    rng = {"uav_0": np.random.default_rng(4)}
    counts = [len(sense_proximity(["uav_0"], k, states, lossy, rng)["uav_0"]) for k in range(3000)]
    assert all(c == 0 for k, c in enumerate(counts) if k % 3)
    assert abs(np.mean([c for k, c in enumerate(counts) if k % 3 == 0]) / 2 - 0.7) < 0.03


def test_the_world_sends_reports_only_when_enabled_and_leaves_the_other_draws_alone():
    """The proximity sense draws from its own streams: a run with it on senses the same
    footprints, detections and truths as one without."""
    base = scenario([], 4, seed=3, size_m=(600.0, 400.0), grid=(16, 10), targets=3)
    runs = {}
    for sc in (base, with_proximity(base, drop_probability=0.2)):
        streams = world_core.world_streams(sc)
        world = world_core.new_world(sc, streams.init)
        ids = sc.agent_ids()
        out = []
        for k in range(5):
            world, senses = world_core.sense(world, ids, streams.cameras, streams.proximity)
            out.append(senses)
            world, _ = world_core.receive_cmds(world, [])
            world, _ = world_core.advance(world, ids, streams.truth)
        runs[sc.agents.proximity.enabled] = out
    for off, on in zip(runs[False], runs[True]):
        for a in off:
            assert off[a].proximity == ()
            assert dataclasses.replace(on[a], proximity=(), state=None) == dataclasses.replace(off[a], state=None)
            assert {r.vehicle for r in on[a].proximity} <= set(off) - {a}
    assert sum(len(s.proximity) for senses in runs[True] for s in senses.values()) > 0


# --------------------------------------------------------------------------- the reach of a reported vehicle


@settings(max_examples=200, **FAST)
@given(SEEDS)
def test_a_reported_vehicle_never_leaves_its_disc_while_the_errors_are_within_the_bound(seed):
    """A report of step ``s`` whose position and velocity errors are within the stated bounds:
    whatever inputs the vehicle takes up to step ``k``, its arc of step ``k`` and its braking
    segment at ``k + 1`` lie in the disc of ``proximity_reach``."""
    rng = np.random.default_rng(seed)
    vmax = float(rng.choice([30.0, 40.0, 50.0]))
    lim = MotionLimits(vmax, 5.0, WallMode.NONE, (-1e5, 1e5, -1e5, 1e5))
    speed, ang = rng.uniform(0, vmax), rng.uniform(0, 2 * math.pi)
    x = np.array([10.0, -20.0, speed * math.cos(ang), speed * math.sin(ang)])
    b, b_v = rng.uniform(0, 20), rng.uniform(0, 3)

    def within(bound):
        e = rng.normal(size=2)
        return e / np.hypot(*e) * bound * rng.uniform(0, 1) ** 0.5

    s = int(rng.integers(0, 5))
    rep = ProximityReport("uav_1", s, tuple(x[:2] + within(b)), tuple(x[2:] + within(b_v)))
    k = s + int(rng.integers(0, 6))
    disc = proximity_reach({"uav_1": rep}, k, b, b_v, {"uav_1": vmax}, lim, 1.0)
    for _ in range(k - s + 1):
        u = rng.normal(size=2)
        u = u / np.hypot(*u) * 5.0 * (1.0 if rng.random() < 0.7 else rng.random())
        # the arc of step k, then the braking segment of k + 1
        far = float(np.hypot(*(arc(x, u, 1.0) - disc.centers_m[0]).T).max())
        x = motion_step(x, u, 1.0, lim)
    start, end = safety.braking_segment(x, 5.0, 1.0)
    far = max(far, float(np.hypot(*(start[:2] - disc.centers_m[0]))), float(np.hypot(*(end[:2] - disc.centers_m[0]))))
    assert far <= disc.radii_m[0] + 1e-9


# --------------------------------------------------------------------------- random teams and links


@settings(max_examples=10, **FAST)
@given(SEEDS)
def test_with_proximity_separation_holds_within_the_noise_bound_whatever_the_links_do(seed):
    """Random crowded teams (2-16 agents) under a random link schedule (Bernoulli up to 0.9,
    bursts, partitions that never heal, asymmetric links) with a random proximity sense (range,
    noise, losses, rate): the exact least distance along every step never falls below
    ``separation_m`` minus the stated noise bound; no arc enters a zone or leaves the region."""
    rng = np.random.default_rng([seed, 11])
    sc = with_proximity(crowded_team(seed), range_m=float(rng.uniform(150.0, 1500.0)),
                        position_sigma_m=float(rng.choice([0.0, 1.0, 3.0])), velocity_sigma_mps=float(rng.uniform(0, 1)),
                        drop_probability=float(rng.choice([0.0, 0.3, 0.9])),
                        update_every_steps=int(rng.integers(1, 4)))
    kind, drop = link_schedule(np.random.default_rng([seed, 7]), sc.agent_ids(), 40)
    least, watch, _ = exact_watch(sc, 40, drop)
    assert least >= sc.safety.separation_m - sc.agents.proximity.position_bound_m - SLACK_M, kind
    assert watch.steps_inside == 0
    assert watch.min_border_clearance_m >= safety.ZONE_MARGIN_M - 1e-6


def mean_speed_and_least(sc, steps: int, drop, from_step: int):
    """The team's mean true speed from ``from_step`` on and the exact least distance."""
    speeds, least = [], math.inf
    for k, states, _, _, outs in fly(sc, steps, drop=drop):
        ids = sorted(states)
        least = min(least, least_distance_on_step(np.array([states[a] for a in ids]),
                                                  np.array([outs[a].u_mps2 for a in ids]), sc.dt_s))
        if k >= from_step:
            speeds += [float(np.hypot(*states[a][2:])) for a in ids]
    return float(np.mean(speeds)), least


def test_a_packed_partition_flies_on_with_proximity_where_hold_alone_stops():
    """12 agents packed on a 33 m lattice, split in two from step 3 for good: the hold alone
    stops everyone (the silent half's reach grows over them), the proximity sense (reports
    lost at 20 %) keeps the team moving, apart."""
    sc = scenario([], 12, seed=4, size_m=(600.0, 400.0), grid=(16, 10), separation_m=SEPARATION_M,
                  starts=[(-80.0 + 33.0 * (i % 4), -50.0 + 33.0 * (i // 4)) for i in range(12)])
    drop = never_healing_partition(sc.agent_ids(), 3)
    hold, least_hold = mean_speed_and_least(sc, 40, drop, 10)
    prox_sc = with_proximity(sc, drop_probability=0.2)
    prox, least_prox = mean_speed_and_least(prox_sc, 40, drop, 10)
    assert least_hold >= SEPARATION_M - SLACK_M and hold < 0.5
    assert least_prox >= SEPARATION_M - prox_sc.agents.proximity.position_bound_m - SLACK_M
    assert prox > 3.0


def test_issue_22s_crowded_partition_moves_faster_with_proximity():
    """tests/data/crowded12_partition.toml (two groups of 6 from step 20, never healed), the
    first 60 steps: with the proximity sense the team's mean speed after the split is several
    times the hold's, and no pair comes closer than separation_m minus the noise bound."""
    sc = load_scenario(DATA / "crowded12_partition.toml").with_overrides(steps=60)
    ids = sc.agent_ids()
    drop = lambda s, r, k: k >= 20 and ((s in ids[:6]) != (r in ids[:6]))   # noqa: E731
    hold, _ = mean_speed_and_least(sc, 60, drop, 25)
    prox_sc = with_proximity(sc)
    prox, least = mean_speed_and_least(prox_sc, 60, drop, 25)
    assert least >= sc.safety.separation_m - prox_sc.agents.proximity.position_bound_m - SLACK_M
    assert prox > 3.0 * max(hold, 0.5)


# --------------------------------------------------------------------------- through real processes


@pytest.mark.processes
def test_the_crowded_partition_with_proximity_through_processes_is_the_twins(tmp_path):
    """Issue 22's partition of 12 with the proximity sense on, 45 steps over the mesh: the
    reports travel in the Senses (the world node's streams, the codec's ``prox``), no near
    miss, and the mesh run is the twin's, metrics byte for byte."""
    sc = with_proximity(load_scenario(DATA / "crowded12_partition.toml").with_overrides(steps=45), drop_probability=0.2)
    mesh = launch(RunOptions(scenario=sc, run="prox-mesh", out_dir=tmp_path / "mesh", progress=False, plots=False))
    twin = run_in_process(RunOptions(scenario=sc, run="prox-twin", out_dir=tmp_path / "twin", progress=False,
                                     plots=False))
    assert mesh["near_misses"] == 0 and twin["near_misses"] == 0
    assert (tmp_path / "mesh" / "metrics.csv").read_bytes() == (tmp_path / "twin" / "metrics.csv").read_bytes()
    # and the reports changed the flight (the team moves where the hold alone stops it)
    run_in_process(RunOptions(scenario=with_proximity(sc, enabled=False), run="hold-twin", out_dir=tmp_path / "hold",
                              progress=False, plots=False))
    assert (tmp_path / "hold" / "metrics.csv").read_bytes() != (tmp_path / "twin" / "metrics.csv").read_bytes()
