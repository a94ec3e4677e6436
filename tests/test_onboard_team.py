"""Three agents, each flying its own stand-in vehicle over MAVLink and seeing through its simulated
detector, find and track targets together over the mesh in realtime, with no world process
(``swarmtrack run --vehicles mavlink``), and end cleanly.

The bound asserted (``TRACK_BOUND_M``, ``TRACKED_FRACTION``, ``DETECTED_BY_STEP``): in a 300 m x
200 m region with two slow targets (1 and 2 m/s), 40 steps of 0.5 s, each target is first
detected by some agent by step 30, and from its first detection on, at no less than 90 % of
the steps, the best estimate any agent shares of it is within 10 m of the truth. Seen on this
machine: first detections at steps 12 and 15, every estimate within 4.4 m.
"""

from __future__ import annotations

import ast
import json
import re
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agent.node import build_parser as agent_parser
from common.messages import Share, Truth
from experiments.run.recorder import load_records

TRACK_BOUND_M = 10.0
TRACKED_FRACTION = 0.9
DETECTED_BY_STEP = 30

SCENARIO = """\
[run]
name = "onboard"
dt_s = 0.5
steps = 40
seed = 5

[[regions]]
name = "main"
center_m = [0.0, 0.0]
size_m = [300.0, 200.0]
grid = [30, 20]

[agents]
count = 3
max_speed_mps = 15.0
start = "list"
start_positions_m = [[-100.0, -50.0], [0.0, 50.0], [100.0, -50.0]]

[agents.camera]
half_width_m = [50.0, 40.0]

[targets]
count = 2
max_speed_mps = [1.0, 2.0]
"""

_AGENT_FLAGS = {s for a in agent_parser()._actions for s in a.option_strings}
# only while the agent has no vehicle port at all: a renamed flag must fail the run, not skip it
pytestmark = pytest.mark.skipif(not {"--vehicle", "--mavlink"} <= _AGENT_FLAGS,
                                reason="the agent has no MAVLink vehicle port yet (agent/node.py --vehicle mavlink)")


def _gone(pid: int) -> bool:
    """Ended (no such process, or a zombie nobody has reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


def _start(processes, tmp_path: Path, name: str) -> tuple[subprocess.Popen, Path]:
    scenario = tmp_path / "onboard.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / name
    proc = processes.swarmtrack("run", "--vehicles", "mavlink", "--scenario", str(scenario), "--out", str(out),
                                "--run", name, "--no-progress", "--no-plots", stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    return proc, out


def _tracking(out: Path) -> dict[int, tuple[int, np.ndarray]]:
    """Per target: the step of its first detection in any share, and the error (m) of the best
    shared estimate of it at each step from then on (inf where no agent had one)."""
    records, _, _ = load_records(out / "recording.bin")
    truths = {r.message.header.step: r.message for r in records if isinstance(r.message, Truth)}
    shares: dict[int, list[Share]] = {}
    for r in records:
        if isinstance(r.message, Share):
            shares.setdefault(r.message.header.step, []).append(r.message)
    first: dict[int, int] = {}
    for k in sorted(shares):
        for sh in shares[k]:
            for d in sh.detections:
                first.setdefault(int(d.target_id), k)
    result = {}
    for tid, k0 in first.items():
        errors = []
        for k in range(k0, max(truths) + 1):
            truth = truths.get(k)
            if truth is None or tid not in truth.target_states:
                continue
            best = np.inf
            for sh in shares.get(k, ()):
                for est in sh.tracks:
                    if est.target_id == tid:
                        best = min(best, float(np.hypot(*(est.state[:2] - truth.target_states[tid][:2]))))
            errors.append(best)
        result[tid] = (k0, np.array(errors))
    return result


@pytest.mark.processes
def test_three_agents_with_stand_in_vehicles_find_and_track_the_targets(processes, tmp_path):
    proc, out = _start(processes, tmp_path, "onboard")
    text, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, text
    pids = processes.children_of([out])
    assert set(json.loads((out / "logs" / "pids.json").read_text())) == {
        "uav_0", "uav_1", "uav_2", "sim_uav_0", "sim_uav_1", "sim_uav_2"}
    # every child ended on the launcher's SIGTERM by itself (code 0, not killed), and is gone
    assert json.loads((out / "logs" / "exits.json").read_text()) == dict.fromkeys(
        json.loads((out / "logs" / "pids.json").read_text()), 0)
    assert all(_gone(pid) for pid in pids.values())

    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 40 and summary["agents"] == 3
    records, _, _ = load_records(out / "recording.bin")
    truths = [r.message for r in records if isinstance(r.message, Truth)]
    # the stand-ins' Truths, one merged per step, each with every vehicle
    steps = sorted(t.header.step for t in truths)
    assert steps == sorted(set(steps)) and len(steps) >= 38
    assert all(set(t.agent_states) == {"uav_0", "uav_1", "uav_2"} for t in truths)

    # the adapter against the stand-ins: every setpoint an acceleration one (type mask 3135),
    # none ignored (mask, frame, mode), sent at least at half the 10 Hz asked for over the flight
    for a in ("uav_0", "uav_1", "uav_2"):
        log = (out / "logs" / f"sim_{a}.log").read_text()
        said = re.search(r"setpoints applied (\{[^}]*\}), ignored (\{[^}]*\})", log)
        assert said, log[-2000:]
        applied, ignored = ast.literal_eval(said.group(1)), ast.literal_eval(said.group(2))
        assert ignored == {} and applied["velocity"] == applied["position"] == 0, (applied, ignored)
        assert applied["acceleration"] >= 5.0 * 40 * 0.5, applied   # 5 Hz over 40 steps of 0.5 s

    tracking = _tracking(out)
    assert set(tracking) == {0, 1}, f"targets detected: {sorted(tracking)}"
    for tid, (k0, errors) in tracking.items():
        assert k0 <= DETECTED_BY_STEP, f"target {tid} first detected at step {k0}"
        fraction = float(np.mean(errors <= TRACK_BOUND_M))
        assert fraction >= TRACKED_FRACTION, (
            f"target {tid}: tracked within {TRACK_BOUND_M} m at {fraction:.0%} of the steps from {k0}; "
            f"errors {np.round(errors, 1).tolist()}")


@pytest.mark.processes
def test_sigterm_to_the_launcher_ends_every_process(processes, tmp_path):
    proc, out = _start(processes, tmp_path, "onboard_term")
    processes.wait_started(proc, lambda: [out / "recording.bin"], timeout_s=90)
    pids = processes.children_of([out])
    assert len(pids) == 6
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM and "SIGTERM" in text, text
    assert all(_gone(pid) for pid in pids.values()), {k: p for k, p in pids.items() if not _gone(p)}
    exits = json.loads((out / "logs" / "exits.json").read_text())
    assert exits == dict.fromkeys(exits, 0) and len(exits) == 6   # each one stopped on SIGTERM itself
    # the run folder is not written up (interrupted), but the recording reads back
    records, _, undecodable = load_records(out / "recording.bin")
    assert undecodable == 0 and any(isinstance(r.message, Truth) for r in records)


def test_a_team_not_ready_in_time_is_named(tmp_path):
    from experiments.run.launcher import Child, RunFailed, await_onboard_team

    class Team:
        def alive(self):
            return frozenset({"uav_0", "sim_uav_0", "uav_1"})

        def wait_for(self, expected, timeout_s):
            return self.alive()

    class Running:
        def poll(self):
            return None

    children = {"uav_0": Child("uav_0", Running(), tmp_path / "uav_0.log")}
    with pytest.raises(RunFailed) as err:
        await_onboard_team(Team(), ["uav_0", "uav_1"], children, deadline=0.0)
    text = str(err.value)
    assert "3 of 4" in text and "sim_uav_1 (no MAVLink message from uav_1" in text, text
    assert "uav_0" not in text.replace("uav_0.log", ""), text


@pytest.mark.parametrize("flag", ["--in-process", "--secure"])
def test_mavlink_vehicles_refuse_what_they_cannot_do(tmp_path, capsys, flag):
    from experiments.cli import main

    scenario = tmp_path / "onboard.toml"
    scenario.write_text(SCENARIO)
    assert main(["run", "--vehicles", "mavlink", flag, "--scenario", str(scenario), "--out", str(tmp_path / "r"),
                 "--no-progress"]) == 2
    assert flag in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
