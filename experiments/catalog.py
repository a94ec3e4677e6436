"""The lab's built-in scenarios: ``experiments/scenarios/NAME.toml``, named by ``--scenario NAME``.

``swarmtrack run``, ``sweep`` and ``study`` find them here, so that none of them needs another's
command-line module.
"""

from __future__ import annotations

from pathlib import Path

from common.config import ScenarioError, did_you_mean

BUILTIN_SCENARIOS = Path(__file__).parent / "scenarios"
DEFAULT_SCENARIO = BUILTIN_SCENARIOS / "default.toml"


def builtin_names() -> list[str]:
    """The built-in scenarios' names, sorted."""
    return sorted(p.stem for p in BUILTIN_SCENARIOS.glob("*.toml"))


def scenario_file(name: str | None) -> Path:
    """The file ``--scenario name`` means: an existing file as given, else a built-in
    scenario's; None: the built-in default.

    Raises
    ------
    ScenarioError
        Naming the option, when ``name`` is neither a file nor a built-in name (with a "did
        you mean" for a misspelt one).
    """
    if not name:
        return DEFAULT_SCENARIO
    path = Path(name)
    if path.exists():
        return path
    builtin = builtin_names()
    if name not in builtin:
        raise ScenarioError("command line", "--scenario",
                            f"is neither a file nor a built-in scenario (built-in: {', '.join(builtin)})",
                            name, did_you_mean(name, builtin))
    return BUILTIN_SCENARIOS / f"{name}.toml"
