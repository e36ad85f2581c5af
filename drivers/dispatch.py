"""Route received frames to the drivers bound to them; count and drop what cannot be used.

This is the one place a bad frame is handled. For each received frame the dispatcher:

1. drops a frame the carrier flagged (error/remote frame, malformed ZeroMQ message) as
   ``undecodable`` on the ``bus`` scope;
2. drops an id the schema does not know as ``unknown_id`` on the ``bus`` scope;
3. decodes (length and signal ranges checked against the DBC); a failure is counted as
   ``bad_length``, ``out_of_range`` or ``undecodable`` on every driver bound to that message;
4. hands the decoded values to each bound driver.

A rejection never raises and never touches a driver's last good value. The first rejection of
each (scope, reason) is logged at WARNING with what was wrong; later ones are only counted, so a
babbling node cannot flood the log from the sample loop.
"""
from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable

from .errors import REJECT_REASONS, FrameError
from .schema import MessageCodec, Schema
from .transport.base import Frame, Transport

log = logging.getLogger("drivers.dispatch")

#: Scope of rejections no driver can own (unknown ids, carrier-level garbage).
BUS_SCOPE = "bus"


class FrameDispatcher:
    """Frames in, engineering values into the bound drivers.

    ``drivers`` are objects with ``name``, ``message``, ``on_frame(values, k)`` and
    ``reject(reason)`` (every :class:`~drivers.base.InputDriver`, the node monitor).
    """

    def __init__(self, schema: Schema, drivers: Iterable, logger: logging.Logger | None = None):
        self.schema = schema
        self.log = logger or log
        routes: dict[int, tuple[MessageCodec, list]] = {}
        for d in drivers:
            codec = schema.message(d.message)
            routes.setdefault(codec.frame_id, (codec, []))[1].append(d)
        self._routes = {fid: (codec, tuple(ds)) for fid, (codec, ds) in routes.items()}
        self.rejected: Counter[tuple[str, str]] = Counter()
        self.ignored: Counter[str] = Counter()   # known frames no driver here listens to
        self.accepted = 0
        self._logged: set[tuple[str, str]] = set()

    def dispatch(self, frame: Frame, k: int) -> bool:
        """Process one frame received in sample ``k``; True when a driver took it."""
        if frame.error is not None:
            where = f" (id 0x{frame.arbitration_id:03X})" if frame.arbitration_id >= 0 else ""
            self._reject(BUS_SCOPE, "undecodable", f"{frame.error}{where}", ())
            return False
        fid = frame.arbitration_id
        route = None if frame.is_extended_id else self._routes.get(fid)
        if route is None:
            codec = None if frame.is_extended_id else self.schema.by_id(fid)
            if codec is None:
                kind = "extended " if frame.is_extended_id else ""
                self._reject(BUS_SCOPE, "unknown_id",
                             f"{kind}frame id 0x{fid:03X} is not in the wire schema ({len(frame.data)} bytes: {frame.data.hex()})", ())
            else:
                self.ignored[codec.name] += 1
            return False
        codec, drivers = route
        try:
            values = codec.decode(frame.data)
        except FrameError as exc:
            self._reject_drivers(drivers, exc.reason, exc.detail)
            return False
        except Exception as exc:  # a codec bug must not stop the loop either
            self._reject_drivers(drivers, "undecodable", f"{codec.name}: {type(exc).__name__}: {exc}")
            return False
        for d in drivers:
            try:
                d.on_frame(values, k)
            except FrameError as exc:  # the driver's own check (a heartbeat's node number, say)
                self._reject(d.name, exc.reason, f"{codec.name}: {exc.detail}", (d,))
            except Exception as exc:  # a driver that cannot take a value keeps its last good one
                self._reject(d.name, "undecodable", f"{codec.name} rejected by driver: {type(exc).__name__}: {exc}", (d,))
        self.accepted += 1
        return True

    def poll(self, transport: Transport, k: int, limit: int = 256) -> int:
        """Dispatch every frame already waiting on ``transport``; returns how many were accepted."""
        n = 0
        for _ in range(limit):
            frame = transport.recv(0.0)
            if frame is None:
                break
            n += self.dispatch(frame, k)
        return n

    def _reject_drivers(self, drivers, reason: str, detail: str) -> None:
        for d in drivers:
            self._reject(d.name, reason, detail, (d,))

    def _reject(self, scope: str, reason: str, detail: str, drivers) -> None:
        self.rejected[(scope, reason)] += 1
        for d in drivers:
            d.reject(reason)
        if (scope, reason) not in self._logged:
            self._logged.add((scope, reason))
            self.log.warning("dropped frame [%s/%s]: %s (further %s rejections on %s are counted, not logged)",
                             scope, reason, detail, reason, scope)

    def rejections(self) -> dict[str, dict[str, int]]:
        """``{scope: {reason: count}}`` for every non-zero count."""
        out: dict[str, dict[str, int]] = {}
        for (scope, reason), n in sorted(self.rejected.items()):
            if n:
                out.setdefault(scope, {})[reason] = n
        return out

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())


__all__ = ["FrameDispatcher", "BUS_SCOPE", "REJECT_REASONS"]
