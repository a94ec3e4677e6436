"""``swarmtrack inject``: change a running team's link faults or mission weights over the mesh.

Reads the run's ``logs/launch.json`` (run id and router endpoint, written by ``swarmtrack
run``), learns the run's current step from its ``Truth`` stream, and publishes one
:class:`~common.messages.FaultChange` and/or :class:`~common.messages.MissionWeights` that
every agent applies at the same step (``--at-step``, default: the current step plus
:func:`lead_steps` -- half a second of the run's observed pace, at least two steps -- so
that the message reaches every agent before any of them gets there; in lockstep the run
then stays reproducible given that step). Prints one JSON line per message sent.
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
from common.config import CostWeights
from common.faults import check_probability, parse_link
from common.messages import FaultChange, Header, MissionWeights
from common.session import MeshConfig, open_session

LEAD_STEPS = 2          # default: apply at least this many steps after the current one
LEAD_S = 0.5            # ... and at least this much run time ahead, at the run's observed pace
RATE_WINDOW_S = 0.3     # how long to watch the run's steps to learn its pace
STEP_WAIT_S = 10.0      # how long to listen for the run's current step
MATCH_WAIT_S = 5.0      # how long to wait for the agents' subscriptions to reach us


class InjectError(RuntimeError):
    """The injection cannot be done; the message says why."""


def read_launch(run_dir: Path) -> tuple[str, str, float]:
    """``(run id, router endpoint, dt_s)`` from ``run_dir/logs/launch.json``."""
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
    return run, endpoint, float(dt_s)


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
            raise InjectError(f"--weight {item!r}: unknown cost weight {name!r} (known: {', '.join(names)})")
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
    p.add_argument("--weight", action="append", default=[], metavar="NAME=VALUE",
                   help="a cost weight (e.g. target_attraction=2); repeatable")
    p.add_argument("--at-step", type=int, default=None,
                   help=f"step to apply at (default: now + {LEAD_S} s of the run's pace, at least {LEAD_STEPS} steps)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except InjectError as exc:
        print(f"swarmtrack inject: {exc}", file=sys.stderr)
        return 2


def _main(args: argparse.Namespace) -> int:
    if args.loss is not None:
        try:
            check_probability(args.loss, "--loss")
        except ValueError as exc:
            raise InjectError(str(exc)) from None
    links, weights = parse_links(args.link), parse_weights(args.weight)
    if args.loss is None and not links and not weights:
        raise InjectError("nothing to inject: give --loss, --link or --weight")
    run, endpoint, dt_s = read_launch(args.run_dir)
    with open_session(MeshConfig(mode="client", connect=(endpoint,))) as session:
        if args.at_step is not None:
            step = args.at_step
        else:
            now, pace = current_step(session, run, STEP_WAIT_S)
            step = now + lead_steps(pace)
        header = Header("operator", step, step * dt_s)
        if args.loss is not None or links:
            _publish(session, keys.faults(run), codec.encode(FaultChange(header=header, loss=args.loss, links=links)))
            print(json.dumps({"sent": "fault_change", "run": run, "step": step, "loss": args.loss, "links": links}))
        if weights:
            _publish(session, keys.mission_weights(run), codec.encode(MissionWeights(header=header, weights=weights)))
            print(json.dumps({"sent": "mission_weights", "run": run, "step": step, "weights": weights}))
    return 0
