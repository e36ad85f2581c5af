"""The virtual table-top CNC: two feed-drive axes (Paper I), encoders, DAC, optional milling (Paper II).

Nodes: ``CNC_ENC`` (node 1: both encoder counters and the two-channel DAC) and ``CNC_DYN``
(node 2: the dynamometer, present when milling is enabled).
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



class VirtualCnc:
    machine = "cnc"
    command_messages = ("CNC_DAC",)

    def __init__(self, p: CncParams, schema: Schema, period_s: float = 1e-3):
        self.p = p
        self.T = period_s
        self.x = FeedDriveAxis(p.tau_x_s, p.K_x, period_s, p.friction, p.substeps, p.x0_mm)
        self.y = FeedDriveAxis(p.tau_y_s, p.K_y, period_s, p.friction, p.substeps, p.y0_mm)
        self.u = [0.0, 0.0]                      # held DAC voltages, V
        self.t_s = 0.0
        self.milling = MillingProcess(p.milling) if p.milling.enabled else None
        self.node_names = ("CNC_ENC", "CNC_DYN") if self.milling else ("CNC_ENC",)
        self._enc = schema.message("CNC_ENCODER")
        self._dyn = schema.message("DYNAMOMETER")
        self._rx, self._ry = p.resolution_x_mm, p.resolution_y_mm
        self._noise = random.Random(p.seed)
        self.forces_N = (0.0, 0.0, 0.0)
        if self.milling is not None:
            # the tool's positions at the last samples, newest last: the advance over one tooth
            # period is read from them (linear between samples)
            back = self.milling.tooth_period_s / period_s
            self._back_i = int(back)
            self._back_f = back - self._back_i
            self._hist = deque([(self.x.x_mm, self.y.x_mm)] * (self._back_i + 2), maxlen=self._back_i + 2)

    # node side ----------------------------------------------------------------
    def apply_command(self, message: str, values: tuple) -> None:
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
            fx, fy, fz = self.milling.forces_advance(self.t_s, *self.tooth_advance_mm())
            n = self.p.milling.noise_N
            if n > 0:
                fx += self._noise.gauss(0.0, n)
                fy += self._noise.gauss(0.0, n)
                fz += self._noise.gauss(0.0, n)
            self.forces_N = (fx, fy, fz)
            out.append((self._dyn.frame_id, self._dyn.encode_raw(tuple(
                max(-25000, min(25000, round(f * 100.0))) for f in self.forces_N))))
        return out

    def status(self) -> dict:
        return {"t_s": self.t_s, "x_mm": self.x.x_mm, "y_mm": self.y.x_mm, "vx_mm_s": self.x.v_mm_s,
                "vy_mm_s": self.y.v_mm_s, "u_V": list(self.u), "forces_N": list(self.forces_N),
                "breakaways": self.x.breakaways + self.y.breakaways}


def _wrap32(c: int) -> int:
    return ((c + 2**31) % 2**32) - 2**31
