"""Transport security: `agentd certs`, mutual TLS and the fleet router's access control.

Everything is real: the certificates come from `agentd certs` run as a process, the
router is an `agentd router --tls-dir` process on a free 127.0.0.1 port, and every client
is a Zenoh session opened by :func:`agentd.bus.transport.open_session`. Negative checks
("not delivered") wait for a later message that is delivered on the same path, so they
need no long sleeps. Every session is closed and every process killed in a finally.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from agentd.bus import wire
from agentd.tools.acl import fleet_acl
from agentd.tools.certs import CertsError, load_fleet_certs, make_certs
from agentd.config.machine import MachineError, load_machine
from agentd.config.machine_settings import ZenohSettings
from agentd.bus.transport import TransportError, open_session, zenoh_config

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "deploy" / "missions" / "swap-square-2.toml"
FLEET = "sec"
IDS = ["a1", "a2", "op", "recorder", "mocap"]
TLS_KEYS = ("tls_root_ca_file", "tls_certificate_file", "tls_private_key_file")
GRACE_S = 0.2  # after the marker arrived: anything sent before it would have too


def agentd(*args, env=None, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agentd.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def tls_settings(d: Path, cid: str, port: int, timeout_s: float = 5.0) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=(f"tls/localhost:{port}",), connect_timeout_s=timeout_s,
                         tls_root_ca_file=str(d / "ca.pem"), tls_certificate_file=str(d / f"{cid}.pem"),
                         tls_private_key_file=str(d / f"{cid}.key"))


def ready_pub(session, key: str):
    """A publisher on ``key`` once the session knows of a subscriber (else a put is not even sent)."""
    pub = session.declare_publisher(key)
    wait_for(lambda: pub.matching_status.matching, 5, f"a subscriber of {key}")
    return pub


class Inbox:
    """A subscriber (data or liveliness) that keeps the keys (and payloads) it saw from other sessions."""

    def __init__(self, session, key: str, liveliness: bool = False):
        self.keys: list[str] = []
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        if liveliness:
            self.sub = session.liveliness().declare_subscriber(key, self._on, history=True)
        else:
            import zenoh

            self.sub = session.declare_subscriber(key, self._on, allowed_origin=zenoh.Locality.REMOTE)

    def _on(self, sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))
            self.payloads.append(sample.payload.to_bytes())

    def seen(self) -> list[str]:
        with self._lock:
            return list(self.keys)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs") / "fleet"
    p = agentd("certs", "--fleet", FLEET, "--out", d, "--agents", "a1,a2", "--operators", "op", "--tools", "recorder",
               "--mocap", "mocap", "--hosts", "localhost,127.0.0.1", "--days", "2")
    assert p.returncode == 0, p.stderr
    return d


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    """The same ids, signed by another CA."""
    d = tmp_path_factory.mktemp("foreign")
    make_certs(d, FLEET, ["a1", "a2"], ["op"], ["recorder"])
    return d


@pytest.fixture(scope="module")
def router(certs, tmp_path_factory) -> int:
    """An `agentd router --tls-dir` process; yields its port."""
    port = free_port()
    ready = tmp_path_factory.mktemp("router") / "ready"
    log = open(ready.with_name("router.log"), "wb")
    proc = subprocess.Popen([sys.executable, "-m", "agentd.cli", "router", "--tls-dir", str(certs), "--fleet", FLEET,
                             "--listen", f"tls/127.0.0.1:{port}", "--ready-file", str(ready)],
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_for(lambda: ready.exists() or proc.poll() is not None, 20, "the router")
        assert proc.poll() is None, ready.with_name("router.log").read_text()
        yield port
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
        log.close()


@pytest.fixture
def sessions():
    """open(settings) -> session; every session is closed at the end of the test."""
    opened = []

    def open_(z: ZenohSettings):
        s = open_session(z, what="test")
        opened.append(s)
        return s

    try:
        yield open_
    finally:
        for s in reversed(opened):
            with contextlib.suppress(Exception):
                s.close()


# --------------------------------------------------------------------------- agentd certs


def test_certs_makes_a_ca_and_one_certificate_per_id(certs):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ["ca", *IDS, "router"]:
        assert stat.S_IMODE((certs / f"{name}.key").stat().st_mode) == 0o600, name
    for cid in [*IDS, "router"]:
        cert = x509.load_pem_x509_certificate((certs / f"{cid}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == cid
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    fc = load_fleet_certs(certs)
    assert (fc.fleet, fc.agents, fc.operators, fc.tools, fc.mocap) == (FLEET, ("a1", "a2"), ("op",), ("recorder",), ("mocap",))


@pytest.mark.parametrize("args, needle", [
    (["--agents", "a1,a1"], "'a1' is given twice"),
    (["--agents", "a1,bad/id"], "--agents: 'bad/id' is not a valid id"),
    (["--agents", "a1", "--tools", "a1"], "in --agents and in --tools"),
    (["--agents", "a1,router"], "'router' is reserved"),
    (["--agents", ""], "--agents: give at least one agent id"),
    (["--agents", "a1", "--hosts", "not a host"], "--hosts: 'not a host'"),
    (["--agents", "a1", "--days", "0"], "--days: must be an integer"),
    (["--agents", "a1", "--fleet=-x"], "--fleet: '-x' is not a valid fleet name"),
])
def test_certs_refuses_bad_input_with_one_line(tmp_path, args, needle):
    out = tmp_path / "c"
    argv = ["certs", "--fleet", FLEET, "--out", out, *args]
    p = agentd(*argv)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("agentd certs: error: ") and needle in lines[0], p.stderr
    assert not out.exists()  # nothing written


def test_certs_keeps_an_existing_ca_unless_forced(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(CertsError, match="exists and is not a directory"):
        make_certs(tmp_path / "file", FLEET, ["a1"])
    d = tmp_path / "c"
    make_certs(d, FLEET, ["a1"])
    before = (d / "ca.pem").read_bytes()
    with pytest.raises(CertsError, match=r"holds a fleet CA already \(ca.pem\); --force"):
        make_certs(d, FLEET, ["a1", "a2"])
    assert (d / "ca.pem").read_bytes() == before and not (d / "a2.pem").exists()
    make_certs(d, FLEET, ["a1", "a2"], force=True)
    assert (d / "ca.pem").read_bytes() != before and (d / "a2.pem").exists()


# --------------------------------------------------------------------------- settings


def _machine(tmp_path: Path, zenoh: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(f'mission = "{MISSION}"\n[agent]\nid = "a1"\n[zenoh]\nmode = "client"\n{zenoh}')
    return p


def test_machine_file_tls_keys_resolve_and_are_checked(tmp_path, certs):
    os.symlink(certs, tmp_path / "certs")
    tls = ('connect = ["tls/localhost:7447"]\ntls_root_ca_file = "certs/ca.pem"\n'
           'tls_certificate_file = "certs/a1.pem"\ntls_private_key_file = "certs/a1.key"\n')
    cfg = load_machine(_machine(tmp_path, tls))  # relative to the machine file's directory
    assert cfg.zenoh.tls and cfg.zenoh.tls_private_key_file == str(tmp_path / "certs" / "a1.key")
    tls_json = zenoh_config(cfg.zenoh).get_json("transport/link/tls")
    for k, v in [("enable_mtls", "true"), ("connect_certificate", "a1.pem"), ("listen_private_key", "a1.key"),
                 ("root_ca_certificate", "ca.pem")]:
        assert f'"{k}":' in tls_json and v in tls_json.split(f'"{k}":', 1)[1].split(",", 1)[0], (k, tls_json)

    cases = [
        (tls.replace("certs/a1.key", "certs/nope.key"), "zenoh.tls_private_key_file", "no such file: "
         + str(tmp_path / "certs" / "nope.key")),
        (tls.replace("certs/a1.key", "certs/a1.pem"), "zenoh.tls_private_key_file", "not a PEM private key"),
        (tls.replace('tls_certificate_file = "certs/a1.pem"\n', ""), "zenoh.tls_certificate_file", "must be set too"),
        (tls.replace("tls/localhost", "tcp/127.0.0.1"), "zenoh.connect", "every endpoint must be tls/"),
    ]
    for text, key, needle in cases:
        with pytest.raises(MachineError) as e:
            load_machine(_machine(tmp_path, text))
        assert e.value.key == key and needle in e.value.message, str(e.value)
    p = agentd("run", "--config", _machine(tmp_path, cases[0][0]), "--print-config")
    assert p.returncode == 2 and p.stderr.count("\n") == 1
    assert "zenoh.tls_private_key_file: no such file" in p.stderr and "nope.key" in p.stderr


def test_fleet_acl_denies_by_default_and_scopes_agents_to_their_keys():
    acl = fleet_acl(FLEET, ["a1", "a2"], ["op"], ["recorder"], ["vicon"])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    pol = {p["id"]: p for p in acl["policies"]}
    subj = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subj["agent-a1"] == ["a1"] and subj["operators"] == ["op"] and subj["tools"] == ["recorder"]
    assert all(r["permission"] == "allow" for r in acl["rules"])

    def ingress_puts(policy):
        return {k for rid in pol[policy]["rules"] for k in rules[rid]["key_exprs"]
                if "ingress" in rules[rid]["flows"] and "put" in rules[rid]["messages"]}

    assert ingress_puts("agent-a1") == {f"dmpc/{FLEET}/agent/a1/**", f"dmpc/{FLEET}/cmd/hold"}
    assert ingress_puts("operators") == {f"dmpc/{FLEET}/cmd/**"}
    assert ingress_puts("mocap") == {f"dmpc/{FLEET}/mocap/**"}
    assert ingress_puts("tools") == set()
    with pytest.raises(CertsError):
        fleet_acl(FLEET, ["a1"], ["a1"])


def test_router_flags_are_checked(certs):
    p = agentd("router", "--tls-dir", certs, "--listen", "tcp/127.0.0.1:7447")
    assert p.returncode == 2 and "tls/HOST:PORT endpoints only" in p.stderr and p.stderr.count("\n") == 1
    p = agentd("router", "--tls-dir", certs, "--fleet", "other")
    assert p.returncode == 2 and f"those of fleet '{FLEET}'" in p.stderr


# --------------------------------------------------------------------------- the router


def test_sessions_without_a_fleet_certificate_cannot_connect_or_inject(router, certs, foreign, sessions):
    import zenoh

    a1 = sessions(tls_settings(certs, "a1", router))
    a2 = sessions(tls_settings(certs, "a2", router))
    inbox = Inbox(a1, f"dmpc/{FLEET}/**")
    with pytest.raises(TransportError, match="Unable to connect"):  # the same ids, another CA
        sessions(tls_settings(foreign, "a1", router, timeout_s=0.5))
    no_cert = zenoh_config(ZenohSettings(mode="client", connect=(f"tls/localhost:{router}",), connect_timeout_s=0.5))
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))  # trusts the router
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # but has no certificate of its own
        zenoh.open(no_cert).close()
    with pytest.raises(TransportError):  # plain TCP to the TLS port
        sessions(ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{router}",), connect_timeout_s=0.5))

    # a peer that does not give up: it opens, keeps trying, and neither gets nor gives anything
    intruders = []
    try:
        for d, cid in ((foreign, "a2"), (None, None)):
            z = ZenohSettings(connect=(f"tls/localhost:{router}",), connect_timeout_s=0.5)  # a peer
            if d:
                z = replace(z, **{k: getattr(tls_settings(d, cid, router), k) for k in TLS_KEYS})
            cfg = zenoh_config(z)
            cfg.insert_json5("connect/exit_on_failure", "false")
            s = zenoh.open(cfg)
            intruders.append((s, Inbox(s, f"dmpc/{FLEET}/**")))
        marker = ready_pub(a2, wire.state_key(FLEET, "a2"))
        for s, _ in intruders:
            s.put(wire.state_key(FLEET, "a2"), b"forged")
            s.put(wire.cmd_key(FLEET, "land"), b"forged")
        marker.put(b"marker")  # a real one, after the forged ones
        wait_for(lambda: wire.state_key(FLEET, "a2") in inbox.seen(), 5, "a2's state at a1")
        time.sleep(GRACE_S)
        assert inbox.seen() == [wire.state_key(FLEET, "a2")] and inbox.payloads == [b"marker"]  # only the real one
        assert all(ib.seen() == [] for _, ib in intruders)
    finally:
        for s, _ in intruders:
            s.close()


def test_an_agent_publishes_under_its_own_keys_only(router, certs, sessions):
    a1 = sessions(tls_settings(certs, "a1", router))
    a2 = sessions(tls_settings(certs, "a2", router))
    states = Inbox(a2, f"dmpc/{FLEET}/agent/*/state")
    alive = Inbox(a2, f"dmpc/{FLEET}/agent/*/alive", liveliness=True)
    forged, real = ready_pub(a1, wire.state_key(FLEET, "a2")), ready_pub(a1, wire.state_key(FLEET, "a1"))
    forged.put(b"forged")  # a1 posing as a2: dropped by the router
    forged_token = a1.liveliness().declare_token(wire.alive_key(FLEET, "a2"))
    token = a1.liveliness().declare_token(wire.alive_key(FLEET, "a1"))
    real.put(b"real")
    wait_for(lambda: states.seen() and wire.alive_key(FLEET, "a1") in alive.seen(), 5, "a1's state and token at a2")
    time.sleep(GRACE_S)
    assert states.seen() == [wire.state_key(FLEET, "a1")]
    assert alive.seen() == [wire.alive_key(FLEET, "a1")]
    token.undeclare()
    forged_token.undeclare()


def test_only_the_operator_may_send_fleet_commands_and_agents_only_hold(router, certs, sessions):
    a1 = sessions(tls_settings(certs, "a1", router))
    a2 = sessions(tls_settings(certs, "a2", router))
    op = sessions(tls_settings(certs, "op", router))
    rec = sessions(tls_settings(certs, "recorder", router))
    cmds = Inbox(a1, f"dmpc/{FLEET}/cmd/**")
    everything = Inbox(rec, f"dmpc/{FLEET}/**")  # a tool may subscribe to the whole fleet
    agent_cmd, marker = ready_pub(a2, wire.cmd_key(FLEET, "land")), ready_pub(a2, wire.state_key(FLEET, "a2"))
    agent_hold = ready_pub(a2, wire.cmd_key(FLEET, "hold"))
    op_cmd = ready_pub(op, wire.cmd_key(FLEET, "start"))
    rec.put(wire.cmd_key(FLEET, "hold"), b"from a tool")  # (the router tells a tool of no subscriber at all)
    rec.put(wire.state_key(FLEET, "a1"), b"from a tool")
    agent_cmd.put(b"from an agent")
    agent_hold.put(b"a blocked agent holds the fleet")  # the one command an agent may put
    marker.put(b"marker")  # same session, after the commands
    op_cmd.put(b"from the operator")
    wait_for(lambda: len(cmds.seen()) >= 2 and wire.state_key(FLEET, "a2") in everything.seen(), 5, "the commands")
    time.sleep(GRACE_S)
    assert sorted(cmds.seen()) == sorted([wire.cmd_key(FLEET, "hold"), wire.cmd_key(FLEET, "start")])
    assert sorted(everything.seen()) == sorted([wire.cmd_key(FLEET, "hold"), wire.cmd_key(FLEET, "start"),
                                                wire.state_key(FLEET, "a2")])


def test_agentd_cmd_sends_with_the_operator_certificate_from_the_environment(router, certs, sessions):
    a1 = sessions(tls_settings(certs, "a1", router))
    cmds = Inbox(a1, f"dmpc/{FLEET}/cmd/**")
    p = agentd("cmd", "--fleet", FLEET, "--connect", f"tls/localhost:{router}", "--wait", "3", "start",
               env={"AGENTD_TLS_DIR": str(certs), "AGENTD_TLS_ID": "op"})
    assert p.returncode == 0, p.stderr
    wait_for(lambda: cmds.seen(), 5, "the start command")
    assert cmds.seen() == [wire.cmd_key(FLEET, "start")]
    p = agentd("cmd", "--fleet", FLEET, "start", env={"AGENTD_TLS_ID": "op", "AGENTD_TLS_DIR": ""})
    assert p.returncode == 2 and "AGENTD_TLS_DIR: must be set too" in p.stderr


def test_agentd_cmd_sends_with_the_operator_certificate_from_its_flags(router, certs, sessions):
    a1 = sessions(tls_settings(certs, "a1", router))
    cmds = Inbox(a1, f"dmpc/{FLEET}/cmd/**")
    p = agentd("cmd", "--tls-dir", certs, "--tls-id", "op", "--fleet", FLEET, "--connect", f"tls/localhost:{router}",
               "--wait", "3", "hold", env={"AGENTD_TLS_DIR": "", "AGENTD_TLS_ID": ""})
    assert p.returncode == 0, p.stderr
    wait_for(lambda: cmds.seen(), 5, "the hold command")
    assert cmds.seen() == [wire.cmd_key(FLEET, "hold")]
    p = agentd("cmd", "--tls-id", "op", "--fleet", FLEET, "start", env={"AGENTD_TLS_DIR": "", "AGENTD_TLS_ID": ""})
    assert p.returncode == 2 and "--tls-dir and --tls-id go together" in p.stderr and "Traceback" not in p.stderr


def test_the_bebop_emulator_publishes_mocap_with_the_certificate_of_its_flags(router, certs, sessions):
    a1 = sessions(tls_settings(certs, "a1", router))
    poses = Inbox(a1, f"dmpc/{FLEET}/mocap/**")
    p = agentd("emulate", "bebop", "--port", "0", "--start", "0,0,0", "--fleet", FLEET, "--id", "a1",
               "--connect", f"tls/localhost:{router}", "--tls-dir", certs, "--tls-id", "mocap", "--duration", "2",
               env={"AGENTD_TLS_DIR": "", "AGENTD_TLS_ID": ""})
    assert p.returncode == 0, p.stderr
    assert wire.mocap_key(FLEET, "a1") in poses.seen()
    # an agent's certificate may not publish poses: the router drops them
    poses2 = Inbox(a1, f"dmpc/{FLEET}/mocap/a2")
    p = agentd("emulate", "bebop", "--port", "0", "--start", "0,0,0", "--fleet", FLEET, "--id", "a2",
               "--connect", f"tls/localhost:{router}", "--tls-dir", certs, "--tls-id", "a2", "--duration", "2",
               env={"AGENTD_TLS_DIR": "", "AGENTD_TLS_ID": ""})
    assert p.returncode == 0, p.stderr
    assert poses2.seen() == []


def _start_daemons(tmp_path, router, certs, *, start: str, ticks: int) -> list[subprocess.Popen]:
    """a1 and a2 as `agentd run` processes through the TLS router, with their certificates
    named in their machine files (relative paths)."""
    if not (tmp_path / "certs").exists():
        os.symlink(certs, tmp_path / "certs")
    procs = []
    for a in ("a1", "a2"):
        m = tmp_path / f"{a}.toml"
        m.write_text(f'mission = "{MISSION}"\n[agent]\nid = "{a}"\n[zenoh]\nmode = "client"\n'
                     f'connect = ["tls/localhost:{router}"]\ntls_root_ca_file = "certs/ca.pem"\n'
                     f'tls_certificate_file = "certs/{a}.pem"\ntls_private_key_file = "certs/{a}.key"\n'
                     f'[daemon]\nstart = "{start}"\n[log]\nlevel = "warning"\n')
        argv = [sys.executable, "-m", "agentd.cli", "run", "--config", str(m), "--ticks", str(ticks),
                "--mission-set", f"mission.fleet={FLEET}", "--stats", str(tmp_path / f"{a}.json")]
        with open(tmp_path / f"{a}.log", "wb") as log:
            procs.append(subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log, start_new_session=True))
    return procs


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def test_two_daemons_fly_through_the_router_with_their_certificates(router, certs, tmp_path):
    """The ACL lets through all a daemon needs: its publications, the neighbours' states and
    plans, the liveliness tokens (the machine files name the certificates, relative paths)."""
    procs = _start_daemons(tmp_path, router, certs, start="now", ticks=300)
    try:
        for p in procs:
            assert p.wait(30) == 0, [(tmp_path / f"{a}.log").read_text() for a in ("a1", "a2")]
    finally:
        _stop(procs)
    for me, other in (("a1", "a2"), ("a2", "a1")):
        stats = json.loads((tmp_path / f"{me}.json").read_text())
        assert stats["links"].get(other, [0])[0] > 0, json.dumps(stats)  # states received from the neighbour
        assert stats["drops"]["total"] == 0


def test_agentd_cmd_confirm_tells_a_denied_command_from_an_obeyed_one(router, certs, tmp_path):
    """The router drops a command from an agent's certificate without telling the sender;
    --confirm watches the fleet for the effect and says so (exit 1), and confirms an
    operator's command by the agents' modes."""
    procs = _start_daemons(tmp_path, router, certs, start="command", ticks=100000)
    tls = {"AGENTD_TLS_DIR": "", "AGENTD_TLS_ID": ""}
    base = ["--fleet", FLEET, "--connect", f"tls/localhost:{router}", "--tls-dir", certs]
    try:
        def both_alive():
            p = agentd("cmd", *base, "--tls-id", "op", "--wait", "2", "hold", env=tls)
            return p.returncode == 0 and json.loads(p.stdout)["agents_alive"] == ["a1", "a2"]

        wait_for(both_alive, 30, "both daemons' tokens through the router")
        denied = agentd("cmd", *base, "--tls-id", "a1", "--confirm", "2", "start", env=tls)
        assert denied.returncode == 1, denied.stdout + denied.stderr
        assert json.loads(denied.stdout)["agents_confirmed"] == [] and "no sign within 2 s" in denied.stderr
        obeyed = agentd("cmd", *base, "--tls-id", "op", "--confirm", "10", "start", env=tls)
        assert obeyed.returncode == 0, obeyed.stdout + obeyed.stderr
        assert json.loads(obeyed.stdout)["agents_confirmed"] == ["a1", "a2"]
        landed = agentd("cmd", *base, "--tls-id", "op", "--confirm", "10", "land", env=tls)
        assert landed.returncode == 0 and json.loads(landed.stdout)["agents_confirmed"] == ["a1", "a2"], landed.stderr
        refused = agentd("cmd", *base, "--tls-id", "op", "--confirm", "1", "start", env=tls)  # landing is final
        assert refused.returncode == 1 and json.loads(refused.stdout)["agents_not_confirmed"] == ["a1", "a2"]
        bad = agentd("cmd", *base, "--tls-id", "op", "--confirm", "nan", "hold", env=tls)
        assert bad.returncode == 2 and "--confirm" in bad.stderr and "Traceback" not in bad.stderr
    finally:
        _stop(procs)
