"""The `agentd emulate px4|bebop|plant|plants` commands: one PX4-like vehicle (:mod:`sim.emulators.px4`),
one Parrot Bebop 2 (:mod:`sim.emulators.bebop`), one simulated plant in a process of its own
(:mod:`sim.emulators.plant_vehicle`, for the kinematic/dynamic/rotorpy drivers' ``vehicle_link``), or
many of those plants in one process (``plants --spec FILE.json``, what `agentd launch`
starts), until SIGTERM / SIGINT or ``--duration``. With ``--fleet F --id ID --connect EP``
each publishes its ground truth on ``dmpc/F/truth/ID`` (:mod:`sim.emulators.truth`, ``--truth-rate``;
``plants``: every vehicle under its own id).

:func:`add_parsers` registers it on the sub-parsers of :func:`agentd.cli.build_parser`.
Bad flag values raise :class:`agentd.errors.UsageError` (one line on stderr, exit 2).
The emulator module is imported only when the command runs, so building the parser
stays cheap.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import threading
import time

from agentd.bus.transport import add_tls_flags
from agentd.errors import UsageError
from agentd.runtime.signals import StopSignals

__all__ = ["add_parsers", "parse_floats"]


#: EmulatorSettings field -> the flag that sets it
_FLAGS = {"sysid": "--sysid", "compid": "--compid", "port": "--port", "host": "--host", "velocity_tau_s": "--tau",
          "offboard_loss_timeout_s": "--loss-timeout", "position_rate_hz": "--rates (pos)",
          "attitude_rate_hz": "--rates (att)", "ext_state_rate_hz": "--rates (ext)", "heartbeat_rate_hz": "--rates (hb)"}


def parse_floats(flag: str, text: str, n: int) -> tuple[float, ...]:
    """``"1,2,3"`` -> (1.0, 2.0, 3.0): exactly ``n`` finite numbers, else UsageError."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(parts) != n or len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{flag} {text!r}: expected {n} comma-separated finite numbers")
    return values


def _wait(halt: threading.Event, duration_s: float | None, t0_s: float) -> None:
    """Until ``halt`` (a signal) or ``duration_s`` after the monotonic time ``t0_s``."""
    while not halt.is_set():
        left_s = None if duration_s is None else duration_s - (time.monotonic() - t0_s)
        if left_s is not None and left_s <= 0:
            return
        halt.wait(0.2 if left_s is None else min(0.2, left_s))


def _write_ready_file(path: str, info: dict) -> None:
    """Write ``path`` atomically (a temporary file renamed over it)."""
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(info, f)
        f.write("\n")
    os.replace(tmp, path)


def _check_bus_flags(args: argparse.Namespace, what: str) -> None:
    """--fleet, --id and --connect go together and name valid names; --truth-rate > 0."""
    bus = (args.fleet, args.id, args.connect)
    if any(m is not None for m in bus) and not all(m is not None for m in bus):
        raise UsageError(f"--fleet, --id and --connect go together ({what})")
    from agentd.config.mission import is_valid_name

    for flag, name in (("--fleet", args.fleet), ("--id", args.id)):
        if name is not None and not is_valid_name(name):
            raise UsageError(f"{flag} {name!r}: 1 to 64 characters of [A-Za-z0-9_.-], not starting with '-' or '.'")
    rate = getattr(args, "truth_rate", None)
    if rate is not None and not (math.isfinite(rate) and 1 <= rate <= 1000):
        raise UsageError(f"--truth-rate {rate:g}: must be 1 to 1000 Hz")


def _open_bus(args: argparse.Namespace, what: str):
    """The Zenoh session of --connect (TransportError: exit 4), or None without it."""
    if args.connect is None:
        return None
    from agentd.bus.transport import open_session, tool_settings

    return open_session(tool_settings([args.connect]), what=what)


def _truth_stream(session, args: argparse.Namespace, sample):
    """A started :class:`sim.emulators.truth.TruthStream` of ``sample`` on dmpc/FLEET/truth/ID, or None
    without a session; returns (stream, sink)."""
    if session is None:
        return None, None
    from sim.emulators.truth import TruthStream, ZenohTruth

    sink = ZenohTruth(session, args.fleet, args.id)
    return TruthStream(sample, sink, args.truth_rate).start(), sink


def _close_truth(stream, sink) -> dict | None:
    """Stop the stream; its counters for the summary."""
    if stream is None:
        return None
    stream.close()
    sink.close()
    return {"key": sink.key, "published": stream.published, "errors": stream.errors}


def cmd_emulate_px4(args: argparse.Namespace) -> int:
    start = parse_floats("--start", args.start, 3)
    _check_bus_flags(args, "publish the ground truth over Zenoh")
    rates = parse_floats("--rates", args.rates, 4) if args.rates else None
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a number of seconds > 0")
    if args.ready_file and not os.path.isdir(os.path.dirname(os.path.abspath(args.ready_file))):
        raise UsageError(f"--ready-file {args.ready_file}: its directory does not exist")

    from sim.emulators.px4 import EmulatorError, EmulatorSettings, PX4Emulator

    kw = {}
    if rates is not None:
        kw = dict(zip(("position_rate_hz", "attitude_rate_hz", "ext_state_rate_hz", "heartbeat_rate_hz"), rates))
    if args.loss_timeout is not None:
        kw["offboard_loss_timeout_s"] = args.loss_timeout
    if args.tau is not None:
        kw["velocity_tau_s"] = args.tau
    try:
        settings = EmulatorSettings(sysid=args.sysid, compid=args.compid, port=args.port, host=args.host,
                                    start_enu_m=start, deny_arm=args.deny_arm, deny_offboard=args.deny_offboard,
                                    plant=args.plant, vehicle=args.vehicle, **kw)
    except EmulatorError as e:  # name the flag, not the settings field
        field, _, why = str(e).partition(": ")
        raise UsageError(f"{_FLAGS.get(field, field)}: {why}") from None
    session = _open_bus(args, "agentd emulate px4")
    stream = sink = truth = None
    halt = threading.Event()
    signals = StopSignals(halt).__enter__()  # in the main thread only (signals can be caught there only)
    t0 = time.monotonic()
    emu = PX4Emulator(settings)
    try:
        try:
            emu.start()
        except EmulatorError as e:  # e.g. --host is no address of this machine
            raise UsageError(str(e)) from None
        with emu:
            stream, sink = _truth_stream(session, args, emu.truth_sample)
            if args.ready_file:
                _write_ready_file(args.ready_file, {"pid": os.getpid(), "sysid": settings.sysid, "port": settings.port,
                                                    "local_port": emu.local_port, "truth": sink.key if sink else None,
                                                    "listening": True})
            _wait(halt, args.duration, t0)
            snap = emu.snapshot()
    finally:
        signals.__exit__()
        truth = _close_truth(stream, sink)
        if session is not None:
            session.close()
    summary = {"emulator": "px4", "sysid": settings.sysid, "port": settings.port,
               "duration_s": round(time.monotonic() - t0, 3), "failsafes": snap["failsafes"],
               "max_setpoint_gap_s": round(snap["max_setpoint_gap_s"], 4), "counters": snap["counters"], "truth": truth}
    print(json.dumps(summary), flush=True)
    return 0


def cmd_emulate_bebop(args: argparse.Namespace) -> int:
    start = parse_floats("--start", args.start, 3)
    if not math.isfinite(args.yaw):
        raise UsageError("--yaw must be a finite number of radians")
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be a TCP port 0-65535 (0 = any free port)")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a number of seconds > 0")
    if args.ready_file and not os.path.isdir(os.path.dirname(os.path.abspath(args.ready_file))):
        raise UsageError(f"--ready-file {args.ready_file}: its directory does not exist")
    _check_bus_flags(args, "publish the mocap pose and the ground truth over Zenoh")

    from sim.emulators.bebop import BebopEmulator, BebopEmulatorSettings, EmulatorError, ZenohMocap

    kw = {}
    for field, value in (("takeoff_altitude_m", args.takeoff_altitude), ("link_timeout_s", args.link_timeout),
                         ("navdata_rate_hz", args.navdata_rate)):
        if value is not None:
            kw[field] = value
    try:
        settings = BebopEmulatorSettings(host=args.host, discovery_port=args.port, start_enu_m=start,
                                         start_yaw_enu_rad=args.yaw, plant=args.plant, **kw)
    except EmulatorError as e:
        field, _, why = str(e).partition(": ")
        flags = {"takeoff_altitude_m": "--takeoff-altitude", "link_timeout_s": "--link-timeout",
                 "navdata_rate_hz": "--navdata-rate", "host": "--host", "discovery_port": "--port"}
        raise UsageError(f"{flags.get(field, field)}: {why}") from None
    callback = stream = sink = truth = None
    session = _open_bus(args, "agentd emulate bebop")
    if session is not None:
        callback = ZenohMocap(session, args.fleet, args.id)
    halt = threading.Event()
    signals = StopSignals(halt).__enter__()
    t0 = time.monotonic()
    emu = BebopEmulator(settings, pose_callback=callback)
    try:
        try:
            emu.start()
        except EmulatorError as e:  # the port in use, --host no address of this machine
            raise UsageError(str(e)) from None
        with emu:
            stream, sink = _truth_stream(session, args, emu.truth_sample)
            if args.ready_file:
                _write_ready_file(args.ready_file, {"pid": os.getpid(), "discovery_port": emu.discovery_port,
                                                    "c2d_port": emu.c2d_port, "host": settings.host,
                                                    "mocap": callback.key if callback else None,
                                                    "truth": sink.key if sink else None, "listening": True})
            _wait(halt, args.duration, t0)
            snap = emu.snapshot()
    finally:
        signals.__exit__()
        truth = _close_truth(stream, sink)
        if callback is not None:
            callback.close()
        if session is not None:
            session.close()
    summary = {"emulator": "bebop", "discovery_port": emu.discovery_port or settings.discovery_port,
               "duration_s": round(time.monotonic() - t0, 3), "flying_state": snap["flying_state"],
               "position_enu_m": [round(c, 4) for c in snap["position_enu_m"]], "counters": snap["counters"],
               "pcmd_period_ms": _periods_ms([e[0] for e in snap["pcmd_log"]]), "truth": truth}
    print(json.dumps(summary), flush=True)
    return 0


#: PlantVehicleSettings field -> the flag that sets it
_PLANT_FLAGS = {"plant": "--plant", "host": "--host", "port": "--port", "start_enu_m": "--start", "tau_s": "--tau",
                "vehicle": "--vehicle", "rate_hz": "--rate", "command_timeout_s": "--command-timeout",
                "state_rate_hz": "--state-rate", "truth_rate_hz": "--truth-rate"}


def cmd_emulate_plant(args: argparse.Namespace) -> int:
    start = parse_floats("--start", args.start, 3)
    _check_run_flags(args)
    _check_bus_flags(args, "publish the ground truth over Zenoh")
    from agentd.runtime.logs import setup_logging  # the daemons' line format: the watchdog's braking, a driver taking over
    from sim.emulators.plant_vehicle import EmulatorError, PlantHost, PlantVehicleSettings

    setup_logging("info", f"vehicle {args.id}" if args.id else "vehicle")

    try:
        settings = PlantVehicleSettings(plant=args.plant, host=args.host, port=args.port, start_enu_m=start,
                                        tau_s=args.tau, vehicle=args.vehicle, rate_hz=args.rate or 0.0,
                                        command_timeout_s=args.command_timeout, state_rate_hz=args.state_rate,
                                        truth_rate_hz=args.truth_rate)
        host = PlantHost({"": settings})  # the host of one: the same code as `emulate plants`
    except EmulatorError as e:  # name the flag, not the settings field
        field, _, why = str(e).partition(": ")
        raise UsageError(f"{_PLANT_FLAGS[field]}: {why}" if field in _PLANT_FLAGS else str(e)) from None

    def ready(truth_keys: dict) -> dict:
        return {"pid": os.getpid(), "port": host.port(""), "host": settings.host, "endpoint": host.endpoint(""),
                "plant": settings.plant, "truth": truth_keys.get(""), "listening": True}

    snap, truth, duration_s = _serve_plants(host, args, {"": args.id}, "agentd emulate plant", ready)
    summary = {"emulator": "plant", **_vehicle_summary(host, "", snap["vehicles"][""], truth.get("")),
               "duration_s": duration_s}
    print(json.dumps(summary), flush=True)
    return 0


def cmd_emulate_plants(args: argparse.Namespace) -> int:
    _check_run_flags(args)
    if (args.fleet is None) != (args.connect is None):
        raise UsageError("--fleet and --connect go together (publish the ground truth over Zenoh)")
    from agentd.config.mission import is_valid_name

    if args.fleet is not None and not is_valid_name(args.fleet):
        raise UsageError(f"--fleet {args.fleet!r}: 1 to 64 characters of [A-Za-z0-9_.-], not starting with '-' or '.'")
    if not (math.isfinite(args.truth_rate) and 1 <= args.truth_rate <= 1000):
        raise UsageError(f"--truth-rate {args.truth_rate:g}: must be 1 to 1000 Hz")
    from agentd.runtime.logs import setup_logging
    from sim.emulators.plant_vehicle import EmulatorError, PlantHost, load_spec

    setup_logging("info", "vehicles")
    try:
        host = PlantHost(load_spec(args.spec))
    except EmulatorError as e:  # the spec's file, vehicle and field are in the text
        raise UsageError(str(e)) from None
    claimed: dict = {"nice": None}

    def claim() -> None:  # once every port is bound (a bad spec fails first), before the threads: they inherit it
        if not args.no_cpu_share:
            claimed["nice"] = _claim_cpu_share(len(host.vehicles))

    def ready(truth_keys: dict) -> dict:
        return {"pid": os.getpid(), "listening": True, "nice": claimed["nice"],
                "vehicles": {vid: {"endpoint": host.endpoint(vid), "port": host.port(vid), "truth": truth_keys.get(vid)}
                             for vid in host.vehicles}}

    snap, truth, duration_s = _serve_plants(host, args, {vid: vid for vid in host.vehicles}, "agentd emulate plants", ready,
                                            before_threads=claim)
    summary = {"emulator": "plants", "duration_s": duration_s, "nice": claimed["nice"], "steps": snap["steps"],
               "step_lag_max_ms": snap["step_lag_max_ms"], "step_work_max_ms": snap["step_work_max_ms"],
               "vehicles": {vid: _vehicle_summary(host, vid, snap["vehicles"][vid], truth.get(vid)) for vid in host.vehicles}}
    print(json.dumps(summary), flush=True)
    return 0


def _claim_cpu_share(n: int) -> int | None:
    """Weigh this process like ``n`` vehicle processes in the kernel's scheduler: nice
    -log1.25(n) (each nice step is a factor 1.25 of CPU weight), on its autogroup (a
    process started in a session of its own competes as one group with each other session,
    such as each daemon of a launch) and on its threads. Under CPU overload the N vehicles
    then get the share N processes of their own had, instead of one process's. Returns the
    nice value set, or None where the system does not allow it (then one warning line)."""
    import logging

    nice = -min(19, round(math.log(n) / math.log(1.25))) if n > 1 else 0
    if nice == 0:
        return 0
    log = logging.getLogger("sim.cli_emulate")
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)  # this thread's, inherited by the threads started after it
    except (OSError, AttributeError) as e:
        log.warning(
            "cannot weigh the %d vehicles as %d processes (nice %d: %s): under CPU overload they share one process's "
            "time", n, n, nice, getattr(e, "strerror", None) or e)
        return None
    try:  # Linux with CONFIG_SCHED_AUTOGROUP; absent or refused in some containers, where the nice above still holds
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError as e:
        log.debug("autogroup weight not set (%s): the process's nice %d holds within its group", e.strerror or e, nice)
    return nice


def _check_run_flags(args: argparse.Namespace) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a number of seconds > 0")
    if args.ready_file and not os.path.isdir(os.path.dirname(os.path.abspath(args.ready_file))):
        raise UsageError(f"--ready-file {args.ready_file}: its directory does not exist")


def _serve_plants(host, args: argparse.Namespace, agent_ids: dict[str, str], what: str, ready,
                  before_threads=None) -> tuple[dict, dict, float]:
    """Start ``host`` (a :class:`sim.emulators.plant_vehicle.PlantHost`) and serve until SIGTERM /
    SIGINT or --duration; with --connect, the ground truth of every vehicle (host id ->
    ``agent_ids``) on dmpc/FLEET/truth/ID, one session and one thread for all. Writes
    --ready-file with ``ready({host id: truth key})``. Returns (the host's last snapshot,
    {host id: truth counters}, seconds served)."""
    from sim.emulators.plant_vehicle import EmulatorError

    try:
        host.start(before_threads)
    except EmulatorError as e:  # a port in use, a host that is no address of this machine: the vehicle named
        raise UsageError(str(e)) from None
    stream = session = None
    sinks: dict = {}
    halt = threading.Event()
    signals = StopSignals(halt).__enter__()  # in the main thread only (signals can be caught there only)
    t0 = time.monotonic()
    try:
        with host:
            session = _open_bus(args, what)
            if session is not None:
                from sim.emulators.truth import TruthStream, ZenohTruth

                sinks = {vid: ZenohTruth(session, args.fleet, agent_ids[vid]) for vid in host.vehicles}
                # between the step thread's rounds: the two threads take turns rather than contend
                stream = TruthStream.many([(host.vehicles[vid].truth_sample, sink) for vid, sink in sinks.items()],
                                          args.truth_rate, origin_s=host.step_origin_s + host.step_period_s / 2).start()
            if args.ready_file:
                _write_ready_file(args.ready_file, ready({vid: sink.key for vid, sink in sinks.items()}))
            _wait(halt, args.duration, t0)
            snap = host.snapshot()
    finally:
        signals.__exit__()
        if stream is not None:
            stream.close()
        for sink in sinks.values():
            sink.close()
        if session is not None:
            session.close()
    truth = {} if stream is None else {vid: {"key": sink.key, "published": stream.published_by[k], "errors": stream.errors_by[k]}
                                       for k, (vid, sink) in enumerate(sinks.items())}
    return snap, truth, round(time.monotonic() - t0, 3)


def _vehicle_summary(host, vid: str, snap: dict, truth: dict | None) -> dict:
    return {"plant": host.vehicles[vid].settings.plant, "endpoint": host.endpoint(vid), "phase": snap["phase"],
            "position_enu_m": [round(c, 4) for c in snap["position_enu_m"]], "failsafes": snap["failsafes"],
            "max_setpoint_gap_s": round(snap["max_setpoint_gap_s"], 4), "counters": snap["counters"],
            "bad_datagrams": snap["bad"], "truth": truth}


def _periods_ms(arrivals_s: list[float]) -> dict | None:
    """Median, p1, p99 and max of the intervals between PCMD arrivals (ms), or None."""
    import numpy as np

    if len(arrivals_s) < 3:
        return None
    d = np.diff(np.asarray(arrivals_s)) * 1e3
    return {"count": int(d.size), "median": round(float(np.median(d)), 3), "p1": round(float(np.percentile(d, 1)), 3),
            "p99": round(float(np.percentile(d, 99)), 3), "max": round(float(d.max()), 3)}


def add_parsers(sub) -> dict:
    """Register `emulate px4`, `emulate bebop`, `emulate plant` and `emulate plants` on
    ``sub`` (the sub-parsers of `agentd`); returns the four parsers by name."""
    e = sub.add_parser("emulate", help="run a vehicle emulator for a driver to fly (px4, bebop, plant)")
    kinds = e.add_subparsers(dest="emulator", required=True, metavar="KIND")
    p = kinds.add_parser("px4", help="a PX4-like vehicle speaking MAVLink 2 over UDP to an offboard companion")
    p.add_argument("--sysid", type=int, required=True, help="the vehicle's MAVLink system id (1-255)")
    p.add_argument("--port", type=int, required=True, help="the companion's UDP port on --host the vehicle sends to")
    p.add_argument("--start", required=True, metavar="X,Y,Z", help="power-on position in world ENU (m), on the ground")
    p.add_argument("--compid", type=int, default=1, help="the autopilot's component id (default 1)")
    p.add_argument("--host", default="127.0.0.1", help="the companion's address (default 127.0.0.1)")
    p.add_argument("--loss-timeout", type=float, default=None, metavar="S",
                   help="offboard-loss timeout COM_OF_LOSS_T in seconds (default 1)")
    p.add_argument("--deny-arm", action="store_true", help="refuse arming (COMMAND_ACK DENIED)")
    p.add_argument("--deny-offboard", action="store_true", help="refuse OFFBOARD (COMMAND_ACK DENIED)")
    p.add_argument("--rates", default=None, metavar="POS,ATT,EXT,HB",
                   help="telemetry rates in Hz: LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE, HEARTBEAT (default 50,50,5,1)")
    p.add_argument("--tau", type=float, default=None, metavar="S",
                   help="time constant of the plant's first-order velocity response in seconds (default 0.15)")
    p.add_argument("--plant", choices=("kinematic", "dynamic"), default="kinematic",
                   help="kinematic: a first-order velocity response (--tau); dynamic: the 12-state quadrotor with its "
                        "feedback-linearising velocity controller (default kinematic)")
    p.add_argument("--vehicle", choices=("generic_1kg", "bebop2"), default="generic_1kg",
                   help="--plant dynamic: the parameter set (default generic_1kg)")
    _add_truth_flags(p)
    p.add_argument("--ready-file", default=None, help="write this file (JSON) once the vehicle is up")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until SIGTERM/SIGINT)")
    p.set_defaults(func=cmd_emulate_px4)

    b = kinds.add_parser("bebop", help="a Parrot Bebop 2 speaking ARSDK3 (TCP handshake, then UDP) to a driver")
    b.add_argument("--port", type=int, required=True, help="TCP port of the JSON handshake (the drone's 44444; 0 = any free port)")
    b.add_argument("--start", required=True, metavar="X,Y,Z", help="power-on position in world ENU (m), on the ground")
    b.add_argument("--yaw", type=float, default=0.0, metavar="RAD", help="power-on heading, ENU radians (default 0 = east)")
    b.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    b.add_argument("--takeoff-altitude", type=float, default=None, metavar="M", help="hover height after TakeOff (default 1)")
    b.add_argument("--link-timeout", type=float, default=None, metavar="S",
                   help="nothing received this long in the air: hover (default 5)")
    b.add_argument("--navdata-rate", type=float, default=None, metavar="HZ", help="navdata and mocap rate (default 20)")
    b.add_argument("--fleet", default=None, help="publish the true pose as mocap on dmpc/FLEET/mocap/ID (with --id, --connect)")
    b.add_argument("--id", default=None, help="the agent id of the mocap pose")
    b.add_argument("--connect", default=None, metavar="ENDPOINT", help="Zenoh endpoint to publish through, e.g. tcp/127.0.0.1:7447")
    b.add_argument("--truth-rate", type=float, default=100.0, metavar="HZ",
                   help="with --connect: ground-truth rate on dmpc/FLEET/truth/ID (default 100)")
    b.add_argument("--plant", choices=("tilt", "dynamic"), default="tilt",
                   help="tilt: first-order tilt, g tan(tilt) and drag; dynamic: the 12-state bebop2 quadrotor under "
                        "an attitude loop (default tilt)")
    b.add_argument("--ready-file", default=None, help="write this file (JSON) once the drone is up")
    b.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until SIGTERM/SIGINT)")
    b.set_defaults(func=cmd_emulate_bebop)

    v = kinds.add_parser("plant", help="a simulated plant (kinematic, dynamic, rotorpy) in a process of its own, for a "
                                       "daemon's vehicle_link (UDP)")
    v.add_argument("--plant", choices=("kinematic", "dynamic", "rotorpy"), default="kinematic",
                   help="kinematic: the first-order point (--tau); dynamic: the 12-state quadrotor (--vehicle); "
                        "rotorpy: rotorpy's multirotor (extra [rotorpy]) (default kinematic)")
    v.add_argument("--port", type=int, required=True, help="UDP port to serve the link on (0 = any free port)")
    v.add_argument("--start", required=True, metavar="X,Y,Z", help="start position in world ENU (m), hovering")
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    v.add_argument("--tau", type=float, default=0.0, metavar="S", help="kinematic: velocity time constant (default 0)")
    v.add_argument("--vehicle", choices=("generic_1kg", "bebop2"), default="generic_1kg",
                   help="dynamic: the parameter set (default generic_1kg)")
    v.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="dynamic / rotorpy: the plant's internal rate (default 1000 / 200)")
    v.add_argument("--command-timeout", type=float, default=0.5, metavar="S",
                   help="no velocity command for S seconds: brake to a hover (the vehicle's own failsafe; default 0.5, "
                        "0 = never)")
    v.add_argument("--state-rate", type=float, default=200.0, metavar="HZ", help="state datagrams to the driver (default 200)")
    v.add_argument("--fleet", default=None, help="publish the ground truth on dmpc/FLEET/truth/ID (with --id, --connect)")
    v.add_argument("--id", default=None, help="the agent id of the ground truth")
    v.add_argument("--connect", default=None, metavar="ENDPOINT", help="Zenoh endpoint to publish through, e.g. tcp/127.0.0.1:7447")
    v.add_argument("--truth-rate", type=float, default=100.0, metavar="HZ", help="ground-truth rate (default 100)")
    v.add_argument("--ready-file", default=None, help="write this file (JSON) once the vehicle is up")
    v.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until SIGTERM/SIGINT)")
    v.set_defaults(func=cmd_emulate_plant)

    h = kinds.add_parser("plants", help="many simulated plants in one process (what `agentd launch` starts): one step "
                                        "thread, one receive thread, one truth publisher; each its own UDP port")
    h.add_argument("--spec", required=True, metavar="FILE.json",
                   help="a JSON list of vehicles: {id, port, start_enu_m, and optionally plant, host, tau_s, vehicle, "
                        "rate_hz, command_timeout_s, state_rate_hz} (the fields of `emulate plant`)")
    h.add_argument("--fleet", default=None, help="publish each vehicle's ground truth on dmpc/FLEET/truth/ID (with --connect)")
    h.add_argument("--connect", default=None, metavar="ENDPOINT", help="Zenoh endpoint to publish through, e.g. tcp/127.0.0.1:7447")
    h.add_argument("--truth-rate", type=float, default=100.0, metavar="HZ", help="ground-truth rate of every vehicle (default 100)")
    h.add_argument("--ready-file", default=None, help="write this file (JSON: every vehicle's endpoint) once all are up")
    h.add_argument("--no-cpu-share", action="store_true",
                   help="keep this process's scheduling weight (default: nice -log1.25(N), weighed like N vehicle processes)")
    h.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until SIGTERM/SIGINT)")
    h.set_defaults(func=cmd_emulate_plants)
    for parser in (p, b, v, h):  # each publishes ground truth (the Bebop its mocap poses) as one identity
        add_tls_flags(parser)
    return {"px4": p, "bebop": b, "plant": v, "plants": h}


def _add_truth_flags(p) -> None:
    p.add_argument("--fleet", default=None, help="publish the ground truth on dmpc/FLEET/truth/ID (with --id, --connect)")
    p.add_argument("--id", default=None, help="the agent id of the ground truth")
    p.add_argument("--connect", default=None, metavar="ENDPOINT", help="Zenoh endpoint to publish through, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--truth-rate", type=float, default=100.0, metavar="HZ", help="ground-truth rate (default 100)")
