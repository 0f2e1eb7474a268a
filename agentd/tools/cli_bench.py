"""The benchmarks: `agentd bench` (the controller tick), `agentd bench-qp` (QP backends on
captured QPs), `agentd bench-link` (driver to vehicle latency) and `agentd fault-matrix`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from agentd.errors import UsageError, dump_json as _dump

__all__ = ["add_parsers"]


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


def cmd_bench_link(args: argparse.Namespace) -> int:
    from agentd.tools.bench_link import run_bench_link

    if args.commands < 10:
        raise UsageError("--commands must be >= 10")
    if not 0.005 <= args.period <= 1.0:
        raise UsageError("--period must be in [0.005, 1] s")
    print(_dump(run_bench_link(args.driver, commands=args.commands, period_s=args.period, progress=not args.quiet)))
    return 0


def cmd_bench_wire(args: argparse.Namespace) -> int:
    from agentd.tools.bench_wire import run_bench_wire

    if not (1 <= args.hu <= 64 and 1 <= args.hp <= 256):
        raise UsageError("--hu must be in [1, 64] and --hp in [1, 256] (the wire's limits)")
    if args.bus:
        from agentd.tools.bench_wire import run_bench_bus

        if not (1 <= args.bus <= 255 and 0 < args.rate <= 1000 and 0 < args.seconds <= 600):
            raise UsageError("--bus must be in [1, 255], --rate in (0, 1000] and --seconds in (0, 600]")
        out = run_bench_bus(args.bus, args.rate, args.seconds, args.hu, args.hp)
        if not args.quiet:
            print(f"  {args.bus} neighbours at {args.rate:g} Hz: {out['cpu_percent_of_a_core']:.2f} % of a core, "
                  f"{out['us_per_neighbour_tick']:.1f} us per neighbour and tick (callback {out['callback_us_per_message']:.1f} us), "
                  f"{out['messages']} of {out['expected']} messages", file=sys.stderr)
        print(_dump(out))
        return 0
    out = run_bench_wire(args.hu, args.hp, calls=args.calls)
    if not args.quiet:
        for name, r in out["per_call"].items():
            print(f"  {name:22s}: median {r['median_us']:6.1f} us, p99 {r['p99_us']:6.1f} us", file=sys.stderr)
    print(_dump(out))
    return 0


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


def add_parsers(sub) -> None:
    """Register `bench`, `bench-qp`, `bench-link`, `fault-matrix` on the sub-parsers of `agentd`."""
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

    bl = sub.add_parser("bench-link", help="latency from a driver command to the vehicle, against the emulator")
    bl.add_argument("driver", choices=("mavlink", "mavsdk"), help="the driver to measure")
    bl.add_argument("--commands", type=int, default=600, help="commands to send (default 600)")
    bl.add_argument("--period", type=float, default=0.05, help="seconds between commands, like the daemon's T (default 0.05)")
    bl.add_argument("--quiet", action="store_true", help="no progress lines")
    bl.set_defaults(func=cmd_bench_link)

    bw = sub.add_parser("bench-wire", help="what decoding and encoding one bus message costs (in process; --bus: through Zenoh)")
    bw.add_argument("--hu", type=int, default=10, help="plan inputs per message (default 10)")
    bw.add_argument("--hp", type=int, default=15, help="predicted positions per message (default 15)")
    bw.add_argument("--calls", type=int, default=2000, help="calls per round, 20 rounds (default 2000)")
    bw.add_argument("--bus", type=int, default=0, metavar="PEERS",
                    help="instead: what hearing PEERS neighbours costs a daemon's process, through Zenoh on 127.0.0.1")
    bw.add_argument("--rate", type=float, default=10.0, help="with --bus: each neighbour's messages per second (default 10)")
    bw.add_argument("--seconds", type=float, default=8.0, help="with --bus: how long to measure (default 8)")
    bw.add_argument("--quiet", action="store_true", help="no summary lines on stderr")
    bw.set_defaults(func=cmd_bench_wire)

    fm = sub.add_parser("fault-matrix", help="fly missions through injected faults with real daemons; print the table of what they survived")
    fm.add_argument("--mission", action="append", metavar="NAME", help="post, swap or swap-planes (the swap in the default formulation); "
                                                                          "repeatable; default all three")
    fm.add_argument("--case", action="append", metavar="NAME", help="one fault case by name (repeatable; default all six)")
    fm.add_argument("--out", type=Path, default=None, help="keep every case's recording, logs and result.json under this directory")
    fm.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="fly every case N times (no retries: the table counts passed, stalled and unsafe runs)")
    fm.add_argument("--quiet", action="store_true", help="no progress lines")
    fm.set_defaults(func=cmd_fault_matrix)
