"""The wire schema: ``drivers/rig.dbc`` loaded with cantools, and a fast codec compiled from it.

The DBC file is the one definition of every frame. cantools reads it; for each message whose
signals are plain little-endian integers (every message of ``rig.dbc``) this module compiles a
:class:`MessageCodec` that packs and unpacks with integer shifts, which is ~5-10x faster than
``cantools.database.Message.encode/decode`` and bit-identical to them (tests check both ways).
A message the fast path cannot express (big-endian, float or multiplexed signals) falls back to
cantools itself, so a DBC edit never silently breaks the wire.

Decoding checks what the DBC states: the payload length (DLC) and every signal's [min, max].
A violation raises :class:`~drivers.errors.FrameError`; the dispatcher turns that into a counted,
logged-once rejection, never an exception in the sample loop.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cantools

from .errors import EncodeError, FrameError, SchemaError

#: The DBC shipped with the package.
DEFAULT_DBC = Path(__file__).with_name("rig.dbc")

#: CANopen SYNC identifier; the gateway's sample clock.
SYNC_ID = 0x080


@dataclass(frozen=True)
class SignalSpec:
    """One integer signal: bit position, width, scaling and the range the DBC allows."""

    name: str
    start: int            # LSB bit position (Intel order)
    length: int           # bits
    signed: bool
    scale: float
    offset: float
    minimum: float        # physical
    maximum: float        # physical
    unit: str
    raw_lo: int           # smallest raw value inside [minimum, maximum]
    raw_hi: int           # largest raw value inside [minimum, maximum]
    choices: Mapping[int, str] | None

    @property
    def is_integer(self) -> bool:
        """True when physical == raw (scale 1, offset 0): values stay Python ints."""
        return self.scale == 1 and self.offset == 0

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


class MessageCodec:
    """Encode/decode one message of the schema.

    ``decode`` returns the physical values as a tuple in signal order (``index(name)`` gives the
    position), so drivers bind to positions once and the loop never builds a dict.
    """

    def __init__(self, message: cantools.database.Message):
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.length: int = message.length
        self.senders: tuple[str, ...] = tuple(message.senders)
        self.receivers: tuple[str, ...] = tuple(sorted(message.receivers))
        self.comment: str = message.comment or ""
        self._message = message
        self.signals: tuple[SignalSpec, ...] = tuple(_signal_spec(s) for s in message.signals)
        self.signal_names: tuple[str, ...] = tuple(s.name for s in self.signals)
        self._index = {s.name: i for i, s in enumerate(self.signals)}
        self.fast = all(_fast_ok(s) for s in message.signals) and not message.is_multiplexed()
        # (shift, mask, sign_bit or 0, scale, offset, is_integer, raw_lo, raw_hi)
        self._plan = tuple(
            (s.start, s.mask, (1 << (s.length - 1)) if s.signed else 0, s.scale, s.offset,
             s.is_integer, s.raw_lo, s.raw_hi)
            for s in self.signals
        )

    def index(self, signal: str) -> int:
        try:
            return self._index[signal]
        except KeyError:
            raise SchemaError(
                f"message {self.name} has no signal {signal!r}; it has {', '.join(self.signal_names)}"
            ) from None

    def signal(self, name: str) -> SignalSpec:
        return self.signals[self.index(name)]

    # ---------------------------------------------------------------- encode
    def encode_raw(self, raws: Sequence[int]) -> bytes:
        """Pack raw integer codes (signal order). Codes are range-checked against the DBC."""
        if len(raws) != len(self._plan):
            raise EncodeError(f"{self.name}: expected {len(self._plan)} raw values, got {len(raws)}")
        word = 0
        for raw, (shift, mask, _sign, _sc, _off, _isint, lo, hi) in zip(raws, self._plan):
            if not lo <= raw <= hi:
                raise EncodeError(f"{self.name}: raw value {raw} outside [{lo}, {hi}]")
            word |= (raw & mask) << shift
        return word.to_bytes(self.length, "little")

    def encode(self, values: Mapping[str, float] | Sequence[float]) -> bytes:
        """Pack physical values, by name (mapping) or in signal order (sequence).

        Values are rounded to the nearest code; a value outside its signal's [min, max] or not a
        finite number raises :class:`EncodeError` (drivers saturate before they encode).
        """
        if isinstance(values, Mapping):
            try:
                seq = [values[n] for n in self.signal_names]
            except KeyError as exc:
                raise EncodeError(f"{self.name}: missing signal {exc.args[0]!r}; needs {', '.join(self.signal_names)}") from None
        else:
            seq = values
        if not self.fast:
            try:
                return bytes(self._message.encode(dict(zip(self.signal_names, seq)), strict=True))
            except Exception as exc:  # cantools raises several types
                raise EncodeError(f"{self.name}: {exc}") from exc
        if len(seq) != len(self._plan):
            raise EncodeError(f"{self.name}: expected {len(self._plan)} values, got {len(seq)}")
        word = 0
        for value, (shift, mask, _sign, scale, offset, isint, lo, hi), spec in zip(seq, self._plan, self.signals):
            if isint and type(value) is int:
                raw = value
            else:
                try:
                    raw = round((value - offset) / scale)
                except (TypeError, ValueError, OverflowError):
                    raise EncodeError(f"{self.name}.{spec.name}: {value!r} is not a finite number") from None
            if not lo <= raw <= hi:
                raise EncodeError(
                    f"{self.name}.{spec.name}: {value!r} {spec.unit} outside [{spec.minimum}, {spec.maximum}]")
            word |= (raw & mask) << shift
        return word.to_bytes(self.length, "little")

    # ---------------------------------------------------------------- decode
    def decode(self, data: bytes) -> tuple:
        """Unpack a payload into physical values (signal order); raises :class:`FrameError`."""
        if len(data) != self.length:
            raise FrameError("bad_length", f"{self.name} (0x{self.frame_id:03X}) has {len(data)} bytes, the schema says {self.length}")
        if not self.fast:
            return self._decode_cantools(data)
        word = int.from_bytes(data, "little")
        out = []
        for shift, mask, sign, scale, offset, isint, lo, hi in self._plan:
            raw = (word >> shift) & mask
            if sign and raw & sign:
                raw -= mask + 1
            if not lo <= raw <= hi:
                self._raise_range(len(out), raw)
            out.append(raw if isint else raw * scale + offset)
        return tuple(out)

    def decode_raw(self, data: bytes) -> tuple[int, ...]:
        """Unpack raw integer codes (no scaling); same checks as :meth:`decode`."""
        if len(data) != self.length:
            raise FrameError("bad_length", f"{self.name} (0x{self.frame_id:03X}) has {len(data)} bytes, the schema says {self.length}")
        word = int.from_bytes(data, "little")
        out = []
        for shift, mask, sign, _scale, _offset, _isint, lo, hi in self._plan:
            raw = (word >> shift) & mask
            if sign and raw & sign:
                raw -= mask + 1
            if not lo <= raw <= hi:
                self._raise_range(len(out), raw)
            out.append(raw)
        return tuple(out)

    def decode_dict(self, data: bytes) -> dict[str, float]:
        return dict(zip(self.signal_names, self.decode(data)))

    def _raise_range(self, i: int, raw: int):
        s = self.signals[i]
        phys = raw if s.is_integer else raw * s.scale + s.offset
        raise FrameError(
            "out_of_range",
            f"{self.name}.{s.name} = {phys:g} {s.unit} (raw {raw}) is outside the schema range [{s.minimum:g}, {s.maximum:g}]",
        )

    def _decode_cantools(self, data: bytes) -> tuple:
        try:
            decoded = self._message.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises DecodeError, ValueError, KeyError...
            raise FrameError("undecodable", f"{self.name} (0x{self.frame_id:03X}) payload {data.hex()} does not decode: {exc}") from None
        out = []
        for i, s in enumerate(self.signals):
            if s.name not in decoded:  # multiplexed signal not present in this frame
                out.append(None)
                continue
            v = decoded[s.name]
            if isinstance(v, float) and not math.isfinite(v):
                raise FrameError("undecodable", f"{self.name}.{s.name} is not a finite number ({v!r})")
            if (s.minimum is not None and v < s.minimum) or (s.maximum is not None and v > s.maximum):
                raise FrameError("out_of_range", f"{self.name}.{s.name} = {v!r} {s.unit} is outside the schema range [{s.minimum}, {s.maximum}]")
            out.append(v)
        return tuple(out)

    def __repr__(self) -> str:
        return f"MessageCodec({self.name}, 0x{self.frame_id:03X}, dlc={self.length}, fast={self.fast})"


def _fast_ok(sig: cantools.database.Signal) -> bool:
    return (sig.byte_order == "little_endian" and not sig.is_float and sig.multiplexer_ids is None
            and not sig.is_multiplexer and sig.scale != 0)


def _signal_spec(sig: cantools.database.Signal) -> SignalSpec:
    bits_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    bits_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    scale = float(sig.scale) if sig.scale != int(sig.scale) else int(sig.scale)
    offset = float(sig.offset) if sig.offset != int(sig.offset) else int(sig.offset)
    lo_phys = sig.minimum if sig.minimum is not None else bits_lo * scale + offset
    hi_phys = sig.maximum if sig.maximum is not None else bits_hi * scale + offset
    if scale > 0:
        raw_lo = math.ceil((lo_phys - offset) / scale - 1e-9)
        raw_hi = math.floor((hi_phys - offset) / scale + 1e-9)
    elif scale < 0:
        raw_lo = math.ceil((hi_phys - offset) / scale - 1e-9)
        raw_hi = math.floor((lo_phys - offset) / scale + 1e-9)
    else:
        raw_lo, raw_hi = bits_lo, bits_hi
    raw_lo, raw_hi = max(raw_lo, bits_lo), min(raw_hi, bits_hi)
    return SignalSpec(
        name=sig.name, start=sig.start, length=sig.length, signed=sig.is_signed, scale=scale,
        offset=offset, minimum=lo_phys, maximum=hi_phys, unit=sig.unit or "",
        raw_lo=raw_lo, raw_hi=raw_hi,
        choices={int(k): str(v) for k, v in sig.choices.items()} if sig.choices else None,
    )


class Schema:
    """All messages of one DBC, by name and by id."""

    def __init__(self, path: str | Path = DEFAULT_DBC):
        self.path = Path(path)
        try:
            self.db = cantools.database.load_file(str(self.path), strict=True)
        except FileNotFoundError:
            raise SchemaError(f"wire schema {self.path} does not exist") from None
        except Exception as exc:
            raise SchemaError(f"wire schema {self.path} cannot be read: {exc}") from exc
        self.version: str = self.db.version or ""
        self._by_name = {m.name: MessageCodec(m) for m in self.db.messages}
        self._by_id = {c.frame_id: c for c in self._by_name.values()}
        self.nodes: tuple[str, ...] = tuple(n.name for n in self.db.nodes)

    @property
    def messages(self) -> tuple[MessageCodec, ...]:
        return tuple(self._by_name.values())

    def message(self, name: str) -> MessageCodec:
        try:
            return self._by_name[name]
        except KeyError:
            raise SchemaError(f"the wire schema has no message {name!r}; it has {', '.join(self._by_name)}") from None

    def by_id(self, frame_id: int) -> MessageCodec | None:
        return self._by_id.get(frame_id)

    def encode(self, name: str, values) -> tuple[int, bytes]:
        codec = self.message(name)
        return codec.frame_id, codec.encode(values)

    def decode(self, frame_id: int, data: bytes) -> tuple[MessageCodec, tuple]:
        codec = self._by_id.get(frame_id)
        if codec is None:
            raise FrameError("unknown_id", f"frame id 0x{frame_id:03X} is not in the wire schema {self.path.name}")
        return codec, codec.decode(data)


@lru_cache(maxsize=8)
def load_schema(path: str | Path = DEFAULT_DBC) -> Schema:
    """The schema of ``path`` (default: the shipped ``rig.dbc``), loaded once per process."""
    return Schema(path)
