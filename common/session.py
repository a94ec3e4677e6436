"""Zenoh sessions: configuration, opening, and the small receive-path helpers. The only module
that opens Zenoh sessions.

Defaults that keep a run on loopback (Zenoh's own defaults leak onto the network, see
docs/zenoh.md):

- multicast scouting OFF unless asked for (Zenoh turns it on in every mode);
- a peer with no listen endpoint listens on ``tcp/127.0.0.1:0`` (Zenoh: ``tcp/[::]:0``), a router
  on ``tcp/127.0.0.1:7447`` (Zenoh: ``tcp/[::]:7447``);
- gossip scouting stays on for peers (Zenoh's default): it only travels over links a peer
  already has and advertises the endpoints it listens on, so peers that connect to one router
  or peer find each other without multicast;
- ``transport/link/tx/lease`` 1000 ms, so a frozen or partitioned process is noticed in about
  a second (Zenoh: 10 s);
- shared memory OFF (Zenoh 1.10 turns it on, with a 16 MiB pool per session in ``/dev/shm``
  for every message over 3 KiB): it gives no speed on our message sizes, costs every process
  its pool, makes every agent map every peer's pool and leaves the pools behind in ``/dev/shm``
  when a process is killed (docs/benchmarks.md). A ``config_file`` decides for itself.
- a router that connects to nobody and scouts no multicast opens without Zenoh's 500 ms
  ``scouting/delay`` (there is nobody for it to wait for).

A user's own Zenoh JSON5 file (``config_file``) is the base; only what the :class:`MeshConfig`
states explicitly is inserted over it (non-empty ``connect``/``listen``, ``multicast_scouting``
when true, ``lease_ms`` when not None, and ``mode``). The loopback defaults above fill in only
what the file leaves unset.

Secure profile (``MeshConfig.tls``, ``--tls-dir DIR --tls-name NAME``): mutual TLS with a fleet
CA (docs/zenoh.md, "TLS"). Every endpoint must then be ``tls/`` (or ``quic/``): a plain
``tcp``/``udp`` one is refused, and a secure peer or router with no listen endpoint listens on
``tls/127.0.0.1:0`` / ``tls/127.0.0.1:7447``, never on Zenoh's plain default. Keys are given as
FILES, never inline (Zenoh logs inline keys when a connection fails); a key file that the group
or others may read is refused before anything opens. ``MeshConfig.access_control`` is Zenoh's
``access_control`` object, carried by the router (``common.access``). A connecting session
verifies the name it connects to (``verify_name_on_connect``) against a certificate that must
carry serverAuth: only a router-profile certificate can listen (``experiments.fleet.certs``), so
a node's stolen key cannot pose as the router.

Shutdown: always open sessions in a ``with open_session(mc) as session:`` block (or call
``session.close()`` in a ``finally``). A session left open with a Python-callback subscriber
keeps the interpreter from exiting at the end of the program -- the process hangs instead of
ending, and ``atexit`` handlers cannot help because the callback thread is joined first.
Never fork after a session is open (start children with ``subprocess`` or the ``spawn``
multiprocessing context).

Lifetimes (measured on 1.10.2): a ``LivelinessToken`` is undeclared as soon as the Python object
is dropped -- keep a reference for as long as the process should look alive. Callback
subscribers and queryables are the opposite: they stay declared after the Python object is
dropped, until ``undeclare()`` or the session closes.

Callbacks: each callback subscriber runs on its own thread, and a slow callback (or a full
``FifoChannel``) stalls the session's receiving. Callbacks therefore only enqueue into an
:class:`SenderQueues` (:func:`subscribe_edge`: size checked from the payload's length before
it is copied, one bounded queue per kind and sender); the node drains it once per step on its
main thread.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Collection

import zenoh

from common.edges import UNKNOWN, EdgeCounters
from common.keys import is_valid_id

MODES = ("peer", "client", "router")
PEER_DEFAULT_LISTEN = "tcp/127.0.0.1:0"
ROUTER_DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_LEASE_MS = 1000

_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)(?P<meta>\?[^#]*)?(?P<cfg>#.*)?")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_SECURE_PROTOCOLS = ("tls", "quic")
PEER_SECURE_LISTEN = "tls/127.0.0.1:0"
ROUTER_SECURE_LISTEN = "tls/127.0.0.1:7447"
_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%a-zA-Z]+\]|[A-Za-z0-9_.\-]+):(?P<port>[0-9]{1,5})")


class MeshConfigError(ValueError):
    """A mesh configuration that cannot work (bad mode, endpoint, file, lease); names it."""


class MeshOpenError(ConnectionError):
    """Zenoh refused to open the session (e.g. client mode and no router reachable)."""


def validate_endpoint(endpoint: object, where: str = "endpoint") -> str:
    """Return ``endpoint`` if it is a Zenoh locator such as ``tcp/127.0.0.1:7447``.

    Raises MeshConfigError naming the endpoint and ``where`` it came from (``--connect``, ...).
    """
    def bad(problem: str) -> MeshConfigError:
        return MeshConfigError(f"bad Zenoh endpoint {endpoint!r} in {where}: {problem}")

    if not isinstance(endpoint, str):
        raise bad("not a string")
    m = _ENDPOINT.fullmatch(endpoint)
    if m is None:
        raise bad("expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    proto, addr = m["proto"], m["addr"]
    if proto in _IP_PROTOCOLS:
        hp = _HOST_PORT.fullmatch(addr)
        if hp is None:
            raise bad(f"expected {proto}/<host>:<port> (IPv6 hosts in brackets)")
        if int(hp["port"]) > 65535:
            raise bad(f"port {hp['port']} > 65535")
    elif proto not in _OTHER_PROTOCOLS:
        raise bad(f"unknown protocol {proto!r} (known: {', '.join(_IP_PROTOCOLS + _OTHER_PROTOCOLS)})")
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
    except Exception as e:  # noqa: BLE001 - Zenoh's own parser has the last word
        raise bad(f"rejected by Zenoh: {e}") from None
    return endpoint


@dataclass(frozen=True)
class TlsFiles:
    """One node's mutual-TLS files: the fleet CA's certificate, the node's certificate (its
    common name is the node's name in the access rules) and the node's private key, all PEM."""

    ca_pem: str
    cert_pem: str
    key_pem: str


def tls_files_in(directory: str | Path, name: str) -> TlsFiles:
    """The files of node ``name`` in a fleet directory: ``ca.pem``, ``<name>.pem``, ``<name>.key``."""
    d = Path(directory)
    return TlsFiles(str(d / "ca.pem"), str(d / f"{name}.pem"), str(d / f"{name}.key"))


def _check_tls_files(tls: TlsFiles) -> None:
    """Raise MeshConfigError naming the file if one is missing or unreadable, or the key is
    readable by its group or others (as ssh does: a key others can read is no secret)."""
    for what, path in (("CA certificate", tls.ca_pem), ("certificate", tls.cert_pem), ("private key", tls.key_pem)):
        p = Path(path)
        if not p.is_file():
            raise MeshConfigError(f"TLS {what} {path!r} does not exist (with --tls-dir DIR --tls-name NAME: "
                                  "DIR/ca.pem, DIR/NAME.pem, DIR/NAME.key; swarmtrack certs issue DIR NAME)")
        try:
            with open(p, "rb"):
                pass
        except OSError as e:
            raise MeshConfigError(f"TLS {what} {path!r} cannot be read: {e.strerror or e}") from None
    mode = Path(tls.key_pem).stat().st_mode & 0o777
    if mode & 0o077:
        raise MeshConfigError(f"TLS private key {tls.key_pem!r} is readable by others (mode {mode:o}): "
                              f"chmod 600 {tls.key_pem}")


@dataclass(frozen=True)
class MeshConfig:
    """How a process joins the mesh.

    Attributes
    ----------
    mode : "peer", "client" or "router"
    connect, listen : tuple of Zenoh endpoints (``tcp/127.0.0.1:7447``)
    multicast_scouting : bool
        Enable UDP multicast discovery (off by default: it leaves loopback).
    config_file : str or None
        A user's Zenoh JSON5 file used as the base configuration.
    lease_ms : int or None
        ``transport/link/tx/lease``; None keeps the file's (or Zenoh's 10 s) value.
    tls : TlsFiles or None
        Mutual TLS with these files (the secure profile); every endpoint must be ``tls/``.
    access_control : dict or None
        Zenoh's ``access_control`` object (a router's rules, ``common.access``).
    limits : dict or None
        Zenoh's ``downsampling`` and ``low_pass_filter`` lists by key (a router's rate and size
        limits, ``common.access.limits``).
    """

    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str | None = None
    lease_ms: int | None = DEFAULT_LEASE_MS
    tls: TlsFiles | None = None
    access_control: dict | None = None
    limits: dict | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise MeshConfigError(f"bad Zenoh mode {self.mode!r}: expected one of {', '.join(MODES)}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (tuple, list)):
                raise MeshConfigError(f"{name} must be a tuple of endpoints (got {value!r})")
            object.__setattr__(self, name, tuple(validate_endpoint(e, name) for e in value))
        if not isinstance(self.multicast_scouting, bool):
            raise MeshConfigError(f"multicast_scouting must be a bool (got {self.multicast_scouting!r})")
        if self.config_file is not None and not isinstance(self.config_file, (str, Path)):
            raise MeshConfigError(f"config_file must be a path (got {self.config_file!r})")
        if self.config_file is not None:
            object.__setattr__(self, "config_file", str(self.config_file))
        lease = self.lease_ms
        if lease is not None and (isinstance(lease, bool) or not isinstance(lease, int) or lease <= 0):
            raise MeshConfigError(f"lease_ms must be a positive integer or None (got {self.lease_ms!r})")
        if self.tls is not None and not isinstance(self.tls, TlsFiles):
            raise MeshConfigError(f"tls must be a TlsFiles (got {self.tls!r})")
        if self.access_control is not None and not isinstance(self.access_control, dict):
            raise MeshConfigError(f"access_control must be a dict (got {self.access_control!r})")
        if self.limits is not None and (not isinstance(self.limits, dict)
                                        or not set(self.limits) <= {"downsampling", "low_pass_filter"}):
            raise MeshConfigError(f"limits must be a dict of downsampling and low_pass_filter (got {self.limits!r})")
        if self.tls is not None:
            for name in ("connect", "listen"):
                for endpoint in getattr(self, name):
                    _require_secure(endpoint, name)


def _require_secure(endpoint: str, where: str) -> None:
    proto = endpoint.split("/", 1)[0]
    if proto not in _SECURE_PROTOCOLS:
        raise MeshConfigError(f"endpoint {endpoint!r} in {where} is plain {proto}: with TLS every endpoint "
                              f"must be tls/HOST:PORT (or quic/)")


def _endpoints(value: Any, mode: str) -> list[str]:
    """The endpoints of a ``listen``/``connect`` value for ``mode`` (a list, or one list per mode)."""
    if isinstance(value, dict):
        value = value.get(mode)
    return [e for e in value or () if isinstance(e, str)]


def _load_file(path: str) -> zenoh.Config:
    if not Path(path).is_file():
        raise MeshConfigError(f"Zenoh config file {path!r} does not exist")
    try:
        return zenoh.Config.from_file(path)
    except Exception as e:  # noqa: BLE001
        raise MeshConfigError(f"Zenoh config file {path!r} is invalid: {e}") from None


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as e:  # noqa: BLE001
        raise MeshConfigError(f"Zenoh rejected {key} = {value!r}: {e}") from None


def zenoh_config(mc: MeshConfig) -> zenoh.Config:
    """The Zenoh configuration of ``mc`` (see the module docstring for what is inserted)."""
    conf = _load_file(mc.config_file) if mc.config_file is not None else zenoh.Config()
    unset_listen = zenoh.Config().get_json("listen/endpoints")
    _insert(conf, "mode", mc.mode)
    if mc.connect:
        _insert(conf, "connect/endpoints", list(mc.connect))
    if mc.listen:
        _insert(conf, "listen/endpoints", list(mc.listen))
    elif conf.get_json("listen/endpoints") == unset_listen:
        secure = mc.tls is not None
        if mc.mode == "peer":
            _insert(conf, "listen/endpoints", [PEER_SECURE_LISTEN if secure else PEER_DEFAULT_LISTEN])
        elif mc.mode == "router":
            _insert(conf, "listen/endpoints", [ROUTER_SECURE_LISTEN if secure else ROUTER_DEFAULT_LISTEN])
    if mc.tls is not None:
        _insert_tls(conf, mc)
    if mc.access_control is not None:
        _insert(conf, "access_control", mc.access_control)
    for key, value in (mc.limits or {}).items():
        _insert(conf, key, value)
    if mc.multicast_scouting:
        _insert(conf, "scouting/multicast/enabled", True)
    elif json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        _insert(conf, "scouting/multicast/enabled", False)
    if mc.lease_ms is not None:
        _insert(conf, "transport/link/tx/lease", mc.lease_ms)
    if mc.config_file is None:
        _insert(conf, "transport/shared_memory/enabled", False)  # see the module docstring
        if mc.mode == "router" and not mc.connect and not mc.multicast_scouting:
            # opening waits scouting/delay (500 ms) for peers to be scouted: a router that
            # only listens has none to find
            _insert(conf, "scouting/delay", 0)
    if (mc.mode == "client" and not json.loads(conf.get_json("connect/endpoints"))
            and json.loads(conf.get_json("scouting/multicast/enabled")) is False):
        raise MeshConfigError("client mode needs a router to connect to: give --connect tcp/HOST:PORT "
                              "(or --multicast-scouting, or a --zenoh-config that sets connect/endpoints)")
    return conf


def _insert_tls(conf: zenoh.Config, mc: MeshConfig) -> None:
    """The mTLS settings of docs/zenoh.md "TLS", after checking the files; every
    endpoint of the result (a ``config_file``'s too) must be secure."""
    tls = mc.tls
    _check_tls_files(tls)
    settings: dict[str, Any] = {"root_ca_certificate": tls.ca_pem, "enable_mtls": True,
                                "verify_name_on_connect": True, "close_link_on_expiration": True,
                                # a listener's pair connects too (a router to another router)
                                "connect_private_key": tls.key_pem, "connect_certificate": tls.cert_pem}
    if mc.mode != "client":
        settings.update(listen_private_key=tls.key_pem, listen_certificate=tls.cert_pem)
    for key, value in settings.items():
        _insert(conf, f"transport/link/tls/{key}", value)
    for name in ("connect", "listen"):
        for endpoint in _endpoints(json.loads(conf.get_json(f"{name}/endpoints")), mc.mode):
            _require_secure(endpoint, f"{name}/endpoints" + (f" of {mc.config_file}" if mc.config_file else ""))


def _init_zenoh_log() -> None:
    """Zenoh's own log, only if ``RUST_LOG`` asks for it: a refused TLS link says why only there."""
    try:
        zenoh.try_init_log_from_env()
    except Exception:  # noqa: BLE001 - already set up by the program: keep its choice
        pass


def _tls_hint(mc: MeshConfig) -> str:
    """What to check when a secure session failed to open (Zenoh only says "Unable to connect";
    the reason is in its log, ``RUST_LOG=warn``)."""
    tls = mc.tls
    return (f"; with TLS check that the router listens on tls/ at that address, that {tls.cert_pem} is "
            f"signed by the CA the router trusts (this node trusts {tls.ca_pem}), is not expired and is "
            f"the certificate of {tls.key_pem}, and that the router's certificate is a router's (serverAuth: "
            "swarmtrack certs check DIR NAME prints the profile) and names the host in --connect "
            "(set RUST_LOG=warn to see Zenoh's reason)")


def open_session(mc: MeshConfig) -> zenoh.Session:
    """Open a Zenoh session for ``mc``; use as ``with open_session(mc) as session:``.

    Raises MeshConfigError for a bad configuration, MeshOpenError when Zenoh cannot open it.
    """
    conf = zenoh_config(mc)
    if mc.tls is not None:
        _init_zenoh_log()
    try:
        return zenoh.open(conf)
    except Exception as e:  # noqa: BLE001
        where = f"connect={list(mc.connect)} listen={list(mc.listen)}"
        if mc.config_file:
            where += f" config_file={mc.config_file!r}"
        hint = _tls_hint(mc) if mc.tls is not None else ""
        raise MeshOpenError(f"could not open a Zenoh {mc.mode} session ({where}): {e}{hint}") from None


# ---------------------------------------------------------------- command line

def add_mesh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--mode --connect --listen --zenoh-config --multicast-scouting --lease-ms --tls-dir --tls-name``."""
    g = parser.add_argument_group("Zenoh mesh")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="Zenoh mode (default: the --zenoh-config file's, else client)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; peer default tcp/127.0.0.1:0)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 configuration file used as the base")
    g.add_argument("--multicast-scouting", action="store_true",
                   help="enable UDP multicast discovery (leaves loopback; off by default)")
    g.add_argument("--lease-ms", type=int, default=None, metavar="MS",
                   help=f"link lease (default {DEFAULT_LEASE_MS}; with --zenoh-config: the file's)")
    g.add_argument("--tls-dir", default=None, metavar="DIR",
                   help="mutual TLS with the fleet files DIR/ca.pem, DIR/NAME.pem, DIR/NAME.key "
                        "(swarmtrack certs); every endpoint must then be tls/HOST:PORT")
    g.add_argument("--tls-name", default=None, metavar="NAME",
                   help="this node's certificate name in --tls-dir (e.g. uav_3, world)")


def mesh_config_from_args(ns: argparse.Namespace) -> MeshConfig:
    """The :class:`MeshConfig` of parsed :func:`add_mesh_arguments` options.

    With ``--zenoh-config``, options not given keep the file's values (mode, lease).
    """
    config_file = ns.zenoh_config
    mode = ns.mode
    if mode is None:
        mode = "client"
        if config_file is not None:
            file_mode = json.loads(_load_file(config_file).get_json("mode"))
            mode = file_mode if file_mode in MODES else "client"
    for flag, endpoints in (("--connect", ns.connect), ("--listen", ns.listen)):
        for endpoint in endpoints or ():
            validate_endpoint(endpoint, flag)
    lease_ms = ns.lease_ms
    if lease_ms is None and config_file is None:
        lease_ms = DEFAULT_LEASE_MS
    tls_dir, tls_name = getattr(ns, "tls_dir", None), getattr(ns, "tls_name", None)
    if (tls_dir is None) != (tls_name is None):
        raise MeshConfigError("--tls-dir and --tls-name go together (the fleet directory and this node's name)")
    tls = None
    if tls_dir is not None:
        if not is_valid_id(tls_name):
            raise MeshConfigError(f"--tls-name {tls_name!r}: expected a node name such as uav_3 or world")
        tls = tls_files_in(tls_dir, tls_name)
    return MeshConfig(mode=mode, connect=tuple(ns.connect or ()), listen=tuple(ns.listen or ()),
                      multicast_scouting=bool(ns.multicast_scouting), config_file=config_file,
                      lease_ms=lease_ms, tls=tls)


def node_exit_code(prog: str, body: Callable[[], int]) -> int:
    """A node's ``main``: ``body()``, with a bad scenario (``common.config.exit_code_of``: exit
    2), an option it refuses (a ``SystemExit`` with a message: exit 2) and a mesh that cannot be
    configured (exit 2) or opened (exit 1: a refused certificate, no router) said in one line
    on stderr instead of a traceback."""
    from common.config import exit_code_of

    try:
        return exit_code_of(prog, body)
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        print(f"{prog}: {exc.code}", file=sys.stderr)  # an option the node refuses: a usage error
        return 2
    except MeshConfigError as exc:
        print(f"{prog}: bad mesh configuration: {exc}", file=sys.stderr)
        return 2
    except MeshOpenError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1


# ---------------------------------------------------------------- helpers

def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read, release)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def declare_publisher(session: zenoh.Session, key_expr: str, *, block: bool = True,
                      express: bool = False) -> zenoh.Publisher:
    """A publisher with congestion control BLOCK (default) or DROP.

    Use BLOCK for every message a lockstep step waits for: DROP loses messages silently under load.
    """
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    return session.declare_publisher(key_expr, congestion_control=cc, express=express)


def _last_chunk(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def wait_for_liveliness(session: zenoh.Session, key_expr: str, expected: set[str], timeout_s: float,
                        poll_s: float = 0.05) -> set[str]:
    """Poll liveliness tokens on ``key_expr`` until every id of ``expected`` is alive or
    ``timeout_s`` passed; return the ids (last key chunk) alive at the last poll.

    The caller compares the result with ``expected``; an empty ``expected`` polls once.
    """
    deadline = time.monotonic() + float(timeout_s)
    while True:
        remaining = deadline - time.monotonic()
        seen: set[str] = set()
        for reply in session.liveliness().get(key_expr, timeout=max(0.05, min(remaining, 1.0))):
            if reply.ok is not None:
                seen.add(_last_chunk(str(reply.ok.key_expr)))
        if set(expected) <= seen or time.monotonic() + poll_s >= deadline:
            return seen
        time.sleep(poll_s)


class SenderQueues:
    """Bounded queues per ``(kind, sender)`` between Zenoh callbacks and a node's main loop, so
    that a flood from one sender can never evict another sender's message.

    Senders outside ``senders`` share the queue of :data:`common.edges.UNKNOWN` (made-up ids
    cannot grow memory). A full queue drops its OLDEST payload (the newest are the useful
    ones), counted ``evicted`` in ``counters``. ``event`` is set on every arrival, unless
    :meth:`wake_when` names the senders a waiter needs: then only once each of them has
    had an arrival (one wake-up per lockstep step instead of one per message).
    """

    def __init__(self, per_queue: int, counters: EdgeCounters, senders: Collection[str] = (),
                 event: threading.Event | None = None):
        if isinstance(per_queue, bool) or not isinstance(per_queue, int) or per_queue < 1:
            raise ValueError(f"per_queue must be a positive integer (got {per_queue!r})")
        self.per_queue = per_queue
        self.counters = counters
        self.senders = frozenset(senders)
        self.event = event if event is not None else threading.Event()
        self._lock = threading.Lock()
        self._queues: dict[tuple[str, str], deque[tuple[str, bytes]]] = {}
        self._awaited: set[str] | None = None
        self._count = 0  # payloads queued, over every queue

    def wake_when(self, senders: Collection[str] | None) -> None:
        """Set ``event`` only once every one of ``senders`` has a payload queued (any kind;
        those already queued count; an empty collection sets it at once); None: on every
        arrival again. The waiter re-checks what it drained: a payload that turns out not to
        be the awaited one (malformed, refused) only means it waits again."""
        with self._lock:
            if senders is None:
                self._awaited = None
                return
            queued = {who for (_, who), q in self._queues.items() if q}
            self._awaited = {self.bucket(s) for s in senders} - queued
            done = not self._awaited
        if done:
            self.event.set()

    def bucket(self, sender: str | None) -> str:
        """The queue's sender for a claimed ``sender`` (None: cannot tell)."""
        return sender if sender in self.senders else UNKNOWN

    def put(self, kind: str, sender: str | None, key: str, payload: bytes) -> None:
        """Queue ``payload`` (that came on ``key``) for ``(kind, bucket(sender))``."""
        who = sender if sender in self.senders else UNKNOWN
        with self._lock:
            q = self._queues.get((kind, who))
            if q is None:
                q = self._queues[(kind, who)] = deque()
            if len(q) >= self.per_queue:
                q.popleft()
                self.counters.add(kind, who, "evicted")
            else:
                self._count += 1
            q.append((key, payload))
            awaited = self._awaited
            if awaited is not None:
                awaited.discard(who)
                if awaited:
                    return
        # set already: a waiter clears it before it drains, so this arrival is seen either way
        if not self.event.is_set():
            self.event.set()

    def drain(self) -> list[tuple[str, str, str, bytes]]:
        """Every queued ``(kind, sender, key, payload)``, by kind and sender, oldest first per queue."""
        with self._lock:
            if not self._count:
                return []
            out = [(kind, who, key, p) for (kind, who), q in sorted(self._queues.items()) for key, p in q]
            for q in self._queues.values():
                q.clear()
            self._count = 0
        return out

    def __len__(self) -> int:
        with self._lock:
            return sum(len(q) for q in self._queues.values())


def subscribe_edge(session: zenoh.Session, key_expr: str, queues: SenderQueues, kind: str, cap_bytes: int,
                   sender_of: Callable[[str, bytes | None], str | None], **options: Any) -> zenoh.Subscriber:
    """A subscriber that checks each PUT sample's size before copying it, then queues it by sender.

    Every sample is of ``kind``, with the size cap ``cap_bytes``; ``sender_of(key, payload)``
    names the sender, first with ``payload=None`` (for a payload over its cap, counted
    ``oversized``: from the key alone), then with the bytes. DELETE samples are skipped;
    ``options`` go to ``declare_subscriber``. The callback runs once per message of every
    peer: nothing is looked up or checked in it but the sample itself.
    """
    put_kind = zenoh.SampleKind.PUT
    counters = queues.counters
    put = queues.put

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != put_kind:
            return
        key = str(sample.key_expr)
        payload = sample.payload
        if len(payload) > cap_bytes:  # ZBytes knows its length: nothing is copied
            counters.add(kind, queues.bucket(sender_of(key, None)), "oversized")
            return
        payload = payload.to_bytes()
        put(kind, sender_of(key, payload), key, payload)

    return session.declare_subscriber(key_expr, on_sample, **options)


class LivelinessWatcher:
    """The set of live ids under a liveliness key expression, kept current by a liveliness
    subscriber with history (tokens that exist at declaration count as alive): the one
    watcher of the team's tokens (the world's roster, an agent's wait for its peers, the
    launcher's start).

    ``alive()`` the current set; ``gone()`` the ids seen alive that are not any more (a token
    declared while the history query is in flight is reported twice by Zenoh; the duplicate
    is dropped here); ``wait_for(expected, timeout_s)`` blocks until all of ``expected`` are
    alive; ``event``, if given, is set on every transition (a node waiting on one event for
    messages and departures alike). ``id_of`` maps a token's key to its id, None to ignore
    the token (default: the key's last chunk). Use as a context manager or call
    :meth:`close` (before the session closes, or let the session do it).
    """

    def __init__(self, session: zenoh.Session, key_expr: str, event: threading.Event | None = None,
                 id_of: Callable[[str], str | None] = _last_chunk):
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._seen: set[str] = set()
        self._id_of = id_of
        self._event = event  # also set on every transition: a waiter on it needs no polling
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        who = self._id_of(str(sample.key_expr))
        if who is None:
            return
        is_alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            # history and live declarations can both report one token: keep transitions only
            if is_alive == (who in self._alive):
                return
            if is_alive:
                self._alive.add(who)
                self._seen.add(who)
            else:
                self._alive.discard(who)
            self._cond.notify_all()
        if self._event is not None:
            self._event.set()

    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    def gone(self) -> frozenset[str]:
        """The ids whose token was seen and is not alive now (an id never seen is not gone)."""
        with self._cond:
            return frozenset(self._seen - self._alive)

    def wait_for(self, expected: set[str], timeout_s: float) -> frozenset[str]:
        """Wait until ``expected`` are all alive (or timeout); return the live set then."""
        with self._cond:
            self._cond.wait_for(lambda: set(expected) <= self._alive, timeout=max(0.0, float(timeout_s)))
            return frozenset(self._alive)

    def wait_gone(self, who: str, timeout_s: float) -> bool:
        """Wait until ``who`` is not alive; True if it went (or never was)."""
        with self._cond:
            return self._cond.wait_for(lambda: who not in self._alive, timeout=max(0.0, float(timeout_s)))

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> "LivelinessWatcher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
