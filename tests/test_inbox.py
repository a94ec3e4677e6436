"""The inbox between Zenoh callbacks and a node's loop (``common.session.SenderQueues``,
``subscribe_edge``, ``common.edges.key_sender``): the per-sender bounds, the counters and the
wake-up event against a plain model of them, and the two callback paths against each other."""

from __future__ import annotations

from collections import deque

import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from common import codec, keys
from common.edges import UNKNOWN, EdgeCounters, key_agent, key_sender
from common.session import SenderQueues, subscribe_edge

SENDERS = ("a", "b")
PER_QUEUE = 3

ops = st.lists(st.one_of(
    st.tuples(st.just("put"), st.sampled_from(("share", "sense")), st.sampled_from(("a", "b", "zz", None))),
    st.tuples(st.just("drain")),
    st.tuples(st.just("clear")),
    st.tuples(st.just("wake_when"), st.one_of(st.none(), st.sets(st.sampled_from(("a", "b", "zz")))))),
    max_size=60)


@settings(max_examples=300, deadline=None)
@given(ops)
def test_the_queues_drain_evict_count_and_wake_as_a_plain_model_does(seq):
    counters = EdgeCounters()
    q = SenderQueues(PER_QUEUE, counters, SENDERS)
    model: dict[tuple[str, str], deque] = {}
    evicted: dict[tuple[str, str], int] = {}
    awaited: set[str] | None = None
    event = False
    for i, op in enumerate(seq):
        if op[0] == "put":
            kind, sender = op[1], op[2]
            who = sender if sender in SENDERS else UNKNOWN
            m = model.setdefault((kind, who), deque())
            if len(m) == PER_QUEUE:
                m.popleft()
                evicted[(kind, who)] = evicted.get((kind, who), 0) + 1
            m.append((f"k{i}", b"%d" % i))
            q.put(kind, sender, f"k{i}", b"%d" % i)
            if awaited is not None:
                awaited.discard(who)
            if awaited is None or not awaited:
                event = True
        elif op[0] == "drain":
            want = [(kind, who, key, p) for (kind, who), m in sorted(model.items()) for key, p in m]
            for m in model.values():
                m.clear()
            assert q.drain() == want
        elif op[0] == "clear":
            q.event.clear()
            event = False
        elif op[1] is None:
            awaited = None
            q.wake_when(None)
        else:
            queued = {who for (_, who), m in model.items() if m}
            awaited = {s if s in SENDERS else UNKNOWN for s in op[1]} - queued
            q.wake_when(op[1])
            if not awaited:
                event = True
        assert q.event.is_set() == event, (i, op)
        assert len(q) == sum(len(m) for m in model.values())
    assert {(kind, who): counters.get(kind, who, "evicted") for kind, who in evicted} == evicted
    assert counters.total() == sum(evicted.values())


class _Sample:
    def __init__(self, key: str, payload: bytes, kind=zenoh.SampleKind.PUT):
        self.key_expr, self.payload, self.kind = zenoh.KeyExpr(key), zenoh.ZBytes(payload), kind


class _Session:
    def declare_subscriber(self, key_expr, callback, **options):
        self.callback = callback
        return None


def _through(kind, cap_bytes, samples):
    """What one subscription queues and counts for ``samples``."""
    session, counters = _Session(), EdgeCounters()
    q = SenderQueues(2, counters, ("uav_1", "world"))
    subscribe_edge(session, "swarmtrack/r/**", q, kind, cap_bytes, key_sender)
    for s in samples:
        session.callback(s)
    return q.drain(), counters.snapshot()


def test_a_subscription_queues_by_the_key_and_header_sender_and_counts_what_it_refuses():
    share = keys.share("r", "uav_1")
    own = codec.pack_json_like({"sender": "uav_1", "step": 3})  # a payload whose header names uav_1
    other = codec.pack_json_like({"sender": "uav_2", "step": 3})
    samples = [_Sample(share, own), _Sample(share, other), _Sample(share, b"\xc1"), _Sample(share, own + b"x" * 1000),
               _Sample(share, own, zenoh.SampleKind.DELETE), _Sample(keys.share("r", "uav_7"), own),
               *(_Sample(share, own) for _ in range(3))]
    drained, counts = _through("share", 1000, samples)
    assert [(kind, who) for kind, who, _, _ in drained] == [("share", UNKNOWN)] * 2 + [("share", "uav_1")] * 2
    assert counts == {"share": {"uav_1": {"oversized": 1, "evicted": 2}, UNKNOWN: {"evicted": 1}}}
    # the cap is the largest payload taken
    assert _through("share", len(own), [_Sample(share, own)]) == ([("share", "uav_1", share, own)], {})
    assert _through("share", len(own) - 1, [_Sample(share, own)]) == ([], {"share": {"uav_1": {"oversized": 1}}})


def test_the_cached_agent_of_a_key_is_the_keys_own():
    for key in (keys.share("r", "uav_1"), keys.cmd("r", "uav_2"), keys.sense("r", "uav_3"), "swarmtrack/r/agent/*/share",
                "swarmtrack/r/agent/a b/share", "nonsense", ""):
        assert key_agent(key) == keys.agent_of(key)
        assert key_sender(key, None) == keys.agent_of(key)
