"""CAN error states (issue 32): the controller's state from SocketCAN error frames (and a PCAN
status word), the ``can_bus`` interlock that turns it into events and the ``bus_off`` fault, and
python-can's ``virtual`` interface carrying the error frames a real adapter sends."""
import errno
import time

import can
import pytest

from drivers.errors import TransportError
from drivers.transport.can import CanTransport
from drivers.transport.canstate import (CAN_ERR_BUSOFF, CAN_ERR_CNT, CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE,
                                        CAN_ERR_CRTL_RX_OVERFLOW, CAN_ERR_CRTL_TX_PASSIVE, CAN_ERR_CRTL_TX_WARNING,
                                        CAN_ERR_PROT, CAN_ERR_RESTARTED, PCAN_ERROR_BUSOFF, PCAN_ERROR_BUSPASSIVE,
                                        CanBusState)
from gateway.config import load_rig
from gateway.safety import SafetySupervisor


def crtl(bits, tec=0, rec=0):
    """A SocketCAN controller-problem error frame (linux/can/error.h): class, data[1], counters."""
    return CAN_ERR_CRTL | CAN_ERR_CNT, bytes([0, bits, 0, 0, 0, 0, tec, rec])


def test_error_frames_walk_the_states_with_counters():
    st = CanBusState()
    st.on_error_frame(*crtl(CAN_ERR_CRTL_TX_WARNING, 97, 3))
    assert (st.state, st.tx_errors, st.rx_errors, st.changes) == ("error-warning", 97, 3, 1)
    st.on_error_frame(*crtl(CAN_ERR_CRTL_TX_PASSIVE, 130, 3))
    assert st.state == "error-passive" and "TEC 130, REC 3" in st.detail and "wiring" in st.detail
    st.on_error_frame(CAN_ERR_PROT, bytes(8))                   # a protocol error: counted, no change
    assert st.bus_errors == 1 and st.changes == 2
    st.on_error_frame(CAN_ERR_BUSOFF, bytes(8))
    assert st.state == "bus-off" and st.changes == 3
    st.on_error_frame(CAN_ERR_RESTARTED, bytes(8))
    assert st.state == "error-active" and st.restarts == 1
    st.on_error_frame(*crtl(CAN_ERR_CRTL_RX_OVERFLOW))
    assert st.lost_frames == 1 and st.state == "error-active" and st.error_frames == 6
    st.on_error_frame(*crtl(CAN_ERR_CRTL_TX_PASSIVE))
    st.on_error_frame(*crtl(CAN_ERR_CRTL_ACTIVE))
    assert st.state == "error-active" and st.changes == 6


def test_a_pcan_status_word_and_a_down_interface():
    st = CanBusState()
    st.from_pcan_status(PCAN_ERROR_BUSPASSIVE)
    assert st.state == "error-passive"
    st.from_pcan_status(PCAN_ERROR_BUSOFF)
    st.from_pcan_status(0)
    assert st.state == "error-active" and st.restarts == 1
    st.on_send_failed(can.CanOperationError("Failed to transmit: [Errno 100] Network is down", error_code=errno.ENETDOWN))
    assert st.state == "bus-off" and "down" in st.detail and st.send_failures == 1
    st.on_frame()                                                # frames flow again
    assert st.state == "error-active" and st.restarts == 2
    st.on_send_failed(can.CanOperationError("Transmit buffer full", error_code=errno.ENOBUFS))
    assert st.state == "error-active" and st.send_failures == 2  # a full queue is not bus-off


def supervised(restart="wait", after=5):
    from drivers.schema import load_schema
    rig = load_rig("cnc-socketcan", [f'safety.can_bus.restart="{restart}"', f"safety.can_bus.restart_after_samples={after}"])
    ds = rig.drivers.build(load_schema())
    outs = tuple(ds.dacs)
    return SafetySupervisor(rig.safety, outs, {n: 10.0 for n in outs}, {n: 0.0 for n in outs}, ds.inputs)


class FakeBus:
    def __init__(self, fail=0):
        self.bus_state = CanBusState()
        self.restarts, self.fail = 0, fail

    def restart(self):
        self.restarts += 1
        if self.fail:
            self.fail -= 1
            raise TransportError("adapter gone")


def test_error_passive_is_an_event_and_bus_off_latches_every_output_safe_until_a_reset_after_the_restart():
    sup, bus = supervised(), FakeBus()
    sup.watch_transport(bus)
    assert sup.check(0, [1.0, 1.0], True) == [1.0, 1.0]
    bus.bus_state.on_error_frame(*crtl(CAN_ERR_CRTL_TX_PASSIVE, 128, 0))
    assert sup.check(1, [1.0, 1.0], True) == [1.0, 1.0] and not sup.latched
    assert [(e.kind, e.latched) for e in sup.events][-1] == ("bus_state", False)
    bus.bus_state.on_error_frame(CAN_ERR_BUSOFF, bytes(8))
    assert sup.check(2, [1.0, 1.0], True) == [0.0, 0.0] and "bus_off" in sup.latched
    assert "waiting for the interface to restart" in sup.events[-1].detail
    assert sup.reset(3)["kept"] == {"bus_off": "the CAN bus is still off (" + bus.bus_state.detail + ")"}
    bus.bus_state.on_error_frame(CAN_ERR_RESTARTED, bytes(8))
    assert sup.check(4, [1.0, 1.0], True) == [0.0, 0.0]          # back on the bus, the fault stays
    assert sup.events[-1].kind == "bus_state" and bus.restarts == 0
    assert sup.reset(5)["cleared"] == ["bus_off"]


def test_reopen_policy_reopens_the_bus_after_its_samples_and_tries_again_while_it_fails():
    sup, bus = supervised("reopen", after=5), FakeBus(fail=1)
    sup.watch_transport(bus)
    bus.bus_state.on_error_frame(CAN_ERR_BUSOFF, bytes(8))
    for k in range(5):
        sup.check(k, [1.0, 1.0], True)
    assert bus.restarts == 0 and "reopening the bus in 5 samples" in [e for e in sup.events if e.latched][0].detail
    sup.check(5, [1.0, 1.0], True)
    assert bus.restarts == 1 and "failed" in sup.events[-1].detail
    for k in range(6, 11):
        sup.check(k, [1.0, 1.0], True)
    assert bus.restarts == 2 and "was reopened" in sup.events[-1].detail
    for k in range(11, 16):
        sup.check(k, [1.0, 1.0], True)
    assert bus.restarts == 3                                    # reopened, still off: again
    bus.bus_state.on_frame()                                    # frames come: the bus is back
    for k in range(16, 40):
        sup.check(k, [1.0, 1.0], True)
    assert bus.restarts == 3 and bus.bus_state.state == "error-active" and "bus_off" in sup.latched


def test_a_carrier_without_a_can_controller_leaves_the_interlock_idle():
    sup = supervised()
    sup.watch_transport(object())
    assert sup.check(0, [1.0, 1.0], True) == [1.0, 1.0]


def test_the_bad_policy_is_refused_naming_the_choices():
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match="reopen"):
        load_rig("cnc-socketcan", ['safety.can_bus.restart="reboot"'])


def test_python_can_carries_the_error_frames_into_the_transports_state_and_reopens():
    """python-can's virtual bus hands over error frames as a SocketCAN adapter does; a receive
    waiting for a data frame keeps waiting through them (it returned at once before, which cut a
    sample's input window short), and a data frame while bus-off is the bus back."""
    import threading
    a, b = CanTransport("virtual", "hil-can-state"), CanTransport("virtual", "hil-can-state")
    with a, b:
        cid, data = crtl(CAN_ERR_CRTL_TX_PASSIVE, 140, 2)
        a._bus.send(can.Message(arbitration_id=cid, data=data, is_error_frame=True, is_extended_id=False))
        a._bus.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, data=bytes(8), is_error_frame=True, is_extended_id=False))
        assert b.recv(0.2) is None
        assert b.bus_state.state == "bus-off" and b.bus_state.tx_errors == 140 and b.bus_state.error_frames == 2
        threading.Timer(0.15, lambda: a.send(0x181, bytes(8))).start()
        a._bus.send(can.Message(arbitration_id=CAN_ERR_PROT, data=bytes(8), is_error_frame=True, is_extended_id=False))
        t0 = time.monotonic()
        f = b.recv(1.0)                                          # an error frame first, the data frame 0.15 s later
        assert f is not None and f.arbitration_id == 0x181 and time.monotonic() - t0 >= 0.1
        assert b.bus_state.state == "error-active" and b.bus_state.restarts == 1 and b.bus_state.tx_errors is None
        b.restart()                                              # close and open the python-can bus
        a.send(0x182, bytes(4))
        assert b.recv(1).arbitration_id == 0x182


def test_a_bus_log_keeps_the_can_state_and_the_restart_of_the_bus_it_wraps(tmp_path):
    """``--bus-log`` wraps the transport: the CAN state and the restart must be the wrapped bus's,
    not the base class's 'none' (the interlock would see no CAN controller at all)."""
    from drivers.transport.buslog import BusLog, LoggedTransport
    inner = CanTransport("virtual", "hil-can-state-log")
    t = LoggedTransport(inner, BusLog(str(tmp_path / "b.log"), "vcan0"))
    try:
        assert t.bus_state is inner.bus_state and t.polls_state is False
        t.restart()
        t.poll_state()
    finally:
        t.close()


def test_the_constants_are_the_kernels_and_peaks():
    """linux/can/error.h and PCANBasic's values, written out (the tests above build frames from the
    module's own names: a wrong value there could not fail them)."""
    from drivers.transport import canstate as c
    assert [c.CAN_ERR_TX_TIMEOUT, c.CAN_ERR_LOSTARB, c.CAN_ERR_CRTL, c.CAN_ERR_PROT, c.CAN_ERR_TRX, c.CAN_ERR_ACK,
            c.CAN_ERR_BUSOFF, c.CAN_ERR_BUSERROR, c.CAN_ERR_RESTARTED, c.CAN_ERR_CNT] == \
        [0x1, 0x2, 0x4, 0x8, 0x10, 0x20, 0x40, 0x80, 0x100, 0x200]
    assert [c.CAN_ERR_CRTL_RX_OVERFLOW, c.CAN_ERR_CRTL_TX_OVERFLOW, c.CAN_ERR_CRTL_RX_WARNING, c.CAN_ERR_CRTL_TX_WARNING,
            c.CAN_ERR_CRTL_RX_PASSIVE, c.CAN_ERR_CRTL_TX_PASSIVE, c.CAN_ERR_CRTL_ACTIVE] == \
        [0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40]
    assert [c.PCAN_ERROR_OVERRUN, c.PCAN_ERROR_BUSLIGHT, c.PCAN_ERROR_BUSHEAVY, c.PCAN_ERROR_BUSOFF, c.PCAN_ERROR_QRCVEMPTY,
            c.PCAN_ERROR_QOVERRUN, c.PCAN_ERROR_BUSPASSIVE] == [0x2, 0x4, 0x8, 0x10, 0x20, 0x40, 0x40000]
    st = c.CanBusState()
    st.from_pcan_status(0x200)                                  # PCAN_ERROR_NODRIVER: not "active"
    assert st.state == "bus-off" and "0x200" in st.detail
    st.from_pcan_status(c.PCAN_ERROR_QRCVEMPTY)                 # an empty queue is fine
    assert st.state == "error-active"
