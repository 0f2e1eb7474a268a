"""Distributed MPC formation control: the agent daemon and its brain.

The packages, lowest first; a package imports only from those above it in this list
(tests/test_architecture.py walks the import graph and holds every arrow to it):

- :mod:`agentd.control`: the controller, pure math (MPC, QP backends, consensus, prediction);
- :mod:`agentd.config`: the mission, machine and fault files, loaded and checked;
- :mod:`agentd.agent`: runtime-neutral pieces the daemon and the batch simulator share
  (one agent's controller, the neighbour policy, the referee);
- :mod:`agentd.bus`: the wire format, the Zenoh transport and the fleet bus;
- :mod:`agentd.runtime`: the daemon that flies on a drone, its signals and its recorder;
- :mod:`agentd.tools`: the operator and analysis tools (launch, record, replay, export,
  view, cmd, certs, bench, fault-matrix), and :mod:`agentd.cli` on top.

Output drivers live in :mod:`drivers` (above the bus, below the runtime), the simulator in
:mod:`sim` (plants below the drivers; emulators and the batch simulator above the runtime).
"""
