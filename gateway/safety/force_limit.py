"""``force_limit``: a force input above ``max_N``, or a force that stopping now would reach above
it (the stopping model), stops its outputs; optionally a retract."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from drivers.errors import ConfigError
from hilconf import setting
from hilconf.units import P_ATM_MPA

from .base import Interlock, RigIO, at, interlock, need_input, need_outputs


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
        need_input(at(path, "input"), self.input, io, ("load_cell", "dynamometer"))
        component = self.component
        if io.inputs[self.input] == "dynamometer":
            component = component or "lateral"
        elif component is not None:
            raise ConfigError(at(path, "component"), f"{self.input!r} is a load cell: it has one force, no component")
        if self.velocity_input is not None:
            need_input(at(path, "velocity_input"), self.velocity_input, io, ("encoder",))
            for key in _STOP_KEYS:
                if getattr(self, key) is None:
                    raise ConfigError(at(path, key), "is required with a velocity_input (the stopping model)")
        else:
            given = [key for key in _STOP_KEYS if getattr(self, key) is not None]
            if given:
                raise ConfigError(at(path, given[0]), "belongs to the stopping model, which needs a velocity_input")
        if self.retract_V and self.release_N is None:
            raise ConfigError(at(path, "release_N"), "a retract_V needs the release_N below which the retract ends")
        if self.release_N is not None and self.release_N > self.max_N:
            raise ConfigError(at(path, "release_N"), f"{self.release_N:g} N is above max_N {self.max_N:g} N")
        return replace(self, component=component, outputs=need_outputs(at(path, "outputs"), self.outputs, io),
                       release_N=self.release_N if self.release_N is not None else 0.0)

    @property
    def stopping(self) -> StoppingModel | None:
        if self.velocity_input is None:
            return None
        return StoppingModel(tau_s=self.stop_tau_s, gain_mm_s_per_V=self.stop_gain_mm_s_per_V, delay_s=self.stop_delay_s,
                             plunger_area_mm2=math.pi * (self.plunger_diameter_mm / 2.0) ** 2,
                             air_p0l0_MPa_mm=self.air_p0_MPa * self.min_air_layer_mm, friction_N=self.plunger_friction_N)


@interlock("force_limit", ForceLimitSettings)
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
