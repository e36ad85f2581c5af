"""One transport interface over two carriers (CAN through python-can, and ZeroMQ).

Both carry the same frames: an 11-bit arbitration id and a 0-8 byte payload, as defined by the
wire schema. A transport never raises for one bad frame: what the carrier hands up that is not a
usable CAN frame (an error frame, a remote frame, a ZeroMQ message of the wrong shape) comes back
as a :class:`Frame` whose ``error`` says what was wrong, and the dispatcher counts it.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

from ..errors import TransportError


class Frame(NamedTuple):
    """One received frame. ``timestamp`` is in seconds (carrier clock); ``error`` is None when usable.
    ``sender``: who sent it, where the carrier says (the CAN stand-in's per-bus token); None where it
    cannot (CAN itself has no sender identity; on shared memory and ZeroMQ the down channel has one
    writer, the gateway)."""

    arbitration_id: int
    data: bytes
    timestamp: float = 0.0
    is_extended_id: bool = False
    error: str | None = None
    sender: str | None = None


#: Classic CAN payload limit, bytes.
MAX_PAYLOAD = 8


class Transport(ABC):
    """Send and receive schema frames on one carrier.

    Limits: classic CAN frames only (standard 11-bit ids, at most 8 data bytes); ``send`` refuses
    anything else with :class:`ValueError` before it reaches the carrier.
    """

    #: Short name for logs and status ("can:udp_multicast:239.74.163.2", "zmq:ipc:///tmp/x").
    description: str = "transport"
    #: the CAN controller's state (:class:`drivers.transport.canstate.CanBusState`); None on a
    #: carrier without one
    bus_state = None
    #: whether :meth:`poll_state` reads anything (an adapter that reports a status word, not error frames)
    polls_state = False

    def poll_state(self) -> None:
        """Read the adapter's status into :attr:`bus_state` (once a second, where :attr:`polls_state`)."""

    def restart(self) -> None:
        """Close and open the carrier again (a CAN adapter re-initialised after bus-off)."""
        raise TransportError(f"{self.description} cannot be restarted by the gateway")

    @abstractmethod
    def send(self, arbitration_id: int, data: bytes) -> None:
        """Put one frame on the carrier."""

    def send_many(self, frames) -> None:
        """Several frames in order (``(id, data)`` pairs); a carrier that can publishes them as
        one (the shared-memory carrier: one wake-up for a node's answers to a SYNC)."""
        for fid, data in frames:
            self.send(fid, data)

    @abstractmethod
    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """The next frame, or None when none arrived within ``timeout_s`` (None: wait forever)."""

    @abstractmethod
    def close(self) -> None:
        """Release the carrier; idempotent."""

    def drain(self, limit: int = 10_000) -> list[Frame]:
        """Every frame already waiting (non-blocking), at most ``limit``."""
        out = []
        while len(out) < limit:
            f = self.recv(0.0)
            if f is None:
                break
            out.append(f)
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.description})"


def check_outgoing(arbitration_id: int, data: bytes) -> None:
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"arbitration id 0x{arbitration_id:X} is not a standard 11-bit id (0..0x7FF)")
    if len(data) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(data)} bytes exceeds the classic CAN limit of {MAX_PAYLOAD}")
