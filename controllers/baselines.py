"""Koren's cross-coupled control (CCC, Koren 1980), the classic contouring baseline of Paper I.

Each axis has its own loop, here PI on position with velocity feed-forward
(``u = v_r / K + kp e + ki int e``; Koren's original has no feed-forward, which would leave a
following error of ``v / (K kp)`` on every segment and make the comparison meaningless), and the
cross-coupling controller acts on the estimated contour error ``eps = C_x e_x - C_y e_y``
(``C_x = sin theta``, ``C_y = cos theta`` of the reference direction; on a curve the same line
approximation, as in Koren's scheme) through a PI ``W``: ``u_x += C_x W(eps)``, ``u_y -= C_y W(eps)``,
which pushes the tool back across the path. The gains are hand-tuned on the virtual table-top
CNC (defaults below) and not from a paper.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hillink.protocol import RigInfo, Sample
from hilconf import setting

from .contour import PAPER1, PathFollower
from .registry import controller


@dataclass(frozen=True)
class CccSettings:
    """Koren's cross-coupled control on the path (contour, size_mm, speed_mm_s, settle_s as for
    hierarchical): PI per axis with velocity feed-forward, PI on the estimated contour error."""

    contour: str = setting("diamond", doc="diamond, freeform, or a G-code file")
    size_mm: float = setting(10.0, unit="mm", above=0.0, maxval=1000.0, doc="the built-in contour's size")
    speed_mm_s: float = setting(8.0, unit="mm/s", above=0.0, maxval=1000.0, doc="the interpolator's feed")
    settle_s: float = setting(0.3, unit="s", minval=0.0, maxval=600.0, doc="time held at the path's end")
    kp: float = setting(25.0, unit="V/mm", minval=0.0, maxval=1e4, doc="axis proportional gain")
    ki: float = setting(250.0, unit="V/(mm s)", minval=0.0, maxval=1e6, doc="axis integral gain")
    wp: float = setting(50.0, unit="V/mm", minval=0.0, maxval=1e4, doc="proportional gain on the contour error")
    wi: float = setting(500.0, unit="V/(mm s)", minval=0.0, maxval=1e6, doc="integral gain on the contour error")
    feedforward: bool = setting(True, doc="velocity feed-forward v_r / K")
    K_x: float = setting(PAPER1["K_x"], unit="mm/s/V", above=0.0, maxval=1e4, doc="x axis gain (feed-forward)")
    K_y: float = setting(PAPER1["K_y"], unit="mm/s/V", above=0.0, maxval=1e4, doc="y axis gain (feed-forward)")
    T: float = setting(1e-3, unit="s", above=0.0, maxval=1.0, doc="sample period (must be the rig's)")
    limit_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="output saturation")


@controller
class CrossCoupled(PathFollower):
    """Koren's cross-coupled control (CCC), Paper I's classic contouring baseline"""

    name = "ccc"
    Settings = CccSettings

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        self.ix = self.iy = self.ie = 0.0

    def step(self, sample: Sample) -> list[float]:
        s = self.settings
        if self.k0 is None:
            self.k0 = sample.k
        n = len(self.ref.x)
        i = min(sample.k - self.k0, n - 1)
        rx, ry = self.ref.x[i], self.ref.y[i]
        ex, ey = rx - sample["x_mm"], ry - sample["y_mm"]
        th = self.ref.theta[i]
        cx, cy = math.sin(th), math.cos(th)
        eps = cx * ex - cy * ey
        j = min(i + 1, n - 1)
        vx = (self.ref.x[j] - rx) / s.T if s.feedforward else 0.0
        vy = (self.ref.y[j] - ry) / s.T if s.feedforward else 0.0
        w = s.wp * eps + s.wi * self.ie
        ux = vx / s.K_x + s.kp * ex + s.ki * self.ix + cx * w
        uy = vy / s.K_y + s.kp * ey + s.ki * self.iy - cy * w
        lim = s.limit_V
        sat = False
        if abs(ux) > lim:
            ux, sat = math.copysign(lim, ux), True
        if abs(uy) > lim:
            uy, sat = math.copysign(lim, uy), True
        if sat:
            self.saturated += 1
        else:                                 # integrate only while not saturated (anti-windup)
            self.ix += ex * s.T
            self.iy += ey * s.T
            self.ie += eps * s.T
        if i >= n - 1:
            self.done = True
        return [ux, uy]
