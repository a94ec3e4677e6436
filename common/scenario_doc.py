"""The field reference of scenario files, ``docs/scenario.md``, generated from the schema of
:mod:`common.config` (each field's unit, bounds, description and source), with the prose and
examples around it; and the command line that prints it or checks one scenario file::

    python -m common.scenario_doc --reference > docs/scenario.md
    python -m common.scenario_doc FILE
"""

from __future__ import annotations

import sys
from dataclasses import MISSING
from typing import Any

from common.config import (AGENT_BYTES_PER_CELL, Scenario, exit_code_of, join_path, load_scenario, schema_fields,
                           toml_shape)

_INTRO = """\
# Scenario files

<!-- Generated from the schema in common/config.py by
     `python -m common.scenario_doc --reference > docs/scenario.md`; do not edit by hand
     (tests/test_config.py fails when this file and the schema differ). -->

A scenario is a TOML file; every field has a default, so a file states only what it
changes (an empty file is the default scenario). `swarmtrack run --scenario FILE` (or a
built-in name from `experiments/scenarios/`) reads it; command-line options such as
`--agents` and `--loss` override it, and the run folder's `scenario.toml` is the resolved
result. A bad file stops the run before anything starts, with one line naming the file,
the field (`comm.changes[1].loss`: `[i]` is the i-th of an array of tables) and the value,
and a "did you mean" for a misspelt field:

    default.toml: agents.cout: unknown field (got 4); did you mean 'count'?

The column "default from" says where each default comes from: the thesis (A. Hackbarth,
2009) with its section and MATLAB file (`x = 10` is main.m's scaling factor), or `ours`
with the reason. `docs/internals.md` lists where the build departs from the thesis.

Features beyond the plain tables, each shown below with an example: agents started at
given positions (`start = "list"` with `start_positions_m`), a camera without target
identities, with missed detections and false alarms (`[agents.camera]`), a proximity sense that
reports the other vehicles near each agent (`[agents.proximity]`), scripted targets
(`[[targets.routes]]`), static targets and targets that appear and leave
(`[[targets.schedule]]`), the target filters and the association of detections without
identities (`[tracking]`), the cost weights (`[weights]`),
per-link losses and scheduled changes (`[comm]` `links`, `[[comm.changes]]`), link models
(bursty loss, delay, range, bandwidth, partitions: `[comm.burst]` and below), scheduled
process crashes and restarts (`[[crashes]]`) and no-fly zones as rectangles or polygons
(`[[no_fly_zones]]`).

Space is checked before anything starts, too: a zone polygon needs 3 distinct corners not
all on one line; a zone must overlap the agents' region; the zones must leave at least one
cell of it free; a
listed start must lie inside the region and outside every zone (unless
`agents.allow_start_in_zone = true`); random starts need room for the team at
`safety.separation_m` (see `[agents]`). Scripted target routes may cross zones: zones bind
the agents only.

    lab.toml: agents.start_positions_m[1]: is inside no-fly zone 'airfield' (got [600.0, 1300.0]); set agents.allow_start_in_zone = true to start there on purpose

So are the team and the machine: every agent id in a link pattern (`comm.links`, the
overrides' `link`, the changes'), a partition or a crash must be one of the team's, and a
crash step one of the run's (after `--agents` and `--steps` on the command line: the resolved
scenario is checked, not the file). The maps of the agents' region must fit in this
machine's available memory (MemAvailable): about {per_cell} bytes per cell for one agent when a
file is read, times the team size when a run starts (every agent on one machine):

    big.toml: regions[0].grid: the maps of one agent on 100000 x 100000 cells need about {need} bytes ({need_gib:.1f} GiB; {per_cell} bytes per cell and agent), more than the 24429268992 bytes (22.8 GiB) this machine has available (MemAvailable) (got [100000, 100000]); make the grid coarser
""".format(per_cell=AGENT_BYTES_PER_CELL, need=10 ** 10 * AGENT_BYTES_PER_CELL,
           need_gib=10 ** 10 * AGENT_BYTES_PER_CELL / 2 ** 30)

# Examples per table (each is a whole scenario file; the tests load every one of them).
_EXAMPLES = {
    "run": '[run]\nname = "study"\nsteps = 300\nseed = 7\n',
    "regions": '[[regions]]\nname = "main"\ncenter_m = [0.0, 1000.0]\nsize_m = [2400.0, 1500.0]\n'
               'grid = [160, 100]\n',
    "no_fly_zones": '[[no_fly_zones]]\nname = "airfield"\nkind = "rect"\ncenter_m = [600.0, 1300.0]\n'
                    'size_m = [240.0, 180.0]\n\n[[no_fly_zones]]\nkind = "polygon"\n'
                    'vertices_m = [[-900.0, 400.0], [-700.0, 400.0], [-800.0, 600.0]]\n',
    "agents": '[agents]\ncount = 2\nstart = "list"\nstart_positions_m = [[-500.0, 800.0], [500.0, 800.0]]\n',
    "agents.camera": '[agents.camera]                     # a real detector: no ids, misses and false alarms\n'
                     'identities = false\ndetection_probability = 0.9\ndetection_probability_edge = 0.7\n'
                     'false_alarms_per_footprint = 1.0\n',
    "agents.proximity": '[agents.proximity]                  # ADS-B In: every vehicle within 800 m, 1 in 10 lost\n'
                        'enabled = true\nrange_m = 800.0\nposition_sigma_m = 5.0\ndrop_probability = 0.1\n',
    "safety": '[safety]\nseparation_m = 50.0\n',
    "targets": '[targets]\ncount = 2\nmode = "scripted"\n\n[[targets.routes]]\n'
               'waypoints_m = [[-800.0, 500.0], [800.0, 500.0]]\nspeed_mps = 10.0\n\n'
               '[[targets.routes]]\nwaypoints_m = [[0.0, 400.0], [0.0, 1600.0], [600.0, 1600.0]]\n'
               'loop = false\n',
    "targets.schedule": '[targets]\ncount = 3\nmax_speed_mps = [0.0, 10.0]         # target 0 and 2 static\n\n'
                        '[[targets.schedule]]                # target 1 from step 40 to step 149\n'
                        'target = 1\nappear_step = 40\nleave_step = 150\n',
    "tracking": '[tracking]\naccel_sigma_mps2 = 0.1\ndrop_position_sigma_m = 300.0\n'
                'associator = "jpda"                 # used when agents.camera.identities = false\n'
                'filter = "imm"\nimm_accel_sigma_mps2 = [0.1, 3.0]\n',
    "weights": '[weights]\ntarget_attraction = 8.0\nregion_exploration = 0.5\n',
    "comm": '[comm]\nloss = 0.1                          # every link\n'
            'links = { "uav_0>*" = 1.0 }         # nothing uav_0 sends arrives\n\n'
            '[[comm.changes]]                    # from step 100 on\nstep = 100\n'
            'links = { "*>uav_2" = 1.0 }\n\n[[comm.changes]]\nstep = 150\nloss = 0.0\n'
            'delay = { steps = 2 }                # and every share from then on 2 steps late\n',
    "comm.burst": '[comm.burst]                        # Gilbert-Elliott: 20 % lost, in bursts of 5 steps\n'
                  'mean_loss = 0.2\nburst_steps = 5.0\n',
    "comm.range": '[comm.range]\nd50_m = 800.0\nwidth_m = 100.0\ncutoff_m = 1200.0\n',
    "comm.overrides": '[[comm.overrides]]                  # uav_0 hears everyone late\nlink = "*>uav_0"\n'
                      'delay = { steps = 3, jitter_steps = 2 }\nbandwidth = { bytes_per_step = 20000 }\n',
    "comm.partitions": '[[comm.partitions]]                 # two halves from step 40, healed at 80\n'
                       'groups = [["uav_0", "uav_1"], ["uav_2", "uav_3"]]\nfrom_step = 40\nto_step = 80\n',
    "crashes": '[[crashes]]                         # SIGKILL uav_1\'s process at step 50\n'
               'agent = "uav_1"\nstep = 50\nrestart_step = 80                   # and start a new one at 80\n',
}


def _type_text(tp: Any, meta: dict) -> str:
    kind, detail = toml_shape(tp)
    if kind == "optional":
        return _type_text(detail, meta)
    names = {bool: "boolean", int: "integer", float: "float", str: "string"}
    return {"scalar": lambda: names.get(detail, "?"),
            "vector": lambda: "[" + ", ".join(names[a] for a in detail) + "]",
            "numbers": lambda: "float or [float, ...]",
            "points": lambda: "[[x, y], ...]",
            "links": lambda: 'table "sender>receiver" = float',
            "groups": lambda: "[[string, ...], ...]",
            "table": lambda: "table", "tables": lambda: "array of tables"}[kind]()


def _toml_text(v: Any, kind: str = "") -> str:
    if kind == "links":
        return "{ " + ", ".join(f'"{k}" = {x!r}' for k, x in v) + " }" if v else "{}"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_text(e) for e in v) + "]"
    return repr(v)


def _allowed_text(meta: dict) -> str:
    if "choices" in meta:
        return ", ".join(f"`{c}`" for c in meta["choices"])
    parts = [f"{op} {meta[k]}" for k, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")) if k in meta]
    if "min_len" in meta:
        parts.append(f"at least {meta['min_len']} [x, y]")
    return ", ".join(parts)


def _sections(cls: type, path: str, array: bool) -> list[tuple[str, bool, type, list]]:
    """``(toml path, is array of tables, class, [(key, field, type)])`` for ``cls`` and below."""
    own: dict[str, list] = {}
    below: list = []
    for f, tp in schema_fields(cls):
        kind, detail = toml_shape(tp)
        if kind == "table":
            below += _sections(detail, join_path(path, f.name), False)
        elif kind == "tables":
            below += _sections(f.metadata.get("form") or detail, join_path(path, f.name), True)
        else:
            own.setdefault(f.metadata.get("table") or "", []).append((f.name, f, tp))
    out = [(join_path(path, t) if t else path, array, cls, rows) for t, rows in own.items()]
    return out + below


def reference_markdown() -> str:
    """The field reference of scenario files (``docs/scenario.md``), generated from the schema."""
    lines = [_INTRO]
    for path, array, cls, rows in _sections(Scenario, "", False):
        lines.append(f"## `{'[[' if array else '['}{path}{']]' if array else ']'}`\n")
        intro = "Top-level settings of the run." if cls is Scenario else " ".join(
            (cls.__doc__ or "").split())
        lines.append(intro + ("" if not array else " An array of tables: repeat the header once per entry.")
                     + "\n")
        lines.append("| field | type | unit | default | allowed | description | default from |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- |")
        for key, f, tp in rows:
            m = f.metadata
            if "default_doc" in m:
                default = m["default_doc"]
            elif f.default is MISSING:
                default = "(required)"
            else:
                default = f"`{_toml_text(f.default, toml_shape(tp)[0])}`"
            cells = [f"`{key}`", _type_text(tp, m), m["unit"], default, _allowed_text(m), m["doc"], m["src"]]
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        if path in _EXAMPLES:
            lines.append(f"\n```toml\n{_EXAMPLES[path]}```")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m common.scenario_doc", allow_abbrev=False,
                                description="Scenario files: check one, or print the field reference.")
    p.add_argument("--reference", action="store_true", help="print docs/scenario.md (Markdown)")
    p.add_argument("file", nargs="?", help="a scenario file to check")
    args = p.parse_args(argv)
    if args.reference:
        sys.stdout.write(reference_markdown())
        return 0
    if not args.file:
        p.error("give --reference or a scenario file")

    def check() -> int:
        sc = load_scenario(args.file)
        print(f"{args.file}: ok ({sc.agents.count} agents, {sc.targets.count} targets, {sc.steps} steps)")
        return 0

    return exit_code_of("python -m common.scenario_doc", check)


if __name__ == "__main__":
    sys.exit(main())
