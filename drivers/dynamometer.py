"""Three-component cutting-force dynamometer (CNC milling): forces in N as the DBC scales them."""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import setting

from .base import DEFAULT_STALE_AFTER, InputDriver
from .schema import MessageCodec


@dataclass(frozen=True)
class DynamometerConfig:
    """``[drivers.NAME]`` with ``kind = "dynamometer"``; offsets_N are subtracted (drift zeroing)."""

    message: str = setting("DYNAMOMETER")
    offsets_N: tuple[float, ...] = setting((0.0, 0.0, 0.0), unit="N", length=3, minval=-1e5, maxval=1e5,
                                           doc="[f_x, f_y, f_z] subtracted (drift zeroing)")
    stale_after_samples: int = setting(DEFAULT_STALE_AFTER, unit="samples", minval=1, maxval=10_000, doc="samples without a frame before the input is stale")




class Dynamometer(InputDriver):
    kind = "dynamometer"

    def __init__(self, name: str, cfg: DynamometerConfig, codec: MessageCodec):
        super().__init__(name, codec, ("f_x", "f_y", "f_z"), cfg.stale_after_samples)
        self.cfg = cfg
        self.forces_N = (0.0, 0.0, 0.0)

    def _update(self, values: list, k: int) -> None:
        ox, oy, oz = self.cfg.offsets_N
        self.forces_N = (values[0] - ox, values[1] - oy, values[2] - oz)

    def sample_signals(self) -> tuple[tuple[str, str], ...]:
        return tuple((f"{self.name}_{a}_N", "N") for a in "xyz")

    def sample_values(self) -> tuple[float, float, float]:
        return self.forces_N

    def status(self, k: int) -> dict:
        d = super().status(k)
        d.update(f_x_N=self.forces_N[0], f_y_N=self.forces_N[1], f_z_N=self.forces_N[2])
        return d
