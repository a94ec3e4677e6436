"""Edges that survive anything (issue 10, item 3), against an open (non-secure) lockstep run of
real processes on loopback: floods larger than any queue, payloads of 10-100 MB on every key
kind and on unused keys, forged end-of-run signals and launcher records. No process fails,
every drop is counted per node, key kind and sender, and the results are the clean run's.
"""

from __future__ import annotations

import csv
import json
import shutil

import msgpack  # only to forge well-formed-looking payloads in the tests
import numpy as np
import pytest
import zenoh

from common import codec, keys, recording
from common.edges import UNKNOWN, EdgeCounters, NodeEdges, pack_edges, unpack_edges
from common.messages import Footprint, Header, Sense
from experiments.cli import main as swarmtrack
from experiments.run.launcher import RunContext
from common.session import SenderQueues
from experiments.analysis.metrics import analyse_records
from experiments.run.recorder import load_records
from test_runtime import run_once, scenario

STEPS = 40
MB = 1_000_000
SENSE_FLOOD, SHARE_FLOOD, CMD_FLOOD, FAULTS_FLOOD = 200, 200, 300, 100
# results that must not move (the traffic figures count the forgeries that decode)
SAME = ("coverage_final", "targets_detected", "time_to_first_detection_s", "tracking_rmse_m", "map_digests",
        "mission_achievement_mean", "ospa_mean", "gospa_mean", "nees_mean", "fraction_tracked",
        "map_divergence_final", "missed_deadlines", "lost_agents", "steps", "wall_s")
TRAFFIC_COLUMNS = ("messages", "bytes")
BLOCK = zenoh.CongestionControl.BLOCK


def forged_sense(sender: str, agent: str, step: int, final: bool) -> bytes:
    fp = Footprint(agent, step, (0.0, 0.0), (60.0, 45.0), 2.0, 0.02)
    return codec.encode(Sense(Header(sender, step, float(step)), agent, np.zeros(4), fp, (), (agent,), final=final))


def attack(step: int, ctx: RunContext) -> None:
    """Everything at once, at one step: floods, huge payloads, forgeries (BLOCK: none lost)."""
    s, run = ctx.session, ctx.run

    def put(key: str, payload: bytes, n: int = 1) -> None:
        for _ in range(n):
            s.put(key, payload, congestion_control=BLOCK)

    garbage = b"\x00garbage\xff"
    put(keys.sense(run, "uav_0"), garbage, SENSE_FLOOD)
    # a Sense claiming the world, final long before the end; one final at the end from a peer
    put(keys.sense(run, "uav_0"), forged_sense("world", "uav_0", step + 1, final=True))
    put(keys.sense(run, "uav_0"), forged_sense("uav_1", "uav_0", STEPS - 1, final=True))
    put(keys.share(run, "uav_1"), garbage, SHARE_FLOOD)
    put(keys.cmd(run, "uav_0"), garbage, CMD_FLOOD)
    put(keys.faults(run), garbage, FAULTS_FLOOD)
    put(keys.share(run, "uav_2"), b"\x01" * (20 * MB))
    put(keys.sense(run, "uav_1"), b"\x02" * (12 * MB))
    put(keys.cmd(run, "uav_0"), b"\x03" * (10 * MB))
    put(keys.mission_weights(run), b"\x04" * (10 * MB))
    put(f"{keys.run_prefix(run)}/nobody/listens", b"\x05" * (100 * MB))
    put(f"{keys.run_prefix(run)}/nobody/listens", b"\x06" * (5 * MB))  # under the recorder's cap
    # the launcher's timing as a client could forge it, and a forged edges record
    put(f"{keys.run_prefix(run)}/launcher/timing", b"\x01")
    put(f"{keys.run_prefix(run)}/launcher/timing", codec.pack_json_like({"wall_s": 0.001}))
    put(keys.edges(run, "uav_0"), garbage)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return run_once(tmp_path_factory.mktemp("clean"), "clean", scenario(steps=STEPS))


REPLAY_BEHIND = 3  # steps: a replayed share's step is consumed at every agent by then


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """The attack at step 10, and then a replay of uav_1's own earlier shares (their bytes as
    uav_1 sent them, recorded by a subscriber of the hook's): ``(summary, out, replayed)``."""
    done, heard, replayed = [], [], []

    def hook(step: int, ctx: RunContext) -> None:
        if not heard:
            heard.append(ctx.session.declare_subscriber(keys.share(ctx.run, "uav_1"),
                                                        lambda sample: heard.append(sample.payload.to_bytes())))
        if step >= 10 and not done:
            sent = heard[1:]  # before the attack: the hook's own puts reach its subscriber too
            attack(step, ctx)
            old = [p for p in sent if codec.decode(p, expected_kind="share").header.step <= step - REPLAY_BEHIND]
            for payload in old:
                ctx.session.put(keys.share(ctx.run, "uav_1"), payload, congestion_control=BLOCK)
            replayed.extend(old)
            done.append(step)

    summary, out = run_once(tmp_path_factory.mktemp("attacked"), "attacked", scenario(steps=STEPS), on_step=hook)
    assert done and len(replayed) >= 5
    return summary, out, len(replayed)


def metrics_without(out, columns) -> list[dict]:
    with open(out / "metrics.csv") as f:
        return [{k: v for k, v in row.items() if k not in columns} for row in csv.DictReader(f)]


def test_an_attacked_run_has_the_clean_runs_results(clean, attacked):
    (base, out_base), (summary, out, _) = clean, attacked
    exits = json.loads((out / "logs" / "exits.json").read_text())
    assert exits == {"uav_0": 0, "uav_1": 0, "uav_2": 0, "world": 0}
    # every agent answered the final map query
    assert set(json.loads((out / "links.json").read_text())) == {"uav_0", "uav_1", "uav_2"}
    assert (out / "final_maps.npz").read_bytes() == (out_base / "final_maps.npz").read_bytes()
    for key in SAME:
        if key != "wall_s":
            assert summary[key] == base[key], key
    assert metrics_without(out, TRAFFIC_COLUMNS) == metrics_without(out_base, TRAFFIC_COLUMNS)
    # the forged timing record was not taken: the launcher's own was
    assert summary["wall_s"] > 0.001 and summary["steps_per_s"] < STEPS / 0.01
    assert base["edges"] == {} and base["edges_dropped"] == 0


def test_every_drop_is_counted_per_node_kind_and_sender(attacked):
    summary, _, replayed = attacked
    edges = summary["edges"]

    def n(node, kind, sender, *what):
        return sum(edges.get(node, {}).get(kind, {}).get(sender, {}).get(w, 0) for w in what)

    for a in ("uav_0", "uav_1", "uav_2"):
        # garbage shares on uav_1's key queue apart from uav_1's real ones (their header is unreadable)
        assert n(a, "share", UNKNOWN, "malformed", "evicted") == SHARE_FLOOD, (a, edges[a])
        assert n(a, "share", "uav_2", "oversized") == 1
        assert n(a, "fault_change", UNKNOWN, "malformed", "evicted") == FAULTS_FLOOD
        assert n(a, "mission_weights", UNKNOWN, "oversized") == 1
    # a flood larger than the queue: some garbage evicted, never the world's Sense
    assert n("uav_0", "sense", UNKNOWN, "malformed", "evicted") == SENSE_FLOOD
    assert n("uav_0", "sense", UNKNOWN, "evicted") > 0
    assert n("uav_0", "sense", "world", "evicted") == 0
    assert n("uav_0", "sense", "world", "refused") == 1   # final before the run's last step
    assert n("uav_0", "sense", UNKNOWN, "refused") == 1   # final, from a peer
    assert n("uav_1", "sense", UNKNOWN, "oversized") == 1
    assert n("world", "cmd", UNKNOWN, "malformed", "evicted") == CMD_FLOOD
    assert n("world", "cmd", "uav_0", "oversized") == 1
    # the recorder skipped what is over its cap; the reader counted what it refused
    for kind, sender in (("share", "uav_2"), ("sense", "uav_1"), ("cmd", "uav_0"), ("mission_weights", UNKNOWN),
                         ("other", UNKNOWN)):
        assert n("launcher", kind, sender, "oversized") == 1, (kind, sender, edges["launcher"])
    assert n("recording", "sense", "uav_0", "malformed") == SENSE_FLOOD
    assert n("recording", "share", "uav_1", "malformed") == SHARE_FLOOD
    assert n("recording", "cmd", "uav_0", "malformed") == CMD_FLOOD
    assert n("recording", "fault_change", UNKNOWN, "malformed") == FAULTS_FLOOD
    assert n("recording", "other", UNKNOWN, "malformed") == 3  # the 5 MB payload, two forged timings
    assert n("recording", "edges", "uav_0", "malformed") == 1
    # the replay: stale at the peers, uav_1's own shares come back to it from outside
    for a in ("uav_0", "uav_2"):
        assert n(a, "share", "uav_1", "stale") == replayed, edges[a]["share"]
    assert n("uav_1", "share", "uav_1", "refused") == replayed
    assert summary["edges_dropped"] == sum(
        c for node in edges.values() for by in node.values() for counts in by.values() for c in counts.values())


@pytest.mark.processes
def test_an_attacked_run_is_still_the_one_its_seed_defines_and_says_what_hit_it(clean, attacked):
    """Issue 29, item 4: refused forgeries, garbage, huge payloads and a replay that changed
    nothing leave ``exact`` true; every message of them is ``interference``."""
    (base, _), (summary, _, replayed) = clean, attacked
    assert base["exact"] is True and base["interference"] == {"dropped": 0, "by_reason": {}, "by_node": {}}
    assert summary["exact"] is True, summary["inexact_reasons"]
    interference = summary["interference"]
    assert interference["dropped"] == summary["edges_dropped"] > SHARE_FLOOD + CMD_FLOOD
    assert set(interference["by_reason"]) == {"oversized", "evicted", "malformed", "refused", "stale"}
    assert interference["by_reason"]["stale"] == 2 * replayed
    assert set(interference["by_node"]) == {"uav_0", "uav_1", "uav_2", "world", "launcher", "recording"}


def test_the_attacked_recording_replays_to_the_same_summary(attacked):
    summary, out, _ = attacked
    assert swarmtrack(["replay", str(out)]) == 0
    replayed = json.loads((out / "summary_replay.json").read_text())
    assert replayed == summary
    assert (out / "metrics_replay.csv").read_bytes() == (out / "metrics.csv").read_bytes()


def test_a_recording_with_arbitrary_bytes_under_any_key_replays(clean, tmp_path):
    _, out_base = clean
    out = tmp_path / out_base.name
    shutil.copytree(out_base, out)
    prefix = keys.run_prefix(out.name)
    junk = [b"", b"\xc1", b"\x00" * 1000, msgpack.packb({"kind": "truth", "v": 1}), msgpack.packb([1, 2, 3]),
            bytes(range(256)) * 40, codec.pack_json_like({"wall_s": "x"}), codec.pack_json_like([1.0])]
    leaves = ["world/truth", "world/sense/uav_0", "agent/uav_1/share", "agent/uav_2/cmd", "faults", "mission/weights",
              "edges/world", "launcher/timing", "x/y/z", "alive/uav_0"]
    junk_keys = [f"{prefix}/{leaf}" for leaf in leaves] + ["launcher/timing", "launcher/recorder", "launcher/x", "", "?"]
    original = list(recording.iter_records(out / "recording.bin"))
    with recording.RecordWriter(out / "recording.bin") as w:
        for i, (t, key, payload) in enumerate(original):
            w.write(t, key, payload)
            if i == 5:
                for key in junk_keys:
                    for p in junk:
                        w.write(t, key, p)
    base = json.loads((out / "summary.json").read_text())
    assert swarmtrack(["replay", str(out)]) == 0
    replayed = json.loads((out / "summary_replay.json").read_text())
    for key in SAME:
        assert replayed[key] == base[key], key
    # the launcher's own timing record (written after the junk: the last one counts) was kept
    assert replayed["cpu"] == base["cpu"]
    refused = replayed["edges"]["recording"]
    # none of the junk is a message, a launcher record or an edges record: each is counted once
    assert refused["launcher"]["launcher"]["malformed"] == 3 * len(junk)
    assert refused["edges"]["world"]["malformed"] == len(junk)
    assert refused["other"]["?"]["malformed"] == 4 * len(junk)  # launcher/timing and x/y/z under the run, "", "?"
    assert refused["share"]["uav_1"]["malformed"] == len(junk)
    assert replayed["recording_undecodable"] == base["recording_undecodable"] + 11 * len(junk)


def test_a_recording_holds_what_its_reader_reads(tmp_path):
    path = tmp_path / "r.bin"
    with recording.RecordWriter(path) as w:
        w.write(0.0, "k", b"\x07" * recording.RECORD_PAYLOAD_CAP)
        with pytest.raises(ValueError, match="cap"):
            w.write(0.0, "k", b"\x07" * (recording.RECORD_PAYLOAD_CAP + 1))
        with pytest.raises(ValueError, match="cap"):
            w.write(0.0, "k" * (recording.RECORD_KEY_CAP + 1), b"")
        w.write(1.0, "é" * recording.RECORD_KEY_CAP, b"\x08" * recording.RECORD_PAYLOAD_CAP)
    got = list(recording.iter_records(path))
    assert [(t, len(k), len(p)) for t, k, p in got] == [(0.0, 1, recording.RECORD_PAYLOAD_CAP),
                                                        (1.0, recording.RECORD_KEY_CAP, recording.RECORD_PAYLOAD_CAP)]
    records, timing, bad = load_records(path)
    assert timing == {} and bad == 2


def test_edges_records_round_trip_and_refuse_anything_else():
    c = EdgeCounters()
    c.add("share", "uav_1", "evicted", 3)
    c.add("share", UNKNOWN, "malformed")
    assert c.snapshot() == {"share": {"?": {"malformed": 1}, "uav_1": {"evicted": 3}}} and c.total() == 4
    payload = pack_edges("uav_0", c.snapshot())
    assert unpack_edges(payload, "uav_0").edges == c.snapshot() and unpack_edges(payload).total() == 4
    bad = [{"node": "uav_0"}, {"node": "uav_0", "edges": {"share": {"uav_1": {"evicted": -1}}}},
           {"node": "uav_0", "edges": {"share": {"uav_1": {"stolen": 1}}}},
           {"node": "uav_0", "edges": {"Share!": {}}}, {"node": "a/b", "edges": {}},
           {"node": "uav_0", "edges": {"share": {"a b": {}}}}, {"node": "uav_0", "edges": [], "x": 1}]
    for obj in bad:
        with pytest.raises(codec.DecodeError):
            unpack_edges(codec.pack_json_like(obj))
    with pytest.raises(codec.DecodeError):
        unpack_edges(payload, "uav_1")  # not the key's node
    for raw in (b"", b"\xc1", b"\x00" * (70 * 1024), "text"):
        with pytest.raises(codec.DecodeError):
            unpack_edges(raw)
    with pytest.raises(ValueError):
        c.add("share", "uav_1", "stolen")


def test_peek_sender_names_a_valid_claimed_sender_or_none():
    payload = forged_sense("world", "uav_0", 3, final=False)
    assert codec.peek_sender(payload) == "world"
    for raw in (b"", b"\xc1", msgpack.packb({"sender": "a/b"}), msgpack.packb({"sender": 3}),
                msgpack.packb([1]), msgpack.packb({"sender": "x" * 200})):
        assert codec.peek_sender(raw) is None
    assert codec.peek_sender(msgpack.packb({"sender": "uav_1", "junk": [1, 2]})) == "uav_1"


def test_a_flood_of_one_sender_evicts_only_its_own_and_is_counted():
    c = EdgeCounters()
    q = SenderQueues(4, c, senders=("world",))
    q.put("sense", "world", "k", b"real")
    for i in range(10):
        q.put("sense", None, "k", b"junk%d" % i)
        q.put("sense", "uav_9", "k", b"forged")  # an id we do not know: the unknown queue too
    assert q.event.is_set()
    drained = q.drain()
    assert ("sense", "world", "k", b"real") in drained and len(drained) == 5 and len(q) == 0
    assert c.snapshot() == {"sense": {UNKNOWN: {"evicted": 16}}}


def test_the_summary_takes_each_nodes_fullest_record_in_any_order():
    sc = scenario(steps=STEPS)
    first = NodeEdges("uav_0", {"share": {"?": {"malformed": 1}}})
    last = NodeEdges("uav_0", {"share": {"?": {"malformed": 1, "evicted": 2}}})
    records = [(0.0, "k", first, 10), (1.0, "k", last, 10), (2.0, "k", NodeEdges("world", {}), 10)]
    for order in (records, records[::-1]):
        summary = analyse_records(order, sc).summary
        assert summary["edges"] == {"uav_0": last.edges} and summary["edges_dropped"] == 3
        assert summary["records"] == 0
