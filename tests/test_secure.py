"""The secure profile end to end: mutual TLS on loopback, the roster's access rules on the router,
and no key material in a run's folder.

Real Zenoh sessions and real world and agent processes on 127.0.0.1 only: a free port and a
run prefix per test, bounded waits, every process ended by PID (the launcher's children are
checked gone). Denied traffic is dropped silently by Zenoh, so the forgery test looks at the
receivers: the recording (the recorder sees everything the router routes), the nodes' edge
counters and the run's results.
"""

from __future__ import annotations

import base64
import csv
import json
import os
import stat
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common import codec, keys, recording
from common.edges import UNKNOWN
from common import session as ms
from common.messages import Cmd, FaultChange, Footprint, Header, MissionWeights, Sense, Share, TrackTable
from common.session import MeshConfig, MeshConfigError, MeshOpenError, TlsFiles, tls_files_in
from experiments.fleet.certs import fleet_names, init_ca, issue
from experiments.run.launcher import RunContext, RunOptions, launch
from test_runtime import SMALL, scenario, without_timing

STEPS = 24
FORGE_AT_STEP = 4
# values no real message of the run carries: what the forger's payloads are found by
MARK_M = 4242.4242
MARK_LOSS = 0.4242
MARK_WEIGHT = 42.42
CONTROL = b"forger-control-4242"


def _run_id(name: str) -> str:
    return f"t-sec-{name}-{uuid.uuid4().hex[:8]}"


def _fleet(directory: Path, agents: list[str], extra: tuple[str, ...] = ()) -> Path:
    init_ca(directory)
    issue(directory, [*fleet_names(agents), *extra])
    return directory


def _secure_router(fleet: Path, port: int, agents: list[str], run: str) -> MeshConfig:
    from common.access import access_control

    return MeshConfig(mode="router", listen=(f"tls/127.0.0.1:{port}",), tls=tls_files_in(fleet, "router"),
                      access_control=access_control(run, agents))


def _launch(tmp: Path, name: str, steps: int = STEPS, **options) -> tuple[dict, Path]:
    run = _run_id(name)
    out = tmp / run
    summary = launch(RunOptions(scenario=scenario(steps=steps), run=run, out_dir=out, progress=False, plots=False,
                                **options))
    for who, pid in json.loads((out / "logs" / "pids.json").read_text()).items():
        assert not Path(f"/proc/{pid}").exists(), f"{who} (pid {pid}) still running"
    return summary, out


class _Secret(list):
    """A key's pieces, never shown in a test report."""

    def __repr__(self) -> str:
        return "<key material>"


def _key_bodies(directory: Path) -> dict[str, list[str]]:
    """Each private key file's base64 body: whole, and line by line (a log may wrap it)."""
    out = {}
    for path in sorted(directory.glob("*.key")):
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("-----")]
        base64.b64decode("".join(lines), validate=True)  # it is the body, not a header
        out[path.name] = _Secret(["".join(lines), *lines])
    return out


def _assert_no_key_material(folder: Path, bodies: dict[str, list[str]]) -> int:
    """No file under ``folder`` (the logs included) holds any of ``bodies``; returns the files read."""
    files = [p for p in folder.rglob("*") if p.is_file()]
    for p in files:
        data = p.read_bytes()
        for name, pieces in bodies.items():
            for piece in pieces:
                assert piece.encode() not in data, f"{p} holds (part of) the private key {name}"
    return len(files)


# ---------------------------------------------------------------- who may open a session

def test_only_a_certificate_of_the_fleet_opens_a_session_to_a_secure_router(tmp_path):
    fleet = _fleet(tmp_path / "fleet", ["uav_0", "uav_1"])
    stranger = _fleet(tmp_path / "stranger", ["uav_0", "uav_1"])  # same names, another CA
    run, port = _run_id("open"), ms.free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    # TLS with the fleet's CA but no certificate of its own (Zenoh's mTLS off on this side)
    no_cert = tmp_path / "no_cert.json5"
    no_cert.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(fleet / "ca.pem")}}}}))
    # ... which is a working TLS client where the router asks for no certificate
    lax, lax_port = tmp_path / "lax.json5", ms.free_port()
    lax.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tls/127.0.0.1:{lax_port}"]},
                               "transport": {"link": {"tls": {"listen_private_key": str(fleet / "router.key"),
                                                              "listen_certificate": str(fleet / "router.pem")}}}}))
    with ms.open_session(MeshConfig(mode="router", config_file=str(lax))):
        with ms.open_session(MeshConfig(mode="client", connect=(f"tls/127.0.0.1:{lax_port}",),
                                        config_file=str(no_cert))) as s:
            assert s.info.zid() is not None
    with ms.open_session(_secure_router(fleet, port, ["uav_0", "uav_1"], run)):
        with ms.open_session(MeshConfig(mode="client", connect=(endpoint,), tls=tls_files_in(fleet, "uav_1"))) as s:
            assert s.info.zid() is not None  # the fleet's own certificate opens
        with pytest.raises(MeshOpenError, match="Unable to connect"):
            ms.open_session(MeshConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
        with pytest.raises(MeshOpenError, match="Unable to connect"):
            ms.open_session(MeshConfig(mode="client", connect=(endpoint,), config_file=str(no_cert)))
        with pytest.raises(MeshOpenError) as refused:
            ms.open_session(MeshConfig(mode="client", connect=(endpoint,), tls=tls_files_in(stranger, "uav_1")))
    # the message says what to check and names this node's files
    text = str(refused.value)
    assert "Unable to connect" in text and str(stranger / "uav_1.pem") in text and str(stranger / "ca.pem") in text


def test_a_secure_profile_refuses_plain_endpoints_and_open_keys_before_opening(tmp_path):
    fleet = _fleet(tmp_path / "fleet", ["uav_0"])
    tls = tls_files_in(fleet, "uav_0")
    with pytest.raises(MeshConfigError, match=r"tcp/127\.0\.0\.1:7447.*plain tcp"):
        MeshConfig(mode="client", connect=("tcp/127.0.0.1:7447",), tls=tls)
    with pytest.raises(MeshConfigError, match="plain udp"):
        MeshConfig(mode="peer", listen=("udp/127.0.0.1:7447",), tls=tls)
    # a secure peer or router with no listen endpoint listens on tls, never on Zenoh's plain default
    for mode, listen in (("peer", ms.PEER_SECURE_LISTEN), ("router", ms.ROUTER_SECURE_LISTEN)):
        conf = ms.zenoh_config(MeshConfig(mode=mode, tls=tls))
        assert json.loads(conf.get_json("listen/endpoints")) == [listen]
        assert json.loads(conf.get_json("transport/link/tls/listen_private_key")) == tls.key_pem
    conf = ms.zenoh_config(MeshConfig(mode="client", connect=("tls/127.0.0.1:7447",), tls=tls))
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == tls.cert_pem
    # a config file's plain endpoint is refused too
    plain = tmp_path / "plain.json5"
    plain.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:0"]}}))
    with pytest.raises(MeshConfigError, match=f"tcp/127.0.0.1:0.*{plain.name}"):
        ms.zenoh_config(MeshConfig(mode="peer", config_file=str(plain), tls=tls))
    # files: a missing one and a key others may read are named
    with pytest.raises(MeshConfigError, match="uav_9.pem.*does not exist"):
        ms.zenoh_config(MeshConfig(mode="client", connect=("tls/127.0.0.1:7447",), tls=tls_files_in(fleet, "uav_9")))
    os.chmod(tls.key_pem, 0o644)
    with pytest.raises(MeshConfigError, match=r"uav_0\.key.*readable by others.*chmod 600"):
        ms.zenoh_config(MeshConfig(mode="client", connect=("tls/127.0.0.1:7447",), tls=tls))


def test_tls_options_of_the_nodes_command_lines(tmp_path):
    import argparse

    p = argparse.ArgumentParser()
    ms.add_mesh_arguments(p)
    mc = ms.mesh_config_from_args(p.parse_args(["--connect", "tls/192.0.2.10:7447", "--tls-dir", str(tmp_path),
                                                "--tls-name", "uav_3"]))
    assert mc.tls == TlsFiles(str(tmp_path / "ca.pem"), str(tmp_path / "uav_3.pem"), str(tmp_path / "uav_3.key"))
    with pytest.raises(MeshConfigError, match="--tls-dir and --tls-name go together"):
        ms.mesh_config_from_args(p.parse_args(["--connect", "tls/192.0.2.10:7447", "--tls-dir", str(tmp_path)]))
    with pytest.raises(MeshConfigError, match="plain tcp"):
        ms.mesh_config_from_args(p.parse_args(["--connect", "tcp/192.0.2.10:7447", "--tls-dir", str(tmp_path),
                                                "--tls-name", "uav_3"]))


@pytest.mark.processes
def test_an_agent_takes_its_own_certificate_and_says_in_one_line_what_fails(tmp_path):
    """``--tls-name`` defaults to ``--id`` and may not differ from it (the router would drop
    everything the agent sends); a refused configuration exits 2, a mesh that cannot be
    opened exits 1, each with one line on stderr and no traceback. (The agent runs as its own
    process: a node blocks SIGTERM/SIGINT in its main thread for its signal thread.)"""
    import subprocess
    import sys

    def agent(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "agent", *args], capture_output=True, text=True, timeout=60,
                              stdin=subprocess.DEVNULL)

    fleet = _fleet(tmp_path / "fleet", ["uav_0", "uav_1"])
    common = ["--run", _run_id("tls-name"), "--scenario", str(SMALL), "--connect", f"tls/127.0.0.1:{ms.free_port()}",
              "--tls-dir", str(fleet)]
    out = agent("--id", "uav_0", *common, "--tls-name", "uav_1")
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(err) == 1 and "--tls-name 'uav_1' is not this agent's id 'uav_0'" in err[0]
    # its own name by default: the files are found, the open fails (no router there)
    out = agent("--id", "uav_0", *common)
    err = [line for line in out.stderr.strip().splitlines() if " INFO " not in line]
    assert out.returncode == 1 and len(err) == 1, out.stderr
    assert err[0].startswith("python -m agent: could not open a Zenoh client session")
    assert str(fleet / "uav_0.pem") in err[0] and "Traceback" not in out.stderr


@pytest.mark.processes
def test_a_nodes_certificate_cannot_serve_as_the_router(tmp_path):
    """Issue 29's first row: a router holding uav_3's certificate (a node's: clientAuth only, no
    host names), the agent uav_0 pointed at it. uav_0's TLS refuses it (no serverAuth), the
    agent exits 1 with one line saying what to check, and nothing reaches the rogue router.
    The control: a certificate of the router profile (what every leaf was before) in its place
    is accepted and routes uav_0's put, so the refusal is the profile's doing."""
    import subprocess
    import sys

    fleet = _fleet(tmp_path / "fleet", ["uav_0", "uav_3"])
    issue(fleet, ["uav_3_dual"], server=True)
    run = _run_id("rogue")
    endpoint = f"tls/127.0.0.1:{ms.free_port()}"
    got: list[str] = []
    with ms.open_session(MeshConfig(mode="router", listen=(endpoint,), tls=tls_files_in(fleet, "uav_3"))) as rogue:
        rogue.declare_subscriber(keys.everything(run), lambda sample: got.append(str(sample.key_expr)))
        out = subprocess.run([sys.executable, "-m", "agent", "--id", "uav_0", "--run", run, "--scenario", str(SMALL),
                              "--connect", endpoint, "--tls-dir", str(fleet)],
                             capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
                             env={**os.environ, "RUST_LOG": "warn"})
        time.sleep(0.2)
    assert out.returncode == 1, out.stderr
    ours = [line for line in out.stderr.splitlines() if line.startswith("python -m agent:")]
    assert len(ours) == 1 and "could not open a Zenoh client session" in ours[0] and "serverAuth" in ours[0], ours
    assert "Traceback" not in out.stderr
    # Zenoh's own reason, in its log
    assert "does not allow extended key usage for server authentication" in out.stdout + out.stderr
    assert got == []
    endpoint = f"tls/127.0.0.1:{ms.free_port()}"
    with ms.open_session(MeshConfig(mode="router", listen=(endpoint,), tls=tls_files_in(fleet, "uav_3_dual"))) as r:
        r.declare_subscriber(keys.everything(run), lambda sample: got.append(str(sample.key_expr)))
        with ms.open_session(MeshConfig(mode="client", connect=(endpoint,), tls=tls_files_in(fleet, "uav_0"))) as s:
            pub = ms.declare_publisher(s, keys.share(run, "uav_0"))
            deadline = time.monotonic() + 10.0
            while not got and time.monotonic() < deadline:
                pub.put(b"control")
                time.sleep(0.05)
    assert keys.share(run, "uav_0") in got


# ---------------------------------------------------------------- runs

@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return _launch(tmp_path_factory.mktemp("plain"), "plain")


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """A secure run with its fleet in a temporary directory: what the step hook saw of it."""
    seen: dict = {}

    def look(step: int, ctx: RunContext) -> None:
        if not seen and ctx.tls_dir is not None:
            seen["dir"] = Path(ctx.tls_dir)
            seen["mode"] = stat.S_IMODE(seen["dir"].parent.stat().st_mode)
            seen["bodies"] = _key_bodies(seen["dir"])

    summary, out = _launch(tmp_path_factory.mktemp("secure"), "secure", secure=True, on_step=look)
    return summary, out, seen


def test_a_secure_run_gives_the_results_of_the_same_run_without_it(plain, secure):
    (s_plain, out_plain), (s_secure, out_secure, _) = plain, secure
    assert (out_secure / "metrics.csv").read_bytes() == (out_plain / "metrics.csv").read_bytes()
    with open(out_secure / "metrics.csv") as f:
        assert len(list(csv.DictReader(f))) == STEPS
    assert without_timing(s_secure) == without_timing(s_plain)
    assert s_secure["exact"] and s_secure["coverage_final"] > 0.0, s_secure.get("inexact_reasons")
    assert (out_secure / "links.json").read_text() == (out_plain / "links.json").read_text()
    maps_s, maps_p = np.load(out_secure / "final_maps.npz"), np.load(out_plain / "final_maps.npz")
    assert sorted(maps_s.files) == ["uav_0", "uav_1", "uav_2"] == sorted(maps_p.files)
    for a in maps_s.files:
        assert np.array_equal(maps_s[a], maps_p[a]), a
    launch_info = json.loads((out_secure / "logs" / "launch.json").read_text())
    assert launch_info["endpoint"].startswith("tls/127.0.0.1:")
    assert launch_info["commands"]["uav_1"][-4:] == ["--tls-dir", launch_info["tls_dir"], "--tls-name", "uav_1"]


def test_a_secure_runs_temporary_fleet_is_private_outside_the_run_and_gone_after_it(secure):
    _, out, seen = secure
    fleet = seen["dir"]
    assert seen["mode"] == 0o700
    assert out.resolve() not in fleet.resolve().parents
    assert not fleet.parent.exists()
    assert set(seen["bodies"]) == {f"{n}.key" for n in ["ca", *fleet_names(["uav_0", "uav_1", "uav_2"])]}
    assert _assert_no_key_material(out, seen["bodies"]) >= 8  # summary, metrics, recording, logs, ...


def _forgeries(run: str, step: int) -> list[tuple[str, bytes]]:
    """Valid encoded messages uav_1 has no right to send, each carrying a marker value."""
    ahead = step + 3
    fp = Footprint("uav_2", ahead, (MARK_M, MARK_M), (60.0, 45.0), 2.0, 0.02)
    share = Share(header=Header("uav_2", ahead, float(ahead)), region="main", state=np.array([MARK_M, MARK_M, 0.0, 0.0]),
                  waypoint_m=np.array([MARK_M, MARK_M]), footprint=fp, detections=(), tracks=TrackTable.empty(),
                  map_step=ahead, map_digest="0" * 16, map_summary=np.zeros((2, 2)), mission_achievement=0.0)
    cmd = Cmd(header=Header("uav_0", ahead, float(ahead)), u_mps2=np.zeros(2), waypoint_m=np.array([MARK_M, MARK_M]))
    sense_fp = Footprint("uav_0", ahead, (MARK_M, MARK_M), (60.0, 45.0), 2.0, 0.02)
    sense = Sense(Header("world", ahead, float(ahead)), "uav_0", np.array([MARK_M, MARK_M, 0.0, 0.0]), sense_fp, (),
                  ("uav_0", "uav_1", "uav_2"))
    weights = MissionWeights(Header("operator", ahead, float(ahead)), {"target_attraction": MARK_WEIGHT})
    faults = FaultChange(header=Header("operator", ahead, float(ahead)), loss=MARK_LOSS, links={})
    return [(keys.share(run, "uav_2"), codec.encode(share)), (keys.cmd(run, "uav_0"), codec.encode(cmd)),
            (keys.sense(run, "uav_0"), codec.encode(sense)), (keys.mission_weights(run), codec.encode(weights)),
            (keys.faults(run), codec.encode(faults))]


def _marked(payload: bytes) -> bool:
    return any(np.float64(v).tobytes()[::-1] in payload or np.float64(v).tobytes() in payload
               for v in (MARK_M, MARK_LOSS, MARK_WEIGHT)) or CONTROL in payload


@pytest.fixture(scope="module")
def forged(tmp_path_factory):
    """A secure run (fleet in a directory of the test: ``RunOptions.certs_dir``) during which a
    client with uav_1's certificate publishes what only others may, and one control payload
    on uav_1's own share key. The nodes run with Zenoh's debug log on."""
    tmp = tmp_path_factory.mktemp("forged")
    fleet = tmp / "fleet"
    sent: dict = {}

    def forge(step: int, ctx: RunContext) -> None:
        if sent or step < FORGE_AT_STEP:
            return
        forgeries = _forgeries(ctx.run, step)
        assert all(_marked(p) for _, p in forgeries)  # the markers can be found
        with ms.open_session(MeshConfig(mode="client", connect=(ctx.endpoint,),
                                        tls=tls_files_in(ctx.tls_dir, "uav_1"))) as s:
            pubs = [ms.declare_publisher(s, key) for key, _ in forgeries]
            control = ms.declare_publisher(s, keys.share(ctx.run, "uav_1"))
            deadline = time.monotonic() + 10.0
            while not control.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.005)
            for pub, (_, payload) in zip(pubs, forgeries):
                pub.put(payload)
            control.put(CONTROL)
            sent["step"] = step
            time.sleep(0.2)  # let the router take the puts in before the session closes

    # Zenoh's debug log in the nodes' logs: it prints their whole configuration (key file paths)
    summary, out = _launch(tmp, "forged", secure=True, certs_dir=fleet, on_step=forge,
                           extra_env={"RUST_LOG": "debug"})
    return summary, out, sent, fleet


def test_forged_messages_with_a_peers_certificate_reach_no_receiver(forged, secure):
    summary, out, sent, fleet = forged
    clean, clean_out, _ = secure
    assert FORGE_AT_STEP <= sent["step"] < STEPS - 5, sent
    recorded = list(recording.iter_records(out / "recording.bin"))
    marked = [(key, payload) for _, key, payload in recorded if _marked(payload)]
    # the forger's session was up and routed: its control payload on its own key is recorded ...
    assert marked == [(keys.share(out.name, "uav_1"), CONTROL)], marked
    # ... and none of its forgeries reached the router's subscribers
    assert (out / "metrics.csv").read_bytes() == (clean_out / "metrics.csv").read_bytes()
    assert summary["operator_changes"] == [] and summary["map_digests"] == clean["map_digests"]
    # at the receivers: every agent counted the control (malformed, its sender unknown from the
    # bytes) and the recording's reader refused it; nothing else anywhere, the world included
    assert clean["edges"] == {}
    control = {"share": {UNKNOWN: {"malformed": 1}}}
    assert summary["edges"] == {"uav_0": control, "uav_1": control, "uav_2": control,
                                "recording": {"share": {"uav_1": {"malformed": 1}}}}, summary["edges"]
    links = json.loads((out / "links.json").read_text())
    for a, per_sender in links.items():
        assert per_sender.get("operator", {}).get("malformed", 0) == 0, (a, per_sender)
        assert per_sender.get("world", {}).get("malformed", 0) == 0, (a, per_sender)
    for a in ("uav_0", "uav_1", "uav_2"):
        log = (out / "logs" / f"{a}.log").read_text()
        for applied in ("fault model now", "new weights", "operator message(s)"):
            assert applied not in log, (a, applied)
    assert "uav_0" not in [x["agent"] for x in summary["lost_agents"]]


@pytest.mark.processes
def test_a_refused_forgery_leaves_a_secure_run_exact_and_is_counted_as_interference(forged, secure):
    """Issue 29, item 4: what the router refused reaches nobody, and the one malformed payload
    that got through (on the forger's own key) changed nothing: exact, not a false alarm."""
    summary, clean = forged[0], secure[0]
    assert clean["exact"] is True and clean["interference"] == {"dropped": 0, "by_reason": {}, "by_node": {}}
    assert summary["exact"] is True, summary["inexact_reasons"]
    assert summary["interference"] == {"dropped": 4, "by_reason": {"malformed": 4},
                                       "by_node": {"recording": 1, "uav_0": 1, "uav_1": 1, "uav_2": 1}}
    # the peers' link counters still count it (uav_1 skips what comes on its own key)
    assert summary["messages"]["malformed"] == 2


FLOOD_S = 0.5
FLOOD_STEPS = 60  # the flood ends well before the run does (after it, nobody drains the queues)


@pytest.fixture(scope="module")
def flooded(tmp_path_factory):
    """A secure run during which a second link with uav_1's certificate floods uav_1's share key
    for ``FLOOD_S`` with payloads whose header claims uav_1 (they queue with its real shares at
    the receivers): issue 29's second row. Returns it and the same run without the flood."""
    sent: dict = {}

    def flood(step: int, ctx: RunContext) -> None:
        if sent or step < FORGE_AT_STEP:
            return
        with ms.open_session(MeshConfig(mode="client", connect=(ctx.endpoint,),
                                        tls=tls_files_in(ctx.tls_dir, "uav_1"))) as s:
            pub = ms.declare_publisher(s, keys.share(ctx.run, "uav_1"))
            t0, n = time.monotonic(), 0
            while time.monotonic() - t0 < FLOOD_S:
                for _ in range(100):
                    pub.put(codec.pack_json_like({"sender": "uav_1", "n": n}))
                    n += 1
            sent.update(n=n, s=time.monotonic() - t0, step=step)

    tmp = tmp_path_factory.mktemp("flooded")
    clean = _launch(tmp, "unflooded", secure=True, steps=FLOOD_STEPS)
    summary, out = _launch(tmp, "flooded", secure=True, on_step=flood, steps=FLOOD_STEPS)
    return summary, out, sent, clean


@pytest.mark.processes
def test_a_certified_flood_is_cut_at_the_router_and_changes_no_result(flooded):
    from common.access import STEP_KEY_RATE_HZ

    summary, out, sent, (clean, clean_out) = flooded
    assert sent["step"] < FLOOD_STEPS // 2 and sent["n"] > 3 * STEP_KEY_RATE_HZ * sent["s"], sent
    through = summary["edges"]["recording"]["share"]["uav_1"]["malformed"]
    assert 0 < through <= STEP_KEY_RATE_HZ * sent["s"] + 50, (through, sent)
    for a in ("uav_0", "uav_1", "uav_2"):  # uav_1 too: its key's puts from another link reach it
        assert summary["edges"][a]["share"] == {"uav_1": {"malformed": through}}, summary["edges"][a]
    assert summary["exact"] is True, summary["inexact_reasons"]
    # the results are the clean run's; the traffic's bytes are not (a share carries its
    # sender's link counters, which counted the flood)
    def results(folder: Path) -> list[dict]:
        with open(folder / "metrics.csv") as f:
            return [{k: v for k, v in row.items() if k != "bytes"} for row in csv.DictReader(f)]

    assert results(out) == results(clean_out) and len(results(out)) == FLOOD_STEPS
    assert summary["map_digests"] == clean["map_digests"]
    assert summary["coverage_final"] == clean["coverage_final"] and summary["gospa_mean"] == clean["gospa_mean"]
    assert summary["interference"]["by_reason"] == {"malformed": 4 * through}


def test_no_key_material_in_a_secure_runs_folder_or_logs(forged):
    _, out, _, fleet = forged
    bodies = _key_bodies(fleet)
    assert {"ca.key", "uav_1.key", "router.key", "world.key"} <= set(bodies)
    assert _assert_no_key_material(out, bodies) >= 8
    # the logs were worth searching: Zenoh wrote each node's TLS configuration into them
    log = (out / "logs" / "uav_1.log").read_text()
    assert "connect_private_key" in log and str(fleet / "uav_1.key") in log
    assert stat.S_IMODE((fleet / "uav_1.key").stat().st_mode) == 0o600


@pytest.mark.processes
def test_the_operators_certificate_changes_a_secure_runs_faults(tmp_path):
    import contextlib
    import io

    from experiments.run.inject import main as inject

    run = _run_id("operate")
    out = tmp_path / run
    done: dict = {}

    def operate(step: int, ctx: RunContext) -> None:
        if not done and step >= FORGE_AT_STEP:
            printed = io.StringIO()
            # swarmtrack inject RUN_DIR: the run's own fleet (launch.json) and the operator's
            # certificate; the step is inject's own (half a second of the run's pace ahead)
            with contextlib.redirect_stdout(printed):
                done["rc"] = inject([str(out), "--loss", "1"])
            done["at"] = json.loads(printed.getvalue())["step"]

    # the hook does not hold the run: opening the operator's session, learning the run's pace and
    # the lead take about a second of run time, some 200 steps on an idle machine
    steps = 500
    summary = launch(RunOptions(scenario=scenario(steps=steps), run=run, out_dir=out,
                                progress=False, plots=False, secure=True, on_step=operate))
    assert done["rc"] == 0
    assert done["at"] < steps, f"the change's step {done['at']} came after the run's end"
    assert [c["step"] for c in summary["operator_changes"]] == [done["at"]], summary["operator_changes"]
    for a in ("uav_0", "uav_1", "uav_2"):
        assert f"step {done['at']}: fault model now" in (out / "logs" / f"{a}.log").read_text(), a
    assert summary["messages"]["dropped"] > 0


def test_a_given_fleet_directory_is_completed_or_the_run_refused(tmp_path, capsys):
    from experiments.cli import main as swarmtrack
    from experiments.run.launcher import RunFailed, fleet

    sc = scenario(steps=STEPS)

    def opts(d: Path) -> RunOptions:
        return RunOptions(scenario=sc, run="r", out_dir=tmp_path / "out", secure=True, certs_dir=d)

    # an empty directory gets a CA and every node; a second time nothing is issued again
    with fleet(opts(tmp_path / "new")) as d:
        made = {p.name: p.read_bytes() for p in d.iterdir()}
        assert {f"{n}.{ext}" for n in ["ca", *fleet_names(sc.agent_ids())] for ext in ("pem", "key")} == set(made)
    with fleet(opts(tmp_path / "new")) as d:
        assert {p.name: p.read_bytes() for p in d.iterdir()} == made
    # without the CA's key, a missing certificate cannot be issued: the run says which
    held = _fleet(tmp_path / "held", ["uav_0"])
    (held / "ca.key").unlink()
    with pytest.raises(RunFailed, match=r"no certificate for uav_1, uav_2 and no ca\.key"):
        with fleet(opts(held)):
            pass
    assert swarmtrack(["run", "--secure", "--in-process", "--scenario", str(SMALL), "--out", str(tmp_path / "o")]) == 2
    assert "--in-process has none" in capsys.readouterr().err
