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

from gateway.protocol import RigInfo, Sample

from .contour import PAPER1, PathFollower


@dataclass(frozen=True)
class CccSettings:
    contour: str = "diamond"
    size_mm: float = 10.0
    speed_mm_s: float = 8.0
    settle_s: float = 0.3
    kp: float = 25.0          # V/mm
    ki: float = 250.0         # V/(mm s)
    wp: float = 50.0          # V/mm on the contour error
    wi: float = 500.0         # V/(mm s)
    feedforward: bool = True
    K_x: float = PAPER1["K_x"]
    K_y: float = PAPER1["K_y"]
    T: float = 1e-3
    limit_V: float = 10.0


class CrossCoupled(PathFollower):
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
