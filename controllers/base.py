"""What every controller is: ``reset(rig)`` then ``step(sample) -> command``, with no I/O.

Settings come from ``--set key=value`` and are checked by :func:`parse_settings` against the
controller's settings dataclass: an unknown key or a value of the wrong type is refused with the
key and what is allowed.
"""
from __future__ import annotations

import dataclasses
import tomllib
from typing import Any

from gateway.protocol import RigInfo, Sample


class ControllerError(ValueError):
    """A controller cannot run with these settings on this rig."""


class Controller:
    name = "controller"
    Settings: type = type(None)

    def __init__(self, settings=None):
        self.settings = settings if settings is not None else self.Settings()
        self.rig: RigInfo | None = None
        self.done = False        # True: the controller has nothing more to do (the runner stops)

    def reset(self, rig: RigInfo) -> None:
        self.rig = rig

    def step(self, sample: Sample) -> dict[str, float] | list[float]:  # pragma: no cover - abstract
        raise NotImplementedError

    def resume(self, sample: Sample) -> None:
        """A reset released outputs the safety supervisor held (``sample.resumed``): forget the
        state built while they were held (integrators, error and voltage histories) so the first
        command after it does not answer it. The default re-runs :meth:`reset`."""
        self.reset(self.rig)

    def stats(self) -> dict:
        """Counts the controller keeps (reported by the runner when it stops)."""
        return {}


def parse_settings(cls: type, pairs: list[str]) -> Any:
    """``["kp=2", "axes=['x']"]`` -> ``cls(kp=2.0, axes=['x'])``, checked against the dataclass fields."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kw: dict[str, Any] = {}
    for p in pairs:
        key, sep, raw = p.partition("=")
        key = key.strip()
        if not sep:
            raise ControllerError(f"--set {p!r} is not KEY=VALUE")
        if key not in fields:
            raise ControllerError(f"--set {key}: unknown setting; allowed: {', '.join(fields)}")
        try:
            val = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            val = raw.strip()
        default = fields[key].default if fields[key].default is not dataclasses.MISSING else None
        if isinstance(default, float) and isinstance(val, int) and not isinstance(val, bool):
            val = float(val)
        if default is not None and not isinstance(val, type(default)):
            raise ControllerError(f"--set {key}={raw}: expected {type(default).__name__}, got {type(val).__name__}")
        kw[key] = val
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:
        raise ControllerError(str(exc)) from None
