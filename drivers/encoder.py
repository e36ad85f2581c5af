"""Quadrature encoder: counts -> mm, 32-bit wrap-around, velocity by differencing."""
from __future__ import annotations

from dataclasses import dataclass, replace

from hilconf import derived, setting

from .base import DEFAULT_STALE_AFTER, InputDriver
from .schema import MessageCodec

#: The table-top CNC's linear resolution (Paper I): 0.1075 um per count, in mm.
CNC_RESOLUTION_MM = 1.075e-4
#: Default ``max_speed_mm_s``: 1 m/s, faster than any table-top axis (rig files state their own).
DEFAULT_MAX_SPEED_MM_S = 1000.0
#: The most refused second frames one step is taken to cover (a node catching up after a stall:
#: the virtual nodes advance through at most 32 missing SYNCs, ``[devices.sync] max_gap_samples``).
MAX_CATCH_UP = 32
#: Counts a step may exceed ``max_speed_mm_s * samples * T`` by (quantisation of both readings).
PLAUSIBLE_SLACK_COUNTS = 2


@dataclass(frozen=True)
class EncoderConfig:
    """``[drivers.NAME]`` with ``kind = "encoder"``.

    resolution_mm: travel per count, mm (> 0). invert: count direction opposite to the axis.
    sample_period_s: the SYNC period used for velocity, s. stale_after_samples: samples without a
    frame before the driver reports stale.
    """

    message: str = setting(doc="the DBC message carrying the count")
    signal: str = setting(doc="the count's signal in it")
    resolution_mm: float = setting(unit="mm/count", above=0.0, maxval=1.0, doc="travel per count")
    invert: bool = setting(False, doc="count direction opposite to the axis")
    stale_after_samples: int = setting(DEFAULT_STALE_AFTER, unit="samples", minval=1, maxval=10_000, doc="samples without a frame before the input is stale")
    max_speed_mm_s: float = setting(DEFAULT_MAX_SPEED_MM_S, unit="mm/s", above=0.0, maxval=1e5,
                                    doc="the fastest the axis can physically move, margin included: a larger step "
                                        "between two frames is refused as implausible")
    sample_period_s: float = derived(1e-3, doc="the SYNC period (the rig's), s, for velocity")

    def check(self, sample_period_s: float, path: str) -> "EncoderConfig":
        return replace(self, sample_period_s=sample_period_s)




class Encoder(InputDriver):
    """Position and velocity of one axis from a wrapping hardware counter.

    The counter is ``bits`` wide (32 on the wire) and wraps; the driver unwraps it, so position is
    continuous across the wrap as long as fewer than 2**31 counts pass between two frames.
    ``position_mm`` is relative to counter zero (or to :meth:`home`). ``velocity_mm_s`` is the
    backward difference over the samples since the previous frame (a missed frame widens the step,
    it does not double the speed), or over the answers since it, where a lagging node answered two
    SYNCs in one sample and the second was refused (:meth:`answered_again`): its next step covers
    both periods, and read over one it would have been twice the speed (a spurious ``speed_limit``
    in realtime; ``caught_up`` counts these steps).

    Plausibility (:meth:`plausible`): a step from the last accepted count larger than
    ``max_speed_mm_s`` allows over the samples since it (plus 2 counts) is refused as
    ``implausible``; the last value holds and the refused frame counts towards staleness. A device
    that really restarted at another count is taken once the samples since its last accepted frame
    allow the step (by then it is stale, and the safety supervisor's ``input_jump`` holds it).
    """

    kind = "encoder"

    def __init__(self, name: str, cfg: EncoderConfig, codec: MessageCodec):
        super().__init__(name, codec, (cfg.signal,), cfg.stale_after_samples)
        spec = codec.signal(cfg.signal)
        self.bits = spec.length
        self._modulus = 1 << self.bits
        self._half = 1 << (self.bits - 1)
        self.cfg = cfg
        self.resolution_mm = cfg.resolution_mm
        self._sign = -1 if cfg.invert else 1
        self._T = cfg.sample_period_s
        self.counts: int | None = None       # last raw counter value
        self.unwrapped: int = 0              # counts since counter zero, unwrapped
        self._home = 0
        self.position_mm = 0.0
        self.velocity_mm_s = 0.0
        self.wraps = 0
        self._max_step = cfg.max_speed_mm_s * cfg.sample_period_s / cfg.resolution_mm   # counts per sample
        self._i = self.indices[0]
        self._again = 0                      # second frames refused since the last accepted one
        self.caught_up = 0                   # accepted frames whose step covered such refused answers

    def answered_again(self, k: int) -> None:
        """Told by the dispatcher of a refused second frame of this message in sample ``k`` (a device
        answers each SYNC once): from a lagging node catching up, it is one more SYNC answered, and
        the next accepted step covers its period too (at most :data:`MAX_CATCH_UP` of them)."""
        if self._again < MAX_CATCH_UP:
            self._again += 1

    def _periods(self, k: int) -> int:
        """SYNC periods the step from the last accepted frame covers: the samples since it, or the
        answers since it (each refused second frame one), whichever is more."""
        dk = k - self.last_k
        n = 1 + self._again
        return dk if dk >= n else n

    def plausible(self, values: tuple, k: int) -> str | None:
        """None when the count is a step the axis can make since the last accepted one, else why not."""
        last = self.counts
        if last is None:
            return None
        delta = ((values[self._i] - last + self._half) % self._modulus) - self._half
        dk = self._periods(k)
        if abs(delta) > self._max_step * dk + PLAUSIBLE_SLACK_COUNTS:
            return (f"{self.name} stepped {delta * self.resolution_mm:+.4f} mm in {dk} sample(s); at most "
                    f"{self._max_step * dk * self.resolution_mm:.4f} mm at max_speed_mm_s = {self.cfg.max_speed_mm_s:g}")
        return None

    def _update(self, values: list, k: int) -> None:
        self.update_counts(values[0], k)

    def on_frame(self, values: tuple, k: int) -> None:
        """As :meth:`InputDriver.on_frame`, for its one signal (no list per frame)."""
        self.update_counts(values[self._i], k)
        self.last_k = k
        self.frames += 1

    def update_counts(self, counts: int, k: int) -> None:
        """Take a raw counter value read in sample ``k`` (what :meth:`on_frame` does per frame)."""
        if self.counts is None:
            self.unwrapped = counts
            self.velocity_mm_s = 0.0
        else:
            delta = ((counts - self.counts + self._half) % self._modulus) - self._half
            raw_delta = counts - self.counts
            if raw_delta != delta:
                self.wraps += 1
            self.unwrapped += delta
            dk = self._periods(k) if self.last_k is not None else 1
            if self._again:
                self._again = 0
                self.caught_up += 1
            self.velocity_mm_s = self._sign * delta * self.resolution_mm / (dk * self._T)
        self.counts = counts
        self.position_mm = self._sign * (self.unwrapped - self._home) * self.resolution_mm

    def sample_signals(self) -> tuple[tuple[str, str], ...]:
        """(name, unit) of the values this driver puts in a sample."""
        return ((f"{self.name}_mm", "mm"), (f"{self.name}_mm_s", "mm/s"))

    def sample_values(self) -> tuple[float, float]:
        return (self.position_mm, self.velocity_mm_s)

    def home(self, position_mm: float = 0.0) -> None:
        """Make the current position read ``position_mm``."""
        self._home = self.unwrapped - round(self._sign * position_mm / self.resolution_mm)
        self.position_mm = self._sign * (self.unwrapped - self._home) * self.resolution_mm

    def status(self, k: int) -> dict:
        d = super().status(k)
        d.update(position_mm=self.position_mm, velocity_mm_s=self.velocity_mm_s, counts=self.counts, wraps=self.wraps,
                 caught_up=self.caught_up)
        return d
