"""The separating planes fly random missions without a pair closer than D (docs/safety.md).

The guarantee's conditions hold here: the batch simulator's synchronous ticks, data one
tick old, exact perception, the kinematic plant (the vehicle flies the model). The
referee judges the true motion between the ticks too. Random missions: 3 to 6 agents
scattered in a box, a random formation (offsets at least D + 0.3 m apart) assigned at
random, a post in the way in half of them, two clocks. A test alone shows only the cases
it tried; the argument is the docs page.
"""

from __future__ import annotations

import numpy as np
import pytest

from agentd.config.mission import load_mission
from sim.batch.trial import run_trial


def _random_mission(rng: np.random.Generator, n: int, T: float, post: bool) -> str:
    def spaced(count: int, half: float, gap: float) -> np.ndarray:
        pts: list[np.ndarray] = []
        while len(pts) < count:
            p = rng.uniform(-half, half, 2)
            if all(np.linalg.norm(p - q) >= gap for q in pts) and (not post or np.linalg.norm(p) >= 1.0):
                pts.append(p)
        return np.array(pts)

    starts = spaced(n, 2.0, 1.0)
    goals = spaced(n, 1.5, 0.8)[rng.permutation(n)]
    offsets = goals - goals.mean(axis=0)
    lines = ['[mission]\nname = "random"\n', f"[controller]\nT = {T}\nHp = 15\nHu = 10\n", "[sim]\nmax_steps = 1\n"]
    if post:
        lines.append("[[obstacles]]\ncenter = [0.0, 0.0]\nradius = 0.2\n")
    for i, (s, d) in enumerate(zip(starts, offsets)):
        lines.append(f'[[agents]]\nid = "a{i}"\nstart = [{s[0]:.4f}, {s[1]:.4f}, 1.0]\noffset = [{d[0]:.4f}, {d[1]:.4f}, 0.0]\n')
    return "\n".join(lines)


@pytest.mark.parametrize("case", range(8))
def test_random_missions_never_come_closer_than_D(tmp_path, case):
    rng = np.random.default_rng(1000 + case)
    n, T, post = int(rng.integers(3, 7)), (0.1, 0.05)[case % 2], case % 4 >= 2
    path = tmp_path / f"random-{case}.toml"
    for attempt in range(20):  # a draw whose expected formation sits on the post is refused at load: draw again
        path.write_text(_random_mission(rng, n, T, post))
        try:
            m = load_mission(path, overrides=[f"sim.max_steps={int(12 / T)}"])
            break
        except Exception:  # noqa: BLE001 - the loader's one-line refusal
            continue
    else:
        pytest.fail("no flyable random mission in 20 draws")
    r = run_trial(m, seed=case, settle_steps=0)
    D = m.mpc.avoidance.D
    assert r.min_pair_distance_continuous_m() >= D, f"closest pair {r.min_pair_distance_continuous_m():.4f} m < D"
    if post:
        assert r.min_obstacle_clearance_continuous_m() >= D, r.min_obstacle_clearance_continuous_m()
    assert r.fallbacks.sum() == 0 and r.slack_active.sum() == 0
