"""Start in any order (issue 32): a gateway started before its devices waits for them, without a
fault, and serves once they answer; its outputs are held safe until then."""
import signal
import time

import numpy as np
import pytest

from drivers.transport import can_standin
from hiltools import launch, records

from .helpers import session, status_until

pytestmark = pytest.mark.hil


def test_a_gateway_started_before_its_devices_waits_for_them_and_serves_without_a_fault(tmp_path):
    """The gateway (realtime, recording) and the PID start; the virtual CNC only once the gateway
    has given up its join and says ``waiting for inputs``. Nothing latches; the outputs are 0 V until
    the encoders' first frames (``joined``), then the controller is told ``resumed`` and they slew
    from 0 V (at most 0.5 V an update); the gateway ends with exit 0 and no fault."""
    cfg, over = session("cnc-virtual")
    eps = cfg.gateway.endpoints
    rec = str(tmp_path / "order.h5")
    procs = []
    try:
        gw = launch.start_gateway("cnc-virtual", over, "realtime", rec, None)
        procs.append(gw)
        ctl = launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.5", "frequency_hz=2.0"], idle_exit_s=20)
        procs.append(ctl)
        st = status_until(eps, lambda s: s.get("state", "").startswith("waiting for inputs") and s["samples"] > 200,
                     "waiting for inputs")
        assert st["faults"] == [] and st["safety"]["held"] == {"u_x": "waiting for x", "u_y": "waiting for y"}, st
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        st = status_until(eps, lambda s: s["state"] == "serving" and s["safety"]["held"] == {}, "the devices joined")
        k_joined = st["sample"]
        status_until(eps, lambda s: s["sample"] > k_joined + 1500, "1500 samples after the join")
        gw.popen.send_signal(signal.SIGTERM)
        gw.popen.wait(15)
        time.sleep(0.1)
    finally:
        for p in reversed(procs):
            p.stop()
    assert gw.popen.returncode == 0, gw.lines[-20:]
    assert (gw.last_json() or {}).get("faults") == [], gw.lines[-5:]
    said = "\n".join(gw.errors)
    assert "has not answered yet" in said and "waiting for inputs" in said, said[-2000:]
    r = records.load(rec)
    joined = [e for e in r["events"] if e["kind"] == "joined"]
    assert {e["detail"].split()[0] for e in joined} == {"x", "y"}, joined
    k_join = max(e["k"] for e in joined)
    before = r["k"] < min(e["k"] for e in joined)
    assert before.sum() > 200 and np.all(r["applied"][before] == 0.0)     # safe while nobody answered
    assert not any(e["latched"] for e in r["events"]), [e for e in r["events"] if e["latched"]]
    after = r["k"] >= k_join
    u = r["applied"][after]
    assert np.abs(u).max() > 0.5                                          # it served: the PID moved the axes
    # no jump at the join: from safe, one resume-slew step an update (0.5 V) wherever the gateway
    # shaped the output (applied is not what was requested: the slew, a held command). Where it
    # passed the command through, the step is the PID's own: kicks of its D term of 0.55-3 V were
    # seen when the just-started node lagged 4 samples and caught up, not part of the join.
    window = (r["k"] >= k_join - 5) & (r["k"] <= k_join + 200)
    a, q = r["applied"][window], r["requested"][window]
    step = np.abs(np.diff(a, axis=0))
    shaped = ~np.isclose(a[1:], q[1:], atol=5e-4, rtol=0)     # (applied is in whole DAC codes: 0.3 mV)
    assert shaped.any() and step[shaped].max() <= 0.5 + 1e-9, step[shaped].max()


def test_a_run_whose_devices_never_answer_ends_with_exit_1_saying_so(tmp_path):
    """Waiting is no fault, but a run that never had its encoders is no run: the gateway says which
    inputs never answered and what they held safe, and exits 1 (before, stale_sensor latched)."""
    cfg, over = session("cnc-virtual")
    gw = launch.start_gateway("cnc-virtual", over, "realtime", str(tmp_path / "none.h5"), 0.5)
    try:
        gw.popen.wait(60)
    finally:
        gw.stop()
    said = "\n".join(gw.errors)
    assert gw.popen.returncode == 1, said[-2000:]
    assert "inputs that never answered: x, y; held safe the whole run: u_x, u_y" in said, said[-2000:]
    r = records.load(str(tmp_path / "none.h5"))
    assert [e["kind"] for e in r["events"]].count("waiting") == 2 and np.all(r["applied"] == 0.0)
    assert not any(e["latched"] for e in r["events"])



#: where the nodes' counter is when the gateway stops (its sample & 0xFF): a new SYNC(0) was, before
#: issue 32, answered as a repeat with the plant frozen (1-128), refused as a jump (129-224, the
#: rig's max_gap_samples 32), or advanced through as lost SYNCs (225-255)
RESTART_WINDOWS = ((20, 90), (140, 200), None)


@pytest.mark.parametrize("carrier", ["shm", "can"])
def test_a_gateway_restarted_while_its_devices_run_joins_them_at_once(tmp_path, carrier):
    """The virtual CNC keeps running while the gateway (and its PID) is stopped and started again,
    twice, stopped where the nodes' counter makes a new SYNC(0) first a 'repeat', then a 'jump':
    the new gateway's SYNC(0) is a join to the nodes either way (before, the plant froze for up to
    128 samples, or the join waited its 5 s and the inputs were waited for), so each new gateway
    serves within seconds, nobody waited for, no fault. On the CAN stand-in the new gateway is a
    new sender too, followed once the old one has been silent (the nodes refused it before)."""
    cfg, over = session("cnc-virtual", *(can_standin("239.79.1.2", 47002) if carrier == "can" else ()))
    eps = cfg.gateway.endpoints
    procs = []
    stops = []                              # s the controller took to stop after its gateway
    try:
        # (a long idle exit: the stops between gateways, the controller's with its bye, took over the
        # default 10 s once on a loaded host, and the device had gone when the third gateway came)
        dev = launch.start_virtual(cfg, "cnc-virtual", over, idle_exit_s=120.0)
        procs.append(dev)
        for run, window in enumerate(RESTART_WINDOWS):
            rec = str(tmp_path / f"run{run}.h5")
            gw = launch.start_gateway("cnc-virtual", over, "realtime", rec, None)
            ctl = launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.5", "frequency_hz=2.0"],
                                          idle_exit_s=20)
            procs += [gw, ctl]
            lo, hi = window or (0, 255)
            assert dev.popen.poll() is None, ("the device exited", dev.lines[-3:], dev.errors[-5:])
            status_until(eps, lambda s: s["state"] == "serving" and s["samples"] > 300 and lo <= s["sample"] & 0xFF <= hi,
                    f"serving, at a counter in {lo}-{hi} (device {'running' if dev.popen.poll() is None else 'gone'})")
            gw.popen.send_signal(signal.SIGTERM)
            gw.popen.wait(15)
            t_stop = time.monotonic()
            ctl.stop()
            stops.append(round(time.monotonic() - t_stop, 1))
            assert gw.popen.returncode == 0, gw.lines[-20:]
            assert (gw.last_json() or {}).get("faults") == [], gw.lines[-5:]
            said = "\n".join(gw.errors)
            assert "did not answer SYNC(0)" not in said and "has not answered yet" not in said, said[-2000:]
            r = records.load(rec)
            assert "waiting" not in [e["kind"] for e in r["events"]], r["events"]
            assert not any(e["latched"] for e in r["events"]), r["events"]
        dev.stop()
    finally:
        for p in reversed(procs):
            p.stop()
    st = dev.last_json()
    assert st["rejoins"] == 2 and st["refused_syncs"] == 0 and set(st["second_sender"]) <= {"SYNC"}, (st, stops)
    assert st["new_masters"] == (2 if carrier == "can" else 0), st
    assert st["repeated_syncs"] <= 10 * len(RESTART_WINDOWS), st        # the joins' own repeats, no frozen plant
