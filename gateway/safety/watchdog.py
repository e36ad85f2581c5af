"""``watchdog``: no valid command for ``samples`` samples while a controller holds the slot: every
output safe. Every rig has one."""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import setting

from .base import Interlock, interlock

#: Shipped default that survives a process start beside the loop on a loaded 2-core machine (docs/gateway.md).
DEFAULT_WATCHDOG_SAMPLES = 100


@dataclass(frozen=True)
class WatchdogSettings:
    """No valid command for ``samples`` samples while a controller holds the slot: every output safe."""

    samples: int = setting(DEFAULT_WATCHDOG_SAMPLES, unit="samples", minval=1, maxval=100_000,
                           doc="consecutive samples without a valid command before every output goes safe")


@interlock("watchdog", WatchdogSettings)
class Watchdog(Interlock):
    fault = "watchdog"
    always = True

    def command(self, k: int, requested, controlled: bool) -> None:
        sup = self.sup
        if requested is None and controlled:
            sup.missed += 1
            if sup.missed >= self.s.samples:
                sup.latch(k, self, "", f"no command for {sup.missed} samples (limit {self.s.samples})", sup.outputs)
        elif requested is not None:
            sup.missed = 0

    def cleared(self, f, k: int) -> None:
        self.sup.missed = 0
