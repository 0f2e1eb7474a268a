"""An agent's controller built from the mission, the same way for the daemon and the batch
simulator: what is simulated is what flies, and neither imports the other.

The daemon builds its own agent's with :func:`build_controller`; the batch simulator all of
them with :func:`build_controllers` (one consensus path shared by all, which is the same
deterministic path each agent would compute on its own).
"""

from __future__ import annotations

import numpy as np

from agentd.config.mission import Mission
from agentd.control.consensus import ConsensusPath
from agentd.control.mpc import AgentController
from agentd.control.path import FormationPath

__all__ = ["build_controller", "build_controllers", "formation_path"]


def formation_path(mission: Mission, start_k: float = 0.0) -> FormationPath | None:
    """The mission's moving formation reference from tick ``start_k`` (None: it has no path)."""
    if not mission.path.moves:
        return None
    return FormationPath.from_settings(mission.path, mission.mpc.controller.T, start_k)


def _path(mission: Mission) -> ConsensusPath | None:
    """The predefined consensus path (thesis (4.2)) when the mission's reference asks for it."""
    if mission.mpc.controller.reference != "predefined_path":
        return None
    index = {a.id: i for i, a in enumerate(mission.agents)}
    return ConsensusPath(
        mission.mpc.controller.T,
        np.array([a.start_m for a in mission.agents]),
        np.array([a.offset_m for a in mission.agents]),
        [[index[j] for j in a.listens_to] for a in mission.agents],
    )


def build_controller(mission: Mission, agent_id: str, *, path: ConsensusPath | None = None) -> AgentController | None:
    """The controller of agent ``agent_id`` (None for an anchor, which is not controlled).
    ``path``: a consensus path already built for this mission (else built when needed)."""
    i = mission.index(agent_id)
    a = mission.agents[i]
    if not a.controlled:
        return None
    if path is None:
        path = _path(mission)
    return AgentController(mission.mpc, a.id, a.offset_m, len(mission.agents) - 1, path=path, agent_index=i,
                           consensus_neighbors=len(a.listens_to), moving=formation_path(mission),
                           tracks_path=a.id in mission.path_trackers,
                           one_way=one_way_neighbours(mission, a.id))


def one_way_neighbours(mission: Mission, agent_id: str) -> frozenset[str]:
    """The agents joined to ``agent_id`` by a one-way edge of the mission's graph: it listens
    to them and they not to it, or the other way round (a leader and its followers)."""
    me = mission.agents[mission.index(agent_id)]
    return frozenset(b.id for b in mission.agents
                     if b.id != agent_id and (b.id in me.listens_to) != (agent_id in b.listens_to))


def build_controllers(mission: Mission) -> list[AgentController | None]:
    """One controller per agent of the mission, in its order (None for anchors)."""
    path = _path(mission)
    return [build_controller(mission, a.id, path=path) for a in mission.agents]
