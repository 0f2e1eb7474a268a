"""The controllers of a mission, built the same way for the daemon and the batch simulator.

Below both: the daemon (agentd.runtime.daemon) and the batch simulator (sim.batch.trial) call
:func:`build_controllers`, so what is simulated is what flies, and neither imports the other.
"""

from __future__ import annotations

import numpy as np

from agentd.control.consensus import ConsensusPath
from agentd.control.mpc import AgentController
from agentd.config.mission import Mission

__all__ = ["build_controllers"]


def build_controllers(mission: Mission) -> list[AgentController | None]:
    """One controller per controlled agent (None for anchors), as the daemon builds them."""
    ids = [a.id for a in mission.agents]
    index = {a: i for i, a in enumerate(ids)}
    path = None
    if mission.mpc.controller.reference == "predefined_path":
        path = ConsensusPath(
            mission.mpc.controller.T,
            np.array([a.start_m for a in mission.agents]),
            np.array([a.offset_m for a in mission.agents]),
            [[index[j] for j in a.listens_to] for a in mission.agents],
        )
    out: list[AgentController | None] = []
    for i, a in enumerate(mission.agents):
        if not a.controlled:
            out.append(None)
            continue
        out.append(AgentController(mission.mpc, a.id, a.offset_m, len(ids) - 1, path=path, agent_index=i,
                                   consensus_neighbors=len(a.listens_to)))
    return out
