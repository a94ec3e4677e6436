"""Zenoh key space of one run (docs/architecture.md, "Key space"): every key lives under ``swarmtrack/<run>``.

::

    swarmtrack/<run>/world/sense/<agent>     world -> agent
    swarmtrack/<run>/agent/<agent>/cmd       agent -> world
    swarmtrack/<run>/agent/<agent>/share     agent -> peers
    swarmtrack/<run>/agent/<agent>/map       queryable (map snapshot)
    swarmtrack/<run>/agent/<agent>/detections  onboard detector -> its agent (DetectionReport)
    swarmtrack/<run>/alive/<agent>           liveliness token
    swarmtrack/<run>/mission/weights         operator -> agents
    swarmtrack/<run>/faults                  launcher/operator -> agents
    swarmtrack/<run>/world/truth             world -> recorder only
    swarmtrack/<run>/edges/<node>            node -> recorder: its edge counters (common.edges)

Run and agent ids are one key chunk each: non-empty, at most :data:`MAX_ID_LEN` characters of
``[A-Za-z0-9_.-]``, so no ``/``, no Zenoh wildcard (``*``), no ``$``, ``?`` or ``#``.
"""

from __future__ import annotations

import re

ROOT = "swarmtrack"
MAX_ID_LEN = 128

_ID = re.compile(r"[A-Za-z0-9_.\-]+")


def is_valid_id(value: object) -> bool:
    """True when ``value`` is a string usable as a run or agent id (one key chunk, no wildcard)."""
    return (isinstance(value, str) and 0 < len(value) <= MAX_ID_LEN
            and _ID.fullmatch(value) is not None)


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid id, else raise ValueError naming it and ``what`` it is."""
    if not is_valid_id(value):
        raise ValueError(
            f"invalid {what} {value!r}: must be 1-{MAX_ID_LEN} characters of [A-Za-z0-9_.-] "
            "(no '/', '*', '$', '?', '#', spaces)")
    return value


def run_prefix(run: str) -> str:
    """``swarmtrack/<run>``."""
    return f"{ROOT}/{validate_id(run, 'run id')}"


def _agent_key(run: str, agent: str, leaf: str) -> str:
    return f"{run_prefix(run)}/agent/{validate_id(agent, 'agent id')}/{leaf}"


def sense(run: str, agent: str) -> str:
    """``swarmtrack/<run>/world/sense/<agent>``: the world's sensing for one agent."""
    return f"{run_prefix(run)}/world/sense/{validate_id(agent, 'agent id')}"


def cmd(run: str, agent: str) -> str:
    """``swarmtrack/<run>/agent/<agent>/cmd``: one agent's control input."""
    return _agent_key(run, agent, "cmd")


def share(run: str, agent: str) -> str:
    """``swarmtrack/<run>/agent/<agent>/share``: what one agent tells its peers."""
    return _agent_key(run, agent, "share")


def map_query(run: str, agent: str) -> str:
    """``swarmtrack/<run>/agent/<agent>/map``: one agent's map-snapshot queryable."""
    return _agent_key(run, agent, "map")


def detections(run: str, agent_id: str) -> str:
    """``swarmtrack/<run>/agent/<agent>/detections``: an onboard detector's reports to its agent."""
    return _agent_key(run, agent_id, "detections")


def alive(run: str, agent: str) -> str:
    """``swarmtrack/<run>/alive/<agent>``: one agent process's liveliness token."""
    return f"{run_prefix(run)}/alive/{validate_id(agent, 'agent id')}"


def mission_weights(run: str) -> str:
    """``swarmtrack/<run>/mission/weights``."""
    return f"{run_prefix(run)}/mission/weights"


def faults(run: str) -> str:
    """``swarmtrack/<run>/faults``."""
    return f"{run_prefix(run)}/faults"


def truth(run: str) -> str:
    """``swarmtrack/<run>/world/truth`` (recorder only; agents must not subscribe)."""
    return f"{run_prefix(run)}/world/truth"


def edges(run: str, node: str) -> str:
    """``swarmtrack/<run>/edges/<node>``: one node's edge counters (``common.edges``)."""
    return f"{run_prefix(run)}/edges/{validate_id(node, 'node id')}"


def all_shares(run: str) -> str:
    """``swarmtrack/<run>/agent/*/share``."""
    return f"{run_prefix(run)}/agent/*/share"


def all_cmds(run: str) -> str:
    """``swarmtrack/<run>/agent/*/cmd``."""
    return f"{run_prefix(run)}/agent/*/cmd"


def all_alive(run: str) -> str:
    """``swarmtrack/<run>/alive/*``."""
    return f"{run_prefix(run)}/alive/*"


def everything(run: str) -> str:
    """``swarmtrack/<run>/**``: the whole key space of a run (the recorder's subscription)."""
    return f"{run_prefix(run)}/**"


_AGENT_LEAVES = frozenset({"share", "cmd", "map", "detections"})


def agent_of(key: object) -> str | None:
    """The agent id in a concrete share/cmd/map/detections, alive or sense key, else None.

    Any run is accepted; a wildcard or otherwise invalid agent chunk gives None.
    """
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or not is_valid_id(parts[1]):
        return None
    rest = parts[2:]
    if len(rest) == 3 and rest[0] == "agent" and rest[2] in _AGENT_LEAVES:
        agent = rest[1]
    elif len(rest) == 2 and rest[0] == "alive":
        agent = rest[1]
    elif len(rest) == 3 and rest[0] == "world" and rest[1] == "sense":
        agent = rest[2]
    else:
        return None
    return agent if is_valid_id(agent) else None


def run_of(key: object) -> str | None:
    """The run id of any key under ``swarmtrack/<run>/``, else None."""
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT or not is_valid_id(parts[1]):
        return None
    return parts[1]


def node_of_edges(key: object) -> str | None:
    """The node id of a concrete ``swarmtrack/<run>/edges/<node>`` key, else None."""
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or not is_valid_id(parts[1]) or parts[2] != "edges":
        return None
    return parts[3] if is_valid_id(parts[3]) else None


def kind_of_key(key: object) -> str:
    """What a key of the key space carries, by its shape alone: the codec kind (``sense``,
    ``share``, ``cmd``, ``map``, ``detections``, ``truth``, ``mission_weights``,
    ``fault_change``), ``edges``,
    or ``other`` (an unused key, or not under a run)."""
    if run_of(key) is None:
        return "other"
    rest = key.split("/")[2:]
    if agent_of(key) is not None and rest[0] in ("agent", "world"):
        return "sense" if rest[0] == "world" else rest[2]
    if node_of_edges(key) is not None:
        return "edges"
    return {("world", "truth"): "truth", ("mission", "weights"): "mission_weights",
            ("faults",): "fault_change"}.get(tuple(rest), "other")
