"""A lab's own interlock, outside the gateway package (tests: one module and one registration).

``excursion``: an encoder further than ``max_mm`` from where it stood at its first reading puts
``outputs`` safe; a reset clears it once the axis is back within the band.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from gateway.safety import Interlock, RigIO, interlock
from gateway.safety.base import at, need_input, need_outputs
from hilconf import setting


@dataclass(frozen=True)
class ExcursionSettings:
    """An encoder ``input`` more than ``max_mm`` from its first reading stops ``outputs``."""

    input: str = setting(doc="an encoder input")
    max_mm: float = setting(unit="mm", above=0.0, maxval=1000.0, doc="the band around the start position")
    outputs: tuple[str, ...] = setting((), doc="the outputs it stops (default all)")

    def check(self, io: RigIO, path: str) -> "ExcursionSettings":
        need_input(at(path, "input"), self.input, io, ("encoder",))
        return replace(self, outputs=need_outputs(at(path, "outputs"), self.outputs, io))


@interlock("excursion", ExcursionSettings)
class Excursion(Interlock):
    fault = "excursion"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self.enc = sup.inputs[settings.input]
        self.start_mm = None

    def _off_mm(self) -> float:
        return abs(self.enc.position_mm - self.start_mm)

    def check(self, k: int) -> None:
        if self.enc.last_k is None:
            return
        if self.start_mm is None:
            self.start_mm = self.enc.position_mm
        if self._off_mm() > self.s.max_mm:
            self.sup.latch(k, self, "", f"{self.s.input} {self._off_mm():.3f} mm from its start (band {self.s.max_mm:g} mm)",
                           self.s.outputs)

    def still_present(self, f, k):
        return f"{self.s.input} still {self._off_mm():.3f} mm out" if self._off_mm() > self.s.max_mm else None
