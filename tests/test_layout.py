"""The dependency rules of docs/architecture.md ("Layering"), read from the source's imports; and no
measured timings in the packages' docstrings and comments (they live in docs/benchmarks.md)."""

from __future__ import annotations

import ast
import io
import importlib.metadata
import re
import sys
import tokenize
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "agent", "world", "experiments")
FORBIDDEN = {
    "common": {"agent", "world", "experiments"},
    "agent": {"world", "experiments"},
    "world": {"agent", "experiments"},
    "experiments": {"agent", "world"},
}
PURE_CORE = ["common/motion.py", "common/grid.py", "common/rng.py", "agent/knowledge.py",
             "agent/tracking/kalman.py", "agent/tracking/association.py", "agent/tracking/tracker.py", "agent/control/controller.py",
             "agent/control/route.py", "agent/control/safety.py", "agent/core.py",
             "agent/receive.py", "agent/step.py", "world/camera.py", "world/truth.py", "world/core.py"]
IMPURE = {"zenoh", "msgpack", "msgspec", "time", "threading", "asyncio", "datetime", "multiprocessing", "socket"}
# The one exception to "experiments reaches agent and world as processes": lab modules that
# drive the pure cores in-process (the core benchmark, the in-process twin) may import the
# pure-core modules of agent and world, and nothing else of them (never the nodes).
# the vehicle stand-in simulates its targets and camera with the world's pure functions, as the twin does
IN_PROCESS = {"experiments/bench/core.py", "experiments/run/twin.py", "experiments/fleet/sim_vehicle.py"}
IN_PROCESS_MAY_IMPORT = {"agent.core", "agent.receive", "agent.step", "agent.knowledge", "agent.tracking.kalman", "agent.control.controller",
                         "agent.control.route", "agent.control.safety", "world.core", "world.truth", "world.camera"}
# what an onboard install of the agent must not need
LAB = {"experiments", "matplotlib", "tqdm", "threadpoolctl", "cryptography", "PIL", "filterpy", "pytest", "hypothesis"}


def imported_modules(source: str) -> set[str]:
    """Top-level names of every module a source file imports (absolute imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def imported_targets(source: str, packages: set[str]) -> set[str]:
    """Dotted modules of ``packages`` a source imports: ``import agent.core`` and
    ``from agent.core import x`` give ``agent.core``; ``from agent import core`` gives
    ``agent.core``, as does ``from agent.control import safety`` give ``agent.control.safety``;
    ``import agent`` gives ``agent``."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] in packages)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] not in packages:
                continue
            for a in node.names:
                # ``from agent.control import safety`` names the module agent.control.safety
                sub = f"{node.module}.{a.name}"
                is_module = (ROOT / (sub.replace(".", "/") + ".py")).exists() or (ROOT / sub.replace(".", "/")).is_dir()
                out.add(sub if node.module in packages or is_module else node.module)
    return out


def opens_zenoh_session(source: str) -> bool:
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "open"
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "zenoh"):
            return True
    return False


def sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def test_checker_sees_imports_of_every_form():
    src = "import agent.core\nfrom world import camera\nfrom . import sibling\nimport numpy as np\n"
    assert imported_modules(src) == {"agent", "world", "numpy"}
    src2 = src + "from agent.node import main\nimport world.node as wn\nfrom common import codec\n"
    assert imported_targets(src2, {"agent", "world"}) == {"agent.core", "world.camera", "agent.node", "world.node"}
    assert opens_zenoh_session("import zenoh\ns = zenoh.open(c)\n")
    assert not opens_zenoh_session("import zenoh\nc = zenoh.Config()\n")


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_follow_the_layering(package):
    files = sources(package)
    assert files, f"no sources in {package}"
    for path in files:
        rel = path.relative_to(ROOT).as_posix()
        if rel in IN_PROCESS:
            continue  # test_in_process_lab_modules_import_only_the_pure_cores
        bad = imported_modules(path.read_text()) & FORBIDDEN[package]
        assert not bad, f"{rel} imports {sorted(bad)}"


def test_in_process_lab_modules_import_only_the_pure_cores():
    present = [rel for rel in sorted(IN_PROCESS) if (ROOT / rel).exists()]
    assert "experiments/bench/core.py" in present
    for rel in present:
        reached = imported_targets((ROOT / rel).read_text(), {"agent", "world"})
        bad = {m for m in reached if m not in IN_PROCESS_MAY_IMPORT}
        assert not bad, f"{rel} imports {sorted(bad)} (allowed of agent and world: {sorted(IN_PROCESS_MAY_IMPORT)})"
        assert reached, f"{rel} is listed as driving the pure cores but imports none of them"


def test_the_agent_package_needs_nothing_of_the_lab():
    assert not (ROOT / "agent" / "bench.py").exists(), "benchmarks belong in experiments/"
    for path in sources("agent"):
        bad = imported_modules(path.read_text()) & LAB
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: an onboard install has no lab packages"


def test_the_world_package_needs_nothing_of_the_lab():
    for path in sources("world"):
        bad = imported_modules(path.read_text()) & LAB
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: an onboard install has no lab packages"


def reached_from(entry: str) -> set[str]:
    """Files of ours (``common``, ``agent``, ``world``) that ``entry`` imports, directly or not,
    counting imports inside functions too."""
    ours = {"common", "agent", "world"}
    seen: set[str] = set()
    todo = [entry]
    while todo:
        rel = todo.pop()
        if rel in seen:
            continue
        seen.add(rel)
        for module in imported_targets((ROOT / rel).read_text(), ours):
            parts = module.split(".")
            for candidate in ("/".join(parts) + ".py", "/".join(parts) + "/__init__.py",
                              "/".join(parts[:-1]) + ".py", "/".join(parts[:-1]) + "/__init__.py"):
                if candidate and (ROOT / candidate).is_file():
                    todo.append(candidate)
                    break
            else:
                raise AssertionError(f"{rel} imports {module}, which is no file of ours")
    return seen


def _dist_name(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def third_party_of(entry: str) -> set[str]:
    """Top-level modules beyond the standard library and ours that ``entry`` reaches."""
    found: set[str] = set()
    for rel in reached_from(entry):
        found |= imported_modules((ROOT / rel).read_text()) - set(sys.stdlib_module_names) - set(PACKAGES)
    return found


def distributions_of(modules: set[str]) -> set[str]:
    by_module = importlib.metadata.packages_distributions()
    return {_dist_name(d) for module in modules for d in by_module.get(module, [module])}


RUNTIME = {_dist_name(re.match(r"[A-Za-z0-9._-]+", r).group(0))
           for r in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]}


@pytest.mark.parametrize("entry", ["agent/__main__.py", "world/__main__.py"])
def test_what_the_agent_and_the_world_import_is_in_the_runtime_dependencies(entry):
    """``pip install swarmtrack`` (no extras) installs ``[project] dependencies``: what
    ``python -m agent`` and ``python -m world`` import beyond the standard library and ours
    must be among them, and nothing of the lab."""
    assert f"{entry.split('/')[0]}/node.py" in reached_from(entry)
    third = third_party_of(entry)
    assert "zenoh" in third and not third & LAB, f"{entry} reaches {sorted(third & LAB)}"
    undeclared = {m for m in third if not distributions_of({m}) & RUNTIME}
    assert not undeclared, f"{entry} imports {sorted(undeclared)}, not in pyproject's dependencies {sorted(RUNTIME)}"


def test_the_runtime_dependencies_are_no_more_than_the_agent_and_the_world_import():
    imported = distributions_of(third_party_of("agent/__main__.py") | third_party_of("world/__main__.py"))
    assert RUNTIME <= imported, f"declared but imported by neither: {sorted(RUNTIME - imported)}"


@pytest.mark.parametrize("rel", PURE_CORE)
def test_numeric_core_is_pure(rel):
    path = ROOT / rel
    assert path.exists(), rel
    bad = imported_modules(path.read_text()) & IMPURE
    assert not bad, f"{rel} imports {sorted(bad)}"


def test_only_the_codec_imports_msgpack_or_msgspec_and_only_the_session_module_opens_sessions():
    # the one codec module (rule 4): the recording file and the small dict payloads go through it too
    assert {"msgpack", "msgspec"} <= imported_modules((ROOT / "common" / "codec.py").read_text())
    for package in PACKAGES:
        for path in sources(package):
            rel = path.relative_to(ROOT).as_posix()
            text = path.read_text()
            if rel != "common/codec.py":
                assert not {"msgpack", "msgspec"} & imported_modules(text), rel
            if rel != "common/session.py":
                assert not opens_zenoh_session(text), rel


def test_no_command_line_option_can_be_abbreviated():
    """``--step`` must never be taken as ``--steps``: every parser sets ``allow_abbrev=False``
    (sub-parsers too: ``add_parser`` passes it on only when given)."""
    def no_abbrev(call: ast.Call) -> bool:
        return any(k.arg == "allow_abbrev" and isinstance(k.value, ast.Constant) and k.value.value is False
                   for k in call.keywords)

    found = 0
    for package in PACKAGES:
        for path in sources(package):
            for node in ast.walk(ast.parse(path.read_text())):
                if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                        and node.func.attr in ("ArgumentParser", "add_parser")):
                    found += 1
                    assert no_abbrev(node), f"{path.relative_to(ROOT)}:{node.lineno} lets options be abbreviated"
    assert found >= 8


def module_name(path: Path) -> str:
    """``experiments/cli.py`` -> ``experiments.cli``; a package's ``__init__.py`` -> the package."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, modules: set[str]) -> set[str]:
    """Which of ``modules`` (dotted names) a source imports, at module level or inside a
    function: ``import a.b``, ``from a.b import x`` and ``from a import b`` (``b`` a module)
    give ``a.b``; ``from a import x`` (``x`` no module) gives the package ``a``."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in modules)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in modules:
            subs = {f"{node.module}.{a.name}" for a in node.names} & modules
            out |= subs
            if len(subs) < len(node.names):
                out.add(node.module)
    return out


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle ``[a, b, ..., a]`` per strongly connected component of more than one module
    (or a module that imports itself)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    cycles = []
    for comp in components:
        # walk inside the component from its first module until a module repeats
        path = [min(comp)]
        while True:
            nxt = min(w for w in graph[path[-1]] if w in comp)
            if nxt in path:
                cycles.append(path[path.index(nxt):] + [nxt])
                break
            path.append(nxt)
    return cycles


def package_graph(package: str) -> dict[str, set[str]]:
    files = {module_name(p): p for p in sources(package)}
    return {m: imports_of(p.read_text(), set(files)) - {m} for m, p in files.items()}


def test_the_cycle_finder_sees_cycles_through_function_level_imports():
    modules = {"experiments", "experiments.cli", "experiments.study", "experiments.sweep"}
    assert imports_of("def f():\n    from experiments.cli import X\n", modules) == {"experiments.cli"}
    assert imports_of("from experiments import sweep, BUILTIN\n", modules) == {"experiments.sweep", "experiments"}
    graph = {"experiments.cli": {"experiments.study"}, "experiments.study": {"experiments.sweep"},
             "experiments.sweep": {"experiments.cli", "experiments"}, "experiments": set()}
    assert import_cycles(graph) == [["experiments.cli", "experiments.study", "experiments.sweep", "experiments.cli"]]
    assert import_cycles({**graph, "experiments.sweep": {"experiments"}}) == []


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycles_among_a_packages_modules(package):
    """A cycle (``experiments.cli -> study -> sweep -> cli``) makes each module's meaning depend on
    the import order; what two modules both need belongs to the module that owns it. Imports
    inside functions count: they close the same circle, only later."""
    graph = package_graph(package)
    assert len(graph) > 1
    cycles = import_cycles(graph)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def private_imports(source: str, packages: set[str]) -> list[tuple[str, str]]:
    """``(module, name)`` of every private name (``_x``, not dunder) a source takes from a
    module of ``packages``: ``from m import _x`` and ``m._x`` on a module imported as ``m``
    (``import a.b as m``, ``from a import b``)."""
    tree = ast.parse(source)
    aliases: dict[str, str] = {}
    out: list[tuple[str, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.split(".")[0] in packages:
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    out.append((node.module, a.name))
                else:
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in packages:
                    if a.asname:
                        aliases[a.asname] = a.name
                    else:
                        aliases[a.name.split(".")[0]] = a.name.split(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            chain, base = [], node.value
            while isinstance(base, ast.Attribute):
                chain.append(base.attr)
                base = base.value
            if isinstance(base, ast.Name) and base.id in aliases:
                out.append((".".join([aliases[base.id], *reversed(chain)]), node.attr))
    return out


def test_the_private_import_check_sees_each_form():
    src = ("from agent.core import _peer_list, core_step\nimport agent.knowledge as kn\nfrom world import truth\n"
           "import common.codec\nx = kn._flush\ny = truth._route_points\nz = common.codec._TRIU\n"
           "w = truth.__name__\nv = other._private\n")
    assert sorted(private_imports(src, set(PACKAGES))) == [
        ("agent.core", "_peer_list"), ("agent.knowledge", "_flush"), ("common.codec", "_TRIU"),
        ("world.truth", "_route_points")]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_takes_a_private_name_from_another_package(package):
    """Within a package its modules may share private helpers; across packages (the lab and the
    agent's core, the agent and common) only the public API is used, so a private name can be
    renamed or removed with a look at its own package only."""
    bad = sorted({f"{path.relative_to(ROOT)}: {m}.{n}" for path in sources(package)
                  for m, n in private_imports(path.read_text(), set(PACKAGES)) if m.split(".")[0] != package})
    assert not bad, "private names of another package: " + ", ".join(bad)


def reference_switches(source: str) -> list[str]:
    """What in a source keeps a second implementation beside the fast one: a parameter named
    ``reference`` or ``naive`` (any kind: positional, keyword-only, ``*``/``**``) and a
    function or method whose name ends in ``_naive``, each as ``line: name``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            params = [*a.posonlyargs, *a.args, *a.kwonlyargs, *(x for x in (a.vararg, a.kwarg) if x)]
            out += [f"{node.lineno}: parameter {x.arg}" for x in params if x.arg in ("reference", "naive")]
            if not isinstance(node, ast.Lambda) and node.name.endswith("_naive"):
                out.append(f"{node.lineno}: function {node.name}")
    return out


def test_the_switch_check_sees_each_form():
    src = ("def plan(grid, *, reference=False):\n    pass\n"
           "def advance_naive(kmap):\n    pass\n"
           "class A:\n    async def go(self, naive, /):\n        f = lambda reference: 0\n"
           "def run(grid, naive_ms=0.0, referenced=True):\n    pass\n")
    assert reference_switches(src) == ["1: parameter reference", "3: function advance_naive",
                                       "6: parameter naive", "7: parameter reference"]


@pytest.mark.parametrize("package", PACKAGES)
def test_the_packages_ship_one_implementation_of_each_computation(package):
    """The fast path alone: reference implementations live in ``tests/reference/``, where the
    equivalence tests compare the packages with them, and no production signature selects one."""
    bad = []
    for path in sources(package):
        rel = path.relative_to(ROOT).as_posix()
        bad += [f"{rel}:{f}" for f in reference_switches(path.read_text())]
    assert not bad, "reference switches or second implementations in the packages:\n" + "\n".join(bad)


# A measured timing: a number with a unit of time, memory or rate ("0.5 s", "~0.1-0.3 s",
# "3.4 vs 15 ms", "253 -> 536 rounds/s", "25 MiB"), or a measured factor ("4x faster",
# "about three times slower"), in a docstring or comment of the packages.
_FIGURE = re.compile(r"(?<![\w.])~?\d[\d,]*(?:\.\d+)?(?:\s?-\s?\d+(?:\.\d+)?)?"
                     r"(?:\s?(?:ms|us|µs|KiB|MiB|GiB|kB|KB|MB|GB|steps/s|rounds/s|GFLOP/s)|\ss)(?![\w/^])")
_FACTOR = re.compile(r"\b(?:\d+(?:\.\d+)?x|(?:\d+|two|three|four|five|six|seven|eight|nine|ten)\s+times)"
                     r"\s+(?:faster|slower|cheaper|dearer)\b", re.IGNORECASE)
# Figures that are parameters, not measurements: (file, the phrase that holds the figure) -> what it is.
PARAMETER_FIGURES = {
    ("common/codec.py", "fit in 2 KiB"): "the size a share's tracks must fit in",
    ("common/session.py", "``transport/link/tx/lease`` 1000 ms"): "our link lease",
    ("common/session.py", "(Zenoh: 10 s)"): "Zenoh's default link lease",
    ("common/session.py", "(or Zenoh's 10 s)"): "Zenoh's default link lease",
    ("common/session.py", "16 MiB pool per session"): "Zenoh's shared-memory pool",
    ("common/session.py", "over 3 KiB"): "Zenoh's shared-memory message threshold",
    ("common/session.py", "Zenoh's 500 ms"): "Zenoh's scouting/delay",
    ("common/session.py", "scouting/delay (500 ms)"): "Zenoh's scouting/delay",
    ("agent/ports/vehicle.py", "dt up to 6 s"): "the step length the report queue is sized for",
    ("experiments/fleet/check_wheels.py", "some 70 MB"): "what the check downloads, the same on every machine",
    ("experiments/run/launcher.py", "Zenoh's 10 s link lease"): "the lockstep link lease",
    ("experiments/run/launcher.py", "common.session's 1 s"): "the realtime link lease",
    ("experiments/run/launcher.py", "lets 1 s leases"): "the realtime link lease",
    ("experiments/fleet/sim_vehicle.py", "(0.5 s, ``--setpoint-timeout-s``)"): "SETPOINT_TIMEOUT_S",
    ("experiments/fleet/sim_vehicle.py", "after a stall (1 s)"): "MAX_CATCH_UP_TICKS at the stand-in's tick rate",
    ("experiments/run/study.py", "(5 s + 5 s)"): "the launcher's and the nodes' grace times",
}


def docs_and_comments(source: str) -> list[tuple[int, str]]:
    """``(first line, text)`` of every module, class or function docstring and every block of
    comments on consecutive lines, each on one line (whitespace runs as one space), so that a
    figure broken over two lines is still one."""
    out: list[tuple[int, str]] = []
    last = -2
    for t in tokenize.generate_tokens(io.StringIO(source).readline):
        if t.type == tokenize.COMMENT:
            text = t.string.lstrip("#").strip()
            if t.start[0] == last + 1 and out:
                out[-1] = (out[-1][0], f"{out[-1][1]} {text}")
            else:
                out.append((t.start[0], text))
            last = t.start[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = node.body[0] if node.body else None
            if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str):
                out.append((doc.lineno, " ".join(doc.value.value.split())))
    return sorted(out)


def measured_figures(text: str, rel: str = "") -> list[str]:
    """The measured timings in one line of text; a figure inside one of ``rel``'s listed
    phrases (:data:`PARAMETER_FIGURES`) is left out."""
    allowed = []
    for (path, phrase) in PARAMETER_FIGURES:
        start = text.find(phrase) if path == rel else -1
        while start >= 0:
            allowed.append((start, start + len(phrase)))
            start = text.find(phrase, start + 1)
    found = [*_FIGURE.finditer(text), *_FACTOR.finditer(text)]
    return [m.group(0).lstrip("~") for m in found
            if not any(a <= m.start() and m.end() <= b for a, b in allowed)]


# lines the packages' docstrings and comments carried before their figures moved to docs/benchmarks.md
_OLD_LINES = [
    ("common/session.py", "agents: 6.9 steps/s either way), cost every process 16 MiB of RAM, made every agent map"),
    ("common/session.py", "every peer's pool (1.4 GiB of shared RSS per agent with 100 agents and 100 targets) and"),
    ("common/session.py", "``scouting/delay`` (there is nobody for it to wait for: open 0.5 s -> 0.003 s)."),
    ("common/session.py", "# only listens has none to find (measured: open 0.504 s -> 0.003 s)"),
    ("common/lifecycle.py", "them still closing 15 s later, until its link lease ran out). After ``STOP_GRACE_S`` the"),
    ("common/codec.py", "# inverts it: seen with mutated payloads) is refused; 3x cheaper than eigenvalues"),
    ("common/records.py", "``object.__setattr__``, about three times slower than filling the instance dict"),
    ("agent/tracking/association.py", "(a step does not import ``scipy.stats``: 25 MiB per agent process, and a stall at first"),
    ("agent/control/controller.py", "# and at N=100 doubling held 1.3 MiB more than the ~1,400 columns ever used"),
    ("agent/control/controller.py", "bound) on Python floats: equal to it up to rounding, about ten times faster than its"),
    ("agent/control/controller.py", "# stays clear of exp's range edge (near -708 numpy's vector exp takes a ~15x slower path)."),
    ("agent/knowledge.py", "masked store (4x slower on a 1600 x 1000 map where a third of the cells are below)."),
    ("agent/knowledge.py", "SHA-1 rather than blake2b: 4x faster here on a 1600 x 1000 map (3.4 vs 15 ms), and the"),
    ("agent/knowledge.py", "# of rows is 4x faster than one reduceat over the map (the sums agree to float64 rounding,"),
    ("agent/control/safety.py", "floats (the usual step: about 10 us instead of the array path's 150); and that polyline"),
    ("experiments/bench/core.py", "threads and the planner's matrix product becomes erratic (0.7 ms -> 15-65 ms measured at"),
    ("experiments/run/forkserver.py", "Measured here: ~0.5 s of CPU per process for the imports, ~0.03 s for a fork."),
    ("experiments/run/launcher.py", "children with it); the imports (~0.5 s of CPU per process) are paid once instead of N + 1"),
    ("experiments/run/launcher.py", "# The world waits this long for the whole team to come alive: a process takes ~1 s of CPU to"),
    ("experiments/run/launcher.py", "# start (imports, session), so N=100 on 2 cores needs ~100 s"),
    ("experiments/run/launcher.py", "# ~1 s of CPU to start; a stand-in that starts later steps the missed steps silently)"),
    ("experiments/run/launcher.py", "# are ready (session, MAVLink link, token) ~0.1-0.3 s after the fork on this machine"),
    ("experiments/run/launcher.py", "# and so would Zenoh's default runtime pools (measured: 8-process all-to-all 253 -> 536 rounds/s)"),
    ("experiments/run/launcher.py", "Import what the run's end needs (the metrics, and matplotlib for the plots: ~0.3-1 s of"),
    ("experiments/analysis/metrics.py", "scipy.stats (0.6 s of every run's summary)."),
    ("agent/core.py", "multi-threaded BLAS then waits for descheduled threads: measured 0.7 ms -> 15-65 ms)."),
    ("agent/node.py", "77 MiB RSS per agent, these alone 67 MiB)."),
]


@pytest.mark.parametrize("rel, line", _OLD_LINES)
def test_the_timing_check_sees_the_figures_that_moved_to_the_benchmark_page(rel, line):
    assert measured_figures(line, rel), f"{rel}: {line}"


def test_the_timing_check_sees_a_figure_broken_over_two_lines():
    src = ('"""Sets each field, about three\n   times slower than the dict."""\n'
           "# a process takes ~1 s of CPU to\n# start\n\nx = 1  # 0.5\n\n# s\n")
    assert [measured_figures(t) for _, t in docs_and_comments(src)] == [["three times slower"], ["1 s"], [], []]


def test_the_timing_check_leaves_parameters_units_and_shapes_alone():
    assert not measured_figures("``transport/link/tx/lease`` 1000 ms, so a frozen process is noticed",
                                "common/session.py")
    assert measured_figures("``transport/link/tx/lease`` 1000 ms", "common/lifecycle.py") == ["1000 ms"]
    assert measured_figures("common.session's 1 s; a process takes ~1 s of CPU", "experiments/run/launcher.py") == ["1 s"]
    for text in ("velocity (m/s), acceleration (m/s^2)", "shape (n, 4)", "``dt_s`` seconds", "1e-6 after 30 steps",
                 "several times faster", "uav_1s", "steps 0-5", "x 100s of cells", "a 10 Hz detector", "2.5 km"):
        assert not measured_figures(text), text


def test_every_listed_exception_still_matches_its_file():
    """An exception that matches nothing is dead: remove it."""
    for rel, phrase in PARAMETER_FIGURES:
        texts = [t for _, t in docs_and_comments((ROOT / rel).read_text())]
        assert any(phrase in t for t in texts), f"{rel} no longer has {phrase!r} in a docstring or comment"
        assert _FIGURE.search(phrase) or _FACTOR.search(phrase), f"{phrase!r} holds no figure"


def test_no_docstring_or_comment_carries_a_measured_timing():
    """Measured timings go stale where nobody reruns them: they live in docs/benchmarks.md, with
    what they measure and their source; the code says what it does and why."""
    assert (ROOT / "docs" / "benchmarks.md").is_file()
    bad = [f"{path.relative_to(ROOT)}:{n}: {figures}" for package in PACKAGES for path in sources(package)
           for n, text in docs_and_comments(path.read_text())
           if (figures := measured_figures(text, path.relative_to(ROOT).as_posix()))]
    assert not bad, "measured timings (move them to docs/benchmarks.md):\n" + "\n".join(bad)
