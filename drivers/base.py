"""What every input driver shares: binding to schema signals, last value with its age, staleness,
and per-reason rejection counts.

Time inside the driver layer is the sample number ``k`` (one SYNC period each); ``age(k)`` is the
number of samples since the last good frame, so a frame received during sample ``k`` has age 0.
"""
from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from .errors import REJECT_REASONS
from .schema import MessageCodec

#: Default number of samples without a frame after which a driver reports stale.
DEFAULT_STALE_AFTER = 3


class InputDriver:
    """Base of the drivers that turn received frames into engineering units.

    Subclasses declare ``kind`` and implement :meth:`_update` with the bound signal values.
    """

    kind = "input"
    #: A periodic input reports only at samples ``k % every_samples == 0`` (1: every sample).
    every_samples = 1

    def __init__(self, name: str, codec: MessageCodec, signals: Sequence[str], stale_after_samples: int):
        if stale_after_samples < 1:
            raise ValueError(f"{name}: stale_after_samples must be >= 1, got {stale_after_samples}")
        self.name = name
        self.codec = codec
        self.message = codec.name
        self.signals = tuple(signals)
        self.indices = tuple(codec.index(s) for s in self.signals)
        self.stale_after_samples = stale_after_samples
        self.last_k: int | None = None
        self.frames = 0
        self.rejected: Counter[str] = Counter({r: 0 for r in REJECT_REASONS})

    # called by the dispatcher -------------------------------------------------
    def on_frame(self, values: tuple, k: int) -> None:
        """Take one decoded frame (all signals of the message, schema order) received in sample k."""
        self._update([values[i] for i in self.indices], k)
        self.last_k = k
        self.frames += 1

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def _update(self, values: list, k: int) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # state --------------------------------------------------------------------
    def age(self, k: int) -> int | None:
        """Samples since the last good frame at sample ``k``; None if none ever came."""
        return None if self.last_k is None else k - self.last_k

    def due(self, k: int) -> bool:
        """Is a frame expected in answer to SYNC(k)?"""
        return self.every_samples == 1 or k % self.every_samples == 0

    def is_stale(self, k: int) -> bool:
        """True when no good frame came for ``stale_after_samples`` samples (or never)."""
        return self.last_k is None or k - self.last_k >= self.stale_after_samples

    def status(self, k: int) -> dict:
        return {"kind": self.kind, "message": self.message, "frames": self.frames,
                "age_samples": self.age(k), "stale": self.is_stale(k),
                "rejected": {r: n for r, n in self.rejected.items() if n}}

