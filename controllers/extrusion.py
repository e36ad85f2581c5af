"""Paper III: the controller's own model of the FEF ram extruder, and the adaptive disturbance observer.

Units everywhere: mm, s, N, V (so mm/s, N/mm, MPa = N/mm^2); every name carries its unit.
This is the *controller's* model, written from the paper and the identified paste, not the virtual
rig's (``controllers`` never imports ``virtual_hw``); the two agree where they share the paper.

**Ram** (Paper III eq. 1): ``V_r' = -V_r / tau_r + (K_r / tau_r) V_c`` (friction left to the
disturbance), ``tau_r_s``, ``K_r_mm_s_per_V``.

**Force** (Li et al., eq. 2): ``F' = G0(F) (V_r - V_a0(F))``,
``G0(F) = (F - F_fp + A_p p_atm)^2 / (A_p p_0 l_0)`` in N/mm, with the identified bulk velocity
``V_a0(F) = max(0, slope F + offset)`` (``hil identify paste``: slope in (um/s)/N, offset in um/s).

**Disturbance** (eq. 3-5): what the nominal model misses, ``d = F' - G0 (V_r - V_a0)`` in N/s, is
estimated on line by the adaptive observer of eq. (8)-(10): ``F^' = G0(F)(V_r - V_a0(F)) + d^ +
K_obs (F - F^)``, ``d^ = w^T phi``, ``w^' = Gamma (phi (F - F^) - sigma w^)``, with the basis of
eq. (10) on the normalised force ``F / F_max`` and ram velocity ``V_r / V_max``:
``phi = [F2 V, F V, V, F3, F2, F, 1]``. Paper III's constants: ``K_obs = 100 1/s``, ``sigma = 0.1
1/s``, ``Gamma = 1e4 I7`` (their units follow from F in N and phi dimensionless, so they carry over
unchanged from the paper's SI units). In discrete time at the rig's period T: the force estimate
and the weights advance by forward Euler, the weights' leakage exactly (``exp(-Gamma sigma T)``).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from hilconf import SettingsError, setting
from hilconf.units import P_ATM_MPA
#: Paper III: the machine's force limit (N) and the ram's maximum velocity (mm/s): the observer's
#: normalisation, and the explicit MPC's domain edges.
F_MAX_N = 800.0
V_MAX_MM_S = 3.33
#: Paper III's domain of the disturbance estimate, N/s.
D_HAT_DOMAIN_N_S = (-25000.0, 10000.0)


@dataclass(frozen=True)
class ExtrusionModel:
    """The nominal model (defaults: the FEF rig as documented in docs/paper3-offline.md; the paste line from
    ``hil identify paste`` or Paper III Table 1)."""

    slope_um_s_per_N: float = setting(0.0914, unit="(um/s)/N", above=0.0, maxval=10.0, doc="bulk velocity line: slope")
    offset_um_s: float = setting(-12.9, unit="um/s", minval=-1000.0, maxval=1000.0, doc="bulk velocity line: offset")
    tau_r_s: float = setting(0.020, unit="s", above=0.0, maxval=10.0, doc="ram drive time constant")
    K_r_mm_s_per_V: float = setting(0.333, unit="mm/s/V", above=0.0, maxval=100.0, doc="ram drive gain")
    plunger_diameter_mm: float = setting(29.5, unit="mm", above=0.0, maxval=500.0)
    p0_MPa: float = setting(P_ATM_MPA, unit="MPa", above=0.0, maxval=100.0, doc="air-layer pressure at l0")
    p_atm_MPa: float = setting(P_ATM_MPA, unit="MPa", above=0.0, maxval=1.0)
    l0_mm: float = setting(1.0, unit="mm", above=0.0, maxval=50.0, doc="initial air layer (nominal)")
    F_fp_N: float = setting(20.0, unit="N", minval=0.0, maxval=1000.0, doc="plunger friction")

    @property
    def A_p_mm2(self) -> float:
        return math.pi * (self.plunger_diameter_mm / 2.0) ** 2

    def G_N_per_mm(self, F_N: float) -> float:
        """Eq. (2)'s gain: N of force per mm of ram travel the paste does not take up."""
        A = self.A_p_mm2
        return (F_N - self.F_fp_N + A * self.p_atm_MPa) ** 2 / (A * self.p0_MPa * self.l0_mm)

    def V_a_mm_s(self, F_N: float) -> float:
        """The nominal bulk velocity (the ram speed at which the force holds), mm/s; 0 below the line's zero."""
        return max(0.0, (self.slope_um_s_per_N * F_N + self.offset_um_s) * 1e-3)

    def force_rate_N_s(self, F_N: float, V_r_mm_s: float) -> float:
        """Eq. (2) with the nominal functions, N/s."""
        return self.G_N_per_mm(F_N) * (V_r_mm_s - self.V_a_mm_s(F_N))

    def steady_force_N(self, V_r_mm_s: float) -> float:
        """The force at which the nominal paste flows at ``V_r`` (> 0)."""
        return (V_r_mm_s * 1e3 - self.offset_um_s) / self.slope_um_s_per_N


#: a position measured this many samples before the last one kept is a new run's (a gateway that
#: started again), not a late answer
RESTART_SAMPLES = 1000


class WindowVelocity:
    """The ram's velocity (mm/s) from its position over the last ``window`` periods of ``T_s``:
    one encoder count per period (0.025 mm/s on the FEF rig) is more than the 0.01 mm/s extrusion
    speed, so a single period's difference is mostly quantisation. Each position is kept with the
    sample it was measured at (``k``: a skipped slot is a longer step, a late answer's old position
    is at its own time, a repeated one adds nothing); without ``k`` one period apart."""

    def __init__(self, window: int, T_s: float):
        self.T = T_s
        self._x: deque = deque(maxlen=window + 1)
        self._k: deque = deque(maxlen=window + 1)
        self._v = 0.0

    def update(self, x_mm: float, k: int | None = None) -> float:
        ks = self._k
        if x_mm != x_mm:                          # never measured (NaN): the last velocity holds
            return self._v
        if k is None:
            k = ks[-1] + 1 if ks else 0
        elif ks and k < ks[-1] - RESTART_SAMPLES:   # the samples started again: so does the window
            ks.clear()
            self._x.clear()
        elif ks and k <= ks[-1]:
            return self._v                        # no new position: the last velocity holds
        ks.append(k)
        buf = self._x
        buf.append(x_mm)
        self._v = (buf[-1] - buf[0]) / ((ks[-1] - ks[0]) * self.T) if len(buf) > 1 else 0.0
        return self._v


def basis(F_N: float, V_r_mm_s: float, out: np.ndarray) -> np.ndarray:
    """Eq. (10) into ``out`` (7,): ``[F2 V, F V, V, F3, F2, F, 1]`` on the normalised F and V."""
    f = F_N / F_MAX_N
    v = V_r_mm_s / V_MAX_MM_S
    f2 = f * f
    out[0] = f2 * v
    out[1] = f * v
    out[2] = v
    out[3] = f2 * f
    out[4] = f2
    out[5] = f
    out[6] = 1.0
    return out


@dataclass(frozen=True)
class ObserverSettings:
    """Paper III section 5's observer constants."""

    K_obs_1_s: float = setting(100.0, unit="1/s", above=0.0, maxval=1e4, doc="force-error feedback")
    sigma_1_s: float = setting(0.1, unit="1/s", minval=0.0, maxval=1e3, doc="leakage (robustifying term)")
    gamma: float = setting(1e4, unit="1/(N s)", above=0.0, maxval=1e8, doc="adaptation rate, Gamma = gamma I7")

    def __post_init__(self):
        if self.K_obs_1_s * 1e-3 >= 1.0:
            raise SettingsError("K_obs_1_s", "K_obs T must stay below 1 at the 1 ms period (forward Euler)")


#: an update spans at most this many periods, and at most K_obs n T = 0.5 (forward Euler; a longer
#: gap is a stale input the safety supervisor judges)
MAX_PERIODS = 5


class DisturbanceObserver:
    """Eq. (8)-(10) at period ``T_s``. :meth:`update` takes the sample's measured force and ram
    velocity; ``F_hat_N``, ``d_hat_N_s`` and ``w_hat`` are the estimates after it. Nothing is
    allocated per update."""

    def __init__(self, model: ExtrusionModel, T_s: float, settings: ObserverSettings | None = None):
        self.model = model
        self.T = T_s
        self.s = settings or ObserverSettings()
        self._phi = np.zeros(7)
        self._leak = math.exp(-self.s.gamma * self.s.sigma_1_s * T_s)
        # an update over n periods keeps K_obs n T at most 0.5 (forward Euler stays stable)
        self._max_periods = max(1, min(MAX_PERIODS, int(0.5 / (self.s.K_obs_1_s * T_s))))
        self.w_hat = np.zeros(7)
        self.F_hat_N = math.nan
        self.d_hat_N_s = 0.0

    def reset(self, F_N: float | None = None) -> None:
        self.w_hat[:] = 0.0
        self.d_hat_N_s = 0.0
        self.F_hat_N = math.nan if F_N is None else F_N

    def update(self, F_N: float, V_r_mm_s: float, periods: int = 1) -> float:
        """One update over ``periods`` sample periods since the last (more than one where the host
        skipped slots: the estimate moves over the time that passed); returns ``d_hat`` (N/s) for
        the next prediction."""
        if self.F_hat_N != self.F_hat_N:           # NaN: the first measurement starts the estimate
            self.F_hat_N = F_N
        s = self.s
        n = periods if periods < self._max_periods else self._max_periods
        T = self.T if n <= 1 else self.T * n
        err = F_N - self.F_hat_N
        phi = basis(F_N, V_r_mm_s, self._phi)
        self.F_hat_N += T * (self.model.force_rate_N_s(F_N, V_r_mm_s) + self.d_hat_N_s + s.K_obs_1_s * err)
        w = self.w_hat
        w *= self._leak if periods <= 1 else self._leak ** (T / self.T)
        w += (s.gamma * T * err) * phi
        self.d_hat_N_s = float(w @ phi)
        return self.d_hat_N_s
