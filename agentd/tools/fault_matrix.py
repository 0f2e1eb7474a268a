"""`agentd fault-matrix`: fly missions through injected faults with real daemons and
report what they survived.

Each case is one `agentd launch` (a router, a recorder, one daemon per agent on
loopback) of a mission with one fault: loss, delay with jitter, a partitioned link, clock
offsets, a SIGKILLed and restarted daemon, a driver dropping out. A case passes when no
pair ever came closer than D and no agent within D of an obstacle, the formation was
reached after the fault ended, and the recording lost nothing: every agent's state and
plan streams are gap-free in the MCAP file (the faults act on the receiving daemons, so
whatever they dropped is counted by them, not missing from the recording).

Safety is judged twice: at the ticks, from what the daemons published, and on the
vehicles' true motion between ticks (each simulated vehicle is its own process and
publishes its true pose at >= 100 Hz: see agentd/agent/referee.py). A SIGKILLed daemon's vehicle
flies on, blind, on its last command until its own setpoint timeout, as a PX4 vehicle
does (COM_OF_LOSS_T, 1 s deployed), and the referee sees that whole flight.

Nothing is retried: a case that stalls (safe, but not re-formed in time) fails. With
``repeat`` > 1 every case is flown that many times and the table gives how many runs
passed, stalled or broke D: the stall rate is a figure, not something to hide.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["CASES", "MISSIONS", "Case", "recording_gaps", "run_case", "run_matrix", "table"]

_ROOT = Path(__file__).resolve().parents[2]
MISSION_DIR = _ROOT / "deploy" / "missions"

#: back to the default formulation (separating planes) from a mission file's thesis rows
DEFAULT_AVOIDANCE = ("avoidance.mode=hard", "avoidance.hard_form=planes", "avoidance.margin=0.0")
_SWAP = ("controller.T=0.05", "controller.gamma=22.5", "controller.u_min=-1", "controller.u_max=1",
         "sim.formation_tolerance_m=0.08")
#: the missions of the matrix on a 0.05 s clock, retimed as `agentd retime --period 0.05`
#: prints (the same per-tick problem as the committed T = 0.01)
MISSIONS: dict[str, tuple[str, tuple[str, ...]]] = {
    "post": ("formation-4-post.toml", ("controller.T=0.05", "controller.gamma=75", "controller.u_min=-1",
                                       "controller.u_max=1", "sim.formation_tolerance_m=0.08")),
    "swap": ("swap-square-4.toml", _SWAP),
    # the same swap in the default formulation, which the mission files leave for the
    # thesis's tuned rows: what a mission written today flies through the same faults
    "swap-planes": ("swap-square-4.toml", _SWAP + DEFAULT_AVOIDANCE),
}


@dataclass(frozen=True)
class Case:
    name: str
    mission_set: tuple[str, ...] = ()
    machine_set: tuple[str, ...] = ()
    kills: tuple[tuple[str, float, float], ...] = ()
    vehicle_timeout_s: float | None = None  #: the vehicles' own setpoint timeout (s); None: the drivers' default


CASES: dict[str, Case] = {c.name: c for c in (
    Case("loss 20 %", ("faults.drop_rate=0.2",)),
    Case("delay 100 +- 50 ms", ("faults.delay_s=0.1", "faults.jitter_s=0.05")),
    Case("link a1-a2 cut 5 s", ('faults.partitions=[{a="a1", b="a2", start_s=0.5, duration_s=5.0}]',)),
    Case("clocks +-50 ms", ('faults.clock_offsets=[{agent="a1", offset_s=0.05}, {agent="a2", offset_s=-0.05}]',)),
    # PX4's deployed offboard-loss timeout (COM_OF_LOSS_T = 1 s, deploy/fleet-lab), and the
    # neighbours told so (blind_flight_s): a2's vehicle flies on for 1 s after its daemon dies
    Case("a2 SIGKILLed 1 s", machine_set=("daemon.blind_flight_s=1.0",), kills=(("a2", 0.5, 1.0),),
         vehicle_timeout_s=1.0),
    # the driver's health policy that lets a vehicle fly on afterwards: hold (land would end its flight)
    Case("a2 driver out 1 s", ('faults.driver_dropouts=[{agent="a2", start_s=0.5, duration_s=1.0}]',),
         ("daemon.unhealthy_policy=hold",)),
)}


@dataclass
class CaseResult:
    mission: str
    case: str
    passed: bool
    min_distance_m: float | None
    min_obstacle_clearance_m: float | None
    violation_ticks: int
    formation_reached: bool
    fault_end_s: float | None
    time_to_reform_s: float | None
    fault_drops: int  #: messages the receiving daemons dropped on purpose (loss, partition) or as reordered
    recorded: int  #: state and plan messages in the recording
    recording_gaps: int  #: state and plan messages missing from the recording
    deadline_misses: int
    pose_ticks: int = 0  #: agent-ticks the watcher placed by a true pose: a vehicle flying blind while its daemon withheld its state
    min_distance_continuous_m: float | None = None  #: closest pair on the vehicles' true motion (None: no truth)
    min_obstacle_clearance_continuous_m: float | None = None
    violation_s_continuous: float = 0.0  #: seconds of true motion with a pair or a post closer than D
    truth_judged_s: float = 0.0  #: seconds of the fleet's true motion the referee judged
    outcome: str = ""  #: "passed", "stalled" (safe, not re-formed in time), "unsafe" (D broken) or "failed"
    host_stall_max_ms: float = 0.0  #: the launcher's probe: the longest scheduling stall of this machine during the flight
    problems: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def recording_gaps(path: str | Path, ids) -> tuple[int, int, dict[str, int]]:
    """(messages, missing, missing per stream) of every agent's state stream (each state
    carries its plan) in an MCAP recording. A daemon numbers each stream 0, 1, 2, ...; a drop to a lower
    number is a restarted daemon (a new run from 0). Missing: the numbers absent from
    each run, counted from 0 to its last."""
    from mcap.reader import make_reader

    from agentd.bus import wire

    seqs: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            parsed = wire.parse_agent_key(channel.topic)
            if parsed is None or parsed[1] not in ids or parsed[2] != "state":
                continue
            try:
                m = wire.decode(msg.data, parsed[2], parsed[1])
            except wire.WireError:
                continue
            seqs.setdefault(channel.topic, []).append(m.seq)
    total = missing = 0
    per: dict[str, int] = {}
    for topic, s in seqs.items():
        runs, cur = [], [s[0]]
        for a in s[1:]:
            if a < cur[-1] - 10:  # a restart (a reordering on the way is a step back of one or two)
                runs.append(cur)
                cur = [a]
            else:
                cur.append(a)
        runs.append(cur)
        gone = sum(max(r) + 1 - len(set(r)) for r in runs)
        total += len(s)
        missing += gone
        per[topic] = gone
    return total, missing, per


def run_case(mission_key: str, case: Case, workdir: str | Path, *, timeout_s: float = 60.0, progress: bool = False) -> CaseResult:
    """Fly one case; the recording and the daemons' logs stay in ``workdir``."""
    from agentd.tools.launch import LaunchOptions, launch
    from agentd.config.mission import load_mission

    name, base = MISSIONS[mission_key]
    path = MISSION_DIR / name
    overrides = base + case.mission_set
    mission = load_mission(path, overrides)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    rec = work / "fleet.mcap"
    opt = LaunchOptions(mission_path=str(path), mission_overrides=overrides, driver="kinematic", record=str(rec),
                        until_formation=True, timeout_s=timeout_s, workdir=str(work / "launch"), progress=progress,
                        machine_set=case.machine_set, kills=case.kills, settle_s=0.5,
                        vehicle_timeout_s=case.vehicle_timeout_s)
    t0 = time.monotonic()
    status, s = launch(opt, mission)
    problems = list(s.get("problems", []))
    drops = 0
    for a in s.get("per_agent", {}).values():
        by = (a.get("drops") or {}).get("by_reason", {})
        drops += sum(v for k, v in by.items() if k in ("fault_loss", "fault_partition", "old_tick"))
    recorded = gaps = 0
    if rec.exists():
        try:
            recorded, gaps, _ = recording_gaps(rec, mission.ids)
        except Exception as e:  # a broken recording is a failed case, with the reason
            problems.append(f"recording unreadable: {type(e).__name__}: {e}")
    else:
        problems.append("no recording")
    if gaps:
        problems.append(f"{gaps} state messages missing from the recording")
    judged_s = float(s.get("truth_judged_s") or 0.0)
    if judged_s < 0.5 * float(s.get("flight_s") or 0.0):
        problems.append(f"the referee judged only {judged_s:.1f} s of the vehicles' true motion "
                        f"(no truth from {', '.join(s.get('truth_silent') or []) or 'some vehicle'})")
    unsafe = bool(s.get("violation_ticks", 1)) or bool(s.get("violation_s_continuous"))
    reached = bool(s.get("formation_reached"))
    passed = status == 0 and not problems and reached and not unsafe
    stalled = not unsafe and not reached and all(p.startswith("timeout after") for p in problems)
    r = CaseResult(
        mission=mission_key, case=case.name,
        passed=passed,
        min_distance_m=s.get("min_distance_m"), min_obstacle_clearance_m=s.get("min_obstacle_clearance_m"),
        violation_ticks=int(s.get("violation_ticks") or 0), formation_reached=bool(s.get("formation_reached")),
        fault_end_s=s.get("fault_end_s"), time_to_reform_s=s.get("time_to_reform_s"), fault_drops=drops,
        recorded=recorded, recording_gaps=gaps, deadline_misses=int(s.get("deadline_misses") or 0),
        pose_ticks=int(s.get("pose_ticks") or 0), problems=problems, wall_s=round(time.monotonic() - t0, 1),
        min_distance_continuous_m=s.get("min_distance_continuous_m"),
        min_obstacle_clearance_continuous_m=s.get("min_obstacle_clearance_continuous_m"),
        violation_s_continuous=float(s.get("violation_s_continuous") or 0.0), truth_judged_s=judged_s,
        outcome="passed" if passed else "unsafe" if unsafe else "stalled" if stalled else "failed",
        host_stall_max_ms=float(s.get("host_stall_max_ms") or 0.0),
    )
    (work / "result.json").write_text(json.dumps(r.__dict__, indent=2) + "\n")
    return r


def run_matrix(missions, cases, out_dir: str | Path | None = None, *, progress=None, repeat: int = 1) -> list[CaseResult]:
    """Every case of every mission, ``repeat`` times each (runs in ``<out>/<mission>/<case>/<run>``)."""
    base = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="agentd-faults-"))
    out = []
    for mk in missions:
        for ck in cases:
            slug = "".join(c if c.isalnum() else "-" for c in ck).strip("-")
            for run in range(repeat):
                r = run_case(mk, CASES[ck], base / mk / slug / (f"run{run + 1}" if repeat > 1 else ""))
                out.append(r)
                if progress is not None:
                    progress(r)
    return out


def _worst(values, pick):
    vals = [v for v in values if v is not None]
    return pick(vals) if vals else None


def table(results: list[CaseResult]) -> str:
    """The Markdown table of docs/results/faults.md: one row per case (its runs pooled), safety at the
    ticks and on the true motion side by side, and what became of every run."""
    def f(x, nd=2):
        return "-" if x is None else f"{x:.{nd}f}"

    groups: dict[tuple[str, str], list[CaseResult]] = {}
    for r in results:
        groups.setdefault((r.mission, r.case), []).append(r)
    lines = ["| mission | fault | runs | passed | stalled | below D | closest pair, ticks / true motion (m) | "
             "closest to the post, ticks / true motion (m) | re-formed after the fault, median (s) | "
             "dropped by the fault | missing from the recording |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (mission, case), rs in groups.items():
        n = len(rs)
        count = {o: sum(1 for r in rs if r.outcome == o) for o in ("passed", "stalled", "unsafe")}
        pair = f"{f(_worst([r.min_distance_m for r in rs], min), 3)} / {f(_worst([r.min_distance_continuous_m for r in rs], min), 3)}"
        post = (f"{f(_worst([r.min_obstacle_clearance_m for r in rs], min))} / "
                f"{f(_worst([r.min_obstacle_clearance_continuous_m for r in rs], min))}")
        reform = sorted(r.time_to_reform_s for r in rs if r.formation_reached and r.time_to_reform_s is not None)
        med = f(reform[len(reform) // 2]) if reform else "not re-formed"
        lines.append(f"| {mission} | {case} | {n} | {count['passed']} | {count['stalled']} | {count['unsafe']} | {pair} | "
                     f"{post} | {med} | {sum(r.fault_drops for r in rs)} | "
                     f"{sum(r.recording_gaps for r in rs)} of {sum(r.recorded for r in rs)} |")
    return "\n".join(lines)
