"""FEF controllers: ``nmpc``, Paper III's process level solved on line (CasADi + IPOPT, one solve
per sample: 5-30 ms here, so for lockstep runs and design studies, not a 1 kHz realtime loop; the
explicit MPC is what runs in realtime).

Each sample: the ram velocity (filtered over ``velocity_window`` samples: one encoder count per
period is 0.025 mm/s on the FEF rig, more than the 0.01 mm/s extrusion speed), the force, the
disturbance estimate of the adaptive observer (eq. 8-10), then the NMPC of eq. (13) with the
emphasis ``q_dF`` of the schedule's current row; the first control move is the command.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hillink.protocol import RigInfo, Sample
from hilconf import SettingsError, setting

from .base import Controller, ControllerError
from .extrusion import DisturbanceObserver, ExtrusionModel, ObserverSettings, WindowVelocity
from .nmpc import Nmpc, NmpcSettings
from .registry import controller

_NMPC_KEYS = ("q_dV_max", "q_dF_max", "R", "dt_s", "substeps", "solver")


def check_ram_rig(rig: RigInfo, force: str, ram: str, what: str) -> None:
    """A rig with the force signal, the ram's position and one output (the ram's DAC)."""
    for n in (force, f"{ram}_mm"):
        if n not in rig.signal_names:
            raise ControllerError(f"rig {rig.name} has no signal {n!r}; signals: {', '.join(rig.signal_names)}")
    if len(rig.output_names) != 1:
        raise ControllerError(f"{what} drives one output (the ram); rig {rig.name} has {', '.join(rig.output_names)}")


@dataclass(frozen=True)
class NmpcControllerSettings:
    """The reference schedule, the nominal model (paste line from ``hil identify paste``) and the
    NMPC's weights. ``schedule``: rows ``[t_s, V_ref_mm_s, F_ref_N, q_dF]`` from the controller's
    first sample, each held until the next (``q_dF`` in [0, q_dF_max]: 0 full velocity emphasis,
    q_dF_max full force emphasis); ``duration_s``: then done."""

    schedule: list = setting([[0.0, 0.0, 400.0, 0.3], [1.0, 0.01, 400.0, 0.0]], doc="[t_s, V_ref_mm_s, F_ref_N, q_dF] rows")
    duration_s: float = setting(2.0, unit="s", above=0.0, maxval=3600.0)
    velocity_window: int = setting(10, unit="samples", minval=1, maxval=1000, doc="ram velocity from travel over this window")
    force: str = setting("force_N", doc="the force signal")
    ram: str = setting("ram", doc="the ram encoder (its _mm signal)")
    slope_um_s_per_N: float = setting(0.0914, unit="(um/s)/N", above=0.0, maxval=10.0)
    offset_um_s: float = setting(-12.9, unit="um/s", minval=-1000.0, maxval=1000.0)
    l0_mm: float = setting(1.0, unit="mm", above=0.0, maxval=50.0)
    q_dV_max: float = setting(NmpcSettings().q_dV_max, unit="1/((mm/s)^2 s)", minval=0.0, maxval=1e12)
    q_dF_max: float = setting(NmpcSettings().q_dF_max, unit="1/(N^2 s)", minval=0.0, maxval=1e12)
    R: float = setting(1.0, unit="1/(V^2 s)", above=0.0, maxval=1e6)
    dt_s: float = setting(0.001, unit="s", above=0.0, maxval=1.0, doc="NMPC prediction step")
    substeps: int = setting(2, minval=1, maxval=50)
    solver: str = setting("sqp", choices=("sqp", "ipopt"), doc="the NMPC's solver (controllers/nmpc.py)")
    observer: bool = setting(True, doc="feed the disturbance estimate to the NMPC (false: d_hat = 0)")

    def __post_init__(self):
        rows = self.schedule
        if not rows or any(not isinstance(r, list) or len(r) != 4 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                                             for v in r) for r in rows):
            raise SettingsError("schedule", "expected rows [t_s, V_ref_mm_s, F_ref_N, q_dF] of numbers")
        if any(b[0] <= a[0] for a, b in zip(rows, rows[1:])) or rows[0][0] != 0:
            raise SettingsError("schedule", "the rows' t_s must start at 0 and increase")
        for r in rows:
            if not (0.0 <= r[3] <= self.q_dF_max):
                raise SettingsError("schedule", f"q_dF {r[3]} is outside [0, q_dF_max = {self.q_dF_max}]")
            if not (-3.33 <= r[1] <= 3.33 and 0.0 <= r[2] <= 1000.0):
                raise SettingsError("schedule", f"row {r}: V_ref in [-3.33, 3.33] mm/s, F_ref in [0, 1000] N")


@controller
class OnlineNmpc(Controller):
    """Paper III's NMPC (eq. 13) solved every sample with the adaptive observer: lockstep and design studies"""

    name = "nmpc"
    Settings = NmpcControllerSettings

    def __init__(self, settings=None):
        super().__init__(settings)
        s = self.settings
        self.model = ExtrusionModel(**{k: getattr(s, k) for k in ("slope_um_s_per_N", "offset_um_s", "l0_mm")})
        ns = NmpcSettings(**{k: getattr(s, k) for k in _NMPC_KEYS})
        self.nmpc = Nmpc(self.model, ns)

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        s = self.settings
        check_ram_rig(rig, s.force, s.ram, "the NMPC")
        self.T = rig.sample_period_s
        self.obs = DisturbanceObserver(self.model, self.T, ObserverSettings())
        self.velocity = WindowVelocity(self.settings.velocity_window, self.T)
        self._k_prev = None
        self.k0 = None
        self.row = 0
        self.failed = 0
        self.d_hat_seen = [0.0, 0.0]

    def resume(self, sample: Sample) -> None:
        k0 = self.k0
        self.reset(self.rig)
        self.k0 = k0

    def step(self, sample: Sample) -> list[float]:
        s = self.settings
        if self.k0 is None:
            self.k0 = sample.k
        t = (sample.k - self.k0) * self.T
        rows = s.schedule
        while self.row + 1 < len(rows) and rows[self.row + 1][0] <= t:
            self.row += 1
        _, V_ref, F_ref, q_dF = rows[self.row]
        F = sample[s.force]
        x = f"{s.ram}_mm"
        V = self.velocity.update(sample[x], sample.k - (sample.age(x) or 0))
        periods = sample.k - self._k_prev if self._k_prev is not None else 1
        self._k_prev = sample.k
        d_hat = self.obs.update(F, V, periods) if s.observer else 0.0
        lo, hi = self.d_hat_seen
        self.d_hat_seen = [min(lo, d_hat), max(hi, d_hat)]
        u, ok = self.nmpc.solve(V - V_ref, F, V_ref, F_ref, d_hat, q_dF)
        if not ok:
            self.failed += 1
        if t >= s.duration_s:
            self.done = True
        return [float(u[0])]

    def stats(self) -> dict:
        return {"nmpc_solves": self.nmpc.solves, "nmpc_failures": self.nmpc.failures,
                "d_hat_range_N_s": [round(v, 1) for v in self.d_hat_seen]}


@dataclass(frozen=True)
class PasteIdSettings:
    """Paper III's bulk-velocity identification, driven by the controller: ram-velocity control at
    a series of constant speeds, each held until the force is steady. To get there in seconds
    rather than minutes (the force settles with ``1 / (G(F) slope)``, 5-15 s here), a probe first
    holds two forces (``probe_N``) under force control, where the ram's mean speed is the bulk
    velocity; its line predicts each point's steady force, which force control reaches first;
    then the ram is held at the point's constant speed (position-ramp tracking, so its mean speed
    is exact) until the force drifts less than ``steady_N_s`` over ``window_s`` (at most
    ``max_hold_s``). The points are the speed held and the mean force over that window, read by
    ``hil identify paste`` from the record."""

    probe_N: list[float] = setting([250.0, 600.0], unit="N", minval=50.0, maxval=750.0, doc="the two probe forces")
    probe_s: float = setting(2.0, unit="s", above=0.0, maxval=60.0, doc="least hold at each probe force; the last "
                             "probe_window_s is measured once the force is steady there")
    probe_window_s: float = setting(2.0, unit="s", above=0.0, maxval=60.0)
    points: int = setting(5, minval=2, maxval=50, doc="steady points, their predicted forces spread evenly over "
                          "force_range_N above the paste's zero-flow force")
    force_range_N: list[float] = setting([350.0, 700.0], unit="N", minval=0.0, maxval=750.0, length=2,
                                         doc="where the points are (the force settles faster the higher it is: G(F) ~ F^2)")
    window_s: float = setting(3.0, unit="s", above=0.0, maxval=60.0, doc="steady window (the drift's fit: "
                              "~0.06 N/s standard error over 3 s with the 7 N load cell)")
    steady_N_s: float = setting(0.1, unit="N/s", above=0.0, maxval=1000.0, doc="force drift allowed over the window")
    max_hold_s: float = setting(30.0, unit="s", above=0.0, maxval=3600.0)
    approach_s: float = setting(2.0, unit="s", above=0.0, maxval=60.0, doc="longest force-controlled approach")
    kp_V_per_N: float = setting(0.02, unit="V/N", above=0.0, maxval=10.0, doc="force loop P")
    ki_V_per_N_s: float = setting(0.05, unit="V/(N s)", minval=0.0, maxval=100.0, doc="force loop I")
    kp_V_per_mm: float = setting(150.0, unit="V/mm", above=0.0, maxval=1e5, doc="ram position loop P")
    ki_V_per_mm_s: float = setting(1500.0, unit="V/(mm s)", minval=0.0, maxval=1e7, doc="ram position loop I")
    K_r_mm_s_per_V: float = setting(0.333, unit="mm/s/V", above=0.0, maxval=100.0, doc="feedforward gain")
    force: str = setting("force_N")
    ram: str = setting("ram")

    def __post_init__(self):
        if len(self.probe_N) != 2 or self.probe_N[0] >= self.probe_N[1]:
            raise SettingsError("probe_N", "expected two increasing forces")
        if self.force_range_N[0] >= self.force_range_N[1]:
            raise SettingsError("force_range_N", "expected [low, high] with low < high")


@controller
class PasteId(Controller):
    """Paper III's paste bulk-velocity identification (ram-velocity steps, steady forces)"""

    name = "paste-id"
    Settings = PasteIdSettings

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        s = self.settings
        check_ram_rig(rig, s.force, s.ram, "paste identification")
        self.T = rig.sample_period_s
        self.probe_forces = list(s.probe_N)
        self.phase = ("probe", 0)
        self.t_phase = 0
        self.integral = 0.0
        self.probe: list[dict] = []
        self.points: list[dict] = []
        self.line = None
        self._hist: list[tuple[int, float, float]] = []     # (k, F, x) of the current phase
        self.failed: list[str] = []

    def _start(self, phase: tuple, k: int) -> None:
        self.phase, self.t_phase, self._hist = phase, k, []

    def _force_u(self, F_ref: float, F: float) -> float:
        s = self.settings
        e = F_ref - F
        u = s.kp_V_per_N * e + self.integral
        if -10.0 < u < 10.0:
            self.integral += s.ki_V_per_N_s * e * self.T
        return u

    def _targets(self) -> list[tuple[float, float]]:
        """(speed mm/s, predicted force N) of each point from the probe's line: forces spread over
        the range, starting 50 N above the force where the paste stops flowing."""
        s = self.settings
        slope, offset = self.line
        lo, hi = s.force_range_N
        lo = max(lo, -offset / slope + 50.0)
        if lo >= hi:
            return []
        return [(slope * F + offset, F) for F in np.linspace(lo, hi, s.points)]

    def step(self, sample: Sample) -> list[float]:
        s = self.settings
        k = sample.k
        F = sample[s.force]
        x = sample[f"{s.ram}_mm"]
        kind, i = self.phase
        self._hist.append((k, F, x))
        el = (k - self.t_phase) * self.T
        if kind == "probe":
            return self._probe_step(i, k, F, el)
        if kind == "approach":
            return self._approach_step(i, k, F, x, el)
        return self._hold_step(i, k, x, el)

    def _probe_step(self, i: int, k: int, F: float, el: float) -> list[float]:
        """One sample of probe ``i``: force control at its force (N), ``el`` s into the phase."""
        s = self.settings
        F_probe = self.probe_forces[i]
        u = self._force_u(F_probe, F)
        n_w = round(s.probe_window_s / self.T)
        if el >= s.probe_s and (k - self.t_phase) % 50 == 0:
            w = self._hist[-n_w:]
            Fs = np.array([h[1] for h in w])
            drift = float(np.polyfit(np.arange(len(w)) * self.T, Fs, 1)[0])
            if not (abs(Fs.mean() - F_probe) <= 1.0 and abs(drift) <= s.steady_N_s) and el < s.max_hold_s:
                return [u]                      # not steady at the probe force yet
            v = (w[-1][2] - w[0][2]) / ((w[-1][0] - w[0][0]) * self.T)
            self.probe.append({"force_N": float(Fs.mean()), "velocity_mm_s": v, "drift_N_s": round(drift, 3),
                               "hold_s": round(el, 3)})
            if i == 0:
                self._start(("probe", 1), k)
                return [u]
            low, high = self.probe[-2], self.probe[-1]
            if low["velocity_mm_s"] < 1e-3 and len(self.probe) < 6:
                # the low probe force is below where the paste flows (no speed holds it): probe
                # halfway up instead (the high probe is measured again after it)
                self.probe_forces[0] = (self.probe_forces[0] + self.probe_forces[1]) / 2.0
                self.integral = 0.0
                self._start(("probe", 0), k)
                return [u]
            slope = (high["velocity_mm_s"] - low["velocity_mm_s"]) / (high["force_N"] - low["force_N"])
            self.line = (slope, low["velocity_mm_s"] - slope * low["force_N"])
            self.targets = self._targets() if slope > 0 else []
            if len(self.targets) < 2:
                self.failed.append(f"the probe's line (slope {slope * 1e3:.4f} (um/s)/N, offset "
                                   f"{self.line[1] * 1e3:.2f} um/s) leaves fewer than two points in force_range_N")
                self.done = True
                return [0.0]
            self._start(("approach", 0), k)
        return [u]

    def _approach_step(self, i: int, k: int, F: float, x: float, el: float) -> list[float]:
        """One sample of the approach to point ``i``: force control at its predicted force (N)."""
        s = self.settings
        _, F_pt = self.targets[i]
        u = self._force_u(F_pt, F)
        # reached: the force's mean over the last 100 ms within 2 N of the prediction (the
        # closer the hold starts to its steady force, the sooner it is steady)
        if el >= 0.3 and (k - self.t_phase) % 10 == 0:
            last = self._hist[-100:]
            near = abs(sum(h[1] for h in last) / len(last) - F_pt) <= 2.0
        else:
            near = False
        if near or el >= s.approach_s:
            self._start(("hold", i), k)
            self.x0, self.ix = x, 0.0
        return [u]

    def _hold_step(self, i: int, k: int, x: float, el: float) -> list[float]:
        """One sample of the hold at point ``i``: ram-velocity control at its speed (mm/s) till the force is steady."""
        s = self.settings
        v_pt, F_pt = self.targets[i]
        # hold: ram-velocity control at the point's constant speed (position-ramp tracking)
        e = self.x0 + v_pt * el - x
        u = v_pt / s.K_r_mm_s_per_V + s.kp_V_per_mm * e + s.ki_V_per_mm_s * self.ix
        if -10.0 < u < 10.0:
            self.ix += e * self.T
        n_w = round(s.window_s / self.T)
        if el >= s.window_s and len(self._hist) >= n_w and (k - self.t_phase) % 50 == 0:
            w = self._hist[-n_w:]
            t = np.array([(h[0] - w[0][0]) * self.T for h in w])
            Fs = np.array([h[1] for h in w])
            drift = float(np.polyfit(t, Fs, 1)[0])
            if abs(drift) <= s.steady_N_s or el >= s.max_hold_s:
                self.points.append({"velocity_cmd_mm_s": v_pt, "k0": w[0][0], "k1": w[-1][0], "force_N": float(Fs.mean()),
                                    "drift_N_s": round(drift, 3), "steady": abs(drift) <= s.steady_N_s,
                                    "hold_s": round(el, 3), "predicted_N": F_pt})
                if i + 1 < len(self.targets):
                    self.integral = 0.0
                    self._start(("approach", i + 1), k)
                else:
                    self.done = True
        return [u]

    def stats(self) -> dict:
        return {"probe": self.probe, "points": self.points, "failed": self.failed,
                "probe_line_um_s_per_N": None if self.line is None else [self.line[0] * 1e3, self.line[1] * 1e3]}
