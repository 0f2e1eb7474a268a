"""The key reference of the configuration files, made from their declarations, for the docs."""

from __future__ import annotations

import re
from typing import Any

import tomli_w

from agentd.config.machine import machine_file_class
from agentd.config.mission import MissionFile
from agentd.control.keys import entries

__all__ = ["MARKER", "expand_markers", "key_tables", "reference_markdown"]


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
                if e.extra("unless"):
                    default += f" (or `{e.extra('unless')}`)"
                out.append("| " + " | ".join(cell(c) for c in (f"`{e.key}`", e.kind.name if e.kind else "", e.extra("unit"),
                                                                 default, e.bounds, e.doc)) + " |")
        for e in es:
            if e.table is not None:
                walk(e.table, f"{path}.{e.key}" if path else e.key, e.array)

    walk(root, "", False)
    return "\n".join(out).lstrip("\n") + "\n"


_HEADING = re.compile(r"^### (?:Top level|`\[\[?([\w.]+)\]\]?`)$", re.M)


def key_tables(kind: str) -> dict[str, str]:
    """The key table (Markdown, header and rows) of each TOML table of ``kind`` files, by
    its dotted path ("" for the top level, "obstacles" for ``[[obstacles]]``)."""
    text = reference_markdown(kind)
    marks = list(_HEADING.finditer(text))
    out = {}
    for m, nxt in zip(marks, marks[1:] + [None]):
        block = text[m.end(): nxt.start() if nxt else len(text)]
        out[m.group(1) or ""] = block[block.index("| key |"):].strip() + "\n"
    return out


MARKER = re.compile(r"^<!-- keys: ([\w.]*) -->$", re.M)


def expand_markers(kind: str, page: str) -> str:
    """``page`` with each ``<!-- keys: TABLE -->`` line replaced by that table's key table
    (a docs hook does this at build time: the tables come from the declarations alone).
    An unknown table raises ValueError naming it."""
    tables = key_tables(kind)

    def table(m: re.Match) -> str:
        if m.group(1) not in tables:
            raise ValueError(f"<!-- keys: {m.group(1)} -->: no such table in {kind} files; known: {', '.join(sorted(tables))}")
        return tables[m.group(1)].rstrip("\n")

    return MARKER.sub(table, page)
