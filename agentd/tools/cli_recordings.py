"""The `agentd record`, `agentd recover`, `agentd replay`, `agentd export` and `agentd view` commands.

:func:`add_parsers` registers them on the sub-parsers of :func:`agentd.cli.build_parser`.
User mistakes raise :class:`agentd.errors.UsageError` or
:class:`agentd.runtime.recorder.RecordingError` (one line on stderr, exit status 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from agentd.bus.transport import add_tls_flags
from agentd.errors import UsageError

__all__ = ["add_parsers", "default_recovered_path"]


def _usage(msg: str) -> Exception:
    return UsageError(msg)


def _zenoh(args: argparse.Namespace, what: str):
    """ZenohSettings of a tool from --connect / --listen (at least one is required)."""
    from agentd.control.errors import InvalidSettings
    from agentd.bus.transport import tool_settings

    connect, listen = tuple(args.connect or ()), tuple(args.listen or ())
    if not connect and not listen:
        raise _usage(f"{what} needs at least one --connect or --listen endpoint (e.g. --connect tcp/127.0.0.1:7447)")
    try:
        return tool_settings(connect, listen)
    except InvalidSettings as e:
        raise _usage(f"--connect/--listen: {e.message}") from None


def _print_json(obj) -> None:
    from agentd.tools.replay import strict_json

    print(json.dumps(strict_json(obj), indent=2, allow_nan=False))


def cmd_record(args: argparse.Namespace) -> int:
    from agentd.tools.recording import run_record
    from agentd.bus.wire import is_valid_name

    if not is_valid_name(args.fleet):
        raise _usage(f"--fleet {args.fleet!r}: 1 to 64 characters of [A-Za-z0-9_.-], not starting with '-' or '.'")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise _usage("--duration must be a number of seconds > 0")
    out = Path(args.out)
    if out.is_dir():
        raise _usage(f"--out {out}: is a directory, expected a file name such as run.mcap")
    if not out.parent.is_dir():
        raise _usage(f"--out {out}: the directory {out.parent} does not exist")
    if args.mission is not None and not args.foxglove:
        raise _usage("--mission: only with --foxglove (the raw recording needs no mission)")
    mission = _mission(args)
    z = _zenoh(args, "agentd record")
    summary = run_record(args.fleet, str(out), z, duration_s=args.duration, stop=None,
                         ready_file=args.ready_file, progress=not args.quiet, foxglove=args.foxglove, mission=mission)
    if not args.quiet:
        print(f"wrote {summary['messages']} messages to {out} ({summary['dropped']} dropped)", file=sys.stderr)
    _print_json(summary)
    return 0


def default_recovered_path(src: str) -> str:
    """FILE.mcap -> FILE.recovered.mcap (any other name gets .recovered.mcap appended)."""
    return (src[: -len(".mcap")] if src.endswith(".mcap") else src) + ".recovered.mcap"


def cmd_recover(args: argparse.Namespace) -> int:
    from agentd.runtime.recorder import recover

    out = args.out or default_recovered_path(args.file)
    summary = recover(args.file, out)
    what = f"truncated, {summary['lost_bytes']} bytes of tail lost" if summary["truncated"] else "complete"
    print(f"recovered {summary['messages']} messages on {summary['channels']} channels into {out} (input {what})", file=sys.stderr)
    _print_json(summary)
    return 0


def _check_replay_flags(args: argparse.Namespace) -> None:
    if args.report is not None:
        wrong = [f for f, v in (("--speed", args.speed), ("--connect", args.connect), ("--listen", args.listen)) if v]
        if wrong:
            raise _usage(f"{', '.join(wrong)}: only with --republish")
    else:
        if args.mission is not None:
            raise _usage("--mission: only with --report")
        if args.speed is not None and not (math.isfinite(args.speed) and args.speed > 0):
            raise _usage("--speed must be a number > 0")


def cmd_replay(args: argparse.Namespace) -> int:
    from agentd.tools.replay import load_recording, report, republish

    _check_replay_flags(args)
    if args.report is not None:
        if Path(args.report).exists() and not Path(args.report).is_dir():
            raise _usage(f"--report {args.report}: exists and is not a directory")
        mission = None
        if args.mission is not None:
            from agentd.config.mission import load_mission

            mission = load_mission(args.mission)
        doc = report(load_recording(args.file, mission=mission), args.report)
        if not args.quiet:
            print(f"wrote {args.report}/metrics.json and {len(doc['files']) - 1} plots", file=sys.stderr)
        _print_json(doc)
        return 0
    z = _zenoh(args, "agentd replay --republish")
    summary = republish(args.file, z, speed=args.speed or 1.0, progress=not args.quiet)
    print(f"agentd replay: {summary['liveliness']}", file=sys.stderr)
    _print_json(summary)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from agentd.tools.export import export_foxglove

    out = Path(args.foxglove)
    if out.is_dir():
        raise _usage(f"--foxglove {out}: is a directory, expected a file name such as flight-foxglove.mcap")
    if not out.parent.is_dir():
        raise _usage(f"--foxglove {out}: the directory {out.parent} does not exist")
    mission = None
    if args.mission is not None:
        from agentd.config.mission import load_mission

        mission = load_mission(args.mission)
    progress = None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    summary = export_foxglove(args.file, out, mission=mission, raw=args.raw, overwrite=args.force, progress=progress)
    if not args.quiet:
        print(f"agentd export: {summary['frames']} frames, {summary['derived_messages']} messages written to {out} "
              f"in {summary['wall_s']:.1f} s; open it in Foxglove and import the layout {summary['layout']}", file=sys.stderr)
    _print_json(summary)
    return 0


def _mission(args: argparse.Namespace):
    """--mission FILE with its --mission-set overrides, or None."""
    if args.mission is None:
        if args.mission_set:
            raise _usage("--mission-set: only with --mission")
        return None
    from agentd.config.mission import load_mission

    return load_mission(args.mission, args.mission_set or ())


def cmd_view(args: argparse.Namespace) -> int:
    from agentd.tools.view import run_view

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise _usage("--duration must be a number of seconds > 0")
    if not 0 <= args.port <= 65535:
        raise _usage(f"--port {args.port}: expected 0 (any free port) to 65535")
    mission = _mission(args)
    z = _zenoh(args, "agentd view")
    if not 0 <= args.nice <= 19:
        raise _usage(f"--nice {args.nice}: expected 0 (the caller's priority) to 19 (the lowest)")
    summary = run_view(args.fleet, z, host=args.host, port=args.port, mission=mission, duration_s=args.duration,
                       ready_file=args.ready_file, progress=not args.quiet, nice=args.nice)
    _print_json(summary)
    return 0


def _endpoints(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="extend", nargs="+", metavar="EP", help="Zenoh endpoint(s) to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="extend", nargs="+", metavar="EP", help="Zenoh endpoint(s) to listen on")


def add_parsers(sub) -> None:
    """Register `record`, `recover`, `replay`, `export` and `view` on the sub-parsers of `agentd`."""
    r = sub.add_parser("record", help="record a fleet's bus traffic (and liveliness) to an MCAP file")
    r.add_argument("--fleet", required=True, help="fleet name: records dmpc/<fleet>/**")
    r.add_argument("--out", required=True, help="output file, e.g. run.mcap")
    _endpoints(r)
    r.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")
    r.add_argument("--ready-file", default=None, metavar="F", help="write F once the subscribers are declared")
    r.add_argument("--foxglove", action="store_true",
                   help="also write the Foxglove channels of `agentd export` (scene, poses, metrics, log) into the same file")
    r.add_argument("--mission", default=None, help="--foxglove: the mission to draw (default: the first valid config message heard)")
    r.add_argument("--mission-set", action="append", default=[], metavar="KEY=VALUE", help="--mission: override a mission key (repeatable)")
    r.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    r.set_defaults(func=cmd_record)
    add_tls_flags(r)

    c = sub.add_parser("recover", help="rewrite a truncated recording (a killed recorder) into a valid MCAP file")
    c.add_argument("file", help="the damaged recording")
    c.add_argument("--out", default=None, help="output file (default: FILE with .recovered.mcap)")
    c.set_defaults(func=cmd_recover)

    p = sub.add_parser("replay", help="report on a recording (metrics JSON, plots) or republish it on the bus")
    p.add_argument("file", help="a finished recording (MCAP)")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--report", default=None, metavar="DIR", help="write metrics.json and plots into DIR, print the metrics")
    mode.add_argument("--republish", action="store_true", help="put the messages back on their keys (liveliness is not replayed)")
    p.add_argument("--mission", default=None, help="mission file (needed when the recording holds no config message)")
    p.add_argument("--speed", type=float, default=None, metavar="X", help="--republish: X times the recorded pace (default 1)")
    _endpoints(p)
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_replay)
    add_tls_flags(p)

    e = sub.add_parser("export", help="a recording as Foxglove reads it: 3D scene, poses, plottable metrics, log",
                       description="Write the derived Foxglove channels of an agentd recording (a 3D scene in the ENU 'world' "
                                   "frame, poses, transforms, metrics with JSON schemas, log lines) to a new MCAP file.")
    e.add_argument("file", help="a finished recording (MCAP) of agentd record or agentd launch --record")
    e.add_argument("--foxglove", required=True, metavar="OUT.mcap", help="the MCAP file to write")
    e.add_argument("--mission", default=None, help="the mission to draw (default: the recording's first valid config message)")
    e.add_argument("--raw", action="store_true", help="copy the raw msgpack channels into OUT.mcap too")
    e.add_argument("--force", action="store_true", help="overwrite OUT.mcap if it exists")
    e.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    e.set_defaults(func=cmd_export)

    v = sub.add_parser("view", help="serve a flying fleet live to Foxglove (a Foxglove WebSocket server)",
                       description="Subscribe to a fleet's bus and serve the scene, poses, metrics and log of `agentd export` "
                                   "live on a Foxglove WebSocket server (ws://HOST:PORT).")
    v.add_argument("--fleet", required=True, help="fleet name: views dmpc/<fleet>/**")
    _endpoints(v)
    v.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default 127.0.0.1)")
    v.add_argument("--port", type=int, default=8765, help="its port (default 8765, Foxglove's; 0: any free port)")
    v.add_argument("--mission", default=None, help="the mission to draw (default: the first valid config message heard)")
    v.add_argument("--mission-set", action="append", default=[], metavar="KEY=VALUE", help="--mission: override a mission key (repeatable)")
    v.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")
    v.add_argument("--nice", type=int, default=10, metavar="N",
                   help="lower the view's CPU priority by N (0-19, default 10): beside daemons it takes only the CPU they leave")
    v.add_argument("--ready-file", default=None, metavar="F", help="write the bound port to F once serving")
    v.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    v.set_defaults(func=cmd_view)
    add_tls_flags(v)
