"""The safety supervisor: it stands between the controller and the actuators.

Every sample, after the measurements are in and before the command goes out, the supervisor

1. counts how long each input has been silent (:meth:`SafetySupervisor.observe_inputs`);
2. runs the rig's **interlocks**, one small class per ``[safety.<name>]`` table (its ``kind``
   chooses the class, :data:`INTERLOCKS`), each reading its own bounded settings, checking one
   rule, latching one fault kind and naming its safe action:

   ``force_limit``   a force input (load cell, or a dynamometer component) above ``max_N``, or,
                     with a stopping model, a force that *stopping now would reach* above it; the
                     safe action is to retract (``retract_V`` until the force is below
                     ``release_N``, then the safe value);
   ``speed_limit``   the vector speed of encoder axes, or a PMAC table feed, above ``max_mm_s``;
   ``soft_limits``   an axis outside its travel: everything stops; after a reset, a command that
                     would drive that axis further out is refused until it is back inside;
   ``stale_inputs``  an input silent for its ``stale_after_samples``: the outputs it feeds go safe;
   ``watchdog``      no valid command for ``samples`` samples: every output safe;
   ``bus_intrusion`` a frame on an id only the gateway sends (SYNC, a command) that it did not
                     send (:meth:`drivers.dispatch.FrameDispatcher.guard`): every output safe in
                     the same sample; a reset clears it after ``quiet_samples`` without one;

3. checks the command: a non-finite value is refused and the safe value applied; values are clamped
   to the DAC limits (+-10 V); below the watchdog's limit a missing command holds the last one;
4. holds the outputs of every latched fault at their safe action;
5. **resumes bumplessly**: an output released by a reset starts from what was applied (its safe
   value) and is slew-limited to ``resume_slew_V_per_s`` until it meets the request; the next
   sample tells the controller ``resumed`` so it re-initialises its state.

Latched faults hold until ``reset()`` (``hil reset``) clears them; a fault whose cause is still
present, or whose kind the rig does not allow to clear (``[safety] resettable``), stays. Every
intervention is an :class:`Event`, made on transitions, never per sample.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

from drivers.config import Section
from hilconf import load, setting
from hilconf.units import P_ATM_MPA
from drivers.errors import ConfigError

log = logging.getLogger("gateway.safety")

FAULT_KINDS = ("watchdog", "stale_sensor", "force_limit", "speed_limit", "soft_limit", "bus_intrusion")
EVENT_KINDS = FAULT_KINDS + ("non_finite", "clamped", "outward_blocked", "reset", "overrun", "controller",
                             "out_of_step", "retract", "resumed", "input_jump", "program_start")
#: Event kinds that are routine (recorded, logged at INFO, not WARNING).
#: Event kinds that can recur often (stalls, a controller that keeps saturating): logged sparsely.
QUIET_KINDS = ("overrun", "clamped", "non_finite", "outward_blocked", "out_of_step")
#: Bit of each fault kind in the per-sample ``faults`` word of the record.
FAULT_BITS = {k: 1 << i for i, k in enumerate(FAULT_KINDS)}

#: Shipped defaults that survive a process start beside the loop on a loaded 2-core machine (docs/gateway.md).
DEFAULT_WATCHDOG_SAMPLES = 100
DEFAULT_RESUME_SLEW_V_PER_S = 500.0
#: An input that comes back from silence: its outputs were safe, so its axis coasts to rest from the
#: speed v0 it had, ``v0 tau`` on a first-order drive (tau ~10-20 ms here); ``v0 COAST_S`` allows
#: 1.5-3 tau. Further, plus JUMP_COUNTS counts of encoder noise, is a jump (a restarted device).
COAST_S = 0.03
JUMP_COUNTS = 10


@dataclass(frozen=True)
class RigIO:
    """What interlock settings are checked against: input driver name -> kind, the DAC outputs."""

    inputs: dict
    outputs: tuple


# ---------------------------------------------------------------------------------------- settings
# Each interlock's settings are declared once (unit, range, meaning) with hilconf.setting; the
# loader checks types and ranges, ``check(io, path)`` checks names against the rig and fills the
# defaults that depend on it (all outputs).
def _need_outputs(key: str, outs: tuple, io: RigIO) -> tuple:
    if not outs:
        return tuple(io.outputs)
    bad = [o for o in outs if o not in io.outputs]
    if bad:
        raise ConfigError(key, f"{bad[0]!r} is not an output of this rig; outputs: {', '.join(io.outputs)}")
    return tuple(outs)


def _need_input(key: str, name: str, io: RigIO, kinds: tuple) -> None:
    if io.inputs.get(name) not in kinds:
        have = ", ".join(f"{i} ({k})" for i, k in io.inputs.items())
        raise ConfigError(key, f"{name!r} is not a {'/'.join(kinds)} input of this rig; inputs: {have}")


def _k(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


@dataclass(frozen=True)
class WatchdogSettings:
    """No valid command for ``samples`` samples while a controller holds the slot: every output safe."""

    samples: int = setting(DEFAULT_WATCHDOG_SAMPLES, unit="samples", minval=1, maxval=100_000,
                           doc="consecutive samples without a valid command before every output goes safe")


@dataclass(frozen=True)
class BusIntrusionSettings:
    """A frame on an id only the gateway sends (SYNC, a command) that it did not send: every
    output safe, latched; a reset clears it once ``quiet_samples`` passed without another."""

    quiet_samples: int = setting(1000, unit="samples", minval=1, maxval=10_000_000,
                                 doc="samples without a foreign frame before a reset may clear the fault")


@dataclass(frozen=True)
class StaleInputsSettings:
    """An input silent for its driver's ``stale_after_samples`` puts the outputs it feeds safe."""

    feeds: dict = setting({}, doc="input driver -> [the outputs it feeds]")

    def check(self, io: RigIO, path: str) -> "StaleInputsSettings":
        feeds = {}
        for name, outs in self.feeds.items():
            key = f"{_k(path, 'feeds')}.{name}"
            if name not in io.inputs:
                raise ConfigError(key, f"no input driver {name!r}; inputs: {', '.join(io.inputs)}")
            if not isinstance(outs, list) or not outs or any(o not in io.outputs for o in outs):
                raise ConfigError(key, f"expected a list of outputs from {', '.join(io.outputs)}, got {outs!r}")
            feeds[name] = tuple(outs)
        return replace(self, feeds=feeds)


@dataclass(frozen=True)
class StoppingModel:
    """How far a force climbs while the ram stops (``force_limit`` with a ``velocity_input``).

    After the trip the ram keeps its measured velocity ``v0`` for ``delay_samples`` (the command
    reaches the drive one period later), then its first-order drive (``tau_s``, ``gain_mm_s_per_V``)
    heads for ``retract_V``: ``v(t) = v_r + (v0 - v_r) exp(-t / tau)``, ``v_r = gain retract_V``. The
    forward travel until it stops is ``d = v0 delay + tau v0 + v_r t*``, ``t* = tau ln((v0 - v_r) / -v_r)``
    (``d = v0 (delay + tau)`` without a retract). The paste is taken not to flow (worst case) and the
    air layer to be the stiffest the rig may hold: Li et al.'s isothermal layer ``p l = p0 l0`` with
    ``l0 = min_air_layer_mm`` under the plunger area, so the force after the travel is
    ``F' = A_p (p0 l0 / (l - d) - p_atm) + F_fp`` with ``l`` the layer at the measured force."""

    tau_s: float
    gain_mm_s_per_V: float
    delay_s: float
    plunger_area_mm2: float
    air_p0l0_MPa_mm: float
    friction_N: float

    def travel_mm(self, v0: float, retract_V: float) -> float:
        if v0 <= 0.0:
            return 0.0
        vr = self.gain_mm_s_per_V * retract_V
        if vr < 0.0:
            t_stop = self.tau_s * math.log((v0 - vr) / -vr)
            return v0 * self.delay_s + self.tau_s * v0 + vr * t_stop
        return v0 * (self.delay_s + self.tau_s)

    def force_after_N(self, F: float, v0: float, retract_V: float) -> float:
        d = self.travel_mm(v0, retract_V)
        if d <= 0.0:
            return F
        p = (F - self.friction_N) / self.plunger_area_mm2 + P_ATM_MPA
        if p <= 0.0:
            return F
        l_after = self.air_p0l0_MPa_mm / p - d
        if l_after <= 0.0:
            return math.inf
        return self.plunger_area_mm2 * (self.air_p0l0_MPa_mm / l_after - P_ATM_MPA) + self.friction_N


FORCE_COMPONENTS = ("x", "y", "z", "lateral", "magnitude")
_STOP_KEYS = ("plunger_diameter_mm", "stop_tau_s", "stop_gain_mm_s_per_V", "min_air_layer_mm")


@dataclass(frozen=True)
class ForceLimitSettings:
    """A force input above ``max_N`` (or, with a stopping model, a force that stopping now would
    reach above it) stops ``outputs``; optionally a retract (``retract_V`` until the force is
    below ``release_N``). The stopping model needs ``velocity_input`` and the ``stop_*``,
    ``plunger_diameter_mm`` and ``min_air_layer_mm`` keys."""

    input: str = setting(doc="a load-cell or dynamometer input driver")
    max_N: float = setting(unit="N", above=0.0, maxval=1e6, doc="the force the machine must not exceed")
    component: str | None = setting(None, choices=FORCE_COMPONENTS,
                                    doc="dynamometer only: which force (default lateral = hypot(x, y))")
    outputs: tuple[str, ...] = setting((), doc="the outputs it stops (default all)")
    velocity_input: str | None = setting(None, doc="encoder of the ram: enables the stopping model")
    stop_tau_s: float | None = setting(None, unit="s", above=0.0, maxval=10.0, doc="the ram drive's time constant")
    stop_gain_mm_s_per_V: float | None = setting(None, unit="mm/s/V", above=0.0, maxval=1000.0, doc="the ram drive's gain")
    stop_delay_s: float = setting(0.001, unit="s", minval=0.0, maxval=1.0, doc="delay before the stop reaches the drive")
    plunger_diameter_mm: float | None = setting(None, unit="mm", above=0.0, maxval=1000.0)
    min_air_layer_mm: float | None = setting(None, unit="mm", above=0.0, maxval=100.0,
                                             doc="the thinnest (stiffest) air layer the rig may hold")
    air_p0_MPa: float = setting(P_ATM_MPA, unit="MPa", above=0.0, maxval=100.0, doc="the air layer's pressure at that thickness")
    plunger_friction_N: float = setting(0.0, unit="N", minval=0.0, maxval=1e4)
    retract_V: float = setting(0.0, unit="V", minval=-10.0, maxval=10.0, doc="safe action: this voltage until release_N")
    release_N: float | None = setting(None, unit="N", minval=0.0, doc="the retract ends below this force")

    def check(self, io: RigIO, path: str) -> "ForceLimitSettings":
        _need_input(_k(path, "input"), self.input, io, ("load_cell", "dynamometer"))
        component = self.component
        if io.inputs[self.input] == "dynamometer":
            component = component or "lateral"
        elif component is not None:
            raise ConfigError(_k(path, "component"), f"{self.input!r} is a load cell: it has one force, no component")
        if self.velocity_input is not None:
            _need_input(_k(path, "velocity_input"), self.velocity_input, io, ("encoder",))
            for key in _STOP_KEYS:
                if getattr(self, key) is None:
                    raise ConfigError(_k(path, key), "is required with a velocity_input (the stopping model)")
        else:
            given = [key for key in _STOP_KEYS if getattr(self, key) is not None]
            if given:
                raise ConfigError(_k(path, given[0]), "belongs to the stopping model, which needs a velocity_input")
        if self.retract_V and self.release_N is None:
            raise ConfigError(_k(path, "release_N"), "a retract_V needs the release_N below which the retract ends")
        if self.release_N is not None and self.release_N > self.max_N:
            raise ConfigError(_k(path, "release_N"), f"{self.release_N:g} N is above max_N {self.max_N:g} N")
        return replace(self, component=component, outputs=_need_outputs(_k(path, "outputs"), self.outputs, io),
                       release_N=self.release_N if self.release_N is not None else 0.0)

    @property
    def stopping(self) -> StoppingModel | None:
        if self.velocity_input is None:
            return None
        return StoppingModel(tau_s=self.stop_tau_s, gain_mm_s_per_V=self.stop_gain_mm_s_per_V, delay_s=self.stop_delay_s,
                             plunger_area_mm2=math.pi * (self.plunger_diameter_mm / 2.0) ** 2,
                             air_p0l0_MPa_mm=self.air_p0_MPa * self.min_air_layer_mm, friction_N=self.plunger_friction_N)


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
            _need_input(_k(path, "inputs"), n, io, ("encoder",))
        if self.feed_input is not None:
            _need_input(_k(path, "feed_input"), self.feed_input, io, ("pmac_feed",))
        if not self.inputs and self.feed_input is None:
            raise ConfigError(_k(path, "inputs"), "a speed limit needs encoder inputs or a feed_input")
        return replace(self, outputs=_need_outputs(_k(path, "outputs"), self.outputs, io))


@dataclass(frozen=True)
class SoftLimitsSettings:
    """Each encoder of ``limits_mm`` inside [min_mm, max_mm]; outside, everything stops, and after
    a reset a command that drives it further out (through ``axis_outputs``) is refused."""

    limits_mm: dict = setting(unit="mm", doc="encoder input -> [min_mm, max_mm]")
    axis_outputs: dict = setting({}, doc="encoder input -> [the outputs that drive it] (default u_<input>)")

    def check(self, io: RigIO, path: str) -> "SoftLimitsSettings":
        key = _k(path, "limits_mm")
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
            raise ConfigError(_k(path, "axis_outputs"), f"expected input = [outputs from {', '.join(io.outputs)}], got {raw_ax!r}")
        return replace(self, limits_mm=limits, axis_outputs={n: tuple(o) for n, o in raw_ax.items()})

# ---------------------------------------------------------------------------------------- interlocks
class Interlock:
    """One rule. ``check`` latches through the supervisor; ``still_present`` says why a reset may
    not clear its fault; ``act`` puts the fault's outputs at its safe action."""

    fault = ""

    def __init__(self, name: str, settings, sup: "SafetySupervisor"):
        self.name = name
        self.s = settings
        self.sup = sup

    def check(self, k: int) -> None:
        pass

    def still_present(self, f: "Fault", k: int) -> str | None:
        return None

    def act(self, f: "Fault", u: list, k: int) -> None:
        sup = self.sup
        for i in f.outputs_i:
            u[i] = sup.safe[i]


class Watchdog(Interlock):
    fault = "watchdog"

    def count(self, k: int, requested, controlled: bool) -> None:
        sup = self.sup
        if requested is None and controlled:
            sup.missed += 1
            if sup.missed >= self.s.samples:
                sup.latch(k, self, "", f"no command for {sup.missed} samples (limit {self.s.samples})", sup.outputs)
        elif requested is not None:
            sup.missed = 0


class BusIntrusion(Interlock):
    """Reads the dispatcher's count of frames on gateway-only ids (:meth:`SafetySupervisor.watch_bus`)."""

    fault = "bus_intrusion"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self.disp = None
        self._seen = 0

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


class StaleInputs(Interlock):
    fault = "stale_sensor"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self._watch = [(n, sup.inputs[n], settings.feeds[n]) for n in settings.feeds]

    def check(self, k: int) -> None:
        silent = self.sup.silent
        for name, drv, outs in self._watch:
            if silent[name] >= drv.stale_after_samples:
                self.sup.latch(k, self, name, f"{name} ({drv.message}) silent for {silent[name]} samples "
                                              f"(limit {drv.stale_after_samples})", outs)

    def still_present(self, f, k):
        drv = self.sup.inputs[f.source]
        if self.sup.silent[f.source] >= drv.stale_after_samples:
            return f"{f.source} is still silent"
        return None


class ForceLimit(Interlock):
    fault = "force_limit"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self.drv = sup.inputs[settings.input]
        self.vel = sup.inputs[settings.velocity_input] if settings.velocity_input else None
        self._stopping = settings.stopping         # built once: the property makes a new model per call
        self.predicted_N = 0.0
        self._retracting = False
        # which force, chosen once: -1 a load cell; 0-2 a dynamometer component; 3 lateral; 4 magnitude
        self._axis = FORCE_COMPONENTS.index(settings.component) if hasattr(self.drv, "forces_N") else -1

    def force_N(self) -> float:
        if self._axis < 0:
            return self.drv.force_N
        f = self.drv.forces_N
        if self._axis < 3:
            return abs(f[self._axis])
        fx, fy, fz = f
        return math.hypot(fx, fy) if self._axis == 3 else math.sqrt(fx * fx + fy * fy + fz * fz)

    def check(self, k: int) -> None:
        if self.drv.last_k is None:
            return
        s = self.s
        F = self.force_N()
        pred = F
        stopping = self._stopping
        if stopping is not None and self.vel.last_k is not None:
            pred = max(F, stopping.force_after_N(F, self.vel.velocity_mm_s, s.retract_V))
        self.predicted_N = pred
        if pred > s.max_N:
            what = (f"force {F:.0f} N above {s.max_N:g} N" if F > s.max_N else
                    f"force {F:.0f} N at {self.vel.velocity_mm_s:.3f} mm/s would reach {pred:.0f} N while stopping, "
                    f"above {s.max_N:g} N")
            if self.sup.latch(k, self, "", f"{self.name}: {what}", s.outputs) and s.retract_V:
                self._retracting = True
                self.sup.event(k, "retract", f"{self.name}: {', '.join(s.outputs)} at {s.retract_V:g} V until the force "
                                             f"is below {s.release_N:g} N")

    def act(self, f, u, k):
        s = self.s
        if self._retracting and self.force_N() < s.release_N:
            self._retracting = False
            self.sup.event(k, "retract", f"{self.name}: force {self.force_N():.0f} N below {s.release_N:g} N, retract ended; "
                                         f"{', '.join(s.outputs)} safe")
        sup = self.sup
        for i in f.outputs_i:
            u[i] = s.retract_V if self._retracting else sup.safe[i]

    def still_present(self, f, k):
        if self._retracting:
            return f"still retracting (force {self.force_N():.0f} N, release below {self.s.release_N:g} N)"
        if self.force_N() > self.s.max_N:
            return f"force still {self.force_N():.0f} N"
        return None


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
            x = self.sup.inputs[name].position_mm
            if x < lo or x > hi:
                self.outside[name] = 1 if x > hi else -1
                if name not in self.recovering:
                    self.sup.latch(k, self, name, f"{name} at {x:.3f} mm outside [{lo:g}, {hi:g}] mm", self.sup.outputs)
            else:
                self.recovering.discard(name)

    def block_outward(self, u: list, k: int) -> None:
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

    def cleared(self, f) -> None:
        self.recovering.add(f.source)


#: kind -> (settings class, interlock class). A new interlock is one class and one entry here.
INTERLOCKS = {
    "watchdog": (WatchdogSettings, Watchdog),
    "stale_inputs": (StaleInputsSettings, StaleInputs),
    "force_limit": (ForceLimitSettings, ForceLimit),
    "speed_limit": (SpeedLimitSettings, SpeedLimit),
    "soft_limits": (SoftLimitsSettings, SoftLimits),
    "bus_intrusion": (BusIntrusionSettings, BusIntrusion),
}


@dataclass(frozen=True)
class InterlockSpec:
    name: str
    kind: str
    settings: object


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]`` of a rig file: ``resettable``, ``resume_slew_V_per_s`` and one
    ``[safety.<name>]`` table per interlock (``kind`` one of :data:`INTERLOCKS`; a table named
    after its kind may leave ``kind`` out). A rig always has a watchdog, a stale-input rule and a
    bus-intrusion rule."""

    interlocks: tuple = ()
    resettable: tuple = FAULT_KINDS
    resume_slew_V_per_s: float = DEFAULT_RESUME_SLEW_V_PER_S

    @classmethod
    def from_section(cls, sec: Section, inputs: dict[str, str], outputs: tuple[str, ...]) -> "SafetyConfig":
        """``inputs``: input driver name -> kind; ``outputs``: DAC names."""
        io = RigIO(dict(inputs), tuple(outputs))
        res = sec.get_any("resettable", list(FAULT_KINDS))
        if not isinstance(res, list) or any(r not in FAULT_KINDS for r in res):
            raise ConfigError(sec.key("resettable"), f"expected a list from {', '.join(FAULT_KINDS)}, got {res!r}")
        slew = sec.get_float("resume_slew_V_per_s", DEFAULT_RESUME_SLEW_V_PER_S, above=0.0, maxval=500.0)
        specs = []
        for name in list(sec._data):  # noqa: SLF001 - the table's own keys are the interlock names
            if name in ("resettable", "resume_slew_V_per_s"):
                continue
            raw = sec._data[name]     # noqa: SLF001
            if not isinstance(raw, dict):
                raise ConfigError(sec.key(name), f"unknown key; allowed here: resettable, resume_slew_V_per_s, "
                                                 f"and one [safety.<name>] table per interlock (kind: {', '.join(INTERLOCKS)})")
            t = sec.get_section(name)
            if t.has("kind") or name not in INTERLOCKS:
                kind = t.get_str("kind", choices=tuple(INTERLOCKS))
            else:
                kind = name
            settings_cls, _ = INTERLOCKS[kind]
            specs.append(InterlockSpec(name, kind, t.load(settings_cls, io, skip=("kind",))))
        sec.finish()
        kinds = [s.kind for s in specs]
        for once in ("watchdog", "stale_inputs", "bus_intrusion"):
            if kinds.count(once) > 1:
                raise ConfigError(sec.path, f"a rig has one {once} interlock, got {kinds.count(once)}")
        if "watchdog" not in kinds:
            specs.insert(0, InterlockSpec("watchdog", "watchdog", load(WatchdogSettings, {}, "safety.watchdog", io)))
        if "stale_inputs" not in kinds:
            specs.insert(1, InterlockSpec("stale_inputs", "stale_inputs", load(StaleInputsSettings, {}, "safety.stale_inputs", io)))
        if "bus_intrusion" not in kinds:
            specs.insert(2, InterlockSpec("bus_intrusion", "bus_intrusion",
                                          load(BusIntrusionSettings, {}, "safety.bus_intrusion", io)))
        return cls(tuple(specs), tuple(res), slew)

    def of_kind(self, kind: str) -> list:
        return [s.settings for s in self.interlocks if s.kind == kind]

    @property
    def watchdog_samples(self) -> int:
        return self.of_kind("watchdog")[0].samples

    @property
    def feeds(self) -> dict:
        return self.of_kind("stale_inputs")[0].feeds


@dataclass
class Event:
    k: int
    kind: str
    detail: str
    latched: bool = False

    def to_dict(self) -> dict:
        return {"k": self.k, "kind": self.kind, "detail": self.detail, "latched": self.latched}


@dataclass
class Fault:
    kind: str
    source: str
    k: int
    detail: str
    outputs: frozenset
    outputs_i: tuple = ()
    interlock: Interlock | None = field(default=None, repr=False)

    @property
    def key(self) -> str:
        return self.kind if not self.source else f"{self.kind}:{self.source}"


class SafetySupervisor:
    """Owns all safety state: the interlocks, the latched faults, silence counts, the watchdog's
    count, the resume slew."""

    def __init__(self, cfg: SafetyConfig, outputs: tuple[str, ...], limits_V: dict[str, float],
                 safe_V: dict[str, float], inputs: dict, sample_period_s: float = 1e-3,
                 quantum_V: dict[str, float] | None = None):
        """``quantum_V``: each DAC's volts per code. The resume slew steps in whole codes, so the
        quantised output the DAC applies never steps by more than the slew limit either."""
        self.cfg = cfg
        self.outputs = outputs
        self.n = len(outputs)
        self.limit = [limits_V[o] for o in outputs]
        self.safe = [safe_V[o] for o in outputs]
        self.index = {o: i for i, o in enumerate(outputs)}
        self.inputs = inputs
        self.latched: dict[str, Fault] = {}
        self.events: list[Event] = []          # drained by the service (record, status)
        self.event_counts: dict[str, int] = {k: 0 for k in EVENT_KINDS}
        self.missed = 0                        # consecutive samples without a valid command
        self.last_applied = list(self.safe)
        self.clipped = [False] * self.n
        self.faults_word = 0
        self._clamping = [False] * self.n
        self._nonfinite = [False] * self.n
        #: samples served since each input's last frame (a slot skipped after a stall sent no SYNC,
        #: so it does not count against the device)
        self.silent: dict[str, int] = {n: 0 for n in inputs}
        self.interlocks = [INTERLOCKS[s.kind][1](s.name, s.settings, self) for s in cfg.interlocks]
        self.watchdog = next(i for i in self.interlocks if isinstance(i, Watchdog))
        self._checks = [i for i in self.interlocks if not isinstance(i, Watchdog)]
        self._soft = [i for i in self.interlocks if isinstance(i, SoftLimits)]
        self._bus = next(i for i in self.interlocks if isinstance(i, BusIntrusion))
        # bumpless resume: per output, slewing from what was applied towards the request
        slew = cfg.resume_slew_V_per_s * sample_period_s
        q = quantum_V or {}
        self.slew_V = [math.floor(slew / q[o] + 1e-9) * q[o] if q.get(o) else slew for o in outputs]
        self._slewing = [False] * self.n
        self._held_prev = [False] * self.n
        self._latch_changes = 0                # bumped on every latch and clear: held is recomputed then only
        self._held_seen = 0
        self.T = sample_period_s
        self._went_silent: dict[str, tuple] = {}
        self._untrusted: set[str] = set()      # jumped: not trusted until a reset has told the controller
        self.held: dict[str, str] = {}         # output -> the fault holding it (only changes on transitions)
        self._resumed = False

    # ------------------------------------------------------------------ events
    def event(self, k: int, kind: str, detail: str, latched: bool = False) -> None:
        """Record an intervention (also the service's own: overruns, controllers, out of step)."""
        self.events.append(Event(k, kind, detail, latched))
        self.event_counts[kind] += 1
        n = self.event_counts[kind]
        # a fault (latched) is a WARNING; the routine events (a controller connected, an overrun, a
        # heartbeat out of step, a reset) are INFO: counted, in the record and `hil status`, shown with -v
        say = log.warning if latched else log.info
        if kind in QUIET_KINDS and n > 1:
            if n & (n - 1) == 0:            # the 2nd, 4th, 8th, ... so a stalling VM cannot flood the log
                say("safety [%s]: %d so far (latest at sample %d: %s)", kind, n, k, detail)
            return
        say("safety [%s] at sample %d: %s", kind, k, detail)

    def latch(self, k: int, interlock: Interlock, source: str, detail: str, outputs) -> bool:
        """Latch ``interlock``'s fault (once); True when it is new."""
        f = Fault(interlock.fault, source, k, detail, frozenset(outputs), tuple(self.index[o] for o in outputs), interlock)
        if f.key in self.latched:
            return False
        self.latched[f.key] = f
        self._latch_changes += 1
        self.event(k, f.kind, detail, latched=True)
        return True

    # ------------------------------------------------------------------ inputs
    def observe_inputs(self, k: int) -> tuple[int, int, int]:
        """Count silence after sample ``k``'s measurements: (live inputs late, inputs never heard,
        inputs heard before but not this sample). An encoder that comes back from silence further
        from where it went silent than its speed limit allows (a restarted device) is an
        ``input_jump`` event, and its stale fault is latched if it was not: its outputs stay held
        until a reset, whose next sample tells the controller ``resumed``."""
        silent = self.silent
        late = never = old = 0
        for name, d in self.inputs.items():
            if d.last_k == k:
                if silent[name]:
                    self._returned(k, name, d, silent[name])
                silent[name] = 0
            elif d.every_samples > 1 and d.last_k is not None and k - d.last_k < d.every_samples:
                continue                        # a periodic input between its reports: not silent
            else:
                if silent[name] == 0 and d.last_k is not None and hasattr(d, "position_mm"):
                    self._went_silent[name] = (d.position_mm, d.velocity_mm_s)   # where it fell silent
                if d.last_k is None:
                    never += 1                  # absent: no frame ever (a CNC without its dynamometer)
                else:
                    old += 1
                if silent[name] < d.stale_after_samples:
                    late += 1                   # live, but its answer to this SYNC has not come
                silent[name] += 1
        return late, never, old

    def _returned(self, k: int, name: str, d, gap: int) -> None:
        x0 = self._went_silent.pop(name, None)
        if x0 is None or gap < d.stale_after_samples:
            return
        x0, v0 = x0
        jump = d.position_mm - x0
        # its outputs went safe while it was silent: from v0 the axis coasts to rest within COAST_S
        allowed = abs(v0) * min((gap + 1) * self.T, COAST_S) + JUMP_COUNTS * getattr(d, "resolution_mm", 0.0)
        if abs(jump) > allowed:
            self.event(k, "input_jump", f"{name} came back after {gap} silent samples {jump:+.4f} mm from where it went "
                                        f"silent at {v0:+.3f} mm/s (it could coast {allowed:.4f} mm): a restarted "
                                        f"device? its outputs are held until a reset")
            stale = next((i for i in self._checks if isinstance(i, StaleInputs)), None)
            outs = self.cfg.feeds.get(name, self.outputs)
            if stale is not None:
                self.latch(k, stale, name, f"{name} jumped {jump:+.4f} mm after {gap} silent samples", outs)
            self._untrusted.add(name)

    def watch_bus(self, dispatcher) -> None:
        """The ``bus_intrusion`` interlock reads ``dispatcher``'s foreign-frame counts."""
        self._bus.disp = dispatcher

    def mark_absent(self, name: str) -> None:
        """An input that did not answer the join: stale from the start (not waited for)."""
        self.silent[name] = self.inputs[name].stale_after_samples

    def is_live(self, name: str) -> bool:
        return self.silent[name] < self.inputs[name].stale_after_samples

    # ------------------------------------------------------------------ per sample
    def take_resumed(self) -> bool:
        """True once after a reset released held outputs: the controller must re-initialise."""
        r, self._resumed = self._resumed, False
        return r

    def check(self, k: int, requested: list | None, controlled: bool = True) -> list[float]:
        """Volts to apply at sample ``k`` for the ``requested`` command (None: none came).

        ``controlled``: a controller is connected. Without one every output is safe, and the
        watchdog does not count (no controller is not a fault; a controller that stops is)."""
        # 1. interlocks on the measurements
        for il in self._checks:
            il.check(k)
        # 2. the command, or the watchdog
        self.watchdog.count(k, requested, controlled)
        if requested is None and not controlled:
            u = list(self.safe)
        elif requested is None:
            u = list(self.last_applied)
        else:
            u = [0.0] * self.n
            for i in range(self.n):
                v = requested[i]
                if not (isinstance(v, (int, float)) and math.isfinite(v)):
                    if not self._nonfinite[i]:
                        self.event(k, "non_finite", f"{self.outputs[i]} = {v!r} refused, safe {self.safe[i]:g} V applied")
                    self._nonfinite[i] = True
                    u[i] = self.safe[i]
                    continue
                self._nonfinite[i] = False
                lim = self.limit[i]
                if v > lim or v < -lim:
                    if not self._clamping[i]:
                        self.event(k, "clamped", f"{self.outputs[i]} = {v:.3f} V clamped to +-{lim:g} V")
                    self._clamping[i] = True
                    self.clipped[i] = True
                    v = lim if v > 0 else -lim
                else:
                    self._clamping[i] = False
                    self.clipped[i] = False
                u[i] = v
        # 3. which outputs a latched fault holds (changes only when a fault latches or clears);
        # one released since then starts to slew
        if self._held_seen != self._latch_changes:
            self._held_seen = self._latch_changes
            held = [False] * self.n
            for f in self.latched.values():
                for i in f.outputs_i:
                    held[i] = True
            self._update_held(held)
        # 4. bumpless resume: a released output slews from what was applied towards the request
        if any(self._slewing):
            for i in range(self.n):
                if self._slewing[i]:
                    step = self.slew_V[i]
                    prev = self.last_applied[i]
                    if abs(u[i] - prev) <= step:
                        self._slewing[i] = False
                    else:
                        u[i] = prev + (step if u[i] > prev else -step)
        # 5. latched faults hold their outputs at their safe action
        word = 0
        for f in self.latched.values():
            word |= FAULT_BITS[f.kind]
            f.interlock.act(f, u, k)
        for il in self._soft:        # soft limit after a reset: no command further out
            il.block_outward(u, k)
        self.faults_word = word
        self.last_applied = u
        return u

    def _update_held(self, held: list) -> None:
        if held == self._held_prev:
            return
        for i in range(self.n):
            if self._held_prev[i] and not held[i]:
                self._slewing[i] = True       # released: slew from the safe value it held
        self._held_prev = held
        self.held = {self.outputs[i]: next(f.key for f in self.latched.values() if i in f.outputs_i)
                     for i in range(self.n) if held[i]}

    def all_safe(self) -> list[float]:
        return list(self.safe)

    # ------------------------------------------------------------------ reset
    def reset(self, k: int) -> dict:
        """Clear the latched faults the rig allows and whose cause is gone; say why the rest stay."""
        cleared, kept = [], {}
        for key, f in list(self.latched.items()):
            if f.kind not in self.cfg.resettable:
                kept[key] = "this rig does not allow it to be cleared"
                continue
            still = f.interlock.still_present(f, k)
            if still:
                kept[key] = still
                continue
            del self.latched[key]
            self._latch_changes += 1
            cleared.append(key)
            if isinstance(f.interlock, SoftLimits):
                f.interlock.cleared(f)
        if "watchdog" in cleared:
            self.missed = 0
        for key in cleared:
            if key.startswith("stale_sensor:"):
                self._untrusted.discard(key.partition(":")[2])
        if cleared:
            self._resumed = True
        self.event(k, "reset", f"cleared {cleared or 'nothing'}" + (f"; kept {kept}" if kept else ""))
        return {"cleared": cleared, "kept": kept}

    def status(self) -> dict:
        return {"latched": {k: {"kind": f.kind, "since_k": f.k, "detail": f.detail, "outputs": sorted(f.outputs)}
                            for k, f in self.latched.items()},
                "held": dict(self.held),
                "untrusted_inputs": sorted(self._untrusted),
                "missed_commands_in_a_row": self.missed,
                "event_counts": {k: v for k, v in self.event_counts.items() if v}}
