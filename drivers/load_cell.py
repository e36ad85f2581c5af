"""Load cell read through an ADC: raw counts -> N, with gain, offset, tare and overload."""
from __future__ import annotations

from dataclasses import dataclass

from dataclasses import replace

from hilconf import SettingsError, derived, setting

from .base import DEFAULT_STALE_AFTER, InputDriver
from .schema import MessageCodec

#: Omega LC-305 rated load (Paper III), N.
LC305_RATED_N = 4448.0
#: The FEF force measurement resolution (Paper III), N.
FEF_RESOLUTION_N = 7.0
#: Default ``max_rate_N_per_s``: 1000 N in one millisecond (rig files state their own).
DEFAULT_MAX_RATE_N_PER_S = 1e6


@dataclass(frozen=True)
class LoadCellConfig:
    """``[drivers.NAME]`` with ``kind = "load_cell"``.

    gain_N_per_count: force per ADC count, N (its magnitude is the resolution: one count).
    offset_counts: ADC reading at zero load. rated_N: the cell's rated load, N; above it the
    reading is flagged overloaded. tare_N: force subtracted from the reading, N (``tare()`` sets it).
    """

    message: str = setting("LOAD_CELL")
    signal: str = setting("raw")
    gain_N_per_count: float = setting(FEF_RESOLUTION_N, unit="N/count", minval=-1e4, maxval=1e4,
                                      doc="force per ADC count (its magnitude is the resolution); not 0")
    offset_counts: float = setting(0.0, unit="counts", minval=-1e6, maxval=1e6, doc="the ADC reading at zero load")
    rated_N: float = setting(LC305_RATED_N, unit="N", above=0.0, maxval=1e6, doc="rated load; above it: overloaded")
    tare_N: float = setting(0.0, unit="N", minval=-1e6, maxval=1e6, doc="subtracted from the reading")
    stale_after_samples: int = setting(DEFAULT_STALE_AFTER, unit="samples", minval=1, maxval=10_000, doc="samples without a frame before the input is stale")
    max_rate_N_per_s: float = setting(DEFAULT_MAX_RATE_N_PER_S, unit="N/s", above=0.0, maxval=1e9,
                                      doc="the fastest the force can change, margin included: a larger step between "
                                          "two frames (beyond two counts) is refused as implausible")
    sample_period_s: float = derived(1e-3, doc="the SYNC period (the rig's), s")

    def check(self, sample_period_s: float, path: str) -> "LoadCellConfig":
        return replace(self, sample_period_s=sample_period_s)

    def __post_init__(self):
        if self.gain_N_per_count == 0:
            raise SettingsError("gain_N_per_count", "must not be 0 (allowed: non-zero, |gain| <= 1e4 N/count)")




class LoadCell(InputDriver):
    """Force from a load-cell amplifier and ADC.

    ``gross_N = gain * (raw - offset)``; ``force_N = gross_N - tare_N``. The reading moves in steps
    of ``resolution_N = |gain|`` (7 N on the FEF rig). ``overload`` is set while the gross load
    exceeds the rating or the ADC sits at either end of its range (the true load is unknown there).
    A step from the last accepted reading beyond ``max_rate_N_per_s`` over the samples since it
    (plus two counts) is refused as ``implausible`` (:meth:`plausible`); the last value holds.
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
        self._max_step_N = cfg.max_rate_N_per_s * cfg.sample_period_s
        self._slack_N = 2 * abs(cfg.gain_N_per_count)
        self._i = self.indices[0]

    def plausible(self, values: tuple, k: int) -> str | None:
        """None when the force step since the last accepted reading is one the rig can make."""
        if self.raw is None:
            return None
        step = self.gain * (values[self._i] - self.raw)
        dk = max(1, k - self.last_k)
        if abs(step) > self._max_step_N * dk + self._slack_N:
            return (f"{self.name} stepped {step:+.0f} N in {dk} sample(s); at most {self._max_step_N * dk + self._slack_N:.0f} N "
                    f"at max_rate_N_per_s = {self.cfg.max_rate_N_per_s:g}")
        return None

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
