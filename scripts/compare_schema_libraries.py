"""Which validation library for the configuration files: pydantic v2 or msgspec?

Run with both installed (``pip install pydantic msgspec``)::

    python scripts/compare_schema_libraries.py

Two measurements, printed as a report:

(a) the error each library gives for typical user mistakes in a mission's ``[controller]``
    and ``[[agents]]`` tables (wrong type, out of bounds, unknown key, missing key, wrong
    vector length, bad choice, an integral float for an integer, a bool for an integer,
    infinity), with what our loader needs to word its own message: the key's location, the
    kind of mistake, the bound, the value found;
(b) time: importing the library (a fresh interpreter), building the schema of the shipped
    files, and validating each shipped mission (``deploy/missions/*.toml``) and machine file
    (``deploy/machines/**/*.toml``), the median of many runs, next to parsing its TOML.

The schema for (b) is made from each file's own tables (every key typed after its value,
numbers finite), the same declarations for both libraries, so the figures compare the
libraries and not two hand-written schemas.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import pydantic
from pydantic import BaseModel, ConfigDict, Field, Strict

ROOT = Path(__file__).resolve().parents[1]
PF = Annotated[float, Strict(), Field(allow_inf_nan=False)]
PI = Annotated[int, Strict()]
PB = Annotated[bool, Strict()]
PS = Annotated[str, Strict()]


# --------------------------------------------------------------------------- (a) error texts


class PController(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    T: Annotated[PF, Field(gt=0)]
    Hp: Annotated[PI, Field(ge=1)] = 15
    architecture: Literal["decentralized", "distributed"] = "distributed"
    u_max: tuple[PF, PF, PF] = (1.0, 1.0, 1.0)


class PAgent(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    id: PS
    start: tuple[PF, PF, PF]


class PMission(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    controller: PController
    agents: tuple[PAgent, ...]


class MController(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    T: Annotated[float, msgspec.Meta(gt=0)]
    Hp: Annotated[int, msgspec.Meta(ge=1)] = 15
    architecture: Literal["decentralized", "distributed"] = "distributed"
    u_max: tuple[float, float, float] = (1.0, 1.0, 1.0)


class MAgent(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    id: str
    start: tuple[float, float, float]


class MMission(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    controller: MController
    agents: tuple[MAgent, ...]


AGENT = {"id": "a1", "start": [0.0, 0.0, 1.0]}
MISTAKES = [
    ("wrong type (string for a number)", {"T": "0.01"}, [AGENT]),
    ("out of bounds (T = -0.01)", {"T": -0.01}, [AGENT]),
    ("unknown key (Hpp)", {"T": 0.01, "Hpp": 3}, [AGENT]),
    ("missing required key (agents[0].start)", {"T": 0.01}, [{"id": "a1"}]),
    ("wrong vector length (u_max of 2)", {"T": 0.01, "u_max": [1.0, 2.0]}, [AGENT]),
    ("bad choice (distribted)", {"T": 0.01, "architecture": "distribted"}, [AGENT]),
    ("integral float for an integer (Hp = 15.0)", {"T": 0.01, "Hp": 15.0}, [AGENT]),
    ("bool for an integer (Hp = true)", {"T": 0.01, "Hp": True}, [AGENT]),
    ("infinity (T = inf)", {"T": float("inf")}, [AGENT]),
    ("string in a vector (start[1])", {"T": 0.01}, [{"id": "a1", "start": [0.0, "a", 1.0]}]),
]


def pydantic_error(doc: dict) -> str:
    try:
        PMission.model_validate(doc)
    except pydantic.ValidationError as e:
        err = e.errors(include_url=False)[0]
        return f"{err['msg']!r}  [type={err['type']}, loc={err['loc']}, input={err['input']!r}, ctx={err.get('ctx')}]"
    return "accepted"


def msgspec_error(doc: dict) -> str:
    try:
        msgspec.convert(doc, MMission, strict=True)
    except msgspec.ValidationError as e:
        return f"{str(e)!r}  [one string; the value and the kind are not given apart]"
    return "accepted (!)"


# --------------------------------------------------------------------------- (b) timing


def _ptype(v: Any) -> Any:
    if isinstance(v, bool):
        return PB
    if isinstance(v, int):
        return PI
    if isinstance(v, float):
        return PF
    if isinstance(v, str):
        return PS
    if isinstance(v, list):
        return tuple[_ptype(v[0]) if v else PS, ...]
    raise TypeError(v)


def _mtype(v: Any) -> Any:
    if isinstance(v, list):
        return tuple[_mtype(v[0]) if v else str, ...]
    return type(v)


def _merged(items: list[dict]) -> dict:
    """One table with every key of the entries of an array of tables."""
    out: dict = {}
    for item in items:
        out.update({k: v for k, v in item.items() if k not in out})
    return out


def pydantic_schema(doc: dict, name: str = "Root") -> type:
    fields: dict[str, Any] = {}
    for k, v in doc.items():
        if isinstance(v, dict):
            fields[k] = (pydantic_schema(v, f"{name}_{k}"), ...)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            fields[k] = (tuple[pydantic_schema(_merged(v), f"{name}_{k}"), ...], ...)
        else:
            fields[k] = (_ptype(v), v)
    return pydantic.create_model(name, __config__=ConfigDict(extra="forbid", frozen=True), **fields)


def msgspec_schema(doc: dict, name: str = "Root") -> type:
    fields: list[tuple] = []
    for k, v in doc.items():
        if isinstance(v, dict):
            fields.append((k, msgspec_schema(v, f"{name}_{k}")))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            fields.append((k, tuple[msgspec_schema(_merged(v), f"{name}_{k}"), ...]))
        else:
            fields.append((k, _mtype(v), msgspec.field(default_factory=lambda v=v: v)))
    fields.sort(key=len)  # required fields before those with defaults
    return msgspec.defstruct(name, fields, forbid_unknown_fields=True, frozen=True)


def median_us(fn, n: int) -> float:
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(runs)


def import_ms(module: str) -> float:
    code = f"import time; t = time.perf_counter(); import {module}; print((time.perf_counter() - t) * 1e3)"
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout) for _ in range(5)]
    return statistics.median(runs)


def main() -> None:
    print(f"pydantic {pydantic.VERSION}, msgspec {msgspec.__version__}, Python {sys.version.split()[0]}\n")
    print("(a) errors for typical mistakes\n")
    for what, controller, agents in MISTAKES:
        doc = {"controller": controller, "agents": agents}
        print(f"- {what}\n    pydantic: {pydantic_error(doc)}\n    msgspec:  {msgspec_error(doc)}")
    print("\n(b) time\n")
    print(f"import: pydantic {import_ms('pydantic'):.1f} ms, msgspec {import_ms('msgspec'):.1f} ms (median of 5 fresh interpreters)")
    files = sorted((ROOT / "deploy" / "missions").glob("*.toml")) + sorted((ROOT / "deploy" / "machines").rglob("*.toml"))
    build_p = build_m = 0.0
    print(f"\n{'file':44} {'TOML':>8} {'pydantic':>9} {'msgspec':>8}  (us per validation, median)")
    for path in files:
        text = path.read_text()
        doc = tomllib.loads(text)
        t = time.perf_counter()
        P = pydantic_schema(doc)
        build_p += time.perf_counter() - t
        t = time.perf_counter()
        M = msgspec_schema(doc)
        build_m += time.perf_counter() - t
        n = max(20, 20000 // (len(text) // 50 + 1))
        toml_us = median_us(lambda: tomllib.loads(text), n)
        p_us = median_us(lambda: P.model_validate(doc), n)
        m_us = median_us(lambda: msgspec.convert(doc, M, strict=True), n)
        print(f"{path.relative_to(ROOT).as_posix():44} {toml_us:8.1f} {p_us:9.1f} {m_us:8.1f}")
    print(f"\nschema build, all {len(files)} files: pydantic {build_p * 1e3:.1f} ms, msgspec {build_m * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
