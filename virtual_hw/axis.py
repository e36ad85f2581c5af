"""A feed-drive axis, ``tau x'' + x' = K u - Ff(x')``, integrated exactly over each period.

Units: x in mm, x' in mm/s, u in V, K in (mm/s)/V, tau in s, and the friction Ff in mm/s (the
velocity it costs, as in Papers I-III).

Without friction the step is the exact zero-order-hold solution of the linear ODE (the matrix
exponential of the continuous model, written out in closed form), so it matches a continuous-time
integration to rounding error.

With friction the period is split into ``substeps``. Over each, the viscous part is integrated
exactly with the linear part, and the Coulomb + Stribeck level is held at its value at the start
of the substep. A velocity zero crossing inside a substep is found in closed form; the axis stops
there and then either sticks (the drive ``|K u|`` does not exceed the static level, Karnopp's
stick condition) or breaks away in the direction of the drive. A stuck axis stays exactly where it
is until the drive exceeds the static level, so it never chatters around zero speed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hilconf import SettingsError, setting


@dataclass(frozen=True)
class FrictionParams:
    """Coulomb + viscous + Stribeck friction, as a velocity (mm/s).

    ``Ff(v) = sign(v) (Fc + (Fs - Fc) exp(-(v/vs)^2)) + b v`` while slipping; ``|Ff| <= Fs`` at rest.
    Defaults for the table-top CNC: 0.12 mm/s Coulomb (0.064 V on an axis with K = 1.88), 0.20 mm/s
    static (0.106 V break-away), 0.5 mm/s Stribeck velocity, no extra viscous term. They are not
    from the papers (which treat friction as an unknown disturbance the IMP rejects): they are
    small against the 8 mm/s feeds, large enough to show stick-slip at axis reversals. The
    viscous term defaults to 0 because the model's own ``x'`` term already is the (normalised)
    viscous damping: an extra ``b x'`` only rescales the identified tau and K by 1/(1+b).
    """

    enabled: bool = setting(True)
    coulomb_mm_s: float = setting(0.12, unit="mm/s", minval=0.0, maxval=100.0, doc="Coulomb level Fc")
    static_mm_s: float = setting(0.20, unit="mm/s", minval=0.0, maxval=100.0, doc="static (break-away) level Fs >= Fc")
    stribeck_mm_s: float = setting(0.5, unit="mm/s", above=0.0, maxval=100.0, doc="Stribeck velocity vs")
    viscous: float = setting(0.0, unit="1", minval=0.0, maxval=10.0, doc="extra viscous term b")

    def __post_init__(self):
        if self.static_mm_s < self.coulomb_mm_s:
            raise SettingsError("static_mm_s", f"{self.static_mm_s} is below coulomb_mm_s = {self.coulomb_mm_s}; "
                                               "the static (break-away) level must be >= the Coulomb level")



class FeedDriveAxis:
    """One axis. State: ``x_mm``, ``v_mm_s``, ``stuck``. :meth:`step` advances one period."""

    def __init__(self, tau_s: float, K: float, period_s: float, friction: FrictionParams | None = None,
                 substeps: int = 2, x0_mm: float = 0.0):
        if tau_s <= 0 or period_s <= 0 or substeps < 1:
            raise ValueError("tau_s and period_s must be > 0 and substeps >= 1")
        self.tau = tau_s
        self.K = K
        self.T = period_s
        self.fr = friction or FrictionParams(enabled=False)
        self.friction_on = self.fr.enabled and (self.fr.static_mm_s > 0 or self.fr.viscous > 0)
        self.n = substeps if self.friction_on else 1
        self.h = period_s / self.n
        # exact-step constants
        self._E = math.exp(-period_s / tau_s)
        self._tauE = tau_s * (1.0 - self._E)
        b = self.fr.viscous if self.friction_on else 0.0
        self._1b = 1.0 + b
        self._ab = self._1b / tau_s               # viscous-augmented decay rate, 1/s
        self._Eh = math.exp(-self._ab * self.h)
        self._Gh = (1.0 - self._Eh) / self._ab
        self.x_mm = x0_mm
        self.v_mm_s = 0.0
        self.stuck = self.friction_on
        self.breakaways = 0

    def reset(self, x_mm: float = 0.0, v_mm_s: float = 0.0) -> None:
        self.x_mm, self.v_mm_s = x_mm, v_mm_s
        self.stuck = self.friction_on and v_mm_s == 0.0

    def step(self, u_V: float) -> None:
        """Advance one period with the voltage ``u_V`` held (zero-order hold)."""
        if not self.friction_on:
            vinf = self.K * u_V
            dv = self.v_mm_s - vinf
            self.x_mm += vinf * self.T + dv * self._tauE
            self.v_mm_s = vinf + dv * self._E
            return
        drive = self.K * u_V
        for _ in range(self.n):
            self._substep(drive, self.h, self._Eh, self._Gh)

    # ------------------------------------------------------------------ friction
    def _substep(self, drive: float, h: float, Eh: float, Gh: float) -> None:
        fr = self.fr
        v = self.v_mm_s
        if self.stuck or v == 0.0:
            if abs(drive) <= fr.static_mm_s:
                self.stuck, self.v_mm_s = True, 0.0
                return
            self.stuck = False
            self.breakaways += 1
            s = 1.0 if drive > 0 else -1.0
            level = fr.static_mm_s                  # Stribeck level at zero speed
        else:
            s = 1.0 if v > 0 else -1.0
            r = v / fr.stribeck_mm_s
            level = fr.coulomb_mm_s + (fr.static_mm_s - fr.coulomb_mm_s) * math.exp(-r * r)
        vinf = (drive - s * level) / self._1b
        if vinf * s >= 0.0:
            dv = v - vinf
            self.x_mm += vinf * h + dv * Gh
            self.v_mm_s = vinf + dv * Eh
            return
        # decelerating towards zero: where does v(t) = vinf + (v - vinf) e^{-a t} cross zero?
        a = self._ab
        t0 = math.log((v - vinf) / -vinf) / a if v != 0.0 else 0.0
        if t0 >= h:
            dv = v - vinf
            self.x_mm += vinf * h + dv * Gh
            self.v_mm_s = vinf + dv * Eh
            return
        dv = v - vinf
        self.x_mm += vinf * t0 + dv * (1.0 - math.exp(-a * t0)) / a
        self.v_mm_s = 0.0
        rest = h - t0
        if abs(drive) <= fr.static_mm_s:
            self.stuck = True
            return
        # breaks away again (a reversal): the rest of the substep from rest
        self.breakaways += 1
        s = 1.0 if drive > 0 else -1.0
        vinf = (drive - s * fr.static_mm_s) / self._1b
        E = math.exp(-a * rest)
        self.x_mm += vinf * rest - vinf * (1.0 - E) / a
        self.v_mm_s = vinf - vinf * E
