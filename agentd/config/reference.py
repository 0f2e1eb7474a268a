"""The key reference of the configuration files, made from their declarations, for the docs."""

from __future__ import annotations

import re
from typing import Any

import tomli_w

from agentd.config.machine import machine_file_class
from agentd.config.mission import MissionFile
from agentd.control.keys import entries

__all__ = ["reference_markdown"]


def reference_markdown(kind: str) -> str:
    """The key reference of ``"mission"`` or ``"machine"`` files as Markdown: one table per
    TOML table (key, type, unit, default, bounds, meaning)."""
    if kind not in ("mission", "machine"):
        raise ValueError(f"kind must be 'mission' or 'machine', not {kind!r}")
    root = MissionFile if kind == "mission" else machine_file_class()
    out: list[str] = []

    def cell(v: Any) -> str:
        return str(v).replace("|", "\\|").replace("\n", " ")

    def literal(v: Any) -> str:
        return "[" + ", ".join(literal(c) for c in v) + "]" if isinstance(v, (list, tuple)) else tomli_w.dumps({"v": v})[4:].strip()

    def walk(cls: type, path: str, array: bool) -> None:
        es = [e for e in entries(cls) if not e.extra("internal")]
        keys = [e for e in es if e.table is None]
        if keys:
            title = "Top level" if not path else f"`[[{path}]]`" if array else f"`[{path}]`"
            doc = re.sub(r"^(Table )?``\[.*?\]``( / ``\[.*?\]``)?( of a mission)?[:;] ", "", " ".join((cls.__doc__ or "").split("\n\n")[0].split()))
            doc = (doc[:1].upper() + doc[1:]).replace("``", "`")
            out.extend(["", f"### {title}", "", *([doc, ""] if doc else []),
                        "| key | type | unit | default | bounds | meaning |", "| --- | --- | --- | --- | --- | --- |"])
            for e in keys:
                d = None if e.info.is_required() else e.info.get_default(call_default_factory=True)
                default = "required" if e.extra("required") or e.info.is_required() else "unset" if d is None else f"`{literal(d)}`"
                out.append("| " + " | ".join(cell(c) for c in (f"`{e.key}`", e.kind.name if e.kind else "", e.extra("unit"),
                                                                 default, e.bounds, e.doc)) + " |")
        for e in es:
            if e.table is not None:
                walk(e.table, f"{path}.{e.key}" if path else e.key, e.array)

    walk(root, "", False)
    return "\n".join(out).lstrip("\n") + "\n"
