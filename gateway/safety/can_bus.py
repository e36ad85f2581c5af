"""``can_bus``: the CAN controller's own state (:mod:`drivers.transport.canstate`). Every rig has one.

A controller that goes **error-passive** (or past the warning level) still sends: that is a
``bus_state`` event (a warning in the log, on ``hil status``), no fault, so a lab sees a failing
cable before it fails. **Bus-off** latches ``bus_off`` with every output safe in that sample: the
gateway reaches no device (its commands and SYNC do not go out), and the devices hold their last
command until their own timeouts. Getting back on the bus is the rig's ``restart`` policy:

- ``"wait"`` (the default): the interface restarts itself and says so (SocketCAN's ``restart-ms``,
  set with ``ip link set canX type can bitrate B restart-ms 100``, docs/lab-pc.md; a PEAK adapter's
  auto-reset). Without ``restart-ms`` a SocketCAN controller stays bus-off until
  ``ip link set canX type can restart`` (root).
- ``"reopen"``: the gateway closes and opens its python-can bus ``restart_after_samples`` after the
  bus-off, and again at that spacing while no frame comes: this re-initialises an adapter driven
  through python-can's ``pcan`` interface, and rebinds a SocketCAN socket whose interface went away
  (a USB adapter unplugged and plugged in again). It cannot restart a SocketCAN controller (that
  takes netlink and root): there use ``"wait"`` and ``restart-ms``. The bus opens in the sample loop
  (slots are skipped while it does; the outputs are safe already).

A data frame received while bus-off ends it (a bus-off controller receives nothing: an interface
brought down and up, or an adapter plugged in again, reports no restart).
The fault stays latched after the bus is back (a run that lost its bus is no longer the run that
was planned) until ``hil reset``, which is refused while the bus is still off. On carriers without a
CAN controller (shared memory, ZeroMQ) the interlock is idle.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

from drivers.errors import TransportError
from drivers.transport.canstate import BUS_OFF
from hilconf import setting

from .base import Interlock, interlock

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CanBusSettings:
    """The CAN controller's state: error-passive is an event; bus-off latches ``bus_off``, every output safe."""

    restart: str = setting("wait", choices=("wait", "reopen"),
                           doc="after a bus-off: wait for the interface's own restart (SocketCAN restart-ms), "
                               "or reopen the python-can bus (pcan; a SocketCAN adapter unplugged and back)")
    restart_after_samples: int = setting(100, unit="samples", minval=1, maxval=1_000_000,
                                         doc="with restart = \"reopen\": samples after the bus-off (and between "
                                             "tries) before the bus is reopened")


@interlock("can_bus", CanBusSettings)
class CanBus(Interlock):
    """Reads the transport's :class:`~drivers.transport.canstate.CanBusState` (``changes``: one
    integer compared per sample); idle on carriers without one."""

    fault = "bus_off"
    always = True

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self.bus = None
        self.state = None
        self._seen = 0
        self._reopen_k: int | None = None
        self.reopens = 0
        self.said = 0                    # state changes other than bus-off (said at powers of two)

    def attach_transport(self, bus) -> None:
        self.bus = bus
        self.state = getattr(bus, "bus_state", None)
        self._seen = 0 if self.state is None else self.state.changes

    def check(self, k: int) -> None:
        st = self.state
        if st is None:
            return
        if st.changes != self._seen:
            self._seen = st.changes
            self._changed(k, st)
        if self._reopen_k is not None and k >= self._reopen_k:
            if st.state == BUS_OFF:
                self._reopen(k)
            else:
                self._reopen_k = None

    def _changed(self, k: int, st) -> None:
        sup = self.sup
        if st.state == BUS_OFF:
            self._reopen_k = k + self.s.restart_after_samples if self.s.restart == "reopen" else None
            if "bus_off" not in sup.latched:
                policy = (f"reopening the bus in {self.s.restart_after_samples} samples" if self.s.restart == "reopen"
                          else "waiting for the interface to restart (SocketCAN restart-ms)")
                sup.latch(k, self, "", f"{st.detail}; every output safe, {policy}", sup.outputs)
            return
        # a bus flapping about the warning level must not flood the log and the events: the 1st,
        # 2nd, 4th, 8th ... change is said (the counts are in hil status)
        self.said += 1
        if self.said & (self.said - 1) == 0:
            log.warning("CAN bus %s at sample %d: %s (state change %d; further ones: the 2nd, 4th, 8th ... said)",
                        st.state, k, st.detail, self.said)
            sup.event(k, "bus_state", f"{st.state}: {st.detail}")

    def _reopen(self, k: int) -> None:
        """Close and open the bus (only while bus-off, every ``restart_after_samples``, until frames
        come: a python-can ``can.Bus()`` in the loop, slots skipped while it opens, outputs safe)."""
        self.reopens += 1
        self._reopen_k = k + self.s.restart_after_samples          # again, while it stays off
        try:
            self.bus.restart()
        except TransportError as exc:
            self.sup.event(k, "bus_state", f"bus-off: reopening the bus failed (try {self.reopens}): {exc}"[:200])
            return
        if self.reopens & (self.reopens - 1) == 0:
            self.sup.event(k, "bus_state", f"bus-off: the bus was reopened (try {self.reopens}); waiting for frames")

    def still_present(self, f, k: int) -> str | None:
        st = self.state
        if st is not None and st.state == BUS_OFF:
            return f"the CAN bus is still off ({st.detail})"
        return None
