"""Certificates of a fleet for Zenoh over mutual TLS (`agentd certs`).

:func:`make_certs` writes into one directory a fleet certificate authority
(``ca.pem``, ``ca.key``) and, signed by it, one key and certificate per agent, per
operator, per tool, per motion-capture source and one for the router (``<id>.pem``, ``<id>.key``). Each leaf
certificate's common name is its id: the router's access control
(:mod:`agentd.tools.acl`) recognises a session by it. Every leaf carries the given host names
and addresses as subject alternative names (TLS checks the router's name against them)
and may serve both as a server and as a client. Keys are ECDSA P-256, PEM (PKCS#8),
written with mode 0600.

The directory also gets ``fleet-certs.toml``, the roles of every id, which
``agentd router --tls-dir DIR`` reads to build its access control.

Every mistake is a :class:`CertsError` with a one-line text.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from agentd.config.mission import is_valid_name

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "MANIFEST",
    "ROUTER_ID",
    "CertsError",
    "FleetCerts",
    "load_fleet_certs",
    "make_certs",
]

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
MANIFEST = "fleet-certs.toml"
ROUTER_ID = "router"  #: common name of the router's certificate
RESERVED_IDS = (ROUTER_ID, "ca")  #: ids that would collide with the router's or the CA's files
ROLES = ("agents", "operators", "tools", "mocap")
MAX_DAYS = 36500
_DNS_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")
_NAME_RULE = "1 to 64 characters out of letters, digits, '_', '-', '.', not starting with '-' or '.'"


class CertsError(ValueError):
    """A bad argument of `agentd certs`, or a certificate directory that cannot be used."""


def _check_host(h: Any) -> str:
    if not isinstance(h, str) or not h:
        raise CertsError(f"--hosts: empty host name in {h!r}")
    try:
        ipaddress.ip_address(h.strip("[]"))
        return h.strip("[]")
    except ValueError:
        pass
    name = h[:-1] if h.endswith(".") else h
    if len(name) > 253 or not all(_DNS_LABEL.fullmatch(p) for p in name.split(".")):
        raise CertsError(f"--hosts: {h!r} is neither an IP address nor a DNS name")
    return name


def check_ids(agents: Sequence[str], operators: Sequence[str] = (), tools: Sequence[str] = (),
              mocap: Sequence[str] = ()) -> None:
    """Every id valid, none reserved, none given twice (in one role or across roles)."""
    if not agents:
        raise CertsError("--agents: give at least one agent id, like --agents a1,a2")
    seen: dict[str, str] = {}
    for flag, ids in (("--agents", agents), ("--operators", operators), ("--tools", tools), ("--mocap", mocap)):
        for i in ids:
            if not is_valid_name(i):
                raise CertsError(f"{flag}: {i!r} is not a valid id ({_NAME_RULE})")
            if i in RESERVED_IDS:
                raise CertsError(f"{flag}: {i!r} is reserved (the {'router' if i == ROUTER_ID else 'CA'} has files of that name)")
            if i in seen:
                again = "twice" if seen[i] == flag else f"in {seen[i]} and in {flag}"
                raise CertsError(f"{flag}: id {i!r} is given {again}; every id gets one certificate and one role")
            seen[i] = flag


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` readable by its owner only (mode 0600 whatever the umask), replacing the file."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _toml_list(items: Iterable[str]) -> str:
    return "[" + ", ".join(f'"{i}"' for i in items) + "]"


def make_certs(
    out_dir: str | os.PathLike[str],
    fleet: str,
    agents: Sequence[str],
    operators: Sequence[str] = ("op",),
    tools: Sequence[str] = (),
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    days: int = 365,
    *,
    mocap: Sequence[str] = (),
    force: bool = False,
) -> dict[str, Any]:
    """Make the fleet CA and every certificate in ``out_dir`` (created if missing).

    Refuses (:class:`CertsError`) to replace an existing CA unless ``force``. Returns a
    summary: the directory, the fleet, the files written per id and the expiry date."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not is_valid_name(fleet):
        raise CertsError(f"--fleet: {fleet!r} is not a valid fleet name ({_NAME_RULE})")
    agents, operators, tools, mocap = list(agents), list(operators), list(tools), list(mocap)
    check_ids(agents, operators, tools, mocap)
    if not hosts:
        raise CertsError("--hosts: give at least one host name or address the router is reached by")
    sans = []
    for h in dict.fromkeys(_check_host(h) for h in hosts):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    if not isinstance(days, int) or isinstance(days, bool) or not 1 <= days <= MAX_DAYS:
        raise CertsError(f"--days: must be an integer 1-{MAX_DAYS}; got {days!r}")

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CertsError(f"--out {out}: exists and is not a directory")
    if (out / CA_CERT).exists() or (out / CA_KEY).exists():
        if not force:
            raise CertsError(f"--out {out}: holds a fleet CA already ({CA_CERT}); --force makes a new one "
                             "(every certificate of the old CA then stops working)")
    try:
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as e:
        raise CertsError(f"--out {out}: cannot create the directory: {e.strerror or e}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise CertsError(f"--out {out}: the directory is not writable")

    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    org = f"agentd fleet {fleet}"

    def name(cn: str, unit: str) -> x509.Name:
        return x509.Name([
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, org),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, unit),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ])

    def key_pem(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"{fleet} fleet CA", "ca")
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )

    files: dict[str, dict[str, str]] = {}
    leaves = [(ROUTER_ID, "router")] + [(i, "agent") for i in agents] + [(i, "operator") for i in operators] + \
        [(i, "tool") for i in tools] + [(i, "mocap") for i in mocap]
    pems = []
    for cn, unit in leaves:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(name(cn, unit)).issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        pems.append((cn, unit, key_pem(key), cert.public_bytes(serialization.Encoding.PEM)))

    try:  # everything is made before anything is written: a bad argument leaves the directory as it was
        _write_private(out / CA_KEY, key_pem(ca_key))
        _write_public(out / CA_CERT, ca_cert.public_bytes(serialization.Encoding.PEM))
        for cn, unit, kp, cp in pems:
            _write_private(out / f"{cn}.key", kp)
            _write_public(out / f"{cn}.pem", cp)
            files[cn] = {"role": unit, "certificate": f"{cn}.pem", "private_key": f"{cn}.key"}
        manifest = (
            "# Written by `agentd certs`: the roles of the certificates of this directory.\n"
            "# `agentd router --tls-dir` builds its access control from it.\n"
            f'fleet = "{fleet}"\n'
            f"agents = {_toml_list(agents)}\n"
            f"operators = {_toml_list(operators)}\n"
            f"tools = {_toml_list(tools)}\n"
            f"mocap = {_toml_list(mocap)}\n"
            f"hosts = {_toml_list(str(h.value) for h in sans)}\n"
            f'expires = "{end.isoformat()}"\n'
        )
        _write_public(out / MANIFEST, manifest.encode())
    except OSError as e:
        raise CertsError(f"--out {out}: cannot write {e.filename or ''}: {e.strerror or e}") from None
    return {"dir": str(out), "fleet": fleet, "ca": {"certificate": CA_CERT, "private_key": CA_KEY},
            "certificates": files, "hosts": [str(h.value) for h in sans], "expires": end.isoformat()}


class FleetCerts:
    """A certificate directory written by :func:`make_certs`, read back: its fleet, the
    ids of each role and the paths of the files."""

    def __init__(self, directory: Path, fleet: str, agents: tuple[str, ...], operators: tuple[str, ...],
                 tools: tuple[str, ...], mocap: tuple[str, ...] = ()):
        self.dir = directory
        self.fleet = fleet
        self.agents = agents
        self.operators = operators
        self.tools = tools
        self.mocap = mocap

    @property
    def ca(self) -> str:
        return str(self.dir / CA_CERT)

    def certificate(self, cid: str) -> str:
        return str(self.dir / f"{cid}.pem")

    def private_key(self, cid: str) -> str:
        return str(self.dir / f"{cid}.key")


def load_fleet_certs(directory: str | os.PathLike[str], flag: str = "--tls-dir") -> FleetCerts:
    """Read ``fleet-certs.toml`` of a directory made by `agentd certs` and check that the CA
    certificate and the router's key and certificate are there (:class:`CertsError` otherwise)."""
    d = Path(directory).expanduser().resolve()
    if not d.is_dir():
        raise CertsError(f"{flag} {directory}: no such directory")
    path = d / MANIFEST
    try:
        with open(path, "rb") as f:
            data: Mapping[str, Any] = tomllib.load(f)
    except FileNotFoundError:
        raise CertsError(f"{flag} {directory}: no {MANIFEST} (make the directory with `agentd certs`)") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise CertsError(f"{path}: cannot read: {e}") from None
    fleet = data.get("fleet")
    if not is_valid_name(fleet):
        raise CertsError(f"{path}: fleet: not a valid fleet name: {fleet!r}")
    roles: dict[str, tuple[str, ...]] = {}
    for role in ROLES:
        ids = data.get(role, [])
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise CertsError(f"{path}: {role}: expected an array of ids, found {ids!r}")
        roles[role] = tuple(ids)
    try:
        check_ids(roles["agents"], roles["operators"], roles["tools"], roles["mocap"])
    except CertsError as e:
        raise CertsError(f"{path}: {e}".replace(": --", ": ")) from None
    for f in (CA_CERT, f"{ROUTER_ID}.pem", f"{ROUTER_ID}.key"):
        if not (d / f).is_file():
            raise CertsError(f"{flag} {directory}: {f} is missing")
    return FleetCerts(d, fleet, roles["agents"], roles["operators"], roles["tools"], roles["mocap"])
