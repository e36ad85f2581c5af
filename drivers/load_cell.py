"""Load cell read through an ADC: raw counts -> N, with gain, offset, tare and overload."""
from __future__ import annotations

from dataclasses import dataclass

from .base import DEFAULT_STALE_AFTER, InputDriver
from .config import Section
from .schema import MessageCodec

#: Omega LC-305 rated load (Paper III), N.
LC305_RATED_N = 4448.0
#: The FEF force measurement resolution (Paper III), N.
FEF_RESOLUTION_N = 7.0


@dataclass(frozen=True)
class LoadCellConfig:
    """``[drivers.NAME]`` with ``kind = "load_cell"``.

    gain_N_per_count: force per ADC count, N (its magnitude is the resolution: one count).
    offset_counts: ADC reading at zero load. rated_N: the cell's rated load, N; above it the
    reading is flagged overloaded. tare_N: force subtracted from the reading, N (``tare()`` sets it).
    """

    message: str = "LOAD_CELL"
    signal: str = "raw"
    gain_N_per_count: float = FEF_RESOLUTION_N
    offset_counts: float = 0.0
    rated_N: float = LC305_RATED_N
    tare_N: float = 0.0
    stale_after_samples: int = DEFAULT_STALE_AFTER

    @classmethod
    def from_section(cls, sec: Section, sample_period_s: float) -> "LoadCellConfig":
        gain = sec.get_float("gain_N_per_count", FEF_RESOLUTION_N, minval=-1e4, maxval=1e4)
        if gain == 0:
            from .errors import ConfigError
            raise ConfigError(sec.key("gain_N_per_count"), "must not be 0 (allowed: non-zero, |gain| <= 1e4 N/count)")
        return cls(
            message=sec.get_str("message", "LOAD_CELL"),
            signal=sec.get_str("signal", "raw"),
            gain_N_per_count=gain,
            offset_counts=sec.get_float("offset_counts", 0.0, minval=-1e6, maxval=1e6),
            rated_N=sec.get_float("rated_N", LC305_RATED_N, above=0.0, maxval=1e6),
            tare_N=sec.get_float("tare_N", 0.0, minval=-1e6, maxval=1e6),
            stale_after_samples=sec.get_int("stale_after_samples", DEFAULT_STALE_AFTER, minval=1, maxval=10_000),
        )


class LoadCell(InputDriver):
    """Force from a load-cell amplifier and ADC.

    ``gross_N = gain * (raw - offset)``; ``force_N = gross_N - tare_N``. The reading moves in steps
    of ``resolution_N = |gain|`` (7 N on the FEF rig). ``overload`` is set while the gross load
    exceeds the rating or the ADC sits at either end of its range (the true load is unknown there).
    """

    kind = "load_cell"

    def __init__(self, name: str, cfg: LoadCellConfig, codec: MessageCodec):
        super().__init__(name, codec, (cfg.signal,), cfg.stale_after_samples)
        spec = codec.signal(cfg.signal)
        self._adc_lo, self._adc_hi = spec.raw_lo, spec.raw_hi
        self.cfg = cfg
        self.gain = cfg.gain_N_per_count
        self.offset = cfg.offset_counts
        self.rated_N = cfg.rated_N
        self.tare_N = cfg.tare_N
        self.raw: int | None = None
        self.gross_N = 0.0
        self.force_N = 0.0
        self.overload = False
        self.overloads = 0

    @property
    def resolution_N(self) -> float:
        return abs(self.gain)

    def _update(self, values: list, k: int) -> None:
        self.update_raw(values[0])

    def update_raw(self, raw: int) -> None:
        self.raw = raw
        self.gross_N = self.gain * (raw - self.offset)
        self.force_N = self.gross_N - self.tare_N
        over = abs(self.gross_N) > self.rated_N or raw <= self._adc_lo or raw >= self._adc_hi
        if over and not self.overload:
            self.overloads += 1
        self.overload = over

    def sample_signals(self) -> tuple[tuple[str, str], ...]:
        return ((f"{self.name}_N", "N"),)

    def sample_values(self) -> tuple[float]:
        return (self.force_N,)

    def tare(self) -> float:
        """Zero the reading at the present load; returns the tare, N."""
        self.tare_N = self.gross_N
        self.force_N = 0.0
        return self.tare_N

    def status(self, k: int) -> dict:
        d = super().status(k)
        d.update(force_N=self.force_N, raw=self.raw, overload=self.overload, tare_N=self.tare_N)
        return d
