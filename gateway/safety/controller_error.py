"""``controller_error``: the controller failed. Every rig has one.

Two things are a controller's failure, not a sample's bad luck: a command with a value that is not
finite (NaN is what a dict command that names no output of this rig becomes), and a controller
that says so itself (its ``step`` raised: the runner's ``bye`` carries the error, and
:meth:`SafetySupervisor.failed` hands it here). Either latches ``controller_error`` and
holds every output safe; the gateway exits 1 at the end of the run. A reset clears it (a fixed
controller reconnects first).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hilconf import setting

from .base import Interlock, interlock


@dataclass(frozen=True)
class ControllerErrorSettings:
    """A controller that fails (its step raised, it said so) or sends a value that is not finite:
    every output safe, latched."""

    non_finite: bool = setting(True, doc="a command value that is not finite (NaN, inf) is a fault; false: only "
                                         "that output is refused and held at its safe value (an event)")


@interlock("controller_error", ControllerErrorSettings)
class ControllerError(Interlock):
    fault = "controller_error"
    always = True

    def command(self, k: int, requested, controlled: bool) -> None:
        if requested is None or not self.s.non_finite:
            return
        for v in requested:                      # (a loop, no list: this runs every sample)
            if not math.isfinite(v):
                break
        else:
            return
        sup = self.sup
        if "controller_error" not in sup.latched:
            # (an output held while its input has not answered yet: the controller saw NaN for it)
            bad = [f"{o} = {v!r}" for i, (o, v) in enumerate(zip(sup.outputs, requested))
                   if not math.isfinite(v) and i not in sup._waiting_out]
            if not bad:
                return
            sup.latch(k, self, "", f"the controller commanded {', '.join(bad)} (not finite: a value it did not "
                                   f"compute, or an output it did not name; outputs: {', '.join(sup.outputs)})",
                      sup.outputs)

    def failed(self, k: int, what: str, detail: str) -> None:
        sup = self.sup
        if what == "controller" and "controller_error" not in sup.latched:
            sup.latch(k, self, "", f"the controller failed: {detail}", sup.outputs)
