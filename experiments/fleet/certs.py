"""The fleet's TLS certificates (``swarmtrack certs``): one CA, one certificate and key per node.

A fleet directory holds ``ca.pem`` and ``ca.key`` (the CA, :func:`init_ca`) and, per node,
``<name>.pem`` and ``<name>.key`` signed by it (:func:`issue`); :func:`tls_files` gives a
node's three files as the :class:`common.session.TlsFiles` a session opens with. The
certificate's common name is the node's name: the subject of its access rules
(``common.access``). What Zenoh 1.10 needs of them (docs/zenoh.md, "TLS"): P-256 keys,
v3 extensions, the clientAuth extended key usage to connect and serverAuth to listen, and
for a listener a subject alternative name for the address others connect to.

Two profiles (:data:`PROFILES`), so that a node's key cannot serve as the router: a connecting
node's TLS accepts only a certificate with serverAuth that names the address it connects to.

- ``router``: serverAuth and clientAuth (a router also connects to other routers), subject
  alternative names ``127.0.0.1``, ``localhost`` and ``hosts``. Issued to the names in
  :data:`ROUTER_NAMES`, or to any name when asked (``server=True``: a peer that listens in a
  secure mesh is a server too).
- ``node``: clientAuth only and no subject alternative name: an agent, the world, the
  operator, the recorder or the launcher, which connect to a router and never listen.

Secrets: private keys are created with mode 0600 from their first byte (``os.open`` with
``O_CREAT | O_EXCL``, never world-readable even briefly) in a directory of mode 0700, and
nothing here prints, logs or puts key material into an exception: callers print paths.
Zenoh opens a secure session with ``Unable to connect`` and the reason only in its log;
:func:`check_tls_files` tells a node beforehand what is wrong with its files.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import stat
from pathlib import Path
from typing import Iterable

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.access import FLEET_NODES, check_roster
from common.keys import is_valid_id
from common.session import TlsFiles, tls_files_in

CA_NAME = "ca"                       # ca.pem, ca.key: no node may be called so
CA_COMMON_NAME = "swarmtrack fleet CA"
DEFAULT_DAYS = 365
MAX_DAYS = 100 * 365
BACKDATE = dt.timedelta(minutes=5)   # a clock a little behind the issuer's still accepts a new certificate
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")
ROUTER_NAMES = ("router",)           # issued the router profile unless told otherwise
PROFILES = ("router", "node")
DIR_MODE = 0o700
KEY_MODE = 0o600
CERT_MODE = 0o644                    # certificates are public
_DNS_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")

__all__ = ["FLEET_NODES", "PROFILES", "ROUTER_NAMES", "CertError", "check_tls_files", "fleet_names", "init_ca",
           "describe_profile", "issue", "profile_of", "tls_files"]


class CertError(ValueError):
    """A certificate operation that cannot be done (bad name, existing file, missing CA); names it."""


def fleet_names(agent_ids: Iterable[str]) -> list[str]:
    """Every node of a fleet that needs a certificate: the agents, then :data:`FLEET_NODES`."""
    try:
        return check_roster(agent_ids) + list(FLEET_NODES)
    except ValueError as exc:
        raise CertError(str(exc)) from None


def _check_name(name: object) -> str:
    if not is_valid_id(name):
        raise CertError(f"invalid node name {name!r}: must be 1-128 characters of [A-Za-z0-9_.-] "
                        "(it is the certificate's common name and a Zenoh key chunk)")
    if name == CA_NAME:
        raise CertError(f"invalid node name {name!r}: reserved for the fleet CA's files (ca.pem, ca.key)")
    return name


def _check_days(days: object) -> int:
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise CertError(f"days must be an integer in [1, {MAX_DAYS}] (got {days!r})")
    return days


def _host_names(hosts: Iterable[str]) -> list[x509.GeneralName]:
    """Subject alternative names: the loopback ones, then ``hosts`` (IP addresses or DNS names)."""
    out: list[x509.GeneralName] = []
    for host in (*LOOPBACK_HOSTS, *hosts):
        if not isinstance(host, str):
            raise CertError(f"host {host!r} is not a string (an IP address or a DNS name)")
        try:
            name: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            labels = host.split(".")
            if len(host) > 253 or not all(_DNS_LABEL.fullmatch(label) for label in labels):
                raise CertError(f"host {host!r} is neither an IP address nor a DNS name") from None
            name = x509.DNSName(host.lower())
        if name not in out:
            out.append(name)
    return out


def _fleet_dir(directory: Path, create: bool) -> Path:
    """The fleet directory, made (mode 0700) if ``create``; one others may enter is refused."""
    d = Path(directory)
    if create and not d.exists():
        d.mkdir(mode=DIR_MODE, parents=True)
        os.chmod(d, DIR_MODE)  # mkdir's mode is cut by the umask, never widened: make it exact
    if not d.is_dir():
        raise CertError(f"{d}: not a directory" + ("" if create else " (create the CA first: swarmtrack certs init DIR)"))
    mode = stat.S_IMODE(d.stat().st_mode)
    if mode & 0o077:
        raise CertError(f"{d}: the group or others may enter it (mode {mode:o}); it holds private keys: "
                        f"chmod 700 {d}")
    return d


def _write_new(path: Path, data: bytes, mode: int, overwrite: bool) -> None:
    """Write ``data`` to a file created with ``mode`` (O_EXCL: never an existing file, never a
    link); with ``overwrite`` a fresh temporary file replaces ``path``."""
    target = path.with_name(path.name + ".new") if overwrite else path
    if overwrite and target.exists():
        target.unlink()
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    if overwrite:
        os.replace(target, path)


def _refuse_existing(paths: Iterable[Path], overwrite: bool) -> None:
    if overwrite:
        return
    existing = [str(p) for p in paths if p.exists() or p.is_symlink()]
    if existing:
        raise CertError(f"refusing to overwrite {', '.join(existing)} (pass overwrite / --overwrite to replace)")


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    # unencrypted PKCS#8: what Zenoh reads; the file's mode is its protection
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def init_ca(directory: Path, days: int = DEFAULT_DAYS, overwrite: bool = False) -> None:
    """Create the fleet CA: ``directory/ca.pem`` and ``directory/ca.key`` (mode 0600), the
    directory (mode 0700) if needed.

    A self-signed P-256 certificate, basicConstraints CA:true (path length 0: it signs node
    certificates only), keyUsage keyCertSign and cRLSign, valid ``days`` days. An existing CA
    is refused unless ``overwrite`` (replacing it invalidates every certificate it signed).
    """
    days = _check_days(days)
    d = _fleet_dir(directory, create=True)
    pem, key_path = d / f"{CA_NAME}.pem", d / f"{CA_NAME}.key"
    _refuse_existing((pem, key_path), overwrite)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_COMMON_NAME)])
    now = _now()
    cert = (x509.CertificateBuilder()
            .subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_new(key_path, _key_pem(key), KEY_MODE, overwrite)
    _write_new(pem, cert.public_bytes(serialization.Encoding.PEM), CERT_MODE, overwrite)


def _load_ca(d: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    pem, key_path = d / f"{CA_NAME}.pem", d / f"{CA_NAME}.key"
    for p in (pem, key_path):
        if not p.is_file():
            raise CertError(f"{p} does not exist: create the fleet CA first (swarmtrack certs init {d})")
    try:
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
    except ValueError:
        raise CertError(f"{pem} is not a PEM certificate") from None
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError):
        raise CertError(f"{key_path} is not an unencrypted PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or key.public_key() != cert.public_key():
        raise CertError(f"{key_path} is not the key of {pem}")
    return cert, key


def _leaf_extensions(router: bool, alt_names: list[x509.GeneralName]) -> list[tuple[x509.ExtensionType, bool]]:
    """The profile's extensions (module docstring) as ``(extension, critical)``."""
    usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if router \
        else [ExtendedKeyUsageOID.CLIENT_AUTH]
    out: list[tuple[x509.ExtensionType, bool]] = [
        (x509.BasicConstraints(ca=False, path_length=None), True),
        (x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                       data_encipherment=False, key_agreement=True, key_cert_sign=False, crl_sign=False,
                       encipher_only=False, decipher_only=False), True),
        (x509.ExtendedKeyUsage(usages), False)]
    if router:
        out.append((x509.SubjectAlternativeName(alt_names), False))
    return out


def issue(directory: Path, names: Iterable[str], days: int = DEFAULT_DAYS, hosts: Iterable[str] = (),
          overwrite: bool = False, server: bool | None = None) -> list[Path]:
    """Issue a certificate and key per node name, signed by the fleet CA in ``directory``.

    Each ``<name>.pem``: CN = name, basicConstraints CA:false, keyUsage digitalSignature and
    keyAgreement, P-256, valid ``days`` days, and the extensions of its profile (module
    docstring): ``router`` for the names of :data:`ROUTER_NAMES` (``server=None``) or for every
    name (``server=True``), with subject alternative names IP 127.0.0.1, DNS localhost and
    ``hosts`` (IP addresses or DNS names a router on another host is reached by); ``node``
    otherwise (``server=False``: every name). ``hosts`` given for a ``node`` certificate is
    refused (it would name nothing: a node certificate cannot listen). ``<name>.key`` mode
    0600. Every name is checked, and no existing file may be in the way (unless
    ``overwrite``), before anything is written.

    Returns
    -------
    list of Path
        The files written: ``<name>.pem`` then ``<name>.key`` of each name, in order.
    """
    days = _check_days(days)
    names = list(names) if not isinstance(names, str) else [names]
    if not names:
        raise CertError("no node names given")
    for n in names:
        _check_name(n)
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise CertError(f"node name(s) given twice: {dupes}")
    if server not in (None, True, False):
        raise CertError(f"server must be True, False or None (got {server!r})")
    is_router = {n: (n in ROUTER_NAMES) if server is None else server for n in names}
    host_list = [hosts] if isinstance(hosts, str) else list(hosts)
    alt_names = _host_names(host_list)
    nodes = [n for n in names if not is_router[n]]
    if host_list and nodes:
        raise CertError(f"hosts {host_list} are where a router listens, but {', '.join(nodes)} would get the node "
                        "profile (clientAuth only, no host names): issue them separately, or ask for the "
                        "router profile (--router) for a peer that listens")
    d = _fleet_dir(directory, create=False)
    ca_cert, ca_key = _load_ca(d)
    files = [(d / f"{n}.pem", d / f"{n}.key") for n in names]
    _refuse_existing([p for pair in files for p in pair], overwrite)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    written: list[Path] = []
    for n, (pem, key_path) in zip(names, files):
        key = ec.generate_private_key(ec.SECP256R1())
        now = _now()
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, n)]))
                   .issuer_name(ca_cert.subject).public_key(key.public_key())
                   .serial_number(x509.random_serial_number())
                   .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=days)))
        for ext, critical in _leaf_extensions(is_router[n], alt_names):
            builder = builder.add_extension(ext, critical=critical)
        cert = (builder
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_new(key_path, _key_pem(key), KEY_MODE, overwrite)
        _write_new(pem, cert.public_bytes(serialization.Encoding.PEM), CERT_MODE, overwrite)
        written += [pem, key_path]
    return written


def profile_of(cert: x509.Certificate) -> tuple[str, list[str]]:
    """A certificate's profile and the host names it may serve at.

    Returns
    -------
    profile : str
        ``"router"`` (serverAuth: it can listen), ``"node"`` (clientAuth, no serverAuth) or
        ``"none"`` (neither: it can do nothing in the mesh).
    hosts : list of str
        Its subject alternative names (IP addresses and DNS names), in order.
    """
    try:
        eku = list(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
    except x509.ExtensionNotFound:
        eku = []
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        hosts = [str(v) for v in san.get_values_for_type(x509.IPAddress)] + san.get_values_for_type(x509.DNSName)
    except x509.ExtensionNotFound:
        hosts = []
    if ExtendedKeyUsageOID.SERVER_AUTH in eku:
        return "router", hosts
    return ("node" if ExtendedKeyUsageOID.CLIENT_AUTH in eku else "none"), hosts


def tls_files(directory: Path, name: str) -> TlsFiles:
    """Node ``name``'s files in a fleet directory: ``ca.pem``, ``<name>.pem``, ``<name>.key``."""
    return tls_files_in(directory, _check_name(name))


def _validity(what: str, path: str, cert: x509.Certificate, now: dt.datetime) -> list[str]:
    start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
    if now < start:
        return [f"{what} {path} is not valid yet (from {start:%Y-%m-%d %H:%M} UTC; is this machine's clock right?)"]
    if now > end:
        renew = ("make a new CA: swarmtrack certs init --overwrite, then issue every node again"
                 if what.startswith("CA") else "issue a new one: swarmtrack certs issue --overwrite")
        return [f"{what} {path} expired on {end:%Y-%m-%d %H:%M} UTC ({renew})"]
    return []


def _common_name(cert: x509.Certificate) -> str | None:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else None


def check_tls_files(files: TlsFiles, *, name: str | None = None, now: dt.datetime | None = None,
                    profile: str | None = None) -> list[str]:
    """What is wrong with one node's TLS files, in words (empty: nothing found).

    Checks that the three files exist and parse; that the key is not readable by the group
    or others and is the certificate's key; that the CA and the certificate are valid at
    ``now`` (default: the current time); that the certificate is signed by the CA and has
    the clientAuth extended key usage; when ``name`` is given, that its common name is
    ``name``; and that it has ``profile`` (:func:`profile_of`; default: ``"router"`` for a name
    of :data:`ROUTER_NAMES`, else either). Zenoh itself only says ``Unable to connect``; these
    are the usual reasons. Never reads key material into a message.
    """
    now = _now() if now is None else now
    if profile is None and name in ROUTER_NAMES:
        profile = "router"
    if profile not in (None, *PROFILES):
        raise CertError(f"profile must be one of {PROFILES} (got {profile!r})")
    problems: list[str] = []
    loaded: dict[str, object] = {}
    for what, path in (("CA certificate", files.ca_pem), ("certificate", files.cert_pem),
                       ("private key", files.key_pem)):
        p = Path(path)
        if not p.is_file():
            problems.append(f"{what} {path} does not exist")
            continue
        try:
            data = p.read_bytes()
        except OSError as exc:
            problems.append(f"{what} {path} cannot be read: {exc.strerror or exc}")
            continue
        try:
            if what == "private key":
                loaded[what] = serialization.load_pem_private_key(data, password=None)
            else:
                loaded[what] = x509.load_pem_x509_certificate(data)
        except (ValueError, TypeError):
            problems.append(f"{what} {path} is not " + ("an unencrypted PEM private key" if what == "private key"
                                                       else "a PEM certificate"))
    if Path(files.key_pem).is_file():
        mode = stat.S_IMODE(Path(files.key_pem).stat().st_mode)
        if mode & 0o077:
            problems.append(f"private key {files.key_pem} is readable by the group or others (mode {mode:o}): "
                            f"chmod 600 {files.key_pem}")
    ca, cert, key = (loaded.get(w) for w in ("CA certificate", "certificate", "private key"))
    if isinstance(ca, x509.Certificate):
        problems += _validity("CA certificate", files.ca_pem, ca, now)
    if isinstance(cert, x509.Certificate):
        problems += _validity("certificate", files.cert_pem, cert, now)
        cn = _common_name(cert)
        if name is not None and cn != name:
            problems.append(f"certificate {files.cert_pem} is for {cn!r}, not {name!r} (its common name)")
        try:
            eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
            if ExtendedKeyUsageOID.CLIENT_AUTH not in eku:
                problems.append(f"certificate {files.cert_pem} lacks the clientAuth extended key usage")
        except x509.ExtensionNotFound:
            problems.append(f"certificate {files.cert_pem} has no extended key usage (clientAuth, serverAuth)")
        has, where = profile_of(cert)[0], Path(files.cert_pem).parent
        if profile == "router" and has != "router":
            problems.append(f"certificate {files.cert_pem} is not a router certificate (no serverAuth): nobody "
                            f"accepts it as a router (swarmtrack certs issue {where} {cn} --router --overwrite)")
        elif profile == "node" and has == "router":
            problems.append(f"certificate {files.cert_pem} is a router certificate (serverAuth): it could serve "
                            f"as the router (swarmtrack certs issue {where} {cn} --overwrite gives the node profile)")
        if isinstance(ca, x509.Certificate):
            try:
                cert.verify_directly_issued_by(ca)
            except (ValueError, TypeError, InvalidSignature):
                problems.append(f"certificate {files.cert_pem} is not signed by the CA {files.ca_pem}")
        if key is not None and key.public_key() != cert.public_key():
            problems.append(f"private key {files.key_pem} is not the key of certificate {files.cert_pem}")
    return problems


def describe_profile(cert_pem: str | Path) -> str:
    """One certificate's profile in words, for ``swarmtrack certs check``: ``node profile
    (clientAuth)`` or ``router profile (serverAuth, clientAuth; 127.0.0.1, localhost)``;
    ``unreadable`` when the file is no PEM certificate."""
    try:
        cert = x509.load_pem_x509_certificate(Path(cert_pem).read_bytes())
    except (OSError, ValueError):
        return "unreadable"
    profile, hosts = profile_of(cert)
    if profile == "router":
        return f"router profile (serverAuth, clientAuth; {', '.join(hosts) or 'no host names'})"
    return "node profile (clientAuth)" if profile == "node" else "no usable profile (neither clientAuth nor serverAuth)"
