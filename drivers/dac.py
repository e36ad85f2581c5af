"""+-10 V DAC: volts -> code, saturation, quantisation, a flag when it clipped.

The code width and volts per code come from the wire schema (the DAC signal's bit length and
scale: 16 bits, 10/32767 V per code), so the driver and the wire cannot disagree. ``limit_V``
saturates below the schema's own range where a rig wants a tighter limit.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hilconf import SettingsError, setting

from .errors import SchemaError
from .schema import MessageCodec

#: The DAC range of both rigs, V.
FULL_SCALE_V = 10.0

_INF = math.inf


@dataclass(frozen=True)
class DacConfig:
    """``[drivers.NAME]`` with ``kind = "dac"``.

    limit_V: saturation magnitude, V (0 < limit <= the schema's range, 10 V). safe_V: the value
    applied for a non-finite request, V (inside +-limit_V). per_V, per_V_unit: what one volt
    means at the device (a spindle drive's rpm per V, a Z stage's mm per V), stated once here and
    told to the controller (``RigInfo.parameters["output_scales"]``) and to a virtual twin; none
    for a drive whose volts are the command (the feed drives).
    """

    message: str = setting(doc="the DBC message carrying the code")
    signal: str = setting(doc="this channel's signal in it")
    limit_V: float = setting(FULL_SCALE_V, unit="V", above=0.0, maxval=FULL_SCALE_V, doc="saturation magnitude")
    safe_V: float = setting(0.0, unit="V", minval=-FULL_SCALE_V, maxval=FULL_SCALE_V,
                            doc="applied when an output is held safe (inside +-limit_V)")
    every_samples: int = setting(1, unit="samples", minval=1, maxval=1000,
                                 doc="the command frame goes out every this many samples (1: every sample; else a "
                                     "multiple of the heartbeat period, at counter % every == 0); the node holds it between")
    per_V: float | None = setting(None, above=0.0, maxval=1e6, doc="engineering units per volt at the device (with per_V_unit)")
    per_V_unit: str | None = setting(None, choices=("rpm", "mm"), doc="the unit of per_V: rpm (a spindle drive), mm (a Z stage)")

    def __post_init__(self):
        if abs(self.safe_V) > self.limit_V:
            raise SettingsError("safe_V", f"{self.safe_V} V is outside +-limit_V = {self.limit_V} V")
        if (self.per_V is None) != (self.per_V_unit is None):
            raise SettingsError("per_V" if self.per_V is None else "per_V_unit",
                                "per_V and per_V_unit go together (e.g. per_V = 1000.0, per_V_unit = \"rpm\")")




@dataclass(frozen=True)
class DacOutput:
    """What one conversion did: the code on the wire and the volts it produces."""

    code: int
    volts: float
    clipped: bool
    invalid: bool


class Dac:
    """One DAC channel. Keeps the last applied code and volts, and counts clips and invalid requests."""

    kind = "dac"

    def __init__(self, name: str, cfg: DacConfig, codec: MessageCodec):
        spec = codec.signal(cfg.signal)
        if spec.scale <= 0 or spec.offset != 0:
            raise SchemaError(f"{codec.name}.{cfg.signal} is not a DAC code (needs offset 0, positive scale)")
        self.name = name
        self.cfg = cfg
        self.message = codec.name
        self.signal = cfg.signal
        self.index = codec.index(cfg.signal)
        self.volts_per_code = float(spec.scale)
        unipolar = spec.minimum >= 0            # (a 0-10 V input: a VFD's speed)
        self.limit_V = min(cfg.limit_V, spec.maximum, spec.maximum if unipolar else -spec.minimum)
        self.min_V = 0.0 if unipolar else -self.limit_V
        if not self.min_V <= cfg.safe_V <= self.limit_V:
            raise SchemaError(f"{codec.name}.{cfg.signal} spans [{self.min_V:g}, {self.limit_V:g}] V; safe_V = {cfg.safe_V} V is outside it")
        self._code_hi = min(spec.raw_hi, math.floor(self.limit_V / self.volts_per_code + 1e-9))
        self._code_lo = max(spec.raw_lo, -self._code_hi)
        self.safe_code = round(cfg.safe_V / self.volts_per_code)
        self.code = self.safe_code
        self.volts = self.code * self.volts_per_code
        self.clipped = False
        self.clips = 0
        self.invalid = 0

    def set(self, volts: float) -> int:
        """:meth:`convert` without its result object (the per-sample path): the code."""
        if volts.__class__ is float and -_INF < volts < _INF:      # (NaN fails the comparison too)
            code = round(volts / self.volts_per_code)
            if self._code_lo <= code <= self._code_hi:
                self.code, self.clipped = code, False
                v = code * self.volts_per_code
                lim = self.limit_V
                self.volts = lim if v > lim else (-lim if v < -lim else v)
                return code
        return self.convert(volts).code

    def convert(self, volts: float) -> DacOutput:
        """Saturate to +-limit_V and quantise to the nearest code; non-finite -> the safe value."""
        if not (isinstance(volts, (int, float)) and math.isfinite(volts)):
            self.invalid += 1
            self.code, self.clipped = self.safe_code, False
            self.volts = self.code * self.volts_per_code
            return DacOutput(self.code, self.volts, False, True)
        code = round(volts / self.volts_per_code)
        clipped = False
        if code > self._code_hi:
            code, clipped = self._code_hi, True
        elif code < self._code_lo:
            code, clipped = self._code_lo, True
        if clipped:
            self.clips += 1
        self.code, self.clipped = code, clipped
        # code * scale can exceed the limit by float noise (the DBC's 10/32767 is printed rounded)
        self.volts = min(self.limit_V, max(-self.limit_V, code * self.volts_per_code))
        return DacOutput(code, self.volts, clipped, False)

    def status(self) -> dict:
        return {"kind": self.kind, "message": self.message, "volts": self.volts, "code": self.code,
                "clipped": self.clipped, "clips": self.clips, "invalid": self.invalid}


class DacBank:
    """The DAC channels that share one command message: volts in, one frame out.

    Every signal of the message must have a channel (a frame always carries all of them).
    """

    def __init__(self, codec: MessageCodec, dacs: Sequence[Dac]):
        by_index = {d.index: d for d in dacs}
        missing = [s for i, s in enumerate(codec.signal_names) if i not in by_index]
        if missing or len(by_index) != len(dacs):
            raise SchemaError(f"{codec.name} needs one DAC channel per signal; missing {missing or 'none'}"
                              f"{'' if len(by_index) == len(dacs) else ', and two channels share a signal'}")
        self.codec = codec
        self.frame_id = codec.frame_id
        self.dacs = tuple(by_index[i] for i in range(len(codec.signal_names)))
        self.names = tuple(d.name for d in self.dacs)
        every = {d.cfg.every_samples for d in self.dacs}
        if len(every) > 1:
            raise SchemaError(f"{codec.name}: its channels {', '.join(self.names)} share one frame; their every_samples "
                              f"differ ({', '.join(map(str, sorted(every)))})")
        self.every_samples = every.pop()

    def encode(self, volts: Sequence[float]) -> bytes:
        """Convert each channel (schema order) and pack the codes into one payload."""
        if len(volts) != len(self.dacs):
            raise ValueError(f"{self.codec.name}: {len(volts)} values for {len(self.dacs)} channels")
        return self.codec.encode_raw([d.set(v) for d, v in zip(self.dacs, volts)])

    def encode_safe(self) -> bytes:
        return self.codec.encode_raw([d.safe_code for d in self.dacs])

    @property
    def applied_V(self) -> tuple[float, ...]:
        return tuple(d.volts for d in self.dacs)
