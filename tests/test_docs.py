"""The repository stands alone: nothing tracked points outside it, and the paths the docs name exist."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# the notes the project started from live next to the repository, never in it; written with
# escapes so that this file does not match itself
OUTSIDE = re.compile(r"\.\./shared|DESIGN\.md|ZENOH-NOTES\.md|ONBOARD-NOTES\.md")

# what a written path may end with to count as a file of the tree
FILE_SUFFIXES = {".py", ".toml", ".md", ".txt", ".csv", ".png", ".service", ".cfg", ".json5", ".sh"}
# first folders of what a run writes or a user has (run folders, certificate folders, placeholders)
NOT_TREE = {"runs", "logs", "fleet", "DIR", "plots", "maps"}
CODE_SPAN = re.compile(r"`([^`\n]+)`")
LINK = re.compile(r"\]\(([^)\s]+)\)")
PATH = re.compile(r"(?P<path>[A-Za-z0-9_.\-]+(?:/[A-Za-z0-9_.\-]+)*/?)(?:::(?P<name>[A-Za-z_]\w*)|:(?P<line>\d+))?")


def tracked_files() -> list[str]:
    """``git ls-files`` of the checkout, or a skip saying why there is none."""
    if shutil.which("git") is None:
        pytest.skip("git is not on PATH")
    done = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, timeout=60)
    if done.returncode != 0:
        pytest.skip(f"not a git checkout: {done.stderr.decode(errors='replace').strip()}")
    return [f for f in done.stdout.decode().split("\0") if f]


def outside_references(files: list[str], root: Path = ROOT) -> list[str]:
    """``file:line: text`` of every line of a text file (under ``root``) that points outside the repository."""
    found = []
    for rel in files:
        path = root / rel
        if not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:  # binary (figures), as git grep -I skips them
            continue
        for n, line in enumerate(data.decode(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                found.append(f"{rel}:{n}: {line.strip()}")
    return found


def written_paths(text: str) -> list[tuple[str, str | None, int | None]]:
    """The repository paths a Markdown text names in backticks: ``(path, name, line)`` for
    `agent/node.py`, `tests/test_twin.py::test_x`, `agent/core.py:12`, `experiments/scenarios/`.

    A span counts when it is one relative path that starts with a top-level entry of the tree,
    or that ends with a file suffix of the tree (so `seeds/x.txt` counts and must exist) and
    does not start in a run folder (`logs/launch.json`). Keys (`agent/uav_i/share`), endpoints
    (`tls/127.0.0.1:PORT`), module names (`agent.core`) and formulas are not paths."""
    top = {p.name for p in ROOT.iterdir() if not p.name.startswith(".") or p.name == ".ci"}
    out = []
    for span in CODE_SPAN.findall(text):
        m = PATH.fullmatch(span.strip())
        if m is None or "/" not in m["path"]:
            continue
        path = m["path"]
        first, last = path.split("/")[0], path.rstrip("/").split("/")[-1]
        is_file = Path(last).suffix in FILE_SUFFIXES
        in_tree = first in top and first not in NOT_TREE and (is_file or path.endswith("/"))
        if in_tree or (is_file and first not in NOT_TREE):
            out.append((path, m["name"], int(m["line"]) if m["line"] else None))
    return out


def missing_paths(text: str, root: Path = ROOT) -> list[str]:
    """What of :func:`written_paths` is not in the tree under ``root`` (or names a function,
    class or line the file does not have)."""
    bad = []
    for path, name, line in written_paths(text):
        target = (root / path).resolve()
        if root.resolve() not in target.parents or not target.exists():
            bad.append(path)
        elif name is not None and not re.search(rf"^\s*(?:async\s+def|def|class)\s+{name}\b|^{name}\s*=",
                                                target.read_text(), re.M):
            bad.append(f"{path}::{name}")
        elif line is not None and line > len(target.read_text().splitlines()):
            bad.append(f"{path}:{line}")
    return bad


def missing_links(doc: Path) -> list[str]:
    """Relative Markdown link targets of ``doc`` that do not exist next to it."""
    bad = []
    for target in LINK.findall(doc.read_text()):
        if re.match(r"[a-z]+:|#", target):
            continue
        if not (doc.parent / target.split("#")[0]).exists():
            bad.append(target)
    return bad


@pytest.mark.processes
def test_no_tracked_file_points_outside_the_repository():
    files = tracked_files()
    assert "README.md" in files
    found = outside_references(files)
    assert not found, "point at docs/ instead:\n" + "\n".join(found)


def test_the_outside_check_sees_each_kind_of_reference(tmp_path):
    names = ".." + "/shared/x.md", "DESIGN" + ".md", "ZENOH-NOTES" + ".md", "ONBOARD-NOTES" + ".md"
    for i, name in enumerate(names):
        (tmp_path / f"f{i}.py").write_text(f'"""see {name}"""\n')
    (tmp_path / "clean.md").write_text("see docs/architecture.md\n")
    (tmp_path / "fig.png").write_bytes(b"\0DESIGN" + b".md")
    found = outside_references([f"f{i}.py" for i in range(len(names))] + ["clean.md", "fig.png", "gone.md"],
                               root=tmp_path)
    assert [f.split(":")[0] for f in found] == [f"f{i}.py" for i in range(len(names))]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_path_the_docs_name_exists(doc):
    assert written_paths(doc.read_text()), f"{doc.name} names no path: is the checker still reading it?"
    bad = missing_paths(doc.read_text())
    assert not bad, f"{doc.relative_to(ROOT)} names what is not in the tree: {bad}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_of_the_docs_exists(doc):
    bad = missing_links(doc)
    assert not bad, f"{doc.relative_to(ROOT)} links to what is not there: {bad}"


def test_the_path_check_finds_wrong_paths_and_ignores_what_is_no_path():
    text = ("`agent/node.py`, `agent/nodes.py`, `tests/test_docs.py::test_every_path_the_docs_name_exists`, "
            "`tests/test_docs.py::no_such_test`, `tests/test_docs.py:1`, `tests/test_docs.py:99999`, "
            "`experiments/scenarios/`, `experiments/scenario/`, `seeds/thesis.txt`, `../outside/x.md`, "
            "`logs/launch.json`, `summary.json`, `agent/uav_i/share`, `tls/127.0.0.1:PORT`, `agent.core`, "
            "`runs/<run>/`, `a dt^2 / 2`, `/dev/shm`")
    assert [p for p, _, _ in written_paths(text)] == [
        "agent/node.py", "agent/nodes.py", "tests/test_docs.py", "tests/test_docs.py", "tests/test_docs.py",
        "tests/test_docs.py", "experiments/scenarios/", "experiments/scenario/", "seeds/thesis.txt",
        "../outside/x.md"]
    assert missing_paths(text) == ["agent/nodes.py", "tests/test_docs.py::no_such_test", "tests/test_docs.py:99999",
                                   "experiments/scenario/", "seeds/thesis.txt", "../outside/x.md"]


def _requirement_names(requirements: list[str]) -> set[str]:
    return {re.match(r"[A-Za-z0-9._-]+", r).group(0).lower() for r in requirements}


def test_the_readme_names_exactly_the_packages_each_install_brings():
    """The onboard paragraph lists the runtime dependencies and the lab extra by name: each list
    is the one ``pyproject.toml`` declares (a package added to one and not the other fails)."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    text = " ".join((ROOT / "README.md").read_text().split())
    runtime = re.search(r"`python -m world` import \(([^)]*)\)", text)
    lab = re.search(r"need the `lab` extra \(([^:]*):", text)
    assert runtime and lab, "the README's onboard paragraph no longer lists the packages"
    listed_runtime = {w.strip(" ,").lower() for w in re.split(r",|\band\b", runtime.group(1).split(" for ")[0])}
    listed_lab = {w.strip().lower() for w in lab.group(1).split(",")}
    assert listed_runtime - {""} == _requirement_names(project["dependencies"])
    assert listed_lab == _requirement_names(project["optional-dependencies"]["lab"])
