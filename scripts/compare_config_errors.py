"""Compare the configuration errors of two checkouts on the same bad files.

Writes mutated copies of a mission file and of a machine file (each key deleted,
misspelt, given as a string, a negative number, an array, a boolean, a fraction), loads
each with the loaders of checkout A and of checkout B (each in its own interpreter, with
that checkout first on the path) and prints every pair of messages that differ, with the
count of identical ones and of those that name another key. Used to check that the typed
schema (issue 16) words no error worse than the hand-written loaders before it:

    python scripts/compare_config_errors.py OLD_CHECKOUT .

The loaders are looked up under both layouts (``agentd.mission`` before the packages,
``agentd.config.mission`` after).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

MUTATIONS = {
    "del": None,
    "typo": "{k}x = {v}",
    "str": '{k} = "{v}"',
    "neg": "{k} = -7",
    "arr": "{k} = [1, 2]",
    "bool": "{k} = true",
    "frac": "{k} = 1.5",
}

MACHINE = '''mission = "mission.toml"
[agent]
id = "a1"
[driver]
name = "kinematic"
[driver.kinematic]
tau_s = 0.1
command_timeout_s = 0.5
[driver.mavlink]
url = "udp://127.0.0.1:14540"
sysid = 1
setpoint_rate_hz = 20.0
[driver.bebop]
host = "127.0.0.1"
pcmd_rate_hz = 20.0
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:7451"]
connect = []
lease_s = 3.0
[daemon]
start = "command"
stale_limit_ticks = 5
stale_policy = "hold"
lost_policy = "obstacle"
tick_offset_s = 0.0
solve_budget = 0.5
[log]
level = "info"
'''

LOADER = r'''
import glob, json, os, sys
try:
    from agentd.config.mission import load_mission
    from agentd.config.machine import load_machine
except ImportError:
    from agentd.mission import load_mission
    from agentd.machine import load_machine
out = {}
for f in sorted(glob.glob(os.path.join(sys.argv[1], "*.toml"))):
    name = os.path.basename(f)
    if name == "mission.toml":
        continue
    try:
        (load_machine if name.startswith("machine-") else load_mission)(f)
        out[name] = ["", "accepted"]
    except Exception as e:  # noqa: BLE001 - a crash is a finding too
        out[name] = [getattr(e, "key", "?"), getattr(e, "message", f"{type(e).__name__}: {e}")]
json.dump(out, sys.stdout)
'''


def mutants(text: str, prefix: str):
    """(file name, text) of each mutation of each ``key = value`` line of ``text``."""
    lines = text.splitlines()
    n = 0
    for i, line in enumerate(lines):
        m = re.match(r"^(\w+) = ([^#]*)", line)
        if not m:
            continue
        k, v = m.group(1), m.group(2).strip()
        for what, pattern in MUTATIONS.items():
            if what == "str" and v.startswith('"'):
                pattern = "{k} = 3"
            out = list(lines)
            if pattern is None:
                del out[i]
            else:
                out[i] = pattern.format(k=k, v=v)
            yield f"{prefix}{n:03d}-{k}-{what}.toml", "\n".join(out) + "\n"
            n += 1


def load_all(checkout: Path, folder: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout.resolve())}
    run = subprocess.run([sys.executable, "-c", LOADER, str(folder)], capture_output=True, text=True, env=env,
                         cwd=folder, timeout=600)
    if run.returncode:
        raise SystemExit(f"{checkout}: the loaders failed:\n{run.stderr[-2000:]}")
    return json.loads(run.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path, help="checkout A (the code before)")
    ap.add_argument("b", type=Path, help="checkout B (the code after)")
    ap.add_argument("--mission", type=Path, default=Path("deploy/missions/formation-4-post.toml"),
                    help="the mission file to mutate (relative to B); keys that A does not know are dropped")
    args = ap.parse_args()
    base = (args.b / args.mission).read_text()
    # keys an older checkout may not know: drop them from the base so that its base loads
    base = "\n".join(line for line in base.splitlines() if not line.startswith(("smoothing_s", "hard_steps")))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "mission.toml").write_text(base)
        for name, text in [*mutants(base, "mission-"), *mutants(MACHINE, "machine-")]:
            (folder / name).write_text(text)
        a, b = load_all(args.a, folder), load_all(args.b, folder)
    same = sum(a[k] == b[k] for k in a)
    other_key = [k for k in a if a[k][0] != b[k][0]]
    for k in sorted(k for k in a if a[k] != b[k]):
        print(f"{k}\n  A {a[k][0]}: {a[k][1]}\n  B {b[k][0]}: {b[k][1]}")
    print(f"\n{len(a)} files: {same} identical messages, {len(a) - same} differ, {len(other_key)} name another key"
          + (f" ({', '.join(other_key[:8])})" if other_key else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
