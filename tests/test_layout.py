"""The dependency rules of DESIGN.md, read from the source's imports."""

from __future__ import annotations

import ast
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
             "agent/tracking.py", "agent/controller.py", "agent/core.py", "world/camera.py", "world/truth.py"]
IMPURE = {"zenoh", "msgpack", "time", "threading", "asyncio", "datetime", "multiprocessing", "socket"}


def imported_modules(source: str) -> set[str]:
    """Top-level names of every module a source file imports (absolute imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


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
    assert opens_zenoh_session("import zenoh\ns = zenoh.open(c)\n")
    assert not opens_zenoh_session("import zenoh\nc = zenoh.Config()\n")


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_follow_the_layering(package):
    files = sources(package)
    assert files, f"no sources in {package}"
    for path in files:
        bad = imported_modules(path.read_text()) & FORBIDDEN[package]
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("rel", PURE_CORE)
def test_numeric_core_is_pure(rel):
    path = ROOT / rel
    assert path.exists(), rel
    bad = imported_modules(path.read_text()) & IMPURE
    assert not bad, f"{rel} imports {sorted(bad)}"


def test_only_the_codec_imports_msgpack_and_only_the_session_module_opens_sessions():
    for package in PACKAGES:
        for path in sources(package):
            rel = path.relative_to(ROOT).as_posix()
            text = path.read_text()
            if rel != "common/codec.py":
                assert "msgpack" not in imported_modules(text), rel
            if rel != "common/session.py":
                assert not opens_zenoh_session(text), rel
