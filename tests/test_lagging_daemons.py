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
    rec_path = tmp_path / "fleet.mcap"
    argv = agentd_argv("launch", str(MISSIONS / "bebop-3-leader.toml"), "--duration", "16", "--machine-set",
                       "driver.kinematic.tau_s=0.5", "--workdir", str(tmp_path / "work"), "--record", str(rec_path), "--quiet")
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=150, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
    live = json.loads(r.stdout)
    assert live["violation_s_continuous"] == 0 and not live["workspace_excursion_continuous_m"], live.get("problems")
    from agentd.tools.moving import recording_result
    from sim.batch.moving import moving_figures

    res, m = recording_result(str(rec_path))
    f = moving_figures(res, m)
    assert f["violation_steps"] == 0 and f["workspace_excursion_m"] == 0.0, f
    assert f["rms_slot_error_m"] < 0.15, f  # 1.57 m when the daemons flew the velocities told
