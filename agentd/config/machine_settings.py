"""Settings of one daemon's machine file (the per-drone TOML file), as frozen dataclasses.

A machine file names the agent this machine flies, its driver and the driver's settings,
how its Zenoh session finds the others, the daemon's policies and its logging, and
includes the fleet's mission file. :mod:`agentd.config.machine` reads a file into
:class:`MachineConfig`; the README's "Machine files" section documents every key.

Each class validates itself when built and raises
:class:`agentd.control.errors.InvalidSettings` naming the dotted key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from agentd.control.errors import InvalidSettings

__all__ = [
    "DaemonSettings",
    "DynamicDriverSettings",
    "KinematicDriverSettings",
    "LogSettings",
    "MachineConfig",
    "RotorpyDriverSettings",
    "ZenohSettings",
]

#: Zenoh endpoint forms the daemon accepts: ``tcp/HOST:PORT``, ``udp/HOST:PORT``,
#: ``tls/HOST:PORT``, ``quic/HOST:PORT`` (HOST a name, an IPv4 address or [IPv6]).
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic")


def check_endpoint(name: str, ep: Any) -> None:
    """``ep`` must look like ``proto/host:port`` with a known protocol and a port 0-65535."""
    ok = isinstance(ep, str) and "/" in ep
    if ok:
        proto, _, rest = ep.partition("/")
        host, sep, port = rest.rpartition(":")
        # ASCII digits only: str.isdigit() accepts "²", which int() then rejects with a ValueError
        ok = proto in ENDPOINT_PROTOCOLS and bool(sep) and bool(host) and not any(c.isspace() for c in host)
        ok = ok and port.isascii() and port.isdigit() and 0 <= int(port) <= 65535
    if not ok:
        raise InvalidSettings(name, f"expected an endpoint like \"tcp/127.0.0.1:7447\" (protocols: {', '.join(ENDPOINT_PROTOCOLS)}); got {ep!r}")


def _is_finite_number(v: Any) -> bool:
    """An int or float (not bool) that is finite; an int too large for a float is not."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # math.isfinite(10**400)
        return False


def _finite(name: str, v: Any, low: float, *, strict: bool = False) -> None:
    ok = _is_finite_number(v)
    ok = ok and (v > low if strict else v >= low)
    if not ok:
        raise InvalidSettings(name, f"must be a finite number {'>' if strict else '>='} {low}; got {v!r}")


def _int(name: str, v: Any, low: int) -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < low:
        raise InvalidSettings(name, f"must be an integer >= {low}; got {v!r}")


def _vehicle_link(table: str, link: Any, connect_timeout_s: Any, state_file: Any = "") -> None:
    """``vehicle_link`` of a simulated plant's table: "" (the plant flies inside the daemon)
    or ``udp/HOST:PORT`` of a vehicle process (`agentd emulate plant`)."""
    ok = isinstance(link, str)
    if ok and link:
        proto, _, rest = link.partition("/")
        host, sep, port = rest.rpartition(":")
        ok = proto == "udp" and bool(sep) and bool(host) and not any(c.isspace() for c in host)
        ok = ok and port.isascii() and port.isdigit() and 1 <= int(port) <= 65535
    if not ok:
        raise InvalidSettings(f"{table}.vehicle_link", "expected \"\" (the plant flies inside this daemon) or the endpoint "
                              f"of a vehicle process like \"udp/127.0.0.1:5555\"; got {link!r}")
    _finite(f"{table}.connect_timeout_s", connect_timeout_s, 0.0, strict=True)
    if link and state_file:
        raise InvalidSettings(f"{table}.state_file", "must be empty when vehicle_link is set: the vehicle process "
                              "keeps its own state (it flies on when the daemon dies)")


@dataclass(frozen=True)
class ZenohSettings:
    """Table ``[zenoh]``: how this daemon's Zenoh session meets the others.

    On one machine no extra service is needed: give each daemon a ``listen`` endpoint and
    let it ``connect`` to the others (or to one ``agentd router``). Multicast scouting is
    off by default so nothing leaves the endpoints you name."""

    mode: Literal["peer", "client"] = "peer"  #: "client" needs a router in connect
    listen: tuple[str, ...] = ()  #: endpoints to listen on, e.g. ("tcp/127.0.0.1:7451",)
    connect: tuple[str, ...] = ()  #: endpoints of other daemons or of a router
    multicast_scouting: bool = False  #: find peers by UDP multicast on the LAN
    gossip: bool = True  #: peers tell each other of the peers they know
    lease_s: float = 3.0  #: a frozen peer is declared gone after this (s); a killed one at once
    connect_timeout_s: float = 10.0  #: give up on the connect endpoints after this (s)
    tls_root_ca_file: str = ""  #: mutual TLS: the fleet CA's certificate (PEM); the three tls_* keys go together
    tls_certificate_file: str = ""  #: mutual TLS: this daemon's certificate (PEM), signed by the fleet CA
    tls_private_key_file: str = ""  #: mutual TLS: the private key of that certificate (PEM)

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise InvalidSettings("zenoh.mode", f"must be \"peer\" or \"client\"; got {self.mode!r}")
        for key in ("listen", "connect"):
            eps = getattr(self, key)
            if not isinstance(eps, tuple):
                raise InvalidSettings(f"zenoh.{key}", f"must be a list of endpoints; got {eps!r}")
            for ep in eps:
                check_endpoint(f"zenoh.{key}", ep)
        if self.mode == "client" and not self.connect:
            raise InvalidSettings("zenoh.connect", "mode \"client\" needs at least one router endpoint to connect to")
        for key in ("multicast_scouting", "gossip"):
            if not isinstance(getattr(self, key), bool):
                raise InvalidSettings(f"zenoh.{key}", f"must be true or false; got {getattr(self, key)!r}")
        _finite("zenoh.lease_s", self.lease_s, 0.1, strict=False)
        _finite("zenoh.connect_timeout_s", self.connect_timeout_s, 0.0, strict=True)
        self._check_tls()

    @property
    def tls(self) -> bool:
        """Whether this session uses mutual TLS (the three tls_* files are set)."""
        return bool(self.tls_root_ca_file)

    def _check_tls(self) -> None:
        keys = ("tls_root_ca_file", "tls_certificate_file", "tls_private_key_file")
        for key in keys:
            if not isinstance(getattr(self, key), str):
                raise InvalidSettings(f"zenoh.{key}", f"must be a path string; got {getattr(self, key)!r}")
        given = [k for k in keys if getattr(self, k)]
        if not given:
            return
        for key in keys:
            if key not in given:
                raise InvalidSettings(f"zenoh.{key}", f"must be set too, since zenoh.{given[0]} is: mutual TLS needs the "
                                      "fleet CA, this session's certificate and its private key")
        for key, marker in zip(keys, (b"CERTIFICATE", b"CERTIFICATE", b"PRIVATE KEY")):
            _check_pem(f"zenoh.{key}", getattr(self, key), marker)
        for key in ("listen", "connect"):
            for ep in getattr(self, key):
                if not ep.startswith("tls/"):
                    raise InvalidSettings(f"zenoh.{key}", "with mutual TLS (the zenoh.tls_* files, or AGENTD_TLS_DIR for "
                                          f"a tool) every endpoint must be tls/HOST:PORT (nothing unencrypted); got {ep!r}")


def _check_pem(name: str, path: str, marker: bytes) -> None:
    """``path`` is a readable PEM file holding a ``-----BEGIN ...<marker>-----`` block."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except FileNotFoundError:
        raise InvalidSettings(name, f"no such file: {path}") from None
    except IsADirectoryError:
        raise InvalidSettings(name, f"is a directory, not a PEM file: {path}") from None
    except (OSError, ValueError) as e:
        raise InvalidSettings(name, f"cannot read {path}: {getattr(e, 'strerror', None) or e}") from None
    what = "private key" if marker == b"PRIVATE KEY" else "certificate"
    if b"-----BEGIN " not in head or marker not in head:
        raise InvalidSettings(name, f"{path} is not a PEM {what} file (no -----BEGIN ...{marker.decode()}----- line)")


@dataclass(frozen=True)
class KinematicDriverSettings:
    """Table ``[driver.kinematic]``: the simulated first-order plant inside the daemon."""

    tau_s: float = 0.0  #: velocity time constant (s); 0 = ideal velocity tracking (the thesis's model)
    start_m: tuple[float, float, float] | None = None  #: start position (world ENU, m); default: the mission's
    state_file: str = ""  #: if set, the plant's position is saved here and resumed from it on restart
    command_timeout_s: float = 0.5  #: a command older than this is replaced by zero velocity (s); 0 = never
    vehicle_link: str = ""  #: "" = the plant flies inside this daemon; "udp/HOST:PORT" = a vehicle process there flies it
    connect_timeout_s: float = 5.0  #: with vehicle_link: the vehicle process must answer within this (s)

    def __post_init__(self) -> None:
        _finite("driver.kinematic.tau_s", self.tau_s, 0.0)
        _finite("driver.kinematic.command_timeout_s", self.command_timeout_s, 0.0)
        if self.start_m is not None:
            ok = isinstance(self.start_m, tuple) and len(self.start_m) == 3
            ok = ok and all(_is_finite_number(c) for c in self.start_m)
            if not ok:
                raise InvalidSettings("driver.kinematic.start_m", f"must be 3 finite numbers; got {self.start_m!r}")
        if not isinstance(self.state_file, str):
            raise InvalidSettings("driver.kinematic.state_file", f"must be a path string; got {self.state_file!r}")
        _vehicle_link("driver.kinematic", self.vehicle_link, self.connect_timeout_s, self.state_file)


def _start(name: str, v: Any) -> None:
    if v is not None:
        ok = isinstance(v, tuple) and len(v) == 3 and all(_is_finite_number(c) for c in v)
        if not ok:
            raise InvalidSettings(name, f"must be 3 finite numbers; got {v!r}")


@dataclass(frozen=True)
class DynamicDriverSettings:
    """Table ``[driver.dynamic]``: the 12-state quadrotor of the thesis (chapter 2.1) with
    its feedback-linearising velocity controller (chapter 2.2), inside the daemon."""

    vehicle: Literal["generic_1kg", "bebop2"] = "generic_1kg"  #: parameter set (sim/plants/quadrotor.py)
    rate_hz: float = 1000.0  #: internal rate of the controller and the RK4 integrator (Hz)
    start_m: tuple[float, float, float] | None = None  #: start position (world ENU, m); default: the mission's
    state_file: str = ""  #: if set, the position is saved here and resumed from it on restart
    command_timeout_s: float = 0.5  #: a command older than this is replaced by zero velocity (s); 0 = never
    vehicle_link: str = ""  #: "" = the plant flies inside this daemon; "udp/HOST:PORT" = a vehicle process there flies it
    connect_timeout_s: float = 5.0  #: with vehicle_link: the vehicle process must answer within this (s)

    def __post_init__(self) -> None:
        if self.vehicle not in ("generic_1kg", "bebop2"):
            raise InvalidSettings("driver.dynamic.vehicle", f"must be \"generic_1kg\" or \"bebop2\"; got {self.vehicle!r}")
        _finite("driver.dynamic.rate_hz", self.rate_hz, 50.0)
        if self.rate_hz > 20000:
            raise InvalidSettings("driver.dynamic.rate_hz", f"must be <= 20000 Hz; got {self.rate_hz!r}")
        _finite("driver.dynamic.command_timeout_s", self.command_timeout_s, 0.0)
        _start("driver.dynamic.start_m", self.start_m)
        if not isinstance(self.state_file, str):
            raise InvalidSettings("driver.dynamic.state_file", f"must be a path string; got {self.state_file!r}")
        _vehicle_link("driver.dynamic", self.vehicle_link, self.connect_timeout_s, self.state_file)


@dataclass(frozen=True)
class RotorpyDriverSettings:
    """Table ``[driver.rotorpy]``: the rotorpy simulator's quadrotor in its velocity
    abstraction (the optional extra ``[rotorpy]``), an independent physics model."""

    rate_hz: float = 200.0  #: rotorpy integration steps per simulated second (Hz)
    start_m: tuple[float, float, float] | None = None  #: start position (world ENU, m); default: the mission's
    command_timeout_s: float = 0.5  #: a command older than this is replaced by zero velocity (s); 0 = never
    vehicle_link: str = ""  #: "" = the plant flies inside this daemon; "udp/HOST:PORT" = a vehicle process there flies it
    connect_timeout_s: float = 5.0  #: with vehicle_link: the vehicle process must answer within this (s)

    def __post_init__(self) -> None:
        _finite("driver.rotorpy.rate_hz", self.rate_hz, 10.0)
        if self.rate_hz > 5000:
            raise InvalidSettings("driver.rotorpy.rate_hz", f"must be <= 5000 Hz; got {self.rate_hz!r}")
        _finite("driver.rotorpy.command_timeout_s", self.command_timeout_s, 0.0)
        _start("driver.rotorpy.start_m", self.start_m)
        _vehicle_link("driver.rotorpy", self.vehicle_link, self.connect_timeout_s)


def _vec3(name: str, v: Any) -> None:
    ok = isinstance(v, tuple) and len(v) == 3
    ok = ok and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)
    if not ok:
        raise InvalidSettings(name, f"must be 3 finite numbers; got {v!r}")


@dataclass(frozen=True)
class PX4DriverSettings:
    """Common part of tables ``[driver.mavlink]`` and ``[driver.mavsdk]``: a PX4 vehicle in
    offboard velocity control."""

    url: str = "udpin:127.0.0.1:14540"  #: where the vehicle's offboard link is (see the README for the forms)
    sysid: int = 1  #: the vehicle's MAVLink system id
    compid: int = 1  #: the autopilot's component id
    origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: the vehicle's local NED origin in world ENU (m)
    takeoff_altitude_m: float = 0.0  #: climb to this world z at start (m); 0 = the agent's start z in the mission
    climb_speed_m_s: float = 0.5  #: vertical speed of the take-off climb (m/s)
    setpoint_rate_hz: float = 20.0  #: rate of the setpoint stream (Hz); PX4 needs >= 2
    heartbeat_timeout_s: float = 1.0  #: no heartbeat for this long: the driver reports unhealthy (s)
    connect_timeout_s: float = 15.0  #: wait this long for the first heartbeat (s)
    command_timeout_s: float = 0.5  #: a velocity older than this is replaced by zero in the stream (s); 0 = never

    def __post_init__(self) -> None:
        t = f"driver.{getattr(self, 'TABLE', 'mavlink')}"
        if not isinstance(self.url, str) or not self.url:
            raise InvalidSettings(f"{t}.url", f"must be a connection string; got {self.url!r}")
        for key in ("sysid", "compid"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 255:
                raise InvalidSettings(f"{t}.{key}", f"must be an integer 1-255; got {v!r}")
        _vec3(f"{t}.origin_enu_m", self.origin_enu_m)
        _finite(f"{t}.takeoff_altitude_m", self.takeoff_altitude_m, 0.0)
        _finite(f"{t}.climb_speed_m_s", self.climb_speed_m_s, 0.0, strict=True)
        _finite(f"{t}.setpoint_rate_hz", self.setpoint_rate_hz, 2.0)
        _finite(f"{t}.heartbeat_timeout_s", self.heartbeat_timeout_s, 0.0, strict=True)
        _finite(f"{t}.connect_timeout_s", self.connect_timeout_s, 0.0, strict=True)
        _finite(f"{t}.command_timeout_s", self.command_timeout_s, 0.0)


@dataclass(frozen=True)
class MavlinkDriverSettings(PX4DriverSettings):
    """Table ``[driver.mavlink]``: PX4 through pymavlink. ``url`` is a pymavlink connection
    string: ``udpin:HOST:PORT`` (listen; PX4 SITL's offboard link arrives on 14540),
    ``udpout:HOST:PORT``, or a serial device ``/dev/ttyACM0`` with ``baud``."""

    TABLE = "mavlink"
    baud: int = 921600  #: serial links only
    own_sysid: int = 191  #: this companion's MAVLink system id

    def __post_init__(self) -> None:
        super().__post_init__()
        _int("driver.mavlink.baud", self.baud, 1)
        if not isinstance(self.own_sysid, int) or isinstance(self.own_sysid, bool) or not 1 <= self.own_sysid <= 255:
            raise InvalidSettings("driver.mavlink.own_sysid", f"must be an integer 1-255; got {self.own_sysid!r}")


@dataclass(frozen=True)
class MavsdkDriverSettings(PX4DriverSettings):
    """Table ``[driver.mavsdk]``: PX4 through MAVSDK. ``url`` is a MAVSDK connection URL:
    ``udpin://0.0.0.0:14540``, ``udpout://HOST:PORT``, ``serial:///dev/ttyACM0:921600``."""

    TABLE = "mavsdk"
    url: str = "udpin://127.0.0.1:14540"


@dataclass(frozen=True)
class BebopDriverSettings:
    """Table ``[driver.bebop]``: a Parrot Bebop 2 over its ARSDK3 Wi-Fi protocol, with its
    position from a motion-capture pose on ``dmpc/<fleet>/mocap/<id>``."""

    host: str = "192.168.42.1"  #: the drone's address (its own Wi-Fi); the emulator: 127.0.0.1
    discovery_port: int = 44444  #: TCP port of the JSON handshake
    d2c_port: int = 43210  #: UDP port this driver listens on for the drone (0 = any free port)
    pcmd_rate_hz: float = 40.0  #: rate of the PCMD stream (Hz)
    command_timeout_s: float = 0.2  #: a velocity older than this is sent as zeros (s)
    max_tilt_deg: float = 10.0  #: MaxTilt set at start (degrees)
    max_vertical_speed_m_s: float = 0.7  #: MaxVerticalSpeed set at start (m/s)
    max_rotation_speed_deg_s: float = 60.0  #: MaxRotationSpeed set at start (deg/s)
    velocity_gain: float = 1.5  #: velocity loop: commanded acceleration per m/s of velocity error (1/s)
    mocap_timeout_s: float = 0.3  #: no motion-capture pose for this long: unhealthy (s)
    link_timeout_s: float = 1.0  #: nothing from the drone for this long: unhealthy (s)
    takeoff_altitude_m: float = 0.0  #: hover at this world z after take-off (m); 0 = the mission start z
    connect_timeout_s: float = 10.0  #: handshake and first telemetry within this (s)

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise InvalidSettings("driver.bebop.host", f"must be a host name or address; got {self.host!r}")
        for key, low in (("discovery_port", 1), ("d2c_port", 0)):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= 65535:
                raise InvalidSettings(f"driver.bebop.{key}", f"must be a port {low}-65535; got {v!r}")
        for key in ("pcmd_rate_hz", "command_timeout_s", "max_tilt_deg", "max_vertical_speed_m_s",
                    "max_rotation_speed_deg_s", "velocity_gain", "mocap_timeout_s", "link_timeout_s", "connect_timeout_s"):
            _finite(f"driver.bebop.{key}", getattr(self, key), 0.0, strict=True)
        _finite("driver.bebop.takeoff_altitude_m", self.takeoff_altitude_m, 0.0)


STALE_POLICIES = ("obstacle", "hold")
LOST_POLICIES = ("obstacle", "hold", "land")
UNHEALTHY_POLICIES = ("hold", "land")


@dataclass(frozen=True)
class DaemonSettings:
    """Table ``[daemon]``: the tick, start-up and the safety policies."""

    start: Literal["command", "now"] = "command"  #: "command": idle until `agentd cmd start`; "now": fly at once
    stale_limit_ticks: int = 5  #: a neighbour whose newest state is older than this many ticks is stale
    stale_policy: Literal["obstacle", "hold"] = "hold"  #: stale neighbour: hover until it is fresh again, or keep clear of its last position
    stale_clearance_m: float = 0.2  #: extra distance (m) kept from a stale or lost neighbour, on top of D
    blind_flight_s: float = 0.5  #: how long a silent neighbour's vehicle may fly on, blind, on its last setpoint (its own setpoint timeout, s)
    lost_policy: Literal["obstacle", "hold", "land"] = "obstacle"  #: a neighbour whose liveliness token vanished
    unhealthy_policy: Literal["hold", "land"] = "land"  #: the driver reports unhealthy
    status_period_s: float = 1.0  #: period of the status message (s)
    tick_offset_s: float = 0.0  #: phase of this daemon's ticks within the period (s, 0 <= offset < T)
    solve_budget: float = 0.5  #: fraction of T one OSQP solve may take (its time limit); 0 = the mission's own limit
    publish_lead: float = 0.25  #: fraction of T before its grid time by which a tick's plan must be published; past it the plan in force is published, kept
    neighbor_wait: float = 0.25  #: fraction of T after its start a tick may wait for a neighbour's data of the tick before
    same_tick: bool = False  #: also use a neighbour's message of the current tick (fresher, but its age then varies)
    state_max_age_s: float = 0.1  #: a vehicle measurement older than this (s) that is not newer than the last one published is not published again: the neighbours age it instead

    def __post_init__(self) -> None:
        if self.start not in ("command", "now"):
            raise InvalidSettings("daemon.start", f"must be \"command\" or \"now\"; got {self.start!r}")
        _int("daemon.stale_limit_ticks", self.stale_limit_ticks, 1)
        for key, options in (("stale_policy", STALE_POLICIES), ("lost_policy", LOST_POLICIES), ("unhealthy_policy", UNHEALTHY_POLICIES)):
            if getattr(self, key) not in options:
                raise InvalidSettings(f"daemon.{key}", f"must be one of {', '.join(options)}; got {getattr(self, key)!r}")
        _finite("daemon.stale_clearance_m", self.stale_clearance_m, 0.0)
        _finite("daemon.blind_flight_s", self.blind_flight_s, 0.0)
        _finite("daemon.status_period_s", self.status_period_s, 0.0, strict=True)
        _finite("daemon.tick_offset_s", self.tick_offset_s, 0.0)
        _finite("daemon.solve_budget", self.solve_budget, 0.0)
        _finite("daemon.state_max_age_s", self.state_max_age_s, 0.0)
        _finite("daemon.neighbor_wait", self.neighbor_wait, 0.0)
        _finite("daemon.publish_lead", self.publish_lead, 0.0)
        if self.neighbor_wait + self.publish_lead >= 1.0:
            raise InvalidSettings("daemon.neighbor_wait", f"plus daemon.publish_lead must be below 1 (fractions of T, "
                                  f"what is left is the tick's time to plan); got {self.neighbor_wait!r} + {self.publish_lead!r}")
        if not isinstance(self.same_tick, bool):
            raise InvalidSettings("daemon.same_tick", f"must be true or false; got {self.same_tick!r}")
        if self.solve_budget > 1.0:
            raise InvalidSettings("daemon.solve_budget", f"must be at most 1 (a fraction of T); got {self.solve_budget!r}")


LOG_LEVELS = ("debug", "info", "warning", "error")


@dataclass(frozen=True)
class LogSettings:
    """Table ``[log]``: the daemon's text log (the bus traffic is recorded by `agentd record`)."""

    level: Literal["debug", "info", "warning", "error"] = "info"
    file: str = ""  #: also append the log to this file
    record: str = ""  #: if set, this daemon records the whole fleet's bus traffic to this MCAP file

    def __post_init__(self) -> None:
        if self.level not in LOG_LEVELS:
            raise InvalidSettings("log.level", f"must be one of {', '.join(LOG_LEVELS)}; got {self.level!r}")
        for key in ("file", "record"):
            if not isinstance(getattr(self, key), str):
                raise InvalidSettings(f"log.{key}", f"must be a path string; got {getattr(self, key)!r}")


@dataclass(frozen=True)
class MachineConfig:
    """A resolved machine file: the agent, its driver, transport, policies, log and mission."""

    agent_id: str  #: key ``agent.id``: must be an id of the mission
    mission: Any  #: the included :class:`agentd.config.mission.Mission`
    driver: str = "kinematic"  #: key ``driver.name``
    driver_settings: dict[str, Any] = field(default_factory=dict)  #: name -> settings object of each ``[driver.<name>]`` table given
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    daemon: DaemonSettings = field(default_factory=DaemonSettings)
    log: LogSettings = field(default_factory=LogSettings)
    source: str = "<memory>"
