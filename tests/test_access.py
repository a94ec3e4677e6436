"""The access rules of a secure run (common/access.py): the rules themselves, and what a
router carrying them over mutual TLS lets through (real Zenoh sessions on loopback)."""

from __future__ import annotations

import json
import threading
import time
from contextlib import ExitStack

import pytest
import zenoh

from common import keys
from common.access import CONTROL_KEY_RATE_HZ, FLEET_NODES, OPERATIONS, STEP_KEY_RATE_HZ, access_control, grants, limits
from common.codec import SIZE_CAPS
from common.session import MeshConfig, MeshOpenError, free_port, open_session
from experiments.fleet import certs

RUN = "r1"
TEAM = ["uav_0", "uav_1", "uav_2"]
NODES = [*TEAM, *FLEET_NODES]
MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
WAIT_S = 10.0     # bound on waiting for something that must arrive
SETTLE_S = 0.3    # after the control message arrived: time for anything sent before it


def permitted(acl: dict, node: str, message: str, flow: str, key_expr: str) -> bool:
    """Zenoh's decision under default deny: a rule of the node's policy for this message and
    flow has a key expression that INCLUDES ``key_expr``."""
    subjects = {s["id"] for s in acl["subjects"] if s.get("cert_common_names") == [node]}
    rule_ids = {r for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    return any(message in r["messages"] and flow in r["flows"] and r["permission"] == "allow"
               and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key_expr)) for k in r["key_exprs"])
               for r in acl["rules"] if r["id"] in rule_ids)


def who(acl: dict, message: str, flow: str, key_expr: str) -> set[str]:
    return {n for n in NODES if permitted(acl, n, message, flow, key_expr)}


@pytest.fixture(scope="module")
def acl() -> dict:
    return access_control(RUN, TEAM)


def concrete_keys() -> list[str]:
    out = [keys.truth(RUN), keys.mission_weights(RUN), keys.faults(RUN), keys.edges(RUN, "world"),
           f"{keys.run_prefix(RUN)}/launcher/timing", f"{keys.run_prefix(RUN)}/unused"]
    for a in TEAM + ["uav_7"]:
        out += [keys.share(RUN, a), keys.cmd(RUN, a), keys.map_query(RUN, a), keys.sense(RUN, a),
                keys.alive(RUN, a), keys.edges(RUN, a)]
    return out


# ---------------------------------------------------------------- the rules

def test_zenoh_accepts_the_rules_and_they_are_well_formed(acl):
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(acl))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    assert json.loads(conf.get_json("access_control/enabled")) is True
    for part in ("rules", "subjects", "policies"):
        ids = [x["id"] for x in acl[part]]
        assert len(ids) == len(set(ids)), part
    rule_ids, subject_ids = {r["id"] for r in acl["rules"]}, {s["id"] for s in acl["subjects"]}
    for p in acl["policies"]:
        assert set(p["rules"]) <= rule_ids and set(p["subjects"]) <= subject_ids
    assert sorted(s["cert_common_names"][0] for s in acl["subjects"]) == sorted(NODES)
    for r in acl["rules"]:
        assert set(r["messages"]) <= set(MESSAGES) and set(r["flows"]) <= {"ingress", "egress"}
        assert all(k.startswith(keys.run_prefix(RUN) + "/") for k in r["key_exprs"]), r
    assert {m for _, ops in OPERATIONS.items() for m, _ in ops} <= set(MESSAGES)


def test_every_agent_may_put_and_hold_only_its_own_keys(acl):
    for a in TEAM:
        own = {keys.share(RUN, a), keys.cmd(RUN, a), keys.edges(RUN, a)}
        for key in concrete_keys():
            assert permitted(acl, a, "put", "ingress", key) == (key in own), (a, key)
            assert permitted(acl, a, "liveliness_token", "ingress", key) == (key == keys.alive(RUN, a)), (a, key)
            assert not permitted(acl, a, "delete", "ingress", key)
        # its map queryable: declared, asked and answered on its own key only
        for b in TEAM:
            mine = a == b
            assert permitted(acl, a, "declare_queryable", "ingress", keys.map_query(RUN, b)) == mine
            assert permitted(acl, a, "reply", "ingress", keys.map_query(RUN, b)) == mine
            assert permitted(acl, a, "query", "egress", keys.map_query(RUN, b)) == mine


def test_only_the_world_sends_senses_and_truth_and_only_the_operator_and_launcher_control(acl):
    for a in TEAM + ["uav_7"]:
        assert who(acl, "put", "ingress", keys.sense(RUN, a)) == {"world", "router"}
        assert who(acl, "put", "ingress", keys.cmd(RUN, a)) == ({a, "router"} if a in TEAM else {"router"})
        assert who(acl, "put", "ingress", keys.share(RUN, a)) == ({a, "router"} if a in TEAM else {"router"})
    assert who(acl, "put", "ingress", keys.truth(RUN)) == {"world", "router"}
    for key in (keys.mission_weights(RUN), keys.faults(RUN)):
        assert who(acl, "put", "ingress", key) == {"operator", "launcher", "router"}
    assert who(acl, "put", "ingress", f"{keys.run_prefix(RUN)}/launcher/timing") == {"router"}
    assert who(acl, "put", "ingress", f"{keys.run_prefix(RUN)}/unused") == {"router"}
    assert who(acl, "liveliness_token", "ingress", keys.alive(RUN, "uav_7")) == {"router"}
    for key in concrete_keys():
        assert who(acl, "delete", "ingress", key) <= {"router"}
    # no other run's keys, for anyone
    assert who(acl, "put", "ingress", keys.share("r2", "uav_0")) == set()


def test_what_each_node_reads(acl):
    readers = {"recorder", "operator", "launcher", "router"}
    assert who(acl, "put", "egress", keys.truth(RUN)) == readers
    assert who(acl, "declare_subscriber", "ingress", keys.truth(RUN)) == readers
    assert who(acl, "declare_subscriber", "ingress", keys.everything(RUN)) == readers
    for a in TEAM:
        assert who(acl, "put", "egress", keys.sense(RUN, a)) == readers | {a}
        assert who(acl, "put", "egress", keys.share(RUN, a)) == readers | set(TEAM)
        assert who(acl, "put", "egress", keys.cmd(RUN, a)) == readers | {"world"}
        assert who(acl, "put", "egress", keys.edges(RUN, a)) == readers
        assert who(acl, "reply", "egress", keys.map_query(RUN, a)) == readers | set(TEAM)
        assert who(acl, "query", "ingress", keys.map_query(RUN, a)) == readers | set(TEAM)
    for key in (keys.mission_weights(RUN), keys.faults(RUN)):
        assert who(acl, "put", "egress", key) == readers | set(TEAM)
    # what the nodes declare (agent/node.py, world/node.py, recorder, inject)
    for a in TEAM:
        for key in (keys.sense(RUN, a), keys.all_shares(RUN), keys.mission_weights(RUN), keys.faults(RUN)):
            assert permitted(acl, a, "declare_subscriber", "ingress", key), (a, key)
        assert permitted(acl, a, "declare_liveliness_subscriber", "ingress", keys.all_alive(RUN))
        assert permitted(acl, a, "liveliness_token", "egress", keys.alive(RUN, "uav_1"))
        assert not permitted(acl, a, "declare_subscriber", "ingress", keys.all_cmds(RUN))
        assert not permitted(acl, a, "declare_subscriber", "ingress", keys.sense(RUN, "uav_7"))
    assert permitted(acl, "world", "declare_subscriber", "ingress", keys.all_cmds(RUN))
    assert permitted(acl, "world", "declare_liveliness_subscriber", "ingress", keys.all_alive(RUN))
    assert not permitted(acl, "world", "put", "egress", keys.share(RUN, "uav_0"))


def test_every_publisher_learns_of_the_subscribers_it_must_send_to(acl):
    """A Zenoh client sends a put only to subscribers it knows of, and the router checks
    that declaration on the SUBSCRIBER's key expression (module docstring)."""
    for node, granted in grants(RUN, TEAM).items():
        if any(op == "publish" for op, _ in granted):
            for sub_expr in (keys.everything(RUN), keys.all_shares(RUN), keys.all_cmds(RUN)):
                assert permitted(acl, node, "declare_subscriber", "egress", sub_expr), (node, sub_expr)


@pytest.mark.parametrize("team, match", [(["uav_0", "uav_0"], "twice"), (["uav_0", "world"], "fleet"),
                                         (["uav/0"], "uav/0"), (["a*"], "a\\*")])
def test_a_bad_roster_is_refused_by_name(team, match):
    with pytest.raises(ValueError, match=match):
        access_control(RUN, team)


def test_a_bad_run_id_is_refused():
    with pytest.raises(ValueError, match="run id"):
        access_control("r/1", TEAM)


# ---------------------------------------------------------------- over mutual TLS, with a router carrying them

class Collector:
    """Samples (key, payload) received by a callback, and a bounded wait for one."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.got: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, key: str, payload: bytes, timeout_s: float = WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: (key, payload) in self.got, timeout=timeout_s)

    def payloads(self) -> set[bytes]:
        with self.cond:
            return {p for _, p in self.got}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("acl") / "fleet"
    certs.init_ca(d)
    certs.issue(d, certs.fleet_names(TEAM))
    other = d.parent / "other"
    certs.init_ca(other)
    certs.issue(other, ["uav_1"])
    return d, other


def _router(stack: ExitStack, d, endpoint: str):
    return stack.enter_context(open_session(MeshConfig(mode="router", listen=(endpoint,),
                                                       tls=certs.tls_files(d, "router"),
                                                       access_control=access_control(RUN, TEAM),
                                                       limits=limits(RUN, TEAM))))


def _client(stack: ExitStack, d, name: str, endpoint: str):
    return stack.enter_context(open_session(MeshConfig(mode="client", connect=(endpoint,),
                                                       tls=certs.tls_files(d, name))))


def _matched(pub: zenoh.Publisher) -> bool:
    deadline = time.monotonic() + WAIT_S
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    return pub.matching_status.matching


def test_uav_1_cannot_speak_for_anyone_else_and_nothing_forged_arrives(fleet):
    d, _ = fleet
    endpoint = f"tls/127.0.0.1:{free_port()}"
    forged = {keys.share(RUN, "uav_2"): b"forged share", keys.cmd(RUN, "uav_0"): b"forged cmd",
              keys.sense(RUN, "uav_0"): b"forged sense", keys.mission_weights(RUN): b"forged weights",
              keys.faults(RUN): b"forged faults", keys.truth(RUN): b"forged truth",
              keys.alive(RUN, "uav_0"): b"forged alive"}
    with ExitStack() as stack:
        _router(stack, d, endpoint)
        recorder, uav_0, world, uav_1 = (_client(stack, d, n, endpoint)
                                         for n in ("recorder", "uav_0", "world", "uav_1"))
        at_recorder, at_uav_0, at_world = Collector(), Collector(), Collector()
        recorder.declare_subscriber(keys.everything(RUN), at_recorder)
        for key in (keys.sense(RUN, "uav_0"), keys.all_shares(RUN), keys.mission_weights(RUN), keys.faults(RUN)):
            uav_0.declare_subscriber(key, at_uav_0)
        world.declare_subscriber(keys.all_cmds(RUN), at_world)
        alive_at_world = Collector()
        world.liveliness().declare_subscriber(keys.all_alive(RUN), alive_at_world, history=True)
        own = uav_1.declare_publisher(keys.share(RUN, "uav_1"))
        assert _matched(own), "uav_1 never learned of the subscribers of its own share"
        for key, payload in forged.items():
            uav_1.put(key, payload)
        forged_token = uav_1.liveliness().declare_token(keys.alive(RUN, "uav_0"))
        own.put(b"own share")
        uav_1.put(keys.cmd(RUN, "uav_1"), b"own cmd")
        own_token = uav_1.liveliness().declare_token(keys.alive(RUN, "uav_1"))
        # the control messages were sent after the forged ones, on the same link
        assert at_recorder.wait_for(keys.share(RUN, "uav_1"), b"own share")
        assert at_uav_0.wait_for(keys.share(RUN, "uav_1"), b"own share")
        assert at_world.wait_for(keys.cmd(RUN, "uav_1"), b"own cmd")
        assert alive_at_world.wait_for(keys.alive(RUN, "uav_1"), b"")
        time.sleep(SETTLE_S)
        for where in (at_recorder, at_uav_0, at_world):
            assert not where.payloads() & set(forged.values()), where.got
        assert [k for k, _ in alive_at_world.got] == [keys.alive(RUN, "uav_1")]
        forged_token.undeclare()
        own_token.undeclare()


def test_every_operation_the_nodes_use_goes_through(fleet):
    """What agent/node.py, world/node.py, the recorder and inject do, each once, under the rules."""
    d, _ = fleet
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        _router(stack, d, endpoint)
        world, uav_0, uav_1, recorder, operator = (_client(stack, d, n, endpoint)
                                                   for n in ("world", "uav_0", "uav_1", "recorder", "operator"))
        at_uav_0, at_world, at_recorder, at_operator, at_uav_1 = (Collector() for _ in range(5))
        alive_at_world = Collector()
        uav_0.declare_subscriber(keys.sense(RUN, "uav_0"), at_uav_0)
        uav_0.declare_subscriber(keys.mission_weights(RUN), at_uav_0)
        uav_0.declare_subscriber(keys.faults(RUN), at_uav_0)
        uav_1.declare_subscriber(keys.all_shares(RUN), at_uav_1)
        world.declare_subscriber(keys.all_cmds(RUN), at_world)
        world.liveliness().declare_subscriber(keys.all_alive(RUN), alive_at_world, history=True)
        recorder.declare_subscriber(keys.everything(RUN), at_recorder)
        operator.declare_subscriber(keys.truth(RUN), at_operator)
        uav_0.declare_queryable(keys.map_query(RUN, "uav_0"),
                                lambda q: q.reply(keys.map_query(RUN, "uav_0"), b"map of uav_0"))
        token = uav_0.liveliness().declare_token(keys.alive(RUN, "uav_0"))
        try:
            assert alive_at_world.wait_for(keys.alive(RUN, "uav_0"), b"")
            seen = {str(r.ok.key_expr) for r in uav_1.liveliness().get(keys.all_alive(RUN), timeout=WAIT_S)
                    if r.ok is not None}
            assert seen == {keys.alive(RUN, "uav_0")}
            sends = [(world, keys.sense(RUN, "uav_0"), b"sense", [at_uav_0, at_recorder]),
                     (world, keys.truth(RUN), b"truth", [at_recorder, at_operator]),
                     (uav_0, keys.cmd(RUN, "uav_0"), b"cmd", [at_world, at_recorder]),
                     (uav_0, keys.share(RUN, "uav_0"), b"share", [at_uav_1, at_recorder]),
                     (operator, keys.mission_weights(RUN), b"weights", [at_uav_0, at_recorder]),
                     (operator, keys.faults(RUN), b"faults", [at_uav_0, at_recorder])]
            for session, key, payload, receivers in sends:
                pub = session.declare_publisher(key)
                assert _matched(pub), key  # what swarmtrack inject waits for
                pub.put(payload)
                for r in receivers:
                    assert r.wait_for(key, payload), (key, r.got)
            for asker in (recorder, operator, uav_1):
                replies = list(asker.get(keys.map_query(RUN, "uav_0") + "?terms", timeout=WAIT_S))
                assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"map of uav_0"]
            # and what an agent may not read does not reach it, even where it asked
            uav_1.declare_subscriber(keys.truth(RUN), at_uav_1)
            world.put(keys.truth(RUN), b"truth 2")
            assert at_recorder.wait_for(keys.truth(RUN), b"truth 2")
            time.sleep(SETTLE_S)
            assert b"truth 2" not in at_uav_1.payloads() and b"truth" not in at_uav_1.payloads()
            assert not [r for r in world.get(keys.map_query(RUN, "uav_0"), timeout=1.0) if r.ok is not None]
        finally:
            token.undeclare()


def test_no_certificate_of_the_fleet_no_session(fleet):
    d, other = fleet
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        _router(stack, d, endpoint)
        _client(stack, d, "uav_1", endpoint)  # the control: the fleet's own certificate works
        with pytest.raises(MeshOpenError):
            _client(stack, other, "uav_1", endpoint)
        conf = zenoh.Config()  # trusts the fleet's CA, shows no certificate of its own
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(d / "ca.pem")))
        with pytest.raises(Exception, match="(?i)unable to connect"):
            stack.enter_context(zenoh.open(conf))


# ---------------------------------------------------------------- rate and size limits at the router

def test_every_key_a_node_puts_has_its_limits_and_zenoh_takes_them():
    lim = limits(RUN, TEAM)
    conf = zenoh.Config()
    for key, value in lim.items():
        conf.insert_json5(key, json.dumps(value))
        assert json.loads(conf.get_json(key)) != []
    (item,) = lim["downsampling"]
    assert item["flows"] == ["ingress"] and item["messages"] == ["put"]
    rates = {r["key_expr"]: r["freq"] for r in item["rules"]}
    assert len(rates) == len(item["rules"])  # one rule, one timestamp, per key
    for a in TEAM:
        for key in (keys.share(RUN, a), keys.cmd(RUN, a), keys.sense(RUN, a)):
            assert rates[key] == STEP_KEY_RATE_HZ
    assert rates[keys.truth(RUN)] == STEP_KEY_RATE_HZ
    assert rates[keys.mission_weights(RUN)] == rates[keys.faults(RUN)] == CONTROL_KEY_RATE_HZ
    # every key a node may put (but its edges record, once or twice a run) is rate-limited
    for node, granted in grants(RUN, TEAM).items():
        for op, key in granted:
            if op == "publish" and "/edges/" not in key:
                for concrete in {key.replace("*", a) for a in TEAM}:  # world/sense/* for each agent
                    assert concrete in rates, (node, concrete)
    size = {k: f["size_limit"] for f in lim["low_pass_filter"] for k in f["key_exprs"]}
    assert size[keys.all_shares(RUN)] == SIZE_CAPS["share"] and size[keys.all_cmds(RUN)] == SIZE_CAPS["cmd"]


def test_a_certified_flood_is_cut_at_the_router_and_the_real_traffic_passes(fleet):
    """Issue 29, item 2: a second link with uav_1's certificate floods uav_1's share key; the
    router lets through at most its rate of it, never an oversized payload, and every put of
    uav_1's own link (paced as in lockstep, during the flood) arrives."""
    d, _ = fleet
    endpoint = f"tls/127.0.0.1:{free_port()}"
    share = keys.share(RUN, "uav_1")
    with ExitStack() as stack:
        _router(stack, d, endpoint)
        recorder, real, rogue = (_client(stack, d, n, endpoint) for n in ("recorder", "uav_1", "uav_1"))
        at_recorder = Collector()
        recorder.declare_subscriber(keys.everything(RUN), at_recorder)
        real_pub = real.declare_publisher(share, congestion_control=zenoh.CongestionControl.BLOCK)
        rogue_pub = rogue.declare_publisher(share, congestion_control=zenoh.CongestionControl.BLOCK)
        assert _matched(real_pub) and _matched(rogue_pub)
        rogue_pub.put(b"x" * (SIZE_CAPS["share"] + 1))
        rogue.put(keys.cmd(RUN, "uav_1"), b"y" * (SIZE_CAPS["cmd"] + 1))
        stop = threading.Event()
        real_sent: list[bytes] = []

        def own_link() -> None:
            # paced as a lockstep node is: its next put only once the last one was routed (a
            # node's next share waits for the world's next Sense), then 10 ms of "core step"
            while not stop.is_set():
                real_sent.append(b"real %d" % len(real_sent))
                real_pub.put(real_sent[-1])
                at_recorder.wait_for(share, real_sent[-1])
                time.sleep(0.01)

        sender = threading.Thread(target=own_link)
        sender.start()
        t0, sent = time.monotonic(), 0
        try:
            while time.monotonic() - t0 < 1.0:
                for _ in range(100):
                    rogue_pub.put(b"flood %d" % sent)
                    sent += 1
            elapsed = time.monotonic() - t0
        finally:
            stop.set()
            sender.join(timeout=WAIT_S)
        assert at_recorder.wait_for(share, real_sent[-1])
        time.sleep(SETTLE_S)
        got = at_recorder.payloads()
        flooded = sum(p.startswith(b"flood ") for p in got)
        assert sent > 3 * STEP_KEY_RATE_HZ * elapsed, "the flood was no flood: nothing to cut"
        assert 0 < flooded <= STEP_KEY_RATE_HZ * elapsed + 50, (flooded, sent, elapsed)
        assert set(real_sent) <= got, sorted(set(real_sent) - got)
        assert not any(len(p) > SIZE_CAPS["cmd"] for p in got)
