"""ZeroMQ carrier, for device nodes bridged over Ethernet.

A frame travels as a two-part message ``[id, payload]``: ``id`` is the 11-bit arbitration id as a
4-byte big-endian unsigned integer, ``payload`` the same 0-8 bytes as on CAN. Several frames sent
together (:meth:`ZmqTransport.send_many`: a node's answers to one SYNC) travel as one message of
``[id, payload]`` pairs, received in order as separate frames: one message, one wake-up.

Topology is a star around the gateway (the *master*): it binds a PUB socket on ``down`` (SYNC and
commands) and a SUB socket on ``up`` (measurements); every node connects the other way round.
Endpoints default to ``ipc://`` paths; use ``tcp://127.0.0.1:PORT`` for loopback TCP. PUB/SUB drops
what is sent before a peer's subscription has arrived ("slow joiner"), and libzmq attaches a new
peer only when the socket is next used. So the publishing side is an XPUB socket, which sees the
peer's subscription arrive: :meth:`ZmqTransport.poll_ready` (non-blocking) and
:meth:`ZmqTransport.wait_connected` say when a frame sent now will be delivered.
"""
from __future__ import annotations

import struct
import time
from collections import deque

import zmq

from ..errors import TransportError
from .base import Frame, Transport, check_outgoing

_ID = struct.Struct(">I")


class ZmqTransport(Transport):
    """One side of the ZeroMQ star: ``role`` is ``"master"`` (gateway, binds) or ``"node"`` (connects)."""

    def __init__(self, down: str, up: str, role: str = "master", context: zmq.Context | None = None):
        if role not in ("master", "node"):
            raise ValueError(f"role {role!r} is not allowed; allowed: master, node")
        self.role = role
        self.description = f"zmq:{role}:{down}|{up}"
        self._ctx = context or zmq.Context.instance()
        self._pub = self._ctx.socket(zmq.XPUB)
        self._sub = self._ctx.socket(zmq.SUB)
        for s in (self._pub, self._sub):
            s.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.SUBSCRIBE, b"")
        try:
            if role == "master":
                self._pub.bind(down)
                self._sub.bind(up)
            else:
                self._pub.connect(up)
                self._sub.connect(down)
        except zmq.ZMQError as exc:
            self.close()
            raise TransportError(f"cannot open {self.description}: {exc}") from exc
        self._poller = zmq.Poller()
        self._poller.register(self._sub, zmq.POLLIN)
        self._peers = 0
        self._queued: deque = deque()        # the rest of a batch received
        self._closed = False

    def poll_ready(self) -> bool:
        """Non-blocking: True once a peer has subscribed to what we publish.

        Also lets our own SUB socket attach new peers, so the far side becomes ready too.
        """
        self._sub.getsockopt(zmq.EVENTS)  # process pending commands: attach pipes, send subscription
        while self._pub.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            msg = self._pub.recv()
            if msg[:1] == b"\x01":
                self._peers += 1
            elif msg[:1] == b"\x00":
                self._peers = max(0, self._peers - 1)
        return self._peers > 0

    def wait_connected(self, timeout_s: float = 2.0) -> bool:
        """Wait until a peer has subscribed to what we publish; True if one has."""
        deadline = time.monotonic() + timeout_s
        while not self.poll_ready():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def send(self, arbitration_id: int, data: bytes) -> None:
        check_outgoing(arbitration_id, data)
        try:
            self._pub.send_multipart((_ID.pack(arbitration_id), data), copy=True)
        except zmq.ZMQError as exc:
            raise TransportError(f"send on {self.description} failed: {exc}") from exc

    def send_many(self, frames) -> None:
        parts = []
        for fid, data in frames:
            check_outgoing(fid, data)
            parts.append(_ID.pack(fid))
            parts.append(data)
        if not parts:
            return
        try:
            self._pub.send_multipart(parts, copy=True)
        except zmq.ZMQError as exc:
            raise TransportError(f"send on {self.description} failed: {exc}") from exc

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        if self._queued:
            return self._queued.popleft()
        if timeout_s is None:
            ms = -1
        else:
            ms = int(timeout_s * 1000 + 0.999) if timeout_s > 0 else 0
        # EVENTS first: cheap when a frame is already in (pyzmq's poll() builds a Poller each call)
        if not (self._sub.getsockopt(zmq.EVENTS) & zmq.POLLIN) and not self._sub.poll(ms, zmq.POLLIN):
            return None
        parts = self._sub.recv_multipart(copy=True)
        now = time.time()
        if len(parts) < 2 or len(parts) % 2:
            return Frame(-1, b"".join(parts)[:16], now, False,
                         f"ZeroMQ message has {len(parts)} parts; a frame is [4-byte id, payload] (pairs of them)")
        if len(parts) > 2:                   # a batch: the first now, the rest in order after it
            self._queued.extend(self._frame(parts[i], parts[i + 1], now) for i in range(2, len(parts), 2))
        return self._frame(parts[0], parts[1], now)

    @staticmethod
    def _frame(head: bytes, data: bytes, now: float) -> Frame:
        if len(head) != 4:
            return Frame(-1, data, now, False, f"ZeroMQ frame id part has {len(head)} bytes, expected 4")
        (fid,) = _ID.unpack(head)
        if fid > 0x7FF:
            return Frame(fid, data, now, True, f"id 0x{fid:X} is not a standard 11-bit id")
        if len(data) > 8:
            return Frame(fid, data, now, False, f"payload of {len(data)} bytes exceeds the classic CAN limit of 8")
        return Frame(fid, data, now, False, None)

    def send_raw_parts(self, parts: list[bytes]) -> None:
        """Send arbitrary parts (tests and fault injection only)."""
        self._pub.send_multipart(parts)

    def close(self) -> None:
        if getattr(self, "_closed", False):
            return
        self._closed = True
        for s in ("_pub", "_sub"):
            sock = getattr(self, s, None)
            if sock is not None:
                sock.close(0)
