"""``speed_limit``: the vector speed of encoder axes, or a PMAC table feed, above ``max_mm_s``.

The axes' speed is judged over the frames' time, not one sample's difference: the displacement
from the newest frame back to the one ``window_samples`` (10) before it, over the samples between
them plus the recent spread of the axes' nodes' heartbeat lags (:meth:`SafetySupervisor.lag_allowance`),
at most half the window. A node that answers SYNC late has its frames taken for later samples;
when it catches up, one sample's step covers the periods it lagged, and read over one sample that
was a speed the drive cannot reach (a host that stalled tripped ``speed_limit`` at 36 mm/s on an
18.8 mm/s drive). A steady lag shifts every frame alike and is no allowance, so a real overspeed
is seen within the window (10 ms: the drives' time constant is 10-20 ms) at full sensitivity; while
a node's lag varies by L samples the limit reads up to (window + L) / window higher.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from drivers.errors import ConfigError
from hilconf import setting

from .base import Interlock, RigIO, at, interlock, need_input, need_outputs

#: frames kept per axis for the windowed speed (more than any window: a gap is at most a few)
RING = 64


@dataclass(frozen=True)
class SpeedLimitSettings:
    """The vector speed of encoder ``inputs``, or a PMAC ``feed_input``'s table feed, above
    ``max_mm_s`` stops ``outputs``."""

    max_mm_s: float = setting(unit="mm/s", above=0.0, maxval=1e4)
    inputs: tuple[str, ...] = setting((), doc="encoder inputs whose vector speed is limited")
    feed_input: str | None = setting(None, doc="a PMAC feed input")
    outputs: tuple[str, ...] = setting((), doc="the outputs it stops (default all)")
    window_samples: int = setting(10, unit="samples", minval=1, maxval=RING - 2,
                                  doc="the axes' speed is their displacement over this many samples of frame time")

    def check(self, io: RigIO, path: str) -> "SpeedLimitSettings":
        for n in self.inputs:
            need_input(at(path, "inputs"), n, io, ("encoder",))
        if self.feed_input is not None:
            need_input(at(path, "feed_input"), self.feed_input, io, ("pmac_feed",))
        if not self.inputs and self.feed_input is None:
            raise ConfigError(at(path, "inputs"), "a speed limit needs encoder inputs or a feed_input")
        return replace(self, outputs=need_outputs(at(path, "outputs"), self.outputs, io))


@interlock("speed_limit", SpeedLimitSettings)
class SpeedLimit(Interlock):
    fault = "speed_limit"

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self._axes = [sup.inputs[n] for n in settings.inputs]
        self._names = tuple(settings.inputs)
        self._feed = sup.inputs[settings.feed_input] if settings.feed_input else None
        # per axis, its frames' samples and positions (mm) in a ring, newest at _head (one per new frame)
        self._rk = [[-1] * RING for _ in self._axes]
        self._rx = [[0.0] * RING for _ in self._axes]
        self._head = [-1] * len(self._axes)
        self._n = [0] * len(self._axes)

    def _axis_speed(self, i: int, a, k: int) -> tuple[float, int, int]:
        """Axis ``i``'s speed over its frames' time (mm/s), the samples it spans, the lag allowed."""
        kf = a.last_k
        if kf is None:
            return 0.0, 0, 0
        rk, rx = self._rk[i], self._rx[i]
        h = self._head[i]
        if h < 0 or rk[h] != kf:                 # a new frame: into the ring
            h = (h + 1) % RING
            rk[h], rx[h] = kf, a.position_mm
            self._head[i] = h
            if self._n[i] < RING:
                self._n[i] += 1
        n = self._n[i]
        if n < 2:
            return 0.0, 0, 0
        w = self.s.window_samples
        back = w if w < n else n - 1             # the frame ~w frames back, then further while too recent
        j = (h - back) % RING
        while back < n - 1 and kf - rk[j] < w:
            back += 1
            j = (h - back) % RING
        span = kf - rk[j]
        if span <= 0:
            return 0.0, 0, 0
        lag = self.sup.lag_allowance(self._names[i], k)
        if lag > w // 2:
            lag = w // 2                         # (a bogus heartbeat costs at most a third of the sensitivity)
        return (rx[h] - rx[j]) / ((span + lag) * self.sup.T), span, lag

    def check(self, k: int) -> None:
        s = self.s
        if self._axes:
            v2 = 0.0
            span = lag = 0
            for i, a in enumerate(self._axes):
                v, span, lag = self._axis_speed(i, a, k)
                v2 += v * v
            v = math.sqrt(v2)
            if v > s.max_mm_s:
                self.sup.latch(k, self, "", f"table speed {v:.2f} mm/s above {s.max_mm_s:g} mm/s (over {span} samples "
                                            f"of frame time" + (f" + {lag} of nodes' lag" if lag else "") + ")", s.outputs)
        p = self._feed
        if p is not None and p.last_k is not None and p.feed_mm_s > s.max_mm_s:
            self.sup.latch(k, self, "", f"PMAC table feed {p.feed_mm_s:.2f} mm/s above {s.max_mm_s:g} mm/s", s.outputs)
