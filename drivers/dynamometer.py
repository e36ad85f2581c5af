"""Three-component cutting-force dynamometer (CNC milling): forces in N as the DBC scales them."""
from __future__ import annotations

from dataclasses import dataclass, replace

from hilconf import derived, setting

from .base import DEFAULT_STALE_AFTER, InputDriver
from .schema import MessageCodec

#: Default ``max_rate_N_per_s``: 1000 N in one millisecond, more than the DBC's +-250 N range
#: (no check); rig files state their own.
DEFAULT_MAX_RATE_N_PER_S = 1e6
#: A step may exceed ``max_rate_N_per_s * samples * T`` by this much (two 0.01 N counts and noise).
PLAUSIBLE_SLACK_N = 0.5


@dataclass(frozen=True)
class DynamometerConfig:
    """``[drivers.NAME]`` with ``kind = "dynamometer"``; offsets_N are subtracted (drift zeroing)."""

    message: str = setting("DYNAMOMETER")
    offsets_N: tuple[float, ...] = setting((0.0, 0.0, 0.0), unit="N", length=3, minval=-1e5, maxval=1e5,
                                           doc="[f_x, f_y, f_z] subtracted (drift zeroing)")
    stale_after_samples: int = setting(DEFAULT_STALE_AFTER, unit="samples", minval=1, maxval=10_000, doc="samples without a frame before the input is stale")
    max_rate_N_per_s: float = setting(DEFAULT_MAX_RATE_N_PER_S, unit="N/s", above=0.0, maxval=1e9,
                                      doc="the fastest any component can change, margin included: a larger step "
                                          "between two frames is refused as implausible")
    sample_period_s: float = derived(1e-3, doc="the SYNC period (the rig's), s")

    def check(self, sample_period_s: float, path: str) -> "DynamometerConfig":
        return replace(self, sample_period_s=sample_period_s)




class Dynamometer(InputDriver):
    """Forces (f_x, f_y, f_z) in N less the offsets. A component stepping from the last accepted
    reading faster than ``max_rate_N_per_s`` is refused as ``implausible`` (:meth:`plausible`)."""

    kind = "dynamometer"

    def __init__(self, name: str, cfg: DynamometerConfig, codec: MessageCodec):
        super().__init__(name, codec, ("f_x", "f_y", "f_z"), cfg.stale_after_samples)
        self.cfg = cfg
        self.forces_N = (0.0, 0.0, 0.0)
        self._raw: tuple | None = None
        self._max_step_N = cfg.max_rate_N_per_s * cfg.sample_period_s

    def plausible(self, values: tuple, k: int) -> str | None:
        last = self._raw
        if last is None:
            return None
        dk = max(1, k - self.last_k)
        lim = self._max_step_N * dk + PLAUSIBLE_SLACK_N
        for axis, i, prev in zip("xyz", self.indices, last):
            step = values[i] - prev
            if step > lim or step < -lim:
                return (f"{self.name} f_{axis} stepped {step:+.2f} N in {dk} sample(s); at most {lim:.2f} N "
                        f"at max_rate_N_per_s = {self.cfg.max_rate_N_per_s:g}")
        return None

    def _update(self, values: list, k: int) -> None:
        ox, oy, oz = self.cfg.offsets_N
        self._raw = (values[0], values[1], values[2])
        self.forces_N = (values[0] - ox, values[1] - oy, values[2] - oz)

    def sample_signals(self) -> tuple[tuple[str, str], ...]:
        return tuple((f"{self.name}_{a}_N", "N") for a in "xyz")

    def sample_values(self) -> tuple[float, float, float]:
        return self.forces_N

    def status(self, k: int) -> dict:
        d = super().status(k)
        d.update(f_x_N=self.forces_N[0], f_y_N=self.forces_N[1], f_z_N=self.forces_N[2])
        return d
