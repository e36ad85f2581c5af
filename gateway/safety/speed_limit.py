"""``speed_limit``: the vector speed of encoder axes, or a PMAC table feed, above ``max_mm_s``."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from drivers.errors import ConfigError
from hilconf import setting

from .base import Interlock, RigIO, at, interlock, need_input, need_outputs


@dataclass(frozen=True)
class SpeedLimitSettings:
    """The vector speed of encoder ``inputs``, or a PMAC ``feed_input``'s table feed, above
    ``max_mm_s`` stops ``outputs``."""

    max_mm_s: float = setting(unit="mm/s", above=0.0, maxval=1e4)
    inputs: tuple[str, ...] = setting((), doc="encoder inputs whose vector speed is limited")
    feed_input: str | None = setting(None, doc="a PMAC feed input")
    outputs: tuple[str, ...] = setting((), doc="the outputs it stops (default all)")

    def check(self, io: RigIO, path: str) -> "SpeedLimitSettings":
        for n in self.inputs:
            need_input(at(path, "inputs"), n, io, ("encoder",))
        if self.feed_input is not None:
            need_input(at(path, "feed_input"), self.feed_input, io, ("pmac_feed",))
        if not self.inputs and self.feed_input is None:
            raise ConfigError(at(path, "inputs"), "a speed limit needs encoder inputs or a feed_input")
        return replace(self, outputs=need_outputs(at(path, "outputs"), self.outputs, io))


@interlock("speed_limit", SpeedLimitSettings)
class SpeedLimit(Interlock):
    fault = "speed_limit"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self._axes = [sup.inputs[n] for n in settings.inputs]
        self._feed = sup.inputs[settings.feed_input] if settings.feed_input else None

    def check(self, k: int) -> None:
        s = self.s
        if self._axes:
            v2 = 0.0
            for a in self._axes:
                v2 += a.velocity_mm_s * a.velocity_mm_s
            v = math.sqrt(v2)
            if v > s.max_mm_s:
                self.sup.latch(k, self, "", f"table speed {v:.2f} mm/s above {s.max_mm_s:g} mm/s", s.outputs)
        p = self._feed
        if p is not None and p.last_k is not None and p.feed_mm_s > s.max_mm_s:
            self.sup.latch(k, self, "", f"PMAC table feed {p.feed_mm_s:.2f} mm/s above {s.max_mm_s:g} mm/s", s.outputs)
