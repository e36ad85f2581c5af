"""Micro end-milling forces (Paper II): a mechanistic model on the instantaneous chip load.

The tool (``flutes`` flutes, ``helix_deg`` helix, diameter ``tool_diameter_mm``) slots along the
path it travels, so the half of the tool facing its direction of travel is in the material. The
engaged length (the depth of cut ``d``) is split into ``axial_divisions`` slices of height
``dz = d / N_d``; each flute edge in slice j lags the tool-bottom edge by ``z_j tan(helix) / R``.

For flute i in slice j at angle ``theta`` from the tool's direction of travel (Paper II eq. 6-12):

    f_t   = 60 |v| / (N_s N_f)                 feed per tooth, mm (|v| in mm/s, N_s in rpm)
    h     = f_t cos(theta)                     chip thickness, mm; sigma = 1 when h > 0 (eq. 10)
    V     = pi D N_s                           cutting speed, mm/min (as in eq. 19: 2 pi R_t N_s)
    F_K   = K_K h^(alpha_K) d^(beta_K) V^(gamma_K) * (h dz)     for K in C, T, L  (eq. 6, 9)
    F_x'  = sum(-F_T cos(theta) + F_C sin(theta)),  F_y' = sum(-F_T sin(theta) - F_C cos(theta)),
    F_z   = sum(-F_L)                                             (eq. 12)

(x', y') is the frame of the direction of travel; the forces are rotated into machine x, y. They are
the forces on the tool (Paper II's sign convention), in N. The chip load uses the tool's *actual*
motion, so the force follows what the axes do, not what the interpolator asked: the feed per tooth
is the tool's advance over the last tooth period, ``|p(t) - p(t - 60 / (N_s N_f))|``, along its
direction (:meth:`MillingProcess.forces_advance`), which is eq. (7)'s ``V_r / (N_s N_f)`` at a
constant feed and, when the feed varies, what a flute really removes (the material the previous
flute left). A velocity ripple faster than the tooth period (the error-space law's voltage
alternates at the Nyquist rate on the encoder's quantisation) averages out of the chip, as it does
on a machine; an instantaneous-velocity chip would turn it into a force ripple no cut has.

Two readings of the printed text, chosen here and stated:
- eq. (8) prints ``V = (D_t/2) N_s``; eq. (19) uses ``2 pi R_t N_s``, the cutting speed. We use the latter.
- eq. (11) prints ``dz^(beta+1)``, which would make the total force scale as ``N_d^-beta`` with the
  number of slices; eq. (6) and (19) give ``d^beta dz`` (depth of cut to the beta, chip area
  ``h dz``), which sums to a force independent of ``N_d``. We use eq. (6).

The tool diameter and the number of slices are not given in the paper: 1.0 mm and 10 by default.
The force does not load the feed drives (as in Paper II's simulation).

**Spindle and depth from the wire.** On a rig with the ``CNC_SPINDLE`` outputs (the spindle
drive's speed input, the Z stage's position command), the cut's spindle speed and depth are the
machine's, sample by sample (:meth:`MillingProcess.set_cut`; the spindle drive and the Z stage
are :class:`virtual_hw.cnc.Toolhead`): the depth is the tool's tip below ``surface_z_mm``, no
force above it. What this model leaves out, stated: the stock is not tracked (everywhere below the
surface is full slotting, so a second pass over an already-cut slot cuts again), a plunge (Z
motion alone) makes no chip and no axial force, and a tool moving in the stock with the spindle
below ``min_cutting_rpm`` is not cut physics: the virtual dynamometer then reads full scale
against the motion (a crash, counted), which is what trips the tool-breakage interlock on a real
machine.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from drivers.errors import ConfigError
from hilconf import derived, setting

#: Paper II cutting coefficients (graphite-epoxy composite, AlTiN-coated 4-flute end mill).
PAPER2_COEFFS = {
    "K_C": 1.06e5, "K_T": 3.02e5, "K_L": 2.79e3,
    "alpha_C": 0.959, "alpha_T": 1.91, "alpha_L": -6.72e-2,
    "beta_C": 1.05, "beta_T": 1.58, "beta_L": 0.933,
    "gamma_C": 0.320, "gamma_T": 0.263, "gamma_L": -0.504,
}


#: Where the tool starts (``[devices.milling] start``).
STARTS = ("in_cut", "up")


@dataclass(frozen=True)
class MillingParams:
    enabled: bool = setting(False, doc="cut: the dynamometer node answers")
    tool_diameter_mm: float = setting(1.0, unit="mm", above=0.0, maxval=50.0)
    flutes: int = setting(4, minval=1, maxval=12)
    helix_deg: float = setting(40.0, unit="deg", minval=0.0, maxval=60.0)
    spindle_rpm: float = setting(7000.0, unit="rpm", above=0.0, maxval=200_000.0,
                                 doc="the spindle's speed (at the start, where the rig has a spindle output)")
    depth_of_cut_mm: float = setting(0.5, unit="mm", above=0.0, maxval=20.0,
                                     doc="the depth of cut (at the start, where the rig has a Z output)")
    axial_divisions: int = setting(10, minval=1, maxval=200, doc="slices of the helical edge")
    noise_N: float = setting(0.02, unit="N", minval=0.0, maxval=50.0, doc="dynamometer noise (1 sigma)")
    start: str = setting("in_cut", choices=STARTS,
                         doc="in_cut: the tool starts depth_of_cut_mm deep in its slot, the spindle at spindle_rpm "
                             "(Paper II's runs); up: at the Z output's safe position, the spindle stopped (a "
                             "part program's start). Only with the CNC_SPINDLE outputs")
    surface_z_mm: float = setting(0.0, unit="mm", minval=-1000.0, maxval=1000.0, doc="Z of the stock's top (Z stage coordinates)")
    spindle_accel_rpm_s: float = setting(50_000.0, unit="rpm/s", above=0.0, maxval=1e7, doc="the spindle drive's speed ramp")
    spindle_step_rpm: float = setting(1.0, unit="rpm", above=0.0, maxval=1000.0,
                                      doc="the spindle drive's setpoint resolution (its frequency step)")
    min_cutting_rpm: float = setting(1000.0, unit="rpm", above=0.0, maxval=100_000.0,
                                     doc="below it a tool moving in the stock does not cut: the dynamometer reads full scale")
    z_tau_s: float = setting(0.005, unit="s", above=0.0, maxval=1.0, doc="the Z stage's positioning time constant")
    z_max_mm_s: float = setting(20.0, unit="mm/s", above=0.0, maxval=1000.0, doc="the Z stage's speed limit")
    z_step_mm: float = setting(0.001, unit="mm", above=0.0, maxval=1.0, doc="the Z stage's step (its command resolution)")
    coefficients: tuple = derived(tuple(sorted(PAPER2_COEFFS.items())), doc="Paper II's force coefficients")
    spindle_rpm_per_V: float | None = derived(None, doc="from the rig's dac driver on CNC_SPINDLE.u_spindle (per_V)")
    z_mm_per_V: float | None = derived(None, doc="from the rig's dac driver on CNC_SPINDLE.u_z (per_V)")
    z_safe_mm: float | None = derived(None, doc="the Z output's safe position (its safe_V x per_V)")

    def check(self, ctx: tuple, path: str) -> "MillingParams":
        """``ctx``: the rig's DacConfig of u_spindle and of u_z (each None where absent)."""
        sp, z = ctx
        if (sp is None) != (z is None):
            raise ConfigError(path, "a milling rig has both CNC_SPINDLE outputs (u_spindle and u_z) or neither")
        if sp is None:
            if self.start != "in_cut":
                raise ConfigError(f"{path}.start", "'up' needs the CNC_SPINDLE outputs (u_spindle, u_z): without "
                                                   "them the tool stays in the cut")
            return self
        for c, unit in ((sp, "rpm"), (z, "mm")):
            if c.per_V is None or c.per_V_unit != unit:
                raise ConfigError("drivers", f"the dac driver on CNC_SPINDLE.{c.signal} needs per_V with "
                                             f"per_V_unit = \"{unit}\" (what one volt means at the device)")
        return replace(self, spindle_rpm_per_V=sp.per_V, z_mm_per_V=z.per_V, z_safe_mm=z.safe_V * z.per_V)




class MillingProcess:
    """Forces on the tool for a tool moving at (vx, vy) mm/s at time t s."""

    def __init__(self, p: MillingParams):
        self.p = p
        self._c = dict(p.coefficients)
        self._e = {K: self._c[f"alpha_{K}"] + 1.0 for K in "CTL"}
        self._phase0 = 0.0                     # keeps the edges' angle continuous when the speed changes
        self.rpm, self.depth_mm = None, None
        self.set_cut(p.spindle_rpm, p.depth_of_cut_mm, 0.0)

    def set_cut(self, rpm: float, depth_mm: float, t_s: float) -> bool:
        """The spindle speed (rpm) and depth of cut (mm) from time ``t_s`` on; False when unchanged
        (nothing recomputed: the constant cut costs nothing per sample)."""
        if rpm == self.rpm and depth_mm == self.depth_mm:
            return False
        p, c = self.p, self._c
        R = p.tool_diameter_mm / 2.0
        dz = depth_mm / p.axial_divisions
        z = (np.arange(p.axial_divisions) + 0.5) * dz
        lag = z * math.tan(math.radians(p.helix_deg)) / R
        flute = 2.0 * math.pi * np.arange(p.flutes) / p.flutes
        self._base = (flute[:, None] - lag[None, :]).ravel()          # edge angles at t = 0, rad
        omega = 2.0 * math.pi * rpm / 60.0                            # rad/s
        if self.rpm is not None:
            self._phase0 += (self._omega - omega) * t_s
        self._omega = omega
        V = math.pi * p.tool_diameter_mm * rpm                        # cutting speed, mm/min
        d = depth_mm
        # F_K = k_K * h^(alpha_K + 1), with k_K = K_K d^beta_K V^gamma_K dz
        self._k = {K: c[f"K_{K}"] * d ** c[f"beta_{K}"] * V ** c[f"gamma_{K}"] * dz for K in "CTL"}
        self._tooth_s = 60.0 / (rpm * p.flutes)                       # time per tooth, s
        self.rpm, self.depth_mm = rpm, depth_mm
        return True

    def feed_per_tooth_mm(self, speed_mm_s: float) -> float:
        return speed_mm_s * self._tooth_s

    @property
    def tooth_period_s(self) -> float:
        return self._tooth_s

    def forces(self, t_s: float, vx: float, vy: float) -> tuple[float, float, float]:
        """(F_x, F_y, F_z) on the tool, N, at a constant feed (vx, vy) mm/s."""
        return self.forces_advance(t_s, vx * self._tooth_s, vy * self._tooth_s)

    def forces_advance(self, t_s: float, dx_mm: float, dy_mm: float) -> tuple[float, float, float]:
        """(F_x, F_y, F_z) on the tool, N, for an advance (dx, dy) mm over the last tooth period
        (the feed per tooth and its direction). No motion, no chip, no force."""
        f_t = math.hypot(dx_mm, dy_mm)
        if f_t < 1e-12:
            return 0.0, 0.0, 0.0
        vx, vy, speed = dx_mm, dy_mm, f_t
        psi = math.atan2(vy, vx)
        theta = self._base + (self._omega * t_s + self._phase0 - psi)
        c = np.cos(theta)
        engaged = c > 0.0
        if not engaged.any():
            return 0.0, 0.0, 0.0
        c = c[engaged]
        s = np.sin(theta[engaged])
        h = f_t * c
        FC = self._k["C"] * h ** self._e["C"]
        FT = self._k["T"] * h ** self._e["T"]
        FL = self._k["L"] * h ** self._e["L"]
        fx_p = float(np.sum(-FT * c + FC * s))
        fy_p = float(np.sum(-FT * s - FC * c))
        fz = float(-np.sum(FL))
        cp, sp = vx / speed, vy / speed
        return cp * fx_p - sp * fy_p, sp * fx_p + cp * fy_p, fz

    def max_normal_force_per_rev(self, speed_mm_s: float, psi: float = 0.0, samples: int = 720) -> float:
        """Largest in-plane force over one spindle revolution at a constant feed (Paper II F_n^max), N."""
        rev = 60.0 / self.rpm
        vx, vy = speed_mm_s * math.cos(psi), speed_mm_s * math.sin(psi)
        return max(math.hypot(*self.forces(rev * i / samples, vx, vy)[:2]) for i in range(samples))
