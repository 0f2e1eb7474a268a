"""Access control of a fleet's router: who may publish and subscribe what, by certificate.

:func:`fleet_acl` builds the ``access_control`` section of a Zenoh router's config for one
fleet. A session is recognised by the common name of the certificate it presented over
mutual TLS (the ids of `agentd certs`); everything not allowed below is denied:

- an **agent** ``<id>`` may put, delete and declare liveliness tokens under its own keys
  ``dmpc/<fleet>/agent/<id>/**`` (state, plan, status, config, its ``alive`` token), and
  read the fleet: subscribe to ``dmpc/<fleet>/**`` (data and liveliness) and receive
  what is published there; of the fleet commands it may put only ``hold``, the safe one,
  which a path-tracking agent that cannot follow tells the fleet (docs/controller/moving.md,
  "Blocked");
- an **operator** may put fleet commands (``dmpc/<fleet>/cmd/**``) and read the fleet;
- a **mocap** source may put poses under ``dmpc/<fleet>/mocap/**`` and nothing else;
- a **tool** (a recorder) may only read the fleet;
- another **router** of the fleet (common name ``router``) may exchange everything under
  ``dmpc/<fleet>/**``: the router it comes from has checked its own sessions.

Which message kinds each of these needs was measured (docs/guides/machines.md, "Security: certificates and
access control"): under default deny a publication passes only if the publisher's
``put`` is allowed on ingress, the subscriber's ``declare_subscriber`` on ingress, the
``put`` to the subscriber on egress, and the subscriber's declaration towards the
publisher on egress (without it a client never sends: it knows of no subscriber).

:func:`run_fleet_router` runs such a router: TLS only, mutual TLS, this ACL.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import Any

from agentd.tools.certs import ROUTER_ID, CertsError, check_ids, load_fleet_certs
from agentd.config.mission import is_valid_name

__all__ = ["READ_EGRESS", "READ_INGRESS", "fleet_acl", "fleet_router_settings", "run_fleet_router"]

log = logging.getLogger("agentd.router")

#: what a reader sends the router: its subscriptions (data and liveliness)
READ_INGRESS = ["declare_subscriber", "declare_liveliness_subscriber"]
#: what the router sends a reader: the samples and the liveliness tokens of the fleet
READ_EGRESS = ["put", "delete", "liveliness_token"]
_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"]


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(keys)}


def fleet_acl(fleet: str, agents: Sequence[str], operators: Sequence[str] = (), tools: Sequence[str] = (),
              mocap: Sequence[str] = (), routers: Sequence[str] = (ROUTER_ID,)) -> dict[str, Any]:
    """The ``access_control`` config (a JSON-able dict) of a router of ``fleet``.

    Ids are certificate common names; they must be valid names, each in one role only."""
    if not is_valid_name(fleet):
        raise CertsError(f"fleet: {fleet!r} is not a valid fleet name")
    check_ids(list(agents), list(operators), list(tools), list(mocap))
    fk = f"dmpc/{fleet}/**"
    rules = [
        _rule("read-ingress", "ingress", READ_INGRESS, [fk]),
        _rule("read-egress", "egress", READ_EGRESS, [fk]),
        # a publisher's session sends only to subscribers it knows of: tell it about them
        _rule("publisher-egress", "egress", ["declare_subscriber"], [fk]),
        _rule("command", "ingress", ["put"], [f"dmpc/{fleet}/cmd/**"]),
        _rule("hold", "ingress", ["put"], [f"dmpc/{fleet}/cmd/hold"]),
        _rule("mocap", "ingress", ["put", "delete"], [f"dmpc/{fleet}/mocap/**"]),
        _rule("router-ingress", "ingress", _ALL, [fk]),
        _rule("router-egress", "egress", _ALL, [fk]),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for a in agents:
        rules.append(_rule(f"own-{a}", "ingress", ["put", "delete", "liveliness_token"], [f"dmpc/{fleet}/agent/{a}/**"]))
        subjects.append({"id": f"agent-{a}", "cert_common_names": [a]})
        policies.append({"id": f"agent-{a}", "subjects": [f"agent-{a}"],
                         "rules": [f"own-{a}", "hold", "read-ingress", "read-egress", "publisher-egress"]})
    for role, ids, rs in (
        ("operators", operators, ["command", "read-ingress", "read-egress", "publisher-egress"]),
        ("tools", tools, ["read-ingress", "read-egress"]),
        ("mocap", mocap, ["mocap", "publisher-egress"]),
        ("routers", routers, ["router-ingress", "router-egress"]),
    ):
        if ids:
            subjects.append({"id": role, "cert_common_names": list(ids)})
            policies.append({"id": role, "subjects": [role], "rules": rs})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def fleet_router_settings(tls_dir: str, listen: Sequence[str], connect: Sequence[str] = (), fleet: str | None = None):
    """(ZenohSettings, access_control dict, FleetCerts) of a TLS-only router of the fleet whose
    certificates `agentd certs` wrote to ``tls_dir``. Raises :class:`CertsError` for a bad
    directory or a fleet that is not the directory's, InvalidSettings for a bad endpoint."""
    from agentd.bus.transport import router_settings

    fc = load_fleet_certs(tls_dir)
    if fleet is not None and fleet != fc.fleet:
        raise CertsError(f"--fleet {fleet}: the certificates of --tls-dir {tls_dir} are those of fleet {fc.fleet!r}")
    z = router_settings(listen, connect, tls_root_ca_file=fc.ca, tls_certificate_file=fc.certificate(ROUTER_ID),
                        tls_private_key_file=fc.private_key(ROUTER_ID))
    return z, fleet_acl(fc.fleet, fc.agents, fc.operators, fc.tools, fc.mocap), fc


def run_fleet_router(tls_dir: str, listen: Sequence[str], connect: Sequence[str] = (), *, fleet: str | None = None,
                     stop: threading.Event | None = None, ready_file: str | None = None) -> None:
    """A router of one fleet: listens on TLS endpoints only, demands a certificate of the
    fleet's CA from every session (mutual TLS) and applies :func:`fleet_acl`."""
    from agentd.bus.transport import open_session

    z, acl, fc = fleet_router_settings(tls_dir, listen, connect, fleet)
    stop = stop or threading.Event()
    from agentd.tools.cmd import serve
    from agentd.runtime.signals import StopSignals

    with StopSignals(stop):
        session = open_session(z, router=True, acl=acl, what="agentd router")
        serve(session, f"router of fleet {fc.fleet} listening on {', '.join(z.listen)} (mutual TLS, access control: "
              f"{len(fc.agents)} agents, {len(fc.operators)} operators, {len(fc.tools)} tools, {len(fc.mocap)} mocap)",
              stop, ready_file)
