"""The virtual table-top CNC: two feed-drive axes (Paper I), encoders, DAC, optional milling (Paper II).

Nodes: ``CNC_ENC`` (node 1: both encoder counters and the two-channel DAC, and on a milling rig
with the ``CNC_SPINDLE`` outputs the spindle drive's speed input and the Z stage's position
command: :class:`Toolhead`) and ``CNC_DYN`` (node 2: the dynamometer, present when milling is
enabled).
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field, replace

from drivers.schema import Schema
from hilconf import derived, setting

from .axis import FeedDriveAxis, FrictionParams
from .milling import MillingParams, MillingProcess

#: Paper I identification of the table-top CNC.
PAPER1_AXES = {"tau_x_s": 9.943e-3, "tau_y_s": 1.044e-2, "K_x": 1.882, "K_y": 1.764}
DAC_LIMIT_V = 10.0
DYN_RANGE_N = 250.0


@dataclass(frozen=True)
class CncParams:
    """``[devices.cnc]`` (+ ``.friction``): the two feed drives, first order, Paper I's by default."""

    tau_x_s: float = setting(PAPER1_AXES["tau_x_s"], unit="s", above=0.0, maxval=10.0)
    tau_y_s: float = setting(PAPER1_AXES["tau_y_s"], unit="s", above=0.0, maxval=10.0)
    K_x: float = setting(PAPER1_AXES["K_x"], unit="mm/s/V", above=0.0, maxval=1000.0)
    K_y: float = setting(PAPER1_AXES["K_y"], unit="mm/s/V", above=0.0, maxval=1000.0)
    friction: FrictionParams = field(default_factory=FrictionParams)
    substeps: int = setting(2, minval=1, maxval=100, doc="integration steps per period (with friction)")
    x0_mm: float = setting(0.0, unit="mm", minval=-1e4, maxval=1e4)
    y0_mm: float = setting(0.0, unit="mm", minval=-1e4, maxval=1e4)
    encoder_noise_counts: float = setting(0.0, unit="counts", minval=0.0, maxval=1e6, doc="off: the encoder is digital")
    encoder_offset_counts: int = setting(0, unit="counts", minval=-2**31, maxval=2**31 - 1,
                                         doc="counter value at x = 0 (a counter powers up anywhere)")
    seed: int = setting(1, minval=0)
    resolution_x_mm: float = derived(1.075e-4, doc="from the rig's encoder driver table")
    resolution_y_mm: float = derived(1.075e-4)
    milling: MillingParams = derived(MillingParams(), doc="from [devices.milling]")

    def check(self, ctx: tuple, path: str) -> "CncParams":
        """``ctx``: (resolution_x_mm, resolution_y_mm, milling parameters)."""
        rx, ry, milling = ctx
        return replace(self, resolution_x_mm=rx, resolution_y_mm=ry, milling=milling)



class Toolhead:
    """The spindle drive and the Z stage of a milling rig, commanded over ``CNC_SPINDLE``.

    Spindle: the drive's 0-10 V speed input (a negative voltage reads as 0) times ``rpm_per_V``,
    rounded to its setpoint step, reached at ``spindle_accel_rpm_s``. Z: a positioning stage (its
    own servo) told a position, ``u_z`` times ``mm_per_V``, rounded to its step; it follows first
    order (``z_tau_s``) at most ``z_max_mm_s``, and stands on its target once within a
    thousandth of a step (a stage reaches its step; it does not creep forever)."""

    def __init__(self, p: MillingParams, period_s: float):
        self.p = p
        self._E = math.exp(-period_s / p.z_tau_s)
        self._dz_max = p.z_max_mm_s * period_s
        self._drpm_max = p.spindle_accel_rpm_s * period_s
        if p.start == "in_cut":
            self.rpm, self.z_mm = p.spindle_rpm, p.surface_z_mm - p.depth_of_cut_mm
        else:
            self.rpm, self.z_mm = 0.0, self._z_target(p.z_safe_mm)
        self.rpm_cmd, self.z_cmd = self.rpm, self.z_mm

    def _z_target(self, z_mm: float) -> float:
        st = self.p.z_step_mm
        return round(round(z_mm / st) * st, 9)             # (0.3, not 300 * 0.001 = 0.30000000000000004)

    def command(self, u_spindle_V: float, u_z_V: float) -> None:
        p = self.p
        rpm = max(0.0, u_spindle_V) * p.spindle_rpm_per_V
        self.rpm_cmd = round(round(rpm / p.spindle_step_rpm) * p.spindle_step_rpm, 6)
        self.z_cmd = self._z_target(u_z_V * p.z_mm_per_V)

    def step(self) -> None:
        d = self.rpm_cmd - self.rpm
        if d:
            self.rpm = self.rpm_cmd if abs(d) <= self._drpm_max else self.rpm + math.copysign(self._drpm_max, d)
        e = self.z_cmd - self.z_mm
        if e:
            dz = e * (1.0 - self._E)
            if abs(dz) > self._dz_max:
                dz = math.copysign(self._dz_max, dz)
            z = self.z_mm + dz
            self.z_mm = self.z_cmd if abs(self.z_cmd - z) < 1e-3 * self.p.z_step_mm else z

    @property
    def depth_mm(self) -> float:
        """The tool tip's depth below the stock's top, mm (<= 0: above it)."""
        return self.p.surface_z_mm - self.z_mm


class VirtualCnc:
    machine = "cnc"

    def __init__(self, p: CncParams, schema: Schema, period_s: float = 1e-3):
        self.p = p
        self.T = period_s
        self.x = FeedDriveAxis(p.tau_x_s, p.K_x, period_s, p.friction, p.substeps, p.x0_mm)
        self.y = FeedDriveAxis(p.tau_y_s, p.K_y, period_s, p.friction, p.substeps, p.y0_mm)
        self.u = [0.0, 0.0]                      # held DAC voltages, V
        self.t_s = 0.0
        self.milling = MillingProcess(p.milling) if p.milling.enabled else None
        self.head = Toolhead(p.milling, period_s) if self.milling and p.milling.spindle_rpm_per_V else None
        self.command_messages = ("CNC_DAC", "CNC_SPINDLE") if self.head else ("CNC_DAC",)
        self.node_names = ("CNC_ENC", "CNC_DYN") if self.milling else ("CNC_ENC",)
        self._enc = schema.message("CNC_ENCODER")
        self._dyn = schema.message("DYNAMOMETER")
        self._rx, self._ry = p.resolution_x_mm, p.resolution_y_mm
        self._noise = random.Random(p.seed)
        self.forces_N = (0.0, 0.0, 0.0)
        self.crash_samples = 0                   # samples the tool moved in the stock without cutting speed
        if self.milling is not None:
            # the tool's positions at the last samples, newest last: the advance over one tooth
            # period is read from them (linear between samples); with a spindle on the wire, the
            # history covers the longest tooth period it cuts at (min_cutting_rpm)
            self._set_back()
            n = self._back_i + 2
            if self.head is not None:
                n = max(n, int(60.0 / (p.milling.min_cutting_rpm * p.milling.flutes) / period_s) + 2)
            self._hist = deque([(self.x.x_mm, self.y.x_mm)] * n, maxlen=n)

    def _set_back(self) -> None:
        back = self.milling.tooth_period_s / self.T
        self._back_i = int(back)
        self._back_f = back - self._back_i

    # node side ----------------------------------------------------------------
    def apply_command(self, message: str, values: tuple) -> None:
        if message == "CNC_SPINDLE":
            u_z, u_spindle = values                  # (the DBC's signal order)
            self.head.command(u_spindle, u_z)
            return
        ux, uy = values
        # the DAC saturates at +-10 V (the wire's range is the same; kept explicit here)
        self.u[0] = min(DAC_LIMIT_V, max(-DAC_LIMIT_V, ux))
        self.u[1] = min(DAC_LIMIT_V, max(-DAC_LIMIT_V, uy))

    def step(self) -> None:
        self.x.step(self.u[0])
        self.y.step(self.u[1])
        self.t_s += self.T
        if self.milling is not None:
            self._hist.append((self.x.x_mm, self.y.x_mm))
            if self.head is not None:
                self.head.step()

    def tooth_advance_mm(self) -> tuple[float, float]:
        """The tool's advance (dx, dy) mm over the last tooth period."""
        h, i, f = self._hist, self._back_i, self._back_f
        (xa, ya), (xb, yb) = h[-1 - i], h[-2 - i]           # p(t - i T), p(t - (i + 1) T)
        x0, y0 = xa + f * (xb - xa), ya + f * (yb - ya)
        x1, y1 = h[-1]
        return x1 - x0, y1 - y0

    def counts(self) -> tuple[int, int]:
        off = self.p.encoder_offset_counts
        cx = math.floor(self.x.x_mm / self._rx) + off
        cy = math.floor(self.y.x_mm / self._ry) + off
        n = self.p.encoder_noise_counts
        if n > 0:
            cx += round(self._noise.gauss(0.0, n))
            cy += round(self._noise.gauss(0.0, n))
        return _wrap32(cx), _wrap32(cy)

    def measurements(self) -> list[tuple[int, bytes]]:
        out = [(self._enc.frame_id, self._enc.encode_raw(self.counts()))]
        if self.milling is not None:
            fx, fy, fz = self._cut_forces()
            n = self.p.milling.noise_N
            if n > 0:
                fx += self._noise.gauss(0.0, n)
                fy += self._noise.gauss(0.0, n)
                fz += self._noise.gauss(0.0, n)
            self.forces_N = (fx, fy, fz)
            out.append((self._dyn.frame_id, self._dyn.encode_raw(tuple(
                max(-25000, min(25000, round(f * 100.0))) for f in self.forces_N))))
        return out

    def _cut_forces(self) -> tuple[float, float, float]:
        """The forces on the tool this sample, N (before the dynamometer's noise)."""
        head = self.head
        if head is None:
            return self.milling.forces_advance(self.t_s, *self.tooth_advance_mm())
        depth = head.depth_mm
        if depth <= 0.0:                                    # the tool above the stock
            return 0.0, 0.0, 0.0
        if head.rpm < self.p.milling.min_cutting_rpm:
            (x0, y0), (x1, y1) = self._hist[-2], self._hist[-1]
            d = math.hypot(x1 - x0, y1 - y0)
            if d < 1e-7:                                    # (standing still: no chip, no force)
                return 0.0, 0.0, 0.0
            self.crash_samples += 1                         # rubbing, not cutting: full scale against the motion
            return -DYN_RANGE_N * (x1 - x0) / d, -DYN_RANGE_N * (y1 - y0) / d, 0.0
        if self.milling.set_cut(head.rpm, depth, self.t_s):
            self._set_back()
        return self.milling.forces_advance(self.t_s, *self.tooth_advance_mm())

    def status(self) -> dict:
        d = {"t_s": self.t_s, "x_mm": self.x.x_mm, "y_mm": self.y.x_mm, "vx_mm_s": self.x.v_mm_s,
             "vy_mm_s": self.y.v_mm_s, "u_V": list(self.u), "forces_N": list(self.forces_N),
             "breakaways": self.x.breakaways + self.y.breakaways}
        if self.head is not None:
            d.update(spindle_rpm=self.head.rpm, z_mm=self.head.z_mm, crash_samples=self.crash_samples)
        return d


def _wrap32(c: int) -> int:
    return ((c + 2**31) % 2**32) - 2**31
