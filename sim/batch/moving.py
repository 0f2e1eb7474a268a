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
from dataclasses import replace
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
    mv = np.asarray(r.moving, bool).copy()
    if r.held_step is not None:  # the fleet held (blocked): the figures are those of the flight until then
        mv[r.held_step + 1 :] = False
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
    if clr is not None and len(clr):
        out["min_post_clearance_m"] = float(np.min(clr)) if np.isfinite(clr).any() else None
    else:  # a recording: at the ticks
        c = r.min_obstacle_clearance_m()
        out["min_post_clearance_m"] = c if math.isfinite(c) else None
    exc = r.excursion_between_m
    # the true motion between the ticks where the batch simulator judged it; a recording: at the ticks
    out["workspace_excursion_m"] = float(np.max(exc)) if exc is not None and len(exc) else r.workspace_excursion_m()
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
    out["held_s"] = None if r.held_step is None else round(r.held_step * r.T_s, 3)
    out["held_reason"] = r.held_reason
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


def generated_mission(n: int, seed: int, *, posts: int = 2) -> Mission:
    """A random moving-formation mission a user could write, with the controller's defaults:
    ``n`` agents on a ring (neighbours 1.0-1.4 m apart) or a grid (spacing 1.0-1.4 m),
    started in formation with 0.1 m of scatter around the first waypoint, flying 3-4
    waypoints (legs of 4-8 m, turns up to 100 degrees) at 0.3-0.6 m/s after a 3 s hold,
    heading fixed or turning with the legs, and ``posts`` posts (radius 0.1-0.3 m) near the
    middle of random legs, up to 0.6 m off the path: the formation must part around them."""
    from agentd.config.mission import parse_mission
    from agentd.control.path import FormationPath, path_problem

    for attempt in range(200):
        rng = np.random.default_rng([seed, n, attempt])
        if rng.random() < 0.5:
            chord = rng.uniform(1.0, 1.4)
            r = chord / (2 * math.sin(math.pi / n)) if n > 1 else 0.0
            a = rng.uniform(0, 2 * math.pi) + 2 * math.pi * np.arange(n) / n
            off = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        else:
            cols = int(math.ceil(math.sqrt(n)))
            sp = rng.uniform(1.0, 1.4)
            off = np.array([((i % cols) * sp, (i // cols) * sp) for i in range(n)], float)
            off -= off.mean(axis=0)
        wps = [np.zeros(2)]
        ang = rng.uniform(0, 2 * math.pi)
        for _ in range(int(rng.integers(2, 4))):
            ang += rng.uniform(-1.75, 1.75)
            wps.append(wps[-1] + rng.uniform(4.0, 8.0) * np.array([math.cos(ang), math.sin(ang)]))
        wps = np.array(wps)
        speed = float(rng.uniform(0.3, 0.6))
        turn = rng.random() < 0.5
        heads = None
        if turn:  # the formation turns with each leg, its heading that of the leg it starts
            legs = np.diff(wps, axis=0)
            h = np.degrees(np.unwrap(np.arctan2(legs[:, 1], legs[:, 0])))
            heads = [float(h[0])] + [float(x) for x in h]
        obstacles = []
        for _ in range(posts):
            i = int(rng.integers(0, len(wps) - 1))
            mid = wps[i] + rng.uniform(0.35, 0.65) * (wps[i + 1] - wps[i])
            leg = (wps[i + 1] - wps[i]) / np.linalg.norm(wps[i + 1] - wps[i])
            c = mid + rng.uniform(-0.6, 0.6) * np.array([-leg[1], leg[0]])
            obstacles.append({"center": [float(c[0]), float(c[1])], "radius": float(rng.uniform(0.1, 0.3))})
        span = float(np.abs(off).max()) + 2.5
        lo, hi = wps.min(axis=0) - span, wps.max(axis=0) + span
        start = off + wps[0] + rng.normal(0.0, 0.1, off.shape)
        data = {
            "mission": {"name": f"moving-n{n}-s{seed}"},
            "controller": {"T": 0.1, "Hp": 15, "Hu": 10},
            "path": {"waypoints": [[float(x), float(y), 1.0] for x, y in wps], "speed": speed, "hold_s": 3.0,
                     **({"headings": heads} if heads else {})},
            "workspace": {"min": [float(lo[0]), float(lo[1]), 0.2], "max": [float(hi[0]), float(hi[1]), 3.0]},
            "obstacles": obstacles,
            "sim": {"max_steps": int(math.ceil((3.0 + np.linalg.norm(np.diff(wps, axis=0), axis=1).sum() / speed) / 0.1)) + 100,
                    "seed": seed},
            "agents": [{"id": f"a{i + 1}", "start": [float(start[i, 0]), float(start[i, 1]), 1.0],
                        "offset": [float(off[i, 0]), float(off[i, 1]), 0.0]} for i in range(n)],
        }
        try:
            m = parse_mission(data, f"<generated moving n={n} seed={seed}>")
        except MissionError:
            continue
        # what load_mission checks too: the path (posts on the waypoints, the room, the speed)
        # and starts clear of each other and of the posts
        one = FormationPath.from_settings(replace(m.path, hold_s=0.0, laps=1), 0.1)
        if path_problem(one, off.tolist() and np.c_[off, np.zeros(n)], m.mpc, ["wp"]) is not None:
            continue
        d = np.linalg.norm(start[:, None] - start[None], axis=2) + np.eye(n) * 9
        clear = all(np.linalg.norm(start - np.asarray(o["center"]), axis=1).min() > o["radius"] + m.mpc.avoidance.D + 0.1
                    for o in obstacles)
        if d.min() >= m.mpc.avoidance.D + 0.2 and clear:
            return m
    raise RuntimeError(f"no moving mission drawn for n={n} seed={seed}")


def _cv_overrides(m: Mission) -> list[str]:
    return [f"agents[{i}].shares_plan=false" for i, a in enumerate(m.agents) if a.id in m.path_trackers
            and 0 < len(m.path_trackers) < len(m.agents)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.batch.moving", description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", nargs="+", default=None,
                    help=f"mission names in deploy/missions or paths (default: {', '.join(MISSIONS)}; none with --generated)")
    ap.add_argument("--plants", default="kinematic,dynamic", help="comma-separated plants (sim.plants)")
    ap.add_argument("--cv", action="store_true", help="also fly the leaders' plans replaced by constant-velocity predictions")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a mission key (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--generated", type=int, default=0, metavar="S",
                    help="also fly S generated missions per fleet size of --sizes (generated_mission), kinematic plant")
    ap.add_argument("--sizes", default="3,6,9", help="fleet sizes of the generated missions")
    ap.add_argument("--out", default="out/moving", help="output directory")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    gen = []
    for n in [int(x) for x in args.sizes.split(",") if x] if args.generated else []:
        for seed in range(args.generated):
            m = generated_mission(n, seed)
            print(f"{m.name}: flying ...", file=sys.stderr, flush=True)
            fig = moving_figures(run_trial(m, 0), m)
            fig.update(mission=m.name, plant="kinematic", prediction="-", n=n, seed=seed)
            gen.append(fig)
            _progress(fig)
    if gen:
        (out / "generated.json").write_text(json.dumps(gen, indent=1))
        (out / "generated.md").write_text(generated_table(gen))
        print(generated_table(gen))
    missions = args.missions if args.missions is not None else ([] if args.generated else list(MISSIONS))
    for name in missions:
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
                told = f" / leader's {label}" if _cv_overrides(base) else ""
                print(f"{m.name} / {plant}{told}: flying ...", file=sys.stderr, flush=True)
                r = run_trial(m, args.seed, plant=PlantSpec(kind=plant))
                fig = moving_figures(r, m)
                fig.update(mission=m.name, plant=plant, prediction=label, wall_s=round(time.perf_counter() - t0, 1))
                rows.append(fig)
                stem = f"{m.name}-{plant}" + ("-cv" if extra else "")
                plot_flight(r, m, out / f"{stem}.png", f"{m.name}, {plant} plant" + (", leader predicted at constant velocity" if extra else ""))
                _progress(fig)
    if rows:
        (out / "moving.json").write_text(json.dumps(rows, indent=1))
        (out / "moving.md").write_text(table(rows))
        print(table(rows))
    return 0


def generated_table(rows: list[dict]) -> str:
    """One line per fleet size: flights, with a step below D, median and worst RMS slot error,
    closest pair, closest to a post, lap / path (median, and flights that did not arrive)."""
    out = ("| agents | flights | flights with a step below D | closest pair (m) | closest to a post's surface (m) | "
           "RMS slot error, median / worst (m) | lap / path, median | held (blocked) | neither arrived nor held |\n|"
           + "---|" * 9 + "\n")
    for n in sorted({r["n"] for r in rows}):
        rs = [r for r in rows if r["n"] == n]
        laps = [r["lap_ratio"] for r in rs if r["lap_ratio"] is not None]
        posts = [r["min_post_clearance_m"] for r in rs if r["min_post_clearance_m"] is not None]
        rms = [r["rms_slot_error_m"] for r in rs]
        out += (f"| {n} | {len(rs)} | {sum(r['violation_steps'] > 0 for r in rs)} | {min(r['closest_pair_m'] for r in rs):.3f} | "
                f"{_f(min(posts) if posts else None)} | {np.median(rms):.3f} / {max(rms):.3f} | "
                f"{_f(float(np.median(laps)) if laps else None)} | {sum(r['held_s'] is not None for r in rs)} | "
                f"{sum(r['held_s'] is None and r['lap_ratio'] is None for r in rs)} |\n")
    return out


def _progress(fig: dict) -> None:
    """One flight's figures on stderr, as it ends."""
    held = f", held at {fig['held_s']} s" if fig.get("held_s") is not None else ""
    print(f"  rms slot error {_f(fig['rms_slot_error_m'])} m, closest pair {_f(fig['closest_pair_m'])} m, "
          f"{fig['violation_steps']} steps below D, post clearance {_f(fig['min_post_clearance_m'])} m, "
          f"lap {_f(fig.get('lap_s'), 1)} s of {_f(fig['path_s'], 1)} s{held}", file=sys.stderr, flush=True)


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
