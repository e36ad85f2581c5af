"""The state of a CAN controller, from the error frames it reports (and, where an adapter offers
it, its status word).

A CAN controller counts transmit and receive errors (TEC, REC). At 96 it warns; at 128 it goes
*error-passive* (it may no longer signal errors actively, and waits longer between frames); at a
TEC of 256 it goes *bus-off*: it takes no part in the bus at all, sends nothing and acknowledges
nothing, until it is restarted (by the driver's ``restart-ms``, ``ip link set canX type can restart``,
or re-initialising the adapter). A bus-off gateway commands nothing; its devices see no SYNC.

Linux SocketCAN reports these as error frames (``linux/can/error.h``), which python-can's
``socketcan`` interface hands over as ``Message(is_error_frame=True)`` with the error class in
``arbitration_id`` and the details in ``data``. The USB adapters labs use (PEAK ``peak_usb``,
Kvaser ``kvaser_usb``, ``gs_usb`` candleLight, ``slcan`` through ``slcand``) are SocketCAN
interfaces on Linux and report the same way. :class:`CanBusState` decodes that layout; python-can's
native ``pcan`` interface (Windows, or Linux without the kernel driver) reports a status word
instead, read by :meth:`CanBusState.from_pcan_status`.

Nothing here runs per frame on a healthy bus: a state changes only when an error frame comes (or
a status poll, once a second, says so; a data frame received while bus-off, since a bus-off
controller receives nothing), and the gateway looks at :attr:`CanBusState.changes` (one integer)
per sample.
"""
from __future__ import annotations

import errno as _errno

# linux/can/error.h: the error class (in the CAN id of an error frame)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# data[1], with CAN_ERR_CRTL: the controller's state
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

# PCAN-Basic status bits (python-can's pcan ``bus.status()``)
PCAN_ERROR_BUSLIGHT = 0x00004
PCAN_ERROR_BUSHEAVY = 0x00008
PCAN_ERROR_BUSOFF = 0x00010
PCAN_ERROR_QOVERRUN = 0x00040
PCAN_ERROR_OVERRUN = 0x00002
PCAN_ERROR_BUSPASSIVE = 0x40000
PCAN_ERROR_QRCVEMPTY = 0x00020
PCAN_BUS_BITS = PCAN_ERROR_BUSLIGHT | PCAN_ERROR_BUSHEAVY | PCAN_ERROR_BUSOFF | PCAN_ERROR_BUSPASSIVE
PCAN_QUEUE_BITS = PCAN_ERROR_QRCVEMPTY | PCAN_ERROR_OVERRUN | PCAN_ERROR_QOVERRUN

#: the states, from healthy to off the bus
STATES = ("error-active", "error-warning", "error-passive", "bus-off")
ACTIVE, WARNING, PASSIVE, BUS_OFF = STATES


class CanBusState:
    """One CAN controller's state and error counters as its error frames say.

    ``state`` is one of :data:`STATES`; ``tx_errors``/``rx_errors`` the controller's TEC/REC
    where the frames carry them (None until one does); ``error_frames`` every error frame;
    ``lost_frames`` receive overflows (frames the controller or its queue dropped);
    ``bus_errors`` protocol/ack/transceiver errors seen; ``restarts`` times the controller came
    back from bus-off; ``send_failures`` sends the interface refused; ``changes`` counts state
    changes (what the gateway watches); ``detail`` says what the last change was, in words."""

    def __init__(self) -> None:
        self.state = ACTIVE
        self.tx_errors: int | None = None
        self.rx_errors: int | None = None
        self.error_frames = 0
        self.lost_frames = 0
        self.bus_errors = 0
        self.restarts = 0
        self.send_failures = 0
        self.changes = 0
        self.detail = ""

    def _set(self, state: str, detail: str) -> None:
        if state != self.state:
            self.state = state
            self.changes += 1
            self.detail = detail

    def on_error_frame(self, can_id: int, data: bytes) -> None:
        """Take one SocketCAN error frame: ``can_id`` the error class bits, ``data`` its 8 bytes."""
        self.error_frames += 1
        d = bytes(data) + bytes(8 - min(len(data), 8))
        if can_id & (CAN_ERR_PROT | CAN_ERR_ACK | CAN_ERR_TRX | CAN_ERR_BUSERROR | CAN_ERR_TX_TIMEOUT):
            self.bus_errors += 1
        if can_id & CAN_ERR_CNT or d[6] or d[7]:
            self.tx_errors, self.rx_errors = d[6], d[7]
        counters = "" if self.tx_errors is None else f" (TEC {self.tx_errors}, REC {self.rx_errors})"
        if can_id & CAN_ERR_BUSOFF:
            self._set(BUS_OFF, f"the CAN controller went bus-off{counters}: it sends and acknowledges nothing "
                               "until it is restarted")
            return
        if can_id & CAN_ERR_RESTARTED:
            self._restarted("the CAN controller was restarted and is error-active again")
            return
        if can_id & CAN_ERR_CRTL:
            c = d[1]
            if c & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW):
                self.lost_frames += 1
            if c & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                side = "transmit" if c & CAN_ERR_CRTL_TX_PASSIVE else "receive"
                self._set(PASSIVE, f"the CAN controller went error-passive ({side} errors){counters}: frames "
                                   "are still sent, but the bus is failing (wiring, termination, a node at the "
                                   "wrong bitrate)")
            elif c & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                self._set(WARNING, f"the CAN controller's error counters passed the warning level (96){counters}")
            elif c & CAN_ERR_CRTL_ACTIVE:
                self._set(ACTIVE, f"the CAN controller is error-active again{counters}")

    def from_pcan_status(self, status: int) -> None:
        """Take a PCAN-Basic status word (``bus.status()`` of python-can's ``pcan``). Only 0 and
        the bus-state and queue bits are read as states; any other code (no driver, illegal
        hardware, not initialised: an unplugged adapter) is the adapter off the bus."""
        other = status & ~(PCAN_BUS_BITS | PCAN_QUEUE_BITS)
        if status & PCAN_ERROR_BUSOFF:
            self._set(BUS_OFF, "the PCAN adapter reports bus-off: it sends and acknowledges nothing until reset")
        elif other:
            self._set(BUS_OFF, f"the PCAN adapter reports error 0x{status:X} (no driver, its hardware, not "
                               "initialised: unplugged?)")
        elif status & PCAN_ERROR_BUSPASSIVE:
            self._set(PASSIVE, "the PCAN adapter reports error-passive: the bus is failing")
        elif status & (PCAN_ERROR_BUSHEAVY | PCAN_ERROR_BUSLIGHT):
            self._set(WARNING, "the PCAN adapter reports its error counters past the warning level")
        else:
            self._restarted("the PCAN adapter reports the bus error-active again")
        if status & (PCAN_ERROR_QOVERRUN | PCAN_ERROR_OVERRUN):
            self.lost_frames += 1

    def _restarted(self, detail: str) -> None:
        """Back on the bus (error-active): a restart counted if it was off; the counters start again."""
        if self.state == BUS_OFF:
            self.restarts += 1
            self.tx_errors = self.rx_errors = None
        self._set(ACTIVE, detail)

    def on_send_failed(self, exc: BaseException) -> None:
        """A send the interface refused. ENETDOWN: the interface is down (``ip link set canX down``);
        ENODEV/ENXIO: it is gone (a USB adapter unplugged): both taken as off the bus until frames
        come again. A full queue (ENOBUFS), which a bus-off SocketCAN controller also gives, is only
        counted: the error frame says bus-off."""
        self.send_failures += 1
        codes = {getattr(exc, "errno", None), getattr(exc, "error_code", None), getattr(exc.__cause__, "errno", None)}
        if codes & {_errno.ENETDOWN, _errno.ENODEV, _errno.ENXIO} and self.state != BUS_OFF:
            gone = "gone (unplugged?)" if codes & {_errno.ENODEV, _errno.ENXIO} else "down"
            self._set(BUS_OFF, f"the CAN interface is {gone} (send: {exc}); `ip -details link show` says why")

    def on_frame(self) -> None:
        """A data frame came while bus-off: a bus-off controller receives nothing, so the bus is
        back (an interface brought down and up, an adapter plugged in again: no restart is reported)."""
        self._restarted("frames come again on the CAN interface")

    def status(self) -> dict:
        return {"state": self.state, "tx_errors": self.tx_errors, "rx_errors": self.rx_errors,
                "error_frames": self.error_frames, "lost_frames": self.lost_frames, "bus_errors": self.bus_errors,
                "restarts": self.restarts, "send_failures": self.send_failures, "detail": self.detail}


__all__ = ["CanBusState", "STATES", "ACTIVE", "WARNING", "PASSIVE", "BUS_OFF"]
