"""How every settings class is declared, and how its errors are worded.

A settings class is a frozen pydantic dataclass made by :func:`settings`. Each field is one
key of a configuration file, declared once with :func:`key`: its type (the strict, finite
aliases below), default, unit, bounds and meaning. pydantic validates; :func:`problem`
turns the first of its errors into ``(dotted key, message)`` for the person who wrote the
file, and an object built in code raises :class:`InvalidSettings` with the same words.
Cross-field checks that no type expresses stay in the class's ``__post_init__``: they raise
InvalidSettings naming the key relative to the class (``"Hu"``); :func:`problem` places it
(``controller.Hu``). The file loaders are in :mod:`agentd.config.schema`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import types
import typing
from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, Strict, ValidationError
from pydantic.dataclasses import dataclass as _dataclass
from pydantic.types import AllowInfNan

from .errors import InvalidSettings

__all__ = ["Bool", "Bounds3", "Float", "Floats", "Int", "Kind", "Str", "Strs", "Vec2", "Vec3", "Vec3Axes", "entries", "key", "problem", "settings"]

CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False, validate_by_name=True, validate_by_alias=True)


class Kind:
    """Metadata of a type: its name in the reference tables and what an error says was expected."""

    def __init__(self, name: str, expect: str):
        self.name, self.expect = name, expect


def _int64(v: int) -> int:
    if not -(2**63) <= v < 2**63:  # TOML integers are 64-bit; tomllib reads any size
        raise ValueError(f"expected an integer in 64-bit range, found integer {show(v)}")
    return v


def _not_nan(v: float) -> float:
    if math.isnan(v):
        raise ValueError("nan is not a number")
    return v


def _bound(v: Any) -> Any:  # the JSON form of an infinite bound (agentd.config.schema.to_dict)
    return {"inf": math.inf, "+inf": math.inf, "-inf": -math.inf}.get(v.strip().lower(), v) if isinstance(v, str) else v


def _spread(v: Any) -> Any:
    return (v, v, v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v


Bool = Annotated[bool, Strict(), Kind("boolean", "a boolean (true or false)")]
Int = Annotated[int, Strict(), AfterValidator(_int64), Kind("integer", "an integer")]
Float = Annotated[float, Strict(), Kind("number", "a number")]
Str = Annotated[str, Strict(), Kind("string", "a string")]
_Bound = Annotated[float, Strict(), AllowInfNan(True), BeforeValidator(_bound), AfterValidator(_not_nan)]
Vec2 = Annotated[tuple[Float, Float], Kind("2 numbers", "an array of 2 finite numbers [x, y]")]
Vec3 = Annotated[tuple[Float, Float, Float], Kind("3 numbers", "an array of 3 finite numbers [x, y, z]")]
Vec3Axes = Annotated[tuple[Float, Float, Float], BeforeValidator(_spread),
                     Kind("3 numbers, or 1 for all", "an array of 3 finite numbers [x, y, z] or one number for every axis")]
Bounds3 = Annotated[tuple[_Bound, _Bound, _Bound], Kind("3 numbers (inf allowed)", "an array of 3 numbers [x, y, z]")]
Strs = Annotated[tuple[Str, ...], Kind("array of strings", "an array of strings")]
Floats = Annotated[tuple[Float, ...], Kind("array of numbers", "an array of finite numbers")]


def key(default: Any = dataclasses.MISSING, *, unit: str = "", doc: str = "", factory: Any = None, required: bool = False,
        unless: str = "", internal: bool = False, alias: str | None = None, **bounds: Any) -> Any:
    """One key: its default (or ``factory``), unit, meaning and bounds (``gt``, ``ge``, ``lt``,
    ``le``). ``required``: a file must give it, though code may leave it to its default;
    ``unless``: the key of the same table a file may give instead (not both).
    ``internal``: set by the code, never a key of a file. ``alias``: its name in the file."""
    extra = {k: v for k, v in (("unit", unit), ("required", required), ("unless", unless), ("internal", internal)) if v}
    if factory is not None:
        bounds["default_factory"] = factory
    elif default is not dataclasses.MISSING:
        bounds["default"] = default
    return Field(description=doc, json_schema_extra=extra or None, alias=alias, **bounds)


def settings(table: str = ""):
    """Class decorator: a frozen, validating settings dataclass of the file table ``table``
    (dotted, ``""`` for none); built in code, a bad value raises InvalidSettings naming
    ``<table>.<key>``."""

    def wrap(cls: type) -> type:
        cls = _dataclass(frozen=True, config=CONFIG)(cls)
        cls.TABLE = table
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            try:
                init(self, *args, **kwargs)
            except ValidationError as e:
                where, message = problem(cls, {**dict(zip((f.name for f in dataclasses.fields(cls)), args)), **kwargs}, e)
                raise InvalidSettings(join(table, where), message) from None

        cls.__init__ = __init__
        return cls

    return wrap


# --------------------------------------------------------------------------- the schema of a class


@dataclasses.dataclass(frozen=True)
class Entry:
    """One field of a settings class as a file sees it."""

    key: str  #: its name in the file
    name: str  #: the attribute
    info: Any  #: pydantic's FieldInfo
    table: type | None  #: the settings class of a [table] or of the entries of an [[array]]
    array: bool
    kind: Kind | None
    choices: tuple[str, ...]

    def extra(self, what: str) -> Any:
        return (self.info.json_schema_extra or {}).get(what, "")

    @property
    def doc(self) -> str:
        return self.info.description or ""

    @property
    def bounds(self) -> str:
        """``> 0``, ``in [1, 255]``, ``in (0, 2)``, or ``""``."""
        b = {n: getattr(m, n) for m in self.info.metadata for n in ("gt", "ge", "lt", "le") if hasattr(m, n)}
        lo = next(((s, b[n]) for n, s in (("gt", ">"), ("ge", ">=")) if n in b), None)
        hi = next(((s, b[n]) for n, s in (("lt", "<"), ("le", "<=")) if n in b), None)
        if lo and hi:
            return f"in {'(' if lo[0] == '>' else '['}{lo[1]:g}, {hi[1]:g}{')' if hi[0] == '<' else ']'}"
        return f"{(lo or hi)[0]} {(lo or hi)[1]:g}" if lo or hi else ""


def _unwrap(tp: Any) -> tuple[Any, list]:
    """(the type without Annotated and Optional, the metadata met on the way)."""
    metas: list = []
    while True:
        if typing.get_origin(tp) is Annotated:
            metas += tp.__metadata__
            tp = typing.get_args(tp)[0]
        elif typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp):
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        else:
            return tp, metas


@functools.lru_cache(maxsize=None)
def entries(cls: type) -> tuple[Entry, ...]:
    """The fields of a settings class, in order."""
    out = []
    for name, info in cls.__pydantic_fields__.items():
        tp, metas = _unwrap(info.annotation)
        metas = list(info.metadata) + metas
        array = typing.get_origin(tp) is tuple and len(typing.get_args(tp)) == 2 and typing.get_args(tp)[1] is Ellipsis
        inner = _unwrap(typing.get_args(tp)[0])[0] if array else tp
        table = inner if dataclasses.is_dataclass(inner) else None
        choices = typing.get_args(tp) if typing.get_origin(tp) is Literal else ()
        kind = next((m for m in reversed(metas) if isinstance(m, Kind)), None)
        if choices:
            kind = Kind("one of " + ", ".join(f"`{c}`" for c in choices), "one of " + ", ".join(repr(c) for c in choices))
        out.append(Entry(info.alias or name, name, info, table, array and table is not None, kind, choices))
    return tuple(out)


def _entry(cls: type, part: Any) -> Entry | None:
    return next((e for e in entries(cls) if e.key == part), None) if isinstance(part, str) else None


def join(*parts: str) -> str:
    return ".".join(p for p in parts if p)


def dotted(path: list | tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p or chr(34) * 2}" if out else (p or '""'))
    return out


def tables_with_key(root: type, name: Any) -> list[str]:
    """The tables, as written in a file, that have a key called ``name``."""
    out: list[str] = []

    def walk(cls: type, path: str, array: bool) -> None:
        if any(e.key == name and e.table is None and not e.extra("internal") for e in entries(cls)):
            out.append(f"[[{path}]]" if array else f"[{path}]" if path else "the top level")
        for e in entries(cls):
            if e.table is not None:
                walk(e.table, join(path, e.key), e.array)

    walk(root, "", False)
    return out


def unknown(cls: type, name: Any, value: Any, root: type, known: str = "") -> str:
    """The message of an unknown key ``name`` in a table of ``cls`` (``root``: the file's class)."""
    allowed = [e.key for e in entries(cls) if not e.extra("internal")]
    tables = isinstance(value, Mapping) or (isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value))
    hint = suggest(name, allowed)
    elsewhere = " or ".join(tables_with_key(root, name))
    if elsewhere:
        hint = f"{hint} ({name!r} is a key of {elsewhere})" if hint else f"; {name!r} belongs in {elsewhere}"
    return f"unknown {'table' if tables else 'key'}{hint} (known here: {known or ', '.join(allowed)})"


# --------------------------------------------------------------------------- words


def type_name(v: Any) -> str:
    for t, name in ((bool, "boolean"), (int, "integer"), (float, "float"), (str, "string"), ((list, tuple), "array"), (Mapping, "table")):
        if isinstance(v, t):
            return name
    return "null" if v is None else type(v).__name__


def show(v: Any, limit: int = 60) -> str:
    if isinstance(v, bool):
        s = "true" if v else "false"
    elif isinstance(v, float):
        s = "nan" if math.isnan(v) else "inf" if v == math.inf else "-inf" if v == -math.inf else repr(v)
    elif isinstance(v, int):
        if abs(v) < 10**30:
            s = str(v)
        else:  # str() refuses more than 4300 digits (a TOML hex literal can have them)
            digits = len(str(abs(v))) if abs(v) < 10**4000 else math.floor(math.log10(abs(v))) + 1
            s = f"<{digits}-digit integer>"
    elif isinstance(v, (list, tuple)):
        s = "[" + ", ".join(show(c, 20) for c in v[:8]) + (", ..." if len(v) > 8 else "") + "]"
    elif isinstance(v, Mapping):
        return "a table"
    else:
        s = repr(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _a(noun: str) -> str:
    """``noun`` with its indefinite article: "an integer", "a string"."""
    return f"{'an' if noun[:1] in 'aeiou' else 'a'} {noun}"


def found(v: Any) -> str:
    t = type_name(v)
    return "found a table" if t == "table" else "found null" if t == "null" else f"found {t} {show(v)}"


def suggest(word: Any, options: Any) -> str:
    """``"; did you mean 'x'?"`` for the closest option (case-insensitive), or ``""``."""
    if not isinstance(word, str):
        return ""
    lowered = {o.lower(): o for o in options}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return f"; did you mean {lowered[hit[0]]!r}?" if hit else ""


UNKNOWN_KEY_ERRORS = ("unexpected_keyword_argument", "extra_forbidden")
_MISSING = object()


def _get(data: Any, part: Any, e: Entry | None = None) -> Any:
    if isinstance(data, Mapping):
        return data.get(part, data.get(e.name, _MISSING) if e else _MISSING)
    if isinstance(data, (list, tuple)) and isinstance(part, int) and 0 <= part < len(data):
        return data[part]
    return _MISSING


def _error_text(err: BaseException) -> str:
    return err.message if isinstance(err, InvalidSettings) else str(err)


def problem(root: type, data: Any, error: ValidationError | list) -> tuple[str, str]:
    """The first of pydantic's errors (unknown keys first) of validating ``data`` as ``root``:
    (dotted key, message)."""
    errs = error.errors(include_url=False) if isinstance(error, ValidationError) else error
    e = sorted(errs, key=lambda x: x["type"] not in UNKNOWN_KEY_ERRORS)[0]
    t, loc, ctx = e["type"], list(e["loc"]), e.get("ctx") or {}
    cls, path, entry, v = root, [], None, data
    while loc and cls is not None:
        part = loc.pop(0)
        if t in UNKNOWN_KEY_ERRORS and not loc:
            return dotted([*path, part]), unknown(cls, part, _get(v, part), root)
        entry = _entry(cls, part)
        if entry is None:  # not a key: pydantic's own loc parts
            break
        path.append(part)
        v = _get(v, part, entry)
        cls = entry.table
        if entry.array and loc and isinstance(loc[0], int):
            path.append(loc[0])
            v = _get(v, loc.pop(0))
        elif entry.array:
            cls = None
    where = dotted(path)
    if t == "value_error" and isinstance(ctx.get("error"), InvalidSettings):
        return join(where, ctx["error"].field), ctx["error"].message
    if entry is not None and entry.table is not None:  # a table or an array of tables
        if t == "missing":
            if entry.array:
                return where, f"required: at least one [[{where}]] table"
            need = ", ".join(x.key for x in entries(entry.table) if x.extra("required") or x.info.is_required())
            return where, f"required table [{where}] is missing" + (f" (it needs at least {need})" if need else "")
        if t == "too_short":
            return where, f"expected at least one [[{where}]] table, found none"
        if entry.array and cls is None:
            return where, f"expected an array of tables ([[{where}]]), {found(v)}"
        if t == "value_error":
            return where, _error_text(ctx["error"])
        return where, f"expected a table ([{where}]), {found(v)}"
    if entry is None:
        return where, f"{e['msg']}, {found(v)}" if v is not _MISSING else e["msg"]
    return where, _leaf(entry, t, ctx, v, loc)


def _leaf(entry: Entry, t: str, ctx: dict, v: Any, rest: list) -> str:
    expect = entry.kind.expect if entry.kind else "a value"
    if v is _MISSING:
        return f"required key is missing; expected {expect}"
    if entry.kind and entry.kind.expect.startswith("an array"):
        if not isinstance(v, (list, tuple)):
            hint = f" (write [{show(v)}] for one entry)" if isinstance(v, str) and "strings" in expect else ""
            return f"expected {expect}, {found(v)}{hint}"
        if rest and isinstance(rest[0], int) and t != "missing" and rest[0] < len(v):
            i, el = rest[0], v[rest[0]]
            if t == "value_error":  # the element's own check says what it expected and found
                return f"element {i}: {_error_text(ctx['error'])}"
            why = ("is not finite" if t == "finite_number" else f": {_error_text(ctx['error'])}" if t == "value_error"
                   else "is out of float range" if type_name(el) == "integer" and not t.startswith("string")
                   else f"is {_a(type_name(el))}")
            return f"expected {expect}, found {show(v)}: element {i}{'' if why.startswith(':') else ' '}{why}"
        return f"expected {expect}, found an array of {len(v)} elements {show(v)}"
    if t == "value_error":
        return _error_text(ctx["error"])
    if t == "finite_number" or (t == "float_type" and type_name(v) == "integer"):
        return f"expected a finite number, {found(v)}"
    if t == "literal_error" and isinstance(v, str):
        return f"expected {expect}, found {show(v)}{suggest(v, entry.choices)}"
    if t in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        unit = f" ({entry.extra('unit')})" if entry.extra("unit") else ""
        return f"expected {expect} {entry.bounds}{unit}, found {show(v)}"
    if t == "string_too_short":
        return "expected a non-empty string, found an empty one"
    hint = f" (write {int(v)} without a decimal point)" if t == "int_type" and isinstance(v, float) and v.is_integer() else ""
    return f"expected {expect}, {found(v)}{hint}"
