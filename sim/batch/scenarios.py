"""Seeded mission generator: families of formation problems a new user would write.

`agentd scenarios` and ``python -m sim.batch.scenarios`` write one mission TOML file per
(family, N, seed)::

    agentd scenarios --family scatter-ring,row-gates --n 4,8,12 --seeds 3 --out DIR

writes ``DIR/<family>-n<N>-s<seed>.toml`` (seeds 0 .. 2) and prints one line per file.

Every file holds only what a new user writes: ``[mission] name``, ``[controller] T = 0.1,
horizon_s = 1.5, control_horizon_s = 1.0`` (Hp = 15 and Hu = 10 at T = 0.1, in seconds so
that a flight on another clock keeps the horizons' length), the family's posts
(``[[obstacles]]``), ``[sim] max_steps`` and ``seed``, and the ``[[agents]]`` with ``id``,
``start`` and ``offset``. No avoidance or
controller tuning: whoever flies these files judges the defaults. Every agent is at
z = 1.0 m.

Where the formation ends. The consensus of the controller brings the virtual agents
z_i = x_i - d_i together at their mean, which (every agent listening to every other)
stays where it started: the formation is reached around the centroid of the starts, not
at fixed goal positions. Every family therefore puts the centroid of its goals on the
centroid of its starts, and the offsets are ``goal_i - centroid of the goals``; then
``goal_i = mean(start) + offset_i`` (:func:`goals_of`) is where the fleet is asked to go,
both for the controller and for a reference planner flown on the same geometry.

Families (D is the default ``avoidance.D`` of :class:`agentd.control.settings.AvoidanceSettings`):

``scatter-ring``
    N agents drawn uniformly in a square box of area 3 m^2 per agent (side
    sqrt(3 N) m, at least 2 m), every two starts at least 1.0 m apart (rejection
    sampling), to a ring centred on their centroid whose radius puts neighbours a
    chord of 1.0-1.5 m apart, randomly rotated; a random permutation says who goes to
    which slot.
``row-gates``
    A line of posts along x at y = 0 (radii 0.1-0.3 m, surface-to-surface gaps of
    2 D + 0.3 to 2 D + 0.8 m: one agent passes a gap with room), spanning the rows and a
    gap beyond each end. The N agents stand in a row on each side of it: ceil(N/2) at
    y = -a and floor(N/2) at y = +b, 1.0-1.5 m apart, and each row goes to its mirror
    image on the other side (a random permutation within the row). A single row cannot
    be sent across: the consensus keeps the formation at the centroid of the starts,
    so the rows are split in two with n_a a = n_b b, which puts that centroid on the
    line of posts, where the mirror leaves it.
``circle-swap-post``
    N agents on a circle of radius max(2.5 m, the radius that puts neighbours a chord
    of 1.0-1.5 m apart), randomly rotated, each going to its antipode, around a post
    of radius 0.3 m at the centre (the antipode fixes the assignment).
``grid-line``
    A near-square grid (ceil(sqrt N) columns, spacing 1.0-1.5 m, randomly rotated,
    filled row by row) to a straight line with 0.8-1.2 m spacing in a random direction
    through the grid's centroid; random assignment.
``grid-shape``
    The same grid to a V (two arms from an apex, half-opening 30-60 degrees, 0.8-1.2 m
    between neighbours on an arm) or a wedge (a filled triangle of rows of 1, 2, 3, ...
    agents on a triangular lattice of pitch 0.95-1.2 m), randomly rotated; random
    assignment.

Checks. Every generated file is read back with :func:`agentd.config.mission.load_mission`; the
starts must be at least 1.0 m apart (0.8 m for the goals) and both at least
D + radius + 0.2 m from every post. A draw that fails is drawn again with the next
sub-seed (the seed of the file stays the one asked for; the sub-seed is written in its
comment). The budget is ``max_steps = max(300, ceil(3 * L / 0.5 m/s / T))`` with L the
longest straight start-to-goal distance.
"""

from __future__ import annotations

import argparse
import math
import sys
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy is imported where it is used: `agentd` builds its parser without it
    import numpy as np

__all__ = ["FAMILIES", "Scenario", "generate", "goals_of", "write_scenarios", "main", "add_parser",
           "parse_families", "parse_n_list"]

FAMILIES = ("scatter-ring", "row-gates", "circle-swap-post", "grid-line", "grid-shape")
T_S = 0.1  #: the controller's period written into every file (s)
HORIZON_S, CONTROL_HORIZON_S = 1.5, 1.0  #: Hp = 15 and Hu = 10 steps at T_S
Z_M = 1.0  #: every agent's height (m)
START_GAP_M = 1.0  #: starts at least this far apart
GOAL_GAP_M = 0.8  #: goals at least this far apart
POST_MARGIN_M = 0.2  #: starts and goals at least D + radius + this from every post
BUDGET_SPEED_M_S = 0.5  #: max_steps = 3 x longest distance / this / T ...
MIN_STEPS = 300  #: ... and at least this
N_MIN, N_MAX = 2, 64
MAX_ATTEMPTS = 200  #: sub-seeds tried before giving up on a (family, N, seed)


def default_D() -> float:
    from agentd.control.settings import AvoidanceSettings

    return float(AvoidanceSettings().D)


@dataclass(frozen=True)
class Scenario:
    """One generated mission: where the agents start and where they are sent."""

    family: str
    n: int
    seed: int
    sub_seed: int  #: the attempt that passed the checks (0 = the first draw)
    starts_xy: np.ndarray  #: (N, 2) m
    goals_xy: np.ndarray  #: (N, 2) m, centroid = centroid of the starts
    posts: tuple[tuple[float, float, float], ...]  #: (x, y, radius) m
    note: str = ""  #: what was drawn (shape, spacing), for the file's comment

    @property
    def name(self) -> str:
        return f"{self.family}-n{self.n}-s{self.seed}"

    @property
    def offsets_xy(self) -> np.ndarray:
        return self.goals_xy - self.goals_xy.mean(axis=0)

    @property
    def longest_m(self) -> float:
        import numpy as np

        return float(np.linalg.norm(self.goals_xy - self.starts_xy, axis=1).max())

    @property
    def max_steps(self) -> int:
        return max(MIN_STEPS, int(math.ceil(3.0 * self.longest_m / BUDGET_SPEED_M_S / T_S - 1e-9)))

    def toml(self) -> str:
        lines = [f"# {self.name}: generated by sim.batch.scenarios (family {self.family}, N = {self.n}, "
                 f"seed {self.seed}, sub-seed {self.sub_seed}{'; ' + self.note if self.note else ''})",
                 "", "[mission]", f'name = "{self.name}"', "",
                 "[controller]", f"T = {T_S}", f"horizon_s = {HORIZON_S}", f"control_horizon_s = {CONTROL_HORIZON_S}", ""]
        for x, y, r in self.posts:
            lines += ["[[obstacles]]", f"center = [{_f(x)}, {_f(y)}]", f"radius = {_f(r)}", ""]
        lines += ["[sim]", f"max_steps = {self.max_steps}", f"seed = {self.seed}", ""]
        width = len(str(self.n))
        off = self.offsets_xy
        for i in range(self.n):
            lines += ["[[agents]]", f'id = "a{i + 1:0{width}d}"',
                      f"start = [{_f(self.starts_xy[i, 0])}, {_f(self.starts_xy[i, 1])}, {_f(Z_M)}]",
                      f"offset = [{_f(off[i, 0])}, {_f(off[i, 1])}, 0.0]", ""]
        return "\n".join(lines)


def _f(v: float) -> str:
    """A coordinate rounded to 0.1 mm, written so TOML reads a float."""
    v = round(float(v), 4)
    if v == 0:
        v = 0.0  # no "-0.0"
    return repr(v)


# ---------------------------------------------------------------- the families' geometry

def _rot(theta: float) -> np.ndarray:
    import numpy as np

    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _ring_radius(n: int, chord_m: float) -> float:
    """Radius of a circle on which n evenly spaced points are chord_m apart."""
    return chord_m / (2.0 * math.sin(math.pi / n)) if n >= 2 else 0.0


def _scatter(rng: np.random.Generator, n: int) -> np.ndarray | None:
    import numpy as np

    side = max(2.0, math.sqrt(3.0 * n))
    pts: list[np.ndarray] = []
    for _ in range(n):
        for _try in range(2000):
            p = rng.uniform(-side / 2, side / 2, 2)
            if all(np.hypot(*(p - q)) >= START_GAP_M for q in pts):
                pts.append(p)
                break
        else:
            return None
    return np.array(pts)


def _grid(rng: np.random.Generator, n: int) -> tuple[np.ndarray, float]:
    import numpy as np

    cols = math.ceil(math.sqrt(n))
    s = float(rng.uniform(1.0, 1.5))
    pts = np.array([((k % cols) * s, (k // cols) * s) for k in range(n)], float)
    pts -= pts.mean(axis=0)
    return pts @ _rot(float(rng.uniform(0, 2 * math.pi))).T, s


def _scatter_ring(rng, n, D):
    import numpy as np

    starts = _scatter(rng, n)
    if starts is None:
        return None
    chord = float(rng.uniform(1.0, 1.5))
    R = _ring_radius(n, chord)
    phi = float(rng.uniform(0, 2 * math.pi))
    a = phi + 2 * math.pi * np.arange(n) / n
    slots = starts.mean(axis=0) + R * np.column_stack([np.cos(a), np.sin(a)])
    return starts, slots[rng.permutation(n)], (), f"ring radius {R:.3f} m, chord {chord:.3f} m"


def _row_gates(rng, n, D):
    import numpy as np

    n_a, n_b = (n + 1) // 2, n // 2
    s = float(rng.uniform(1.0, 1.5))
    a = float(rng.uniform(1.5, 3.0))
    b = a * n_a / n_b if n_b else a  # n_a a = n_b b: the centroid of the starts is on the posts' line
    xa = (np.arange(n_a) - (n_a - 1) / 2) * s
    xb = (np.arange(n_b) - (n_b - 1) / 2) * s + float(rng.uniform(-s / 2, s / 2))
    starts = np.vstack([np.column_stack([xa, np.full(n_a, -a)]), np.column_stack([xb, np.full(n_b, b)])])
    goals_a = np.column_stack([xa, np.full(n_a, a)])[rng.permutation(n_a)]
    goals_b = np.column_stack([xb, np.full(n_b, -b)])[rng.permutation(n_b)] if n_b else np.zeros((0, 2))
    goals = np.vstack([goals_a, goals_b])
    # the line of posts: from a gap beyond the leftmost agent to one beyond the rightmost
    lo, hi = float(starts[:, 0].min()) - 2.5, float(starts[:, 0].max()) + 2.5
    posts = []
    x = lo + float(rng.uniform(0, 1.0))
    while x <= hi:
        r = float(rng.uniform(0.1, 0.3))
        if posts:
            gap = float(rng.uniform(2 * D + 0.3, 2 * D + 0.8))
            x = posts[-1][0] + posts[-1][2] + gap + r
            if x > hi:
                break
        posts.append((x, 0.0, r))
    return starts, goals, tuple(posts), f"rows of {n_a} at y = {-a:.3f} and {n_b} at y = {b:.3f}, spacing {s:.3f} m"


def _circle_swap_post(rng, n, D):
    import numpy as np

    chord = float(rng.uniform(1.0, 1.5))
    R = max(2.5, _ring_radius(n, chord))
    phi = float(rng.uniform(0, 2 * math.pi))
    a = phi + 2 * math.pi * np.arange(n) / n
    starts = R * np.column_stack([np.cos(a), np.sin(a)])
    return starts, -starts, ((0.0, 0.0, 0.3),), f"circle radius {R:.3f} m"


def _grid_line(rng, n, D):
    import numpy as np

    starts, s = _grid(rng, n)
    sp = float(rng.uniform(0.8, 1.2))
    psi = float(rng.uniform(0, math.pi))
    t = (np.arange(n) - (n - 1) / 2) * sp
    slots = starts.mean(axis=0) + np.outer(t, [math.cos(psi), math.sin(psi)])
    return starts, slots[rng.permutation(n)], (), f"grid spacing {s:.3f} m, line spacing {sp:.3f} m"


def _v_shape(rng, n) -> tuple[np.ndarray, str]:
    import numpy as np

    half = math.radians(float(rng.uniform(30.0, 60.0)))
    sp = float(rng.uniform(0.8, 1.2))
    pts = [(0.0, 0.0)]
    for k in range(1, n):
        j = (k + 1) // 2  # 1, 1, 2, 2, ...: alternate arms
        side = 1.0 if k % 2 else -1.0
        pts.append((side * j * sp * math.sin(half), -j * sp * math.cos(half)))
    return np.array(pts), f"V half-opening {math.degrees(half):.1f} deg, spacing {sp:.3f} m"


def _wedge(rng, n) -> tuple[np.ndarray, str]:
    import numpy as np

    pitch = float(rng.uniform(0.95, 1.2))
    pts, row = [], 0
    while len(pts) < n:
        k = min(row + 1, n - len(pts))
        xs = (np.arange(k) - (k - 1) / 2) * pitch
        pts += [(x, -row * pitch * math.sqrt(3) / 2) for x in xs]
        row += 1
    return np.array(pts), f"wedge pitch {pitch:.3f} m"


def _grid_shape(rng, n, D):
    starts, s = _grid(rng, n)
    shape, note = (_v_shape if rng.random() < 0.5 else _wedge)(rng, n)
    shape = (shape - shape.mean(axis=0)) @ _rot(float(rng.uniform(0, 2 * math.pi))).T
    slots = starts.mean(axis=0) + shape
    return starts, slots[rng.permutation(n)], (), f"grid spacing {s:.3f} m, {note}"


_MAKERS = {"scatter-ring": _scatter_ring, "row-gates": _row_gates, "circle-swap-post": _circle_swap_post,
           "grid-line": _grid_line, "grid-shape": _grid_shape}


def check(sc: Scenario, D: float) -> str | None:
    """Why a draw is refused (None: it is fine): spacing of starts and goals, clearance to posts."""
    import numpy as np

    for what, pts, gap in (("starts", sc.starts_xy, START_GAP_M), ("goals", sc.goals_xy, GOAL_GAP_M)):
        if len(pts) >= 2:
            d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
            d[np.diag_indices(len(pts))] = np.inf
            if d.min() < gap - 1e-6:
                return f"{what} {d.min():.3f} m apart (< {gap} m)"
        for x, y, r in sc.posts:
            c = np.hypot(pts[:, 0] - x, pts[:, 1] - y).min()
            if c < D + r + POST_MARGIN_M - 1e-6:
                return f"{what} {c:.3f} m from the axis of the post at ({x:.2f}, {y:.2f}) (< D + r + {POST_MARGIN_M})"
    if not np.allclose(sc.goals_xy.mean(axis=0), sc.starts_xy.mean(axis=0), atol=1e-6):
        return "the goals' centroid is not the starts' centroid"
    return None


def _seed_sequence(family: str, n: int, seed: int, attempt: int) -> np.random.SeedSequence:
    import numpy as np

    return np.random.SeedSequence([zlib.crc32(family.encode()), n, seed, attempt])


def generate(family: str, n: int, seed: int, *, D: float | None = None) -> Scenario:
    """The scenario of (family, N, seed): the same every time. Draws again with the next
    sub-seed until :func:`check` passes (RuntimeError after MAX_ATTEMPTS)."""
    import numpy as np

    if family not in _MAKERS:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
    if not N_MIN <= n <= N_MAX:
        raise ValueError(f"N must be in {N_MIN}..{N_MAX}; got {n}")
    D = default_D() if D is None else D
    why = "no draw"
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng(_seed_sequence(family, n, seed, attempt))
        made = _MAKERS[family](rng, n, D)
        if made is None:
            why = "could not place the starts"
            continue
        starts, goals, posts, note = made
        # round as the file will, so that what is checked is what is written
        starts, goals = np.round(starts, 4), np.round(goals, 4)
        goals = goals - goals.mean(axis=0) + starts.mean(axis=0)
        sc = Scenario(family, n, seed, attempt, starts, goals, tuple(posts), note)
        why = check(sc, D)
        if why is None:
            return sc
    raise RuntimeError(f"{family} N={n} seed={seed}: no valid draw in {MAX_ATTEMPTS} sub-seeds (last: {why})")


def goals_of(mission) -> np.ndarray:
    """(N, 3) where a mission sends its agents: the centroid of the starts plus each
    offset relative to the offsets' centroid (the consensus keeps the first)."""
    import numpy as np

    starts = np.array([a.start_m for a in mission.agents], float)
    off = np.array([a.offset_m for a in mission.agents], float)
    return starts.mean(axis=0) + off - off.mean(axis=0)


def write_scenarios(families: Sequence[str], ns: Sequence[int], seeds: Sequence[int], out: Path,
                    *, echo=None) -> list[Path]:
    """Write every (family, N, seed) into ``out`` and read each back with the mission
    loader (a file it refuses is a bug here: RuntimeError). Returns the paths."""
    from agentd.config.mission import load_mission

    D = default_D()
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for fam in families:
        for n in ns:
            for s in seeds:
                sc = generate(fam, n, s, D=D)
                p = out / f"{sc.name}.toml"
                p.write_text(sc.toml())
                m = load_mission(p)
                if m.mpc.controller.T != T_S or len(m.agents) != n:
                    raise RuntimeError(f"{p}: read back wrong")
                paths.append(p)
                if echo:
                    echo(f"{p}  ({n} agents, {len(sc.posts)} posts, max_steps {sc.max_steps}, longest {sc.longest_m:.2f} m)")
    return paths


# ---------------------------------------------------------------- command line

def parse_families(text: str | None, flag: str = "--family") -> list[str]:
    from agentd.errors import UsageError

    if text is None or text.strip() in ("", "all"):
        return list(FAMILIES)
    out = []
    for f in (x.strip() for x in text.split(",")):
        if f not in FAMILIES:
            raise UsageError(f"{flag} {f!r}: unknown family; known: {', '.join(FAMILIES)}")
        if f not in out:
            out.append(f)
    return out


def parse_n_list(text: str, flag: str = "--n", lo: int = N_MIN, hi: int = N_MAX) -> list[int]:
    from agentd.errors import UsageError

    out = []
    for t in (x.strip() for x in str(text).split(",")):
        try:
            v = int(t)
        except ValueError:
            raise UsageError(f"{flag} {text!r}: expected integers separated by commas, like 4,8,12") from None
        if not lo <= v <= hi:
            raise UsageError(f"{flag} {v}: must be in {lo}..{hi}")
        if v not in out:
            out.append(v)
    return out


def check_out_dir(out: Path, flag: str = "--out") -> Path:
    from agentd.errors import UsageError

    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag} {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag} {out}: cannot create the directory ({e.strerror or e})") from None
    probe = out / ".write-test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"{flag} {out}: cannot write there ({e.strerror or e})") from None
    return out


def cmd_scenarios(args: argparse.Namespace) -> int:
    from agentd.errors import UsageError

    families = parse_families(args.family)
    ns = parse_n_list(args.n)
    if args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: must be >= 1")
    if args.first_seed < 0:
        raise UsageError(f"--first-seed {args.first_seed}: must be >= 0")
    out = check_out_dir(Path(args.out))
    write_scenarios(families, ns, range(args.first_seed, args.first_seed + args.seeds), out, echo=print)
    return 0


def _fill(p: argparse.ArgumentParser) -> None:
    p.add_argument("--family", default=None, metavar="F[,F...]",
                   help=f"families to write (default all): {', '.join(FAMILIES)}")
    p.add_argument("--n", default="4,8,12", metavar="N[,N...]", help=f"numbers of agents, {N_MIN}..{N_MAX} (default 4,8,12)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per family and N (default 1)")
    p.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0): seeds first .. first + seeds - 1")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for <family>-n<N>-s<seed>.toml (created if missing)")
    p.set_defaults(func=cmd_scenarios)


def add_parser(sub) -> argparse.ArgumentParser:
    """Register `agentd scenarios` on the sub-parsers of :func:`agentd.cli.build_parser`."""
    p = sub.add_parser("scenarios", help="write seeded mission files of generated families (scatter-ring, row-gates, ...)")
    _fill(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from agentd.errors import UsageError

    p = argparse.ArgumentParser(prog="python -m sim.batch.scenarios", description=__doc__.split("\n\n")[0])
    _fill(p)
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as e:
        print(f"sim.batch.scenarios: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 1


if __name__ == "__main__":
    sys.exit(main())
