"""Two "hosts" on one machine for tests: Linux network namespaces joined by a veth pair.

Needs root and iproute2 (``ip``); :func:`unavailable_reason` says why not, for a skip. Every
name carries this process's PID and a random tag (``st-<pid>-<tag>-a``; those of a dead PID
are removed before new ones are made), the /30 subnet (10.213.X.Y/30) exists only
inside the namespaces made here, and :meth:`TwoHosts.close` kills whatever still runs in
them (by PID, as ``ip netns pids`` lists them) and deletes both namespaces, which removes
the veth pair with them. Nothing here touches the host's own network namespace.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import signal
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

IP_TIMEOUT_S = 10.0
# iproute2's "radio-like" cap of docs/onboard.md: 2 Mbit/s, 32 kbit bucket, 200 ms queue
RADIO_TBF = ("rate", "2mbit", "burst", "32kbit", "latency", "200ms")


class NetnsError(RuntimeError):
    """An ``ip``/``tc`` command failed; the message has the command and its stderr."""


def unavailable_reason() -> str | None:
    """Why namespaces cannot be made here (not root, no ``ip``), or None."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "network namespaces need root (this test runs as uid %s)" % (os.geteuid() if hasattr(os, "geteuid")
                                                                            else "?")
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not on PATH"
    return None


def run_ip(*args: str) -> str:
    """``ip ARGS``, bounded; its stdout."""
    cmd = ["ip", *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise NetnsError(f"{' '.join(cmd)}: no answer within {IP_TIMEOUT_S} s") from None
    if done.returncode != 0:
        raise NetnsError(f"{' '.join(cmd)}: exit {done.returncode}: {done.stderr.strip()}")
    return done.stdout


def pids_in(ns: str) -> list[int]:
    """The PIDs of the processes inside namespace ``ns`` (``ip netns pids``)."""
    return [int(p) for p in run_ip("netns", "pids", ns).split()]


def namespace_of(pid: int) -> str:
    """The name of the namespace process ``pid`` is in ("" for the host's)."""
    return run_ip("netns", "identify", str(pid)).strip()


STALE = re.compile(r"st-(\d+)-[0-9a-f]{4}-[ab]")


def remove_stale() -> list[str]:
    """Delete the namespaces of this module whose creating process is gone (a test run killed
    before its teardown); returns their names. Namespaces of live processes are left alone."""
    gone = []
    for line in run_ip("netns", "list").splitlines():
        name = line.split(" ", 1)[0]
        m = STALE.fullmatch(name)
        if m is not None and not Path(f"/proc/{m.group(1)}").exists():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=IP_TIMEOUT_S)
            gone.append(name)
    return gone


@dataclass
class Host:
    """One side: its namespace, its veth end and that end's IPv4 address."""

    ns: str
    dev: str
    address: str

    def exec_args(self, *cmd: str) -> list[str]:
        """``ip netns exec NS CMD...``: ``ip`` enters the namespace and then execs CMD, so
        the PID of the Popen is CMD's own."""
        return ["ip", "netns", "exec", self.ns, *cmd]

    def shape(self, *tbf: str) -> None:
        """A token-bucket qdisc on this side's veth end: caps what this side SENDS."""
        run_ip("netns", "exec", self.ns, "tc", "qdisc", "add", "dev", self.dev, "root", "tbf", *tbf)

    def qdisc(self) -> str:
        return run_ip("netns", "exec", self.ns, "tc", "qdisc", "show", "dev", self.dev)


@dataclass
class TwoHosts:
    """Namespaces ``a`` and ``b`` joined by one veth pair with a /30 between them.

    Use as ``with TwoHosts.create() as hosts:``; :meth:`close` runs even when the body fails.
    """

    a: Host
    b: Host
    started: list[subprocess.Popen] = field(default_factory=list)

    @classmethod
    def create(cls) -> "TwoHosts":
        """Make both namespaces, the veth pair, the addresses, ``lo`` and the veth ends up.

        Raises NetnsError (after removing what was made) if a step fails.
        """
        remove_stale()
        pid, tag = os.getpid(), uuid.uuid4().hex[:4]
        octet, quad = random.randrange(256), 4 * random.randrange(64)
        # interface names are at most 15 characters: "stv" + pid (<= 7 digits) + 4 hex + side
        a = Host(f"st-{pid}-{tag}-a", f"stv{pid}{tag}a"[-15:], f"10.213.{octet}.{quad + 1}")
        b = Host(f"st-{pid}-{tag}-b", f"stv{pid}{tag}b"[-15:], f"10.213.{octet}.{quad + 2}")
        hosts = cls(a, b)
        made: list[str] = []
        try:
            for h in (a, b):
                run_ip("netns", "add", h.ns)
                made.append(h.ns)
            # made inside a with its peer inside b: the pair never exists in the host's namespace
            run_ip("-n", a.ns, "link", "add", a.dev, "type", "veth", "peer", "name", b.dev, "netns", b.ns)
            for h in (a, b):
                run_ip("-n", h.ns, "addr", "add", f"{h.address}/30", "dev", h.dev)
                run_ip("-n", h.ns, "link", "set", "lo", "up")
                run_ip("-n", h.ns, "link", "set", h.dev, "up")
        except BaseException:
            for ns in made:
                subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=IP_TIMEOUT_S)
            raise
        return hosts

    def start(self, host: Host, cmd: list[str], log: Path, env: dict[str, str] | None = None,
              cwd: Path | None = None) -> subprocess.Popen:
        """Start ``cmd`` inside ``host``'s namespace, stdout and stderr to ``log``; kept for :meth:`close`."""
        with open(log, "wb") as f:
            proc = subprocess.Popen(host.exec_args(*cmd), stdin=subprocess.DEVNULL, stdout=f,
                                    stderr=subprocess.STDOUT, env=env, cwd=cwd)
        self.started.append(proc)
        return proc

    def close(self) -> None:
        """Kill (SIGKILL, by PID) what this started and whatever else runs in the namespaces,
        then delete both namespaces (the veth pair goes with them)."""
        for proc in self.started:
            if proc.poll() is None:
                proc.kill()
                try:
                    proc.wait(timeout=IP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    pass
        errors = []
        for h in (self.a, self.b):
            try:
                for pid in pids_in(h.ns):
                    os.kill(pid, signal.SIGKILL)
            except (NetnsError, ProcessLookupError):
                pass
            deadline = time.monotonic() + IP_TIMEOUT_S
            while True:
                done = subprocess.run(["ip", "netns", "del", h.ns], capture_output=True, text=True,
                                      timeout=IP_TIMEOUT_S)
                if done.returncode == 0 or not Path(f"/run/netns/{h.ns}").exists():
                    break
                if time.monotonic() > deadline:
                    errors.append(f"ip netns del {h.ns}: {done.stderr.strip()}")
                    break
                time.sleep(0.1)
        if errors:
            raise NetnsError("; ".join(errors))

    def __enter__(self) -> "TwoHosts":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_text(path: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> str:
    """``path``'s content once it holds ``text``; AssertionError (with the log) if ``proc``
    ends first or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        content = path.read_text(errors="replace") if path.exists() else ""
        if text in content:
            return content
        assert proc.poll() is None, f"{proc.args} ended (code {proc.returncode}) before saying {text!r}:\n{content}"
        assert time.monotonic() < deadline, f"no {text!r} within {timeout_s} s from {proc.args}:\n{content}"
        time.sleep(0.05)


def wait_exec(proc: subprocess.Popen, program: str, timeout_s: float = 5.0) -> list[str]:
    """The command line of ``proc`` once ``ip netns exec`` has exec'd ``program`` in place
    (same PID); AssertionError if it does not within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            argv = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")[:-1]
        except FileNotFoundError:
            argv = []
        args = [a.decode(errors="replace") for a in argv]
        if args and args[0] == program:
            return args
        assert proc.poll() is None, f"{proc.args} ended (code {proc.returncode})"
        assert time.monotonic() < deadline, f"pid {proc.pid} is still {args!r}, not {program}"
        time.sleep(0.02)
