"""`agentd fault-matrix`: fly missions through injected faults with real daemons and
report what they survived.

Each case is one `agentd launch` (a router, a recorder, one daemon per agent on
loopback) of a mission with one fault: loss, delay with jitter, a partitioned link, clock
offsets, a SIGKILLed and restarted daemon, a driver dropping out. A case passes when no
pair ever came closer than D and no agent within D of an obstacle, the formation was
reached after the fault ended, and the recording lost nothing: every agent's state and
plan streams are gap-free in the MCAP file (the faults act on the receiving daemons, so
whatever they dropped is counted by them, not missing from the recording).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["CASES", "MISSIONS", "Case", "recording_gaps", "run_case", "run_matrix", "table"]

_ROOT = Path(__file__).resolve().parent.parent
MISSION_DIR = _ROOT / "deploy" / "missions"

#: the two missions of the matrix on a 0.05 s clock, retimed as `agentd retime --period
#: 0.05` prints (the same per-tick problem as the committed T = 0.01)
MISSIONS: dict[str, tuple[str, tuple[str, ...]]] = {
    "post": ("formation-4-post.toml", ("controller.T=0.05", "controller.gamma=75", "controller.u_min=-1",
                                       "controller.u_max=1", "sim.formation_tolerance_m=0.08")),
    "swap": ("swap-square-4.toml", ("controller.T=0.05", "controller.gamma=22.5", "controller.u_min=-1",
                                    "controller.u_max=1", "sim.formation_tolerance_m=0.08")),
}


@dataclass(frozen=True)
class Case:
    name: str
    mission_set: tuple[str, ...] = ()
    machine_set: tuple[str, ...] = ()
    kills: tuple[tuple[str, float, float], ...] = ()


CASES: dict[str, Case] = {c.name: c for c in (
    Case("loss 20 %", ("faults.drop_rate=0.2",)),
    Case("delay 100 +- 50 ms", ("faults.delay_s=0.1", "faults.jitter_s=0.05")),
    Case("link a1-a2 cut 5 s", ('faults.partitions=[{a="a1", b="a2", start_s=0.5, duration_s=5.0}]',)),
    Case("clocks +-50 ms", ('faults.clock_offsets=[{agent="a1", offset_s=0.05}, {agent="a2", offset_s=-0.05}]',)),
    Case("a2 SIGKILLed 1 s", kills=(("a2", 0.5, 1.0),)),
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
    problems: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def recording_gaps(path: str | Path, ids) -> tuple[int, int, dict[str, int]]:
    """(messages, missing, missing per stream) of every agent's state and plan streams in
    an MCAP recording. A daemon numbers each stream 0, 1, 2, ...; a drop to a lower
    number is a restarted daemon (a new run from 0). Missing: the numbers absent from
    each run, counted from 0 to its last."""
    from mcap.reader import make_reader

    from agentd import wire

    seqs: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            parsed = wire.parse_agent_key(channel.topic)
            if parsed is None or parsed[1] not in ids or parsed[2] not in ("state", "plan"):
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
    from agentd.launch import LaunchOptions, launch
    from agentd.mission import load_mission

    name, base = MISSIONS[mission_key]
    path = MISSION_DIR / name
    overrides = base + case.mission_set
    mission = load_mission(path, overrides)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    rec = work / "fleet.mcap"
    opt = LaunchOptions(mission_path=str(path), mission_overrides=overrides, driver="kinematic", record=str(rec),
                        until_formation=True, timeout_s=timeout_s, workdir=str(work / "launch"), progress=progress,
                        machine_set=case.machine_set, kills=case.kills, settle_s=0.5)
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
        problems.append(f"{gaps} state/plan messages missing from the recording")
    r = CaseResult(
        mission=mission_key, case=case.name,
        passed=status == 0 and not problems and bool(s.get("formation_reached")) and s.get("violation_ticks", 1) == 0,
        min_distance_m=s.get("min_distance_m"), min_obstacle_clearance_m=s.get("min_obstacle_clearance_m"),
        violation_ticks=int(s.get("violation_ticks") or 0), formation_reached=bool(s.get("formation_reached")),
        fault_end_s=s.get("fault_end_s"), time_to_reform_s=s.get("time_to_reform_s"), fault_drops=drops,
        recorded=recorded, recording_gaps=gaps, deadline_misses=int(s.get("deadline_misses") or 0),
        pose_ticks=int(s.get("pose_ticks") or 0), problems=problems, wall_s=round(time.monotonic() - t0, 1),
    )
    (work / "result.json").write_text(json.dumps(r.__dict__, indent=2) + "\n")
    return r


def run_matrix(missions, cases, out_dir: str | Path | None = None, *, progress=None) -> list[CaseResult]:
    base = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="agentd-faults-"))
    out = []
    for mk in missions:
        for ck in cases:
            slug = "".join(c if c.isalnum() else "-" for c in ck).strip("-")
            r = run_case(mk, CASES[ck], base / mk / slug)
            out.append(r)
            if progress is not None:
                progress(r)
    return out


def table(results: list[CaseResult]) -> str:
    """The Markdown table of the README."""
    def f(x, nd=2):
        return "-" if x is None else f"{x:.{nd}f}"

    lines = ["| mission | fault | closest pair (m) | closest to the post (m) | ticks below D | re-formed after the fault (s) | dropped by the fault | missing from the recording | passed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        clear = "-" if r.min_obstacle_clearance_m is None else f(r.min_obstacle_clearance_m)
        lines.append(f"| {r.mission} | {r.case} | {f(r.min_distance_m, 3)} | {clear} | {r.violation_ticks} | "
                     f"{f(r.time_to_reform_s) if r.formation_reached else 'not re-formed'} | {r.fault_drops} | "
                     f"{r.recording_gaps} of {r.recorded} | {'yes' if r.passed else 'NO'} |")
    return "\n".join(lines)
