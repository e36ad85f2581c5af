"""CAN through python-can: ``socketcan``/``can0`` on a real rig, ``virtual`` or ``udp_multicast`` here.

``udp_multicast`` hands every bus its own frames back. Each :class:`CanTransport` stamps what it
sends with a private token in ``Message.channel`` (which that interface carries verbatim) and drops
received frames carrying its own token; on socketcan the token never comes back, so the filter costs
nothing there.

``udp_multicast`` normally uses the default route (it would leave the host with TTL 1). Rig files
set ``multicast_interface = "127.0.0.1"`` by default so the stand-in bus stays on this host; set it
to ``""`` to let the kernel choose (a multi-host test bench).
"""
from __future__ import annotations

import errno
import itertools
import logging
import os
import socket
import time
from typing import Any

import can
from can.interfaces.udp_multicast.utils import unpack_message

from ..errors import TransportError
from .base import Frame, Transport, check_outgoing
from .canstate import BUS_OFF, CanBusState

log = logging.getLogger(__name__)
_tokens = itertools.count()


def can_hint(interface: str, channel: str, exc: BaseException, bitrate: int | None = None) -> str:
    """What to try when a CAN bus cannot be opened: the likely causes, and the commands that bring
    a SocketCAN interface up (appended to the error; empty where there is nothing to add: bad
    options, a stand-in interface)."""
    if isinstance(exc, can.CanInterfaceNotImplementedError):
        return f"; python-can has no interface {interface!r} (socketcan, pcan, kvaser, gs_usb, slcan, ...)"
    if not isinstance(exc, (OSError, can.CanInitializationError)) or interface in ("virtual", "udp_multicast"):
        return ""
    if interface != "socketcan":
        return (f"; is the {interface} adapter (or service) there and its driver installed? A virtual rig, "
                "`--rig cnc-virtual`, needs no hardware")
    errno_ = getattr(exc, "errno", None)
    if errno_ == errno.EAFNOSUPPORT:
        why = "this kernel has no SocketCAN (modprobe can can_raw; a VM or container may not offer it)"
    elif errno_ == errno.ENODEV:
        why = f"there is no interface {channel} (`ip link show {channel}`; is the adapter plugged in?)"
    else:
        why = f"is {channel} up? (`ip -details link show {channel}`)"
    return (f"; {why}. To bring a SocketCAN interface up: `sudo ip link set {channel} type can bitrate "
            f"{bitrate or 1000000}` (the rig's transport.bitrate) and `sudo ip link set {channel} up` "
            f"(docs/lab-pc.md). A virtual rig, `--rig cnc-virtual`, needs no hardware")


class CanTransport(Transport):
    """A python-can bus as a :class:`Transport`.

    ``interface`` and ``channel`` are passed to ``can.Bus`` unchanged, with ``options`` as extra
    keyword arguments (``port`` for udp_multicast, ``bitrate`` where the interface takes one).
    """

    def __init__(self, interface: str, channel: str, *, multicast_interface: str | None = None,
                 **options: Any):
        self.interface = interface
        self.channel = channel
        self.description = f"can:{interface}:{channel}" + (f":{options['port']}" if "port" in options else "")
        self._token = f"hil-{os.getpid()}-{next(_tokens)}"
        self._options = options
        self._multicast_interface = multicast_interface
        self.bus_state = CanBusState()
        self.polls_state = interface == "pcan"       # python-can's pcan: a status word, not error frames
        self._open()
        self._closed = False

    def _open(self) -> None:
        interface, channel, options = self.interface, self.channel, self._options
        try:
            self._bus = can.Bus(interface=interface, channel=channel, **options)
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
            hint = can_hint(interface, channel, exc, options.get("bitrate"))
            raise TransportError(f"cannot open CAN bus {self.description}: {exc}{hint}") from exc
        if interface == "udp_multicast" and self._multicast_interface:
            self._pin_multicast(self._multicast_interface)
        # udp_multicast fast path: python-can's own datagram reader and unpacker, with our own
        # frames recognised by their token in the raw datagram (no unpack, no Message for them)
        self._mc = getattr(self._bus, "_multicast", None) if interface == "udp_multicast" else None
        self._token_b = self._token.encode()

    def restart(self) -> None:
        """Close and open the python-can bus (re-initialises a native adapter after bus-off; a
        SocketCAN controller is restarted by the kernel, ``restart-ms``, not by this)."""
        try:
            self._bus.shutdown()
        except Exception as exc:         # a dead adapter may fail to close: open anyway
            log.warning("closing %s for a restart failed: %s", self.description, exc)
        self._open()

    def poll_state(self) -> None:
        """python-can's ``pcan``: its status word into :attr:`bus_state`."""
        try:
            self.bus_state.from_pcan_status(int(self._bus.status()))
        except Exception as exc:         # a status read must not stop the loop
            log.debug("status of %s could not be read: %s", self.description, exc)

    def _pin_multicast(self, address: str) -> None:
        """Keep udp_multicast traffic on the interface that owns ``address`` (IPv4 only)."""
        try:
            sock = self._bus._multicast._socket  # python-can 4.x internals, pinned in pyproject
            group = socket.inet_aton(self.channel)
            iface = socket.inet_aton(address)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, group + socket.inet_aton("0.0.0.0"))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group + iface)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
        except (AttributeError, OSError) as exc:
            self._bus.shutdown()
            raise TransportError(
                f"cannot pin {self.description} to interface {address}: {exc} "
                "(multicast_interface needs an IPv4 group and python-can 4.x)") from exc

    def send(self, arbitration_id: int, data: bytes) -> None:
        check_outgoing(arbitration_id, data)
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                          channel=self._token, check=False)
        try:
            self._bus.send(msg)
        except can.CanError as exc:
            self.bus_state.on_send_failed(exc)
            raise TransportError(f"send on {self.description} failed: {exc}") from exc

    def _recv_mc(self, timeout_s: float | None):
        """udp_multicast: the next foreign frame as a can.Message (own frames skipped)."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            got = self._mc.recv(None if end is None else max(0.0, end - time.monotonic()))
            if got is None:
                return None
            data, _addr, ts = got
            if self._token_b in data:
                continue
            try:
                return unpack_message(data, replace={"timestamp": ts}, check=True)
            except Exception as exc:
                raise can.CanOperationError(f"could not unpack received message: {type(exc).__name__}") from None

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        end = None if not timeout_s else time.monotonic() + timeout_s     # (an error frame keeps the wait)
        while True:
            try:
                msg = self._recv_mc(timeout_s) if self._mc is not None else self._bus.recv(timeout_s)
            except can.CanOperationError as exc:  # e.g. a datagram that is not a packed frame
                return Frame(-1, b"", 0.0, False, f"carrier could not unpack a frame: {exc}")
            if msg is None:
                return None
            if end is not None:
                timeout_s = max(0.0, end - time.monotonic())
            if msg.channel == self._token:
                continue  # our own frame, handed back by udp_multicast
            data = bytes(msg.data)
            if msg.is_error_frame:          # the controller's state (error-passive, bus-off, ...), not a frame
                self.bus_state.on_error_frame(msg.arbitration_id, data)
                continue
            if self.bus_state.state is BUS_OFF:
                self.bus_state.on_frame()   # a bus-off controller receives nothing: the bus is back
            if msg.is_remote_frame:
                return Frame(msg.arbitration_id, b"", msg.timestamp, msg.is_extended_id,
                             f"remote (RTR) frame for id 0x{msg.arbitration_id:X} carries no payload")
            if msg.is_fd or len(data) > 8:
                return Frame(msg.arbitration_id, data, msg.timestamp, msg.is_extended_id,
                             f"CAN FD frame of {len(data)} bytes on a classic-CAN schema")
            return Frame(msg.arbitration_id, data, msg.timestamp, msg.is_extended_id, None,
                         msg.channel if self._mc is not None else None)

    def fileno(self) -> int:
        return self._bus.fileno()

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            self._bus.shutdown()
