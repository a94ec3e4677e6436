"""One-off check: has every runtime dependency a wheel for Linux aarch64 (an onboard computer)?

``python -m experiments.fleet.check_wheels [--glibc 2.31] [--python-version 3.11]``

For each requirement of ``pip install swarmtrack`` (``[project] dependencies`` of
pyproject.toml, and what they require in turn, read from the installed metadata), asks the
package index which wheel pip would pick for a manylinux aarch64 machine with that glibc, or
else a musllinux one, with ``pip download --only-binary=:all: --platform ... --no-deps``
(sources are not accepted: an onboard computer should not compile scipy). Checked twice: the
declared requirement (what a fresh install would get) and the version installed here (what
the tests ran). Prints one line per check and exits 1 if any has no wheel. Not part of the
tests: it needs the index and downloads the wheels (some 70 MB) into a temporary folder.

pip 23 does not widen ``manylinux_2_X`` to older glibc versions by itself, so every tag from
``manylinux2014`` (2.17) up to ``--glibc`` is passed.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MUSL = ("musllinux_1_1_aarch64", "musllinux_1_2_aarch64")


def runtime_requirements() -> list[str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]


def _name(req: str) -> str:
    return re.match(r"[A-Za-z0-9._-]+", req.strip()).group(0)


def transitive(requirements: list[str]) -> list[str]:
    """``requirements`` and, from the installed metadata, what they require (no markers)."""
    out, todo, seen = [], list(requirements), set()
    while todo:
        req = todo.pop(0)
        key = _name(req).lower().replace("_", "-")
        if key in seen:
            continue
        seen.add(key)
        out.append(req)
        try:
            todo += [r for r in importlib.metadata.requires(_name(req)) or [] if ";" not in r]
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def manylinux_platforms(glibc: str) -> list[str]:
    major, minor = (int(x) for x in glibc.split("."))
    return ["manylinux2014_aarch64", *(f"manylinux_{major}_{m}_aarch64" for m in range(17, minor + 1))]


def find_wheel(requirement: str, platforms: list[str], python_version: str, dest: Path) -> str | None:
    """The file name of the wheel pip picks for ``requirement`` on ``platforms``, or None."""
    cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
           "--python-version", python_version, "--implementation", "cp", "-d", str(dest), requirement]
    for platform in platforms:
        cmd[4:4] = ["--platform", platform]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        return None
    # "Saved <dest>/<file>" or, when an earlier check fetched it, "File was already downloaded <dest>/<file>"
    found = re.findall(r"(?:Saved|already downloaded) (\S+\.whl)", done.stdout)
    return Path(found[-1]).name if found else "?"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.fleet.check_wheels", description=__doc__.splitlines()[0],
                                allow_abbrev=False)
    p.add_argument("--glibc", default="2.31", help="oldest glibc of the onboard computers (Ubuntu 20.04: 2.31)")
    p.add_argument("--python-version", default="3.11")
    args = p.parse_args(argv)
    if not re.fullmatch(r"2\.\d+", args.glibc) or int(args.glibc.split(".")[1]) < 17:
        p.error(f"--glibc must be 2.17 or later, e.g. 2.31 (got {args.glibc!r})")
    checks = []
    for req in transitive(runtime_requirements()):
        checks.append(req)
        try:
            installed = f"{_name(req)}=={importlib.metadata.version(_name(req))}"
        except importlib.metadata.PackageNotFoundError:
            continue
        if installed != req.replace(" ", ""):
            checks.append(installed)
    failed = 0
    with tempfile.TemporaryDirectory(prefix="swarmtrack-wheels-") as tmp:
        for req in checks:
            wheel = find_wheel(req, manylinux_platforms(args.glibc), args.python_version, Path(tmp))
            musl = find_wheel(req, list(MUSL), args.python_version, Path(tmp))
            failed += wheel is None
            print(f"{'ok  ' if wheel else 'NONE'} {req:28} glibc<={args.glibc}: {wheel or '-'}   musl: {musl or '-'}",
                  flush=True)
    print(f"{len(checks) - failed} of {len(checks)} requirements have a Linux aarch64 wheel "
          f"(CPython {args.python_version}, glibc <= {args.glibc})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
