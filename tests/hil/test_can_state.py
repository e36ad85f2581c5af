"""CAN error states through the real processes (issue 32): a realtime gateway holding the CNC's
axes on the CAN stand-in (python-can udp_multicast) is handed the error frames a SocketCAN
adapter reports (linux/can/error.h), from another process on the bus: error-passive is an event
and shows in ``hil status``; bus-off (the device stopped: the bus stops answering) latches
``bus_off`` with the outputs safe in the same sample and ``hil status`` says bus-off; a reset is
refused while it is off; frames coming again end it, and a reset clears it. What only a real adapter shows: the counters rising by themselves, a TEC reaching 256
from real errors, and the kernel's restart-ms."""
import os
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from drivers.transport import can_standin, open_transport
from drivers.transport.canstate import CAN_ERR_BUSOFF, CAN_ERR_CNT, CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE
from hillink.protocol import request
from hiltools import launch, records

from .helpers import session, status_until

pytestmark = pytest.mark.hil


def _status(eps, pred, what):
    return status_until(eps, pred, what, 20.0)


def _error_frame(bus, can_id, data=bytes(8)):
    bus._bus.send(can.Message(arbitration_id=can_id, data=data, is_error_frame=True, is_extended_id=False))


def test_error_passive_is_shown_and_bus_off_latches_safe_until_the_restart_and_a_reset(tmp_path):
    standin = can_standin("239.79.1.3", 47003)
    cfg, over = session("cnc-virtual", *standin)
    eps = cfg.gateway.endpoints
    rec = str(tmp_path / "busoff.h5")
    procs = []
    try:
        dev = launch.start_virtual(cfg, "cnc-virtual", over)
        procs.append(dev)
        gw = launch.start_gateway("cnc-virtual", over, "realtime", rec, None)
        procs.append(gw)
        procs.append(launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.5", "frequency_hz=2.0"],
                                             idle_exit_s=20, extra=["--no-lane"]))
        _status(eps, lambda s: s["controller"] and s["samples"] > 500, "a controller commanding")
        with open_transport(cfg.transport) as inject:
            _error_frame(inject, CAN_ERR_CRTL | CAN_ERR_CNT, bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 131, 5]))
            st = _status(eps, lambda s: s["bus"]["can"]["state"] == "error-passive", "error-passive")
            assert st["faults"] == [] and st["bus"]["can"]["tx_errors"] == 131
            shown = subprocess.run([sys.executable, "-m", "hiltools", "status", "--rig", "cnc-virtual", *sum(
                (["--set", o] for o in over), [])], capture_output=True, text=True, timeout=30).stdout
            assert "CAN         error-passive, TEC 131 REC 5" in shown, shown
            # bus-off, and the bus stops answering (the device stopped: a bus-off controller hears nothing)
            os.kill(dev.popen.pid, signal.SIGSTOP)
            try:
                _error_frame(inject, CAN_ERR_BUSOFF)
                st = _status(eps, lambda s: "bus_off" in s["faults"], "bus_off latched")
                assert st["bus"]["can"]["state"] == "bus-off"
                assert st["safety"]["held"]["u_x"] in ("bus_off", "stale_sensor:x"), st["safety"]
                time.sleep(0.3)                                     # (an operator reads the status)
                r = request(eps.status, {"type": "reset"})
                assert "bus_off" in r["result"]["kept"] and "still off" in r["result"]["kept"]["bus_off"]
            finally:
                os.kill(dev.popen.pid, signal.SIGCONT)              # frames come again: the bus is back
            st = _status(eps, lambda s: s["bus"]["can"]["state"] == "error-active", "the bus back")
            assert "bus_off" in st["faults"] and st["bus"]["can"]["restarts"] == 1     # latched until a reset
            _status(eps, lambda s: s["drivers"]["inputs"]["x"]["age_samples"] == 0, "the device answering")
            r = request(eps.status, {"type": "reset"})
            assert "bus_off" in r["result"]["cleared"] and not r["result"]["kept"], r["result"]
            k_reset = r["status"]["sample"]
        _status(eps, lambda s: s["sample"] > k_reset + 500 and not s["safety"]["held"], "serving after the reset")
        gw.popen.terminate()
        gw.popen.wait(15)
    finally:
        for p in reversed(procs):
            p.stop()
    r = records.load(rec)
    ev = r["events"]
    states = [e for e in ev if e["kind"] == "bus_state"]
    assert [e["detail"].split(":")[0] for e in states] == ["error-passive", "error-active"], states
    off = [e for e in ev if e["kind"] == "bus_off"]
    assert len(off) == 1 and off[0]["latched"]
    off_run = (r["k"] >= off[0]["k"]) & (r["k"] < k_reset)
    assert off_run.sum() > 100, (off[0]["k"], k_reset, [(e["k"], e["kind"]) for e in ev if e["kind"] != "overrun"])
    assert np.all(r["applied"][off_run] == 0.0)   # safe from the sample it latched to the reset
    assert np.abs(r["applied"][r["k"] > k_reset + 100]).max() > 0.0  # and serving again after the reset
