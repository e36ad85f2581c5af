"""A line-profile sensor: the deposited line's width a fixed distance behind the nozzle.

Virtual only on this project's rigs (``LINE_SENSOR``, node 6, frame ``LINE_PROFILE``): the virtual
FEF's sensor reads the bead it deposits. A real FEF rig would have a laser profilometer or a
camera looking at the line behind the nozzle; its node would send the same frame. The width
reaches the record from the rig side, so a run's thickness figures never depend on what the
controller believes it extruded.
"""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import SettingsError, setting

from .base import DEFAULT_STALE_AFTER, InputDriver
from .schema import MessageCodec


@dataclass(frozen=True)
class LineProfileConfig:
    """``[drivers.NAME]`` with ``kind = "line_profile"``: the frame, read as it is (um, mm)."""

    message: str = setting("LINE_PROFILE")
    every_samples: int = setting(10, unit="samples", minval=1, maxval=100,
                                 doc="the sensor reports every this many samples, at counter % every == 0 (10: 100 Hz, "
                                     "a profilometer's rate; every sample would not fit the FEF sample in half the bus)")
    stale_after_samples: int = setting(DEFAULT_STALE_AFTER, unit="samples", minval=1, maxval=10_000,
                                       doc="samples without a frame before the input is stale")

    def __post_init__(self):
        if self.stale_after_samples <= self.every_samples:
            raise SettingsError("stale_after_samples", f"{self.stale_after_samples} is not above every_samples = "
                                f"{self.every_samples}: the input would be stale between its reports")


class LineProfile(InputDriver):
    """Width (mm) of the line at ``s`` (mm from the start of the dash it lies in), that dash's
    number (modulo 8), and whether the sensor sees a line there at all (``valid``; the width is 0
    where it does not). A periodic input (``every_samples``): between its reports its value holds
    and it is not late."""

    kind = "line_profile"

    def __init__(self, name: str, cfg: LineProfileConfig, codec: MessageCodec):
        super().__init__(name, codec, ("width_um", "s_dash", "dash", "valid"), cfg.stale_after_samples)
        self.cfg = cfg
        self.every_samples = cfg.every_samples
        self.width_mm = 0.0
        self.s_mm = 0.0
        self.dash = 0
        self.valid = False

    def sample_signals(self) -> tuple[tuple[str, str], ...]:
        n = self.name
        return ((f"{n}_width_mm", "mm"), (f"{n}_s_mm", "mm"), (f"{n}_dash", "dash number mod 8"), (f"{n}_valid", "0/1"))

    def sample_values(self) -> tuple:
        return (self.width_mm, self.s_mm, float(self.dash), float(self.valid))

    def _update(self, values: list, k: int) -> None:
        width_um, s_mm, dash, valid = values
        self.width_mm = width_um * 1e-3
        self.s_mm = s_mm
        self.dash = dash
        self.valid = bool(valid)

    def status(self, k: int) -> dict:
        d = super().status(k)
        d.update(width_mm=self.width_mm, s_mm=self.s_mm, dash=self.dash, valid=self.valid)
        return d
