"""The onboard install: ``pip install swarmtrack`` without the lab, and the agent's service unit.

``test_a_lab_free_install_runs_the_agent_and_the_world`` (marker ``install``, ~20 s) builds a
wheel of this tree, installs it into a fresh venv with ``--no-index`` and lets pip resolve its
requirements against a venv that holds only the runtime closure of the wheel's metadata: those
distributions are linked from the test venv rather than downloaded (offline, seconds), and
nothing of the lab is linked, so any import of it on the agent's or the world's path fails.
Building the wheel fetches the build backend (``setuptools``) as ``pip install -e .`` does.
"""

from __future__ import annotations

import email
import importlib.metadata
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import uuid
import zipfile
from pathlib import Path

import pytest

from agent.ports import service

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "small.toml"
SOURCES = ("pyproject.toml", "README.md", "common", "agent", "world", "experiments")
# top-level modules of the lab extra (and of the tests): none may load on the agent's or world's path
LAB_MODULES = {"matplotlib", "tqdm", "threadpoolctl", "cryptography", "PIL", "filterpy", "pytest", "hypothesis",
               "experiments"}


def _requirement_name(req: str) -> str:
    return re.match(r"[A-Za-z0-9._-]+", req.strip()).group(0)


def runtime_closure(requires: list[str]) -> list[str]:
    """Distribution names reached from ``requires`` (Requires-Dist lines) through the installed
    metadata, leaving out every requirement behind a marker (extras, other Pythons)."""
    todo = [_requirement_name(r) for r in requires if ";" not in r]
    seen: dict[str, None] = {}
    while todo:
        name = todo.pop()
        canonical = importlib.metadata.distribution(name).metadata["Name"]
        if canonical in seen:
            continue
        seen[canonical] = None
        todo += [_requirement_name(r) for r in importlib.metadata.requires(canonical) or [] if ";" not in r]
    return list(seen)


def link_distributions(names: list[str], site: Path) -> None:
    """Symlink each installed distribution's top-level entries (package, libs, dist-info) into ``site``."""
    for name in names:
        dist = importlib.metadata.distribution(name)
        base = Path(dist.locate_file(""))
        for top in sorted({f.parts[0] for f in dist.files or () if f.parts[0] != ".."}):
            if not (site / top).exists():
                (site / top).symlink_to(base / top)


def _run(cmd: list, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="module")
def lab_free_venv(tmp_path_factory) -> Path:
    """A fresh venv with swarmtrack's wheel and its runtime requirements, without the lab."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(ROOT / name, src / name)
    built = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", tmp / "dist", src], timeout=180)
    if built.returncode != 0 and "No matching distribution found for setuptools" in built.stderr:
        pytest.skip(f"no package index to fetch the build backend from: {built.stderr.strip()[-300:]}")
    assert built.returncode == 0, built.stderr
    wheel = next((tmp / "dist").glob("swarmtrack-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        meta = email.message_from_bytes(z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))))
    requires = meta.get_all("Requires-Dist") or []
    venv = tmp / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", venv])
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    assert site.is_dir() and site != Path(sysconfig.get_path("purelib"))
    link_distributions(runtime_closure(requires), site)
    pip = [sys.executable, "-m", "pip", "--python", python]
    installed = _run([*pip, "install", "-q", "--no-index", wheel])
    assert installed.returncode == 0, installed.stderr
    checked = _run([*pip, "check"])
    assert checked.returncode == 0, checked.stdout + checked.stderr
    return venv


@pytest.mark.install
def test_a_lab_free_install_runs_the_agent_and_the_world(lab_free_venv, tmp_path):
    from common.config import dump_scenario, load_scenario
    from common.session import free_port
    from conftest import run_world_and_agent

    python = lab_free_venv / "bin" / "python"
    listed = _run([sys.executable, "-m", "pip", "--python", python, "list", "--format=freeze"]).stdout
    names = {line.split("==")[0].lower() for line in listed.splitlines()}
    assert "swarmtrack" in names and "eclipse-zenoh" in names
    assert not names & {"matplotlib", "tqdm", "threadpoolctl", "filterpy", "pytest"}, names

    for package in ("agent", "world"):
        helped = _run([python, "-m", package, "--help"], cwd=tmp_path)
        assert helped.returncode == 0 and f"python -m {package}" in helped.stdout, helped.stderr

    # one world and one agent of the installed package, to the end of a short run
    path = tmp_path / "one.toml"
    dump_scenario(load_scenario(SMALL).with_overrides(agents=1, targets=1, steps=5, seed=3), path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--run", f"t-install-{uuid.uuid4().hex[:8]}", "--scenario", str(path), "--connect", endpoint]
    world, world_log, agent, agent_log = run_world_and_agent(python, common, endpoint, linger_s=0,
                                                             agent_timeout_s=30, cwd=tmp_path)
    assert world.returncode == 0 and "done: 5 steps" in world_log, world_log
    assert agent.returncode == 0 and "run over" in agent_log, agent_log
    where = _run([python, "-c", "import agent, world; print(agent.__file__); print(world.__file__)"], cwd=tmp_path)
    assert all(Path(f).is_relative_to(lab_free_venv) for f in where.stdout.split()), where.stdout

    ran = _run([lab_free_venv / "bin" / "swarmtrack", "run", "--steps", "3"], cwd=tmp_path)
    assert ran.returncode == 2, ran.stdout + ran.stderr
    assert ran.stderr.count("\n") == 1 and "swarmtrack[lab]" in ran.stderr and "matplotlib" in ran.stderr
    assert "Traceback" not in ran.stderr and not (tmp_path / "runs").exists()


@pytest.mark.processes
def test_the_agent_and_the_world_load_nothing_of_the_lab_even_where_it_is_installed():
    """In this venv the lab is installed: nothing on the agent's or world's path may load it."""
    probe = ("import sys, runpy\n"
             "import agent.node, agent.ports.service, world.node\n"
             f"lab = {sorted(LAB_MODULES)!r}\n"
             "print(sorted({m.split('.')[0] for m in sys.modules} & set(lab)))\n")
    out = _run([sys.executable, "-c", probe], cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
    for package in ("agent", "world"):
        timed = _run([sys.executable, "-X", "importtime", "-m", package, "--help"], cwd=ROOT)
        assert timed.returncode == 0, timed.stderr
        loaded = {line.split("|")[-1].strip().split(".")[0] for line in timed.stderr.splitlines()
                  if line.startswith("import time:")}
        assert {"zenoh", "numpy"} <= loaded and not loaded & LAB_MODULES, sorted(loaded & LAB_MODULES)


def test_the_lab_commands_name_the_extra_when_it_is_missing(monkeypatch, capsys):
    from experiments import cli

    monkeypatch.setattr(cli, "missing_extra", lambda extra: ["matplotlib", "tqdm"] if extra == "lab" else [])
    for argv in (["run"], ["replay", "x"], ["plot", "x"], ["sweep"], ["bench", "swarm"]):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err == f"swarmtrack {argv[0]}: needs the lab extra (not installed: matplotlib, tqdm): " \
                      "pip install 'swarmtrack[lab]'\n"
    # the commands that need no lab extra reach their body (stubbed here) all the same
    reached = []
    monkeypatch.setattr(cli, "exit_code_of", lambda prog, body: reached.append(prog) or 0)
    for argv in (["bench", "core"], ["inject", "x"]):
        assert cli.main(argv) == 0 and capsys.readouterr().err == "", argv
    assert reached == ["swarmtrack", "swarmtrack"]


def test_the_lab_extra_is_declared_and_installed_here():
    from experiments import cli

    requires = importlib.metadata.requires("swarmtrack") or []
    lab = {_requirement_name(r) for r in requires if re.search(r"""extra\s*==\s*["']lab["']""", r)}
    assert lab == {"matplotlib", "tqdm", "threadpoolctl", "cryptography"}
    assert cli.missing_extra("lab") == [] and cli.missing_extra("no-such-extra") == []


# ---------------------------------------------------------------- the service unit

def test_the_unit_file_in_the_repo_is_the_generated_one():
    assert (ROOT / "docs" / service.UNIT_NAME).read_text() == service.systemd_unit()


@pytest.mark.processes
def test_the_printed_unit_runs_this_interpreter_with_placeholders_for_what_is_missing():
    out = _run([sys.executable, "-m", "agent", "--print-systemd-unit"], cwd=ROOT)
    assert out.returncode == 0, out.stderr
    code_dir = str(Path(service.__file__).resolve().parents[1])  # the agent package
    assert out.stdout == service.systemd_unit(python=sys.executable, code_dir=code_dir)
    lines = dict(line.split("=", 1) for line in out.stdout.splitlines() if "=" in line and not line.startswith("#"))
    assert lines["Restart"] == "on-failure" and lines["KillSignal"] == "SIGTERM"
    assert lines["User"] not in ("root", "0") and lines["StandardOutput"] == "journal"
    assert lines["ExecStart"] == (f"{sys.executable} -m agent --id <AGENT_ID> --run <RUN> "
                                  "--scenario <SCENARIO_TOML> --connect tls/<ROUTER_HOST>:7447 "
                                  "--tls-dir /etc/swarmtrack/tls")


@pytest.mark.processes
def test_the_unit_takes_the_options_given_and_quotes_them_for_systemd():
    out = _run([sys.executable, "-m", "agent", "--print-systemd-unit", "--id", "uav_3", "--realtime",
                "--scenario", "/etc/swarm track/50%.toml", "--zenoh-config", "/etc/z.json5"], cwd=ROOT)
    assert out.returncode == 0, out.stderr
    exec_start = next(line for line in out.stdout.splitlines() if line.startswith("ExecStart="))
    assert exec_start == (f'ExecStart={sys.executable} -m agent --id uav_3 --realtime '
                          '--scenario "/etc/swarm track/50%%.toml" --zenoh-config /etc/z.json5 --run <RUN>')
    peer = service.agent_argv(["--mode", "peer", "--listen", "tls/0.0.0.0:7447"])
    assert peer[-4:] == ["--scenario", "<SCENARIO_TOML>", "--tls-dir", "/etc/swarmtrack/tls"]
    # a Zenoh file of the user's own decides the mesh, TLS included
    assert "--tls-dir" not in service.agent_argv(["--zenoh-config", "/etc/z.json5"])


def test_the_unit_doubles_dollars_and_quotes_quotes_for_systemd():
    unit = service.systemd_unit(["--id", "uav_$1", "--scenario", '/etc/a"b.toml'], python="/usr/bin/python3")
    exec_start = next(line for line in unit.splitlines() if line.startswith("ExecStart="))
    assert exec_start.startswith('ExecStart=/usr/bin/python3 -m agent --id uav_$$1 --scenario "/etc/a\\"b.toml" '), \
        exec_start


@pytest.mark.processes
def test_a_misspelt_option_is_refused_before_a_unit_is_printed():
    out = _run([sys.executable, "-m", "agent", "--print-systemd-unit", "--sceanrio", "s.toml"], cwd=ROOT)
    assert out.returncode == 2 and "--sceanrio" in out.stderr and out.stdout == ""
    out = _run([sys.executable, "-m", "agent", "--print-systemd-unit", "--exit-with-parent"], cwd=ROOT)
    assert out.returncode == 2 and "--exit-with-parent" in out.stderr and out.stdout == ""


@pytest.mark.processes
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_printed_unit(tmp_path):
    unit = tmp_path / service.UNIT_NAME
    unit.write_text(service.systemd_unit(python=sys.executable))
    out = _run(["systemd-analyze", "verify", unit])
    # User= names an account this machine need not have; anything else is a defect of the unit
    problems = [line for line in (out.stdout + out.stderr).splitlines() if line.strip() and "swarmtrack" in line
                and "user" not in line.lower()]
    assert not problems, problems


def test_ci_runs_the_readmes_test_command_verbatim():
    readme = (ROOT / "README.md").read_text()
    command = next(line for line in readme.splitlines() if "python -m pytest -q" in line and "pip install" in line)
    assert "'.[lab,test]'" in command
    assert command in (ROOT / ".ci" / "run").read_text()
    assert "pip install -q -e '.[lab]'" in readme


@pytest.mark.install
def test_a_lab_free_install_flies_the_stand_in_over_mavlink(lab_free_venv, tmp_path):
    """The onboard path of the installed package alone: ``swarmtrack sim-vehicle`` and an agent
    in MAVLink mode (pymavlink, the detector port) fly 8 realtime steps together; the venv has no
    matplotlib or tqdm, so any import of the lab on that path would end a process with an error."""
    import dataclasses
    import time

    from common.config import dump_scenario, load_scenario
    from common.session import free_port
    from conftest import slowdown, wait_for
    from experiments.run.launcher import free_udp_port

    python = lab_free_venv / "bin" / "python"
    helped = _run([lab_free_venv / "bin" / "swarmtrack", "sim-vehicle", "--help"], cwd=tmp_path)
    assert helped.returncode == 0 and "--mavlink" in helped.stdout, helped.stderr
    # realtime: on a busy machine the processes start, and the stand-in answers, that much slower
    slow = slowdown()
    sc = load_scenario(SMALL).with_overrides(agents=1, targets=1, steps=8, seed=3)
    path = tmp_path / "onboard.toml"
    dump_scenario(dataclasses.replace(sc, dt_s=0.5 * slow), path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mesh = ["--run", f"t-onboard-{uuid.uuid4().hex[:8]}", "--scenario", str(path), "--connect", endpoint]
    port = free_udp_port()
    epoch = repr(time.time() + 6.0 * slow)
    procs = []
    logs = {name: tmp_path / f"{name}.log" for name in ("router", "vehicle", "agent")}

    def start(name, cmd, cwd):
        with open(logs[name], "wb") as log:
            procs.append(subprocess.Popen([str(c) for c in cmd], stdout=log, stderr=subprocess.STDOUT, cwd=cwd))
        return procs[-1]

    try:
        router = start("router", [sys.executable, "-m", "tests.netns_router", "--listen", endpoint], ROOT)
        # the others connect as clients: the router must listen first
        assert wait_for(lambda: "router listening on" in logs["router"].read_text() or router.poll() is not None, 30)
        assert router.poll() is None, logs["router"].read_text()
        vehicle = start("vehicle", [lab_free_venv / "bin" / "swarmtrack", "sim-vehicle", "--id", "uav_0", "--mavlink",
                                    f"udpin:127.0.0.1:{port}", *mesh, "--epoch-s", epoch, "--linger-s", "1"],
                        tmp_path)
        agent = start("agent", [python, "-m", "agent", "--id", "uav_0", *mesh, "--realtime", "--vehicle", "mavlink",
                                "--mavlink", f"udpout:127.0.0.1:{port}", "--sensor", "detector", "--epoch-s", epoch,
                                "--mavlink-timeout-s", repr(1.0 * slow), "--linger-s", "1"], tmp_path)
        # bounded: the run is 8 steps of 0.5 s from the epoch, 6 s ahead; a vehicle that ends early
        # (an error) leaves the agent without state, so stop waiting for it then
        assert wait_for(lambda: vehicle.poll() is not None, 60 * slow), "the stand-in did not end"
        assert vehicle.returncode == 0, logs["vehicle"].read_text()[-2000:]
        agent.wait(timeout=30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
    agent_log, vehicle_log = logs["agent"].read_text(), logs["vehicle"].read_text()
    assert agent.returncode == 0 and re.search(r"\b8 steps; ms per step", agent_log), agent_log[-2000:]
    assert vehicle.returncode == 0, vehicle_log[-2000:]
    applied = re.search(r"setpoints applied \{([^}]*)\}", vehicle_log)
    assert applied and sum(int(v) for v in re.findall(r": (\d+)", applied.group(1))) > 0, vehicle_log[-2000:]
