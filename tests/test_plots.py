"""The trial figures render to valid, non-blank PNGs for realistic synthetic trials."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from agentd.control.settings import Obstacle
from sim.batch import plots
from sim.batch.result import TrialResult, formation_errors

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NAMES = ["paths.png", "distances.png", "inputs.png", "formation_error.png"]
T_S = 0.1


def _make_result(mission, starts, offsets, bend_m, steps, *, obstacles=(), E_m=None,
                 listens_to=None, D_m=0.5, tolerance_m=0.05, seed=0):
    """Agents glide from `starts` into formation `offsets` (around the origin at z = 1 m).

    Each path is a smoothstep from start to goal plus a sideways bulge of `bend_m` metres
    (scalar or one per agent, left of the direction of travel), so paths curve like
    avoidance manoeuvres.
    The commands are the finite differences of the positions with a little seeded noise.
    """
    rng = np.random.default_rng(seed)
    starts = np.asarray(starts, float)
    offsets = np.asarray(offsets, float)
    n = starts.shape[0]
    goals = offsets + np.array([0.0, 0.0, 1.0])
    s = np.linspace(0.0, 1.0, steps + 1)
    s = np.clip(1.2 * s, 0.0, 1.0)  # arrive at 83 % of the run, then hover
    s = s * s * (3 - 2 * s)
    delta = goals - starts  # (N, 3)
    left = np.stack([-delta[:, 1], delta[:, 0], np.zeros(n)], axis=1)
    left /= np.maximum(np.linalg.norm(left, axis=1, keepdims=True), 1e-9)
    bend = np.broadcast_to(np.asarray(bend_m, float), (n,))[None, :, None]
    pos = starts[None] + s[:, None, None] * delta[None] + bend * np.sin(np.pi * s)[:, None, None] * left[None]
    pos = pos + rng.normal(0.0, 0.002, pos.shape)
    commands = np.diff(pos, axis=0) / T_S + rng.normal(0.0, 0.02, (steps, n, 3))
    err = formation_errors(pos, offsets)
    below = np.flatnonzero(err <= tolerance_m)
    if listens_to is None:
        listens_to = tuple(tuple(j for j in range(n) if j != i) for i in range(n))
    return TrialResult(
        mission=mission,
        ids=tuple(f"a{i + 1}" for i in range(n)),
        T_s=T_S,
        positions_m=pos,
        commands_m_s=commands,
        offsets_m=offsets,
        listens_to=listens_to,
        controlled=(True,) * n,
        obstacles=tuple(obstacles),
        D_m=D_m,
        E_m=E_m,
        tolerance_m=tolerance_m,
        formation_error_m=err,
        reached_step=int(below[0]) if below.size else None,
        fallbacks=np.zeros((steps, n), bool),
        slack_active=np.zeros((steps, n), bool),
        tick_time_s=np.full((steps, n), 1e-3),
        solve_time_s=np.full((steps, n), 5e-4),
    )


def two_agent_swap(**kw):
    """Two agents swap sides around a post at the origin, each bending its own way."""
    return _make_result("swap-2", starts=[[-3.0, 0.0, 1.0], [3.0, 0.0, 1.0]],
                        offsets=[[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]], bend_m=[1.5, 1.1], steps=80,
                        obstacles=[Obstacle((0.0, 0.0), 0.3)], **kw)


def four_agent_square(E_m=None):
    """Four agents in a line fly north into a 2 m square, bending around a post; ring graph."""
    starts = [[-3.0, -3.0, 0.5], [-1.0, -3.0, 0.8], [1.0, -3.0, 1.2], [3.0, -3.0, 1.0]]
    offsets = [[-1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, -1.0, 0.0]]
    ring = tuple(((i - 1) % 4, (i + 1) % 4) for i in range(4))
    return _make_result("square-4", starts, offsets, bend_m=[0.6, 0.6, -0.5, -0.6], steps=60, E_m=E_m,
                        listens_to=ring, obstacles=[Obstacle((0.0, -1.2), 0.2), Obstacle((3.0, 1.5), 0.0)])


def thirty_agents(E_m=None):
    """30 agents on a 6 m circle go to the antipodal point of a 3 m circle, spiralling."""
    n = 30
    ang = 2 * np.pi * np.arange(n) / n
    starts = np.stack([6 * np.cos(ang), 6 * np.sin(ang), np.ones(n)], axis=1)
    offsets = np.stack([-3 * np.cos(ang), -3 * np.sin(ang), np.zeros(n)], axis=1)
    ring = tuple(((i - 1) % n, (i + 1) % n) for i in range(n))
    return _make_result("circle-30", starts, offsets, bend_m=2.0, steps=100, E_m=E_m, listens_to=ring,
                        obstacles=[Obstacle((0.0, 0.0), 0.5)])


def single_agent():
    return _make_result("solo", starts=[[0.0, 0.0, 0.0]], offsets=[[1.0, 2.0, 0.0]], bend_m=0.5,
                        steps=30, listens_to=((),))


def _assert_png(path: Path) -> None:
    assert path.is_file(), path
    with open(path, "rb") as fh:
        assert fh.read(8) == PNG_SIGNATURE, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4), (path, img.shape)
    assert img.shape[0] > 200 and img.shape[1] > 200, (path, img.shape)
    assert float(img[..., :3].std()) > 0.01, f"{path} looks blank"


CASES = {
    "swap2-noconn": lambda: two_agent_swap(),
    "swap2-conn": lambda: two_agent_swap(E_m=7.0),
    "square4-noconn": lambda: four_agent_square(),
    "square4-conn": lambda: four_agent_square(E_m=2.25),
    "thirty-conn": lambda: thirty_agents(E_m=2.5),
    "thirty-noconn": lambda: thirty_agents(),
    "solo-noobstacle": single_agent,
}


@pytest.mark.parametrize("name", list(CASES))
def test_write_trial_plots_gives_four_valid_pngs(name, tmp_path):
    import matplotlib.pyplot as plt

    result = CASES[name]()
    out = tmp_path / name / "nested"  # created on demand
    paths = plots.write_trial_plots(result, out, u_min=(-2.0, -2.0, -0.5), u_max=(2.0, 2.0, 0.5))
    assert [p.name for p in paths] == NAMES
    assert all(p.parent == out for p in paths)
    for p in paths:
        _assert_png(p)
    assert plt.get_fignums() == [], "figures must be closed after saving"


def test_without_bounds_and_without_reaching(tmp_path):
    result = two_agent_swap()
    result.reached_step = None
    paths = plots.write_trial_plots(result, tmp_path)
    for p in paths:
        _assert_png(p)


def test_synthetic_trials_are_meaningful():
    """The fixtures really converge and the two-agent swap really clears the post."""
    swap = two_agent_swap()
    assert swap.reached_step is not None
    assert swap.min_obstacle_clearance_m() > swap.D_m
    assert swap.min_pair_distance_m() > swap.D_m
    square = four_agent_square(E_m=2.25)
    assert square.reached_step is not None
    assert square.min_obstacle_clearance_m() > square.D_m
    assert single_agent().formation_error_m.max() == 0.0


def test_single_plot_functions_return_their_path(tmp_path):
    result = four_agent_square(E_m=2.25)
    assert plots.plot_paths(result, tmp_path / "p.png") == tmp_path / "p.png"
    assert plots.plot_distances(result, tmp_path / "d.png") == tmp_path / "d.png"
    assert plots.plot_inputs(result, tmp_path / "i.png") == tmp_path / "i.png"
    assert plots.plot_formation_error(result, tmp_path / "f.png") == tmp_path / "f.png"


def test_figure_is_closed_when_drawing_fails(tmp_path):
    import matplotlib.pyplot as plt

    with pytest.raises(IndexError):
        plots.plot_inputs(two_agent_swap(), tmp_path / "i.png", u_min=(-1.0,))  # needs 3 bounds
    assert plt.get_fignums() == []
    assert not (tmp_path / "i.png").exists()


def test_backend_is_agg():
    import matplotlib

    assert matplotlib.get_backend().lower() == "agg"
