"""``swarmtrack run``: one decentralised run on this machine.

Opens a Zenoh router (a Python session in router mode on a free loopback port; clients
through one router carry the all-to-all exchange better than a mesh of peers, see
docs/benchmarks.md), records the run's key space on it, starts one OS process per agent and
the world as clients, shows progress, and ends every child it started, by PID: at the end, on
Ctrl-C or SIGTERM (a batch system or a sweep stopping it), or when a child fails. The world
and the agents are forked by a pre-imported fork server (``experiments.run.forkserver``, started
before anything else; ``RunOptions.fork``): each is still its own process with its own PID,
ended by that PID, and stops when the launcher dies (the server ends with its starter, its
children with it); the imports are paid once instead of N + 1 times. Without ``fork`` (or
where the server cannot start) each is a new program. An agent killed by a signal is a fault
under study (the world drops it from the roster and the run goes on); an agent or world that
exits with an error ends the run with a message naming it and the tail of its log.

With ``secure`` (``swarmtrack run --secure``) every link is mutual TLS (``tls/127.0.0.1:PORT``)
with a certificate per node, and the router carries the access rules of the roster
(``common.access``): a fleet CA and certificates are made for the run in a fresh 0700
temporary directory outside the run folder (removed when the run ends), or taken from
``certs_dir`` (missing node certificates are issued there). No key ever enters the run folder:
``logs/launch.json`` names the directory, not its contents.

With ``vehicles="mavlink"`` (``swarmtrack run --vehicles mavlink``) there is no world: each
agent flies a stand-in vehicle (``swarmtrack sim-vehicle``, :mod:`experiments.fleet.sim_vehicle`) through
its MAVLink port and sees through the stand-in's simulated detector, in realtime with the
scenario's ``dt_s`` (:func:`launch_onboard`). Ground truth comes from the stand-ins' Truths,
merged per step when the recording is read (:func:`experiments.run.recorder.merge_stand_in_truths`).

The module reads as a run's phases, each a section: **fleet** (the certificates and the router's
Zenoh config), **processes** (starting the world, the agents and the stand-ins through the fork
server, restarts, the scenario's crashes, how a child's exit is judged), **the run loop**
(signals, the steps as they complete, the end of the run) and **results** (the run folder's
files, the final maps, the timing record, the summary). :func:`_launch` and
:func:`launch_onboard` call them in order. The processes' CPU and memory figures come from
:mod:`experiments.run.procstats`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from common import keys
from common.config import (Scenario, ScenarioError, available_memory_bytes, did_you_mean, dump_scenario,
                           memory_problem)
from common.edges import EdgeCounters
from common.lifecycle import PARENT_PID_ENV
from common.mapquery import query_map
from common.messages import MapSnapshot
from common.session import DEFAULT_LEASE_MS, LivelinessWatcher, MeshConfig, free_port, open_session, tls_files_in
from experiments.run.forkserver import ForkedProcess, ForkServer, ForkServerError
from experiments.run.procstats import CpuWindow
from experiments.run.recorder import STAND_IN_PREFIX, Recorder, load_records
from experiments.run.runfolder import new_run_folder


MAP_QUERY_TIMEOUT_S = 10.0  # an agent's map (and cost terms) at the end or at --cost-step
MAP_QUERY_THREADS = 8       # the final maps are asked for in this many threads at once
# Lockstep runs use Zenoh's 10 s link lease (realtime keeps common.session's 1 s): a saturated
# machine (N=100 on 2 cores) lets 1 s leases expire and drops live agents from the roster, and a
# lockstep run needs no fast detection of a frozen process (a killed one is noticed in ms).
LOCKSTEP_LEASE_MS = 10000
# The world waits this long for the whole team to come alive: each process imports and opens
# its session first, and on few cores N processes start one after another
START_TIMEOUT_BASE_S = 30.0
START_TIMEOUT_PER_PROCESS_S = 2.0
# --vehicles mavlink: step 0 of every stand-in this long after the launch (each process imports
# and opens its session first; a stand-in that starts later steps the missed steps silently)
ONBOARD_START_BASE_S = 3.0
ONBOARD_START_PER_PROCESS_S = 1.0
# the same with the stand-ins and agents forked by the fork server (their modules imported): they
# are ready (session, MAVLink link, token) soon after the fork
ONBOARD_FORKED_START_BASE_S = 1.0
ONBOARD_FORKED_START_PER_PROCESS_S = 0.1
ONBOARD_FORK_PRELOAD = ("agent.node", "pymavlink.mavutil", "experiments.fleet.sim_vehicle")
ONBOARD_END_GRACE_S = 5.0      # after the last step's time: the run is over even if a Truth is missing
VEHICLES = ("world", "mavlink")
PROCESS_NAME_PREFIX = "st-"  # a forked child's name in ps: st-uav_3, st-world (15 bytes kept)
POLL_S = 0.02          # the run loop's period when some child is a new program (only polling sees it end)
# with every child forked by the server, the run loop wakes on each step's Truth and each child's
# exit (experiments.run.forkserver); this timeout is only a safety net
FORKED_WAIT_S = 0.5
ZENOH_RUNTIME_LEAN = ("(app: (worker_threads: 1), acc: (worker_threads: 1), rx: (worker_threads: 1), "
                      "net: (worker_threads: 1))")


class RunFailed(RuntimeError):
    """A child process failed; the message names it and why."""


def interrupted_exit_code(signum: int) -> int:
    """A command's exit code when a signal stopped it: 128 + the signal's number, as a shell
    reports a process killed by it (Ctrl-C 130, SIGTERM 143)."""
    return 128 + int(signum)


class RunInterrupted(RunFailed):
    """Ctrl-C or SIGTERM stopped the run; every child was ended. ``exit_code``: 130 or 143."""

    def __init__(self, signum: int):
        why = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        super().__init__(f"interrupted ({why}); all children ended")
        self.signum, self.exit_code = signum, interrupted_exit_code(signum)


class RunInexact(RunFailed):
    """A ``strict`` run was not exact (its folder is written); the message names the reasons."""

    def __init__(self, out_dir: Path, reasons: list[str]):
        super().__init__(f"run in {out_dir} is not exact: " + "; ".join(reasons))
        self.reasons = reasons


@dataclass(frozen=True)
class RunOptions:
    """One run's launch options (the scenario holds the rest)."""

    scenario: Scenario
    run: str
    out_dir: Path
    realtime: bool = False
    progress: bool = True
    plots: bool = True
    animate_frames: int = 0
    cost_agent: str | None = None  # whose cost-map terms to keep for the panel plot (default: first)
    cost_step: int | None = None   # about when to take them (default: the end); the file states the step
    start_timeout_s: float | None = None  # default: START_TIMEOUT_BASE_S + PER_PROCESS_S * (agents + 1)
    strict: bool = False                   # an inexact run raises RunInexact (after writing its folder)
    agent_args: tuple[str, ...] = ()
    extra_env: dict[str, str] = field(default_factory=dict)
    on_step: Callable[[int, "RunContext"], None] | None = None  # called as steps complete (tests, fault scripts)
    secure: bool = False           # mutual TLS and the roster's access rules (module docstring)
    certs_dir: Path | None = None  # with secure: the fleet's directory (default: a temporary one)
    vehicles: str = "world"        # "mavlink": stand-in vehicles over MAVLink, no world (module docstring)
    fork: bool = True              # start the world and agents from a pre-imported fork server (module docstring)

    def __post_init__(self) -> None:
        check_options(self)


def check_options(opts: RunOptions, available_bytes: int | None = None) -> None:
    """The rules that tie a run's options to its (resolved) scenario, checked when the options are
    made, before any process or folder exists: raises :class:`~common.config.ScenarioError` naming
    the command-line option (or the scenario field) and the value. ``available_bytes`` (default:
    this machine's MemAvailable) must hold the maps of the whole team, every agent on this machine."""
    sc = opts.scenario
    team = sc.agent_ids()
    frames = opts.animate_frames
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise ScenarioError("command line", "--animate", "must be an integer >= 0 (frames of the GIF; 0: none)",
                            frames)
    if opts.cost_step is not None and not (isinstance(opts.cost_step, int) and 0 <= opts.cost_step < sc.steps):
        raise ScenarioError("command line", "--cost-step", f"must be a step of the run (0 .. {sc.steps - 1}: "
                                                           f"run.steps = {sc.steps})", opts.cost_step)
    if opts.cost_agent is not None and opts.cost_agent not in team:
        raise ScenarioError("command line", "--cost-agent", f"is not in the team ({', '.join(team)})",
                            opts.cost_agent, did_you_mean(opts.cost_agent, team))
    problem = memory_problem(sc, sc.agents.count,
                             available_memory_bytes() if available_bytes is None else available_bytes)
    if problem:
        index = [r.name for r in sc.regions].index(sc.agents.region)
        raise ScenarioError(f"scenario {sc.name!r}", f"regions[{index}].grid", problem, list(sc.region().grid),
                            "make the grid coarser or the team smaller")


@dataclass(frozen=True)
class RunContext:
    """What a step hook may use: the router session, the run id, the children's current PIDs
    and ``restart_agent(agent_id) -> pid``, which starts a new process for an agent whose
    process is gone (same arguments; its log is ``<agent>.restart<n>.log``). The launcher
    owns the new process as its other children: it ends it with the run. ``tls_dir`` is the
    fleet's directory of a secure run (None otherwise)."""

    session: object
    run: str
    endpoint: str
    pids: dict[str, int]
    restart_agent: Callable[[str], int]
    tls_dir: Path | None = None


def launch(opts: RunOptions) -> dict:
    """Run one scenario end to end and write its run folder; returns the summary.

    Raises RunFailed when a child fails or the launcher is interrupted (Ctrl-C, or SIGTERM
    when called from the main thread); every child has ended by then.
    """
    if opts.vehicles not in VEHICLES:
        raise RunFailed(f"vehicles {opts.vehicles!r}: expected one of {', '.join(VEHICLES)}")
    if opts.vehicles == "mavlink":
        if opts.secure:
            raise RunFailed("--vehicles mavlink runs on a plain loopback mesh (the access rules know no "
                            "stand-in vehicles): leave out --secure")
        if opts.scenario.crashes:
            raise RunFailed("--vehicles mavlink does not carry out the scenario's [[crashes]] (no restarts without "
                            "a world); remove them, or kill a process by its PID from logs/pids.json")
        with sigterm_raises():
            return launch_onboard(opts)
    with sigterm_raises(), fleet(opts) as tls_dir:
        return _launch(opts, tls_dir)


# --------------------------------------------------------------------------- the two runs, phase by phase


def _launch(opts: RunOptions, tls_dir: Path | None) -> dict:
    """A run with a world, in its phases: the run folder and the router (its Zenoh config from
    :func:`_router_mesh`, the fleet's certificates in ``tls_dir``), the recorder, the agents and
    the world (:class:`_Processes`), the run loop until the world ends
    (:func:`_await_world_end`), the end of the run (:func:`_finish`), every child ended
    (:func:`_close_run`), and the run folder's results (:func:`finish_run_folder`)."""
    sc, out = opts.scenario, opts.out_dir
    scenario_path = _prepare_folder(opts)
    endpoint = f"{'tcp' if tls_dir is None else 'tls'}/127.0.0.1:{free_port()}"
    env = _child_env(opts)
    team = _Processes(out / "logs", env, _node_args(opts, scenario_path, endpoint, realtime=opts.realtime),
                      opts.agent_args, tls_dir)
    start_timeout_s = opts.start_timeout_s
    if start_timeout_s is None:
        start_timeout_s = START_TIMEOUT_BASE_S + START_TIMEOUT_PER_PROCESS_S * (sc.agents.count + 1)
    t_start = time.monotonic()
    bar = None
    router_mesh = _router_mesh(opts, endpoint, DEFAULT_LEASE_MS if opts.realtime else LOCKSTEP_LEASE_MS, tls_dir)
    # the caches every agent of this scenario would build alike (agent.node.warm_up), built once
    warm = [("agent.node:warm_up", str(scenario_path))]
    with fork_server(opts.fork, env, out / "logs", warm) as starting, open_session(router_mesh) as router:
        recorder = Recorder(router, opts.run, out / "recording.bin")
        try:
            with _interruptions_end_the_run():
                _import_results(opts)
                team.server = _ready_server(starting)
                team.start_world_run(sc.agent_ids(), start_timeout_s)
                _write_launch_info(out, _launch_info(opts, endpoint, scenario_path, team, tls_dir=tls_dir))
                ctx = RunContext(session=router, run=opts.run, endpoint=endpoint, pids=team.pids,
                                 restart_agent=team.restart_agent, tls_dir=tls_dir)
                cpu = CpuWindow(sc.steps, team.pids)
                bar = _progress_bar(opts)
                watch = _StepWatch(opts, ctx, cpu, bar)
                terms_saved = _await_world_end(opts, team, recorder, router, watch)
                _finish(router, opts, recorder, team, watch, t_start, terms_saved, sc.steps, opts.realtime)
        finally:
            _close_run(bar, team.every_child(), recorder, out)
    return finish_run_folder(opts)


def launch_onboard(opts: RunOptions) -> dict:
    """``--vehicles mavlink``: the router and recorder, one stand-in vehicle per agent (each on its
    own free UDP port of 127.0.0.1, step 0 at one wall-clock epoch for all), one agent per
    stand-in in MAVLink mode, realtime. The stand-ins and agents are forked by a fork server
    that has their modules imported (``RunOptions.fork``; else new programs), so the epoch is
    ``ONBOARD_FORKED_START_BASE_S + ONBOARD_FORKED_START_PER_PROCESS_S`` per process after they
    are forked (new programs: ``ONBOARD_START_BASE_S + ONBOARD_START_PER_PROCESS_S`` per
    process): the agent takes its epoch on its command line (``--epoch-s``), so it is fixed
    when the agents start. The launcher then waits until the team is ready: every agent's
    liveliness token and every stand-in's (declared once its agent's first MAVLink message came:
    the link is up), at most ``start_timeout_s``; who is not ready by then is named in the
    error. The run is over when every stand-in still running has
    sent its Truth of the last step (or ``ONBOARD_END_GRACE_S`` after that step's time); then
    every child gets SIGTERM (SIGKILL after a grace) and the run folder is written from the
    recording. A child killed by a signal is a loss under study (``timing.killed``); one that
    exits with an error ends the run, naming it and the tail of its log.

    The phases are those of a run with a world (:func:`_launch`), with the stand-ins in the
    world's place: :meth:`_Processes.start_onboard`, :func:`await_onboard_team` and
    :func:`_await_onboard_end`."""
    sc, out = opts.scenario, opts.out_dir
    scenario_path = _prepare_folder(opts)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = _child_env(opts)
    env.setdefault("MAVLINK20", "1")  # before pymavlink is imported (the fork server imports it): MAVLink 2
    ids = sc.agent_ids()
    ports = {a: free_udp_port() for a in ids}
    team = _Processes(out / "logs", env, _node_args(opts, scenario_path, endpoint), opts.agent_args)
    ready_timeout_s = opts.start_timeout_s
    if ready_timeout_s is None:
        ready_timeout_s = START_TIMEOUT_BASE_S + START_TIMEOUT_PER_PROCESS_S * 2 * len(ids)
    t_start = time.monotonic()
    bar = None
    router_mesh = _router_mesh(opts, endpoint, DEFAULT_LEASE_MS)
    warm = [("agent.node:warm_up", str(scenario_path))]
    with fork_server(opts.fork, env, out / "logs", warm, preload=ONBOARD_FORK_PRELOAD) as starting, \
            open_session(router_mesh) as router:
        recorder = Recorder(router, opts.run, out / "recording.bin")
        alive = LivelinessWatcher(router, keys.all_alive(opts.run))
        try:
            with _interruptions_end_the_run():
                _import_results(opts)
                team.server = _ready_server(starting)
                epoch_s = time.time() + _onboard_lead_s(team.server is not None, len(ids))
                team.start_onboard(ids, ports, epoch_s)
                info = _launch_info(opts, endpoint, scenario_path, team, extra={
                    "vehicles": "mavlink", "epoch_s": epoch_s, "mavlink_ports": ports})
                _write_launch_info(out, info)
                ready_s = await_onboard_team(alive, ids, team.every_child(), time.monotonic() + ready_timeout_s)
                info["ready_before_epoch_s"] = round(epoch_s - ready_s, 3)
                _write_launch_info(out, info)
                alive.close()
                ctx = RunContext(session=router, run=opts.run, endpoint=endpoint, pids=team.pids,
                                 restart_agent=_no_restart)
                cpu = CpuWindow(sc.steps, team.pids, vehicles=tuple(c.name for c in team.vehicles.values()))
                bar = _progress_bar(opts)
                watch = _StepWatch(opts, ctx, cpu, bar)
                _await_onboard_end(sc, team, recorder, watch, epoch_s + sc.steps * sc.dt_s + ONBOARD_END_GRACE_S)
                _finish(router, opts, recorder, team, watch, t_start, False, watch.done, True)
        finally:
            _close_run(bar, team.every_child(), recorder, out)
    return finish_run_folder(opts)


# --------------------------------------------------------------------------- fleet: certificates, the router's config


@contextmanager
def fleet(opts: RunOptions) -> Iterator[Path | None]:
    """The directory of the run's certificates while the block runs (None unless ``secure``):
    ``opts.certs_dir`` with every missing node certificate issued (and a CA made there if it
    has none), or a new 0700 temporary directory, removed afterwards."""
    if not opts.secure:
        yield None
        return
    from experiments.fleet.certs import CertError, fleet_names, init_ca, issue

    try:
        names = fleet_names(opts.scenario.agent_ids())
        if opts.certs_dir is not None:
            d = _complete_fleet(Path(opts.certs_dir), names, init_ca, issue)
    except CertError as exc:
        raise RunFailed(f"--secure: {exc}") from None
    if opts.certs_dir is not None:
        yield d
        return
    parent = Path(tempfile.mkdtemp(prefix="swarmtrack-certs-"))  # mode 0700
    try:
        d = parent / "fleet"
        init_ca(d)
        issue(d, names)
        yield d
    finally:
        shutil.rmtree(parent, ignore_errors=True)


def _complete_fleet(d: Path, names: list[str], init_ca: Callable, issue: Callable) -> Path:
    """``d`` with a certificate and key for each of ``names``: the missing ones issued by the CA
    in ``d`` (made if ``d`` holds none); raises RunFailed naming what cannot be done."""
    has_ca, has_ca_key = (d / "ca.pem").is_file(), (d / "ca.key").is_file()
    if not has_ca and not has_ca_key:
        init_ca(d)
    elif not has_ca:
        raise RunFailed(f"--certs {d}: {d / 'ca.key'} without {d / 'ca.pem'}")
    missing = [n for n in names if not (d / f"{n}.pem").is_file() and not (d / f"{n}.key").is_file()]
    half = [n for n in names if (d / f"{n}.pem").is_file() != (d / f"{n}.key").is_file()]
    if half:
        raise RunFailed(f"--certs {d}: certificate or key missing for {', '.join(half)} (each node needs "
                        "NAME.pem and NAME.key; remove the other to have both issued again)")
    if missing:
        if not (d / "ca.key").is_file():
            raise RunFailed(f"--certs {d}: no certificate for {', '.join(missing)} and no ca.key to issue them "
                            f"(swarmtrack certs issue {d} {' '.join(missing)} where the CA key is)")
        issue(d, missing)
    return d


def _router_mesh(opts: RunOptions, endpoint: str, lease_ms: int, tls_dir: Path | None = None) -> MeshConfig:
    """The router's Zenoh config: listening on ``endpoint``; with the fleet's ``tls_dir``, mutual
    TLS with the router's certificate, the roster's access rules and its rate and size limits
    (:mod:`common.access`)."""
    mesh = MeshConfig(mode="router", listen=(endpoint,), lease_ms=lease_ms)
    if tls_dir is None:
        return mesh
    from common.access import access_control, limits

    team = opts.scenario.agent_ids()
    return dataclasses.replace(mesh, tls=tls_files_in(tls_dir, "router"), access_control=access_control(opts.run, team),
                               limits=limits(opts.run, team))


# --------------------------------------------------------------------------- processes


@dataclass
class Child:
    """A process the launcher started: its name (``uav_3``, ``world``, ``sim_uav_3``), the
    process (a ``subprocess.Popen`` or the fork server's :class:`ForkedProcess`, anything with
    ``poll``, ``wait``, ``send_signal``, ``kill``, ``pid`` and ``returncode``) and its log."""

    name: str
    proc: "subprocess.Popen | ForkedProcess"
    log_path: Path

    def tail(self, n: int = 15) -> str:
        """The last ``n`` lines of its log ("" if it cannot be read)."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def _spawn(name: str, module: str, args: list[str], log_dir: Path, env: dict[str, str],
           log_name: str | None = None, server: ForkServer | None = None) -> Child:
    """Start ``python -m module args`` logging to ``<log_name or name>.log``: forked by
    ``server`` if given (imports already done), else as a new program."""
    log_path = log_dir / f"{log_name or name}.log"
    if server is not None:
        return Child(name, server.spawn(module, args, log_path, env, name=PROCESS_NAME_PREFIX + name), log_path)
    log_file = open(log_path, "wb")
    proc = subprocess.Popen([sys.executable, "-m", module, *args], stdout=log_file, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, env=env, start_new_session=True)
    log_file.close()
    return Child(name, proc, log_path)


def _end(children: list[Child], grace_s: float = 5.0) -> None:
    """SIGTERM every live child we started, then SIGKILL what is left after the grace time."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in children:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            c.proc.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait(timeout=5.0)


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def _child_env(opts: RunOptions) -> dict[str, str]:
    """The environment of every child process (see the comments)."""
    env = dict(os.environ)
    env.update(opts.extra_env)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # one BLAS thread, always: N processes on few cores would spin against each other, and the
    # planner's float32 product rounds differently when split over threads (a run would then
    # depend on the user's environment and differ from the in-process twin)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    # and so would Zenoh's default runtime pools (docs/benchmarks.md)
    env.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_LEAN)
    # --exit-with-parent: should this launcher be killed outright, its children stop by themselves
    # (common.lifecycle; the PID lets a child that starts after this launcher died notice it)
    env[PARENT_PID_ENV] = str(os.getpid())
    return env


FORK_PRELOAD = ("agent.node", "world.node")  # what the fork server imports for its children


@contextmanager
def fork_server(wanted: bool, env: dict[str, str], log_dir: Path, calls: list[tuple[str, str]] = (),
                preload: tuple[str, ...] = FORK_PRELOAD) -> Iterator[ForkServer | None]:
    """A fork server importing ``preload`` (``experiments.run.forkserver``) while the block runs, or
    None: not ``wanted``, or no ``os.fork`` here. It is only started: the caller does its own
    start-up meanwhile, then takes it from :func:`_ready_server`. Closed afterwards: it ends any
    child still running (the caller ends its children before)."""
    server = None
    if wanted and hasattr(os, "fork") and sys.platform.startswith("linux"):
        try:
            server = ForkServer(list(preload), env, log_dir / "forkserver.log", calls=calls, wait=False)
        except (ForkServerError, OSError) as exc:
            _say_no_fork_server(exc)
    try:
        yield server
    finally:
        if server is not None:
            server.close()


def _say_no_fork_server(exc: Exception) -> None:
    print(f"swarmtrack: no fork server ({exc}): starting each process as a new program", file=sys.stderr)


def _ready_server(server: ForkServer | None) -> ForkServer | None:
    """``server`` once its imports are done, or None if it failed to start (said on stderr; the
    children are then started as new programs)."""
    if server is None:
        return None
    try:
        server.wait_ready()
    except ForkServerError as exc:
        _say_no_fork_server(exc)
        return None
    return server


def _node_args(opts: RunOptions, scenario_path: Path, endpoint: str, realtime: bool | None = None) -> list[str]:
    """The flags every node of the run takes (the run, its scenario, the router); with
    ``realtime`` given (a run with a world), the mode: ``--realtime``, or lockstep's long lease."""
    args = ["--run", opts.run, "--scenario", str(scenario_path), "--connect", endpoint, "--exit-with-parent"]
    if realtime is True:
        args.append("--realtime")
    elif realtime is False:
        args += ["--lease-ms", str(LOCKSTEP_LEASE_MS)]
    return args


class _Processes:
    """The run's children, by role, and what became of them.

    ``agents`` holds each agent's current process, ``retired`` the earlier processes of
    restarted agents, ``world`` the world (a run with one), ``vehicles`` the stand-ins by agent
    (``--vehicles mavlink``). ``pids`` are the current PIDs by name (the step hook's; pids.json
    has every child's), ``lost`` the children killed by a signal and ``restarted`` the restarts,
    for the timing record. Every child is started with ``node_args``, an agent with its own
    flags and ``agent_args`` after them, forked by ``server`` once it is set (else as a new
    program); with ``tls_dir`` each node takes its certificate there.
    """

    def __init__(self, log_dir: Path, env: dict[str, str], node_args: list[str], agent_args: tuple[str, ...] = (),
                 tls_dir: Path | None = None):
        self.log_dir, self.env, self.node_args, self.agent_args, self.tls_dir = (
            log_dir, env, node_args, agent_args, tls_dir)
        self.server: ForkServer | None = None
        self.agents: dict[str, Child] = {}
        self.retired: list[Child] = []
        self.world: Child | None = None
        self.vehicles: dict[str, Child] = {}
        self.pids: dict[str, int] = {}
        self.lost: list[dict] = []
        self.restarted: list[dict] = []
        self.noted: set[int] = set()  # id() of the children whose loss is recorded
        self.at_step = 0              # steps done, as the step hook was told

    def every_child(self) -> dict[str, Child]:
        """Everything started, by name: the stand-ins, the current processes, then the earlier
        ones of restarted agents as ``<agent>#<n>`` (the names of pids.json and exits.json)."""
        named = {c.name: c for c in self.vehicles.values()}
        named.update(self.agents)
        if self.world is not None:
            named["world"] = self.world
        named.update({f"{c.name}#{n}": c for n, c in enumerate(self.retired)})
        return named

    def _tls_args(self, name: str) -> list[str]:
        return [] if self.tls_dir is None else ["--tls-dir", str(self.tls_dir), "--tls-name", name]

    def _spawn_agent(self, a: str, mode_args: list[str] = (), log_name: str | None = None) -> Child:
        return _spawn(a, "agent", ["--id", a, *self.node_args, *self._tls_args(a), *mode_args, *self.agent_args],
                      self.log_dir, self.env, log_name=log_name, server=self.server)

    def start_world_run(self, ids: list[str], start_timeout_s: float) -> None:
        """The agents, then the world (which waits ``start_timeout_s`` for the team to come alive)."""
        for a in ids:
            self.agents[a] = self._spawn_agent(a)
        self.world = _spawn("world", "world", [*self.node_args, *self._tls_args("world"), "--start-timeout",
                                               str(start_timeout_s)], self.log_dir, self.env, server=self.server)
        self._started()

    def start_onboard(self, ids: list[str], ports: dict[str, int], epoch_s: float) -> None:
        """A stand-in vehicle per agent on its UDP port, then the agents flying them, step 0 at
        ``epoch_s``."""
        # the stand-ins first: each binds its UDP port before its agent's first heartbeat
        for a in ids:
            self.vehicles[a] = _spawn(f"sim_{a}", "experiments.fleet.sim_vehicle",
                                      ["--id", a, "--mavlink", f"udpin:127.0.0.1:{ports[a]}", *self.node_args,
                                       "--epoch-s", repr(epoch_s)], self.log_dir, self.env, server=self.server)
        for a in ids:
            self.agents[a] = self._spawn_agent(a, onboard_agent_args(f"udpout:127.0.0.1:{ports[a]}", epoch_s))
        self._started()

    def _started(self) -> None:
        self.pids.update({name: c.proc.pid for name, c in self.every_child().items()})
        self.write_pids()

    def write_pids(self) -> None:
        (self.log_dir / "pids.json").write_text(
            json.dumps({name: c.proc.pid for name, c in self.every_child().items()}, indent=2))

    def restart_agent(self, a: str) -> int:
        """A new process for agent ``a``, whose process is gone (``RunContext.restart_agent``)."""
        old = self.agents.get(a)
        if old is None:
            raise ValueError(f"no agent {a!r} in this run (agents: {', '.join(self.agents)})")
        if old.proc.poll() is None:
            raise ValueError(f"agent {a!r} is still running (pid {old.proc.pid}); end it first")
        n = sum(c.name == a for c in self.retired) + 1
        new = self._spawn_agent(a, log_name=f"{a}.restart{n}")
        self.retired.append(old)
        self.agents[a] = new
        self.pids[a] = new.proc.pid
        self.restarted.append({"agent": a, "step": self.at_step, "pid": new.proc.pid})
        self.write_pids()
        return new.proc.pid

    def _lose(self, c: Child, rc: int, step: int) -> None:
        self.noted.add(id(c))
        self.lost.append({"agent": c.name, "step": step, "why": _describe_exit(rc)})

    def note_agent_exits(self, step: int, world_running: bool) -> None:
        """A run with a world: while the world runs, an agent killed by a signal is a loss
        under study and one that exited otherwise fails the run (RunFailed naming it)."""
        for c in list(self.agents.values()):
            rc = c.proc.poll()
            if rc is None or id(c) in self.noted or not world_running:
                continue
            if rc < 0:
                self._lose(c, rc, step)
                continue
            raise RunFailed(f"agent {c.name} {_describe_exit(rc)} at step {step}; log {c.log_path}:\n{c.tail()}")

    def note_onboard_exits(self, step: int) -> None:
        """``--vehicles mavlink``: a child killed by a signal is a loss under study, one that
        exited with an error fails the run (RunFailed naming it)."""
        for c in self.every_child().values():
            rc = c.proc.poll()
            if rc is None or rc == 0 or id(c) in self.noted:
                continue
            if rc < 0:
                self._lose(c, rc, step)
                continue
            raise RunFailed(f"{c.name} {_describe_exit(rc)} at step {step}; log {c.log_path}:\n{c.tail()}")


def _carry_out_crashes(sc: Scenario, state: list[str], step: int, agents: dict[str, Child],
                       restart_agent: Callable[[str], int]) -> None:
    """The scenario's ``[[crashes]]``: SIGKILL an agent's process at its step, start a new one at
    its restart step (once the old one is gone). ``state[i]`` goes pending -> killed -> restarted."""
    for i, crash in enumerate(sc.crashes):
        proc = agents[crash.agent].proc
        if state[i] == "pending" and step >= crash.step:
            if proc.poll() is None:
                proc.kill()
            state[i] = "killed"
        elif (state[i] == "killed" and crash.restart_step is not None and step >= crash.restart_step
              and proc.poll() is not None):
            restart_agent(crash.agent)
            state[i] = "restarted"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (a stand-in vehicle's MAVLink port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def onboard_agent_args(mavlink_url: str, epoch_s: float) -> list[str]:
    """The flags of an agent flying a vehicle through MAVLink and seeing through the onboard
    detector's reports, its step 0 at ``epoch_s`` as its stand-in's (agent/node.py)."""
    return ["--realtime", "--vehicle", "mavlink", "--mavlink", mavlink_url, "--sensor", "detector",
            "--epoch-s", repr(epoch_s)]


def _onboard_lead_s(forked: bool, n_agents: int) -> float:
    """How long after now step 0 of a ``--vehicles mavlink`` run is (its stand-ins and agents
    forked by the fork server, or started as new programs)."""
    if forked:
        return ONBOARD_FORKED_START_BASE_S + ONBOARD_FORKED_START_PER_PROCESS_S * 2 * n_agents
    return ONBOARD_START_BASE_S + ONBOARD_START_PER_PROCESS_S * 2 * n_agents


def await_onboard_team(team: LivelinessWatcher, ids: list[str], children: dict[str, Child],
                       deadline: float) -> float:
    """Wait until every agent of ``ids`` and its stand-in ``sim_<id>`` has its liveliness token
    (``team``; a stand-in's says its MAVLink link is up); the wall-clock time (``time.time``) it
    happened. Raises RunFailed when a child exits first (naming it, with its log's tail) or at
    ``deadline`` (``time.monotonic``), naming who is not ready and why."""
    expected = {*ids, *(f"{STAND_IN_PREFIX}{a}" for a in ids)}
    while True:
        missing = expected - team.alive()
        if not missing:
            return time.time()
        for c in children.values():
            rc = c.proc.poll()
            if rc is not None:
                raise RunFailed(f"{c.name} {_describe_exit(rc)} before the run started; log {c.log_path}:\n"
                                f"{c.tail()}")
        if time.monotonic() >= deadline:
            why = []
            for who in sorted(missing):
                if who.startswith(STAND_IN_PREFIX):
                    agent = who[len(STAND_IN_PREFIX):]
                    why.append(f"{who} (no MAVLink message from {agent} yet)")
                else:
                    why.append(f"{who} (no liveliness token: not started, or no session)")
            raise RunFailed(f"the team is not ready ({len(expected) - len(missing)} of {len(expected)} are): "
                            f"{', '.join(why)}; logs in {next(iter(children.values())).log_path.parent}")
        team.wait_for(expected, timeout_s=min(0.05, max(0.0, deadline - time.monotonic())))


def _no_restart(agent_id: str) -> int:
    raise ValueError(f"cannot restart {agent_id!r}: --vehicles mavlink runs have no restarts")


# --------------------------------------------------------------------------- the run loop


class Terminated(BaseException):
    """SIGTERM reached this process (a BaseException, as KeyboardInterrupt: it stops the work
    instead of being handled as one failed item)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread (elsewhere
    this does nothing: Python delivers signals to the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def signals_held() -> Iterator[None]:
    """Within the block (a clean-up), Ctrl-C and SIGTERM are ignored so that a second one
    cannot cut it short; the previous handlers come back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextmanager
def _interruptions_end_the_run() -> Iterator[None]:
    """Ctrl-C or SIGTERM (:func:`sigterm_raises`) within the block raise :class:`RunInterrupted`."""
    try:
        yield
    except KeyboardInterrupt:
        raise RunInterrupted(signal.SIGINT) from None
    except Terminated:
        raise RunInterrupted(signal.SIGTERM) from None


def _progress_bar(opts: RunOptions):
    """The run's progress bar on stderr, or None without ``progress``."""
    if not opts.progress:
        return None
    from tqdm import tqdm
    return tqdm(total=opts.scenario.steps, desc=f"run {opts.run}", unit="step", file=sys.stderr)


class _StepWatch:
    """The run loop's view of the steps: when the first one was done (``t_first``), how many
    are done (``done``), and what each new one is told to: the CPU window, the progress bar
    and the step hook (``RunOptions.on_step``)."""

    def __init__(self, opts: RunOptions, ctx: RunContext, cpu: CpuWindow, bar):
        self.opts, self.ctx, self.cpu, self.bar = opts, ctx, cpu, bar
        self.t_first: float | None = None
        self.done = 0

    def advance(self, steps_now: int) -> bool:
        """``steps_now`` steps are done; whether that is more than before."""
        if steps_now and self.t_first is None:
            self.t_first = time.monotonic()
        more = steps_now > self.done
        if more:
            self.cpu.at(steps_now)
            if self.bar is not None:
                self.bar.update(steps_now - self.done)
            if self.opts.on_step is not None:
                self.opts.on_step(steps_now, self.ctx)
        self.done = steps_now
        return more


def _await_world_end(opts: RunOptions, team: _Processes, recorder: Recorder, router, watch: _StepWatch) -> bool:
    """The run loop of a run with a world, until the world exits: each new step told to
    ``watch``, the cost terms taken at ``--cost-step``, the scenario's crashes carried out,
    the agents' exits noted. Raises RunFailed when the world (or an agent) fails; whether the
    cost terms were saved."""
    sc = opts.scenario
    terms_saved = False
    cost_agent = opts.cost_agent or sc.agent_ids()[0]
    crash_state = ["pending"] * len(sc.crashes)
    # the loop wakes on each step's Truth and, with the fork server, on each child's exit;
    # a child started as a new program can only be polled
    wake = recorder.progress
    if team.server is not None:
        team.server.wake_on_exit(wake)
    wait_s = FORKED_WAIT_S if team.server is not None else POLL_S
    while True:
        wake.wait(wait_s)
        wake.clear()
        code = team.world.proc.poll()
        steps_now = recorder.truth_steps
        team.at_step = steps_now
        if watch.advance(steps_now) and opts.cost_step is not None and not terms_saved \
                and steps_now >= opts.cost_step:
            terms_saved = _save_cost_terms_now(router, opts, recorder, cost_agent)
        _carry_out_crashes(sc, crash_state, steps_now, team.agents, team.restart_agent)
        team.note_agent_exits(steps_now, world_running=code is None)
        if code is not None:
            if code != 0:
                raise RunFailed(f"world {_describe_exit(code)} at step {steps_now}; "
                                f"log {team.world.log_path}:\n{team.world.tail()}")
            return terms_saved


def _await_onboard_end(sc: Scenario, team: _Processes, recorder: Recorder, watch: _StepWatch,
                       end_by_s: float) -> None:
    """The run loop of ``--vehicles mavlink``: until every stand-in still flying has sent its
    Truth of the last step, none flies, or ``end_by_s`` (``time.time``) is past; each new step
    told to ``watch``, the children's exits noted (RunFailed on a failure)."""
    while True:
        with recorder.lock:
            steps_now = recorder.truth_steps
            last_truths = recorder.truths_by_step.get(sc.steps - 1, 0)
        watch.advance(steps_now)
        team.note_onboard_exits(steps_now)
        flying = sum(c.proc.poll() is None for c in team.vehicles.values())
        if (flying and last_truths >= flying) or not flying or time.time() > end_by_s:
            return
        time.sleep(POLL_S)


# --------------------------------------------------------------------------- results


def _prepare_folder(opts: RunOptions) -> Path:
    """A new run folder with the resolved scenario in it; the scenario file's path."""
    new_run_folder(opts.out_dir)
    scenario_path = opts.out_dir / "scenario.toml"
    dump_scenario(opts.scenario, scenario_path)
    return scenario_path


def _import_results(opts: RunOptions) -> None:
    """Import what the run's end needs (the metrics, and matplotlib for the plots: slow imports)
    while the fork server imports the nodes' modules and the router opens, instead of
    after the last step."""
    import experiments.analysis.results  # noqa: F401

    if opts.plots or opts.animate_frames:
        try:
            import experiments.analysis.plots  # noqa: F401
        except ImportError:  # said where the plots are drawn
            pass


def _launch_info(opts: RunOptions, endpoint: str, scenario_path: Path, team: _Processes, extra: dict | None = None,
                 tls_dir: Path | None = None) -> dict:
    """``logs/launch.json``: what a user needs to reach this run's mesh or start one of its
    processes by hand (a restarted agent, an extra tool): the router endpoint and every command line."""
    info = {"run": opts.run, "endpoint": endpoint, "scenario": str(scenario_path), "dt_s": opts.scenario.dt_s,
            **(extra or {}), "commands": {name: c.proc.args for name, c in team.every_child().items()}}
    if tls_dir is not None:  # the directory only (a temporary one is gone after the run)
        info["tls_dir"] = str(tls_dir)
    if team.server is not None:  # the children's parent (each child's own PID is in pids.json)
        info["forkserver"] = {"pid": team.server.proc.pid, "import_s": team.server.info.get("import_s")}
    return info


def _write_launch_info(out: Path, info: dict) -> None:
    (out / "logs" / "launch.json").write_text(json.dumps(info, indent=2))


def _finish(router, opts: RunOptions, recorder: Recorder, team: _Processes, watch: _StepWatch, t_start: float,
            terms_saved: bool, steps_done: int, realtime: bool) -> None:
    """The run's end, its children still running: the last step's shares awaited, the final
    maps asked for, the timing record written (``steps_done`` steps in the wall time)."""
    t_end = time.monotonic()
    # a lost agent sends no last share: wait only for the agents still running
    running = sum(c.proc.poll() is None for c in team.agents.values())
    _await_final_shares(recorder, opts.scenario.steps - 1, running, timeout_s=3.0)
    _collect_final_maps(router, opts, opts.out_dir, terms_saved, recorder.edges)
    wall_s = t_end - (watch.t_first or t_start)
    recorder.write_timing({"wall_s": round(wall_s, 3), "steps_per_s": round(steps_done / max(wall_s, 1e-9), 2),
                           "launch_s": round((watch.t_first or t_end) - t_start, 3), "killed": team.lost,
                           "restarted": team.restarted, "cpu": watch.cpu.figures or {}, "realtime": realtime})


def _await_final_shares(recorder: Recorder, last_step: int, expected: int, timeout_s: float) -> None:
    """The last step's shares may reach the router a moment after the world exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with recorder.lock:
            n = recorder.shares_by_step.get(last_step, 0)
        if n >= expected:
            return
        time.sleep(0.02)


def save_cost_terms(snap: MapSnapshot, out: Path, agent: str) -> None:
    np.savez_compressed(out / f"cost_terms_{agent}.npz", _step=np.array(snap.map_step + 1), **snap.cost_terms)


def _save_cost_terms_now(router, opts: RunOptions, recorder: Recorder, agent: str) -> bool:
    """``--cost-step``: ask ``agent`` for its cost terms now and save them; whether it answered."""
    snap, _ = query_map(router, opts.run, agent, MAP_QUERY_TIMEOUT_S, terms=True, counters=recorder.edges)
    if snap is not None and snap.cost_terms:
        save_cost_terms(snap, opts.out_dir, agent)
        return True
    return False


def _collect_final_maps(router, opts: RunOptions, out: Path, terms_saved: bool, counters: EdgeCounters) -> None:
    """Ask every live agent for its knowledge map (and, unless saved during the run, one
    agent for its cost terms); bad replies are counted in ``counters``."""
    cost_agent = opts.cost_agent or opts.scenario.agent_ids()[0]
    ids = opts.scenario.agent_ids()
    replies: dict[str, MapSnapshot | None] = {}

    def ask(todo: list[str]) -> None:
        for a in todo:
            replies[a] = query_map(router, opts.run, a, MAP_QUERY_TIMEOUT_S,
                                   terms=(a == cost_agent and not terms_saved), counters=counters)[0]

    # the queries at once (a few threads, each asking its share in turn): each waits on one
    # agent's reply, and an agent that is gone answers only at the timeout
    lanes = [ids[i::MAP_QUERY_THREADS] for i in range(min(MAP_QUERY_THREADS, len(ids)))]
    threads = [threading.Thread(target=ask, args=(lane,), name="map-query", daemon=True) for lane in lanes[1:]]
    for t in threads:
        t.start()
    if lanes:
        ask(lanes[0])
    for t in threads:
        t.join()
    write_map_files(out, {a: replies[a] for a in ids if replies.get(a) is not None})


def write_map_files(out: Path, snapshots: dict[str, MapSnapshot]) -> None:
    """``final_maps.npz``, ``links.json`` (per-sender link counters of each agent) and the
    ``cost_terms_<agent>.npz`` of the snapshots that carry terms, from each agent's last
    ``map`` reply (the launcher's queries, or the in-process twin's snapshots)."""
    maps = {a: snap.knowledge for a, snap in snapshots.items()}
    links = {a: {s: dataclasses.asdict(st) for s, st in snap.link_stats.items()} for a, snap in snapshots.items()}
    for a, snap in snapshots.items():
        if snap.cost_terms:
            save_cost_terms(snap, out, a)
    if maps:
        np.savez_compressed(out / "final_maps.npz", **maps)
    (out / "links.json").write_text(json.dumps(links, indent=2, sort_keys=True))


def _close_run(bar, children: dict, recorder: Recorder, out: Path) -> None:
    """End every child (by PID), close the progress bar and the recording, write the exit codes."""
    with signals_held():
        if bar is not None:
            bar.close()
        _end(list(children.values()))
        recorder.close()
        exits = {name: c.proc.returncode for name, c in children.items()}
        (out / "logs" / "exits.json").write_text(json.dumps(exits, indent=2))


def finish_run_folder(opts: RunOptions) -> dict:
    """The run folder's results (``metrics.csv``, ``summary.json``, the plots) from its
    recording, as every run writes them (this launcher's and the in-process twin's); the
    summary. With ``strict`` an inexact run raises :class:`RunInexact` (the folder written)."""
    from experiments.analysis.results import write_results  # late: keeps `swarmtrack --help` fast

    out = opts.out_dir
    records, timing, undecodable = load_records(out / "recording.bin")
    summary = write_results(out, records, opts.scenario, timing, undecodable, plots=opts.plots,
                            animate_frames=opts.animate_frames)
    if opts.strict and not summary.get("exact"):
        raise RunInexact(out, summary.get("inexact_reasons") or ["unknown"])
    return summary
