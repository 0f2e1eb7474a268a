"""The multi-machine deployment: deploy/fleet-lab/ (4 PX4 drones, a router machine) and
deploy/systemd/ (the units and install.sh).

The certificates are not committed: a module fixture copies deploy/fleet-lab/ to a
temporary directory and runs the `agentd certs` line of its README there. Then:

- every machine file loads as `agentd run` would load it, and says what a secured PX4
  fleet member must (client of the one router over tls/, its own certificate, the PX4
  settings of deploy/machines/px4-real/a1.toml);
- the mission is formation-4-post with exactly `agentd retime --period 0.1` and the room,
  and its batch simulation reaches the formation with no violation;
- the units verify with `systemd-analyze verify` (skipped without it), their ExecStart lines
  name real subcommands and flags (in `agentd SUB --help`, and accepted by the parser);
- install.sh is valid sh and names only files that exist;
- every `agentd ...` command of the procedure (docs/guides/machines.md, "Putting a fleet on N
  machines") and of deploy/fleet-lab/README.md parses;
- live, on 127.0.0.1: the router, the recorder and one daemon (kinematic driver) started with
  the units' own command lines on the /etc/agentd layout of each machine, and the
  operator's `agentd cmd start` of the procedure; the recording holds the daemon and the command.
"""

from __future__ import annotations

import configparser
import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agentd.cli import build_parser
from agentd.config.machine import MachineError, load_machine
from agentd.config.mission import load_mission, mission_to_dict, retime_overrides
from sim.batch.trial import run_trial

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "deploy" / "fleet-lab"
SYSTEMD = ROOT / "deploy" / "systemd"
MISSION_NAME = "formation-4-post-lab.toml"
FLEET = "formation-4-post-lab"
IDS = ("a1", "a2", "a3", "a4")
AGENTD_BIN = "/opt/agentd/venv/bin/agentd"  # where install.sh puts the program
ETC = "/etc/agentd"  # on every machine: the files of deploy/fleet-lab/ that machine needs
STATE = "/var/lib/agentd"
UNITS = ("agentd@.service", "agentd-router.service", "agentd-record.service")
ROUTER_CERTS = ("ca.pem", "router.pem", "router.key", "fleet-certs.toml", "recorder.pem", "recorder.key")


def agentd_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "agentd.cli", *args]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


def readme_section() -> str:
    """The procedure of docs/guides/machines.md: its section "Putting a fleet on N machines",
    up to the next section of the page or its end."""
    text = (ROOT / "docs" / "guides" / "machines.md").read_text()
    start = text.index("\n## Putting a fleet on N machines\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else None]


def agentd_commands(text: str) -> list[tuple[dict[str, str], list[str]]]:
    """Every full `agentd` command line in backticks or in a code block of ``text``:
    (environment assignments before it, argv). A bare name such as `agentd cmd` is a
    mention, not a command, and is skipped."""
    out = []
    spans = re.findall(r"`([^`\n]+)`", text)
    for block in re.findall(r"```\n(.*?)```", text, re.S):
        spans += block.splitlines()
    for span in spans:
        try:
            words = shlex.split(span)
        except ValueError:  # an unbalanced quote: prose, not a command
            continue
        env = {}
        while words and re.fullmatch(r"[A-Z_]+=\S+", words[0]):
            k, v = words.pop(0).split("=", 1)
            env[k] = v
        if len(words) >= 3 and words[0] == "agentd":
            out.append((env, words))
    return out


# --------------------------------------------------------------------------- unit files


def read_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values, in order (systemd units repeat keys such as Environment=)."""
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",), comment_prefixes=("#", ";"))
    cp.optionxform = str
    cp.read_string(path.read_text())  # parses as INI: sections, key=value lines
    units: dict[str, dict[str, list[str]]] = {}
    section = None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = units.setdefault(line.strip("[]"), {})
            continue
        key, value = line.split("=", 1)
        section.setdefault(key.strip(), []).append(value.strip())
    assert set(units) == set(cp.sections())
    return units


def env_file(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            k, v = line.split("=", 1)
            assert re.fullmatch(r"[A-Z_]+", k) and v and " " not in v and '"' not in v, line
            out[k] = v
    return out


def unit_env(unit: dict, files: dict[str, Path]) -> dict[str, str]:
    """The environment a unit's ExecStart sees: its EnvironmentFile= and Environment= lines."""
    env: dict[str, str] = {}
    for f in unit["Service"].get("EnvironmentFile", []):
        env.update(env_file(files[f]))
    for e in unit["Service"].get("Environment", []):
        k, v = e.split("=", 1)
        env[k] = v
    return env


def exec_argv(unit: dict, env: dict[str, str], instance: str = "a1") -> list[str]:
    """ExecStart= as the argv of agentd: systemd's %-specifiers and $-substitution, then,
    for `/bin/sh -c '...'`, what the shell makes of its script."""
    line = unit["Service"]["ExecStart"][-1].replace("%i", instance).replace("%%", "%")
    assert "%" not in line.replace("+%Y%m%dT%H%M%SZ", ""), f"unknown specifier in {line}"

    def systemd_sub(m: re.Match) -> str:
        return "$" if m.group(0) == "$$" else env[m.group(1) or m.group(2)]

    words = shlex.split(re.sub(r"\$\$|\$\{(\w+)\}|\$(\w+)", systemd_sub, line))
    if words[:2] == ["/bin/sh", "-c"]:
        assert len(words) == 3 and words[2].startswith("exec "), "the shell must exec agentd (signals reach it)"
        script = re.sub(r"\$\(date -u \+%Y%m%dT%H%M%SZ\)", "20250101T000000Z", words[2])
        script = re.sub(r"\$\{?(\w+)\}?", lambda m: env[m.group(1)], script)
        words = shlex.split(script)[1:]
    return words


@pytest.fixture(scope="module")
def units() -> dict[str, dict]:
    return {name: read_unit(SYSTEMD / name) for name in UNITS}


def etc_files(etc: Path) -> dict[str, Path]:
    """The EnvironmentFile= paths of the units, in a directory laid out as /etc/agentd."""
    return {f"{ETC}/router.env": etc / "router.env"}


# --------------------------------------------------------------------------- the lab with certificates


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """deploy/fleet-lab/ copied, with the certificates of its README's `agentd certs` line
    (plus 127.0.0.1 among the router's names, for the live test on loopback)."""
    d = tmp_path_factory.mktemp("deploy") / "fleet-lab"
    shutil.copytree(LAB, d, ignore=shutil.ignore_patterns("certs"))
    (line,) = [argv for _, argv in agentd_commands((LAB / "README.md").read_text()) if argv[1] == "certs"]
    argv = line[1:]
    argv[argv.index("--out") + 1] = str(d / "certs")
    argv[argv.index("--hosts") + 1] += ",127.0.0.1"
    p = subprocess.run(agentd_argv(*argv), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return d


def test_machine_files_need_the_certificates_that_are_not_committed(tmp_path):
    d = tmp_path / "fleet-lab"
    shutil.copytree(LAB, d, ignore=shutil.ignore_patterns("certs"))
    with pytest.raises(MachineError) as e:
        load_machine(d / "a1.toml")
    assert "zenoh.tls_" in str(e.value) and "certs" in str(e.value)
    assert "certs/" in (LAB / ".gitignore").read_text().split()


def test_every_machine_file_loads_as_a_px4_client_of_the_tls_router(lab):
    files = sorted(p.name for p in LAB.glob("*.toml") if p.name != MISSION_NAME)
    assert files == [f"{i}.toml" for i in IDS]
    real = load_machine(ROOT / "deploy" / "machines" / "px4-real" / "a1.toml")
    real_px4 = real.driver_settings["mavlink"]
    router = env_file(LAB / "router.env")
    mission = load_mission(lab / MISSION_NAME)
    sysids = set()
    for k, aid in enumerate(IDS, start=1):
        cfg = load_machine(lab / f"{aid}.toml")
        assert cfg.agent_id == aid and cfg.mission.fleet == FLEET == router["AGENTD_FLEET"]
        assert Path(cfg.mission.source).resolve() == (lab / MISSION_NAME).resolve()
        z = cfg.zenoh
        assert z.mode == "client" and z.listen == () and z.connect == (router["AGENTD_RECORD_CONNECT"],)
        assert all(ep.startswith("tls/") for ep in z.connect)
        assert (z.tls_root_ca_file, z.tls_certificate_file, z.tls_private_key_file) == (
            str(lab / "certs" / "ca.pem"), str(lab / "certs" / f"{aid}.pem"), str(lab / "certs" / f"{aid}.key"))
        assert cfg.driver == "mavlink"
        px4 = cfg.driver_settings["mavlink"]
        for key in ("url", "baud", "compid", "own_sysid", "takeoff_altitude_m", "climb_speed_m_s", "setpoint_rate_hz",
                    "heartbeat_timeout_s", "connect_timeout_s", "command_timeout_s"):
            assert getattr(px4, key) == getattr(real_px4, key), key
        assert px4.sysid == k  # MAV_SYS_ID of drone ak, in its comments
        sysids.add(px4.sysid)
        start = mission.agents[mission.ids.index(aid)].start_m
        assert tuple(px4.origin_enu_m) == (start[0], start[1], 0.0)  # powered on below its start
        assert cfg.driver_settings["mavsdk"].sysid == px4.sysid and cfg.driver_settings["mavsdk"].origin_enu_m == px4.origin_enu_m
        assert cfg.daemon.start == "command" and cfg.daemon.unhealthy_policy == "land"
        assert cfg.log.file == "" and cfg.log.record == ""  # the journal; agentd-record records
    assert sysids == set(range(1, 5))


def test_the_mission_is_formation_4_post_retimed_and_forms_without_violation():
    lab = load_mission(LAB / MISSION_NAME)
    base = load_mission(ROOT / "deploy" / "missions" / "formation-4-post.toml")
    assert lab.mpc.controller.T == 0.1
    same = load_mission(ROOT / "deploy" / "missions" / "formation-4-post.toml", retime_overrides(base, 0.1) + [
        f"mission.name={lab.name}", f'mission.description="{lab.description}"',
        "workspace.min=[-1.5, -1.5, 0.5]", "workspace.max=[2.5, 2.5, 2.0]"])
    a, b = mission_to_dict(lab), mission_to_dict(same)
    assert a == b
    r = run_trial(lab, lab.sim.seed)
    assert r.reached_step is not None and r.reached_step <= 60, r.reached_step
    assert r.violation_steps() == 0 and not r.fallbacks.any() and not r.slack_active.any()
    assert r.commands_m_s.max() <= 0.5 + 1e-9 and r.commands_m_s.min() >= -0.5 - 1e-9


# --------------------------------------------------------------------------- systemd


def test_units_verify_with_systemd_analyze(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed on this machine (the units are checked by the other tests)")
    stub = tmp_path / "bin" / "agentd"  # the program as install.sh puts it
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    paths = []
    for name in UNITS:
        dst = tmp_path / (name.replace("@.", "@a1.") if "@." in name else name)
        dst.write_text((SYSTEMD / name).read_text().replace(AGENTD_BIN, str(stub)))
        paths.append(str(dst))
    p = subprocess.run([exe, "verify", *paths], capture_output=True, text=True, timeout=60)
    ours = [ln for ln in (p.stdout + p.stderr).splitlines() if "agentd" in ln]
    assert p.returncode == 0 and not ours, p.stdout + p.stderr


def test_units_run_real_subcommands_and_flags(units, lab):
    helps: dict[str, str] = {}
    files = etc_files(lab)
    expected = {"agentd@.service": "run", "agentd-router.service": "router", "agentd-record.service": "record"}
    for name, unit in units.items():
        s = unit["Service"]
        argv = exec_argv(unit, unit_env(unit, files))
        assert argv[0] == AGENTD_BIN and argv[1] == expected[name], argv
        sub = argv[1]
        if sub not in helps:
            p = subprocess.run(agentd_argv(sub, "--help"), cwd=ROOT, capture_output=True, text=True, timeout=30)
            assert p.returncode == 0, p.stderr
            helps[sub] = p.stdout
        for flag in (w for w in argv if w.startswith("--")):
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", helps[sub]), f"{name}: {flag} not in agentd {sub} --help"
        build_parser().parse_args(argv[1:])  # exits (SystemExit) on anything the CLI does not take
        # what every unit must say
        assert s["User"] == ["agentd"] and s["Restart"] == ["on-failure"]
        # a mistake in a file is never retried; a daemon whose vehicle refused is not either
        assert s["RestartPreventExitStatus"] == (["1 2"] if name == "agentd@.service" else ["2"])
        assert s["KillSignal"] == ["SIGTERM"] and s["StandardError"] == ["journal"]
        assert "network-online.target" in unit["Unit"]["Wants"][0] and "network-online.target" in unit["Unit"]["After"][0]
    run = units["agentd@.service"]
    assert exec_argv(run, {})[2:4] == ["--config", f"{ETC}/a1.toml"]
    assert "dialout" in run["Service"]["SupplementaryGroups"]
    assert "Install" not in run  # never enabled: a start is a take-off
    assert int(run["Service"]["TimeoutStopSec"][0].rstrip("s")) >= 20
    assert int(run["Unit"]["StartLimitBurst"][0]) >= 2 and "time-sync.target" in run["Unit"]["After"][0]
    for broken in ("PrivateDevices", "DevicePolicy", "ProtectClock", "PrivateNetwork", "IPAddressDeny"):
        assert broken not in run["Service"], f"{broken} would cut the daemon off its autopilot"
    rec = units["agentd-record.service"]
    env = unit_env(rec, files)
    assert env["AGENTD_TLS_ID"] == "recorder" and env["AGENTD_TLS_DIR"] == f"{ETC}/certs"
    out = exec_argv(rec, env)[exec_argv(rec, env).index("--out") + 1]
    assert out.startswith(f"{STATE}/recordings/{FLEET}-") and out.endswith(".mcap")
    router = exec_argv(units["agentd-router.service"], unit_env(units["agentd-router.service"], files))
    assert router[router.index("--tls-dir") + 1] == f"{ETC}/certs" and router[router.index("--fleet") + 1] == FLEET
    assert all(units[u].get("Install", {}).get("WantedBy") == ["multi-user.target"] for u in UNITS[1:])


def test_install_script_is_valid_sh_and_names_only_files_that_exist(lab):
    script = SYSTEMD / "install.sh"
    assert os.access(script, os.X_OK), "install.sh must be executable"
    p = subprocess.run(["sh", "-n", str(script)], capture_output=True, text=True, timeout=10)
    assert p.returncode == 0, p.stderr
    text = script.read_text()
    bases = {"HERE": SYSTEMD, "FLEET_DIR": lab, "CERTS": lab / "certs", "REPO": ROOT}  # lab: deploy/fleet-lab + certs
    refs = re.findall(r"\$(HERE|FLEET_DIR|CERTS|REPO)/([^\"\s}]+)", text)
    assert refs
    for base, rel in refs:
        for aid in IDS if "$ID" in rel else ("",):
            path = bases[base] / rel.replace("$ID", aid)
            assert path.exists(), f"install.sh: ${base}/{rel}: no {path}"
    assert "$MISSION" in text and (LAB / MISSION_NAME).is_file() and f"$FLEET_DIR/{MISSION_NAME}" in text
    for name in UNITS:  # every unit is installed, and daemon-reload follows
        assert f'"$HERE/{name}"' in text
    assert text.index("\nsystemctl daemon-reload\n") > text.index('"$UNITS/"')
    certs = {rel for base, rel in refs if base == "CERTS"}
    assert set(ROUTER_CERTS) <= certs and {"ca.pem", "$ID.pem", "$ID.key"} <= certs and "ca.key" not in certs


def test_documented_commands_parse_and_name_existing_files():
    docs = agentd_commands(readme_section()) + agentd_commands((LAB / "README.md").read_text())
    subs = {argv[1] for _, argv in docs}
    assert {"certs", "cmd", "record", "replay", "run", "sim"} <= subs, subs
    for env, argv in docs:
        assert set(env) <= {"AGENTD_TLS_DIR", "AGENTD_TLS_ID"}, env
        try:
            build_parser().parse_args(argv[1:])
        except SystemExit:
            pytest.fail(f"not a valid command: {shlex.join(argv)}")
        for w in argv:
            if w.startswith("deploy/") and not w.startswith("deploy/fleet-lab/certs"):
                assert (ROOT / w).exists(), f"{shlex.join(argv)}: no {w}"
    for w in re.findall(r"`(deploy/[\w./@-]+)`", readme_section() + (LAB / "README.md").read_text()):
        assert (ROOT / w.rstrip("/")).exists() or w.startswith("deploy/fleet-lab/certs"), w


# --------------------------------------------------------------------------- live, on loopback


def etc_of(tmp: Path, lab: Path, files: list[str]) -> Path:
    """One machine's /etc/agentd: only the files install.sh gives it."""
    etc = tmp / "etc-agentd"
    (etc / "certs").mkdir(parents=True)
    for f in files:
        shutil.copy2(lab / f, etc / f)
    return etc


def localise(argv: list[str], etc: Path, state: Path) -> list[str]:
    out = agentd_argv() + argv[1:]
    return [w.replace(f"{ETC}/", f"{etc}/").replace(STATE, str(state)) for w in out]


def test_router_recorder_daemon_and_operator_with_the_units_command_lines(units, lab, tmp_path):
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    router_etc = etc_of(tmp_path / "fleet-router", lab, ["router.env", *(f"certs/{c}" for c in ROUTER_CERTS)])
    drone_etc = etc_of(tmp_path / "drone-a1", lab, ["a1.toml", MISSION_NAME, "certs/ca.pem", "certs/a1.pem", "certs/a1.key"])
    state = {m: tmp_path / m / "var-lib-agentd" for m in ("fleet-router", "drone-a1")}
    (state["fleet-router"] / "recordings").mkdir(parents=True)
    state["drone-a1"].mkdir(parents=True)

    def argv_env(unit: str, etc: Path, st: Path, **over: str) -> tuple[list[str], dict[str, str]]:
        u = units[unit]
        env = unit_env(u, {f"{ETC}/router.env": etc / "router.env"}) | over
        env = {k: v.replace(f"{ETC}/", f"{etc}/").replace(ETC, str(etc)) for k, v in env.items()}
        return localise(exec_argv(u, env), etc, st), {**os.environ, **env}

    over = {"AGENTD_ROUTER_LISTEN": ep, "AGENTD_RECORD_CONNECT": ep}
    procs: list[subprocess.Popen] = []
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen:
        p = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=open(logs / f"{name}.out", "wb"),
                             stderr=open(logs / f"{name}.err", "wb"), start_new_session=True)
        procs.append(p)
        return p

    def log(name: str) -> str:
        return (logs / f"{name}.err").read_text(errors="replace")

    try:
        ready = tmp_path / "router.ready"
        argv, env = argv_env("agentd-router.service", router_etc, state["fleet-router"], **over)
        router = start("router", argv + ["--ready-file", str(ready)], env)
        wait_for(lambda: ready.exists() or router.poll() is not None, 20, "the router")
        assert router.poll() is None, log("router")
        assert f"router of fleet {FLEET} listening on {ep} (mutual TLS" in log("router")

        rec_ready = tmp_path / "record.ready"
        argv, env = argv_env("agentd-record.service", router_etc, state["fleet-router"], **over)
        assert env["AGENTD_TLS_ID"] == "recorder"
        recorder = start("record", argv + ["--ready-file", str(rec_ready)], env)
        wait_for(lambda: rec_ready.exists() or recorder.poll() is not None, 20, "the recorder")
        assert recorder.poll() is None, log("record")

        # the drone's unit line, with the simulated plant instead of PX4 and the router on loopback
        argv, env = argv_env("agentd@.service", drone_etc, state["drone-a1"])
        daemon = start("a1", argv + ["--driver", "kinematic", "--set", f'zenoh.connect=["{ep}"]', "--ticks", "40"], env)
        # logged once its bus (subscribers, liveliness token) and its driver are up
        wait_for(lambda: f"agent a1 of fleet {FLEET}" in log("a1") or daemon.poll() is not None, 20, "the daemon")
        assert daemon.poll() is None, log("a1")

        # the operator's start command of the procedure, with its certificate and the router here
        (cmd_env, cmd), = [(e, a) for e, a in agentd_commands(readme_section()) if a[1] == "cmd"]
        cmd_env = {k: v.replace("deploy/fleet-lab/certs", str(lab / "certs")) for k, v in cmd_env.items()}
        cmd = [w if not w.startswith("tls/") else ep for w in cmd]
        cmd.insert(cmd.index("start"), "--wait")
        cmd.insert(cmd.index("start"), "10")
        p = subprocess.run(agentd_argv(*cmd[1:]), cwd=ROOT, env={**os.environ, **cmd_env}, capture_output=True,
                           text=True, timeout=30)
        assert p.returncode == 0, p.stderr + log("a1")
        assert json.loads(p.stdout)["agents_alive"] == ["a1"]

        assert daemon.wait(30) == 0, log("a1")
        stats = json.loads((state["drone-a1"] / "a1.stats.json").read_text())
        assert stats["agent"] == "a1" and stats["fleet"] == FLEET and stats["published"]["state"] > 0

        recorder.send_signal(signal.SIGTERM)  # as `systemctl stop agentd-record`
        assert recorder.wait(20) == 0, log("record")
        summary = json.loads((logs / "record.out").read_text())
        files = list((state["fleet-router"] / "recordings").glob(f"{FLEET}-*.mcap"))
        assert [str(f) for f in files] == [summary["out"]]
        keys = summary["per_key"]
        assert keys.get(f"dmpc/{FLEET}/agent/a1/state", 0) > 0 and keys.get(f"dmpc/{FLEET}/cmd/start") == 1, keys

        router.send_signal(signal.SIGTERM)
        assert router.wait(20) == 0, log("router")
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
