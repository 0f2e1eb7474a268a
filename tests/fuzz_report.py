"""Fuzz every decoder and loader outside pytest and print a Markdown table of the outcomes.

    python tests/fuzz_report.py --examples 5000

Runs the targets of ``tests/fuzzlib.py`` (the same inputs and checks as
``tests/test_fuzz.py``) with hypothesis, ``--examples`` inputs per target, and counts per
target: inputs generated, accepted, rejected cleanly (by the documented error type),
rejections that do not say where (the documented type, but no field, key or file named),
and crashes (any other exception, or a broken invariant), each printed with its input.
Exits 1 if anything was not clean. ``--only WORD`` runs the targets whose name contains
WORD; ``--random`` draws new inputs instead of the reproducible default.
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402

import fuzzlib as fz  # noqa: E402


class Tally:
    def __init__(self) -> None:
        self.inputs = 0
        self.accepted = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self.unclear: list[tuple[str, str]] = []
        self.crashes: list[tuple[str, str]] = []
        self.slowest_s = 0.0


def run_target(target: fz.Target, examples: int, workdir: Path, derandomize: bool) -> Tally:
    t = Tally()

    @settings(max_examples=examples, derandomize=derandomize, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(target.strategy)
    def one(case):
        t.inputs += 1
        start = time.perf_counter()
        try:
            label = target.check(case, workdir)
        except fz.Unclear as e:
            t.unclear.append((str(e)[:400], fz._short(case)))
        except Exception as e:  # noqa: BLE001 - a crash is what we count
            where = traceback.extract_tb(e.__traceback__)[-1]
            t.crashes.append((f"{type(e).__name__}: {str(e)[:300]} (at {Path(where.filename).name}:{where.lineno})",
                              fz._short(case)))
        else:
            if label is None:
                t.accepted += 1
            else:
                t.rejected[label] += 1
        finally:
            t.slowest_s = max(t.slowest_s, time.perf_counter() - start)

    one()
    return t


def _n(x: int) -> str:
    return f"{x:,}"


def table(rows: list[tuple[fz.Target, Tally]]) -> str:
    out = ["| target | inputs | accepted | rejected cleanly | no location | crashes | slowest input |",
           "|---|---|---|---|---|---|---|"]
    for target, t in rows:
        rej = ", ".join(f"{_n(n)} {label}" for label, n in t.rejected.most_common()) or "0"
        out.append(f"| {target.name} | {_n(t.inputs)} | {_n(t.accepted)} | {rej} | {_n(len(t.unclear))} | "
                   f"{_n(len(t.crashes))} | {t.slowest_s * 1e3:.0f} ms |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=1000, help="inputs per target (default 1000)")
    ap.add_argument("--only", action="append", default=[], help="run only the targets whose name contains this")
    ap.add_argument("--random", action="store_true", help="new random inputs instead of the reproducible ones")
    args = ap.parse_args(argv)
    targets = [t for t in fz.TARGETS if not args.only or any(w in t.name for w in args.only)]
    rows = []
    start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="fuzz-") as tmp:
        workdir = fz.prepare_workdir(Path(tmp))
        try:
            for target in targets:
                t0 = time.monotonic()
                t = run_target(target, args.examples, workdir, not args.random)
                print(f"{target.name}: {t.inputs} inputs in {time.monotonic() - t0:.1f} s", file=sys.stderr)
                rows.append((target, t))
        finally:
            fz.close()
    print(table(rows))
    print(f"\n{sum(t.inputs for _, t in rows):,} inputs in {time.monotonic() - start:.0f} s")
    bad = False
    for target, t in rows:
        for kind, items in (("no location", t.unclear), ("crash", t.crashes)):
            seen: set[str] = set()
            for what, case in items:
                bad = True
                if what[:80] in seen:  # one example per distinct problem
                    continue
                seen.add(what[:80])
                print(f"\n{kind} in {target.name}: {what}\n    input: {case}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
