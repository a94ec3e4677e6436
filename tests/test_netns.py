"""An agent on another host than its router: two Linux network namespaces joined by a veth pair.

Namespace "a" is the ground station: a Zenoh router (tests/netns_router.py) listening only on
its veth address, and the world process (an agent in lockstep needs a world), a client of
that router. Namespace "b" is the UAV: one agent, a client that connects to the router's veth
address (explicit endpoint, multicast scouting off as always). Each namespace has only ``lo``
and its veth end, with no route beyond the /30 between them, so the run's traffic cannot
leave them. The agent joins, steps the whole (short) run, and leaves on SIGTERM with exit
code 0; every PID is gone and both namespaces are deleted afterwards, also when a test fails.

Needs root and iproute2: skipped with the reason otherwise (CI runs as root).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from common.config import dump_scenario, load_scenario
from netns_util import (RADIO_TBF, Host, NetnsError, TwoHosts, namespace_of, pids_in, run_ip,
                        unavailable_reason, wait_exec, wait_for_text)
from netns_router import READY

# every test here starts routers and nodes inside namespaces of its own
pytestmark = pytest.mark.processes

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "small.toml"
STEPS = 20
# a fresh namespace has every port free: no free_port() race
ROUTER_PORT = 7447
# lockstep runs use the launcher's long lease (experiments/run/launcher.py LOCKSTEP_LEASE_MS)
LEASE_MS = "10000"
START_S = 20.0   # one process's import and session (about 1 s here; generous for a loaded CI)
RUN_S = 30.0     # the world's whole short run, its start included
END_S = 15.0     # a node's exit after SIGTERM


@pytest.fixture
def hosts():
    """Two namespaces and their veth pair; deleted (and what runs in them killed) at the end."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    try:
        made = TwoHosts.create()
    except NetnsError as exc:
        pytest.skip(f"cannot create network namespaces here: {exc}")
    try:
        yield made
    finally:
        made.close()
        left = [h.ns for h in (made.a, made.b) if Path(f"/run/netns/{h.ns}").exists()]
        assert not left, f"namespaces left behind: {left}"


def node_env() -> dict[str, str]:
    """The launcher's child environment: unbuffered logs, one BLAS thread, lean Zenoh pools."""
    from experiments.run.launcher import ZENOH_RUNTIME_LEAN

    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1")
    env.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_LEAN)
    return env


def start(hosts: TwoHosts, host: Host, args: list[str], log: Path) -> subprocess.Popen:
    """``ip netns exec NS python ARGS``; checks that the PID is python's, inside NS."""
    proc = hosts.start(host, [sys.executable, *args], log, env=node_env(), cwd=ROOT)
    argv = wait_exec(proc, sys.executable)
    assert argv[1:] == args
    assert namespace_of(proc.pid) == host.ns
    return proc


def end(proc: subprocess.Popen, log: Path) -> str:
    """SIGTERM to ``proc``'s PID; its log once it exited with code 0."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=END_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{proc.args[4:7]} still running {END_S} s after SIGTERM:\n{log.read_text()}")
    text = log.read_text()
    assert proc.returncode == 0, f"{proc.args[4:7]} exited with {proc.returncode} on SIGTERM:\n{text}"
    return text


def bytes_received(host: Host) -> int:
    """What ``host``'s veth end has received, in bytes (the kernel's counter)."""
    stats = run_ip("-n", host.ns, "-s", "-j", "link", "show", "dev", host.dev)
    return int(json.loads(stats)[0]["stats64"]["rx"]["bytes"])


def scenario_file(tmp_path: Path) -> Path:
    path = tmp_path / "one.toml"
    dump_scenario(load_scenario(SMALL).with_overrides(agents=1, targets=1, steps=STEPS, seed=13), path)
    return path


def fly_over_the_link(hosts: TwoHosts, tmp_path: Path, agent_connect: str | None = None) -> dict[str, str]:
    """Router and world in ``hosts.a``, agent ``uav_0`` in ``hosts.b``: the world's short run
    with the agent in lockstep, then SIGTERM to the agent and the router. Asserts the agent
    stepped every step, each exit, and that every PID is gone; returns the three logs."""
    a, b = hosts.a, hosts.b
    for h in (a, b):
        # the namespace reaches nothing but the /30: the run's traffic stays in these two
        routes = run_ip("-n", h.ns, "route", "show")
        assert "default" not in routes and routes.strip().startswith("10.213."), routes
    endpoint = f"tcp/{a.address}:{ROUTER_PORT}"
    run = f"t-netns-{uuid.uuid4().hex[:8]}"
    common = ["--run", run, "--scenario", str(scenario_file(tmp_path)), "--lease-ms", LEASE_MS]
    logs = {name: tmp_path / f"{name}.log" for name in ("router", "world", "uav_0")}

    router = start(hosts, a, ["-m", "tests.netns_router", "--listen", endpoint, "--lease-ms", LEASE_MS],
                   logs["router"])
    wait_for_text(logs["router"], READY, router, START_S)
    world = start(hosts, a, ["-m", "world", *common, "--connect", endpoint, "--start-timeout", str(START_S)],
                  logs["world"])
    rx_before = bytes_received(b)
    # the agent lingers well past the run's end: it leaves when told (SIGTERM), not by itself
    agent = start(hosts, b, ["-m", "agent", "--id", "uav_0", *common, "--connect", agent_connect or endpoint,
                             "--linger-s", "120"], logs["uav_0"])
    pids = {"router": router.pid, "world": world.pid, "uav_0": agent.pid}

    deadline = time.monotonic() + RUN_S
    while world.poll() is None:
        # an agent that could not join (or crashed) fails the test at once, not at the world's timeout
        if agent.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the world did not finish {STEPS} steps (agent exit code {agent.returncode}, "
                        f"{RUN_S} s limit):\nagent:\n{logs['uav_0'].read_text()}\nworld:\n{logs['world'].read_text()}")
        time.sleep(0.05)
    world_log = logs["world"].read_text()
    agent_log_so_far = logs["uav_0"].read_text()
    assert world.returncode == 0, f"world exited with {world.returncode}:\n{world_log}\nagent:\n{agent_log_so_far}"
    assert "team alive: ['uav_0']" in world_log, world_log
    assert f"done: {STEPS} steps" in world_log, world_log
    # every step's Cmd came back over the link in time: the world never gave up waiting
    assert "no cmd from" not in world_log and "left the roster" not in world_log, world_log
    assert agent.poll() is None, f"the agent ended before being told (code {agent.returncode}):\n{agent_log_so_far}"

    agent_log = end(agent, logs["uav_0"])
    m = re.search(r"(\d+) steps; ms per step", agent_log)
    assert m is not None and int(m.group(1)) == STEPS, agent_log
    router_log = end(router, logs["router"])
    assert "router closed" in router_log, router_log
    # the agent's side of the link carried the run: its session and a Sense (> 100 B) per step
    assert bytes_received(b) - rx_before > 100 * STEPS

    for who, pid in pids.items():
        assert not Path(f"/proc/{pid}").exists(), f"{who} (pid {pid}) still running"
    for h in (a, b):
        assert pids_in(h.ns) == [], f"processes left in {h.ns}: {pids_in(h.ns)}"
    return {"router": router_log, "world": world_log, "uav_0": agent_log}


def test_an_agent_in_another_namespace_joins_steps_and_leaves(hosts, tmp_path):
    fly_over_the_link(hosts, tmp_path)


def test_an_agent_steps_over_a_radio_like_link_capped_at_2_mbit(hosts, tmp_path):
    for h in (hosts.a, hosts.b):
        h.shape(*RADIO_TBF)
        assert "tbf" in h.qdisc() and "2Mbit" in h.qdisc(), h.qdisc()
    fly_over_the_link(hosts, tmp_path)
    for h in (hosts.a, hosts.b):
        stats = run_ip("netns", "exec", h.ns, "tc", "-s", "qdisc", "show", "dev", h.dev)
        sent = re.search(r"Sent (\d+) bytes", stats)
        # both directions went through the token bucket
        assert sent is not None and int(sent.group(1)) > 0, stats


def test_the_router_is_not_reachable_outside_its_namespace(hosts, tmp_path):
    # the same port on the agent's own loopback: no router there, so the agent cannot open its
    # session (exit 1, saying so) -- the namespaces really are separate hosts
    endpoint = f"tcp/127.0.0.1:{ROUTER_PORT}"
    router = start(hosts, hosts.a, ["-m", "tests.netns_router", "--listen", f"tcp/{hosts.a.address}:{ROUTER_PORT}",
                                    "--listen", endpoint], tmp_path / "router.log")
    wait_for_text(tmp_path / "router.log", READY, router, START_S)
    log = tmp_path / "uav_0.log"
    agent = start(hosts, hosts.b, ["-m", "agent", "--id", "uav_0", "--run", "t-netns-no", "--scenario",
                                   str(scenario_file(tmp_path)), "--connect", endpoint], log)
    try:
        agent.wait(timeout=START_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the agent neither failed nor joined in {START_S} s:\n{log.read_text()}")
    assert agent.returncode == 1 and "could not open a Zenoh client session" in log.read_text(), log.read_text()
    end(router, tmp_path / "router.log")
