"""Paper III's dash-line controllers: the HMPC (``hmpc``) and its baseline, the HGTC (``hgtc``).

Both read, each sample, the load cell's force, the ram's position (its velocity over
``velocity_window`` samples: one encoder count per period is 0.025 mm/s, more than the 0.01 mm/s
extrusion speed), and the PMAC's extrude bit and ram-velocity reference. What they aim at follows
the PMAC, as on the paper's rig:

- extrude on: ``V_ref`` = the PMAC's ram reference, ``F_ref`` = ``extrusion_force_N``, the force
  the paste extrudes at that speed (Paper III: 190 N Gypsum, 585 N Alumina 60 %; measured per
  paste and nozzle, section 5, like the dwell: process data, not controller tuning);
- extrude off: ``V_ref`` = 0, ``F_ref`` = ``stop_force_N``, a force just below where the paste
  stops flowing (``hil run dashline`` takes it from the paste's bulk-velocity line): the flow stops
  at once, and the next start has only the last ~100 N to build (Paper III's 70 ms dwell).

**HMPC** (Paper III section 4): the adaptive observer's ``d_hat`` (eq. 8-10) and the explicit MPC
artifact (``hil build empc``: one network per emphasis of eq. 14) at the process level; at the
supervisory level the hysteresis of eq. (15): force emphasis (``q_dF = q_dF_max``) once
``|F - F_ref| >= dF_outer_N`` (50 N: a start, a stop, a bubble release), velocity emphasis
(``q_dF = 0``) once ``|F - F_ref| <= dF_inner_N`` (7 N, the load cell's resolution), the previous
emphasis in between. The artifact must be the one built for the controller's own model and the
NMPC weights (its key): a missing or mismatched one is refused at start with the command that
builds it. An input outside the network's domain is clamped, flagged and counted (``clamped``).

**HGTC** (Deuser et al. 2013, the paper's baseline): model-based tracking of the force at a start,
a stop and a bubble release, of the ram velocity after a fixed switching time (``switch_s``,
0.5 s; 1 s in the paper's retuned run). A linear design, as Deuser et al.'s tracking controllers
are: eq. (2) linearised at the force it was tuned at (``design_force_N``, Gypsum's 190 N), the
force pole ``p_F`` placed on it: ``V_d = V_a0(F_ref) - K_F (F - F_ref)``, ``K_F = p_F / G0(F_design)``
(``V_a0`` the nominal bulk velocity it was tuned with, the feedforward); velocity: ``V_d = V_ref``; the ram follows ``V_d`` through its first-order model with the pole
``p_V``: ``V_c = (V + tau_r p_V (V_d - V)) / K_r``. A force drop of more than ``bubble_drop_N``
below the reference while extruding under velocity control is a bubble release: force control
again for ``switch_s``. Its model and poles are tuned on Gypsum (docs/paper3-gateway.md).
"""
from __future__ import annotations

from dataclasses import dataclass

from hillink.protocol import RigInfo, Sample
from hilconf import SettingsError, setting

from .base import Controller, ControllerError
from .empc import EmpcSpec, ExplicitMpc
from .extrusion import D_HAT_DOMAIN_N_S, DisturbanceObserver, ExtrusionModel, ObserverSettings, WindowVelocity
from .registry import controller

VELOCITY, FORCE = 0, 1
EMPHASIS_NAMES = ("velocity", "force")


class RamInputs:
    """The signals both controllers read, by their sample names, checked against the rig once."""

    def __init__(self, rig: RigInfo, force: str, ram: str, pmac: str, window: int, what: str):
        need = {"force": force, "ram position": f"{ram}_mm", "extrude bit": f"{pmac}_extrude",
                "ram-velocity reference": f"{pmac}_ram_ref_mm_s", "program state": f"{pmac}_program_state"}
        missing = [f"{k} ({v})" for k, v in need.items() if v not in rig.signal_names]
        if missing:
            raise ControllerError(f"{what} needs the PMAC's I/O and the ram: rig {rig.name} has no "
                                  f"{', '.join(missing)}; signals: {', '.join(rig.signal_names)}")
        if len(rig.output_names) != 1:
            raise ControllerError(f"{what} drives one output (the ram); rig {rig.name} has {', '.join(rig.output_names)}")
        self.force, self.x, self.extrude = force, f"{ram}_mm", f"{pmac}_extrude"
        self.ref, self.state = f"{pmac}_ram_ref_mm_s", f"{pmac}_program_state"
        self.velocity_mm_s = WindowVelocity(window, rig.sample_period_s).update


@dataclass(frozen=True)
class ProcessSettings:
    """What both controllers share: the process data of the paste, the signals, when to stop."""

    extrusion_force_N: float = setting(190.0, unit="N", above=0.0, maxval=800.0,
                                       doc="F_ref while extruding: the paste's force at the PMAC's ram speed")
    stop_force_N: float = setting(73.6, unit="N", minval=0.0, maxval=800.0,
                                  doc="F_ref while not extruding: just below the paste's zero-flow force")
    velocity_window: int = setting(10, unit="samples", minval=1, maxval=1000, doc="ram velocity from travel over this window")
    force: str = setting("force_N", doc="the force signal")
    ram: str = setting("ram", doc="the ram encoder (its _mm signal)")
    pmac: str = setting("pmac", doc="the PMAC I/O driver (its _extrude, _ram_ref_mm_s, _program_state signals)")
    stop_when_done: bool = setting(True, doc="finish when the PMAC program has run and reports DONE")
    max_s: float = setting(600.0, unit="s", above=0.0, maxval=86400.0, doc="finish after this long whatever the PMAC does")

    def _check(self):
        if self.stop_force_N >= self.extrusion_force_N:
            raise SettingsError("stop_force_N", f"{self.stop_force_N} N is not below extrusion_force_N = {self.extrusion_force_N} N")


_DONE = 3          # PMAC program state DONE (drivers.pmac.PROGRAM_STATES)


class _DashController(Controller):
    """The PMAC-following part both controllers share. Each traces (into the record) what it
    aimed at and how: ``F_ref_N``, ``V_ref_mm_s``, ``force_mode`` (1: force emphasis / control),
    the velocity estimate it used, and ``d_hat_N_s`` (HMPC; NaN for the HGTC)."""

    TRACE = ("F_ref_N", "V_ref_mm_s", "force_mode", "V_r_est_mm_s", "d_hat_N_s")
    START_MODE = VELOCITY
    switches = 0                        # mode switches and samples in force mode, over the run
    force_samples = 0

    def trace_names(self) -> tuple[str, ...]:
        return self.TRACE

    def trace(self) -> list[float]:
        return self._trace

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        s = self.settings
        self.io = RamInputs(rig, s.force, s.ram, s.pmac, s.velocity_window, self.name)
        self.T = rig.sample_period_s
        self.k0 = None
        self.ran = False                 # the PMAC program has been seen running
        self._trace = [float("nan")] * len(self.TRACE)
        self.mode = self.START_MODE

    def _mode(self, mode: int) -> None:
        """This sample's mode (FORCE or VELOCITY): counted, switches counted."""
        if mode != self.mode:
            self.switches += 1
            self.mode = mode
        self.force_samples += mode

    def resume(self, sample: Sample) -> None:
        """After a reset: the controller's state starts afresh; the run's clock and whether the
        PMAC program has run do not."""
        k0, ran = self.k0, self.ran
        self.reset(self.rig)
        self.k0, self.ran = k0, ran

    def targets(self, sample: Sample) -> tuple[bool, float, float]:
        """(extruding, V_ref mm/s, F_ref N) from the PMAC's signals; marks done at the program's end."""
        s, io = self.settings, self.io
        if self.k0 is None:
            self.k0 = sample.k
        state = sample[io.state]
        if state != _DONE and state == state:
            self.ran = self.ran or state != 0
        elif self.ran and s.stop_when_done:
            self.done = True
        if (sample.k - self.k0) * self.T >= s.max_s:
            self.done = True
        if sample[io.extrude] > 0.5:
            return True, max(0.0, sample[io.ref]), s.extrusion_force_N
        return False, 0.0, s.stop_force_N


@dataclass(frozen=True)
class HmpcSettings(ProcessSettings):
    """The HMPC: the supervisor's bounds, the explicit MPC's network, and the nominal model the
    artifact was built for (``hil identify paste`` of the paste the weights were derived on;
    default Paper III Table 1, Gypsum 12.7 mm)."""

    dF_inner_N: float = setting(7.0, unit="N", above=0.0, maxval=500.0, doc="eq. (15): velocity emphasis within this")
    dF_outer_N: float = setting(50.0, unit="N", above=0.0, maxval=500.0, doc="eq. (15): force emphasis from this")
    network: str = setting("paper", choices=("paper", "large"), doc="the artifact's network (paper: 1 x 20 sigmoid)")
    slope_um_s_per_N: float = setting(0.0914, unit="(um/s)/N", above=0.0, maxval=10.0, doc="nominal bulk velocity: slope")
    offset_um_s: float = setting(-12.9, unit="um/s", minval=-1000.0, maxval=1000.0, doc="nominal bulk velocity: offset")
    l0_mm: float = setting(1.0, unit="mm", above=0.0, maxval=50.0, doc="nominal initial air layer")
    observer: bool = setting(True, doc="feed the disturbance estimate to the network (false: d_hat = 0)")
    empc_points_per_axis: int = setting(6, minval=2, maxval=16, doc="which artifact: hil build empc --points-per-axis")
    empc_validation_points: int = setting(2000, minval=10, maxval=1_000_000, doc="which artifact: --validation-points")
    empc_train_scale: float = setting(1.0, minval=0.01, maxval=10.0, doc="which artifact: --train-scale")

    def __post_init__(self):
        self._check()
        if self.dF_inner_N >= self.dF_outer_N:
            raise SettingsError("dF_inner_N", f"{self.dF_inner_N} N is not below dF_outer_N = {self.dF_outer_N} N")

    def empc_spec(self):
        """The explicit MPC artifact these settings need (:class:`controllers.empc.EmpcSpec`)."""
        return EmpcSpec(model=ExtrusionModel(slope_um_s_per_N=self.slope_um_s_per_N, offset_um_s=self.offset_um_s,
                                             l0_mm=self.l0_mm),
                        points_per_axis=self.empc_points_per_axis, validation_points=self.empc_validation_points,
                        train_scale=self.empc_train_scale)


@controller
class Hmpc(_DashController):
    """Paper III's HMPC: observer + explicit MPC (hil build empc) + hysteresis supervisor, following the PMAC"""

    name = "hmpc"
    Settings = HmpcSettings

    def __init__(self, settings=None):
        super().__init__(settings)
        s = self.settings
        self.spec = s.empc_spec()
        self.model = self.spec.model
        self.empc = ExplicitMpc.for_spec(self.spec, s.network)      # refused here, before connecting
        self.nets = (self.empc.nets["velocity"], self.empc.nets["force"])
        self.clamped = 0

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        if abs(rig.sample_period_s - self.spec.nmpc.dt_s) > 1e-12:
            raise ControllerError(f"the explicit MPC was built for a {self.spec.nmpc.dt_s} s step; rig {rig.name} "
                                  f"samples every {rig.sample_period_s} s")
        self.obs = DisturbanceObserver(self.model, self.T, ObserverSettings())
        self._k_prev = None
        self.d_hat_seen = [0.0, 0.0]
        self._x = [0.0] * 5

    def step(self, sample: Sample) -> list[float]:
        s, io = self.settings, self.io
        extruding, V_ref, F_ref = self.targets(sample)
        F = sample[io.force]
        V = io.velocity_mm_s(sample[io.x], sample.k - (sample.age(io.x) or 0))
        periods = sample.k - self._k_prev if self._k_prev is not None else 1
        self._k_prev = sample.k
        d_hat = self.obs.update(F, V, periods) if s.observer else 0.0
        if d_hat < self.d_hat_seen[0]:
            self.d_hat_seen[0] = d_hat
        elif d_hat > self.d_hat_seen[1]:
            self.d_hat_seen[1] = d_hat
        e = abs(F - F_ref)                           # eq. (15)
        if e >= s.dF_outer_N:
            emph = FORCE
        elif e <= s.dF_inner_N:
            emph = VELOCITY
        else:
            emph = self.mode
        self._mode(emph)
        x = self._x
        x[0], x[1], x[2], x[3], x[4] = V - V_ref, F, V_ref, F_ref, d_hat
        ev = self.nets[emph](x)
        if ev.clamped:
            self.clamped += 1
        tr = self._trace
        tr[0], tr[1], tr[2], tr[3], tr[4] = F_ref, V_ref, float(emph), V, d_hat
        return [ev.u_V]

    def stats(self) -> dict:
        return {"switches": self.switches, "force_emphasis_samples": self.force_samples,
                "clamped_inputs": self.clamped, "network": self.settings.network, "artifact": str(self.empc.path),
                "d_hat_range_N_s": [round(v, 1) for v in self.d_hat_seen],
                "d_hat_domain_N_s": list(D_HAT_DOMAIN_N_S)}


@dataclass(frozen=True)
class HgtcSettings(ProcessSettings):
    """The HGTC: its model (the paste it was tuned on: Paper III's Gypsum, 12.7 mm nozzle, Table 1
    line and l0 = 1 mm) and its poles and switching time, tuned on Gypsum (docs/paper3-gateway.md)."""

    switch_s: float = setting(0.5, unit="s", above=0.0, maxval=60.0, doc="force control this long after a start, stop or bubble")
    pole_force_1_s: float = setting(60.0, unit="1/s", above=0.0, maxval=1000.0, doc="p_F: the force's tracking pole")
    pole_velocity_1_s: float = setting(150.0, unit="1/s", above=0.0, maxval=10000.0, doc="p_V: the ram velocity's tracking pole")
    bubble_drop_N: float = setting(50.0, unit="N", above=0.0, maxval=800.0, doc="a drop this far below F_ref is a bubble release")
    design_force_N: float = setting(190.0, unit="N", above=0.0, maxval=800.0,
                                    doc="the force its linear design is made at (Gypsum's 190 N)")
    slope_um_s_per_N: float = setting(0.0913, unit="(um/s)/N", above=0.0, maxval=10.0, doc="the bulk velocity it was tuned with")
    offset_um_s: float = setting(-12.86, unit="um/s", minval=-1000.0, maxval=1000.0)
    l0_mm: float = setting(1.0, unit="mm", above=0.0, maxval=50.0)
    tau_r_s: float = setting(0.020, unit="s", above=0.0, maxval=10.0, doc="the ram model's time constant")
    K_r_mm_s_per_V: float = setting(0.333, unit="mm/s/V", above=0.0, maxval=100.0, doc="the ram model's gain")

    def __post_init__(self):
        self._check()


@controller
class Hgtc(_DashController):
    """Deuser et al.'s HGTC: model-based force tracking at start/stop/bubble, ram-velocity tracking after a fixed time"""

    name = "hgtc"
    Settings = HgtcSettings
    START_MODE = FORCE

    def __init__(self, settings=None):
        super().__init__(settings)
        s = self.settings
        self.model = ExtrusionModel(slope_um_s_per_N=s.slope_um_s_per_N, offset_um_s=s.offset_um_s, l0_mm=s.l0_mm,
                                    tau_r_s=s.tau_r_s, K_r_mm_s_per_V=s.K_r_mm_s_per_V)
        self.bubbles = 0
        # the force loop's gain, (mm/s)/N: the pole p_F placed on eq. (2) linearised at the design force
        self.K_F = s.pole_force_1_s / self.model.G_N_per_mm(s.design_force_N)

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        self.until_k = -1                 # force control until this sample
        self.was_extruding = None
        self._n_switch = max(1, round(self.settings.switch_s / self.T))

    def step(self, sample: Sample) -> list[float]:
        s, io, m = self.settings, self.io, self.model
        extruding, V_ref, F_ref = self.targets(sample)
        F = sample[io.force]
        V = io.velocity_mm_s(sample[io.x], sample.k - (sample.age(io.x) or 0))
        k = sample.k
        if extruding != self.was_extruding:             # a start or a stop: force control
            self.was_extruding = extruding
            self.until_k = k + self._n_switch
        elif self.mode == VELOCITY and extruding and F < F_ref - s.bubble_drop_N:
            self.bubbles += 1                            # a bubble release
            self.until_k = k + self._n_switch
        mode = FORCE if k < self.until_k else VELOCITY
        self._mode(mode)
        if mode == FORCE:
            V_d = m.V_a_mm_s(F_ref) - self.K_F * (F - F_ref)
        else:
            V_d = V_ref
        u = (V + m.tau_r_s * s.pole_velocity_1_s * (V_d - V)) / m.K_r_mm_s_per_V
        tr = self._trace
        tr[0], tr[1], tr[2], tr[3] = F_ref, V_ref, float(mode), V
        if u != u:
            u = 0.0
        return [10.0 if u > 10.0 else -10.0 if u < -10.0 else u]

    def stats(self) -> dict:
        return {"switches": self.switches, "force_control_samples": self.force_samples, "bubble_releases": self.bubbles}
