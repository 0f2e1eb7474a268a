"""Zenoh sessions for the daemon and the tools (record, replay, cmd, router).

:func:`open_session` turns :class:`ZenohSettings` into a Zenoh config and opens it,
turning Zenoh's errors into :class:`TransportError` (one clear line). Nothing here
knows the controller; :mod:`agentd.bus` builds the daemon's view of the fleet on top.

Peers find each other only through the endpoints given (multicast scouting is off unless
asked for): on one machine, every daemon listens on its own port and connects to the
others, or everyone connects to one ``agentd router``.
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
        raise TransportError(f"{what}: cannot open the Zenoh session ({'; '.join(eps) or 'no endpoints'}): {e}") from None


def tool_settings(connect: tuple[str, ...] | list[str], listen: tuple[str, ...] | list[str] = ()) -> ZenohSettings:
    """Settings for a command-line tool (record, replay, cmd): a peer that connects to the
    given endpoints and relays nothing itself."""
    return ZenohSettings(mode="peer", listen=tuple(listen), connect=tuple(connect), gossip=True)


def router_settings(listen: tuple[str, ...] | list[str], connect: tuple[str, ...] | list[str] = ()) -> ZenohSettings:
    return replace(ZenohSettings(), listen=tuple(listen), connect=tuple(connect))
