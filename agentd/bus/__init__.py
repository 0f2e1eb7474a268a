"""The fleet's network: the versioned msgpack wire format (:mod:`agentd.bus.wire`),
Zenoh sessions with TLS and access control (:mod:`agentd.bus.transport`) and one agent's
view of the fleet (:mod:`agentd.bus.fleet`)."""
