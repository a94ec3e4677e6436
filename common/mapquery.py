"""Asking one agent for its knowledge map over the ``map`` queryable (late join, recovery,
the launcher's final maps and cost terms)."""

from __future__ import annotations

import zenoh

from common import codec, keys
from common.edges import EdgeCounters
from common.messages import MapSnapshot


def query_map(session: zenoh.Session, run: str, agent: str, timeout_s: float, terms: bool = False,
              counters: EdgeCounters | None = None) -> tuple[MapSnapshot | None, int]:
    """The first valid snapshot ``agent`` replies with (``terms`` asks for its cost-map terms
    too), and how many replies were malformed (over the map's size cap, undecodable, or claiming
    another sender). ``(None, n)`` when none came within ``timeout_s`` (an agent that is not there
    replies at once with nothing). ``counters`` also counts them per kind ``map`` and ``agent``
    (oversized, malformed, refused: ``common.edges``)."""
    malformed = 0
    cap = codec.SIZE_CAPS["map"]

    def drop(what: str) -> None:
        nonlocal malformed
        malformed += 1
        if counters is not None:
            counters.add("map", agent, what)

    for reply in session.get(keys.map_query(run, agent) + ("?terms" if terms else ""), timeout=timeout_s):
        if reply.ok is None:
            continue
        if len(reply.ok.payload) > cap:  # from its length: not copied
            drop("oversized")
            continue
        try:
            snap = codec.decode(reply.ok.payload.to_bytes(), expected_kind="map")
        except codec.DecodeError:
            drop("malformed")
            continue
        if isinstance(snap, MapSnapshot) and snap.header.sender == agent:
            return snap, malformed
        drop("refused")
    return None, malformed
