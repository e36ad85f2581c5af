"""``slew_limit``: an optional rate limit on outputs, always on, for a rig whose amplifier, motor or
frame must never see a step above a stated size (a piezo stage, a drive that whines at the
sampling rate). Each limited output moves at most ``max_V_per_s`` x the sample period (V) from
what the DAC applied at the update before (in whole DAC codes, so the quantised output steps
no more either; per update: the DAC held its value through a stall, so
the step it applies is what the hardware sees). A latched fault's safe action is not limited (a
retract or a stop is never slowed), and it runs after every other limit (the last word on the
output). Limiting is an event when it begins on an output (``slew_limited``), never per sample;
with ``latch_after_samples`` a command that keeps asking for more than the limit for that many
samples in a row latches the ``slew_limit`` fault (a controller chattering against the limit),
every limited output safe."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hilconf import setting

from .base import Interlock, at, interlock, need_outputs


@dataclass(frozen=True)
class SlewLimitSettings:
    """The outputs to limit (default: every output), their largest rate of change (V/s), and when
    limiting every sample becomes a fault (0: never)."""

    max_V_per_s: float = setting(unit="V/s", above=0.0, maxval=1e6,
                                 doc="the largest rate of change of a limited output (a step of this x T per update)")
    outputs: tuple[str, ...] = setting((), doc="the outputs limited (default: every output)")
    latch_after_samples: int = setting(0, unit="samples", minval=0, maxval=1_000_000,
                                       doc="samples in a row limited before the slew_limit fault latches (0: never)")

    def check(self, io, path: str) -> "SlewLimitSettings":
        return replace(self, outputs=need_outputs(at(path, "outputs"), tuple(self.outputs), io))


@interlock("slew_limit", SlewLimitSettings)
class SlewLimit(Interlock):
    fault = "slew_limit"
    last = True          # the supervisor runs its limit after every other one

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self._i = tuple(sup.index[o] for o in settings.outputs)
        # (V an update; in whole DAC codes, at least one: the quantised output steps no more either)
        step = settings.max_V_per_s * sup.T
        q = sup.quantum_V
        self.step_V = [max(1, math.floor(step / q[o] + 1e-9)) * q[o] if q.get(o) else step for o in sup.outputs]
        self._limiting = [0] * sup.n          # samples in a row each output was limited
        self.limited_samples = 0              # (status: samples on which any output was limited)

    def limit(self, u: list, k: int) -> None:
        sup, steps = self.sup, self.step_V
        prev = sup.last_applied
        held = sup.held
        any_limited = False
        for i in self._i:
            name = sup.outputs[i]
            if name in held and held[name] != "resuming":     # a fault's safe action: never slowed
                self._limiting[i] = 0
                continue
            step, d = steps[i], u[i] - prev[i]
            if -step <= d <= step:
                self._limiting[i] = 0
                continue
            u[i] = prev[i] + (step if d > 0 else -step)
            any_limited = True
            n = self._limiting[i] = self._limiting[i] + 1
            if n == 1:
                sup.event(k, "slew_limited", f"{name}: a step of {d:+.3f} V limited to {step:.4f} V "
                                             f"({self.s.max_V_per_s:g} V/s)")
            if self.s.latch_after_samples and n >= self.s.latch_after_samples:
                sup.latch(k, self, name, f"{name} limited for {n} samples in a row (the command kept stepping "
                                         f"more than {step:.4f} V a sample)", self.s.outputs)
        if any_limited:
            self.limited_samples += 1
