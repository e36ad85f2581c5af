"""Three-component cutting-force dynamometer (CNC milling): forces in N as the DBC scales them."""
from __future__ import annotations

from dataclasses import dataclass

from .base import DEFAULT_STALE_AFTER, InputDriver
from .config import Section
from .schema import MessageCodec


@dataclass(frozen=True)
class DynamometerConfig:
    """``[drivers.NAME]`` with ``kind = "dynamometer"``; offsets_N are subtracted (drift zeroing)."""

    message: str = "DYNAMOMETER"
    offsets_N: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stale_after_samples: int = DEFAULT_STALE_AFTER

    @classmethod
    def from_section(cls, sec: Section, sample_period_s: float) -> "DynamometerConfig":
        offs = sec.get_any("offsets_N", [0.0, 0.0, 0.0])
        if (not isinstance(offs, list) or len(offs) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in offs)):
            from .errors import ConfigError
            raise ConfigError(sec.key("offsets_N"), f"expected three numbers [f_x, f_y, f_z] in N, got {offs!r}")
        return cls(message=sec.get_str("message", "DYNAMOMETER"), offsets_N=tuple(float(v) for v in offs),
                   stale_after_samples=sec.get_int("stale_after_samples", DEFAULT_STALE_AFTER, minval=1, maxval=10_000))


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
