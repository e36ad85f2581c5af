"""Bounds-checked reading of rig-description sections (checked at load, Klipper style).

A :class:`Section` wraps one table of the rig file. Every ``get_*`` states the allowed range where
the value is read; :meth:`Section.finish` refuses keys nobody asked for, so a misspelt key is an
error naming the key, not a silently ignored default.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from hilconf import settings as _settings
from hilconf.settings import SettingsError

from .errors import ConfigError

_MISSING = object()


class Section:
    """One table of a rig description, with its dotted path for error messages."""

    def __init__(self, data: Mapping[str, Any], path: str):
        if not isinstance(data, Mapping):
            raise ConfigError(path, f"expected a table, got {type(data).__name__}")
        self._data = dict(data)
        self.path = path
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self._data

    def _raw(self, name: str, default: Any) -> Any:
        self._used.add(name)
        if name in self._data:
            return self._data[name]
        if default is _MISSING:
            raise ConfigError(self.key(name), "is required")
        return default

    def get_float(self, name: str, default: Any = _MISSING, *, minval: float | None = None,
                  maxval: float | None = None, above: float | None = None) -> float:
        value = self._raw(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(self.key(name), f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(self.key(name), f"must be finite, got {value!r}")
        _check_range(self.key(name), value, minval, maxval, above)
        return value

    def get_int(self, name: str, default: Any = _MISSING, *, minval: int | None = None,
                maxval: int | None = None) -> int:
        value = self._raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(name), f"expected an integer, got {value!r}")
        _check_range(self.key(name), value, minval, maxval, None)
        return value

    def get_bool(self, name: str, default: Any = _MISSING) -> bool:
        value = self._raw(name, default)
        if not isinstance(value, bool):
            raise ConfigError(self.key(name), f"expected true or false, got {value!r}")
        return value

    def get_str(self, name: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        value = self._raw(name, default)
        if not isinstance(value, str):
            raise ConfigError(self.key(name), f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(self.key(name), f"{value!r} is not allowed; allowed: {', '.join(choices)}")
        return value

    def get_section(self, name: str, default: Any = _MISSING) -> "Section":
        value = self._raw(name, default)
        return Section(value, self.key(name))

    def get_any(self, name: str, default: Any = _MISSING) -> Any:
        return self._raw(name, default)

    def load(self, cls: type, context: Any = None, skip: tuple[str, ...] = ()) -> Any:
        """The whole table as the settings class ``cls`` (units and ranges declared in its fields,
        :mod:`hilconf.settings`); ``skip``: keys read elsewhere (``kind``)."""
        data = {k: v for k, v in self._data.items() if k not in skip}
        self._used |= set(self._data)
        try:
            return _settings.load(cls, data, self.path, context)
        except ConfigError:
            raise
        except SettingsError as exc:
            raise ConfigError(exc.key, exc.reason) from None

    def finish(self) -> None:
        """Refuse keys that were not read: they are misspellings or belong elsewhere."""
        unknown = sorted(set(self._data) - self._used)
        if unknown:
            allowed = ", ".join(sorted(self._used)) or "(none)"
            raise ConfigError(self.key(unknown[0]), f"unknown key; allowed here: {allowed}")


def _check_range(key: str, value: float, minval, maxval, above) -> None:
    if minval is not None and value < minval:
        raise ConfigError(key, f"{value!r} is below the minimum {minval!r} (allowed {_range_text(minval, maxval, above)})")
    if maxval is not None and value > maxval:
        raise ConfigError(key, f"{value!r} is above the maximum {maxval!r} (allowed {_range_text(minval, maxval, above)})")
    if above is not None and not value > above:
        raise ConfigError(key, f"{value!r} must be greater than {above!r} (allowed {_range_text(minval, maxval, above)})")


def _range_text(minval, maxval, above) -> str:
    lo = f"> {above}" if above is not None else (f">= {minval}" if minval is not None else "")
    hi = f"<= {maxval}" if maxval is not None else ""
    return " and ".join(p for p in (lo, hi) if p) or "any"
