"""The decentralised runtime end to end: real world and agent processes over real Zenoh.

Loopback only: the launcher opens its router on a free 127.0.0.1 port per run, clients
connect to it explicitly, multicast scouting is off, every run has its own key prefix,
and every wait is bounded. The launcher ends its children by PID; the tests check that
every PID is gone afterwards.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from common import codec, keys, recording
from common.messages import Footprint, Header, MissionWeights, Sense
from common.config import load_scenario
from experiments.run.launcher import RunContext, RunOptions, launch
from conftest import slowdown

# 3 agents, 2 targets on a 1200 m x 800 m region (96 x 64 grid); with seed 13 both targets
# are found within 60 steps (runs are deterministic, so this holds on every machine)
SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
TIMING = ("wall_s", "steps_per_s", "launch_s", "killed", "restarted", "cpu")


def scenario(**overrides):
    base = load_scenario(SMALL)
    values = dict(agents=3, targets=2, steps=60, seed=13)
    values.update(overrides)
    return base.with_overrides(**values)


def run_once(tmp: Path, name: str, sc, on_step=None) -> tuple[dict, Path]:
    run = f"t-{name}-{uuid.uuid4().hex[:8]}"
    out = tmp / run
    summary = launch(RunOptions(scenario=sc, run=run, out_dir=out, progress=False, plots=False,
                                on_step=on_step))
    pids = json.loads((out / "logs" / "pids.json").read_text())
    for who, pid in pids.items():
        assert not Path(f"/proc/{pid}").exists(), f"{who} (pid {pid}) still running"
    return summary, out


def without_timing(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING}


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    return run_once(tmp_path_factory.mktemp("base"), "base", scenario())


def test_three_agents_detect_every_target_and_coverage_rises(baseline):
    summary, out = baseline
    assert summary["agents"] == 3 and summary["targets"] == 2 and summary["steps"] == 60
    assert sorted(summary["targets_detected"]) == [0, 1]
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 60
    coverage = [float(r["coverage"]) for r in rows]
    assert all(b >= a for a, b in zip(coverage, coverage[1:]))
    assert coverage[-1] > coverage[0] > 0.0
    assert summary["coverage_final"] == pytest.approx(coverage[-1])
    assert summary["messages"]["malformed"] == 0
    assert (out / "scenario.toml").exists() and (out / "recording.bin").stat().st_size > 0


def test_the_summary_says_what_cpu_each_role_used(baseline):
    cpu = baseline[0]["cpu"]
    # window 10 %..90 % of 60 steps
    assert 40 <= cpu["window_steps"] <= 54
    parts = (cpu["agent_ms_per_step"], cpu["world_ms_per_step"], cpu["launcher_ms_per_step"])
    assert all(p > 0 for p in parts)
    # 3 agents + world + launcher
    assert cpu["total_ms_per_step"] == pytest.approx(3 * parts[0] + parts[1] + parts[2], abs=0.01)
    assert 0 < cpu["cores_busy"] <= cpu["cores"]
    # resident memory at the window's end, MiB: every process holds at least an interpreter and
    # numpy (> 20 MiB), none a whole machine's worth; the median agent is no larger than the largest
    for role in ("agent_rss_mib", "agent_rss_max_mib", "world_rss_mib", "launcher_rss_mib"):
        assert 20 < cpu[role] < 4096, role
    assert cpu["agent_rss_mib"] <= cpu["agent_rss_max_mib"]
    assert 0 < cpu["agent_anon_mib"] < cpu["agent_rss_max_mib"]


@pytest.mark.processes
def test_same_seed_gives_the_same_run(baseline, tmp_path):
    summary_a, out_a = baseline
    summary_b, out_b = run_once(tmp_path, "again", scenario())
    assert without_timing(summary_a) == without_timing(summary_b)
    assert (out_a / "metrics.csv").read_bytes() == (out_b / "metrics.csv").read_bytes()


def test_no_loss_gives_identical_maps(baseline):
    summary, _ = baseline
    digests = summary["map_digests"]
    assert len(digests) == 3 and len(set(digests.values())) == 1
    assert summary["messages"]["dropped"] == 0
    assert summary["map_divergence_final"] == 0.0


@pytest.mark.processes
def test_lockstep_stays_exact_while_both_cores_are_busy(tmp_path):
    import subprocess
    import sys

    # two busy loops keep both cores saturated for the whole run; six agents share what is left
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        summary, out = run_once(tmp_path, "load", scenario(agents=6, steps=30))
    finally:
        for hog in hogs:
            os.kill(hog.pid, signal.SIGKILL)
            hog.wait()
    truth_key = keys.truth(out.name)
    truths = [codec.decode(payload, expected_kind="truth")
              for _, key, payload in recording.iter_records(out / "recording.bin") if key == truth_key]
    assert [t.header.step for t in truths] == list(range(30))
    for t in truths:
        assert len(t.roster) == 6 and t.silent == () and t.lost == (), (t.header.step, t.roster, t.silent, t.lost)
    digests = summary["map_digests"]
    assert len(digests) == 6 and len(set(digests.values())) == 1, digests
    assert summary["lost_agents"] == []


@pytest.mark.processes
def test_total_loss_applies_no_peer_footprint(tmp_path):
    summary, out = run_once(tmp_path, "loss1", scenario(loss=1.0))
    assert summary["messages"]["delivered"] == 0
    assert summary["messages"]["dropped"] > 0
    assert len(set(summary["map_digests"].values())) == 3
    assert summary["map_divergence_final"] > 0.0
    links = json.loads((out / "links.json").read_text())
    assert all(stats["delivered"] == 0 for per_agent in links.values() for stats in per_agent.values())


@pytest.mark.processes
def test_partial_loss_drops_a_binomial_fraction(tmp_path):
    p = 0.3
    summary, _ = run_once(tmp_path, "loss03", scenario(loss=p, steps=80))
    m = summary["messages"]
    n = m["delivered"] + m["dropped"]
    assert n >= 3 * 2 * 79 - 6  # every share of every peer was decided once
    lo, hi = binom.ppf(0.0005, n, p), binom.ppf(0.9995, n, p)
    assert lo <= m["dropped"] <= hi, (m, lo, hi)


@pytest.mark.processes
def test_scenario_link_overrides_and_a_scheduled_change_hold_exactly(tmp_path):
    import dataclasses

    from common.config import CommChange

    base = scenario(steps=60)
    # nothing uav_0 sends arrives; from step 30 on nothing arrives at uav_2 either
    comm = dataclasses.replace(base.comm, links=(("uav_0>*", 1.0),),
                               changes=(CommChange(step=30, links=(("*>uav_2", 1.0),)),))
    summary, out = run_once(tmp_path, "links", dataclasses.replace(base, comm=comm))
    links = json.loads((out / "links.json").read_text())   # receiver -> sender -> counters
    # 59 shares per link are decided (steps 0..58, each at the next step)
    for receiver in ("uav_1", "uav_2"):
        assert links[receiver]["uav_0"]["delivered"] == 0 and links[receiver]["uav_0"]["dropped"] == 59
    assert links["uav_0"]["uav_1"] == {"delivered": 59, "dropped": 0, "late": 0, "malformed": 0}
    # the change holds from step 30: the shares of steps 29..58 are dropped
    assert links["uav_2"]["uav_1"]["delivered"] == 29 and links["uav_2"]["uav_1"]["dropped"] == 30
    assert (out / "logs" / "uav_2.log").read_text().count("step 30: fault model now") == 1


@pytest.mark.processes
def test_a_killed_agent_leaves_the_roster_and_the_run_completes(tmp_path):
    killed = {}

    def kill_at_20(step: int, ctx: RunContext) -> None:
        if step >= 20 and not killed:
            os.kill(ctx.pids["uav_1"], signal.SIGKILL)
            killed["step"] = step

    summary, out = run_once(tmp_path, "kill", scenario(steps=60), on_step=kill_at_20)
    assert summary["steps"] == 60
    lost = summary["lost_agents"]
    assert [x["agent"] for x in lost] == ["uav_1"]
    # the world notices within the liveliness lease (~1 s of 1-s steps: a few steps at most)
    assert killed["step"] <= lost[0]["step"] <= killed["step"] + 5
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["roster_size"]) == 2 and int(rows[0]["roster_size"]) == 3
    assert set(summary["map_digests"]) >= {"uav_0", "uav_2"}


@pytest.mark.processes
def test_a_killed_and_restarted_agent_rejoins_and_steers_its_vehicle_again(tmp_path):
    events = {}

    def kill_then_restart(step: int, ctx: RunContext) -> None:
        if "names" not in events:  # each forked child is named in ps (PR_SET_NAME), not python3
            events["names"] = {who: Path(f"/proc/{pid}/comm").read_text().strip() for who, pid in ctx.pids.items()}
        if step >= 15 and "killed" not in events:
            events["old_pid"] = ctx.pids["uav_1"]
            os.kill(ctx.pids["uav_1"], signal.SIGKILL)
            events["killed"] = step
        elif "killed" in events and "restarted" not in events and not Path(f"/proc/{events['old_pid']}").exists():
            if step >= events["killed"] + 5:
                events["new_pid"] = ctx.restart_agent("uav_1")
                events["restarted"] = step

    # long enough for the new process to start (forked by the fork server: some 20 steps seen
    # on a loaded machine, 280 allowed) and steer for 100 steps
    steps = 400
    summary, out = run_once(tmp_path, "restart", scenario(steps=steps), on_step=kill_then_restart)
    assert summary["steps"] == steps
    assert events["names"] == {"uav_0": "st-uav_0", "uav_1": "st-uav_1", "uav_2": "st-uav_2", "world": "st-world"}
    assert [x["agent"] for x in summary["lost_agents"]] == ["uav_1"]
    back = summary["rejoined_agents"]
    assert [x["agent"] for x in back] == ["uav_1"]
    assert events["restarted"] < back[0]["step"] < steps - 100
    assert summary["restarted"] == [{"agent": "uav_1", "step": events["restarted"], "pid": events["new_pid"]}]
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    roster = [int(r["roster_size"]) for r in rows]
    assert roster[0] == 3 and roster[-1] == 3 and min(roster) == 2
    # the new process adopted a peer's map of the step before it joined (the map queryable),
    # so with no loss it ends with the very map of the two that kept theirs
    log = (out / "logs" / "uav_1.restart1.log").read_text()
    assert f"step {back[0]['step']}: joined late: recovered the knowledge map of step {back[0]['step'] - 1}" in log
    digests = summary["map_digests"]
    assert set(digests) == {"uav_0", "uav_1", "uav_2"} and len(set(digests.values())) == 1, digests
    # both processes of uav_1 are in pids.json, and gone (run_once checks every PID)
    pids = json.loads((out / "logs" / "pids.json").read_text())
    assert pids["uav_1"] == events["new_pid"] and pids["uav_1#0"] == events["old_pid"]
    assert (out / "logs" / "uav_1.restart1.log").exists()
    launch = json.loads((out / "logs" / "launch.json").read_text())
    assert launch["endpoint"].startswith("tcp/127.0.0.1:")
    assert launch["commands"]["uav_1"][1:5] == ["-m", "agent", "--id", "uav_1"]


@pytest.mark.processes
def test_a_scenario_crash_schedule_kills_and_restarts_an_agent(tmp_path):
    import dataclasses

    from common.config import Crash

    # the new process rejoins some 20 steps after its start (fork server): 260 steps to spare
    sc = dataclasses.replace(scenario(steps=300), crashes=(Crash("uav_2", step=15, restart_step=40),))
    summary, out = run_once(tmp_path, "crashes", sc)
    assert [(x["agent"], x["why"]) for x in summary["killed"]] == [("uav_2", "killed by SIGKILL")]
    assert [x["agent"] for x in summary["lost_agents"]] == ["uav_2"] and 15 <= summary["lost_agents"][0]["step"]
    assert [x["agent"] for x in summary["restarted"]] == ["uav_2"] and summary["restarted"][0]["step"] >= 40
    back = summary["rejoined_agents"]
    # the README's relation: the team steps on while the new process starts (it is not waited
    # for), and it joins at the first step after it is up, that step's roster, with the map of the step before
    assert [x["agent"] for x in back] == ["uav_2"] and back[0]["step"] > 40
    k = back[0]["step"]
    with open(out / "metrics.csv") as f:
        roster = {int(r["step"]): int(r["roster_size"]) for r in csv.DictReader(f)}
    assert roster[k - 1] == 2 and roster[k] == 3
    log = (out / "logs" / "uav_2.restart1.log").read_text()
    assert f"step {k}: joined late: recovered the knowledge map of step {k - 1}" in log
    assert f"{sc.steps - k} steps; ms per step" in log  # its first step is the rejoin step
    assert len(set(summary["map_digests"].values())) == 1


@pytest.mark.processes
def test_garbage_on_agent_keys_is_counted_and_changes_nothing(baseline, tmp_path):
    import msgpack  # only to forge a wrong-schema message in the test

    sent = {}

    def inject(step: int, ctx: RunContext) -> None:
        if step >= 10 and not sent:
            s = ctx.session
            wrong_schema = msgpack.packb({"v": 99, "kind": "share", "sender": "uav_1", "step": step})
            for agent in ("uav_0", "uav_1", "uav_2"):
                s.put(keys.share(ctx.run, agent), b"\x00garbage\xff" * 3)
                s.put(keys.share(ctx.run, agent), wrong_schema)
                s.put(keys.cmd(ctx.run, agent), b"\xc1")
                s.put(keys.sense(ctx.run, agent), wrong_schema)
            # the operator's keys: garbage, weights no agent can apply (forged: encode refuses
            # them) and a well-formed change for a step every agent has begun
            s.put(keys.faults(ctx.run), b"\x00garbage\xff")
            s.put(keys.mission_weights(ctx.run), wrong_schema)
            for weights in ({"no_such_weight": 1.0}, {"target_attraction": -4.0}):
                s.put(keys.mission_weights(ctx.run), msgpack.packb(
                    {"kind": "mission_weights", "v": codec.SCHEMA_VERSION, "sender": "operator",
                     "step": step + 1, "t_s": 0.0, "weights": weights}))
            s.put(keys.mission_weights(ctx.run),
                  codec.encode(MissionWeights(Header("operator", 0, 0.0), {"target_attraction": 0.0})))
            # a well-formed Sense far ahead, for another agent, on uav_0's key: it must neither
            # steer uav_0 nor, as the newest, hide the real Sense of its step
            forged = Sense(Header("world", step + 1000, 0.0), "uav_1", np.zeros(4),
                           Footprint("uav_1", step + 1000, (0.0, 0.0), (60.0, 45.0), 2.0, 0.02), (), ("uav_1",))
            s.put(keys.sense(ctx.run, "uav_0"), codec.encode(forged))
            sent["n"] = 17

    summary, out = run_once(tmp_path, "garbage", scenario(), on_step=inject)
    base, _ = baseline
    assert summary["messages"]["malformed"] > 0
    links = json.loads((out / "links.json").read_text())
    for a in ("uav_0", "uav_1", "uav_2"):
        # garbage, wrong schema, two forged weights, one change for a step already begun
        assert links[a]["operator"]["malformed"] == 5, (a, links[a])
        assert "operator message(s): malformed" in (out / "logs" / f"{a}.log").read_text(), a
    assert links["uav_0"]["world"]["malformed"] >= 2  # the wrong-schema and the forged Sense
    for key in ("coverage_final", "targets_detected", "tracking_rmse_m", "map_digests",
                "mission_achievement_mean", "ospa_mean"):
        assert summary[key] == base[key], key


def test_every_child_exits_cleanly_on_sigterm_at_the_end(baseline):
    _, out = baseline
    exits = json.loads((out / "logs" / "exits.json").read_text())
    assert exits == {"uav_0": 0, "uav_1": 0, "uav_2": 0, "world": 0}


@pytest.mark.processes
def test_a_crashing_agent_ends_the_run_with_an_error_naming_it(tmp_path):
    from experiments.run.launcher import RunFailed

    run = f"t-crash-{uuid.uuid4().hex[:8]}"
    out = tmp_path / run
    with pytest.raises(RunFailed, match=r"(?s)agent uav_\d exited with code 2.*comm\.loss: must be <= 1.0 \(got 7.0\)"):
        launch(RunOptions(scenario=scenario(), run=run, out_dir=out, progress=False, plots=False,
                          agent_args=("--loss", "7")))
    for who, pid in json.loads((out / "logs" / "pids.json").read_text()).items():
        assert not Path(f"/proc/{pid}").exists(), who


@pytest.mark.processes
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_interrupting_the_launcher_ends_every_child(tmp_path, sig, processes):
    import subprocess

    out = tmp_path / "interrupted"
    proc = processes.swarmtrack("run", "--scenario", str(SMALL), "--steps", "100000", "--no-progress", "--no-plots",
                                "--out", str(out), "--run", f"t-int-{uuid.uuid4().hex[:8]}",
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    processes.wait_started(proc, lambda: [out / "recording.bin"])
    processes.children_of([out])
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    # the shell's convention for a command a signal stopped: 128 + its number (130, 143)
    assert proc.returncode == 128 + sig and f"interrupted ({'Ctrl-C' if sig == signal.SIGINT else 'SIGTERM'})" in err
    for who, pid in json.loads((out / "logs" / "pids.json").read_text()).items():
        assert not Path(f"/proc/{pid}").exists(), who


@pytest.mark.processes
def test_children_stop_by_themselves_when_the_launcher_is_killed_outright(tmp_path, processes):
    import subprocess
    import sys
    import time

    out = tmp_path / "orphaned"
    proc = processes.swarmtrack("run", "--scenario", str(SMALL), "--steps", "100000", "--no-progress", "--no-plots",
                                "--out", str(out), "--run", f"t-orphan-{uuid.uuid4().hex[:8]}",
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    processes.wait_started(proc, lambda: [out / "recording.bin"])
    pids = processes.children_of([out])
    # on Linux the kernel tells each child (PR_SET_PDEATHSIG), no thread polls for it
    if sys.platform.startswith("linux"):
        for name in ("world", "uav_0", "uav_1", "uav_2"):
            assert "ends: PR_SET_PDEATHSIG" in (out / "logs" / f"{name}.log").read_text(), name
    proc.kill()  # SIGKILL: the launcher cannot end anybody
    proc.wait()
    # each child gets SIGTERM from the kernel (or polls its parent every 0.5 s), then stops as on SIGTERM
    deadline = time.monotonic() + 15
    while any(Path(f"/proc/{pid}").exists() for pid in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [who for who, pid in pids.items() if Path(f"/proc/{pid}").exists()]
    assert not alive, f"still running after the launcher died: {alive}"


@pytest.mark.processes
def test_a_world_and_an_agent_started_by_hand_run_and_both_end_by_themselves(tmp_path):
    import sys

    from common.config import dump_scenario
    from common.session import free_port
    from conftest import run_world_and_agent

    path = tmp_path / "one.toml"
    dump_scenario(scenario(agents=1, targets=1, steps=20), path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = f"t-hand-{uuid.uuid4().hex[:8]}"
    common = ["--run", run, "--scenario", str(path), "--connect", endpoint]
    world, world_log, agent, agent_log = run_world_and_agent(sys.executable, common, endpoint, linger_s=1,
                                                             agent_timeout_s=20)
    assert world.returncode == 0 and "done: 20 steps" in world_log, world_log
    assert agent.returncode == 0 and "run over" in agent_log and "20 steps" in agent_log, agent_log


@pytest.mark.processes
def test_realtime_paces_steps_by_the_wall_clock(tmp_path):
    import dataclasses

    sc = dataclasses.replace(scenario(steps=30), dt_s=0.05)
    run = f"t-rt-{uuid.uuid4().hex[:8]}"
    summary = launch(RunOptions(scenario=sc, run=run, out_dir=tmp_path / run, progress=False, plots=False,
                                realtime=True))
    assert summary["steps"] == 30
    # 30 steps of 0.05 s cannot take less than 29 intervals of wall time
    assert summary["wall_s"] >= 29 * 0.05 - 0.05
    assert summary["coverage_final"] > 0.0


@pytest.mark.processes
def test_in_realtime_a_restarted_agent_rejoins_with_a_peers_map(tmp_path):
    import dataclasses

    events = {}

    def kill_then_restart(step: int, ctx: RunContext) -> None:
        if step >= 10 and "killed" not in events:
            events["old_pid"] = ctx.pids["uav_2"]
            os.kill(events["old_pid"], signal.SIGKILL)
            events["killed"] = step
        elif "killed" in events and "restarted" not in events and not Path(f"/proc/{events['old_pid']}").exists():
            events["restarted"] = ctx.restart_agent("uav_2")

    # 0.05 s steps: the new process (forked by the fork server, a fraction of a second to join
    # on an idle machine) has some 3.5 s to join, times how busy the machine is
    sc = dataclasses.replace(scenario(steps=round(80 * slowdown())), dt_s=0.05)
    run = f"t-rtrestart-{uuid.uuid4().hex[:8]}"
    out = tmp_path / run
    summary = launch(RunOptions(scenario=sc, run=run, out_dir=out, progress=False, plots=False, realtime=True,
                                on_step=kill_then_restart))
    for who, pid in json.loads((out / "logs" / "pids.json").read_text()).items():
        assert not Path(f"/proc/{pid}").exists(), who
    assert [x["agent"] for x in summary["lost_agents"]] == ["uav_2"]
    assert [x["agent"] for x in summary["rejoined_agents"]] == ["uav_2"]
    assert "joined late: recovered the knowledge map of step" in (out / "logs" / "uav_2.restart1.log").read_text()
