"""Edge counters: what a node's receive path refused, per key kind and sender, and the small
record (``swarmtrack/<run>/edges/<node>``) in which a node reports them for the run's summary.

Counters (:data:`COUNTERS`), each per ``(kind, sender)``:

- ``oversized``: the payload was larger than its kind's cap (``common.codec.SIZE_CAPS``);
  dropped in the Zenoh callback from its length alone, before it was copied or queued.
- ``evicted``: the queue of that ``(kind, sender)`` was full and its oldest payload was
  dropped to make room (:class:`common.session.SenderQueues`).
- ``malformed``: failed decoding (``common.codec.decode`` with the key's kind).
- ``refused``: decoded, then refused by a receive rule (a key/header sender mismatch, a sender
  outside the team, a Sense not for this agent or not from the world, a change for a step
  already begun, ...).
- ``stale``: decoded and applicable, but of a ``(step, sender)`` already decided or forgotten
  (a duplicate, a replay of an old message: ``agent.receive``); dropped, changing nothing.

Kinds are the codec's (``sense``, ``share``, ``cmd``, ``mission_weights``, ``fault_change``,
``map``) and, for the recorder, the key's leaf (:func:`common.keys.kind_of_key`). The sender
is the one a node can tell before decoding: for shares and cmds the key's agent when the
payload's header names it too (:func:`key_sender`), for a Sense or an operator change the
header's claimed sender (:func:`claimed_sender`, :func:`common.codec.peek_sender`), and
:data:`UNKNOWN` for anything else (so garbage on an agent's key cannot evict that agent's
message, and made-up ids cannot grow a node's memory). Without the secure profile a sender's
identity is only what the key and header claim.

The record is a JSON-like payload ``{"node": id, "edges": {kind: {sender: {counter: n}}}}``
(non-zero counters only, cumulative, at most :data:`EDGES_CAP` bytes); :func:`unpack_edges`
validates one read back from a recording.
"""

from __future__ import annotations

import functools
import re
import threading
from dataclasses import dataclass, field
from typing import Any, Mapping

from common import codec
from common.keys import agent_of, is_valid_id

COUNTERS = ("oversized", "evicted", "malformed", "refused", "stale")
UNKNOWN = "?"            # a sender we cannot tell, or not one we know
EDGES_CAP = 64 * 1024    # an edges record's payload
_KIND = re.compile(r"[a-z_]{1,32}")
_MAX_COUNT = 2 ** 62
# the agent a key names, for a node's callbacks and drains: the same few keys every step
# (bounded: made-up keys are many)
key_agent = functools.lru_cache(maxsize=1024)(agent_of)


def key_sender(key: str, payload: bytes | None) -> str | None:
    """The agent named by ``key`` if ``payload`` (None: not read, e.g. oversized) names it as its
    header's sender too, else None."""
    sender = key_agent(key)
    if payload is None or sender is None:
        return sender
    return sender if codec.peek_sender(payload) == sender else None


def claimed_sender(key: str, payload: bytes | None) -> str | None:
    """The header's claimed sender of ``payload`` (None when unreadable or not read)."""
    return None if payload is None else codec.peek_sender(payload)


@dataclass(frozen=True)
class NodeEdges:
    """One node's edge counters as read from its record: ``edges[kind][sender][counter]``."""

    node: str
    edges: Mapping[str, Mapping[str, Mapping[str, int]]] = field(default_factory=dict)

    def total(self) -> int:
        return sum(n for by in self.edges.values() for c in by.values() for n in c.values())


class EdgeCounters:
    """Thread-safe ``(kind, sender, counter) -> n`` (Zenoh callbacks and the main loop both add)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._n: dict[tuple[str, str, str], int] = {}

    def add(self, kind: str, sender: str, what: str, n: int = 1) -> None:
        if what not in COUNTERS:
            raise ValueError(f"unknown edge counter {what!r} (known: {', '.join(COUNTERS)})")
        if n <= 0:
            return
        key = (kind, sender, what)
        with self._lock:
            self._n[key] = self._n.get(key, 0) + n

    def get(self, kind: str, sender: str, what: str) -> int:
        with self._lock:
            return self._n.get((kind, sender, what), 0)

    def snapshot(self) -> dict[str, dict[str, dict[str, int]]]:
        """The non-zero counters, nested and sorted: ``{kind: {sender: {counter: n}}}``."""
        with self._lock:
            items = sorted(self._n.items())
        out: dict[str, dict[str, dict[str, int]]] = {}
        for (kind, sender, what), n in items:
            out.setdefault(kind, {}).setdefault(sender, {})[what] = n
        return out

    def total(self) -> int:
        with self._lock:
            return sum(self._n.values())


def pack_edges(node: str, edges: Mapping[str, Mapping[str, Mapping[str, int]]]) -> bytes:
    """The record payload of ``node``'s counters (raises ValueError when it would be refused)."""
    payload = codec.pack_json_like({"node": node, "edges": edges})
    unpack_edges(payload, node)  # what a reader would refuse is never sent
    return payload


def _bad(why: str) -> codec.DecodeError:
    return codec.DecodeError(f"edges record: {why}")


def unpack_edges(payload: bytes, node: str | None = None) -> NodeEdges:
    """Validate an edges record (of ``node``, when given: the node named by its key).

    Raises ``common.codec.DecodeError`` (only) for anything but a record as :func:`pack_edges`
    writes it.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > EDGES_CAP:
        raise _bad(f"not bytes of at most {EDGES_CAP}")
    obj: Any = codec.unpack_json_like(payload)
    if not isinstance(obj, dict) or set(obj) != {"node", "edges"}:
        raise _bad("not a map of node and edges")
    who, edges = obj["node"], obj["edges"]
    if not is_valid_id(who) or (node is not None and who != node):
        raise _bad(f"node {who!r} is not a valid id or not the key's ({node!r})")
    if not isinstance(edges, dict):
        raise _bad("edges is not a map")
    for kind, by in edges.items():
        if _KIND.fullmatch(kind) is None or not isinstance(by, dict):
            raise _bad(f"kind {kind!r}")
        for sender, counts in by.items():
            if not (sender == UNKNOWN or is_valid_id(sender)) or not isinstance(counts, dict):
                raise _bad(f"sender {sender!r} of {kind}")
            for what, n in counts.items():
                if (what not in COUNTERS or isinstance(n, bool) or not isinstance(n, int)
                        or not 0 <= n < _MAX_COUNT):
                    raise _bad(f"counter {what!r} = {n!r} of {kind}/{sender}")
    return NodeEdges(who, edges)
