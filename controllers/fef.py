"""FEF controllers: ``nmpc``, Paper III's process level solved on line (CasADi + IPOPT, one solve
per sample: 5-30 ms here, so for lockstep runs and design studies, not a 1 kHz realtime loop; the
explicit MPC is what runs in realtime).

Each sample: the ram velocity (filtered over ``velocity_window`` samples: one encoder count per
period is 0.025 mm/s on the FEF rig, more than the 0.01 mm/s extrusion speed), the force, the
disturbance estimate of the adaptive observer (eq. 8-10), then the NMPC of eq. (13) with the
emphasis ``q_dF`` of the schedule's current row; the first control move is the command.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

from gateway.protocol import RigInfo, Sample
from hilconf import SettingsError, setting

from .base import Controller, ControllerError
from .extrusion import DisturbanceObserver, ExtrusionModel, ObserverSettings
from .nmpc import NmpcSettings
from .registry import controller

_NMPC_KEYS = ("q_dV_max", "q_dF_max", "R", "dt_s", "substeps")


@dataclass(frozen=True)
class NmpcControllerSettings:
    """The reference schedule, the nominal model (paste line from ``hil identify paste``) and the
    NMPC's weights. ``schedule``: rows ``[t_s, V_ref_mm_s, F_ref_N, q_dF]`` from the controller's
    first sample, each held until the next (``q_dF`` in [0, q_dF_max]: 0 full velocity emphasis,
    q_dF_max full force emphasis); ``duration_s``: then done."""

    schedule: list = setting([[0.0, 0.0, 400.0, 10.0], [1.0, 0.01, 400.0, 0.0]], doc="[t_s, V_ref_mm_s, F_ref_N, q_dF] rows")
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
        from .nmpc import Nmpc
        self.model = ExtrusionModel(**{k: getattr(s, k) for k in ("slope_um_s_per_N", "offset_um_s", "l0_mm")})
        ns = NmpcSettings(**{k: getattr(s, k) for k in _NMPC_KEYS})
        self.nmpc = Nmpc(self.model, ns)

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        s = self.settings
        for n in (s.force, f"{s.ram}_mm"):
            if n not in rig.signal_names:
                raise ControllerError(f"rig {rig.name} has no signal {n!r}; signals: {', '.join(rig.signal_names)}")
        if len(rig.output_names) != 1:
            raise ControllerError(f"the NMPC drives one output (the ram); rig {rig.name} has {', '.join(rig.output_names)}")
        self.T = rig.sample_period_s
        self.obs = DisturbanceObserver(self.model, self.T, ObserverSettings())
        self._x: list[float] = []
        self.k0 = None
        self.row = 0
        self.failed = 0
        self.d_hat_seen = [0.0, 0.0]

    def resume(self, sample: Sample) -> None:
        k0 = self.k0
        self.reset(self.rig)
        self.k0 = k0

    def velocity_mm_s(self, x_mm: float) -> float:
        buf = self._x
        buf.append(x_mm)
        n = self.settings.velocity_window
        if len(buf) > n + 1:
            del buf[0]
        return (buf[-1] - buf[0]) / ((len(buf) - 1) * self.T) if len(buf) > 1 else 0.0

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
        V = self.velocity_mm_s(sample[f"{s.ram}_mm"])
        d_hat = self.obs.update(F, V) if s.observer else 0.0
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
