"""The moving-formation figures of recorded daemon flights (issue 17).

``python -m agentd.tools.moving FLEET.mcap [...] [--out DIR]`` reads each recording of an
``agentd launch --record`` of a mission with a ``[path]`` and prints the figures of
:func:`sim.batch.moving.moving_figures` (the slots' and the followers' errors while the
reference moves, the closest pair and the posts at the ticks, the room, the lap), with a
picture per flight in DIR. The reference is the mission's path counted from the start
command's tick, as the daemons count it; a flight steered by ``goto`` or ``path``
commands is not covered (its path is not the mission's).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from agentd.config.mission import Mission
from agentd.runtime.recorder import RecordingError
from sim.batch.moving import moving_figures, plot_flight, table
from sim.batch.result import TrialResult

__all__ = ["recording_result", "main"]


def recording_result(path: str) -> tuple[TrialResult, Mission]:
    """A recorded flight (``agentd launch --record``) as a TrialResult on its tick grid with
    the mission's moving reference, counted from the start command's tick as the daemons
    count it (a flight steered by goto or path commands is not covered: the mission's path
    is the one drawn). Raises ValueError when the mission has no path or no start was heard."""
    from agentd.agent.build import formation_path
    from agentd.control.path import offsets_at, rotate_offsets
    from agentd.tools.replay import build_trial, load_recording

    rec = load_recording(path)
    r, grid = build_trial(rec)
    m = rec.mission
    p = formation_path(m)
    if p is None:
        raise ValueError(f"{path}: mission {m.name} has no [path]")
    if grid.start_command_tick is None:
        raise ValueError(f"{path}: no start command recorded: the path's tick 0 is unknown")
    G = r.positions_m.shape[0]
    ks = grid.first_tick + np.arange(G) - grid.start_command_tick  # the daemons' k = 0: the start command's tick
    r.reference_m, r.heading_rad = p.frame(int(ks[0]), G)
    r.moving = np.array([p.moving_at(int(k)) for k in ks])
    r.path_trackers = tuple(a in m.path_trackers for a in r.ids)
    index = [m.index(a) for a in r.ids]
    base = np.array([a.offset_m for a in m.agents], float)
    by_step = np.stack([offsets_at(m.path, base, max(0, int(k)) * m.mpc.controller.T)[index] for k in ks])  # (G, N, 3) m
    r.offsets_by_step_m = rotate_offsets(by_step, r.heading_rad[:, None])
    return r, m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agentd.tools.moving", description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="+", metavar="FLEET.mcap", help="recordings of agentd launch --record")
    ap.add_argument("--out", default="out/moving-flights", help="directory of the pictures and recordings.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for f in args.recordings:
        try:
            r, m = recording_result(f)
        except (ValueError, OSError, RecordingError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        fig = moving_figures(r, m)
        fig.update(mission=m.name, plant=f"daemons ({Path(f).name})", prediction="recorded")
        rows.append(fig)
        plot_flight(r, m, out / f"{Path(f).stem}.png", f"{m.name}, daemons ({Path(f).name})")
    (out / "recordings.json").write_text(json.dumps(rows, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
