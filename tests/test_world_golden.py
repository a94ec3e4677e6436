"""The world core with the thesis's camera and targets gives exactly the numbers it gave
before the realistic camera and target schedule existed (issue 12: "with identities on ...
results are exactly today's").

The digests below were computed with the world core of commit 14612db (before those
features), by :func:`world_trace`: every footprint, detection (target id, position and
variance, bit for bit), agent and target state of every step of a lockstep run with all
agents alive and fixed, varied inputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from common.config import load_scenario, parse_scenario
from world import core

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"

SCRIPTED = {
    "run": {"steps": 80, "seed": 5},
    "targets": {"count": 2, "mode": "scripted", "routes": [
        {"waypoints_m": [[-800.0, 500.0], [800.0, 500.0], [0.0, 1500.0]], "speed_mps": 25.0},
        {"waypoints_m": [[0.0, 400.0], [0.0, 1600.0]], "loop": False}]},
    "agents": {"count": 3, "start": "list", "start_positions_m": [[-700.0, 500.0], [0.0, 800.0], [0.0, 1300.0]]},
}


def _floats(h, values) -> None:
    for v in values:
        h.update(struct.pack("<d", float(v)))


def world_trace(sc) -> tuple[str, int]:
    """(sha256 of the run's world outputs, number of detections)."""
    h = hashlib.sha256()
    streams = core.world_streams(sc)
    state = core.new_world(sc, streams.init)
    alive = set(sc.agent_ids())
    n_det = 0
    for k in range(sc.steps):
        state, senses = core.sense(state, alive, streams.cameras)
        for a in sorted(senses):
            s = senses[a]
            fp = s.footprint
            h.update(a.encode())
            _floats(h, (*fp.center_m, *fp.half_width_m, fp.sigma_disc_m, fp.sigma_lens, *s.state))
            for d in s.detections:
                h.update(struct.pack("<q", d.target_id))
                _floats(h, (*d.position_m, d.variance_m2))
                n_det += 1
        cmds = []
        targets = state.truth.targets
        for i, a in enumerate(sorted(alive)):
            # chase target i (so that the cameras see targets), with a wobble
            x, t = state.truth.agents[a], targets[sorted(targets)[i % len(targets)]]
            u = 0.05 * (t[:2] - x[:2]) - 0.5 * x[2:] + np.array([math.sin(0.1 * k + i), math.cos(0.07 * k - i)])
            cmds.append((a, core.Cmd(header=core.Header(a, k, float(k)), u_mps2=u, waypoint_m=np.zeros(2))))
        state, _ = core.receive_cmds(state, cmds)
        state, truth = core.advance(state, alive, streams.truth)
        for tid in sorted(truth.target_states):
            h.update(struct.pack("<q", tid))
            _floats(h, truth.target_states[tid])
        for a in sorted(truth.agent_states):
            _floats(h, truth.agent_states[a])
    return h.hexdigest(), n_det


# computed at commit 14612db (``python tests/test_world_golden.py`` there)
GOLDEN = {
    "small": ("62ac4799af7c1e49eef85a47affda9b9d67725581f2f322dd8f3cff844334404", 105),
    "default": ("93a7293ebb3441e7e4711d26e8edca135081e1377adb17803cb097f8496ee95d", 417),
    "scripted": ("a13f9815701326cbe6981b13ca033c3e8a15a9e29116a90215472c4cf9d574cd", 39),
}


def _scenarios():
    return {"small": load_scenario(SMALL), "default": parse_scenario({}), "scripted": parse_scenario(SCRIPTED)}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_ideal_camera_and_unscheduled_targets_give_todays_numbers(name):
    assert world_trace(_scenarios()[name]) == GOLDEN[name]


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_the_ideal_camera_stated_explicitly_is_the_same(name):
    sc = _scenarios()[name]
    explicit = dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, camera=dataclasses.replace(
        sc.agents.camera, identities=True, detection_probability=1.0, detection_probability_edge=1.0,
        false_alarms_per_footprint=0.0)))
    assert world_trace(explicit) == GOLDEN[name]


def test_the_trace_sees_a_changed_camera():
    sc = _scenarios()["small"]
    noisy = dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, camera=dataclasses.replace(
        sc.agents.camera, detection_probability=0.9)))
    assert world_trace(noisy)[0] != GOLDEN["small"][0]


if __name__ == "__main__":
    for name, sc in _scenarios().items():
        print(name, *world_trace(sc))
