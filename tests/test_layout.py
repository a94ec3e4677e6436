"""The dependency rules of docs/architecture.md ("Layering"), read from the source's imports."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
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
             "agent/tracking.py", "agent/association.py", "agent/tracker.py", "agent/controller.py",
             "agent/route.py", "agent/safety.py", "agent/core.py",
             "agent/receive.py", "agent/step.py", "world/camera.py", "world/truth.py", "world/core.py"]
IMPURE = {"zenoh", "msgpack", "msgspec", "time", "threading", "asyncio", "datetime", "multiprocessing", "socket"}
# The one exception to "experiments reaches agent and world as processes": lab modules that
# drive the pure cores in-process (the core benchmark, the in-process twin) may import the
# pure-core modules of agent and world, and nothing else of them (never the nodes).
# the vehicle stand-in simulates its targets and camera with the world's pure functions, as the twin does
IN_PROCESS = {"experiments/bench_core.py", "experiments/twin.py", "experiments/sim_vehicle.py"}
IN_PROCESS_MAY_IMPORT = {"agent.core", "agent.receive", "agent.step", "agent.knowledge", "agent.tracking", "agent.controller",
                         "agent.route", "agent.safety", "world.core", "world.truth", "world.camera"}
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
    ``agent.core``; ``import agent`` gives ``agent``."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] in packages)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] not in packages:
                continue
            if node.module in packages:
                out.update(f"{node.module}.{a.name}" for a in node.names)
            else:
                out.add(node.module)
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
    assert "experiments/bench_core.py" in present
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
