"""The `agentd` command line: the daemon (run), its tools (router, cmd, record, replay,
recover, launch, certs) and the offline commands (sim, bench, bench-qp).

User mistakes (a bad mission file, a bad flag value) end with one clear line on
stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def _dump(obj) -> str:
    return json.dumps(_clean(obj), indent=2, default=_json_default)


from agentd.errors import UsageError  # noqa: E402  (one class object under python -m too)


def cmd_sim(args: argparse.Namespace) -> int:
    from agentd.config.mission import load_mission, mission_to_dict
    from sim.batch.trial import run_trial, trial_summary
    from sim.batch.montecarlo import aggregate, run_trials

    if args.trials < 1:
        raise UsageError("--trials must be >= 1")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    if args.seed is not None and args.seed < 0:
        raise UsageError("--seed must be >= 0")
    if args.settle_steps is not None and args.settle_steps < 0:
        raise UsageError("--settle-steps must be >= 0")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    mission = load_mission(args.mission, args.set or ())
    seed = mission.sim.seed if args.seed is None else args.seed
    plant = _plant_spec(args)
    t0 = time.perf_counter()
    result = None
    if args.trials == 1:
        from tqdm import tqdm

        with tqdm(total=mission.sim.max_steps, desc=mission.name, unit="step", file=sys.stderr, disable=args.quiet, leave=False) as bar:

            def on_step(k: int, err: float) -> None:
                bar.update()
                if k % 20 == 0:
                    bar.set_postfix(formation_error_m=f"{err:.3f}")

            result = run_trial(mission, seed, settle_steps=args.settle_steps, plant=plant, on_step=on_step)
        summaries = [trial_summary(result, seed)]
    else:
        summaries = run_trials(mission, args.trials, seed, args.jobs, progress=not args.quiet, plant=plant)
    elapsed = time.perf_counter() - t0
    out = {"mission": mission.name, "source": str(args.mission), "seed": seed,
           "plant": {"kind": plant.kind} | ({"vehicle": plant.vehicle, "rate_hz": plant.rate_hz} if plant.kind == "dynamic"
                                            else {"rate_hz": plant.rate_hz} if plant.kind == "rotorpy" else {})}
    out.update(aggregate(summaries))
    out["elapsed_s"] = round(elapsed, 3)
    if result is not None and elapsed > 0:
        # simulated time over wall time (the whole closed loop: controllers and plants)
        out["real_time_factor"] = round(result.steps * mission.mpc.controller.T / elapsed, 2)
    if result is not None:
        import numpy as np

        ticks_ms = result.tick_time_s[:, list(result.controlled)] * 1e3  # (K, controlled agents)
        out["tick_ms"] = {
            "median": float(np.median(ticks_ms)) if ticks_ms.size else None,
            "p99": float(np.percentile(ticks_ms, 99)) if ticks_ms.size else None,
        }
        out["steps"] = result.steps
    out["parameters"] = mission_to_dict(mission)
    text = _dump(out)
    if args.out:
        d = Path(args.out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "summary.json").write_text(text + "\n")
        if args.trials > 1:
            (d / "trials.json").write_text(_dump(summaries) + "\n")
        if result is not None:
            from sim.batch.plots import write_trial_plots

            c = mission.mpc.controller
            files = write_trial_plots(result, d, u_min=c.u_min, u_max=c.u_max)
            print(f"wrote {d / 'summary.json'} and {len(files)} plots in {d}", file=sys.stderr)
        else:
            print(f"wrote {d / 'summary.json'} and {d / 'trials.json'}", file=sys.stderr)
    print(text)
    return 0


def _plant_spec(args: argparse.Namespace):
    from agentd.control.errors import InvalidSettings
    from sim.plants import PlantSpec

    rate = args.plant_rate if args.plant_rate is not None else (1000.0 if args.plant == "dynamic" else 200.0)
    if not (rate > 0):
        raise UsageError("--plant-rate must be > 0")
    try:
        spec = PlantSpec(kind=args.plant, vehicle=args.vehicle, rate_hz=rate)
        if spec.kind == "dynamic":
            from sim.plants.dynamic import DynamicPlant, vehicle_params

            DynamicPlant(vehicle_params(spec.vehicle), rate_hz=rate)  # validates the vehicle and the rate
        elif spec.kind == "rotorpy":
            import sim.plants.rotorpy_plant  # noqa: F401  (a clear error now when the extra is missing)
    except InvalidSettings as e:
        raise UsageError(f"--plant {args.plant}: {e}") from None
    return spec


def _parse_kill(text: str, mission) -> tuple[str, float, float]:
    """``a2@1.5+2`` -> ("a2", 1.5, 2.0): SIGKILL a2's daemon 1.5 s into the flight, restart it 2 s later."""
    import re

    m = re.fullmatch(r"\s*([^@\s]+)\s*@\s*([0-9.]+)\s*\+\s*([0-9.]+)\s*", text)
    try:
        agent, at_s, down_s = m.group(1), float(m.group(2)), float(m.group(3))
    except (AttributeError, ValueError):
        raise UsageError(f"--kill {text!r}: expected AGENT@SECONDS+DOWN_SECONDS, like a2@1.5+2") from None
    if agent not in mission.ids:
        raise UsageError(f"--kill {text!r}: {agent!r} is not an agent of {mission.name} ({', '.join(mission.ids)})")
    if not (math.isfinite(at_s) and math.isfinite(down_s) and down_s > 0):
        raise UsageError(f"--kill {text!r}: the down time must be > 0")
    return agent, at_s, down_s


def cmd_fault_matrix(args: argparse.Namespace) -> int:
    from agentd.tools.fault_matrix import CASES, MISSIONS, run_matrix, table

    missions = list(MISSIONS) if not args.mission else args.mission
    cases = list(CASES) if not args.case else args.case
    for m in missions:
        if m not in MISSIONS:
            raise UsageError(f"--mission {m!r}: known missions: {', '.join(MISSIONS)}")
    for c in cases:
        if c not in CASES:
            raise UsageError(f"--case {c!r}: known cases: {'; '.join(CASES)}")

    if args.repeat < 1:
        raise UsageError("--repeat must be >= 1")

    def progress(r) -> None:
        if not args.quiet:
            print(f"agentd fault-matrix: {r.mission} / {r.case}: {r.outcome.upper() if not r.passed else 'passed'} "
                  f"(closest pair {r.min_distance_m} m at ticks, {r.min_distance_continuous_m} m on the true motion, "
                  f"re-formed after {r.time_to_reform_s} s, {r.wall_s:.0f} s)"
                  + ("".join(f"\n  {p.splitlines()[0]}" for p in r.problems)), file=sys.stderr)

    results = run_matrix(missions, cases, args.out, progress=progress, repeat=args.repeat)
    print(table(results))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "matrix.json").write_text(_dump([r.__dict__ for r in results]) + "\n")
    return 0 if all(r.passed for r in results) else 1


def cmd_bench_plant(args: argparse.Namespace) -> int:
    from sim.batch.bench_plant import run_plant_bench

    if args.agents < 1:
        raise UsageError("--agents must be >= 1")
    if not (args.seconds > 0 and args.period > 0 and args.period <= args.seconds):
        raise UsageError("--seconds and --period must be > 0, with --period <= --seconds")
    spec = _plant_spec(args)
    from tqdm import tqdm

    ticks = int(round(args.seconds / args.period))
    with tqdm(total=ticks, desc=f"{args.plant} x{args.agents}", unit="tick", file=sys.stderr, disable=args.quiet, leave=False) as bar:
        out = run_plant_bench(spec, args.agents, args.seconds, args.period, progress=lambda k: bar.update() if k % 50 == 0 or k == ticks else None)
    print(_dump(out))
    return 0


def _profiled(fn, title: str, top: int = 18):
    """Run ``fn`` under cProfile and print to stderr where its time went: the functions
    with the most time of their own (the solver's compiled call, the controller's
    assembly), per controller tick (the run's setup included: imports, the weights' root search). The profiler slows Python code more than compiled
    code: the shares, not the times, are what to read."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    out = prof.runcall(fn)
    st = pstats.Stats(prof)
    ticks = max(1, int(out.get("samples", 1)))
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][2], reverse=True)  # by own time
    total = sum(v[2] for _k, v in rows) or 1.0
    print(f"profile, {title}: {ticks} controller ticks; own time per tick, share of all", file=sys.stderr)
    for (path, line, name), (_cc, calls, own, _cum, _callers) in rows[:top]:
        where = name if path == "~" else f"{os.path.basename(path)}:{line} {name}"
        print(f"  {own / ticks * 1e3:8.3f} ms  {100 * own / total:5.1f} %  {calls / ticks:6.1f} calls  {where}", file=sys.stderr)
    return out


def _backend_list(text: str, flag: str) -> list[str]:
    """The QP backends of a comma-separated ``text`` given to ``flag``, each known and
    installed (else a UsageError naming the flag and the installed ones)."""
    from agentd.control.qp import BACKENDS, installed_backends

    have = installed_backends()
    backends = [b.strip() for b in text.split(",") if b.strip()]
    for b in backends:
        if b not in BACKENDS:
            raise UsageError(f"{flag}: unknown backend {b!r}; installed backends are {', '.join(have)}")
        if b not in have:
            raise UsageError(f"{flag}: {b!r} is not installed (pip install {BACKENDS[b][0]}); "
                             f"installed backends are {', '.join(have)}")
    if not backends:
        raise UsageError(f"{flag}: name at least one backend")
    return backends


def cmd_bench(args: argparse.Namespace) -> int:
    from agentd.tools.bench import run_bench
    from sim.batch.scenarios import parse_n_list

    counts = parse_n_list(args.neighbors, "--neighbors", 1, 63)
    if args.ticks < 1:
        raise UsageError("--ticks must be >= 1")
    backends = _backend_list(args.backend, "--backend")
    runs = []
    for n in counts:
        for b in backends:
            if args.profile:
                r = _profiled(lambda: run_bench(n, args.ticks, args.hard_form, b, args.slots), f"{n} neighbours, {b}")
            else:
                r = run_bench(n, args.ticks, args.hard_form, b, args.slots)
            if not args.quiet:
                print(f"{n:3d} neighbours, {b:9s}: tick median {r['tick_ms']['median']:.3f} ms, p99 {r['tick_ms']['p99']:.3f} ms; "
                      f"solver median {r['solver_run_time_ms']['median']:.3f} ms, p99 {r['solver_run_time_ms']['p99']:.3f} ms; "
                      f"{r['fallbacks']} fallbacks", file=sys.stderr)
            runs.append(r)
    print(_dump(runs[0] if len(runs) == 1 else {"runs": runs}))
    return 0


def cmd_bench_qp(args: argparse.Namespace) -> int:
    from agentd.config.mission import load_mission
    from agentd.tools.bench_qp import default_sources, generated_missions, load, run_bench_qp

    if args.steps < 1:
        raise UsageError("--steps must be >= 1")
    if args.every < 1:
        raise UsageError("--every must be >= 1")
    if args.agents < 0:
        raise UsageError("--agents must be >= 0")
    if args.generated is not None and args.generated < 0:
        raise UsageError("--generated must be >= 0")
    backends = None if args.backends is None else _backend_list(args.backends, "--backends")
    qps, missions = None, []
    if args.load is not None:
        if args.missions or args.generated:
            raise UsageError("--load compares the QPs of a file: give no --missions or --generated with it")
        try:
            qps = load(args.load)
        except ValueError as e:
            raise UsageError(f"--load: {e}") from None
        if not qps:
            raise UsageError(f"--load: {args.load} holds no QPs")
    else:
        paths = args.missions if args.missions else default_sources()
        missions = [load_mission(p) for p in paths]
        missions += generated_missions(args.generated if args.generated is not None else (0 if args.missions else 3))
        if not missions:
            raise UsageError("nothing to capture: no mission given and --generated 0")
    print(_dump(run_bench_qp(missions, args.steps, backends, every=args.every, agents=args.agents or None, qps=qps,
                             save_to=args.save, quiet=args.quiet)))
    return 0


from agentd.runtime.logs import setup_logging  # noqa: E402


def cmd_run(args: argparse.Namespace) -> int:
    from agentd.runtime.daemon import run_daemon
    from agentd.config.machine import load_machine, machine_to_dict

    cfg = load_machine(args.config, agent_id=args.id, driver=args.driver, overrides=args.set or (),
                       mission_overrides=args.mission_set or ())
    if args.print_config:
        print(_dump(machine_to_dict(cfg)))
        return 0
    setup_logging(cfg.log.level, f"agentd[{cfg.agent_id}]", cfg.log.file)
    if args.ticks is not None and args.ticks < 1:
        raise UsageError("--ticks must be >= 1")
    summary = run_daemon(cfg, stats_path=str(args.stats) if args.stats else None, max_ticks=args.ticks)
    if args.stats is None:
        print(_dump(summary))
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from agentd.tools.cmd import run_router

    if args.tls_dir is None:
        if args.fleet is not None:
            raise UsageError("--fleet needs --tls-dir DIR (the certificates of that fleet, from `agentd certs`)")
        setup_logging("info", "agentd-router")
        run_router(args.listen or ["tcp/127.0.0.1:7447"], args.connect or (), ready_file=args.ready_file)
        return 0
    from agentd.tools.acl import run_fleet_router
    from agentd.tools.certs import CertsError
    from agentd.config.machine_settings import check_endpoint

    listen = args.listen or ["tls/127.0.0.1:7447"]
    for flag, eps in (("--listen", listen), ("--connect", args.connect or ())):
        for ep in eps:
            check_endpoint(flag, ep)
            if not ep.startswith("tls/"):
                raise UsageError(f"{flag} {ep}: a router with --tls-dir takes tls/HOST:PORT endpoints only")
    setup_logging("info", "agentd-router")
    try:
        run_fleet_router(str(args.tls_dir), listen, args.connect or (), fleet=args.fleet, ready_file=args.ready_file)
    except CertsError as e:
        raise UsageError(str(e)) from None
    return 0


def _id_list(text: str) -> list[str]:
    """``"a1,a2"`` -> ``["a1", "a2"]``; ``""`` -> ``[]`` (an empty entry stays, to be refused)."""
    return [] if not text.strip() else [i.strip() for i in text.split(",")]


def cmd_certs(args: argparse.Namespace) -> int:
    from agentd.tools.certs import CertsError, make_certs

    try:
        out = make_certs(args.out, args.fleet, _id_list(args.agents), _id_list(args.operators), _id_list(args.tools),
                         _id_list(args.hosts), args.days, mocap=_id_list(args.mocap), force=args.force)
    except CertsError as e:
        raise UsageError(str(e)) from None
    print(_dump(out))
    return 0


def cmd_cmd(args: argparse.Namespace) -> int:
    from agentd.tools.cmd import load_offsets, send_command

    offsets = None
    if args.command_name == "formation":
        if args.offsets is None:
            raise UsageError("formation needs an offsets file: agentd cmd --fleet NAME formation OFFSETS.toml")
        offsets = load_offsets(str(args.offsets))
    elif args.offsets is not None:
        raise UsageError(f"{args.command_name} takes no offsets file")
    if not (args.confirm >= 0 and math.isfinite(args.confirm)):
        raise UsageError(f"--confirm {args.confirm}: must be a number of seconds >= 0")
    out = send_command(args.fleet, args.command_name, args.connect or ["tcp/127.0.0.1:7447"], offsets=offsets,
                       wait_s=args.wait, confirm_s=args.confirm)
    print(_dump(out))
    if not out["subscribers_matched"]:
        print(f"agentd cmd: warning: no daemon of fleet {args.fleet!r} was subscribed within {args.wait} s; "
              "the command was sent to nobody", file=sys.stderr)
        return 1
    if args.confirm > 0 and (out["agents_not_confirmed"] or not out["agents_confirmed"]):
        missing = ", ".join(out["agents_not_confirmed"]) or "every agent"
        print(f"agentd cmd: {args.command_name}: no sign within {args.confirm:g} s that {missing} acted on it. "
              "A router denies a command from a certificate that is not an operator's without telling the sender; "
              "a landed daemon refuses a start (see its log)", file=sys.stderr)
        return 1
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from agentd.tools.launch import LaunchOptions, launch
    from agentd.config.mission import load_mission

    mission = load_mission(args.mission, args.set or ())
    if args.timeout <= 0:
        raise UsageError("--timeout must be > 0")
    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be > 0")
    if args.report and not args.record:
        raise UsageError("--report needs --record FILE.mcap (the report is made from the recording)")
    if args.foxglove and not args.record:
        raise UsageError("--foxglove needs --record FILE.mcap (it writes the Foxglove channels into the recording)")
    if args.record:
        out = Path(args.record)
        if out.parent and not out.parent.exists():
            raise UsageError(f"--record {out}: directory {out.parent} does not exist")
    from drivers.base import known_drivers

    if args.driver not in known_drivers():
        raise UsageError(f"--driver {args.driver!r}: unknown driver; known drivers: {', '.join(known_drivers())}")
    from agentd.tools.launch import EMULATED, PLANT_DRIVERS

    if args.emulate and args.driver not in EMULATED:
        raise UsageError(f"--emulate: no emulator for driver {args.driver!r}; emulated drivers: {', '.join(sorted(EMULATED))}")
    if args.emulate_plant != "simple" and not args.emulate:
        raise UsageError("--emulate-plant needs --emulate (it picks the plant of the emulated vehicles)")
    if args.in_process_plant and args.driver not in PLANT_DRIVERS:
        raise UsageError(f"--in-process-plant is for the simulated plants' drivers ({', '.join(PLANT_DRIVERS)}), "
                         f"not --driver {args.driver}")
    if args.driver in EMULATED and not args.emulate:
        print(f"agentd launch: warning: --driver {args.driver} without --emulate flies the vehicles named in the machine "
              "defaults; did you mean --emulate?", file=sys.stderr)
    opt = LaunchOptions(
        mission_path=str(args.mission), mission_overrides=tuple(args.set or ()), driver=args.driver,
        record=str(args.record) if args.record else None, record_foxglove=args.foxglove, view=args.view, view_port=args.view_port, report=str(args.report) if args.report else None,
        until_formation=args.until_formation, duration_s=args.duration, timeout_s=args.timeout, zenoh=args.zenoh,
        workdir=str(args.workdir) if args.workdir else None, log_level=args.log_level,
        machine_set=tuple(args.machine_set or ()), progress=not args.quiet, settle_s=args.settle,
        stagger=args.stagger and not args.no_stagger, emulate=args.emulate, in_process_plant=args.in_process_plant,
        emulate_plant=args.emulate_plant, kills=tuple(_parse_kill(k, mission) for k in args.kill or ()),
    )
    status, summary = launch(opt, mission)
    print(_dump(summary))
    for p in summary.get("problems", []):
        print(f"agentd launch: {p}", file=sys.stderr)
    return status


def cmd_bench_link(args: argparse.Namespace) -> int:
    from agentd.tools.bench_link import run_bench_link

    if args.commands < 10:
        raise UsageError("--commands must be >= 10")
    if not 0.005 <= args.period <= 1.0:
        raise UsageError("--period must be in [0.005, 1] s")
    print(_dump(run_bench_link(args.driver, commands=args.commands, period_s=args.period, progress=not args.quiet)))
    return 0


def cmd_retime(args: argparse.Namespace) -> int:
    from agentd.config.mission import load_mission, retime_overrides

    if not (math.isfinite(args.period) and 0 < args.period <= 10):
        raise UsageError("--period must be in (0, 10] s")
    m = load_mission(args.mission, args.set or ())
    print(" ".join(f"--set {ov}" for ov in retime_overrides(m, args.period)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="agentd", description="Distributed MPC formation control for quadrotor fleets.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("sim", help="run a mission in the in-process batch simulator (Monte Carlo with --trials)")
    s.add_argument("mission", type=Path, help="mission file (TOML), e.g. deploy/missions/formation-4-post.toml")
    s.add_argument("--trials", type=int, default=1, help="number of seeded trials (default 1)")
    s.add_argument("--seed", type=int, default=None, help="seed of the first trial (default: the mission's sim.seed)")
    s.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    s.add_argument("--out", type=Path, default=None, help="directory for summary.json (and plots for a single trial)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission key, e.g. avoidance.mode=soft (repeatable)")
    s.add_argument("--settle-steps", type=int, default=None,
                   help="single trial: steps to keep flying after the formation is reached (default: sim.settle_s of the mission)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--plant", choices=("kinematic", "dynamic", "rotorpy"), default="kinematic",
                   help="what the agents fly: the thesis's point model (default), the 12-state quadrotor with its "
                        "feedback-linearising velocity controller, or rotorpy's multirotor (extra [rotorpy])")
    s.add_argument("--vehicle", choices=("generic_1kg", "bebop2"), default="generic_1kg",
                   help="--plant dynamic: the parameter set (default generic_1kg)")
    s.add_argument("--plant-rate", type=float, default=None, metavar="HZ",
                   help="internal step rate of the dynamic plant (default 1000) or of rotorpy (default 200)")
    s.set_defaults(func=cmd_sim)

    b = sub.add_parser("bench", help="per-tick controller latency in a live swap of N+1 agents")
    b.add_argument("--neighbors", default="3,9,29", metavar="N[,N...]", help="neighbours per agent (default 3,9,29)")
    b.add_argument("--ticks", type=int, default=300, help="ticks per agent (default 300)")
    b.add_argument("--backend", default="daqp,osqp", metavar="B[,B...]", help="QP backends (controller.solver.backend; default daqp,osqp)")
    b.add_argument("--slots", type=int, default=0, help="avoidance.neighbor_slots (default 0: one per neighbour)")
    b.add_argument("--hard-form", choices=("planes", "per_step", "average"), default="planes",
                   help="hard avoidance rows (default planes, the mission default; per_step and average fly the thesis's rows)")
    b.add_argument("--quiet", action="store_true", help="no summary lines on stderr")
    b.add_argument("--profile", action="store_true", help="run under cProfile and print where a tick's time goes (stderr)")
    b.set_defaults(func=cmd_bench)

    bq = sub.add_parser("bench-qp", help="capture the controller's QPs from flown missions; time and compare every QP backend on them")
    bq.add_argument("--missions", nargs="+", type=Path, default=None, metavar="FILE",
                    help="mission files to fly (default: every deploy/missions/*.toml)")
    bq.add_argument("--generated", type=int, default=None, metavar="N",
                    help="also fly N generated scenarios (sim.batch.scenarios; default 3, or 0 with --missions)")
    bq.add_argument("--steps", type=int, default=60, metavar="S", help="ticks flown per mission (default 60; fewer once the formation is reached)")
    bq.add_argument("--every", type=int, default=1, metavar="K", help="capture every K-th QP of each agent (default 1: the sequence mode sees every tick)")
    bq.add_argument("--agents", type=int, default=6, metavar="N",
                    help="capture the QPs of the first N controlled agents of each mission (default 6; 0 = all); all of them fly")
    bq.add_argument("--backends", default=None, metavar="A,B", help="backends to compare (default: every installed one)")
    bq.add_argument("--save", type=Path, default=None, metavar="F.npz", help="write the captured QPs to this file")
    bq.add_argument("--load", type=Path, default=None, metavar="F.npz", help="compare the QPs of this file instead of flying missions")
    bq.add_argument("--quiet", action="store_true", help="no progress bars")
    bq.set_defaults(func=cmd_bench_qp)

    rt = sub.add_parser("retime", help="print the --set overrides that fly a mission on another clock with the same per-tick problem")
    rt.add_argument("mission", type=Path, help="mission file (TOML)")
    rt.add_argument("--period", type=float, required=True, help="the new control period T in s")
    rt.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission key first (repeatable)")
    rt.set_defaults(func=cmd_retime)

    fm = sub.add_parser("fault-matrix", help="fly missions through injected faults with real daemons; print the table of what they survived")
    fm.add_argument("--mission", action="append", metavar="NAME", help="post or swap (repeatable; default both)")
    fm.add_argument("--case", action="append", metavar="NAME", help="one fault case by name (repeatable; default all six)")
    fm.add_argument("--out", type=Path, default=None, help="keep every case's recording, logs and result.json under this directory")
    fm.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="fly every case N times (no retries: the table counts passed, stalled and unsafe runs)")
    fm.add_argument("--quiet", action="store_true", help="no progress lines")
    fm.set_defaults(func=cmd_fault_matrix)

    bp = sub.add_parser("bench-plant", help="how fast the simulated plants run (no controllers): the real-time factor of N plants")
    bp.add_argument("--plant", choices=("kinematic", "dynamic", "rotorpy"), default="dynamic", help="which plant (default dynamic)")
    bp.add_argument("--vehicle", choices=("generic_1kg", "bebop2"), default="generic_1kg", help="--plant dynamic: the parameter set")
    bp.add_argument("--plant-rate", type=float, default=None, metavar="HZ", help="internal rate (default 1000 dynamic, 200 rotorpy)")
    bp.add_argument("--agents", type=int, default=4, help="plants stepped together (default 4)")
    bp.add_argument("--seconds", type=float, default=10.0, help="simulated seconds (default 10)")
    bp.add_argument("--period", type=float, default=0.01, help="the MPC period each step covers (s, default 0.01)")
    bp.add_argument("--quiet", action="store_true", help="no progress bar")
    bp.set_defaults(func=cmd_bench_plant)

    bl = sub.add_parser("bench-link", help="latency from a driver command to the vehicle, against the emulator")
    bl.add_argument("driver", choices=("mavlink", "mavsdk"), help="the driver to measure")
    bl.add_argument("--commands", type=int, default=600, help="commands to send (default 600)")
    bl.add_argument("--period", type=float, default=0.05, help="seconds between commands, like the daemon's T (default 0.05)")
    bl.add_argument("--quiet", action="store_true", help="no progress lines")
    bl.set_defaults(func=cmd_bench_link)

    r = sub.add_parser("run", help="run one agent daemon (one per quadrotor) from its machine file")
    r.add_argument("--config", required=True, type=Path, metavar="MACHINE.toml", help="the machine file (it includes the mission)")
    r.add_argument("--id", default=None, help="agent id (overrides agent.id of the machine file)")
    r.add_argument("--driver", default=None, help="driver name (overrides driver.name), e.g. kinematic")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a machine key, e.g. daemon.start=now (repeatable)")
    r.add_argument("--mission-set", action="append", metavar="KEY=VALUE", help="override a key of the included mission (repeatable)")
    r.add_argument("--stats", type=Path, default=None, help="write the run's figures to this JSON file on exit (else print them)")
    r.add_argument("--ticks", type=int, default=None, help="stop after this many ticks (default: run until SIGTERM/SIGINT)")
    r.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    r.set_defaults(func=cmd_run)

    ro = sub.add_parser("router", help="a Zenoh router session for larger or multi-machine fleets")
    ro.add_argument("--listen", action="append", metavar="EP", help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    ro.add_argument("--connect", action="append", metavar="EP", help="another router to connect to (repeatable)")
    ro.add_argument("--ready-file", default=None, help="write this file once listening")
    ro.add_argument("--tls-dir", type=Path, default=None, metavar="DIR",
                    help="certificates from `agentd certs`: TLS-only, mutual TLS and the fleet's access control "
                         "(default listen tls/127.0.0.1:7447)")
    ro.add_argument("--fleet", default=None, help="with --tls-dir: refuse to start unless the certificates are this fleet's")
    ro.set_defaults(func=cmd_router)

    ce = sub.add_parser("certs", help="make a fleet CA and the certificates of its agents, operators and tools (mutual TLS)")
    ce.add_argument("--fleet", required=True, help="fleet name (the mission's fleet)")
    ce.add_argument("--out", required=True, type=Path, metavar="DIR", help="directory for the files (created if missing)")
    ce.add_argument("--agents", required=True, metavar="ID,ID,...", help="agent ids, e.g. a1,a2,a3")
    ce.add_argument("--operators", default="op", metavar="ID,...", help="operator ids: may send fleet commands (default op)")
    ce.add_argument("--tools", default="", metavar="ID,...", help="tool ids, e.g. recorder: may only subscribe (default none)")
    ce.add_argument("--mocap", default="", metavar="ID,...", help="motion-capture sources: may publish dmpc/FLEET/mocap/** (default none)")
    ce.add_argument("--hosts", default="localhost,127.0.0.1", metavar="HOST,...",
                    help="names and addresses the router is reached by, put in every certificate (default localhost,127.0.0.1)")
    ce.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    ce.add_argument("--force", action="store_true", help="replace an existing CA in DIR")
    ce.set_defaults(func=cmd_certs)

    c = sub.add_parser("cmd", help="send a fleet command: start, hold, land, or formation OFFSETS.toml")
    c.add_argument("--fleet", required=True, help="fleet name (the mission's fleet)")
    c.add_argument("--connect", action="append", metavar="EP", help="a router or daemon endpoint (repeatable; default tcp/127.0.0.1:7447)")
    c.add_argument("--wait", type=float, default=3.0, help="seconds to wait for a daemon to subscribe (default 3)")
    c.add_argument("--confirm", type=float, default=0.0, metavar="S",
                   help="then wait up to S seconds for every agent alive to show it acted on the command (its mode, "
                        "or its new offset); exit 1 if one does not (default 0: do not wait)")
    c.add_argument("command_name", choices=("start", "hold", "land", "formation"), metavar="start|hold|land|formation")
    c.add_argument("offsets", nargs="?", type=Path, default=None, help="formation: TOML file with [offsets] id = [x, y, z]")
    c.set_defaults(func=cmd_cmd)

    la = sub.add_parser("launch", help="fly a mission with one daemon process per agent on this machine, and summarise")
    la.add_argument("mission", type=Path, help="mission file (TOML)")
    la.add_argument("--driver", default="kinematic", help="driver of every daemon (default kinematic)")
    la.add_argument("--record", type=Path, default=None, metavar="FILE.mcap", help="record the whole bus to this MCAP file")
    la.add_argument("--report", type=Path, default=None, metavar="DIR", help="with --record: write the replay report (metrics, plots) here")
    la.add_argument("--view", action="store_true", help="serve the fleet live to Foxglove while it flies (agentd view)")
    la.add_argument("--view-port", type=int, default=8765, metavar="P", help="--view: the WebSocket port (default 8765; 0: any free port)")
    la.add_argument("--foxglove", action="store_true", help="with --record: the recording also holds the Foxglove channels (agentd record --foxglove)")
    la.add_argument("--until-formation", action="store_true", help="stop once the formation is reached (after --settle seconds)")
    la.add_argument("--duration", type=float, default=None, help="fly this many seconds, then stop (success)")
    la.add_argument("--timeout", type=float, default=120.0, help="give up after this many seconds of flight (exit 3; default 120)")
    la.add_argument("--settle", type=float, default=1.0, help="with --until-formation: seconds to keep flying after reaching it (default 1)")
    la.add_argument("--zenoh", choices=("router", "mesh"), default="router", help="router: all connect to one router (default); mesh: daemons connect to each other")
    la.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission key for every daemon (repeatable)")
    la.add_argument("--machine-set", action="append", metavar="KEY=VALUE", help="override a machine key for every daemon (repeatable)")
    la.add_argument("--workdir", type=Path, default=None, help="keep machine files, logs and stats here (default: a temporary directory)")
    la.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="warning", help="daemons' log level (default warning)")
    la.add_argument("--emulate", action="store_true", help="start one vehicle emulator per agent (PX4-like for --driver mavlink|mavsdk)")
    la.add_argument("--emulate-plant", choices=("simple", "dynamic"), default="simple",
                    help="with --emulate: the emulators' own simple plant (default) or the 12-state quadrotor of sim.plants.dynamic")
    la.add_argument("--kill", action="append", metavar="AGENT@S+DOWN",
                    help="fault injection: SIGKILL AGENT's daemon S seconds into the flight and restart it DOWN seconds "
                         "later (repeatable); a simulated vehicle flies on meanwhile")
    la.add_argument("--in-process-plant", action="store_true",
                    help="--driver kinematic|dynamic|rotorpy: fly each plant inside its daemon (it dies with it) instead "
                         "of outside it, all the plants in one vehicle process (`agentd emulate plants`, the default)")
    la.add_argument("--stagger", action="store_true",
                    help="spread the daemons' tick phases over T (default: all on one phase, as the planes' safety "
                         "argument needs: docs/safety.md)")
    la.add_argument("--no-stagger", action="store_true", help="all daemons on one phase (the default)")
    la.add_argument("--quiet", action="store_true", help="no progress lines")
    la.set_defaults(func=cmd_launch)
    from agentd.tools.record import add_parsers

    add_parsers(sub)
    from sim.emulators.cli import add_parsers as add_emulate_parsers

    emulators = add_emulate_parsers(sub)
    # the tools that open a session as one identity (the emulators publish ground truth, the Bebop's mocap poses)
    for t in [sub.choices[name] for name in ("cmd", "record", "replay", "view")] + list(emulators.values()):
        t.add_argument("--tls-dir", dest="tool_tls_dir", default=None, metavar="DIR",
                       help="mutual TLS: the certificate directory written by `agentd certs` (default: $AGENTD_TLS_DIR)")
        t.add_argument("--tls-id", dest="tool_tls_id", default=None, metavar="ID",
                       help="mutual TLS: whose certificate to present, e.g. op or recorder (default: $AGENTD_TLS_ID)")
    from sim.batch.scenarios import add_parser as add_scenarios_parser  # numpy only when it runs

    add_scenarios_parser(sub)
    return p


def _apply_tls_flags(args: argparse.Namespace) -> None:
    """--tls-dir/--tls-id of a tool: the same as AGENTD_TLS_DIR/AGENTD_TLS_ID (they win)."""
    from agentd.bus.transport import TLS_DIR_ENV, TLS_ID_ENV

    d, i = getattr(args, "tool_tls_dir", None), getattr(args, "tool_tls_id", None)
    if d is None and i is None:
        return
    d = d if d is not None else os.environ.get(TLS_DIR_ENV)
    i = i if i is not None else os.environ.get(TLS_ID_ENV)
    if not d or not i:
        raise UsageError("--tls-dir and --tls-id go together (or with AGENTD_TLS_DIR / AGENTD_TLS_ID)")
    os.environ[TLS_DIR_ENV], os.environ[TLS_ID_ENV] = str(d), str(i)


def _user_errors() -> tuple[type[Exception], ...]:
    """Error classes of modules that may not be importable yet (machine files, recordings)."""
    out: list[type[Exception]] = []
    try:
        from agentd.config.machine import MachineError

        out.append(MachineError)
    except ImportError:
        pass
    try:
        from agentd.runtime.recorder import RecordingError

        out.append(RecordingError)
    except ImportError:
        pass
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    from agentd.control.errors import ControlError
    from agentd.tools.cmd import OffsetsError
    from agentd.config.mission import MissionError
    from agentd.bus.transport import TransportError
    from drivers.base import DriverError

    args = build_parser().parse_args(argv)
    try:
        _apply_tls_flags(args)
        return args.func(args)
    except (MissionError, UsageError, ControlError, OffsetsError, *_user_errors()) as e:
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except DriverError as e:  # nothing has flown: the vehicle did not start (or refused): look before retrying
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 1
    except TransportError as e:  # nothing has flown: the bus could not be reached (safe to retry)
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 4
    except BrokenPipeError:  # `agentd ... | head`: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:  # an output path that cannot be written, a full disk
        print(f"agentd {args.command}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"agentd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
