"""The bus log: every frame a transport sends and receives, in a format CAN tools read.

``--bus-log FILE`` on ``hil gateway`` (and the run commands) wraps the gateway's transport in a
:class:`LoggedTransport`. The frames go to python-can's own writer for the file's extension
(``can.Logger``):

    .log   candump -L (can-utils' ``canplayer``/``log2asc``, ``cantools decode rig.dbc < FILE``)
    .asc   Vector ASCII (CANalyzer, CANoe)
    .blf   Vector binary logging format

so ``can.LogReader`` reads every one back, and ``hil wire replay FILE --rig RIG`` decodes one
through the rig's drivers. The frames are those on the wire whatever the carrier (CAN, ZeroMQ or
shared memory carry the same frames); the log's channel is the CAN channel on a CAN carrier and
the carrier's name (``zmq``, ``shm``) on the others. Timestamps are wall-clock seconds
(``time.time()``) taken when the gateway sent or received the frame; received frames are marked
Rx, sent ones Tx (the candump format keeps the mark as its trailing R/T).

The sample loop only appends ``(time, id, payload, rx)`` to a list (~0.3 us a frame); the writer
(5-10 us a frame, measured) runs in :meth:`BusLog.flush`, which the gateway calls where it writes
the record row: during the wait for the controller's command, off the sample's critical path.
Frames a carrier could not hand up as usable (an error frame, a malformed message) are logged as
CAN error frames where the format has them.
"""
from __future__ import annotations

import time
from pathlib import Path

import can

from ..errors import DriverError
from .base import Frame, Transport

#: The formats a bus log may be written in (python-can's writer for each), and what reads them.
FORMATS = {".log": "candump -L (can-utils, cantools decode)", ".asc": "Vector ASCII", ".blf": "Vector BLF"}


class BusLogError(DriverError, ValueError):
    """A bus log that cannot be written (its name or folder)."""


def check_path(path: str | Path) -> Path:
    """The bus log's path, refused before anything runs when its format or folder is wrong."""
    p = Path(path)
    if p.suffix.lower() not in FORMATS:
        allowed = ", ".join(f"{ext} ({what})" for ext, what in FORMATS.items())
        raise BusLogError(f"bus log {str(p)!r}: the extension {p.suffix or '(none)'!r} names no format; allowed: {allowed}")
    if not p.parent.exists():
        raise BusLogError(f"bus log {str(p)!r}: the folder {str(p.parent)!r} does not exist")
    if p.is_dir():
        raise BusLogError(f"bus log {str(p)!r} is a folder; name a file")
    return p


class BusLog:
    """Frames gathered on the sample path and written off it, through python-can's writer."""

    def __init__(self, path: str | Path, channel: str):
        self.path = check_path(path)
        self.channel = channel or "hil0"
        self._pending: list[tuple] = []
        self.frames = 0
        try:
            self._writer = can.Logger(str(self.path))
        except (OSError, ValueError) as exc:
            raise BusLogError(f"bus log {str(self.path)!r} cannot be written: {exc}") from exc

    def note(self, arbitration_id: int, data: bytes, rx: bool, error: bool = False) -> None:
        self._pending.append((time.time(), arbitration_id, data, rx, error))

    def flush(self) -> None:
        """Write what the loop gathered (called off the sample's critical path)."""
        pending, self._pending = self._pending, []
        w, ch = self._writer, self.channel
        for ts, fid, data, rx, err in pending:
            w.on_message_received(can.Message(timestamp=ts, arbitration_id=max(fid, 0), data=data, is_extended_id=False,
                                              is_error_frame=err, channel=ch, is_rx=rx, check=False))
        self.frames += len(pending)

    def close(self) -> None:
        if self._writer is not None:
            self.flush()
            self._writer.stop()
            self._writer = None


class LoggedTransport(Transport):
    """``inner`` with every frame sent and received noted in ``log`` (the same frames, the same
    order; nothing else changes)."""

    def __init__(self, inner: Transport, log: BusLog):
        self.inner = inner
        self.log = log
        self.description = inner.description

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.inner.send(arbitration_id, data)
        self.log.note(arbitration_id, data, False)

    def send_many(self, frames) -> None:
        frames = list(frames)
        self.inner.send_many(frames)
        for fid, data in frames:
            self.log.note(fid, data, False)

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        f = self.inner.recv(timeout_s)
        if f is not None:
            self.log.note(f.arbitration_id, f.data, True, f.error is not None)
        return f

    # (the base class's defaults would hide the carrier's: delegate them explicitly)
    @property
    def bus_state(self):
        return self.inner.bus_state

    @property
    def polls_state(self) -> bool:
        return self.inner.polls_state

    def poll_state(self) -> None:
        self.inner.poll_state()

    def restart(self) -> None:
        self.inner.restart()

    def __getattr__(self, name):          # carrier-specific extras (ZmqTransport.wait_connected, ...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def close(self) -> None:
        try:
            self.inner.close()
        finally:
            self.log.close()
