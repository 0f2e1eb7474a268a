"""Zenoh sessions for the daemon and the tools (record, replay, cmd, router).

:func:`open_session` turns :class:`ZenohSettings` into a Zenoh config and opens it,
turning Zenoh's errors into :class:`TransportError` (one clear line). Nothing here
knows the controller; :mod:`agentd.bus.fleet` builds the daemon's view of the fleet on top.

Peers find each other only through the endpoints given (multicast scouting is off unless
asked for): on one machine, every daemon (mode "peer") listens on its own port and
connects to the others, or every daemon connects to one ``agentd router`` in mode
"client" (a peer without a listen endpoint that connects to a router hears nothing from
the other peers; a client does: docs/controller/measurements.md).

With the ``tls_*`` files of :class:`ZenohSettings` set, the session speaks mutual TLS only
(its certificate both when it listens and when it connects, and the fleet CA to check the
other side's). A router may also get an ``access_control`` section (:mod:`agentd.tools.acl`).
The command-line tools (:func:`tool_settings`) take a certificate from the environment:
``AGENTD_TLS_DIR`` (a directory written by `agentd certs`) and ``AGENTD_TLS_ID`` (whose
``<id>.pem`` and ``<id>.key`` to use).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import replace
from typing import Any

from agentd.control.errors import InvalidSettings
from agentd.config.machine_settings import ZenohSettings

__all__ = ["TLS_DIR_ENV", "TLS_ID_ENV", "TransportError", "add_tls_flags", "apply_tls_flags", "open_session", "router_settings", "tool_settings",
           "zenoh_config"]

TLS_DIR_ENV = "AGENTD_TLS_DIR"  #: tools: the certificate directory (from `agentd certs`)
TLS_ID_ENV = "AGENTD_TLS_ID"  #: tools: the id whose certificate and key to present

log = logging.getLogger("agentd.transport")


class TransportError(RuntimeError):
    """A Zenoh session could not be opened (bad endpoint, port in use, nobody to connect to)."""


def zenoh_config(z: ZenohSettings, *, router: bool = False, acl: dict[str, Any] | None = None):
    """A ``zenoh.Config`` for these settings (``router``: a router session; ``acl``: its
    ``access_control`` section)."""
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
    if router and not z.multicast_scouting:
        # a router otherwise waits scouting/delay (0.5 s) in zenoh.open for peers to scout,
        # though it scouts none: it relays for whoever connects, from the moment it listens
        put("scouting/delay", 0)
    if z.tls:
        put("transport/link/protocols", ["tls"])
        put("transport/link/tls/root_ca_certificate", z.tls_root_ca_file)
        for side in ("listen", "connect"):
            put(f"transport/link/tls/{side}_certificate", z.tls_certificate_file)
            put(f"transport/link/tls/{side}_private_key", z.tls_private_key_file)
        put("transport/link/tls/enable_mtls", True)
    if acl is not None:
        put("access_control", acl)
    return c


def open_session(z: ZenohSettings, *, router: bool = False, what: str = "zenoh", acl: dict[str, Any] | None = None):
    """Open a session; raises :class:`TransportError` with the endpoints in the text."""
    import zenoh

    cfg = zenoh_config(z, router=router, acl=acl)
    try:
        return zenoh.open(cfg)
    except Exception as e:
        eps = []
        if z.listen:
            eps.append("listen " + ", ".join(z.listen))
        if z.connect:
            eps.append("connect " + ", ".join(z.connect))
        reason = str(e).split(" at /")[0]  # drop the Rust source location
        if z.tls and "Unable to connect" in reason:
            reason += " (mutual TLS: is the router up, and are both certificates from the same fleet CA?)"
        raise TransportError(f"cannot open the Zenoh session of {what} ({'; '.join(eps) or 'no endpoints'}): {reason}") from None


def _tls_from_env() -> dict[str, str]:
    """The tls_* settings named by AGENTD_TLS_DIR and AGENTD_TLS_ID, or {} when neither is set."""
    d, cid = os.environ.get(TLS_DIR_ENV, ""), os.environ.get(TLS_ID_ENV, "")
    if not d and not cid:
        return {}
    if not d or not cid:
        missing, given = (TLS_DIR_ENV, TLS_ID_ENV) if not d else (TLS_ID_ENV, TLS_DIR_ENV)
        raise InvalidSettings(missing, f"must be set too, since {given} is (the certificate directory and the id "
                              "whose certificate to use)")
    d = os.path.abspath(os.path.expanduser(d))
    return {"tls_root_ca_file": os.path.join(d, "ca.pem"), "tls_certificate_file": os.path.join(d, f"{cid}.pem"),
            "tls_private_key_file": os.path.join(d, f"{cid}.key")}


def tool_settings(connect: tuple[str, ...] | list[str], listen: tuple[str, ...] | list[str] = ()) -> ZenohSettings:
    """Settings for a command-line tool (record, replay, cmd): a client of the given
    endpoints (a router, or any daemon of a mesh: a peer serves its clients), relaying
    nothing itself. With only ``listen`` it is a peer the daemons connect to.

    With ``AGENTD_TLS_DIR`` and ``AGENTD_TLS_ID`` in the environment the session uses that
    certificate (mutual TLS; every endpoint must then be ``tls/``)."""
    tls = _tls_from_env()
    if not connect:
        return ZenohSettings(mode="peer", listen=tuple(listen), **tls)
    return ZenohSettings(mode="client", listen=tuple(listen), connect=tuple(connect), **tls)


def router_settings(listen: tuple[str, ...] | list[str], connect: tuple[str, ...] | list[str] = (),
                    **tls: str) -> ZenohSettings:
    """Settings of a router session; ``tls``: the ``tls_*`` fields (mutual TLS only)."""
    return replace(ZenohSettings(), listen=tuple(listen), connect=tuple(connect), **tls)


# --------------------------------------------------------------------------- the tools' flags


def add_tls_flags(parser) -> None:
    """--tls-dir/--tls-id on an argparse ``parser`` of a tool that opens a session as one identity."""
    parser.add_argument("--tls-dir", dest="tool_tls_dir", default=None, metavar="DIR",
                        help="mutual TLS: the certificate directory written by `agentd certs` (default: $AGENTD_TLS_DIR)")
    parser.add_argument("--tls-id", dest="tool_tls_id", default=None, metavar="ID",
                        help="mutual TLS: whose certificate to present, e.g. op or recorder (default: $AGENTD_TLS_ID)")


def apply_tls_flags(args) -> None:
    """--tls-dir/--tls-id of a tool: the same as AGENTD_TLS_DIR/AGENTD_TLS_ID (they win).
    Raises ValueError when only one of the two is known."""
    d, i = getattr(args, "tool_tls_dir", None), getattr(args, "tool_tls_id", None)
    if d is None and i is None:
        return
    d = d if d is not None else os.environ.get(TLS_DIR_ENV)
    i = i if i is not None else os.environ.get(TLS_ID_ENV)
    if not d or not i:
        raise ValueError("--tls-dir and --tls-id go together (or with AGENTD_TLS_DIR / AGENTD_TLS_ID)")
    os.environ[TLS_DIR_ENV], os.environ[TLS_ID_ENV] = str(d), str(i)
