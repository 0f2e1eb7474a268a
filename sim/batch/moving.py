"""Moving formations in the batch simulator: the figures of issue 17, per mission and plant.

``python -m sim.batch.moving [--missions M ...] [--plants kinematic,dynamic] [--cv] --out DIR``
flies each mission once per plant and writes ``DIR/moving.json``, a Markdown table
(``DIR/moving.md``) and, per flight, a picture of the paths (``DIR/<mission>-<plant>.png``).

Figures, over the steps at which the reference moves (the hold and the end excluded):

- ``rms_slot_error_m``: RMS over agents and steps of |x_i - (p + R(theta) d_i)|, each agent
  from its slot on the moving reference (the followers of a leader too);
- ``rms_follower_error_m`` (missions with leaders): RMS of each follower's error from its
  slot relative to the leader, |x_i - x_L - R(theta) (d_i - d_L)|;
- ``closest_pair_m`` and ``violation_steps``: the closest horizontal pair on the true motion
  between the ticks (the referee's) and the steps below D, over the whole flight;
- ``min_post_clearance_m``, ``workspace_excursion_m``: the same for the posts and the room;
- ``lap_s`` against ``path_s`` (length / speed): from the reference leaving its first
  waypoint to the formation's centre coming within 0.1 m of the last one;
- ``shape_error_max_m``: the largest pairwise spread of x_i - R d_i while moving (the shape alone).

``--cv`` flies each mission with leaders once more with every leader's plan replaced by the
constant-velocity prediction from its recent states (``agents[i].shares_plan = false``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from agentd.config.mission import Mission, MissionError, load_mission
from sim.batch.result import TrialResult
from sim.batch.trial import run_trial
from sim.plants import PlantSpec

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ("hexagon-6-path", "bebop-3-leader", "reshape-12-moving")
#: the formation's centre within this of the path's end: the lap is flown
ARRIVED_M = 0.1


def moving_figures(r: TrialResult, mission: Mission) -> dict:
    """The figures of the module docstring for one flight (raises ValueError without a path)."""
    slots = r.slots_m()
    if slots is None:
        raise ValueError(f"mission {mission.name} has no [path]")
    mv = np.asarray(r.moving, bool)
    ctl = np.array(r.controlled, bool)
    e = np.linalg.norm(r.positions_m - slots, axis=2)[:, ctl]  # (K+1, N') m
    out = {
        "rms_slot_error_m": float(np.sqrt((e[mv] ** 2).mean())) if mv.any() else None,
        "max_slot_error_m": float(e[mv].max()) if mv.any() else None,
    }
    leaders = [i for i, t in enumerate(r.path_trackers) if t]
    if 0 < len(leaders) < len(r.ids):
        L = leaders[0]
        rel = r.positions_m - r.positions_m[:, L : L + 1] - (slots - slots[:, L : L + 1])  # (K+1, N, 3)
        followers = [i for i in range(len(r.ids)) if i not in leaders and r.controlled[i]]
        fe = np.linalg.norm(rel[:, followers], axis=2)
        out["leader"] = r.ids[L]
        out["rms_follower_error_m"] = float(np.sqrt((fe[mv] ** 2).mean())) if mv.any() else None
        out["max_follower_error_m"] = float(fe[mv].max()) if mv.any() else None
    turned = slots - r.reference_m[:, None, :]
    z = r.positions_m - turned
    spread = np.linalg.norm(z[:, :, None, :] - z[:, None, :, :], axis=3).max(axis=(1, 2))
    out["shape_error_max_m"] = float(spread[mv].max()) if mv.any() else None
    cont = r.pair_min_between_m
    out["closest_pair_m"] = float(np.min(cont)) if cont is not None and len(cont) else r.min_pair_distance_m()
    cv = r.continuous_violation_mask()
    out["violation_steps"] = int(cv.sum()) if cv is not None else r.violation_steps()
    clr = r.clearance_min_between_m
    out["min_post_clearance_m"] = float(np.min(clr)) if clr is not None and len(clr) and np.isfinite(clr).any() else None
    exc = r.excursion_between_m
    out["workspace_excursion_m"] = float(np.max(exc)) if exc is not None and len(exc) else 0.0
    # the lap: from the reference leaving its first waypoint to the formation's centre at the end
    ks = np.flatnonzero(mv)
    path_s = None
    if ks.size:
        start = int(ks[0])
        end_pt = r.reference_m[-1]
        centre = z[:, ctl].mean(axis=1)  # (K+1, 3): x_i - R d_i averaged: the formation's centre as flown
        near = np.flatnonzero(np.linalg.norm(centre - end_pt, axis=1) <= ARRIVED_M)
        near = near[near > ks[-1] - 1]
        moving_steps = int(ks[-1] - ks[0] + 1)
        path_s = moving_steps * r.T_s
        out["lap_s"] = float((near[0] - start) * r.T_s) if near.size else None
    out["path_s"] = path_s
    out["lap_ratio"] = (out["lap_s"] / path_s) if path_s and out.get("lap_s") is not None else None
    out["fallbacks"] = int(r.fallbacks.sum())
    out["slack_ticks"] = int(r.slack_active.sum())
    out["steps"] = r.steps
    return out


def plot_flight(r: TrialResult, mission: Mission, out_png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    ref = r.reference_m
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference p(k)")
    for i, a in enumerate(r.ids):
        ax.plot(r.positions_m[:, i, 0], r.positions_m[:, i, 1], lw=1, label=a if len(r.ids) <= 6 else None)
    for ob in mission.mpc.obstacles:
        ax.add_patch(plt.Circle(ob.center_xy_m, ob.radius_m, color="0.3"))
        ax.add_patch(plt.Circle(ob.center_xy_m, ob.radius_m + mission.mpc.avoidance.D, color="0.3", fill=False, ls=":"))
    ws = mission.mpc.workspace
    if ws.bounded and all(math.isfinite(v) for v in (*ws.min_m[:2], *ws.max_m[:2])):
        ax.add_patch(plt.Rectangle(ws.min_m[:2], ws.max_m[0] - ws.min_m[0], ws.max_m[1] - ws.min_m[1], fill=False, color="r", lw=0.8))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, world ENU)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(title)
    t = np.arange(r.positions_m.shape[0]) * r.T_s
    e = np.linalg.norm(r.positions_m - r.slots_m(), axis=2)
    ax2.plot(t, e, lw=0.8)
    mv = np.asarray(r.moving, bool)
    ax2.fill_between(t, 0, 1, where=mv, color="0.9", transform=ax2.get_xaxis_transform(), label="reference moving")
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("distance from the moving slot (m)")
    ax2.set_yscale("symlog", linthresh=0.05)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def _cv_overrides(m: Mission) -> list[str]:
    return [f"agents[{i}].shares_plan=false" for i, a in enumerate(m.agents) if a.id in m.path_trackers
            and 0 < len(m.path_trackers) < len(m.agents)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.batch.moving", description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", nargs="+", default=list(MISSIONS), help="mission names in deploy/missions or paths")
    ap.add_argument("--plants", default="kinematic,dynamic", help="comma-separated plants (sim.plants)")
    ap.add_argument("--cv", action="store_true", help="also fly the leaders' plans replaced by constant-velocity predictions")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a mission key (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/moving", help="output directory")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.missions:
        path = Path(name) if name.endswith(".toml") else ROOT / "deploy" / "missions" / f"{name}.toml"
        try:
            base = load_mission(path, args.set)
        except MissionError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        variants = [("plan", [])]
        if args.cv and _cv_overrides(base):
            variants.append(("constant velocity", _cv_overrides(base)))
        for plant in [p for p in args.plants.split(",") if p]:
            for label, extra in variants:
                m = load_mission(path, [*args.set, *extra]) if extra else base
                t0 = time.perf_counter()
                print(f"{m.name} / {plant} / leader's {label}: flying ...", file=sys.stderr, flush=True)
                r = run_trial(m, args.seed, plant=PlantSpec(kind=plant))
                fig = moving_figures(r, m)
                fig.update(mission=m.name, plant=plant, prediction=label, wall_s=round(time.perf_counter() - t0, 1))
                rows.append(fig)
                stem = f"{m.name}-{plant}" + ("-cv" if extra else "")
                plot_flight(r, m, out / f"{stem}.png", f"{m.name}, {plant} plant" + (", leader predicted at constant velocity" if extra else ""))
                print(f"  rms slot error {fig['rms_slot_error_m']:.3f} m, closest pair {fig['closest_pair_m']:.3f} m, "
                      f"{fig['violation_steps']} steps below D, lap {fig.get('lap_s')} s of {fig['path_s']:.1f} s "
                      f"({fig['wall_s']} s)", file=sys.stderr, flush=True)
    (out / "moving.json").write_text(json.dumps(rows, indent=1))
    (out / "moving.md").write_text(table(rows))
    print(table(rows))
    return 0


def _f(v, nd=3) -> str:
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def table(rows: list[dict]) -> str:
    head = ("| mission | plant | leader told | RMS slot error (m) | RMS follower error (m) | closest pair (m) | steps < D | "
            "post clearance (m) | out of room (m) | lap (s) | path (s) | lap / path |\n|" + "---|" * 12 + "\n")
    body = "".join(
        f"| {r['mission']} | {r['plant']} | {r['prediction'] if 'leader' in r else '-'} | {_f(r['rms_slot_error_m'])} | "
        f"{_f(r.get('rms_follower_error_m'))} | {_f(r['closest_pair_m'])} | {r['violation_steps']} | "
        f"{_f(r['min_post_clearance_m'])} | {_f(r['workspace_excursion_m'])} | {_f(r.get('lap_s'), 1)} | {_f(r['path_s'], 1)} | "
        f"{_f(r['lap_ratio'])} |\n" for r in rows)
    return head + body


if __name__ == "__main__":
    sys.exit(main())
