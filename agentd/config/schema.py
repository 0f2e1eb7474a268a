"""One strict loader behind every configuration file (missions and machine files).

A file is declared by a class whose fields are its tables (settings classes of
:mod:`agentd.control.keys`: each key once, with type, unit, default, bounds and meaning).
From that declaration come, here: reading the TOML (:func:`read_toml`), checking it
(:func:`validate`: pydantic, its first error worded as ``<file>: <key>: <expected, found>``),
the ``--set KEY=VALUE`` overrides (:func:`apply_overrides`), the resolved JSON
(:func:`to_dict`), the list of keys (:func:`known_keys`) and TOML text for the machine files
written by the tools (:func:`toml_text`); the reference tables of the docs are made by
:func:`agentd.config.reference.reference_markdown`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from typing import Annotated, Any

import tomli_w
from pydantic import AfterValidator, Strict, ValidationError, ValidationInfo

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from agentd.control.keys import UNKNOWN_KEY_ERRORS, Kind, dotted, entries, found, problem, show, suggest, unknown

__all__ = ["ConfigError", "Name", "Path", "apply_overrides", "known_keys", "read_toml", "to_dict", "toml_text", "validate"]

#: Agent ids and fleet names become Zenoh key chunks (``dmpc/<fleet>/agent/<id>/state``).
NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")  # use with fullmatch: "$" would let a trailing newline in
NAME_RULE = "1 to 64 characters out of letters, digits, '_', '-', '.', not starting with '-' or '.'"


def is_valid_name(name: object) -> bool:
    """Whether ``name`` may be an agent id or fleet name (it becomes a Zenoh key chunk)."""
    return isinstance(name, str) and NAME_RE.fullmatch(name) is not None


def _name(v: str) -> str:
    if not is_valid_name(v):
        raise ValueError(f"expected {NAME_RULE}, found {show(v)}")
    return v


def resolve(v: str, info: ValidationInfo) -> str:
    """A path; relative to ``context["base_dir"]`` (the file's directory) when validated with one."""
    if "\0" in v:
        raise ValueError("expected a path, found a string with a NUL character")
    base = (info.context or {}).get("base_dir")
    return os.path.abspath(os.path.join(base, os.path.expanduser(v))) if base and v else v


Name = Annotated[str, Strict(), AfterValidator(_name), Kind("name", "a string")]
Path = Annotated[str, Strict(), AfterValidator(resolve), Kind("path", "a path string")]


class ConfigError(ValueError):
    """A configuration file (or an override) is wrong: ``str()`` is ``"<file>: <key>: <what
    was expected, what was found>"``; ``key`` is the dotted key inside the file or ``""`` for
    the file as a whole (missing, not TOML)."""

    EXAMPLE = "table.key=value"  #: an override, for the errors of malformed ones

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = str(source), str(key), str(message)
        super().__init__(str(self))

    def __str__(self) -> str:
        return ": ".join(p for p in (self.source, self.key, self.message) if p)

    def __reduce__(self):  # picklable (worker processes of the Monte Carlo runner)
        return (type(self), (self.source, self.key, self.message))


def read_toml(path: Any, error: type[ConfigError], what: str) -> dict:
    """The TOML document of the ``what`` file at ``path`` ("mission file", "machine file")."""
    src = os.fspath(path) if isinstance(path, os.PathLike) else str(path)
    try:
        with open(src, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise error(src, "", f"no such {what}") from None
    except IsADirectoryError:
        raise error(src, "", f"is a directory, not a {what}") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL in the path
        raise error(src, "", f"cannot read the {what}: {getattr(e, 'strerror', None) or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(src, "", f"not UTF-8 text (byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.match(r"^(.*) \(at line (\d+), column (\d+)\)$", str(e), re.S)
        if m:
            raise error(src, "", f"TOML syntax error at line {m.group(2)}, column {m.group(3)}: {m.group(1)}") from None
        m = re.match(r"^(.*) \(at end of document\)$", str(e), re.S)
        at = f" at the end of the file (line {text.count(chr(10)) + 1})" if m else ""
        raise error(src, "", f"TOML syntax error{at}: {m.group(1) if m else e}") from None
    except RecursionError:
        raise error(src, "", "TOML nested too deeply") from None
    except ValueError as e:  # tomllib lets int()'s limit through: an integer of more than 4300 digits
        raise error(src, "", f"not readable TOML: TOML value out of range: {str(e).split(';')[0]}") from None


def _required(cls: type, data: Any, path: list, hints: Any) -> tuple[list, str] | None:
    """The first key that a file must give but ``data`` lacks, or an internal key it gives: (path, message)."""
    if not isinstance(data, Mapping):
        return None
    for e in entries(cls):
        if e.extra("internal") and e.key in data:
            return [*path, e.key], unknown(cls, e.key, data[e.key], hints())
        alt = e.extra("unless")
        if alt and e.key in data and alt in data:
            return [*path, e.key], f"give either {e.key} or {alt}, not both"
        if e.extra("required") and e.key not in data and not (alt and alt in data):
            return [*path, e.key], f"required key is missing; expected {e.kind.expect}" + (f" (or {alt})" if alt else "")
        sub = data.get(e.key)
        for i, item in (enumerate(sub) if isinstance(sub, list) else ()) if e.array else [(None, sub)] if e.table else ():
            hit = _required(e.table, item, [*path, e.key] + ([] if i is None else [i]), hints)
            if hit:
                return hit
    return None


def validate(cls: type, data: Any, source: str, error: type[ConfigError], *, context: dict | None = None, root: Any = None) -> Any:
    """``data`` (a TOML document) checked and built as ``cls``; the first problem is an ``error``
    naming the file and the key. ``root()``: the file's full class, for the hints of an unknown
    key (default ``cls``)."""
    if not isinstance(data, Mapping):
        raise error(source, "", f"expected a table of tables, {found(data)}")
    hints = root or (lambda: cls)
    try:
        try:
            built, failed = cls.__pydantic_validator__.validate_python(data, context=context), None
        except ValidationError as e:
            built, failed = None, e
        # an unknown key first: a misspelt required key is the typo, not a missing key
        if failed is not None and any(x["type"] in UNKNOWN_KEY_ERRORS for x in failed.errors(include_url=False)):
            raise error(source, *problem(hints(), data, failed))
        hit = _required(cls, data, [], hints)
        if hit:
            raise error(source, dotted(hit[0]), hit[1])
        if failed is not None:
            raise error(source, *problem(cls, data, failed))
        return built
    except RecursionError:
        raise error(source, "", "data nested too deeply") from None


# --------------------------------------------------------------------------- overrides


def parse_value(text: str) -> Any:
    """A TOML value (``5``, ``1e-3``, ``true``, ``[1, 2, 3]``, ``"s"``), else the bare string."""
    try:
        parsed = tomllib.loads("v = " + text)
    except (ValueError, RecursionError):  # TOMLDecodeError, int()'s digit limit, deep nesting
        return text
    return parsed["v"] if set(parsed) == {"v"} else text


def _override_path(root: type, key: str, ov: str, source: str, error: type[ConfigError]) -> list:
    parts = [p.strip() for p in re.sub(r"\[\s*(\d+)\s*\]", r".\1", key).split(".")]
    if not key or any(not p for p in parts):
        raise error(source, key, f"override {ov!r}: expected dotted.key=value (like {error.EXAMPLE})")
    cls, path, i = root, [], 0
    while i < len(parts):
        p, here = parts[i], dotted(path)
        e = next((x for x in entries(cls) if x.key == p and not x.extra("internal")), None) if cls is not None else None
        if cls is None:
            raise error(source, key, f"override {ov!r}: {here} is a value, not a table")
        if e is None:
            allowed = [x.key for x in entries(cls) if not x.extra("internal")]
            where = f"[{dotted([x for x in path if isinstance(x, str)])}]" if path else "the top level"
            raise error(source, key, f"override {ov!r}: unknown key {p!r} in {where}{suggest(p, allowed)} (known: {', '.join(allowed)})")
        path.append(p)
        cls = e.table
        if e.array and i + 1 < len(parts):
            i += 1
            if not parts[i].isdigit():
                rest = parts[i:] if any(x.key == parts[i] for x in entries(e.table)) else parts[i + 1:] or [entries(e.table)[0].key]
                raise error(source, key, f"override {ov!r}: {dotted(path)} is an array of tables; address an entry by its index, "
                                         f"like {'.'.join(str(x) for x in path)}.0.{'.'.join(rest)}")
            path.append(int(parts[i]))
        elif e.array:
            cls = None
        i += 1
    return path


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str] | str, source: str, root: type,
                    error: type[ConfigError]) -> dict:
    """``dotted.key=value`` overrides applied to a copy of a raw document of class ``root``.

    Tables that are missing are created; entries of arrays of tables must exist
    (``agents.0.controlled=false`` or ``agents[0].controlled=false``). Values are TOML
    values; what does not parse is taken as a bare string."""
    if not isinstance(data, Mapping):
        raise error(source, "", f"expected a table of tables, {found(data)}")
    out = copy.deepcopy(dict(data))
    for ov in (overrides,) if isinstance(overrides, str) else overrides:
        if not isinstance(ov, str) or "=" not in ov:
            raise error(source, str(ov), f"override {ov!r}: expected dotted.key=value (like {error.EXAMPLE})")
        key, _, text = ov.partition("=")
        path = _override_path(root, key.strip(), ov, source, error)
        node: Any = out
        for depth, p in enumerate(path[:-1]):
            here, nxt = dotted(path[: depth + 1]), path[depth + 1]
            if isinstance(p, int):
                if p >= len(node):
                    raise error(source, here, f"override {ov!r}: there is no entry {p} (the file has {len(node)})")
                child = node[p]
            else:
                if p not in node and isinstance(nxt, int):
                    raise error(source, here, f"override {ov!r}: the file has no [[{p}]] entries")
                child = node.setdefault(p, {})
            if isinstance(nxt, int) and not isinstance(child, list):
                raise error(source, here, f"override {ov!r}: expected an array of tables here, {found(child)}")
            if not isinstance(nxt, int) and not isinstance(child, dict):
                raise error(source, here, f"override {ov!r}: expected a table here, {found(child)}")
            node = child
        if isinstance(path[-1], int) and path[-1] >= len(node):
            raise error(source, dotted(path), f"override {ov!r}: there is no entry {path[-1]} (the file has {len(node)})")
        node[path[-1]] = parse_value(text.strip())
    return out


def override_keys(overrides: Sequence[str] | str) -> list[tuple[str, str]]:
    """(dotted key as the errors name it, the override) of each well-formed override."""
    out = []
    for ov in (overrides,) if isinstance(overrides, str) else overrides:
        if isinstance(ov, str) and "=" in ov:
            k = ".".join(p.strip() for p in ov.partition("=")[0].strip().split("."))
            out.append((re.sub(r"\.(\d+)(?=\.|$)", r"[\1]", k), ov))
    return out


def annotate(e: ConfigError, overrides: Sequence[str] | str) -> ConfigError:
    """``e`` with ``(set by override '...')`` when an override set its key."""
    for k, ov in override_keys(overrides):
        if f"override {ov!r}" in e.message:  # the message quotes it already
            return e
        if e.key == k or e.key.startswith((k + ".", k + "[")):
            return type(e)(e.source, e.key, f"{e.message} (set by override {ov!r})")
    return e


# --------------------------------------------------------------------------- writers


def to_dict(obj: Any) -> Any:
    """The resolved settings as plain JSON-able data in the file's layout: every key (internal
    ones left out), tuples as lists, infinite bounds as ``"inf"`` / ``"-inf"``."""
    if dataclasses.is_dataclass(obj) and hasattr(type(obj), "__pydantic_fields__"):
        return {e.key: to_dict(getattr(obj, e.name)) for e in entries(type(obj)) if not e.extra("internal")}
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def known_keys(root: type) -> list[str]:
    """Every key a file of class ``root`` may hold, dotted (``controller.solver.max_iter``,
    ``agents[].start``), in file order: a table's keys, then its tables."""
    out: list[str] = []

    def walk(cls: type, prefix: str) -> None:
        es = [e for e in entries(cls) if not e.extra("internal")]
        out.extend(prefix + e.key for e in es if e.table is None)
        for e in es:
            if e.table is not None:
                walk(e.table, f"{prefix}{e.key}{'[].' if e.array else '.'}")

    walk(root, "")
    return out


class Unwritable(Exception):
    """A value that TOML cannot hold, at ``key``."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key, self.message = key, message


def _writable(v: Any, key: str) -> Any:
    """``v`` without its None values (TOML has no null); Unwritable naming the key of what TOML cannot hold."""
    if isinstance(v, Mapping):
        bad = next((k for k in v if not isinstance(k, str)), None)
        if bad is not None:
            raise Unwritable(key, f"table keys must be strings, found {show(bad)}")
        return {k: _writable(c, f"{key}.{k}" if key else k) for k, c in v.items() if c is not None}
    if isinstance(v, (list, tuple)):
        return [_writable(c, key) for c in v]
    if isinstance(v, str) and any(0xD800 <= ord(c) <= 0xDFFF for c in v):
        raise Unwritable(key, "cannot write a string with a lone surrogate")
    if isinstance(v, int) and not isinstance(v, bool) and not -(2**63) <= v < 2**63:
        raise Unwritable(key, f"integer {show(v)} is outside TOML's 64-bit range")
    if not isinstance(v, (bool, int, float, str)):
        raise Unwritable(key, f"cannot write a value of type {type(v).__name__} ({show(v)})")
    return v


def toml_text(data: Mapping[str, Any], header: str = "") -> str:
    """TOML text (tomli_w) of nested tables of str / bool / int / float / arrays of those (a
    key whose value is None is left out), after ``header`` as a comment."""
    header = "".join(c if c == "\n" or (ord(c) >= 0x20 and ord(c) != 0x7F) else " " for c in header)
    head = "".join(f"# {ln}".rstrip() + "\n" for ln in header.split("\n")) + "\n" if header else ""
    return head + tomli_w.dumps(_writable(data, ""))
