"""The in-process twin of a lockstep run: the world and every agent core in one process.

``swarmtrack run --in-process`` (or :func:`run_in_process`) steps ``world.core`` and one
``agent.step`` state per UAV in this process, in the call order the nodes follow
(``world.core`` documents the world's; each agent step is ``agent.step.step``, the function
the agent node calls), and passes every message through ``common.codec.encode`` / ``decode``: the twin is the mesh without Zenoh. Every agent
receives every peer's share payload, the world every cmd payload, and every scenario agent is
alive throughout. It writes the run folder :func:`experiments.run.launcher.launch` writes, from
the same sources: ``recording.bin`` holds every payload a mesh recorder records on the run's
key space (senses, shares, cmds, truths, then the timing record, with ``"in_process": true``),
the final maps, link counters and cost terms come from each agent's last map snapshot through
``MapSnapshot`` encode/decode, and ``experiments.analysis.results.write_results`` derives the rest. A
lockstep mesh run of the same scenario with every process alive gives the same
``metrics.csv`` byte for byte and the same summary apart from the timing fields
(tests/test_twin.py).

BLAS threads: the planner's float32 matrix product rounds differently when OpenBLAS splits it
over threads (measured here: with 12 agents on the small test grid, two BLAS threads already
change the cmds of step 1), and the launcher starts its agents with ``OPENBLAS_NUM_THREADS=1``; the twin therefore
runs the cores with every loaded BLAS limited to one thread (``threadpoolctl``).

Receive times in the recording are deterministic: ``step * dt_s + n * 1e-6`` for the ``n``-th
record of the step (the metrics never depend on them).

Not supported, refused with :class:`TwinUnsupported` before anything is written: realtime mode
(nothing is wall-clock in one process), scenarios with ``[[crashes]]`` (they need processes to
kill), step hooks and agent arguments (they reach processes and the mesh).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable


from threadpoolctl import threadpool_limits

from agent.core import cost_terms_of, new_workspace
from agent.step import AgentState, Inbox, map_snapshot, new_state, step, take_sense
from common import codec, keys, recording
from common.config import Scenario, dump_scenario, load_scenario
from common.edges import pack_edges
from experiments.run.runfolder import new_run_folder
from world import core as world

RECV_TICK_S = 1e-6  # spacing of the recorded receive times within one step

Record = Callable[[float, str, bytes], None]


class TwinUnsupported(ValueError):
    """What the run asks for needs processes or a wall clock; the message says what."""


def check_supported(opts) -> None:
    """Raise :class:`TwinUnsupported` for options or a scenario the twin cannot run exactly.

    ``opts`` is an :class:`experiments.run.launcher.RunOptions`.
    """
    if opts.realtime:
        raise TwinUnsupported("--in-process runs lockstep only: realtime mode needs a wall clock and processes "
                              "(drop --realtime, or run without --in-process)")
    if opts.scenario.crashes:
        crashes = ", ".join(f"{c.agent} at step {c.step}" for c in opts.scenario.crashes)
        raise TwinUnsupported(f"--in-process cannot carry out the scenario's [[crashes]] ({crashes}): a crash kills "
                              "an agent process; run without --in-process")
    if opts.on_step is not None:
        raise TwinUnsupported("the in-process twin has no mesh session for a step hook (on_step)")
    if opts.agent_args:
        raise TwinUnsupported(f"the in-process twin starts no agent processes to pass {list(opts.agent_args)} to")


@dataclass
class _Agent:
    """One UAV of the twin: what its node holds between steps."""

    state: AgentState
    workspace: object
    inbox: list        # (key sender, share payload) arrived since the last step


def _decode(payload: bytes, kind: str):
    try:
        return codec.decode(payload, expected_kind=kind)
    except codec.DecodeError:
        return None


def _snapshot_payload(agent: _Agent, terms: bool) -> bytes:
    """What the agent's ``map`` queryable replies (``agent.node``: the last step's snapshot,
    with the current core's cost terms when asked)."""
    snap = map_snapshot(agent.state)
    if terms:
        snap = dataclasses.replace(snap, cost_terms=cost_terms_of(agent.state.core))
    return codec.encode(snap)


def _agent_step(a: _Agent, run: str, sense_payload: bytes, record: Record, t_s: Callable[[], float],
                on_agent_step: Callable | None) -> tuple[bytes, bytes]:
    """One agent's step through ``agent.step.step``, every message through the codec as on
    the mesh; returns its share and cmd payloads."""
    me = a.state.me
    msgs = codec.decode_many([p for _, p in a.inbox], expected_kind="share")  # as agent.node: one batch
    shares = tuple((s, None if isinstance(m, codec.DecodeError) else m, len(p)) for (s, p), m in zip(a.inbox, msgs))
    a.inbox = []
    a.state, sense = take_sense(a.state, [_decode(sense_payload, "sense")])
    if sense is None:
        raise RuntimeError(f"twin: {me} refused the world's Sense (a bug: the twin's messages are well formed)")
    inbox = Inbox(sense=sense, shares=shares)
    if on_agent_step is not None:
        on_agent_step(a.state, inbox)
    a.state, out = step(a.state, inbox, a.workspace)
    if out.late:
        raise RuntimeError(f"twin: {me} lacks the shares of step {sense.header.step - 1} of {sorted(out.late)}")
    share_payload = codec.encode(out.share)
    record(t_s(), keys.share(run, me), share_payload)
    cmd_payload = codec.encode(out.cmd)
    record(t_s(), keys.cmd(run, me), cmd_payload)
    if sense.final:  # as the node: its edge counters after the final step (nothing dropped here)
        record(t_s(), keys.edges(run, me), pack_edges(me, {}))
    return share_payload, cmd_payload


def simulate(scenario: Scenario, run: str, record: Record, *, cost_agent: str | None = None,
             cost_step: int | None = None, on_step: Callable[[int], None] | None = None,
             team_out: dict | None = None, on_agent_step: Callable | None = None
             ) -> tuple[dict[str, bytes], bytes | None]:
    """Step the world and the team through ``scenario.steps`` lockstep steps in this process
    (every BLAS on one thread meanwhile, as in the launcher's agent processes).

    Parameters
    ----------
    scenario : Scenario
        Read back from the run folder's ``scenario.toml`` (what the nodes load).
    run : str
        The run id (the keys of the records).
    record : callable (recv_time_s, key, payload)
        Called with every payload a mesh recorder would record, in publishing order.
    cost_agent : str, optional
        Whose map snapshot carries cost terms (default: the first agent; an id outside the
        team: nobody's, as a map query to nobody gets no reply).
    cost_step : int, optional
        Take that agent's cost terms once ``cost_step`` truths are out (the launcher's
        ``--cost-step`` query) instead of at the end.
    on_step : callable (steps done), optional
        Progress.
    team_out : dict, optional
        Filled with each agent's final ``(agent.receive.ReceiveState, agent.core.AgentCore)``
        (what the nodes log at their end: delayed shares, late footprints).
    on_agent_step : callable (agent.step.AgentState, agent.step.Inbox), optional
        Sees what each agent step is given, before the step (tests of the step itself).

    Returns
    -------
    (snapshots, early_terms)
        ``snapshots``: each agent's final ``map`` reply payload (the cost agent's with its
        terms unless ``early_terms``, the payload of the ``cost_step`` query, was taken).
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _simulate(scenario, run, record, cost_agent, cost_step, on_step, team_out, on_agent_step)


def _simulate(sc: Scenario, run: str, record: Record, cost_agent: str | None, cost_step: int | None,
              on_step: Callable[[int], None] | None, team_out: dict | None, on_agent_step: Callable | None
              ) -> tuple[dict[str, bytes], bytes | None]:
    ids = sc.agent_ids()
    cost_agent = cost_agent or ids[0]
    alive = frozenset(ids)
    team: dict[str, _Agent] = {}
    for a in ids:
        st = new_state(a, sc, False)
        team[a] = _Agent(state=st, workspace=new_workspace(st.core), inbox=[])
    streams = world.world_streams(sc)
    state = world.new_world(sc, streams.init)
    early_terms = None
    for k in range(sc.steps):
        n = [0]

        def t_s() -> float:
            n[0] += 1
            return k * sc.dt_s + n[0] * RECV_TICK_S

        state, senses = world.sense(state, alive, streams.cameras, streams.proximity)
        sense_payloads = {}
        for a, msg in senses.items():
            sense_payloads[a] = codec.encode(msg)
            record(t_s(), keys.sense(run, a), sense_payloads[a])
        cmds = []
        shares = []
        for a in state.roster:
            share_payload, cmd_payload = _agent_step(team[a], run, sense_payloads[a], record, t_s, on_agent_step)
            shares.append((a, share_payload))
            cmds.append((keys.cmd(run, a), cmd_payload))
        # the mesh: every peer gets every share; the world every cmd
        for a, payload in shares:
            for b in ids:
                if b != a:
                    team[b].inbox.append((a, payload))
        received = [(keys.agent_of(key), msg) for key, p in cmds if (msg := _decode(p, "cmd")) is not None]
        state, refused = world.receive_cmds(state, received)
        if refused or world.waiting_for(state, alive):
            raise RuntimeError(f"twin: step {k}: cmds refused {refused} or missing "
                               f"{world.waiting_for(state, alive)} (a bug)")
        state, truth = world.advance(state, alive, streams.truth)
        record(t_s(), keys.truth(run), codec.encode(truth))
        if k == sc.steps - 1:
            record(t_s(), keys.edges(run, world.WORLD_SENDER), pack_edges(world.WORLD_SENDER, {}))
        if cost_step is not None and early_terms is None and k + 1 >= cost_step and cost_agent in team:
            early_terms = _snapshot_payload(team[cost_agent], terms=True)
        if on_step is not None:
            on_step(k + 1)
    snapshots = {a: _snapshot_payload(team[a], terms=(a == cost_agent and early_terms is None))
                 for a in ids if team[a].state.header is not None}
    if team_out is not None:
        team_out.update({a: (team[a].state.receive, team[a].state.core) for a in ids})
    return snapshots, early_terms


def _write_maps(out: Path, snapshots: dict[str, bytes], early_terms: bytes | None, cost_agent: str) -> None:
    """``final_maps.npz``, ``links.json``, ``cost_terms_<agent>.npz`` from the snapshot replies,
    as ``experiments.run.launcher`` writes them from its map queries."""
    from experiments.run.launcher import save_cost_terms, write_map_files

    if early_terms is not None:
        snap = codec.decode(early_terms, expected_kind="map")
        if snap.cost_terms:
            save_cost_terms(snap, out, cost_agent)
    write_map_files(out, {a: codec.decode(payload, expected_kind="map") for a, payload in snapshots.items()})


def run_in_process(opts) -> dict:
    """Run ``opts`` (an :class:`experiments.run.launcher.RunOptions`) in this process and write its
    run folder exactly as :func:`experiments.run.launcher.launch` does; returns the summary.

    Raises
    ------
    TwinUnsupported
        Realtime mode, scheduled crashes, a step hook or agent arguments (nothing is written).
    experiments.run.launcher.RunInexact
        ``opts.strict`` and the run is not exact (its folder is written).
    """
    from experiments.run.launcher import finish_run_folder
    from experiments.run.recorder import TIMING_KEY, write_launcher_record

    check_supported(opts)
    t_start = time.monotonic()
    out = opts.out_dir
    new_run_folder(out)
    scenario_path = out / "scenario.toml"
    dump_scenario(opts.scenario, scenario_path)
    sc = load_scenario(scenario_path)  # what the nodes would load
    keys.run_prefix(opts.run)
    cost_agent = opts.cost_agent or sc.agent_ids()[0]
    bar = None
    if opts.progress:
        from tqdm import tqdm
        bar = tqdm(total=sc.steps, desc=f"run {opts.run} (in-process)", unit="step", file=sys.stderr)
    last_t = [0.0]
    with recording.RecordWriter(out / "recording.bin") as writer:
        def record(t: float, key: str, payload: bytes) -> None:
            last_t[0] = t
            writer.write(t, key, payload)

        t_first = time.monotonic()
        agents: dict = {}
        try:
            snapshots, early = simulate(sc, opts.run, record, cost_agent=cost_agent, cost_step=opts.cost_step,
                                        on_step=None if bar is None else (lambda _: bar.update(1)), team_out=agents)
        finally:
            if bar is not None:
                bar.close()
        t_end = time.monotonic()
        _write_maps(out, snapshots, early, cost_agent)
        wall_s = t_end - t_first
        timing = {"wall_s": round(wall_s, 3), "steps_per_s": round(sc.steps / max(wall_s, 1e-9), 2),
                  "launch_s": round(t_first - t_start, 3), "killed": [], "restarted": [], "cpu": {},
                  "realtime": False, "in_process": True}
        write_launcher_record(writer, last_t[0] + RECV_TICK_S, TIMING_KEY, codec.pack_json_like(timing))
    (out / "logs" / "twin.log").write_text(
        f"in-process twin of run {opts.run}: {sc.agents.count} agents, {sc.steps} steps in {wall_s:.3f} s "
        f"(pid {os.getpid()}); BLAS on one thread; shares delayed by the link model: "
        f"{sum(rs.delayed_total for rs, _ in agents.values())}; late footprints added "
        f"{sum(core.repaired_footprints for _, core in agents.values())}, too old "
        f"{sum(core.late_footprints for _, core in agents.values())}\n")
    (out / "logs" / "launch.json").write_text(json.dumps(
        {"run": opts.run, "in_process": True, "scenario": str(scenario_path), "dt_s": sc.dt_s}, indent=2))
    return finish_run_folder(opts)
