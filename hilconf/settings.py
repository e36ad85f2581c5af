"""Settings declared once: each field states its unit, range and meaning in its metadata.

A settings class is a frozen dataclass whose fields are made with :func:`setting`::

    @dataclass(frozen=True)
    class PidSettings:
        kp: float = setting(60.0, unit="V/mm", minval=0.0, maxval=1e4, doc="proportional gain")

The same class is loaded from a rig-file table (:func:`load`), from ``--set KEY=VALUE`` pairs
(:func:`parse_pairs`), and described for ``--help`` (:func:`describe`). Loading checks every
value's type and range where it is declared and refuses keys the class does not have, with the
dotted key and what is allowed; a class may add checks that span fields in ``__post_init__``
(raising :class:`SettingsError` or ``ValueError``) and checks that need the rig in a
``check(self, context, path)`` method, which :func:`load` calls with its ``context``; it returns
None or the settings completed from the context (a default of "all outputs", say).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

META = "hil"
_MISSING = dataclasses.MISSING


class SettingsError(ValueError):
    """A setting is missing, unknown, of the wrong type or out of its range.

    ``key`` is its dotted path (``safety.ram_force.max_N``, ``--set kp``)."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.reason = message
        super().__init__(f"{key}: {message}")


@dataclass(frozen=True)
class Spec:
    """What a field allows: ``unit`` (text, e.g. "V/mm"), bounds (``minval`` <= v <= ``maxval``,
    ``above`` < v), ``choices`` (for strings, and for each item of a list), ``length`` (of a list)."""

    unit: str = ""
    minval: float | None = None
    maxval: float | None = None
    above: float | None = None
    choices: tuple | None = None
    length: int | None = None
    doc: str = ""
    derived: bool = False       # filled by ``check`` from the context, never read from a table

    def range_text(self) -> str:
        lo = f"> {self.above:g}" if self.above is not None else (f">= {self.minval:g}" if self.minval is not None else "")
        hi = f"<= {self.maxval:g}" if self.maxval is not None else ""
        text = " and ".join(p for p in (lo, hi) if p)
        if self.choices is not None:
            text = "one of " + ", ".join(map(str, self.choices))
        return text or "any"


def setting(default: Any = _MISSING, *, unit: str = "", minval: float | None = None, maxval: float | None = None,
            above: float | None = None, choices: tuple | list | None = None, length: int | None = None,
            doc: str = "") -> Any:
    """A dataclass field with its unit, range and meaning. A list or dict default is copied per
    instance; no default makes the setting required."""
    spec = Spec(unit, minval, maxval, above, tuple(choices) if choices is not None else None, length, doc)
    md = {META: spec}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda d=default: type(d)(d), metadata=md)
    return dataclasses.field(default=default, metadata=md)


def derived(default: Any, doc: str = "") -> Any:
    """A field the loader never reads from a table: ``check`` fills it from the context (the
    rig's sample period, say)."""
    return dataclasses.field(default=default, metadata={META: Spec(doc=doc, derived=True)})


def spec_of(f: dataclasses.Field) -> Spec:
    return f.metadata.get(META, Spec())


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _base(tp: Any) -> tuple[Any, bool]:
    """``float | None`` -> (float, True)."""
    args = typing.get_args(tp)
    if type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else tp), True
    return tp, False


def type_name(tp: Any) -> str:
    base, optional = _base(tp)
    origin = typing.get_origin(base) or base
    name = {float: "number", int: "integer", bool: "true/false", str: "text", list: "list", tuple: "list",
            dict: "table"}.get(origin, getattr(origin, "__name__", str(origin)))
    return name + (" or none" if optional else "")


def _check_number(key: str, v: float, spec: Spec) -> None:
    if not math.isfinite(v):
        raise SettingsError(key, f"must be finite, got {v!r}")
    unit = f" {spec.unit}" if spec.unit else ""
    if spec.minval is not None and v < spec.minval:
        why = f"is below the minimum {spec.minval!r}"
    elif spec.maxval is not None and v > spec.maxval:
        why = f"is above the maximum {spec.maxval!r}"
    elif spec.above is not None and not v > spec.above:
        why = f"must be greater than {spec.above!r}"
    else:
        return
    raise SettingsError(key, f"{v!r}{unit} {why} (allowed {spec.range_text()})")


def convert(key: str, value: Any, tp: Any, spec: Spec) -> Any:
    """``value`` checked against the field's type and :class:`Spec`; numbers made float where the
    field is a float, lists made tuples where it is a tuple."""
    base, optional = _base(tp)
    if value is None:
        if optional:
            return None
        raise SettingsError(key, f"expected {type_name(tp)}, got none")
    origin = typing.get_origin(base) or base
    if origin is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SettingsError(key, f"expected a number, got {value!r}")
        value = float(value)
        _check_number(key, value, spec)
        return value
    if origin is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SettingsError(key, f"expected an integer, got {value!r}")
        _check_number(key, value, spec)
        return value
    if origin is bool:
        if not isinstance(value, bool):
            raise SettingsError(key, f"expected true or false, got {value!r}")
        return value
    if origin is str:
        if not isinstance(value, str):
            raise SettingsError(key, f"expected text, got {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise SettingsError(key, f"{value!r} is not allowed; allowed: {', '.join(map(str, spec.choices))}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise SettingsError(key, f"expected a list, got {value!r}")
        if spec.length is not None and len(value) != spec.length:
            raise SettingsError(key, f"expected {spec.length} items, got {len(value)}")
        args = typing.get_args(base)
        item_tp = args[0] if args else Any
        items = []
        for i, v in enumerate(value):
            if item_tp is Any:
                if spec.choices is not None and v not in spec.choices:
                    raise SettingsError(f"{key}[{i}]", f"{v!r} is not allowed; allowed: {', '.join(map(str, spec.choices))}")
                items.append(v)
            else:
                items.append(convert(f"{key}[{i}]", v, item_tp, spec))
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise SettingsError(key, f"expected a table, got {value!r}")
        return dict(value)
    return value


def load(cls: type, data: Mapping[str, Any], path: str = "", context: Any = None, base: Any = None) -> Any:
    """An instance of the settings class ``cls`` from ``data`` (a rig-file table or parsed
    ``--set`` pairs), every value checked; unknown keys refused, naming the allowed ones.

    A field whose type is itself a settings dataclass is a sub-table, loaded the same way over
    the field's default (so a sub-table with one key keeps the parent's defaults for the rest);
    ``base``: an instance whose values stand in for the keys ``data`` leaves out."""
    def key(name: str) -> str:
        return f"{path}.{name}" if path else name

    if not isinstance(data, Mapping):
        raise SettingsError(path or "(settings)", f"expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not spec_of(f).derived}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise SettingsError(key(unknown[0]), f"unknown key; allowed here: {', '.join(fields) or '(none)'}")
    hints = _hints(cls)
    kw = {}
    for name, f in fields.items():
        tp = _base(hints[name])[0]
        if name in data:
            if dataclasses.is_dataclass(tp):
                sub_base = getattr(base, name) if base is not None else default_of(f)
                kw[name] = load(tp, data[name], key(name), context, None if sub_base is _MISSING else sub_base)
            else:
                kw[name] = convert(key(name), data[name], hints[name], spec_of(f))
        elif base is not None:
            kw[name] = getattr(base, name)
        elif f.default is _MISSING and f.default_factory is _MISSING:
            raise SettingsError(key(name), "is required")
    try:
        obj = cls(**kw)
    except SettingsError as exc:
        if path and not exc.key.startswith(path):
            raise SettingsError(key(exc.key), exc.reason) from None
        raise
    except (TypeError, ValueError) as exc:
        raise SettingsError(path or cls.__name__, str(exc)) from None
    check = getattr(obj, "check", None)
    if callable(check):
        done = check(context, path)
        if done is not None:
            obj = done
    return obj


def parse_value(raw: str) -> Any:
    """``--set`` text as a TOML value (``2``, ``true``, ``[1, 2]``, ``{x = 1}``, ``"a"``); bare
    words that are not TOML stay text."""
    try:
        return tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return raw.strip()


def parse_pairs(cls: type, pairs: list[str], path: str = "--set", context: Any = None) -> Any:
    """``["kp=2", "axes=['x']"]`` -> ``cls`` loaded and checked; the error names ``--set KEY``."""
    data: dict[str, Any] = {}
    for p in pairs:
        k, sep, raw = p.partition("=")
        k = k.strip()
        if not sep or not k:
            raise SettingsError(f"{path} {p!r}", "is not KEY=VALUE")
        data[k] = parse_value(raw)
    fields = {f.name for f in dataclasses.fields(cls) if f.init and not spec_of(f).derived}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise SettingsError(f"{path} {unknown[0]}", f"unknown setting; allowed: {', '.join(sorted(fields))}")
    try:
        return load(cls, data, "", context)
    except SettingsError as exc:
        raise SettingsError(f"{path} {exc.key}", exc.reason) from None


def default_of(f: dataclasses.Field) -> Any:
    if f.default is not _MISSING:
        return f.default
    if f.default_factory is not _MISSING:
        return f.default_factory()
    return _MISSING


def describe(cls: type) -> list[dict[str, Any]]:
    """One row per setting: name, type, default, unit, range, doc (for ``--help`` and the docs)."""
    hints = _hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        s = spec_of(f)
        if not f.init or s.derived:
            continue
        d = default_of(f)
        rows.append({"name": f.name, "type": type_name(hints[f.name]), "default": "(required)" if d is _MISSING else d,
                     "unit": s.unit, "range": s.range_text(), "doc": s.doc})
    return rows


def help_text(cls: type) -> str:
    """A table of :func:`describe`'s rows, one line each."""
    rows = describe(cls)
    if not rows:
        return "  (no settings)"
    w = max(len(r["name"]) for r in rows)
    lines = []
    for r in rows:
        unit = f" [{r['unit']}]" if r["unit"] else ""
        rng = f"; {r['range']}" if r["range"] != "any" else ""
        doc = f"  {r['doc']}" if r["doc"] else ""
        lines.append(f"  {r['name']:{w}s}  {r['type']}, default {r['default']!r}{unit}{rng}{doc}")
    return "\n".join(lines)
