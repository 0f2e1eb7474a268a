"""The machine-wide tables of a machine file (``[zenoh]``, ``[daemon]``, ``[log]``) and the
resolved :class:`MachineConfig`. Each driver declares its own ``[driver.<name>]`` table in
its module (:mod:`drivers`). A bad value is an :class:`InvalidSettings` naming the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from pydantic import AfterValidator

from agentd.config.schema import Path
from agentd.control.errors import InvalidSettings
from agentd.control.keys import Bool, Float, Int, Kind, Str, key, settings

__all__ = ["DaemonSettings", "LogSettings", "MachineConfig", "ZenohSettings", "check_endpoint"]

#: Zenoh endpoint forms the daemon accepts: ``tcp/HOST:PORT``, ``udp/HOST:PORT``,
#: ``tls/HOST:PORT``, ``quic/HOST:PORT`` (HOST a name, an IPv4 address or [IPv6]).
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic")


def endpoint_ok(ep: Any, protocols: tuple[str, ...] = ENDPOINT_PROTOCOLS, low: int = 0) -> bool:
    """``ep`` looks like ``proto/host:port`` with one of ``protocols`` and a port ``low``-65535."""
    if not isinstance(ep, str) or "/" not in ep:
        return False
    proto, _, rest = ep.partition("/")
    host, sep, port = rest.rpartition(":")
    # ASCII digits only: str.isdigit() accepts "²", which int() then rejects with a ValueError
    return (proto in protocols and bool(sep) and bool(host) and not any(c.isspace() for c in host)
            and port.isascii() and port.isdigit() and low <= int(port) <= 65535)


def _endpoint(ep: str) -> str:
    if not endpoint_ok(ep):
        raise ValueError(f"expected an endpoint like \"tcp/127.0.0.1:7447\" (protocols: {', '.join(ENDPOINT_PROTOCOLS)}); got {ep!r}")
    return ep


def check_endpoint(name: str, ep: Any) -> None:
    """``ep`` must look like ``proto/host:port`` with a known protocol and a port 0-65535."""
    try:
        _endpoint(ep)
    except ValueError as e:
        raise InvalidSettings(name, str(e)) from None


Endpoints = Annotated[tuple[Annotated[Str, AfterValidator(_endpoint)], ...], Kind("array of endpoints", "an array of strings")]
_TLS = ("tls_root_ca_file", "tls_certificate_file", "tls_private_key_file")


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
    if b"-----BEGIN " not in head or marker not in head:
        what = "private key" if marker == b"PRIVATE KEY" else "certificate"
        raise InvalidSettings(name, f"{path} is not a PEM {what} file (no -----BEGIN ...{marker.decode()}----- line)")


@settings("zenoh")
class ZenohSettings:
    """Table ``[zenoh]``: how this daemon's Zenoh session meets the others. On one machine no
    extra service is needed: give each daemon a ``listen`` endpoint and let it ``connect`` to
    the others (or to one ``agentd router``). Multicast scouting is off by default so nothing
    leaves the endpoints you name."""

    mode: Literal["peer", "client"] = key("peer", doc='"client" needs a router in connect')
    listen: Endpoints = key((), doc='endpoints to listen on, e.g. ["tcp/127.0.0.1:7451"]')
    connect: Endpoints = key((), doc="endpoints of other daemons or of a router")
    multicast_scouting: Bool = key(False, doc="find peers by UDP multicast on the LAN")
    gossip: Bool = key(True, doc="peers tell each other of the peers they know")
    lease_s: Float = key(3.0, ge=0.1, unit="s", doc="a frozen peer is declared gone after this; a killed one at once")
    connect_timeout_s: Float = key(10.0, gt=0, unit="s", doc="give up on the connect endpoints after this")
    tls_root_ca_file: Path = key("", doc="mutual TLS: the fleet CA's certificate (PEM); the three tls_* keys go together")
    tls_certificate_file: Path = key("", doc="mutual TLS: this daemon's certificate (PEM), signed by the fleet CA")
    tls_private_key_file: Path = key("", doc="mutual TLS: the private key of that certificate (PEM)")

    def __post_init__(self) -> None:
        if self.mode == "client" and not self.connect:
            raise InvalidSettings("connect", "mode \"client\" needs at least one router endpoint to connect to")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            twice = next((ep for i, ep in enumerate(eps) if ep in eps[:i]), None)
            if twice is not None:
                raise InvalidSettings(name, f"lists {twice!r} twice")
        for ep in self.connect:
            if ep in self.listen:
                raise InvalidSettings("connect", f"{ep!r} is also in zenoh.listen: a daemon cannot connect to itself")
        given = [k for k in _TLS if getattr(self, k)]
        for k in _TLS if given else ():
            if not getattr(self, k):
                raise InvalidSettings(k, f"must be set too, since zenoh.{given[0]} is: mutual TLS needs the fleet CA, this "
                                         "session's certificate and its private key")
        for k, marker in zip(_TLS if given else (), (b"CERTIFICATE", b"CERTIFICATE", b"PRIVATE KEY")):
            _check_pem(k, getattr(self, k), marker)
        for name in ("listen", "connect") if given else ():
            for ep in getattr(self, name):
                if not ep.startswith("tls/"):
                    raise InvalidSettings(name, "with mutual TLS (the zenoh.tls_* files, or AGENTD_TLS_DIR for a tool) every "
                                                f"endpoint must be tls/HOST:PORT (nothing unencrypted); got {ep!r}")

    @property
    def tls(self) -> bool:
        """Whether this session uses mutual TLS (the three tls_* files are set)."""
        return bool(self.tls_root_ca_file)


STALE_POLICIES = ("obstacle", "hold")
LOST_POLICIES = ("obstacle", "hold", "land")
UNHEALTHY_POLICIES = ("hold", "land")


@settings("daemon")
class DaemonSettings:
    """Table ``[daemon]``: the tick, start-up and the safety policies."""

    start: Literal["command", "now"] = key("command", doc='"command": idle until `agentd cmd start`; "now": fly at once')
    stale_limit_ticks: Int = key(5, ge=1, unit="ticks", doc="a neighbour whose newest state is older than this is stale")
    stale_policy: Literal[STALE_POLICIES] = key("hold", doc="stale neighbour: hover until it is fresh again (once its vehicle's "
                                                            "blind flight, blind_flight_s, can be over; until then keep clear of "
                                                            "it), or keep clear of its last position")
    stale_clearance_m: Float = key(0.2, ge=0, unit="m", doc="extra distance kept from a stale or lost neighbour, on top of D")
    blind_flight_s: Float = key(0.5, ge=0, unit="s", doc="how long a silent neighbour's vehicle may fly on, blind, on its last "
                                                         "setpoint (its own setpoint timeout)")
    lost_policy: Literal[LOST_POLICIES] = key("obstacle", doc="a neighbour whose liveliness token vanished (hold: as for stale_policy)")
    unhealthy_policy: Literal[UNHEALTHY_POLICIES] = key("land", doc="the driver reports unhealthy")
    status_period_s: Float = key(1.0, gt=0, unit="s", doc="period of the status message")
    tick_offset_s: Float = key(0.0, ge=0, unit="s", doc="phase of this daemon's ticks within the period (0 <= offset < T)")
    solve_budget: Float = key(0.5, ge=0, le=1, unit="fraction of T", doc="fraction of T one OSQP solve may take (its time limit); 0 = the mission's own limit")
    publish_lead: Float = key(0.25, ge=0, unit="fraction of T", doc="fraction of T before its grid time by which a tick's plan must be published; past "
                                              "it the plan in force is published, kept")
    neighbor_wait: Float = key(0.25, ge=0, unit="fraction of T", doc="fraction of T after its start a tick may wait for a neighbour's data of the tick before")
    same_tick: Bool = key(False, doc="also use a neighbour's message of the current tick (fresher, but its age then varies)")
    state_max_age_s: Float = key(0.1, ge=0, unit="s", doc="a vehicle measurement older than this that is not newer than the last "
                                                          "one published is not published again: the neighbours age it instead")

    def __post_init__(self) -> None:
        if self.neighbor_wait + self.publish_lead >= 1.0:
            raise InvalidSettings("neighbor_wait", "plus daemon.publish_lead must be below 1 (fractions of T, what is left is the "
                                                   f"tick's time to plan); got {self.neighbor_wait!r} + {self.publish_lead!r}")


LOG_LEVELS = ("debug", "info", "warning", "error")


@settings("log")
class LogSettings:
    """Table ``[log]``: the daemon's text log (the bus traffic is recorded by `agentd record`)."""

    level: Literal[LOG_LEVELS] = key("info", doc="the lowest level logged")
    file: Path = key("", doc="also append the log to this file")
    record: Path = key("", doc="if set, this daemon records the whole fleet's bus traffic to this MCAP file")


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
