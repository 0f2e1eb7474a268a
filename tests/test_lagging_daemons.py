"""Daemons flying vehicles whose velocity lags the command, with a prediction model that
lags too: the vehicle must be sent the plan's commands, while the neighbours are told the
predicted path's velocities (ControlResult.commands_m_s and plan_u_m_s). Until this was
mended the daemons sent the velocities told, which lag the commands: a 0.5 s lag then drove
the fleet of bebop-3-leader out of its room and into its neighbours (RMS 1.57 m from the
slots), where the batch simulator, which flies the commands, kept them on their slots."""

from __future__ import annotations

import json
import subprocess

from fleetlib import MISSIONS, ROOT, agentd_argv


def test_daemons_fly_the_commands_of_a_lagging_model_and_keep_their_slots(tmp_path):
    from agentd.tools.replay import build_trial, load_recording
    from agentd.agent.build import formation_path
    import numpy as np

    rec_path = tmp_path / "fleet.mcap"
    argv = agentd_argv("launch", str(MISSIONS / "bebop-3-leader.toml"), "--duration", "20", "--machine-set",
                       "driver.kinematic.tau_s=0.5", "--workdir", str(tmp_path / "work"), "--record", str(rec_path), "--quiet")
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=150, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
    live = json.loads(r.stdout)
    assert live["violation_s_continuous"] == 0 and not live["workspace_excursion_continuous_m"], live.get("problems")
    rec = load_recording(str(rec_path))
    res, _grid = build_trial(rec)
    m = rec.mission
    path = formation_path(m)
    ks = np.arange(res.positions_m.shape[0]) - res.start_step
    ref, th = path.frame(ks[0], len(ks))
    slots = ref[:, None, :] + np.array([a.offset_m for a in m.agents])[None]  # no heading in this mission
    moving = np.array([path.moving_at(k) for k in ks])
    e = np.linalg.norm(res.positions_m - slots, axis=2)[moving]
    assert moving.sum() > 80 and float(np.sqrt((e ** 2).mean())) < 0.15, float(np.sqrt((e ** 2).mean()))  # measured 0.071
