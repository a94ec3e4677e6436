"""The fork server's warm-up preloads exactly what a scenario's agent steps import on first use
(``agent.node.step_imports``): nothing a step needs is left out (it would stall that step in
every agent), and nothing it does not need is preloaded (each module is resident in every agent
forked from the server)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import dump_scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "experiments" / "scenarios"

# a closed loop of the pure world and agent cores, in a fresh interpreter: which scipy modules
# the steps import, with and without the warm-up first
PROBE = """
import json, sys
from agent.core import cmd_of, core_step, new_core, share_of
from agent.node import step_imports, warm_up
from common.config import load_scenario
from common.messages import Header
from world import core as world_core
path, warm, steps = sys.argv[1], sys.argv[2] == "warm", int(sys.argv[3])
sc = load_scenario(path)
if warm:
    warm_up(path)
before = {m for m in sys.modules if m.startswith("scipy")}
ids = sc.agent_ids()
streams = world_core.world_streams(sc)
world = world_core.new_world(sc, streams.init)
cores = {a: new_core(a, sc) for a in ids}
shares = {}
for k in range(steps):
    world, senses = world_core.sense(world, ids, streams.cameras)
    outs = {}
    for a in ids:
        cores[a], outs[a] = core_step(cores[a], senses[a], [s for b, s in sorted(shares.items()) if b != a])
    shares = {a: share_of(o, Header(a, k, k * sc.dt_s), world.truth.agents[a].copy()) for a, o in outs.items()}
    world, _ = world_core.receive_cmds(world, [(a, cmd_of(o, Header(a, k, k * sc.dt_s))) for a, o in outs.items()])
    world, _ = world_core.advance(world, ids, streams.truth)
new = sorted({m.split(".")[0] + "." + m.split(".")[1] for m in sys.modules
              if m.startswith("scipy.") and m not in before})
print(json.dumps({"expected": list(step_imports(sc)), "new": new}))
"""


def _probe(path: Path, warm: bool, steps: int) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, str(path), "warm" if warm else "cold", str(steps)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _variant(tmp_path: Path, name: str, **knowledge) -> Path:
    sc = load_scenario(SCENARIOS / "default.toml").with_overrides(agents=2, targets=2, seed=1)
    path = tmp_path / f"{name}.toml"
    dump_scenario(dataclasses.replace(sc, knowledge=dataclasses.replace(sc.knowledge, **knowledge)), path)
    return path


@pytest.mark.parametrize("case, expected", [
    ("default", []),
    ("clutter", ["scipy.optimize"]),
    ("wide_blur", ["scipy.fft"]),
    ("middle_blur", ["scipy.ndimage"]),
])
@pytest.mark.processes
def test_the_warm_up_preloads_what_the_steps_import_and_nothing_else(tmp_path, case, expected):
    if case in ("default", "clutter"):
        sc = load_scenario(SCENARIOS / f"{case}.toml").with_overrides(agents=2, seed=1)
        path = tmp_path / f"{case}.toml"
        dump_scenario(sc, path)
    else:
        path = _variant(tmp_path, case, blur_sigma_m=40.0 if case == "wide_blur" else 20.0)
    cold = _probe(path, warm=False, steps=40)
    assert cold["expected"] == expected
    # the steps do import them (the check below is not vacuous), and after the warm-up nothing
    assert set(expected) <= set(cold["new"]), cold
    assert _probe(path, warm=True, steps=40)["new"] == []
