"""The ``swarmtrack`` command line: run, inject, replay, plot, sweep, bench, certs, sim-vehicle."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from common.config import Scenario, exit_code_of, load_scenario
from experiments.catalog import scenario_file

# commands of the lab: they need the ``lab`` extra (plots, progress bars, the twin's thread limit)
LAB_COMMANDS = {"run", "replay", "plot", "sweep", "study", "certs", ("bench", "swarm")}

EXAMPLES = {
    "run": "swarmtrack run --agents 6 --targets 4 --steps 300 --loss 0.2 --seed 7 --out runs/study1",
    "inject": "swarmtrack inject runs/study1 --loss 0.5 --link 'uav_0>*=1'   (while it runs)",
    "replay": "swarmtrack replay runs/study1",
    "plot": "swarmtrack plot runs/study1 --animate 40",
    "sweep": "swarmtrack sweep --agents 2,4,8 --loss 0,0.2,0.5 --seeds 5 --jobs 2 --out runs/sweep1",
    "study": "swarmtrack study links --out runs/links",
    "bench": "swarmtrack bench core   |   swarmtrack bench swarm",
    "certs": "swarmtrack certs init fleet/   then   swarmtrack certs issue fleet/ uav_0 uav_1 world operator router",
    "sim-vehicle": "swarmtrack sim-vehicle --id uav_0 --mavlink udpin:127.0.0.1:14540 --scenario runs/r1/scenario.toml "
                   "--run r1 --connect tcp/127.0.0.1:7447",
}


def _scenario_from_args(args: argparse.Namespace) -> Scenario:
    """``--scenario`` (a file, else a built-in name) with the command-line overrides applied;
    a missing file or unknown name is a :class:`ScenarioError` before anything starts."""
    path = scenario_file(args.scenario)
    sc = load_scenario(path)
    return sc.with_overrides(f"{path} with the command-line options", agents=args.agents, targets=args.targets,
                             steps=args.steps, seed=args.seed, loss=args.loss)


def _run_name(sc: Scenario) -> str:
    return f"{sc.name}-n{sc.agents.count}-s{sc.seed}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_run(args: argparse.Namespace) -> int:
    from experiments.run.launcher import RunFailed, RunInexact, RunInterrupted, RunOptions, launch

    sc = _scenario_from_args(args)
    run = args.run or _run_name(sc)
    out = Path(args.out) if args.out else Path("runs") / run
    if (out / "summary.json").exists() and not args.overwrite:
        print(f"swarmtrack run: {out} holds a finished run ({out / 'summary.json'}); choose another --out "
              "or pass --overwrite", file=sys.stderr)
        return 2
    secure = args.secure or args.certs is not None
    if secure and args.in_process:
        print("swarmtrack run: --secure is a property of the mesh; --in-process has none", file=sys.stderr)
        return 2
    if args.vehicles == "mavlink" and (args.in_process or secure):
        print(f"swarmtrack run: --vehicles mavlink runs stand-in vehicles as processes on a plain loopback mesh; "
              f"leave out {'--in-process' if args.in_process else '--secure'}", file=sys.stderr)
        return 2
    opts = RunOptions(scenario=sc, run=run, out_dir=out, realtime=args.realtime or args.vehicles == "mavlink",
                      vehicles=args.vehicles,
                      progress=not args.no_progress, plots=not args.no_plots, animate_frames=args.animate,
                      cost_step=args.cost_step, cost_agent=args.cost_agent, strict=args.strict, secure=secure,
                      certs_dir=Path(args.certs) if args.certs is not None else None)
    try:
        if args.in_process:
            from experiments.run.twin import TwinUnsupported, check_supported, run_in_process

            try:
                check_supported(opts)
            except TwinUnsupported as exc:
                print(f"swarmtrack run: {exc}", file=sys.stderr)
                return 2
            summary = run_in_process(opts)
        else:
            summary = launch(opts)
    except RunInexact as exc:
        print(f"swarmtrack run: --strict: {exc}", file=sys.stderr)
        return 3
    except RunInterrupted as exc:
        print(f"swarmtrack run: {exc}", file=sys.stderr)
        return exc.exit_code
    except RunFailed as exc:
        print(f"swarmtrack run: {exc}", file=sys.stderr)
        return 1
    keys = ("agents", "targets", "steps", "seed", "loss", "wall_s", "steps_per_s", "coverage_final",
            "targets_detected", "tracking_rmse_m", "mission_achievement_mean", "ospa_mean",
            "map_divergence_final", "exact")
    print(json.dumps({k: summary.get(k) for k in keys}))
    print(f"run folder: {out}")
    return 0


def cmd_sim_vehicle(args: argparse.Namespace) -> int:
    from experiments.fleet.sim_vehicle import main as sim_vehicle

    return sim_vehicle(args.rest)


def cmd_replay(args: argparse.Namespace) -> int:
    from experiments.analysis.results import replay

    summary = replay(Path(args.run_dir), out_name=args.out_name)
    print(json.dumps(summary, sort_keys=True))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from experiments.analysis.results import replot

    for p in replot(Path(args.run_dir), animate_frames=args.animate):
        print(p)
    return 0


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _target_ci(text: str) -> dict[str, float]:
    """``"coverage_final=0.01,gospa_mean=2"`` -> ``{"coverage_final": 0.01, "gospa_mean": 2.0}``."""
    out: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",")):
        name, eq, value = part.partition("=")
        try:
            half = float(value)
        except ValueError:
            half = float("nan")
        if not eq or not name.strip() or not 0.0 < half < float("inf"):
            raise argparse.ArgumentTypeError(f"{part!r}: give METRIC=HALF_WIDTH with HALF_WIDTH > 0, e.g. "
                                             "coverage_final=0.01,gospa_mean=2")
        out[name.strip()] = half
    return out


def _frames(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a number of frames >= 0 (0: no GIF), got {text!r}")
    return n


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def cmd_sweep(args: argparse.Namespace) -> int:
    from experiments.run.study import sweep_main

    return sweep_main(args)


def cmd_study(args: argparse.Namespace) -> int:
    from experiments.run.study import study_main

    return study_main(args)


def cmd_inject(args: argparse.Namespace) -> int:
    from experiments.run.inject import main as inject

    return inject(args.rest)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "core":
        return subprocess.call([sys.executable, "-m", "experiments.bench.core", *args.rest])
    from experiments.bench.swarm import main as bench_swarm

    return bench_swarm(args.rest)


def cmd_certs(args: argparse.Namespace) -> int:
    from experiments.fleet.certs import CertError, check_tls_files, describe_profile, init_ca, issue, tls_files

    if args.action == "acl":
        # the router's access rules and limits for a run of this scenario's team, as a Zenoh JSON5 file
        from common.access import access_control, limits

        sc = _scenario_from_args(args)
        print(json.dumps({"access_control": access_control(args.run, sc.agent_ids()),
                          **limits(args.run, sc.agent_ids())}, indent=1))
        return 0
    d = Path(args.dir)
    try:
        if args.action == "init":
            init_ca(d, days=args.days, overwrite=args.overwrite)
            written = [d / "ca.pem", d / "ca.key"]
        elif args.action == "issue":
            written = issue(d, args.names, days=args.days, hosts=args.host, overwrite=args.overwrite,
                            server=True if args.router else None)
        else:
            bad = 0
            for name in args.names:
                files = tls_files(d, name)
                problems = check_tls_files(files, name=name, profile=args.profile)
                bad += bool(problems)
                print(f"{name}: " + ("ok" if not problems else "; ".join(problems))
                      + f" [{describe_profile(files.cert_pem)}]")
            return 1 if bad else 0
    except CertError as exc:
        print(f"swarmtrack certs {args.action}: {exc}", file=sys.stderr)
        return 2
    for path in written:  # paths only: never key material
        print(path)
    return 0


def missing_extra(extra: str) -> list[str]:
    """The distributions of swarmtrack's optional ``extra`` that are not installed, from the
    installed package's metadata (``[]`` when swarmtrack itself is not installed: nothing to say)."""
    try:
        requires = importlib.metadata.requires("swarmtrack") or []
    except importlib.metadata.PackageNotFoundError:
        return []
    missing = []
    for req in requires:
        name, _, marker = req.partition(";")
        if re.search(rf"""extra\s*==\s*["']{re.escape(extra)}["']""", marker):
            dist = re.match(r"[A-Za-z0-9._-]+", name.strip()).group(0)
            try:
                importlib.metadata.distribution(dist)
            except importlib.metadata.PackageNotFoundError:
                missing.append(dist)
    return missing


def _needs_lab(args: argparse.Namespace) -> bool:
    return args.command in LAB_COMMANDS or (args.command, getattr(args, "what", None)) in LAB_COMMANDS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarmtrack",
        description="Decentralised multi-UAV search and tracking over an Eclipse Zenoh mesh.",
        epilog="examples:\n  " + "\n  ".join(EXAMPLES.values()),
        formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    sub = p.add_subparsers(dest="command", required=True)

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help_text, description=help_text,
                              epilog=f"example:\n  {EXAMPLES[name]}",
                              formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)

    r = add("run", "Run a world and N agent processes over Zenoh; write a run folder.")
    r.add_argument("--scenario", help="scenario TOML file or built-in name (default: built-in 'default')")
    r.add_argument("--agents", type=int, help="team size (overrides the scenario)")
    r.add_argument("--targets", type=int, help="number of targets")
    r.add_argument("--steps", type=int, help="number of steps")
    r.add_argument("--seed", type=int, help="run seed")
    r.add_argument("--loss", type=float, help="inter-agent packet loss probability")
    r.add_argument("--realtime", action="store_true", help="wall-clock steps of dt; nobody waits")
    r.add_argument("--in-process", action="store_true",
                   help="lockstep only: step the world and every agent core in this one process (every "
                        "message still through the codec); same run folder and results as the mesh run")
    r.add_argument("--strict", action="store_true",
                   help="exit with code 3 if the run is not exact (summary.json: exact, inexact_reasons); "
                        "the run folder is still written")
    r.add_argument("--secure", action="store_true",
                   help="every link mutual TLS with a certificate per node, and the router carries the "
                        "roster's access rules (certificates made for the run in a temporary directory)")
    r.add_argument("--certs", metavar="DIR",
                   help="with --secure (implied): the fleet directory of `swarmtrack certs init`; "
                        "missing node certificates are issued there")
    r.add_argument("--vehicles", choices=("world", "mavlink"), default="world",
                   help="world (default): the world process simulates every vehicle and camera; mavlink: no "
                        "world, each agent flies a stand-in vehicle (swarmtrack sim-vehicle) over MAVLink and "
                        "sees through its simulated detector, in realtime (implies --realtime)")
    r.add_argument("--out", help="run folder (default runs/<run>)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the finished run the folder holds (its run files are removed first, other files stay)")
    r.add_argument("--run", help="run id (default: derived from scenario, team, seed and time)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--animate", type=_frames, default=0, metavar="FRAMES", help="also write an animated GIF")
    r.add_argument("--cost-step", type=int, metavar="K",
                   help="take the cost-map panel around step K (default: the last step)")
    r.add_argument("--cost-agent", metavar="ID", help="whose cost map to draw (default: uav_0)")
    r.set_defaults(func=cmd_run)

    rp = add("replay", "Re-derive a run's metrics from its recording, without processes.")
    rp.add_argument("run_dir")
    rp.add_argument("--out-name", default="summary_replay.json", help="file written in the run folder")
    rp.set_defaults(func=cmd_replay)

    pl = add("plot", "Redraw a run's plots from its folder.")
    pl.add_argument("run_dir")
    pl.add_argument("--animate", type=_frames, default=0, metavar="FRAMES", help="also write an animated GIF")
    pl.set_defaults(func=cmd_plot)

    sw = add("sweep", "Run a grid of runs (team size x loss x seeds) and aggregate them.")
    sw.add_argument("--spec", help="sweep TOML file (instead of the list options)")
    sw.add_argument("--agents", type=_ints, help="team sizes, e.g. 2,4,8")
    sw.add_argument("--loss", type=_floats, help="loss probabilities, e.g. 0,0.2,0.5")
    sw.add_argument("--seeds", type=int, help="number of seeds per cell")
    sw.add_argument("--scenario", help="base scenario TOML (default: built-in)")
    sw.add_argument("--steps", type=int, help="steps per run")
    sw.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    sw.add_argument("--out", default="runs/sweep", help="sweep folder")
    sw.add_argument("--redo-changed", action="store_true",
                    help="run again the finished runs whose stored scenario differs from the sweep's "
                         "(default: refuse, naming them and the fields)")
    sw.add_argument("--no-progress", action="store_true", help="no line per finished run on stderr")
    sw.add_argument("--target-ci", type=_target_ci, default=None, metavar="METRIC=HALF,...",
                    help="also print the seeds each metric needs for a 95 %% interval of that half-width, "
                         "estimated from this sweep as a pilot, e.g. coverage_final=0.01,gospa_mean=2")
    sw.set_defaults(func=cmd_sweep)

    st = add("study", "Run a built-in study (a sweep with its figure), e.g. 'links': loss models and repair.")
    st.add_argument("name", help="built-in study (experiments/studies/NAME.toml), e.g. links")
    st.add_argument("--out", default=None, help="study folder (default runs/study_NAME)")
    st.add_argument("--seeds", type=int, default=None, help="seeds per point (default: the study's)")
    st.add_argument("--steps", type=int, default=None, help="steps per run (default: the study's)")
    st.add_argument("--loss", type=_floats, default=None, help="mean losses (default: the study's)")
    st.add_argument("--jobs", type=int, default=None, help="runs in parallel (default: the study's)")
    st.add_argument("--redo-changed", action="store_true",
                    help="run again the finished runs whose stored scenario differs from the study's "
                         "(default: refuse, naming them and the fields)")
    st.add_argument("--no-progress", action="store_true", help="no line per finished run on stderr")
    st.add_argument("--target-ci", type=_target_ci, default=None, metavar="METRIC=HALF,...",
                    help="also print the seeds each metric needs for a 95 %% interval of that half-width, "
                         "estimated from this study as a pilot, e.g. coverage_final=0.01,gospa_mean=2")
    st.set_defaults(func=cmd_study)

    inj = add("inject", "Change a running team's link faults or cost weights (swarmtrack inject RUN_DIR -h).")
    inj.add_argument("rest", nargs=argparse.REMAINDER, help="RUN_DIR and options (see swarmtrack inject RUN_DIR -h)")
    inj.set_defaults(func=cmd_inject)

    sv = add("sim-vehicle", "A stand-in vehicle for an agent's MAVLink port: a point-mass autopilot on UDP with its "
                            "own targets and a simulated detector (swarmtrack sim-vehicle -h).")
    sv.add_argument("rest", nargs=argparse.REMAINDER, help="options (see swarmtrack sim-vehicle -h)")
    sv.set_defaults(func=cmd_sim_vehicle)

    b = add("bench", "Benchmarks that print JSON lines: 'core' (numeric core) or 'swarm' (runtime).")
    b.add_argument("what", choices=("core", "swarm"))
    b.add_argument("rest", nargs=argparse.REMAINDER, help="options passed to the benchmark")
    b.set_defaults(func=cmd_bench)

    c = add("certs", "The fleet's TLS certificates for --secure runs and onboard use: a CA, then a "
                     "certificate and key per node (keys mode 0600; only file paths are printed).")
    cs = c.add_subparsers(dest="action", required=True)
    ci = cs.add_parser("init", help="create the fleet CA (DIR/ca.pem, DIR/ca.key; DIR mode 0700)",
                       allow_abbrev=False)
    ci.add_argument("dir", metavar="DIR")
    ci.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    ci.add_argument("--overwrite", action="store_true",
                    help="replace an existing CA (every certificate it signed stops working)")
    cis = cs.add_parser("issue", help="issue DIR/NAME.pem and DIR/NAME.key per node, signed by DIR's CA",
                        allow_abbrev=False)
    cis.add_argument("dir", metavar="DIR")
    cis.add_argument("names", nargs="+", metavar="NAME",
                     help="node names: agent ids, world, operator, recorder, launcher, router")
    cis.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    cis.add_argument("--router", action="store_true",
                     help="the router profile (serverAuth, host names) for every NAME, e.g. a peer that listens "
                          "in a secure mesh (default: the router profile for 'router' only; every other node "
                          "gets clientAuth only and cannot serve as a router)")
    cis.add_argument("--host", action="append", default=[], metavar="HOST",
                     help="another IP address or DNS name a router-profile certificate is reached by (a router "
                          "on another host; 127.0.0.1 and localhost are always in); repeatable")
    cis.add_argument("--overwrite", action="store_true", help="replace existing files of these names")
    cc = cs.add_parser("check", help="say what is wrong with nodes' files (missing, mode, expired, other CA, "
                                     "name); exit 1 if anything is", allow_abbrev=False)
    cc.add_argument("dir", metavar="DIR")
    cc.add_argument("names", nargs="+", metavar="NAME")
    cc.add_argument("--profile", choices=("router", "node"), default=None,
                    help="the profile each NAME must have (default: router for 'router', either for the others); "
                         "the profile found is printed in brackets")
    ca = cs.add_parser("acl", help="print the router's access rules and rate and size limits for a run of a "
                                   "scenario's team (a Zenoh JSON5 file for --zenoh-config)", allow_abbrev=False)
    ca.add_argument("--run", required=True, help="run id (the key prefix swarmtrack/<run>/...)")
    ca.add_argument("--scenario", help="scenario TOML file or built-in name (default: built-in 'default')")
    ca.add_argument("--agents", type=int, default=None, help="team size override")
    ca.set_defaults(targets=None, steps=None, seed=None, loss=None)
    c.set_defaults(func=cmd_certs)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["sim-vehicle"]:  # its own parser, -h included
        from experiments.fleet.sim_vehicle import main as sim_vehicle

        return sim_vehicle(argv[1:])
    args = build_parser().parse_args(argv)
    if _needs_lab(args) and (missing := missing_extra("lab")):
        print(f"swarmtrack {args.command}: needs the lab extra (not installed: {', '.join(missing)}): "
              "pip install 'swarmtrack[lab]'", file=sys.stderr)
        return 2
    return exit_code_of("swarmtrack", lambda: args.func(args))
