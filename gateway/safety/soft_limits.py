"""``soft_limits``: an axis outside its travel stops everything; after a reset, a command that would
drive it further out is refused until it is back inside."""
from __future__ import annotations

from dataclasses import dataclass, replace

from drivers.errors import ConfigError
from hilconf import setting

from .base import Interlock, RigIO, at, interlock


@dataclass(frozen=True)
class SoftLimitsSettings:
    """Each encoder of ``limits_mm`` inside [min_mm, max_mm]; outside, everything stops, and after
    a reset a command that drives it further out (through ``axis_outputs``) is refused."""

    limits_mm: dict = setting(unit="mm", doc="encoder input -> [min_mm, max_mm]")
    axis_outputs: dict = setting({}, doc="encoder input -> [the outputs that drive it] (default u_<input>)")

    def check(self, io: RigIO, path: str) -> "SoftLimitsSettings":
        key = at(path, "limits_mm")
        if not self.limits_mm:
            raise ConfigError(key, "expected a table: encoder input = [min_mm, max_mm]")
        limits = {}
        for n, lim in self.limits_mm.items():
            if io.inputs.get(n) != "encoder":
                raise ConfigError(f"{key}.{n}", f"{n!r} is not an encoder input of this rig")
            if (not isinstance(lim, list) or len(lim) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                                      for v in lim) or not lim[0] < lim[1]):
                raise ConfigError(f"{key}.{n}", f"expected [min_mm, max_mm] with min < max, got {lim!r}")
            limits[n] = (float(lim[0]), float(lim[1]))
        raw_ax = self.axis_outputs or {n: [f"u_{n}"] for n in limits if f"u_{n}" in io.outputs}
        if any(n not in limits or not isinstance(o, list) or any(x not in io.outputs for x in o) for n, o in raw_ax.items()):
            raise ConfigError(at(path, "axis_outputs"), f"expected input = [outputs from {', '.join(io.outputs)}], got {raw_ax!r}")
        return replace(self, limits_mm=limits, axis_outputs={n: tuple(o) for n, o in raw_ax.items()})


@interlock("soft_limits", SoftLimitsSettings)
class SoftLimits(Interlock):
    fault = "soft_limit"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self.recovering: set[str] = set()      # reset while outside: inward moves only
        self.outside: dict[str, int] = {}
        self._axis_i = {n: [sup.index[o] for o in outs] for n, outs in settings.axis_outputs.items()}
        self._outward = [False] * sup.n

    def check(self, k: int) -> None:
        self.outside.clear()
        for name, (lo, hi) in self.s.limits_mm.items():
            d = self.sup.inputs[name]
            x = d.position_mm
            if d.last_k is None:                 # never heard: no position to judge (its outputs wait)
                continue
            if x < lo or x > hi:
                self.outside[name] = 1 if x > hi else -1
                if name not in self.recovering:
                    self.sup.latch(k, self, name, f"{name} at {x:.3f} mm outside [{lo:g}, {hi:g}] mm", self.sup.outputs)
            else:
                self.recovering.discard(name)

    def limit(self, u: list, k: int) -> None:
        """After a reset with the axis still outside: no command that drives it further out."""
        sup = self.sup
        for name, direction in self.outside.items():
            for i in self._axis_i.get(name, ()):
                if (u[i] - sup.safe[i]) * direction > 0:
                    if not self._outward[i]:
                        sup.event(k, "outward_blocked", f"{sup.outputs[i]} would drive {name} further outside its travel")
                    self._outward[i] = True
                    u[i] = sup.safe[i]
                else:
                    self._outward[i] = False

    def cleared(self, f, k: int) -> None:
        self.recovering.add(f.source)
