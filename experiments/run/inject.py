"""``swarmtrack inject``: change a running team's link faults or mission weights over the mesh.

Reads the run's ``logs/launch.json`` (run id and router endpoint, written by ``swarmtrack
run``), learns the run's current step from its ``Truth`` stream, and publishes one
:class:`~common.messages.FaultChange` and/or :class:`~common.messages.MissionWeights` that
every agent applies at the same step (``--at-step``, default: the current step plus
:func:`lead_steps` -- half a second of the run's observed pace, at least two steps -- so
that the message reaches every agent before any of them gets there; in lockstep the run
then stays reproducible given that step). Prints one JSON line per message sent: its step and
what it sets (only that); exit code 1 when the run had already reached the step before it
(its Truth of that step minus one had been published: an agent that began the step drops the
change, so the team may not agree). A run that is over (its ``summary.json`` written) or whose router
does not answer is refused in one line, exit code 1.

A secure run (``swarmtrack run --secure``; its endpoint is ``tls/``) needs the operator's
certificate: ``--tls-dir DIR`` (default: the run's fleet directory named in ``launch.json``,
while the run lasts) and ``--tls-name`` (default ``operator``, the name the access rules let
put weights and faults).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import zenoh

from common import codec, keys
from common.config import CostWeights, ScenarioError, did_you_mean, load_scenario
from common.faults import MODELS, Partition, check_probability, model_params, parse_link
from common.messages import FaultChange, Header, MissionWeights
from common.session import MeshConfig, MeshConfigError, MeshOpenError, open_session, tls_files_in

LEAD_STEPS = 2          # default: apply at least this many steps after the current one
LEAD_S = 0.5            # ... and at least this much run time ahead, at the run's observed pace
RATE_WINDOW_S = 0.3     # how long to watch the run's steps to learn its pace
STEP_WAIT_S = 10.0      # how long to listen for the run's current step
MATCH_WAIT_S = 5.0      # how long to wait for the agents' subscriptions to reach us


class InjectError(RuntimeError):
    """The injection cannot be done; the message says why."""


class NotRunning(InjectError):
    """The run folder's run is over or its router is gone (exit code 1, not a usage error)."""


class TooLate(InjectError):
    """Sent, but the run may have begun the change's step before it arrived (exit code 1)."""


def read_launch(run_dir: Path) -> tuple[str, str, float]:
    """``(run id, router endpoint, dt_s)`` from ``run_dir/logs/launch.json``."""
    info = _launch_info(run_dir)
    return info["run"], info["endpoint"], float(info["dt_s"])


def launch_tls_dir(run_dir: Path) -> Path | None:
    """The fleet directory a secure run's ``launch.json`` names (None: not a secure run)."""
    tls_dir = _launch_info(run_dir).get("tls_dir")
    return Path(tls_dir) if isinstance(tls_dir, str) else None


def _launch_info(run_dir: Path) -> dict:
    path = run_dir / "logs" / "launch.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise InjectError(f"{path}: not found (is {run_dir} the folder of a run started by swarmtrack run?)") \
            from None
    except (OSError, ValueError) as exc:
        raise InjectError(f"{path}: unreadable: {exc}") from None
    run, endpoint, dt_s = ((info.get("run"), info.get("endpoint"), info.get("dt_s")) if isinstance(info, dict)
                           else (None, None, None))
    if not isinstance(run, str) or not isinstance(endpoint, str) or not isinstance(dt_s, (int, float)):
        raise InjectError(f"{path}: needs fields 'run', 'endpoint' (strings) and 'dt_s' (a number); got {info!r}")
    return info


def _check_team(run_dir: Path, partition: tuple[tuple[str, ...], ...]) -> None:
    """Every id of a partition is one of the run's team (its folder's resolved scenario.toml):
    an unknown id would form a group nobody is in."""
    path = run_dir / "scenario.toml"
    try:
        team = load_scenario(path).agent_ids()
    except (OSError, ScenarioError) as exc:
        raise InjectError(f"{path}: cannot read the run's team to check --partition: {exc}") from None
    unknown = sorted({a for group in partition for a in group} - set(team))
    if unknown:
        raise InjectError(f"--partition: {', '.join(map(repr, unknown))} not in the run's team ({', '.join(team)})")


def parse_links(items: list[str]) -> dict[str, float]:
    """``["uav_0>uav_1=0.5", "*>uav_2=1"]`` -> ``{"uav_0>uav_1": 0.5, "*>uav_2": 1.0}``."""
    links = {}
    for item in items:
        pattern, sep, value = item.rpartition("=")
        try:
            if not sep:
                raise ValueError("expected SENDER>RECEIVER=P")
            parse_link(pattern)
            p = check_probability(float(value), "the link's loss")
        except ValueError as exc:
            raise InjectError(f"--link {item!r}: {exc}") from None
        links[pattern] = p
    return links


def _model_fields(item: str, text: str, option: str) -> tuple[str, str, float]:
    """``"delay.steps=2"`` -> ``("delay", "steps", 2.0)``; InjectError naming ``option`` and ``item``."""
    name, sep, value = text.partition("=")
    model, dot, key = name.partition(".")
    if not (sep and dot and model and key):
        raise InjectError(f"{option} {item!r}: expected MODEL.FIELD=VALUE (models: {', '.join(MODELS)})")
    try:
        return model, key, float(value)
    except ValueError:
        raise InjectError(f"{option} {item!r}: {value!r} is not a number") from None


def _params_of(given: dict[str, dict[str, float]], option: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for model, fields in given.items():
        try:
            out.update(model_params(model, fields))
        except ValueError as exc:
            raise InjectError(f"{option}: {exc}") from None
    return out


def parse_models(items: list[str]) -> dict[str, float]:
    """``["burst.mean_loss=0.3", "burst.burst_steps=5", "delay.steps=2"]`` -> the
    ``common.faults.LinkParams`` fields of every link; each model named replaces that model
    (its fields not given at their defaults), as a ``[comm.<model>]`` table does."""
    given: dict[str, dict[str, float]] = {}
    for item in items:
        model, key, value = _model_fields(item, item, "--model")
        given.setdefault(model, {})[key] = value
    return _params_of(given, "--model")


def parse_link_models(items: list[str]) -> dict[str, dict[str, float]]:
    """``["uav_0>*:delay.steps=2"]`` -> ``{"uav_0>*": {delay fields}}`` (as ``--model``, per link)."""
    given: dict[str, dict[str, dict[str, float]]] = {}
    for item in items:
        pattern, sep, rest = item.partition(":")
        try:
            if not sep:
                raise ValueError("expected SENDER>RECEIVER:MODEL.FIELD=VALUE")
            parse_link(pattern)
        except ValueError as exc:
            raise InjectError(f"--link-model {item!r}: {exc}") from None
        model, key, value = _model_fields(item, rest, "--link-model")
        given.setdefault(pattern, {}).setdefault(model, {})[key] = value
    return {pattern: _params_of(models, f"--link-model {pattern!r}") for pattern, models in given.items()}


def parse_partition(groups: list[str], heal: bool) -> tuple[tuple[str, ...], ...] | None:
    """``--partition uav_0,uav_1 --partition uav_2`` -> the groups; ``--heal`` -> ``()``;
    neither -> None (unchanged)."""
    if heal and groups:
        raise InjectError("give --partition or --heal, not both")
    if heal:
        return ()
    if not groups:
        return None
    parts = tuple(tuple(a for a in g.split(",") if a) for g in groups)
    try:
        Partition(groups=parts, from_step=0)
    except ValueError as exc:
        raise InjectError(f"--partition {' '.join(groups)!r}: {exc}") from None
    return parts


def parse_weights(items: list[str]) -> dict[str, float]:
    """``["target_attraction=2"]`` -> ``{"target_attraction": 2.0}``; names are
    :class:`~common.config.CostWeights` fields."""
    names = sorted(f.name for f in dataclasses.fields(CostWeights))
    weights = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            w = float(value) if sep and name else math.nan
        except ValueError:
            w = math.nan
        if not (math.isfinite(w) and w >= 0.0):
            raise InjectError(f"--weight {item!r}: expected NAME=VALUE with a finite VALUE >= 0")
        if name not in names:
            hint = did_you_mean(name, names)
            raise InjectError(f"--weight {item!r}: unknown cost weight {name!r}" + (f"; {hint}" if hint else "")
                              + f" (known: {', '.join(names)})")
        weights[name] = w
    return weights


def current_step(session: zenoh.Session, run: str, timeout_s: float) -> tuple[int, float]:
    """The run's newest step from its ``Truth`` stream, and its pace in steps per second
    (watched for ``RATE_WINDOW_S`` after the first step seen; 0 if it did not move)."""
    sub = session.declare_subscriber(keys.truth(run), zenoh.handlers.RingChannel(4096))
    try:
        deadline = time.monotonic() + timeout_s
        first: tuple[int, float] | None = None
        newest = None
        while time.monotonic() < deadline:
            sample = sub.handler.try_recv()
            if sample is None:
                if first is not None and time.monotonic() - first[1] >= RATE_WINDOW_S:
                    break
                time.sleep(0.005)
                continue
            step = codec.peek_step(sample.payload.to_bytes())
            if step is not None:
                newest = step if newest is None else max(newest, step)
                if first is None:
                    first = (step, time.monotonic())
    finally:
        sub.undeclare()
    if first is None or newest is None:
        raise InjectError(f"run {run!r} published no step within {timeout_s:.0f} s (finished, or not started?)")
    return newest, (newest - first[0]) / max(time.monotonic() - first[1], 1e-9)


def lead_steps(steps_per_s: float) -> int:
    """How far ahead to ask for a change so that it reaches every agent before that step."""
    return max(LEAD_STEPS, math.ceil(steps_per_s * LEAD_S))


def _publish(session: zenoh.Session, key: str, payload: bytes) -> None:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        deadline = time.monotonic() + MATCH_WAIT_S
        # a put before the agents' subscriptions reached this session would be dropped
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise InjectError(f"no agent subscribes to {key} (run over?)")
            time.sleep(0.01)
        pub.put(payload)
    finally:
        pub.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarmtrack inject",
                                description="Change a running team's link faults or cost weights over the mesh; "
                                            "every agent applies the change at the same step.",
                                epilog="example: swarmtrack inject runs/r1 --loss 0.5 --link 'uav_0>*=1'",
                                allow_abbrev=False)
    p.add_argument("run_dir", type=Path, help="the run's folder (its logs/launch.json names the mesh)")
    p.add_argument("--loss", type=float, default=None, help="new default loss probability of every link")
    p.add_argument("--link", action="append", default=[], metavar="SENDER>RECEIVER=P",
                   help="loss of matching links ('*' on either side); repeatable")
    p.add_argument("--model", action="append", default=[], metavar="MODEL.FIELD=VALUE",
                   help="a link model of every link, as the scenario's [comm.MODEL] tables (burst, delay, range, "
                        "bandwidth; e.g. burst.mean_loss=0.3 with burst.burst_steps=5, delay.steps=2); repeatable")
    p.add_argument("--link-model", action="append", default=[], metavar="SENDER>RECEIVER:MODEL.FIELD=VALUE",
                   help="a link model of matching links ('*' on either side); repeatable")
    p.add_argument("--partition", action="append", default=[], metavar="ID,ID,...",
                   help="one group of agents that cannot hear the others (agents in no group form one more); "
                        "repeatable; replaces the partition in effect")
    p.add_argument("--heal", action="store_true", help="end the partition in effect")
    p.add_argument("--weight", action="append", default=[], metavar="NAME=VALUE",
                   help="a cost weight (e.g. target_attraction=2); repeatable")
    p.add_argument("--tls-dir", type=Path, default=None, metavar="DIR",
                   help="a secure run: the fleet directory with ca.pem and NAME.pem/NAME.key "
                        "(default: the run's own, named in its launch.json)")
    p.add_argument("--tls-name", default="operator", metavar="NAME",
                   help="whose certificate to use in --tls-dir (default: operator)")
    p.add_argument("--at-step", type=int, default=None,
                   help=f"step to apply at (default: now + {LEAD_S} s of the run's pace, at least {LEAD_STEPS} steps)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (InjectError, MeshConfigError, MeshOpenError) as exc:
        print(f"swarmtrack inject: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, (NotRunning, TooLate)) else 2


def _check_running(run_dir: Path, run: str) -> None:
    """A run whose folder holds its summary is over: nobody would apply a change."""
    if (run_dir / "summary.json").exists():
        raise NotRunning(f"run {run!r} in {run_dir} is not running: its summary.json is written")


def change_summary(change: FaultChange) -> dict:
    """What a fault change sets, and only that (what it leaves out stays as it is in the run):
    the fields of the message itself, so the line printed is what the agents apply."""
    out: dict = {} if change.loss is None else {"loss": change.loss}
    out.update({k: v for k, v in (("links", change.links), ("params", change.params),
                                  ("link_params", change.link_params)) if v})
    if change.partition is not None:
        out["partition"] = [list(g) for g in change.partition]
    return out


def _main(args: argparse.Namespace) -> int:
    if args.loss is not None:
        try:
            check_probability(args.loss, "--loss")
        except ValueError as exc:
            raise InjectError(str(exc)) from None
    links, weights = parse_links(args.link), parse_weights(args.weight)
    params, link_params = parse_models(args.model), parse_link_models(args.link_model)
    partition = parse_partition(args.partition, args.heal)
    faults = args.loss is not None or links or params or link_params or partition is not None
    if not faults and not weights:
        raise InjectError("nothing to inject: give --loss, --link, --model, --link-model, --partition, --heal "
                          "or --weight")
    run, endpoint, dt_s = read_launch(args.run_dir)
    _check_running(args.run_dir, run)
    if partition:
        _check_team(args.run_dir, partition)
    mesh = MeshConfig(mode="client", connect=(endpoint,))
    if endpoint.startswith("tls/"):
        tls_dir = args.tls_dir or launch_tls_dir(args.run_dir)
        if tls_dir is None or not tls_dir.is_dir():
            raise InjectError(f"run {run!r} is secure ({endpoint}): give --tls-dir DIR holding ca.pem, "
                              f"{args.tls_name}.pem and {args.tls_name}.key" + ("" if tls_dir is None else
                                                                                f" ({tls_dir} is gone)"))
        mesh = MeshConfig(mode="client", connect=(endpoint,), tls=tls_files_in(tls_dir, args.tls_name))
    try:
        session = open_session(mesh)
    except MeshOpenError as exc:
        if mesh.tls is not None:
            raise  # its message says what to check of the certificates
        raise NotRunning(f"run {run!r} in {args.run_dir} is not running: no router answers at {endpoint}") \
            from exc
    with session:
        # the run's newest step while we send: a change that comes after an agent began its
        # step is dropped there (counted), and the team would no longer agree
        newest: list[int] = []
        seen_at_send: list[int] = []
        watch = session.declare_subscriber(keys.truth(run), lambda s: _note_step(newest, s.payload.to_bytes()))
        try:  # with --at-step too: what the run is at decides whether the change comes in time
            now, pace = current_step(session, run, STEP_WAIT_S)
        except InjectError:
            _check_running(args.run_dir, run)  # it ended meanwhile: say so
            raise
        step = now + lead_steps(pace) if args.at_step is None else args.at_step
        header = Header("operator", step, step * dt_s)
        if faults:
            change = FaultChange(header=header, loss=args.loss, links=links, params=params, link_params=link_params,
                                 partition=partition)
            _publish(session, keys.faults(run), codec.encode(change))
            seen_at_send.append(max(newest, default=-1))
            print(json.dumps({"sent": "fault_change", "run": run, "step": step, **change_summary(change)}))
        if weights:
            _publish(session, keys.mission_weights(run), codec.encode(MissionWeights(header=header, weights=weights)))
            seen_at_send.append(max(newest, default=-1))
            print(json.dumps({"sent": "mission_weights", "run": run, "step": step, "weights": weights}))
        watch.undeclare()
    if max(seen_at_send, default=-1) >= step - 1:
        raise TooLate(f"the run was at step {max(seen_at_send)} when the change for step {step} was sent: an agent "
                      f"that had begun step {step} drops it (counted in its edges), so the team may not agree; "
                      "give --at-step further ahead")
    return 0


def _note_step(newest: list[int], payload: bytes) -> None:
    step = codec.peek_step(payload)
    if step is not None:
        newest.append(step)
