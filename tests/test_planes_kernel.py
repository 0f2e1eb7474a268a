"""The compiled plane rows (agentd/control/_planes.c) against the numpy code they were
written from (agentd.control.mpc, ``_fill_plane_rows``): the same QP at every tick,
bitwise, and so the same flight.

Each case flies a short batch trial twice, once with every controller's
``compiled_rows`` off and once on, and compares a hash of the QP's data (A's values,
both bounds and q) taken at every solve, and the trajectories. The cases cover what the
kernel does: posts, a moving formation's shared room, fewer neighbour slots than
neighbours (the slot choice and the dropped count), no right-hand turn, a lagging
vehicle model, and generated missions nobody tuned."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from agentd.config.mission import load_mission
from agentd.control import mpc
from sim.batch.trial import run_trial

MISSIONS = Path(__file__).resolve().parents[1] / "deploy" / "missions"

pytestmark = pytest.mark.skipif(not mpc.PLANE_ROWS_COMPILED, reason="needs the compiled plane rows: a C compiler and "
                                "Python's headers when the project is installed (setup.py builds agentd/control/_planes.c)")


def _fly(mission, compiled: bool) -> tuple[list[str], np.ndarray, np.ndarray, int]:
    """(a hash of the QP's data at each solve, positions, commands, ticks whose rows the
    kernel wrote) of one trial."""
    hashes: list[str] = []
    kernel = [0]
    init, solve, rows = mpc.AgentController.__init__, mpc.AgentController._solve, mpc.AgentController._compiled_plane_rows

    def _init(self, *a, **kw):
        init(self, *a, **kw)
        self.compiled_rows = compiled

    def _solve(self, shifted, update_P):
        h = hashlib.sha256()
        for arr in (self._A_vals, self._l, self._u, self._q):
            h.update(np.ascontiguousarray(arr).tobytes())
        hashes.append(h.hexdigest())
        return solve(self, shifted, update_P)

    def _rows(self, *a):
        kernel[0] += 1
        return rows(self, *a)

    mpc.AgentController.__init__, mpc.AgentController._solve, mpc.AgentController._compiled_plane_rows = _init, _solve, _rows
    try:
        r = run_trial(mission, seed=0)
    finally:
        mpc.AgentController.__init__, mpc.AgentController._solve, mpc.AgentController._compiled_plane_rows = init, solve, rows
    return hashes, r.positions_m, r.commands_m_s, kernel[0]


def _same(mission) -> int:
    a, b = _fly(mission, False), _fly(mission, True)
    assert len(a[0]) == len(b[0]) > 0
    first = next((k for k, (x, y) in enumerate(zip(a[0], b[0])) if x != y), None)
    assert first is None, f"{mission.name}: the QP differs first at solve {first} of {len(a[0])}"
    assert a[1].tobytes() == b[1].tobytes() and np.array_equal(a[2], b[2], equal_nan=True)
    assert a[3] == 0 and b[3] >= 0.9 * len(b[0]), (a[3], b[3], len(b[0]))  # the kernel wrote (nearly) every tick's rows
    return len(a[0])


PLANES = ["avoidance.hard_form=planes", "avoidance.margin=0.0"]  # these missions fly the thesis's rows otherwise


@pytest.mark.parametrize("name, sets", [
    ("formation-4-post.toml", ["sim.max_steps=120", *PLANES]),  # a post
    ("reshape-12-moving.toml", ["sim.max_steps=80"]),  # a moving formation: the shared room, posts
    ("swap-square-4.toml", ["sim.max_steps=120", *PLANES, "avoidance.right_hand_deg=0"]),  # no right-hand turn
    ("swap-square-4.toml", ["sim.max_steps=120", *PLANES, "controller.velocity_tau_s=0.2"]),  # a lagging model
])
def test_the_compiled_rows_are_the_numpy_rows_bitwise(name, sets):
    assert _same(load_mission(MISSIONS / name, sets)) >= 100


def test_fewer_slots_than_neighbours_choose_and_drop_alike():
    """reshape-12-moving with 8 slots for 11 neighbours: the nearest in reach per step, the
    rest dropped (and counted) the same way."""
    m = load_mission(MISSIONS / "reshape-12-moving.toml", ["sim.max_steps=60", "avoidance.neighbor_slots=8"])
    assert _same(m) >= 12 * 50


@pytest.mark.parametrize("n, seed", [(3, 1), (6, 2)])
def test_generated_moving_missions_fly_the_same(n, seed):
    from dataclasses import replace

    from sim.batch.moving import generated_mission

    m = generated_mission(n, seed)
    assert _same(replace(m, sim=replace(m.sim, max_steps=80))) >= n * 60
