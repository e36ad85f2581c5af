"""Route received frames to the drivers bound to them; count and drop what cannot be used.

This is the one place a bad frame is handled. For each received frame the dispatcher:

1. drops a frame the carrier flagged (error/remote frame, malformed ZeroMQ message) as
   ``undecodable`` on the ``bus`` scope;
2. drops an id the schema does not know as ``unknown_id`` on the ``bus`` scope;
3. decodes (length and signal ranges checked against the DBC); a failure is counted as
   ``bad_length``, ``out_of_range`` or ``undecodable`` on every driver bound to that message;
4. asks each bound driver whether the values are possible (``plausible``): one that no device
   could produce (an encoder step beyond the axis's speed, a force step beyond the rig's rate)
   refuses the whole frame as ``implausible``, for every driver on it;
5. hands the decoded values to each bound driver.

Plausibility the dispatcher itself checks (``implausible``): with :attr:`one_answer_per_sample`
on (the gateway's loop, after the join), a second frame of one message in one sample (a device
answers each SYNC once: the second one is someone else's, or a fault; shortly after a sample
without one, a device that was late catching up, routine on a loaded host and logged at INFO); a heartbeat of a node the
rig does not declare (scope ``nodes``). Frames on the ids only the gateway sends
(:meth:`guard`: SYNC, the command ids) are ``intrusion`` on the ``bus`` scope, and counted per id
in :attr:`foreign` for the safety supervisor's ``bus_intrusion`` interlock: the carriers never hand
a gateway its own frames back, so any such frame is another sender's.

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
#: a second frame of a message in one sample within CAUGHT_UP_SAMPLES samples of one that had none
#: before it (the device's, or the gateway's own late slot): a device that was late catching up,
#: its late answer taken for a later sample (routine on a loaded host; still refused and counted)
CAUGHT_UP = "caught-up"
CAUGHT_UP_SAMPLES = 8

#: Scope of rejections no driver can own (unknown ids, carrier-level garbage, intrusions).
BUS_SCOPE = "bus"
#: Scope of heartbeats from nodes the rig does not declare.
NODES_SCOPE = "nodes"
_HEARTBEAT_IDS = range(0x700, 0x780)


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
        # per id: the codec, the drivers bound to it, their plausibility checks (``plausible(values,
        # k)``: None when the values are possible, else why not)
        self._routes = {fid: (codec, tuple(ds), tuple(d.plausible for d in ds if getattr(d, "plausible", None)))
                        for fid, (codec, ds) in routes.items()}
        # per id: the drivers told of a refused second frame in one sample (``answered_again(k)``:
        # a lagging node's caught-up answer, which a difference over SYNC periods must count)
        self._again = {fid: tuple(d.answered_again for d in ds if getattr(d, "answered_again", None))
                       for fid, (codec, ds) in routes.items()}
        self._answered = {fid: -1 for fid in self._routes}    # the sample each message last answered
        self._gap_k = {fid: -CAUGHT_UP_SAMPLES - 1 for fid in self._routes}  # ... and the last after a sample without
        #: refuse a second frame of one message in one sample (the gateway turns it on after the join)
        self.one_answer_per_sample = False
        #: a heartbeat of a node the rig does not declare is implausible (the gateway's, which knows
        #: the rig's nodes; a device node hears other nodes' heartbeats and ignores them)
        self.refuse_undeclared_heartbeats = False
        self._guarded: frozenset = frozenset()
        self.foreign: Counter[int] = Counter()     # id -> frames on a gateway-only id it did not send
        self.foreign_total = 0
        self.foreign_first_k: int | None = None
        self.foreign_last_k: int | None = None
        self.rejected: Counter[tuple[str, str]] = Counter()
        self.ignored: Counter[str] = Counter()   # known frames no driver here listens to
        self.accepted = 0
        self._logged: set[tuple[str, str, str]] = set()

    def dispatch(self, frame: Frame, k: int) -> bool:
        """Process one frame received in sample ``k``; True when a driver took it."""
        if frame.error is not None:
            where = f" (id 0x{frame.arbitration_id:03X})" if frame.arbitration_id >= 0 else ""
            self._reject(BUS_SCOPE, "undecodable", f"{frame.error}{where}", ())
            return False
        fid = frame.arbitration_id
        route = None if frame.is_extended_id else self._routes.get(fid)
        if route is None:
            if fid in self._guarded and not frame.is_extended_id:
                self._intrusion(fid, k, frame)
                return False
            codec = None if frame.is_extended_id else self.schema.by_id(fid)
            if codec is None:
                kind = "extended " if frame.is_extended_id else ""
                self._reject(BUS_SCOPE, "unknown_id",
                             f"{kind}frame id 0x{fid:03X} is not in the wire schema ({len(frame.data)} bytes: {frame.data.hex()})", ())
            elif fid in _HEARTBEAT_IDS and self.refuse_undeclared_heartbeats:
                self._reject(NODES_SCOPE, "implausible", f"{codec.name}: a heartbeat of a node this rig does not declare "
                                                         "(rig.nodes)", ())
            else:
                self.ignored[codec.name] += 1
            return False
        codec, drivers, checks = route
        if self.one_answer_per_sample and self._answered[fid] == k:
            self._second_frame(fid, codec, drivers, k)
            return False
        try:
            values = codec.decode(frame.data)
        except FrameError as exc:
            self._reject_drivers(drivers, exc.reason, exc.detail)
            return False
        except Exception as exc:  # a codec bug must not stop the loop either
            self._reject_drivers(drivers, "undecodable", f"{codec.name}: {type(exc).__name__}: {exc}")
            return False
        for check in checks:      # one implausible value refuses the whole frame, for every driver on it
            try:
                why = check(values, k)
            except Exception as exc:
                why = f"plausibility check failed: {type(exc).__name__}: {exc}"
            if why is not None:
                self._reject_drivers(drivers, "implausible", f"{codec.name}: {why}")
                return False
        for d in drivers:
            try:
                d.on_frame(values, k)
            except FrameError as exc:  # the driver's own check (a heartbeat's node number, say)
                self._reject(d.name, exc.reason, f"{codec.name}: {exc.detail}", (d,))
            except Exception as exc:  # a driver that cannot take a value keeps its last good one
                self._reject(d.name, "undecodable", f"{codec.name} rejected by driver: {type(exc).__name__}: {exc}", (d,))
        if 0 <= self._answered[fid] < k - 1:
            self._gap_k[fid] = k
        self._answered[fid] = k
        self.accepted += 1
        return True

    def _second_frame(self, fid: int, codec, drivers, k: int) -> None:
        """Refuse a second frame of one message in sample ``k`` (and tell the drivers that count it)."""
        if k - self._gap_k[fid] <= CAUGHT_UP_SAMPLES:   # a late answer, taken for a later sample: routine
            self._reject_drivers(drivers, "implausible", f"{codec.name}: a second frame in sample {k}, "
                                 "shortly after a sample without one (a device that was late, catching up)", CAUGHT_UP)
        else:
            self._reject_drivers(drivers, "implausible", f"{codec.name}: a second frame in sample {k} "
                                                         "(a device answers each SYNC once)")
        for again in self._again[fid]:
            try:
                again(k)
            except Exception as exc:  # a driver bug must not stop the loop
                self._reject(BUS_SCOPE, "undecodable", f"{codec.name}: answered_again: {type(exc).__name__}: {exc}", ())

    def answer_once_per_sample(self, on: bool = True) -> None:
        """Refuse a second frame of one message in one sample (``implausible``) from now on."""
        self.one_answer_per_sample = on
        for fid in self._answered:
            self._answered[fid] = -1
            self._gap_k[fid] = -CAUGHT_UP_SAMPLES - 1

    def guard(self, frame_ids) -> None:
        """Ids only this end sends (SYNC, commands): any received is an ``intrusion``."""
        self._guarded = frozenset(frame_ids)

    def _intrusion(self, fid: int, k: int, frame: Frame) -> None:
        self.foreign[fid] += 1
        self.foreign_total += 1
        if self.foreign_first_k is None:
            self.foreign_first_k = k
        self.foreign_last_k = k
        codec = self.schema.by_id(fid)
        name = codec.name if codec is not None else f"0x{fid:03X}"
        self._reject(BUS_SCOPE, "intrusion", f"{name} (id 0x{fid:03X}) received in sample {k}: only this gateway "
                                             f"sends it, and it did not send this one ({frame.data.hex()})", ())

    def foreign_ids(self) -> dict[str, int]:
        """``{message name (id): frames}`` of the intrusions so far."""
        out = {}
        for fid, n in sorted(self.foreign.items()):
            codec = self.schema.by_id(fid)
            out[f"{codec.name if codec is not None else '?'} (0x{fid:03X})"] = n
        return out

    def poll(self, transport: Transport, k: int, limit: int = 256) -> int:
        """Dispatch every frame already waiting on ``transport``; returns how many were accepted."""
        n = 0
        for _ in range(limit):
            frame = transport.recv(0.0)
            if frame is None:
                break
            n += self.dispatch(frame, k)
        return n

    def _reject_drivers(self, drivers, reason: str, detail: str, kind: str = "") -> None:
        for d in drivers:
            self._reject(d.name, reason, detail, (d,), kind)

    def _reject(self, scope: str, reason: str, detail: str, drivers, kind: str = "") -> None:
        """Count (and the first of each scope, reason and kind, log) a rejection. ``kind``
        :data:`CAUGHT_UP` is routine on a loaded host (logged at INFO, once, apart from the rest)."""
        self.rejected[(scope, reason)] += 1
        for d in drivers:
            d.reject(reason)
        if (scope, reason, kind) not in self._logged:
            self._logged.add((scope, reason, kind))
            self.log.log(logging.INFO if kind == CAUGHT_UP else logging.WARNING,
                         "dropped frame [%s/%s]: %s (further %s%s rejections on %s are counted, not logged)",
                         scope, reason, detail, kind and kind + " ", reason, scope)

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


__all__ = ["FrameDispatcher", "BUS_SCOPE", "NODES_SCOPE", "REJECT_REASONS"]
