"""Zenoh sessions over loopback (common/session.py): real Zenoh, explicit 127.0.0.1 endpoints,
multicast scouting off, a free port and a unique run prefix per test, bounded waits."""

import argparse
import json
import threading
import time
import uuid

import pytest
import zenoh

from common import keys
from common import session as ms
from common.edges import EdgeCounters
from common.session import MeshConfig, MeshConfigError, MeshOpenError, SenderQueues


def _run_id():
    return f"test-{uuid.uuid4().hex[:12]}"


def _router_and_client(port):
    router = MeshConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))
    client = MeshConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    return router, client


def _get(conf, key):
    return json.loads(conf.get_json(key))


def _queues(session, key_expr, per_queue):
    """Everything on ``key_expr`` into one bounded queue (kind "any", sender unknown)."""
    queues = SenderQueues(per_queue, EdgeCounters())
    ms.subscribe_edge(session, key_expr, queues, "any", 1 << 20, lambda key, payload: None)
    return queues


def _drain_until(inbox, n, timeout_s=10.0):
    """``(key, payload)`` drained until ``n`` arrived or ``timeout_s`` passed (a bound, not an
    assertion)."""
    items, deadline = [], time.monotonic() + timeout_s
    while len(items) < n and time.monotonic() < deadline:
        inbox.event.wait(max(0.0, deadline - time.monotonic()))
        inbox.event.clear()
        items.extend((key, payload) for _, _, key, payload in inbox.drain())
    return items


def test_two_clients_exchange_through_router_with_block():
    run, port = _run_id(), ms.free_port()
    router, client = _router_and_client(port)
    with ms.open_session(router), ms.open_session(client) as a, ms.open_session(client) as b:
        inbox = _queues(b, keys.all_shares(run), 1000)
        token = b.liveliness().declare_token(keys.alive(run, "b"))  # dropping it would undeclare it
        assert ms.wait_for_liveliness(a, keys.all_alive(run), {"b"}, 10.0) == {"b"}
        pub = ms.declare_publisher(a, keys.share(run, "a"), block=True)
        sent = [f"msg {i}".encode() for i in range(200)]
        for payload in sent:
            pub.put(payload)
        items = _drain_until(inbox, len(sent))
    assert [p for _, p in items] == sent
    assert {k for k, _ in items} == {keys.share(run, "a")}
    assert not inbox.counters.snapshot()  # nothing evicted


def test_liveliness_token_put_and_delete_seen():
    run, port = _run_id(), ms.free_port()
    router, client = _router_and_client(port)
    with ms.open_session(router), ms.open_session(client) as observer:
        with ms.LivelinessWatcher(observer, keys.all_alive(run)) as watch:
            with ms.open_session(client) as a, ms.open_session(client) as c:
                token = a.liveliness().declare_token(keys.alive(run, "uav_a"))
                token_c = c.liveliness().declare_token(keys.alive(run, "uav_c"))  # held until c closes
                assert watch.wait_for({"uav_a", "uav_c"}, 10.0) == {"uav_a", "uav_c"}
                assert ms.wait_for_liveliness(observer, keys.all_alive(run), {"uav_a", "uav_c"}, 10.0) \
                    == {"uav_a", "uav_c"}
                assert watch.gone() == set()
                token.undeclare()
                assert watch.wait_gone("uav_a", 10.0)
                assert watch.alive() == {"uav_c"} and watch.gone() == {"uav_a"}
            # leaving the with block closed c's session: its token goes too
            assert watch.wait_gone("uav_c", 10.0)
            assert watch.alive() == set() and watch.gone() == {"uav_a", "uav_c"}
    assert token_c is not None


def test_a_watcher_keeps_the_ids_its_id_of_names_and_counts_a_return_as_alive():
    """The world's watcher: only agent tokens of its run (``keys.agent_of``), a token that
    comes back is alive again, not gone."""
    run, port = _run_id(), ms.free_port()
    router, client = _router_and_client(port)
    ev = threading.Event()
    with ms.open_session(router), ms.open_session(client) as a, ms.open_session(client) as b:
        with ms.LivelinessWatcher(a, keys.all_alive(run), event=ev, id_of=keys.agent_of) as watch:
            # not an agent id: ignored, no wake-up
            stray = b.liveliness().declare_token(f"{keys.run_prefix(run)}/alive/not an id")
            token = b.liveliness().declare_token(keys.alive(run, "uav_1"))
            assert watch.wait_for({"uav_1"}, 10.0) == {"uav_1"} and ev.is_set()
            token.undeclare()
            assert watch.wait_gone("uav_1", 10.0) and watch.gone() == {"uav_1"}
            token = b.liveliness().declare_token(keys.alive(run, "uav_1"))
            assert watch.wait_for({"uav_1"}, 10.0) == {"uav_1"} and watch.gone() == set()
            stray.undeclare()
            token.undeclare()
            assert watch.wait_gone("uav_1", 10.0)
            assert watch.alive() == set() and watch.gone() == {"uav_1"}


def test_wait_for_liveliness_returns_what_is_alive_on_timeout():
    run, port = _run_id(), ms.free_port()
    router, client = _router_and_client(port)
    with ms.open_session(router), ms.open_session(client) as a:
        token = a.liveliness().declare_token(keys.alive(run, "uav_0"))
        assert ms.wait_for_liveliness(a, keys.all_alive(run), {"uav_0"}, 10.0) == {"uav_0"}
        assert ms.wait_for_liveliness(a, keys.all_alive(run), {"uav_0", "uav_9"}, 0.3) == {"uav_0"}
        token.undeclare()


def test_user_json5_file_is_the_base(tmp_path):
    port = ms.free_port()
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "// a user's own Zenoh file\n"
        "{\n"
        '  mode: "peer",\n'
        f'  listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},\n'
        "  scouting: { multicast: { enabled: false } },\n"
        "  transport: { link: { tx: { lease: 3000 } } },\n"
        '  metadata: { name: "test-peer" },\n'
        "}\n")
    ns = _parse(["--zenoh-config", str(path)])
    mc = ms.mesh_config_from_args(ns)
    assert mc.mode == "peer" and mc.lease_ms is None and mc.config_file == str(path)
    conf = ms.zenoh_config(mc)
    assert _get(conf, "listen/endpoints") == [f"tcp/127.0.0.1:{port}"]
    assert _get(conf, "transport/link/tx/lease") == 3000
    assert _get(conf, "metadata") == {"name": "test-peer"}
    assert _get(conf, "transport/shared_memory/enabled") is True  # the file's (Zenoh's default)
    # explicit options win over the file
    over = ms.zenoh_config(ms.mesh_config_from_args(_parse(
        ["--zenoh-config", str(path), "--lease-ms", "500", "--listen", "tcp/127.0.0.1:0"])))
    assert _get(over, "transport/link/tx/lease") == 500
    assert _get(over, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    # and the file really is what the session runs with: a client reaches the peer on its port
    run = _run_id()
    client = MeshConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    with ms.open_session(mc) as peer, ms.open_session(client) as c:
        inbox = _queues(peer, keys.faults(run), 10)
        token = peer.liveliness().declare_token(keys.alive(run, "peer"))
        assert ms.wait_for_liveliness(c, keys.all_alive(run), {"peer"}, 10.0) == {"peer"}
        ms.declare_publisher(c, keys.faults(run)).put(b"x")
        assert [p for _, p in _drain_until(inbox, 1)] == [b"x"]
        token.undeclare()


def test_file_without_scouting_gets_multicast_off(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "router" }')
    conf = ms.zenoh_config(MeshConfig(mode="router", config_file=str(path)))
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "listen/endpoints") == [ms.ROUTER_DEFAULT_LISTEN]


def test_bad_config_file_named(tmp_path):
    with pytest.raises(MeshConfigError, match="does not exist"):
        ms.zenoh_config(MeshConfig(mode="peer", config_file=str(tmp_path / "missing.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', no_such_key: 1 }")
    with pytest.raises(MeshConfigError, match="bad.json5"):
        ms.zenoh_config(MeshConfig(mode="peer", config_file=str(bad)))


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1", "bogus", "tcp/127.0.0.1:99999", "xyz/1.2.3.4:5",
                                      "tcp/:7447", "", "tcp/127.0.0.1:74a7"])
def test_bad_endpoint_error_names_it(endpoint):
    with pytest.raises(MeshConfigError) as err:
        MeshConfig(connect=(endpoint,))
    assert repr(endpoint) in str(err.value) and "connect" in str(err.value)
    with pytest.raises(MeshConfigError, match="--listen"):
        ms.mesh_config_from_args(_parse(["--mode", "peer", "--listen", endpoint]))


def test_good_endpoints_accepted():
    for endpoint in ("tcp/127.0.0.1:7447", "tcp/[::1]:0", "udp/127.0.0.1:7447", "tcp/localhost:7447",
                     "tcp/127.0.0.1:7447#iface=lo"):
        assert MeshConfig(connect=(endpoint,)).connect == (endpoint,)


def test_other_bad_settings_named():
    with pytest.raises(MeshConfigError, match="mode"):
        MeshConfig(mode="server")
    with pytest.raises(MeshConfigError, match="lease_ms"):
        MeshConfig(lease_ms=0)
    with pytest.raises(MeshConfigError, match="tuple of endpoints"):
        MeshConfig(connect="tcp/127.0.0.1:7447")
    with pytest.raises(MeshConfigError, match="--connect"):
        ms.zenoh_config(MeshConfig(mode="client"))


def test_multicast_off_and_loopback_by_default():
    for mode in ms.MODES:
        mc = MeshConfig(mode=mode, connect=("tcp/127.0.0.1:7447",) if mode == "client" else ())
        conf = ms.zenoh_config(mc)
        assert _get(conf, "mode") == mode
        assert _get(conf, "scouting/multicast/enabled") is False
        assert _get(conf, "transport/link/tx/lease") == 1000
        assert _get(conf, "transport/shared_memory/enabled") is False
    assert _get(ms.zenoh_config(MeshConfig(mode="peer")), "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(ms.zenoh_config(MeshConfig(mode="router")), "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(ms.zenoh_config(MeshConfig(mode="peer", multicast_scouting=True)),
                "scouting/multicast/enabled") is True
    assert _get(ms.zenoh_config(MeshConfig(mode="peer", lease_ms=None)), "transport/link/tx/lease") == 10000
    # only a router that has nobody to scout skips the scouting delay
    default_delay = _get(zenoh.Config(), "scouting/delay")
    assert _get(ms.zenoh_config(MeshConfig(mode="router")), "scouting/delay") == 0 != default_delay
    for mc in (MeshConfig(mode="peer"), MeshConfig(mode="router", connect=("tcp/127.0.0.1:7448",)),
               MeshConfig(mode="router", multicast_scouting=True)):
        assert _get(ms.zenoh_config(mc), "scouting/delay") == default_delay


def test_arguments_to_mesh_config():
    mc = ms.mesh_config_from_args(_parse(["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"]))
    assert mc == MeshConfig(mode="client", connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"))
    mc = ms.mesh_config_from_args(_parse(["--mode", "peer", "--multicast-scouting", "--lease-ms", "250"]))
    assert mc == MeshConfig(mode="peer", multicast_scouting=True, lease_ms=250)


def test_client_without_router_fails_clearly():
    port = ms.free_port()
    with pytest.raises(MeshOpenError, match=f"127.0.0.1:{port}"):
        ms.open_session(MeshConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))


def test_free_port_is_bindable_loopback():
    import socket
    port = ms.free_port()
    assert 0 < port < 65536
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_sender_queues_from_many_threads_lose_nothing_and_keep_each_senders_order():
    queues = SenderQueues(100000, EdgeCounters(), senders=[f"t{t}" for t in range(4)])

    def work(t):
        for i in range(2000):
            queues.put("any", f"t{t}", f"k{t}", bytes(str(i), "ascii"))

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    got = []
    while any(th.is_alive() for th in threads):
        got.extend(queues.drain())
    for th in threads:
        th.join()
    got.extend(queues.drain())
    assert len(got) == 8000 and not queues.counters.snapshot()
    for t in range(4):
        assert [int(p) for _, who, _, p in got if who == f"t{t}"] == list(range(2000))


def _parse(argv):
    parser = argparse.ArgumentParser()
    ms.add_mesh_arguments(parser)
    return parser.parse_args(argv)


def test_wake_when_sets_the_event_once_every_awaited_sender_has_a_payload():
    q = SenderQueues(8, EdgeCounters(), senders=("a", "b", "c"))
    q.put("share", "c", "k/c", b"early")  # queued before the wait began: counts
    q.event.clear()
    q.wake_when({"a", "b", "c"})
    assert not q.event.is_set()
    q.put("share", "a", "k/a", b"1")
    q.put("share", "zz", "k/zz", b"unknown sender")  # not awaited, wakes nobody
    q.put("share", "a", "k/a", b"2")
    assert not q.event.is_set()
    q.put("share", "b", "k/b", b"3")
    assert q.event.is_set()
    assert sorted(p for _, _, _, p in q.drain()) == sorted([b"1", b"2", b"3", b"early", b"unknown sender"])
    # back to every arrival
    q.event.clear()
    q.wake_when(None)
    q.put("share", "zz", "k/zz", b"x")
    assert q.event.is_set()
    # nothing awaited: set at once
    q.event.clear()
    q.wake_when(())
    assert q.event.is_set()


def test_a_liveliness_watcher_sets_its_event_when_a_token_comes_and_goes():
    run, port = _run_id(), ms.free_port()
    router, client = _router_and_client(port)
    ev = threading.Event()
    with ms.open_session(router), ms.open_session(client) as a, ms.open_session(client) as b:
        with ms.LivelinessWatcher(a, keys.all_alive(run), event=ev) as watcher:
            token = b.liveliness().declare_token(keys.alive(run, "b"))
            assert ev.wait(10.0) and watcher.wait_for({"b"}, 10.0) == {"b"}
            ev.clear()
            token.undeclare()
            assert ev.wait(10.0) and watcher.wait_gone("b", 10.0)
