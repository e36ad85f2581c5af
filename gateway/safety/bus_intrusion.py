"""``bus_intrusion``: a frame on an id only the gateway sends that it did not send. Every rig has one."""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import setting

from .base import Interlock, interlock


@dataclass(frozen=True)
class BusIntrusionSettings:
    """A frame on an id only the gateway sends (SYNC, a command) that it did not send: every
    output safe, latched; a reset clears it once ``quiet_samples`` passed without another."""

    quiet_samples: int = setting(1000, unit="samples", minval=1, maxval=10_000_000,
                                 doc="samples without a foreign frame before a reset may clear the fault")


@interlock("bus_intrusion", BusIntrusionSettings)
class BusIntrusion(Interlock):
    """Reads the dispatcher's count of frames on gateway-only ids (:meth:`SafetySupervisor.watch_bus`)."""

    fault = "bus_intrusion"
    always = True

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self.disp = None
        self._seen = 0

    def attach(self, dispatcher) -> None:
        self.disp = dispatcher

    def check(self, k: int) -> None:
        d = self.disp
        if d is None or d.foreign_total == self._seen:
            return
        self._seen = d.foreign_total
        sup = self.sup
        if "bus_intrusion" not in sup.latched:
            sup.latch(k, self, "", f"{d.foreign_total} frame(s) on ids only this gateway sends came from another "
                                   f"sender: {d.foreign_ids()}", sup.outputs)

    def still_present(self, f, k):
        d = self.disp
        if d is not None and d.foreign_last_k is not None and k - d.foreign_last_k < self.s.quiet_samples:
            return (f"a foreign frame came {k - d.foreign_last_k} samples ago (quiet for {self.s.quiet_samples} "
                    f"samples first); so far {d.foreign_ids()}")
        return None
