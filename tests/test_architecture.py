"""The import graph draws the architecture: imports run one way.

Every ``import`` and ``from ... import`` of the project's modules is read from the source
(module level and inside functions alike: a lazy import is an arrow too), and the graph
they make is checked against the layers below, lowest first. A module may import from its
own group and from any group of a lower layer; nothing else. Within one layer the groups
are independent of each other.

- ``agentd.control`` is pure math, and ``agentd.errors`` the user-error type;
- ``agentd.config`` (mission, machine and fault files) and ``sim.plants`` (plant models);
- ``agentd.agent``: what the daemon and the batch simulator share;
- ``agentd.bus``: the wire, the transport and the fleet bus;
- ``drivers``: one module per output driver (the simulated-plant drivers use ``sim.plants``);
- ``agentd.runtime``: the daemon that flies on a drone;
- ``sim.emulators`` and ``sim.batch``: above the runtime, never below it;
- ``agentd.tools``, and ``agentd.cli`` on top of everything.

So the runtime never imports the simulator's emulators or batch simulator, nor the tools;
and it reaches ``sim.plants`` only through a simulated-plant driver module that the
machine file names (drivers are loaded by name, not imported by the daemon).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agentd", "drivers", "sim")

#: lowest first; each entry is one layer, a tuple of independent groups
LAYERS: list[tuple[str, ...]] = [
    ("agentd.errors", "agentd.control"),
    ("agentd.config", "sim.plants"),
    ("agentd.agent",),
    ("agentd.bus",),
    ("drivers",),
    ("agentd.runtime",),
    ("sim.emulators", "sim.batch"),
    ("agentd.tools",),
    ("agentd.cli",),
]
#: the package markers themselves (their __init__ files import nothing of the project)
ROOTS = {"agentd", "drivers", "sim"}


def modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            parts = p.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = p
    return out


def imports_of(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports, resolved to the longest known module name."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def graph(root: Path = ROOT) -> dict[str, set[str]]:
    known = modules(root)
    return {m: imports_of(m, p, known) for m, p in known.items()}


def group_of(module: str) -> tuple[int, str] | None:
    """(layer index, group) of a module; None for the bare package markers."""
    best = None
    for i, layer in enumerate(LAYERS):
        for g in layer:
            if (module == g or module.startswith(g + ".")) and (best is None or len(g) > len(best[1])):
                best = (i, g)
    return best


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def wrong_arrows(g: dict[str, set[str]]) -> list[str]:
    bad = []
    for m, targets in sorted(g.items()):
        src = group_of(m)
        if src is None:
            if targets:
                bad.append(f"{m} (a package marker) imports {sorted(targets)}")
            continue
        for t in sorted(targets):
            dst = group_of(t)
            if dst is None or dst[1] == src[1]:
                continue
            if dst[0] >= src[0]:
                bad.append(f"{m} [{src[1]}] -> {t} [{dst[1]}]")
    return bad


# --------------------------------------------------------------------------- the checks


def test_every_module_has_a_place():
    homeless = [m for m in modules() if m not in ROOTS and group_of(m) is None]
    assert not homeless, f"modules in no layer of LAYERS: {homeless}"


def test_the_import_graph_has_no_cycle():
    found = cycles(graph())
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_imports_run_one_way():
    bad = wrong_arrows(graph())
    assert not bad, "imports against the layers (lower layers must not import higher ones):\n" + "\n".join(bad)


def test_the_runtime_never_imports_the_simulator_or_the_tools():
    g = graph()
    runtime = [m for m in g if group_of(m) and group_of(m)[1] in ("agentd.runtime", "agentd.bus", "agentd.agent")]
    assert "agentd.runtime.daemon" in runtime
    bad = [(m, t) for m in runtime for t in g[m] if t.startswith(("sim", "agentd.tools", "agentd.cli"))]
    assert not bad, f"runtime modules importing the simulator or the tools: {bad}"


# --------------------------------------------------------------------------- the checker can fail


def _tree(tmp: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for pkg in PACKAGES:
        (tmp / pkg).mkdir(exist_ok=True)
        (tmp / pkg / "__init__.py").touch()
    return tmp


def test_the_checker_finds_a_cycle_through_a_lazy_import(tmp_path):
    root = _tree(tmp_path, {
        "sim/plants/__init__.py": "",
        "sim/plants/a.py": "from sim.plants import b\n",
        "sim/plants/b.py": "def f():\n    from sim.plants.a import x\n",
    })
    assert cycles(graph(root)) == [["sim.plants.a", "sim.plants.b"]]


@pytest.mark.parametrize("src, dst, line", [
    ("agentd/runtime/daemon.py", "sim.batch.trial", "from sim.batch.trial import run_trial\n"),
    ("agentd/bus/wire.py", "agentd.tools.launch", "import agentd.tools.launch\n"),
    ("agentd/control/mpc.py", "agentd.config.mission", "from agentd.config.mission import Mission\n"),
    ("sim/batch/trial.py", "sim.emulators.px4", "from sim.emulators import px4\n"),
])
def test_the_checker_finds_an_arrow_the_wrong_way(tmp_path, src, dst, line):
    files = {src: line, dst.replace(".", "/") + ".py": ""}
    for f in list(files):
        parts = Path(f).parts
        for k in range(1, len(parts) - 1):
            files.setdefault(str(Path(*parts[: k + 1]) / "__init__.py"), "")
    bad = wrong_arrows(graph(_tree(tmp_path, files)))
    assert len(bad) == 1 and dst in bad[0], bad


def test_importing_the_project_changes_no_environment():
    """No side effect at import time: importing every module of the project leaves the
    process environment as it was (the MAVLink driver used to set MAVLINK20). Third-party
    libraries are imported before the baseline is taken: what they do is theirs."""
    import subprocess
    import sys

    names = sorted(m for m in modules() if not m.endswith("__main__"))
    # pymavlink's own import sets MAVLINK_DIALECT (not ours to change): loaded before the baseline
    code = ("import os, importlib, json, sys\nimport pymavlink.mavutil\nbefore = dict(os.environ)\n"
            f"for n in {names!r}:\n"
            "    try:\n        importlib.import_module(n)\n"
            "    except ImportError as e:\n        print('skip', n, e, file=sys.stderr)\n"
            "changed = {k: os.environ.get(k) for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)}\n"
            "print(json.dumps(changed))\n")
    env = {k: v for k, v in __import__("os").environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "{}", f"environment changed on import: {out.stdout}"
