"""``python -m agent --print-systemd-unit``: the unit's ExecStart is a command line the agent
accepts, for any options given; systemd itself reads the unit without a complaint.

The property test fills in the placeholders as a user does (an id, a run, the scenario, the
router, the fleet directory) and runs the agent's own parser and checks on the unit's
ExecStart (``agent.node.check_options``, what ``python -m agent`` runs before it opens
anything), with real files: a refused combination must be refused when the unit is printed,
and only a combination the agent refuses may be.
"""

from __future__ import annotations

import contextlib
import io
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.ports import service
from agent.node import build_parser, check_options
from common.config import ScenarioError, load_scenario
from common.session import MeshConfigError

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "small.toml"
ROUTER = "tls/192.0.2.1:7447"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """A fleet directory (every team member's certificate and key, keys 0600) and a Zenoh file."""
    d = tmp_path_factory.mktemp("unit")
    fleet = d / "fleet"
    fleet.mkdir(mode=0o700)
    (fleet / "ca.pem").write_text("")
    for a in load_scenario(SMALL).agent_ids():
        (fleet / f"{a}.pem").write_text("")
        (fleet / f"{a}.key").touch(mode=0o600)
    # a file of the user's own sets where to connect (the unit then gives no --connect)
    (d / "zenoh.json5").write_text('{ connect: { endpoints: ["tls/192.0.2.1:7447"] } }\n')
    return {"fleet": str(fleet), "zenoh": str(d / "zenoh.json5")}


def _exec_start(unit: str) -> list[str]:
    """The ExecStart command line as systemd splits it (C-style quotes; ``%%`` and ``$$`` are
    one ``%`` and ``$``)."""
    line = next(x for x in unit.splitlines() if x.startswith("ExecStart="))
    return [a.replace("%%", "%").replace("$$", "$") for a in shlex.split(line.split("=", 1)[1])]


def _filled(argv: list[str], fleet: str) -> list[str]:
    """What the user does before installing the unit: every placeholder replaced, the fleet's
    files where the unit looks for them."""
    names = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--tls-name"]
    real = {"<AGENT_ID>": names[-1] if names else "uav_0", "<RUN>": "r1", "<SCENARIO_TOML>": str(SMALL),
            "tls/<ROUTER_HOST>:7447": ROUTER, "<MAVLINK_URL>": "udpin:0.0.0.0:14540",
            service.DEFAULT_TLS_DIR: fleet}
    return [real.get(a, a) for a in argv]


def _agent_refuses(argv: list[str]) -> str | None:
    """Why ``python -m agent ARGV`` would stop before opening anything (None: it would start)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            check_options(build_parser().parse_args(argv))
    except SystemExit as exc:
        return f"{exc.code} {err.getvalue()}"
    except (ScenarioError, MeshConfigError, ValueError) as exc:
        return str(exc)
    return None


def _print_unit(options: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = service.print_unit(options)
    return code, out.getvalue(), err.getvalue()


def _pick(draw, option: str, values: list) -> list[str]:
    value = draw(st.sampled_from([None, *values]))
    return [] if value is None else [option, str(value)]


@st.composite
def unit_options(draw, files: dict[str, str]) -> list[str]:
    """Options a user might give, good and bad, in any order (the ids are of the filled-in
    scenario's team: which team a scenario file holds is known only where it runs)."""
    groups = [
        _pick(draw, "--id", ["uav_0", "uav_2", "not an id"]),
        _pick(draw, "--run", ["r1", "bad/run"]),
        _pick(draw, "--scenario", [str(SMALL)]),
        _pick(draw, "--mode", ["client", "peer", "router"]),
        *(["--connect", e] for e in draw(st.lists(st.sampled_from(
            [ROUTER, "tcp/192.0.2.1:7447", "quic/192.0.2.1:7447", "tls/no-port"]), max_size=2))),
        *(["--listen", e] for e in draw(st.lists(st.sampled_from(["tls/0.0.0.0:7447", "tcp/0.0.0.0:7447"]),
                                                 max_size=1))),
        _pick(draw, "--zenoh-config", [files["zenoh"]]),
        _pick(draw, "--tls-dir", [files["fleet"]]),
        _pick(draw, "--tls-name", ["uav_0", "uav_1"]),
        _pick(draw, "--lease-ms", [500, 0]),
        _pick(draw, "--linger-s", [5.0, -1.0]),
        _pick(draw, "--loss", [0.2, 3.0]),
        _pick(draw, "--vehicle", ["world", "mavlink"]),
        _pick(draw, "--sensor", ["world", "detector"]),
        _pick(draw, "--mavlink", ["udpin:0.0.0.0:14540"]),
        _pick(draw, "--setpoint-hz", [10.0, -1.0]),
        ["--realtime"] if draw(st.booleans()) else [],
        ["--multicast-scouting"] if draw(st.booleans()) else [],
    ]
    return [a for g in draw(st.permutations(groups)) for a in g]


@pytest.mark.parametrize("seed_options", [[]])  # one module fixture; hypothesis draws the options
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_printed_unit_starts_an_agent_and_only_a_refused_combination_prints_none(files, seed_options, data):
    options = seed_options + data.draw(unit_options(files))
    code, unit, err = _print_unit(options)
    planned = _filled(service.agent_argv(options), files["fleet"])
    if code == 0:
        argv = _exec_start(unit)
        assert argv[:3] == [sys.executable, "-m", "agent"]
        assert argv[3:] == service.agent_argv(options)
        why = _agent_refuses(_filled(argv[3:], files["fleet"]))
        assert why is None, f"the unit's agent would refuse {argv[3:]}: {why}"
    else:
        assert code == 2 and err.strip() and unit == "", (code, err)
        assert _agent_refuses(planned) is not None, f"refused, but the agent accepts {planned}: {err}"


def test_a_plain_endpoint_is_refused_by_the_secure_default_with_the_way_out():
    """The trap of issue 20: ``--connect tcp/...`` plus the default --tls-dir, which the agent refuses."""
    code, unit, err = _print_unit(["--connect", "tcp/192.0.2.10:7447"])
    assert code == 2 and unit == ""
    assert "tcp/192.0.2.10:7447" in err and "tls/HOST:PORT" in err and "--zenoh-config" in err, err
    # the secure spelling of the same is printed
    code, unit, _ = _print_unit(["--connect", "tls/192.0.2.10:7447"])
    assert code == 0 and "--connect tls/192.0.2.10:7447 " in unit and "--tls-dir /etc/swarmtrack/tls" in unit


def test_a_client_that_listens_still_gets_a_router_to_connect_to():
    assert "--connect" in service.agent_argv(["--listen", "tls/0.0.0.0:7447"])
    assert "--connect" not in service.agent_argv(["--mode", "peer", "--listen", "tls/0.0.0.0:7447"])


def test_a_relative_path_is_refused_the_service_runs_in_the_root_directory():
    code, unit, err = _print_unit(["--scenario", "scenario.toml"])
    assert code == 2 and unit == "" and "absolute" in err, err


@pytest.mark.parametrize("where", ["python", "scenario"])
def test_a_unit_needing_a_temporary_directory_does_without_a_private_one(where):
    """PrivateTmp=yes gives the service an empty /tmp of its own: a venv or file there is gone."""
    python = "/tmp/venv/bin/python" if where == "python" else service.DEFAULT_PYTHON
    options = ["--scenario", "/var/tmp/s.toml"] if where == "scenario" else []
    unit = service.systemd_unit(options, python=python)
    lines = [x for x in unit.splitlines() if x.startswith("PrivateTmp=")]
    assert lines == ["PrivateTmp=no"], lines
    assert service.systemd_unit(["--scenario", "/etc/s.toml"]).count("\nPrivateTmp=yes\n") == 1
    # the command says so when it prints such a unit (here: the scenario; the interpreter is this one)
    code, unit, err = _print_unit(["--scenario", "/tmp/s.toml"])
    assert code == 0 and "PrivateTmp=no" in unit and "warning" in err and "/tmp/s.toml" in err


def _verify(unit_text: str, tmp_path: Path) -> list[str]:
    unit = tmp_path / service.UNIT_NAME
    unit.write_text(unit_text)
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=120)
    # verify exits 0 on a line it ignores: every line naming the unit file is a defect of it
    # (User= may name an account this machine does not have)
    problems = [x for x in (out.stdout + out.stderr).splitlines() if service.UNIT_NAME in x and "user" not in x.lower()]
    return problems + ([f"exit {out.returncode}"] if out.returncode else [])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (Debian: apt-get install systemd)")
@pytest.mark.parametrize("options", [
    [],
    ["--id", "uav_3", "--run", "r1", "--scenario", "/etc/swarm track/50%.toml", "--connect", ROUTER, "--realtime"],
    ["--mode", "peer", "--listen", "tls/0.0.0.0:7447", "--vehicle", "mavlink", "--mavlink", "/dev/ttyACM0"],
    ["--zenoh-config", "/etc/z.json5", "--scenario", "/tmp/s.toml"],
], ids=["template", "quoted", "onboard-peer", "own-zenoh-in-tmp"])
@pytest.mark.processes
def test_systemd_reads_the_unit_without_a_complaint(tmp_path, options):
    problems = _verify(service.systemd_unit(options, python=sys.executable), tmp_path)
    assert not problems, problems
