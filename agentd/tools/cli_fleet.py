"""The commands that put a fleet in the air and steer it: `agentd launch` (a whole fleet on
this machine), `agentd router`, `agentd cmd` (fleet commands) and `agentd certs` (its mutual TLS)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from agentd.errors import UsageError, dump_json as _dump
from agentd.bus.transport import add_tls_flags
from agentd.runtime.logs import setup_logging

__all__ = ["add_parsers"]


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


def _id_list(text: str) -> list[str]:
    """``"a1,a2"`` -> ``["a1", "a2"]``; ``""`` -> ``[]`` (an empty entry stays, to be refused)."""
    return [] if not text.strip() else [i.strip() for i in text.split(",")]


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
    if summary.get("horizon_caveat"):  # the daemons logged it in their own logs
        print(f"agentd launch: warning: {summary['horizon_caveat']}", file=sys.stderr)
    return status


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


def cmd_certs(args: argparse.Namespace) -> int:
    from agentd.tools.certs import CertsError, make_certs

    try:
        out = make_certs(args.out, args.fleet, _id_list(args.agents), _id_list(args.operators), _id_list(args.tools),
                         _id_list(args.hosts), args.days, mocap=_id_list(args.mocap), force=args.force)
    except CertsError as e:
        raise UsageError(str(e)) from None
    print(_dump(out))
    return 0


def _point(text: str) -> tuple[float, float, float]:
    """``"2,0.5,1"`` -> (2.0, 0.5, 1.0): a goto's waypoint, 3 finite numbers in metres."""
    parts = [p.strip() for p in text.split(",")]
    try:
        xyz = tuple(float(p) for p in parts)
    except ValueError:
        xyz = ()
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise UsageError(f"goto {text!r}: expected X,Y,Z, 3 finite numbers in metres (world ENU), like 2,0.5,1 "
                         "(a negative first one after --: goto -- -1,0,1)")
    return xyz  # type: ignore[return-value]


def _cmd_path_fields(args: argparse.Namespace):
    """(the CmdMsg fields, the prefix that names its waypoints) of a goto or path from the command line."""
    from agentd.tools.cmd import load_path_file, path_fields

    if args.command_name == "goto":
        if args.arg is None:
            raise UsageError("goto needs a waypoint: agentd cmd --fleet NAME goto X,Y,Z [--speed V] [--heading DEG]")
        if not (math.isfinite(args.speed) and 0 < args.speed <= 50):
            raise UsageError(f"--speed {args.speed}: must be a number of m/s in (0, 50]")
        if args.heading is not None and not (math.isfinite(args.heading) and abs(args.heading) <= 36000):
            raise UsageError(f"--heading {args.heading}: must be a finite number of degrees")
        hd = () if args.heading is None else (args.heading,)
        return path_fields("goto", [_point(args.arg)], speed_m_s=args.speed, headings_deg=hd), ""
    if args.arg is None:
        raise UsageError("path needs a path file: agentd cmd --fleet NAME path PATH.toml (a [path] table of waypoints "
                         "with a speed or times)")
    if args.speed_given or args.heading is not None:
        raise UsageError("path takes its speed and headings from its file ([path] speed, times, headings), not from "
                         "--speed / --heading")
    ps = load_path_file(str(args.arg))
    return path_fields("path", ps.waypoints_m, speed_m_s=ps.speed_m_s, times_s=ps.times_s,
                       headings_deg=ps.headings_deg), f"{args.arg}: path."


def cmd_cmd(args: argparse.Namespace) -> int:
    from agentd.tools.cmd import load_offsets, send_command

    mission = None
    if args.mission is not None:
        from agentd.config.mission import load_mission

        mission = load_mission(args.mission, args.set or ())
    elif args.set:
        raise UsageError("--set needs --mission FILE (it overrides a key of that mission for the check)")
    fleet = args.fleet or (mission.fleet if mission is not None else None)
    if fleet is None:
        raise UsageError("--fleet NAME is required (or --mission FILE, whose fleet it is)")
    if mission is not None and fleet != mission.fleet:
        raise UsageError(f"--fleet {fleet}: the mission {args.mission} is that of fleet {mission.fleet!r}")
    args.speed_given = args.speed is not None
    if args.speed is None:
        args.speed = 0.5
    offsets = path = check = None
    name = args.command_name
    if name not in ("goto", "path") and (args.speed_given or args.heading is not None):
        raise UsageError(f"{name} takes no --speed or --heading (goto does)")
    if name == "formation":
        if args.arg is None:
            raise UsageError("formation needs an offsets file: agentd cmd --fleet NAME formation OFFSETS.toml")
        offsets = load_offsets(str(args.arg), mission.ids if mission is not None else None)
    elif name in ("goto", "path"):
        path, prefix = _cmd_path_fields(args)
        if mission is not None:
            from agentd.tools.cmd import check_path_command, fleet_reference

            # the waypoints and the legs between them, before anything is opened or sent ...
            check_path_command(mission, name, path, prefix=prefix)

            def check_from_states(states, mission=mission, name=name, path=path, prefix=prefix) -> None:
                # ... and the leg from where the fleet is, as its states tell
                start = fleet_reference(mission, states)
                if start is not None:
                    check_path_command(mission, name, path, start=start, prefix=prefix)
                else:
                    print(f"agentd cmd: warning: no state of fleet {fleet!r} heard: the leg from where it is to the first "
                          "waypoint is left to the daemons to check", file=sys.stderr)

            check = check_from_states
    elif args.arg is not None:
        raise UsageError(f"{name} takes no file or waypoint")
    if not (args.confirm >= 0 and math.isfinite(args.confirm)):
        raise UsageError(f"--confirm {args.confirm}: must be a number of seconds >= 0")
    out = send_command(fleet, name, args.connect or ["tcp/127.0.0.1:7447"], offsets=offsets, path=path, check=check,
                       wait_s=args.wait, confirm_s=args.confirm)
    print(_dump(out))
    if not out["subscribers_matched"]:
        print(f"agentd cmd: warning: no daemon of fleet {fleet!r} was subscribed within {args.wait} s; "
              "the command was sent to nobody", file=sys.stderr)
        return 1
    if args.confirm > 0 and (out["agents_not_confirmed"] or not out["agents_confirmed"]):
        missing = ", ".join(out["agents_not_confirmed"]) or "every agent"
        why = ("a daemon refuses a path it cannot fly from where the fleet is, and one that has not started or has "
               "landed refuses any (see its log: \"refused\")" if name in ("goto", "path") else
               "a landed daemon refuses a start (see its log)")
        print(f"agentd cmd: {name}: no sign within {args.confirm:g} s that {missing} acted on it. "
              f"A router denies a command from a certificate that is not an operator's without telling the sender; {why}",
              file=sys.stderr)
        return 1
    return 0


def add_parsers(sub) -> None:
    """Register `launch`, `router`, `certs`, `cmd` on the sub-parsers of `agentd`."""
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

    c = sub.add_parser("cmd", help="send a fleet command: start, hold, land, formation OFFSETS.toml, goto X,Y,Z or path PATH.toml")
    c.add_argument("--fleet", default=None, help="fleet name (the mission's fleet; default: that of --mission)")
    c.add_argument("--connect", action="append", metavar="EP", help="a router or daemon endpoint (repeatable; default tcp/127.0.0.1:7447)")
    c.add_argument("--wait", type=float, default=3.0, help="seconds to wait for a daemon to subscribe (default 3)")
    c.add_argument("--confirm", type=float, default=0.0, metavar="S",
                   help="then wait up to S seconds for every agent alive to show it acted on the command (its mode, "
                        "or its new offset); exit 1 if one does not (default 0: do not wait)")
    c.add_argument("--mission", type=Path, default=None, metavar="FILE",
                   help="the fleet's mission: a goto or path is checked against it before it is sent (the workspace, "
                        "the posts grown by D, the input bounds, the formation along the way) and refused, naming the "
                        "waypoint, when it cannot be flown; a formation file's ids are checked against its agents")
    c.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="with --mission: override a key of it, as the fleet was launched (repeatable)")
    c.add_argument("--speed", type=float, default=None, metavar="V",
                   help="goto: the formation's speed along the way, m/s (default 0.5)")
    c.add_argument("--heading", type=float, default=None, metavar="DEG",
                   help="goto: the formation's heading at the goal, degrees counter-clockwise from east (default: "
                        "the one it has; it turns the short way)")
    c.add_argument("command_name", choices=("start", "hold", "land", "formation", "goto", "path"),
                   metavar="start|hold|land|formation|goto|path")
    c.add_argument("arg", nargs="?", default=None, metavar="OFFSETS.toml|X,Y,Z|PATH.toml",
                   help="formation: TOML file with [offsets] id = [x, y, z]; goto: the goal X,Y,Z (m, world ENU); "
                        "path: TOML file with a [path] table (waypoints, speed or times, headings)")
    c.set_defaults(func=cmd_cmd)
    add_tls_flags(c)
