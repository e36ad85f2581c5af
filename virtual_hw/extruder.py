"""The FEF ram extruder: ram drive, paste force (Li et al.), air bubbles, load cell, deposited bead.

Units: mm, mm/s, N, s, V, MPa (= N/mm^2).

**Ram** (Paper III eq. 1): ``V_r' = -V_r/tau_r + (K_r/tau_r) V_c + F_fr/tau_r``, i.e. the same
first-order drive as a CNC axis (``tau x'' + x' = K u - Ff``), integrated exactly per period by
:class:`~virtual_hw.axis.FeedDriveAxis` with its stick-slip friction. tau_r and K_r are not given in
the paper: K_r = 0.333 (mm/s)/V puts the 3.33 mm/s maximum ram velocity at 10 V; tau_r = 20 ms is a
stiff velocity-mode servo (AKM23D on a Servostar300 through a lead screw).

**Paste force** (Li et al., Paper III eq. 2). An air layer of thickness ``l`` between plunger and
paste is compressed isothermally, ``p l = p_0 l_0``; the ram shortens it at ``V_r``, paste leaving the
nozzle (at the equivalent ram speed ``V_a``) lengthens it: ``l' = -(V_r - V_a)``. The load cell reads
``F = A_p (p - p_atm) + F_fp``. Differentiating gives eq. (2) exactly,
``F' = (F - F_fp + A_p p_atm)^2 / (A_p p_0 l_0) (V_r - V_a)``; the model carries ``l`` as its state.
``V_a(F) = max(0, slope F + offset)`` is the paste's bulk-velocity line (Paper III Table 1); below the
force where the line crosses zero the paste does not flow. Per period ``l`` is advanced with the
exact ram travel and a midpoint rule for the outflow (second order; the outflow's time constant is
seconds, the period 1 ms), so a steady state sits exactly on the bulk-velocity line.

Chosen constants (not in the paper), in :data:`EXTRUDER_DEFAULTS`: plunger 29.5 mm (what the
paper's 16.9 mm/s = 0.72 V_n at V_r = 0.01 mm/s implies through ``V_n = (r_p/r_n)^2 V_r``),
``p_0 = p_atm = 0.101325 MPa``, ``F_fp = 20 N``.

**Air bubbles.** A bubble reaching the nozzle escapes: the paste column loses its volume, the air
layer expands so that the force drops by the bubble's size at once, and no paste leaves the nozzle
while the bubble passes (``release_s``). Scheduled (times and sizes) or random (Poisson rate while
paste flows, uniform sizes, seeded).

**Load cell**: the true force plus seeded Gaussian noise, quantised by the ADC (one count = the
rig's 7 N resolution, from the rig's load-cell driver table).

**Bead.** Paste volume leaving the nozzle is laid down where the table is; the line's local width
is that of a round bead of the same cross-section, ``w = sqrt(4 A / pi)``, ``A`` the volume per unit
length, binned along the path. With ``V_n = (r_p/r_n)^2 V_a`` this gives ``w = d_n sqrt(V_n / V_t)``:
1.18 d_n at the paper's 0.72 V_n, 0.95 d_n at 1.1 V_n, in line with its "(0.7-1.1) V_n gives a line
about one nozzle diameter thick".
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from hilconf import SettingsError, setting

from hilconf.units import P_ATM_MPA

from .axis import FeedDriveAxis, FrictionParams


@dataclass(frozen=True)
class PastePreset:
    """A paste and nozzle: bulk-velocity line ``V_a = slope F + offset`` and the initial air layer."""

    name: str
    slope_um_s_per_N: float
    offset_um_s: float
    l0_mm: float
    nozzle_length_mm: float
    source: str

    def bulk_velocity_mm_s(self, F: float) -> float:
        return max(0.0, (self.slope_um_s_per_N * F + self.offset_um_s) * 1e-3)

    def steady_force_N(self, V_r_mm_s: float) -> float:
        """The force at which the paste flows at the ram velocity, ``V_a(F) = V_r`` (V_r > 0)."""
        return (V_r_mm_s * 1e3 - self.offset_um_s) / self.slope_um_s_per_N


#: Paper III Table 1 (0.609 mm nozzle) and the two pastes of its dash-line runs. l0 (air layer) is
#: given only for the Gypsum run paste (1 mm); the others are chosen: less air in the stiffer
#: Alumina pastes. The run pastes' lines keep Table 1's slope for the same nozzle length and move
#: the offset to the force measured at 0.01 mm/s (190 N Gypsum, 585 N Alumina 60 %).
PASTES: dict[str, PastePreset] = {p.name: p for p in (
    PastePreset("alumina45", 0.0433, -12.5, 0.6, 6.35, "Paper III Table 1, case 1"),
    PastePreset("alumina40", 0.0691, -10.3, 0.8, 25.4, "Paper III Table 1, case 2"),
    PastePreset("gypsum25", 0.0535, -10.1, 1.0, 25.4, "Paper III Table 1, case 3"),
    PastePreset("gypsum12", 0.0914, -12.9, 1.0, 12.7, "Paper III Table 1, case 4"),
    PastePreset("gypsum-run", 0.0914, 10.0 - 0.0914 * 190.0, 1.0, 12.7,
                "Paper III runs: Gypsum, 12.7 mm nozzle, 190 N at 0.01 mm/s, l0 = 1 mm"),
    PastePreset("alumina60-run", 0.0433, 10.0 - 0.0433 * 585.0, 0.6, 6.35,
                "Paper III runs: Alumina 60 %, 6.35 mm nozzle, 585 N at 0.01 mm/s"),
)}


@dataclass(frozen=True)
class BubbleParams:
    """Air-bubble releases: ``times_s``/``sizes_N`` scheduled, plus random ones at ``rate_per_s``."""

    times_s: tuple[float, ...] = setting((), unit="s", minval=0.0, doc="scheduled releases")
    sizes_N: tuple[float, ...] = setting((), unit="N", above=0.0, doc="their force drops, one per time")
    rate_per_s: float = setting(0.0, unit="1/s", minval=0.0, maxval=100.0, doc="random releases (Poisson)")
    min_size_N: float = setting(30.0, unit="N", above=0.0, maxval=1000.0, doc="random release: smallest drop")
    max_size_N: float = setting(80.0, unit="N", above=0.0, maxval=1000.0, doc="random release: largest drop")
    release_s: float = setting(0.05, unit="s", minval=0.0, maxval=5.0, doc="how long a release takes")
    seed: int = setting(1, minval=0)

    def __post_init__(self):
        if len(self.times_s) != len(self.sizes_N):
            raise SettingsError("sizes_N", f"needs one size per time in times_s ({len(self.times_s)} times, "
                                           f"{len(self.sizes_N)} sizes)")
        if self.max_size_N < self.min_size_N:
            raise SettingsError("max_size_N", f"{self.max_size_N} N is below min_size_N = {self.min_size_N} N")



@dataclass(frozen=True)
class ExtruderParams:
    """``[devices.fef]`` (+ ``.friction``, ``.bubbles``): ram, paste and air layer (Li et al.)."""

    paste: str = setting("gypsum-run", choices=tuple(PASTES), doc="the paste preset (hil virtual pastes)")
    tau_r_s: float = setting(0.020, unit="s", above=0.0, maxval=10.0, doc="ram drive time constant")
    K_r: float = setting(0.333, unit="mm/s/V", above=0.0, maxval=100.0, doc="ram drive gain")
    friction: FrictionParams = field(default_factory=lambda: FrictionParams(True, 0.004, 0.006, 0.01, 0.0))
    plunger_diameter_mm: float = setting(29.5, unit="mm", above=0.0, maxval=500.0)
    nozzle_diameter_mm: float = setting(0.609, unit="mm", above=0.0, maxval=50.0)
    p0_MPa: float = setting(P_ATM_MPA, unit="MPa", above=0.0, maxval=100.0, doc="air-layer pressure at l0")
    p_atm_MPa: float = setting(P_ATM_MPA, unit="MPa", above=0.0, maxval=1.0)
    F_fp_N: float = setting(20.0, unit="N", minval=0.0, maxval=1000.0, doc="plunger friction")
    l0_mm: float | None = setting(None, unit="mm", above=0.0, maxval=50.0, doc="air layer (default: the preset's)")
    load_cell_noise_N: float = setting(1.5, unit="N", minval=0.0, maxval=500.0, doc="1 sigma, before the 7 N quantisation")
    bead_bin_mm: float = setting(0.1, unit="mm", above=0.0, maxval=10.0, doc="bead width sampled every bin along the path")
    initial_force_N: float | None = setting(None, unit="N", minval=0.0, maxval=800.0,
                                            doc="the paste's force at the start, at rest (default: relaxed, F_fp; "
                                                "a primed paste sits near its zero-flow force)")
    seed: int = setting(1, minval=0)
    bubbles: BubbleParams = field(default_factory=BubbleParams)



class Extruder:
    """Ram + paste + bubbles. :meth:`step` advances one period with the ram command held."""

    def __init__(self, p: ExtruderParams, period_s: float = 1e-3):
        self.p = p
        self.T = period_s
        self.paste = PASTES[p.paste]
        self.A_p = math.pi * (p.plunger_diameter_mm / 2.0) ** 2                  # mm^2
        self.area_ratio = (p.plunger_diameter_mm / p.nozzle_diameter_mm) ** 2    # V_n / V_a
        self.l0 = p.l0_mm if p.l0_mm is not None else self.paste.l0_mm
        self.c = p.p0_MPa * self.l0                                              # p l, MPa mm
        self.ram = FeedDriveAxis(p.tau_r_s, p.K_r, period_s, p.friction, substeps=1)
        self.l_mm = self.l0
        self.t_s = 0.0
        self.flowing_paused_until = -1.0
        self.bubbles_released: list[tuple[float, float]] = []       # (time s, drop N)
        self._sched = sorted(zip(p.bubbles.times_s, p.bubbles.sizes_N))
        self._rng = random.Random(p.bubbles.seed)
        self._noise = random.Random(p.seed)
        self.flow_mm3_s = 0.0
        self.force_N = self.force_of(self.l_mm)
        if p.initial_force_N is not None:
            self.set_force(p.initial_force_N)

    # physics ------------------------------------------------------------------
    def force_of(self, l_mm: float) -> float:
        return self.A_p * (self.c / l_mm - self.p.p_atm_MPa) + self.p.F_fp_N

    def l_of_force(self, F: float) -> float:
        p = (F - self.p.F_fp_N) / self.A_p + self.p.p_atm_MPa
        if p <= 0:
            raise ValueError(f"force {F} N needs a negative absolute pressure")
        return self.c / p

    def gain_G(self, F: float) -> float:
        """Paper III eq. (2) ``G(F)``, N/mm."""
        return (F - self.p.F_fp_N + self.A_p * self.p.p_atm_MPa) ** 2 / (self.A_p * self.p.p0_MPa * self.l0)

    def set_force(self, F: float) -> None:
        """Put the paste at force F (N) at rest (test and start-up helper)."""
        self.l_mm = self.l_of_force(F)
        self.force_N = F

    @property
    def paused(self) -> bool:
        return self.t_s < self.flowing_paused_until

    def step(self, u_V: float) -> None:
        T = self.T
        x0 = self.ram.x_mm
        self.ram.step(u_V)
        dx = self.ram.x_mm - x0
        if self.paused:
            va_mid = 0.0
        else:
            va0 = self.paste.bulk_velocity_mm_s(self.force_N)
            l_half = max(1e-6, self.l_mm - 0.5 * dx + 0.5 * va0 * T)
            va_mid = self.paste.bulk_velocity_mm_s(self.force_of(l_half))
        self.l_mm = max(1e-6, self.l_mm - dx + va_mid * T)
        self.flow_mm3_s = va_mid * self.A_p
        self.t_s += T
        self.force_N = self.force_of(self.l_mm)
        self._bubbles()

    def _bubbles(self) -> None:
        b = self.p.bubbles
        while self._sched and self._sched[0][0] <= self.t_s + 1e-12:
            _, size = self._sched.pop(0)
            self.release_bubble(size)
        if b.rate_per_s > 0 and self.flow_mm3_s > 0 and self._rng.random() < b.rate_per_s * self.T:
            self.release_bubble(self._rng.uniform(b.min_size_N, b.max_size_N))

    def release_bubble(self, size_N: float) -> None:
        """Drop the force by ``size_N`` now and stop the outflow for ``release_s``."""
        F_new = self.force_N - size_N
        p_new = (F_new - self.p.F_fp_N) / self.A_p + self.p.p_atm_MPa
        p_new = max(p_new, 1e-4)
        self.l_mm = self.c / p_new
        before = self.force_N
        self.force_N = self.force_of(self.l_mm)
        self.flowing_paused_until = self.t_s + self.p.bubbles.release_s
        self.bubbles_released.append((self.t_s, before - self.force_N))

    # sensors ------------------------------------------------------------------
    def load_cell_reading_N(self) -> float:
        n = self.p.load_cell_noise_N
        return self.force_N + (self._noise.gauss(0.0, n) if n > 0 else 0.0)

    @property
    def nozzle_velocity_mm_s(self) -> float:
        return self.flow_mm3_s / self.A_p * self.area_ratio


class Bead:
    """The deposited line: paste volume binned along the table path, widths per dash."""

    def __init__(self, nozzle_diameter_mm: float, bin_mm: float = 0.1):
        self.d_n = nozzle_diameter_mm
        self.bin = bin_mm
        self.dashes: list[dict] = []      # each: {"start_mm", "volumes": {bin: mm^3}}
        self._cur: dict | None = None
        self.off_dash_volume_mm3 = 0.0

    def start_dash(self, s_mm: float) -> None:
        self._cur = {"start_mm": s_mm, "volumes": {}}
        self.dashes.append(self._cur)

    def end_dash(self) -> None:
        self._cur = None

    def extrude_off(self, s_mm: float) -> None:
        """The extrude bit went off at ``s_mm``: the dash's nominal end. What still flows (the
        paste does not stop at once) is laid on along the path, in the dash's bins past its end."""
        if self._cur is not None and "end_mm" not in self._cur:
            self._cur["end_mm"] = s_mm

    def deposit(self, s_mm: float, volume_mm3: float, s_end_mm: float | None = None) -> None:
        """Lay ``volume_mm3`` at ``s_mm``, or spread evenly over the path from ``s_mm`` to
        ``s_end_mm`` (what the table covered in the period), split across the bins it crosses: a
        bin then holds the volume of exactly its length of path, not of however many whole
        periods happened to start in it (16.9 mm/s lays 5.9 periods per 0.1 mm bin: counting whole
        periods made every 12th bin 1/6 short, a 9 % dip in width every 1.2 mm)."""
        if volume_mm3 <= 0:
            return
        if self._cur is None:
            self.off_dash_volume_mm3 += volume_mm3
            return
        v = self._cur["volumes"]
        a = (s_mm - self._cur["start_mm"]) / self.bin
        if s_end_mm is None or s_end_mm <= s_mm:
            i = int(math.floor(a))
            v[i] = v.get(i, 0.0) + volume_mm3
            return
        b = (s_end_mm - self._cur["start_mm"]) / self.bin
        per = volume_mm3 / (b - a)
        i = int(math.floor(a))
        while a < b:
            edge = min(b, i + 1.0)
            v[i] = v.get(i, 0.0) + per * (edge - a)
            a, i = edge, i + 1

    def widths(self, dash: int) -> list[tuple[float, float]]:
        """(position along the dash mm, width mm) per bin."""
        vol = self.dashes[dash]["volumes"]
        if not vol:
            return []
        lo, hi = min(vol), max(vol)
        return [((i + 0.5) * self.bin, math.sqrt(4.0 * vol.get(i, 0.0) / (math.pi * self.bin))) for i in range(lo, hi + 1)]

    def summary(self, trim_mm: float = 1.0) -> list[dict]:
        """Per dash: mean and spread of the width away from its ends (``trim_mm`` each side of its
        nominal extent, from extrude on to extrude off; the tail laid after it is not the dash)."""
        out = []
        for k in range(len(self.dashes)):
            w = self.widths(k)
            if not w:
                out.append({"dash": k, "length_mm": 0.0, "mean_width_mm": 0.0, "std_width_mm": 0.0, "min_width_mm": 0.0, "max_width_mm": 0.0})
                continue
            d = self.dashes[k]
            length = d["end_mm"] - d["start_mm"] if "end_mm" in d else w[-1][0] + self.bin / 2
            core = [x for s, x in w if trim_mm <= s <= length - trim_mm] or [x for _, x in w]
            m = sum(core) / len(core)
            sd = math.sqrt(sum((x - m) ** 2 for x in core) / len(core))
            out.append({"dash": k, "length_mm": round(length, 3), "mean_width_mm": m, "std_width_mm": sd,
                        "min_width_mm": min(core), "max_width_mm": max(core),
                        "mean_width_over_nozzle": m / self.d_n})
        return out


def paste_table(V_r_mm_s: float = 0.01, params: ExtruderParams | None = None) -> list[dict]:
    """Per preset: the bulk-velocity line, the steady force at ``V_r``, and the start-up time.

    ``startup_full_ram_s``: from the paste at rest (F = F_fp) to the steady force with the ram at
    its 10 V maximum, as force control does at a dash start; ``startup_at_V_r_s``: the same at V_r alone.
    """
    base = params or ExtruderParams()
    out = []
    for name, pp in PASTES.items():
        F_ss = pp.steady_force_N(V_r_mm_s)
        row = {"paste": name, "source": pp.source, "slope_um_s_per_N": pp.slope_um_s_per_N,
               "offset_um_s": round(pp.offset_um_s, 3), "l0_mm": pp.l0_mm,
               "nozzle_length_mm": pp.nozzle_length_mm, "steady_force_N": round(F_ss, 1)}
        for key, u in (("startup_full_ram_s", 10.0), ("startup_at_V_r_s", V_r_mm_s / base.K_r)):
            e = Extruder(ExtruderParams(paste=name, friction=FrictionParams(enabled=False), load_cell_noise_N=0.0,
                                        tau_r_s=base.tau_r_s, K_r=base.K_r), 1e-3)
            k = 0
            while e.force_N < 0.99 * F_ss and k < 600_000:
                e.step(u)
                k += 1
            row[key] = round(k * 1e-3, 3) if k < 600_000 else None
        out.append(row)
    return out
