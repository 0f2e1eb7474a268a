"""Zenoh sessions for the daemon and the tools (record, replay, cmd, router).

:func:`open_session` turns :class:`ZenohSettings` into a Zenoh config and opens it,
turning Zenoh's errors into :class:`TransportError` (one clear line). Nothing here
knows the controller; :mod:`agentd.bus` builds the daemon's view of the fleet on top.

Peers find each other only through the endpoints given (multicast scouting is off unless
asked for): on one machine, every daemon (mode "peer") listens on its own port and
connects to the others, or every daemon connects to one ``agentd router`` in mode
"client" (measured: peers without a listen endpoint that connect to a router receive
nothing from each other; clients do).
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace

from agentd.machine_settings import ZenohSettings

__all__ = ["TransportError", "open_session", "router_settings", "tool_settings", "zenoh_config"]

log = logging.getLogger("agentd.transport")


class TransportError(RuntimeError):
    """A Zenoh session could not be opened (bad endpoint, port in use, nobody to connect to)."""


def zenoh_config(z: ZenohSettings, *, router: bool = False):
    """A ``zenoh.Config`` for these settings (``router``: a router session)."""
    import zenoh

    c = zenoh.Config()

    def put(key: str, value) -> None:
        try:
            c.insert_json5(key, json.dumps(value))
        except Exception as e:  # zenoh raises ZError for a rejected key or value
            raise TransportError(f"zenoh config {key} = {value!r}: {e}") from None

    put("mode", "router" if router else z.mode)
    put("listen/endpoints", list(z.listen))
    put("connect/endpoints", list(z.connect))
    put("scouting/multicast/enabled", z.multicast_scouting)
    put("scouting/gossip/enabled", z.gossip)
    put("transport/link/tx/lease", int(round(z.lease_s * 1000)))
    put("connect/timeout_ms", int(round(z.connect_timeout_s * 1000)))
    put("connect/exit_on_failure", bool(z.connect) and not router)
    put("timestamping/enabled", router)
    return c


def open_session(z: ZenohSettings, *, router: bool = False, what: str = "zenoh"):
    """Open a session; raises :class:`TransportError` with the endpoints in the text."""
    import zenoh

    cfg = zenoh_config(z, router=router)
    try:
        return zenoh.open(cfg)
    except Exception as e:
        eps = []
        if z.listen:
            eps.append("listen " + ", ".join(z.listen))
        if z.connect:
            eps.append("connect " + ", ".join(z.connect))
        reason = str(e).split(" at /")[0]  # drop the Rust source location
        raise TransportError(f"cannot open the Zenoh session of {what} ({'; '.join(eps) or 'no endpoints'}): {reason}") from None


def tool_settings(connect: tuple[str, ...] | list[str], listen: tuple[str, ...] | list[str] = ()) -> ZenohSettings:
    """Settings for a command-line tool (record, replay, cmd): a client of the given
    endpoints (a router, or any daemon of a mesh: a peer serves its clients), relaying
    nothing itself. With only ``listen`` it is a peer the daemons connect to."""
    if not connect:
        return ZenohSettings(mode="peer", listen=tuple(listen))
    return ZenohSettings(mode="client", listen=tuple(listen), connect=tuple(connect))


def router_settings(listen: tuple[str, ...] | list[str], connect: tuple[str, ...] | list[str] = ()) -> ZenohSettings:
    return replace(ZenohSettings(), listen=tuple(listen), connect=tuple(connect))
