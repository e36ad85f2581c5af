"""``slew_limit``: an optional rate limit on outputs, for a rig whose amplifier, motor or frame should
not see steps above a stated size (a piezo stage, a drive that whines at the sampling rate).

Each limited output moves at most ``max_V_per_s`` x the sample period (V) from what was applied at
the update before, in whole DAC codes (so the quantised output steps no more either; a limit
below one code an update is refused at start). Per update, not per elapsed time: the DAC held its
value through a stall, so the step it applies is what the hardware sees. It runs after every other
limit (the last word on the output), also when no controller is connected (the outputs then ramp to
safe at the limit). What it does not limit: the safe action of another latched fault (a watchdog's
stop, a force retract is never slowed: those outputs may step to safe at once), the safe frames the
gateway sends when it stops (Ctrl-C, the end of ``--duration``: every output steps to safe), and a
DAC bank sent every N samples sees N of its steps at once (set the limit for that bank's rate).

Limiting is an event when it begins on an output (``slew_limited``, quiet after the first few).
With ``latch_after_reversals``, a command that keeps reversing against the limit (limited one way,
then the other, that many times with no unlimited sample between; no time window: a square wave
that flips before its ramp is done counts too) latches the ``slew_limit`` fault; its outputs then
ramp to safe at the limit (it is not an emergency). One long step limited all the way (a large
move, the ramp after a reset) never latches it."""
from __future__ import annotations

from dataclasses import dataclass, replace

from drivers.errors import ConfigError
from hilconf import setting

from .base import Interlock, at, in_codes, interlock, need_outputs, toward


@dataclass(frozen=True)
class SlewLimitSettings:
    """The outputs to limit (default: every output), their largest rate of change (V/s), and how
    many reversals against the limit in a row make a fault (0: never)."""

    max_V_per_s: float = setting(unit="V/s", above=0.0, maxval=1e6,
                                 doc="the largest rate of change of a limited output (a step of this x T per update)")
    outputs: tuple[str, ...] = setting((), doc="the outputs limited (default: every output)")
    latch_after_reversals: int = setting(0, unit="reversals", minval=0, maxval=1_000_000,
                                         doc="reversals against the limit in a row before the slew_limit fault "
                                             "latches (0: never)")

    def check(self, io, path: str) -> "SlewLimitSettings":
        return replace(self, outputs=need_outputs(at(path, "outputs"), tuple(self.outputs), io))


@interlock("slew_limit", SlewLimitSettings)
class SlewLimit(Interlock):
    fault = "slew_limit"
    last = True          # the supervisor runs its limit after every other one
    ramps_to_safe = True  # its own fault's outputs ramp to safe at the limit (the others' step)

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self._i = tuple(sup.index[o] for o in settings.outputs)
        step = settings.max_V_per_s * sup.T
        q = sup.quantum_V
        least = max((q[o] / sup.T for o in settings.outputs if q.get(o)), default=0.0)
        below = [o for o in settings.outputs if q.get(o) and step < q[o] * (1 - 1e-9)]
        if below:
            raise ConfigError(f"safety.{name}.max_V_per_s",
                              f"{settings.max_V_per_s:g} V/s is less than one code of {below[0]} an update "
                              f"({q[below[0]]:.4g} V a code, T = {sup.T:g} s): allowed from {least:.4g} V/s "
                              f"for these outputs ({', '.join(settings.outputs)})")
        # (V an update, in whole DAC codes: the quantised output steps no more than the limit)
        self.step_V = in_codes(step, sup.outputs, q)      # (>= one code: refused above otherwise)
        self._dir = [0] * sup.n               # the direction each output was limited last sample (0: not)
        self._reversals = [0] * sup.n         # reversals against the limit in a row

    def limit(self, u: list, k: int) -> None:
        sup, steps = self.sup, self.step_V
        prev, hard = sup.last_applied, sup.fault_held
        for i in self._i:
            if hard[i]:                         # another fault's safe action: never slowed
                self._dir[i] = self._reversals[i] = 0
                continue
            step, d = steps[i], u[i] - prev[i]
            if -step * (1 + 1e-9) <= d <= step * (1 + 1e-9):     # (a ramp's own step, to the last ulp)
                self._dir[i] = self._reversals[i] = 0
                continue
            u[i] = prev[i] + (step if d > 0 else -step)
            way = 1 if d > 0 else -1
            if self._dir[i] == 0:
                sup.event(k, "slew_limited", f"{sup.outputs[i]}: a step of {d:+.3f} V limited to {step:.4f} V "
                                             f"({self.s.max_V_per_s:g} V/s)")
            elif self._dir[i] != way:
                self._reversals[i] += 1
                n = self._reversals[i]
                if self.s.latch_after_reversals and n >= self.s.latch_after_reversals:
                    sup.latch(k, self, sup.outputs[i], f"{sup.outputs[i]} reversed against the slew limit {n} "
                                                       f"times in a row (the command reversing faster than "
                                                       f"{self.s.max_V_per_s:g} V/s lets it move)", self.s.outputs)
                    self._forget(self._i)       # (its ramp to safe, or the reset's, is not a reversal)
                    continue
            self._dir[i] = way

    def _forget(self, outputs) -> None:
        for i in outputs:
            self._dir[i] = self._reversals[i] = 0

    def cleared(self, f, k: int) -> None:
        self._forget(f.outputs_i)

    def act(self, f, u: list, k: int) -> None:
        """Its fault's outputs ramp to safe at the limit (another fault holding one steps it)."""
        sup, prev = self.sup, self.sup.last_applied
        for i in f.outputs_i:
            if sup.fault_held[i]:
                continue
            u[i] = toward(prev[i], sup.safe[i], self.step_V[i])
