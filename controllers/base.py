"""What every controller is: ``reset(rig)`` then ``step(sample) -> command``, with no I/O.

Settings come from ``--set key=value`` and are checked by :func:`parse_settings` against the
controller's settings dataclass, whose fields declare their units and ranges
(:func:`hilconf.setting`): an unknown key, a value of the wrong type or out of its range is refused
with the key and what is allowed.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from hillink.protocol import RigInfo, Sample
from hilconf import SettingsError, parse_pairs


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

    def trace_names(self) -> tuple[str, ...]:
        """Names (units in them) of the values :meth:`trace` returns after each step; the gateway
        records them beside the sample (at most ``hillink.protocol.MAX_TRACE``). None by default."""
        return ()

    def trace(self) -> list[float]:
        """This step's values of :meth:`trace_names` (the same list object may be reused)."""
        return []


def parse_settings(cls: type, pairs: list[str]) -> Any:
    """``["kp=2", "setpoints_mm={x = 1}"]`` -> ``cls(kp=2.0, ...)``: each value checked against the
    type, unit and range its field declares (:mod:`hilconf.settings`), before anything connects.
    A controller without a ``Settings`` dataclass takes none."""
    if not dataclasses.is_dataclass(cls):
        if pairs:
            raise ControllerError(f"this controller has no settings; got {', '.join(pairs)}")
        return None
    try:
        return parse_pairs(cls, pairs)
    except SettingsError as exc:
        raise ControllerError(str(exc)) from None
