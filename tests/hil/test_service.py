"""The gateway as a systemd service, through the real process (issue 32): READY, the watchdog's
pings from the sample loop and STOPPING reach a fake NOTIFY_SOCKET as systemd would read them; a
gateway killed (a crash, systemd's watchdog) leaves its run marker, and the one started after it
latches ``unclean_restart`` at sample 0, every output safe, until ``hil reset``."""
import os
import signal
import socket
import time

import pytest

from hillink.protocol import request, wait_status
from hiltools import launch, records

from .helpers import session

pytestmark = pytest.mark.hil


def _messages(sock, until, timeout_s=10.0) -> list[str]:
    got, end = [], time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            got.append(sock.recv(4096).decode())
        except socket.timeout:
            continue
        if until(got):
            break
    return got


def test_notify_watchdog_and_an_unclean_restart_latched_until_a_reset(tmp_path, monkeypatch):
    cfg, over = session("cnc-virtual")
    eps = cfg.gateway.endpoints
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(0.5)
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify"))
    monkeypatch.setenv("WATCHDOG_USEC", "400000")                      # a ping every 0.2 s
    state = tmp_path / "state"
    extra = ["--state-dir", str(state)]
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "realtime", None, None, extra=extra)
        procs.append(gw)
        got = _messages(sock, lambda g: sum("STATUS=serving; sample" in m for m in g) >= 4)
        ready = [i for i, m in enumerate(got) if m.startswith("READY=1")]
        assert len(ready) == 1 and f"MAINPID={gw.popen.pid}" in got[ready[0]], got[:4]
        # before READY only the join's pings ("starting: ..."); after it, the loop's, twice a period
        assert all(m.startswith("WATCHDOG=1\nSTATUS=starting: ") for m in got[:ready[0]]), got[:ready[0]]
        pings = [m for m in got[ready[0] + 1:] if m.startswith("WATCHDOG=1")]
        assert len(pings) >= 3 and "STATUS=serving; sample " in pings[-1], got
        assert (state / "cnc-virtual.running").exists()
        gw.popen.send_signal(signal.SIGKILL)                            # a crash: no clean end
        gw.popen.wait(10)
        assert (state / "cnc-virtual.running").exists()
        rec = str(tmp_path / "after.h5")
        gw2 = launch.start_gateway("cnc-virtual", over, "realtime", rec, None, extra=extra)
        procs.append(gw2)
        st, _ = wait_status(eps.status, lambda s: s["samples"] > 200, 20.0, 0.05, 10.0)
        assert st["faults"] == ["unclean_restart"], st["faults"]
        assert st["safety"]["held"] == {"u_x": "unclean_restart", "u_y": "unclean_restart"}
        said = request(eps.status, {"type": "reset"})
        assert said["result"]["cleared"] == ["unclean_restart"], said["result"]
        got = _messages(sock, lambda g: any("faults: none" in m for m in g))
        assert any("faults: none" in m for m in got), got[-2:]
        gw2.popen.send_signal(signal.SIGTERM)
        gw2.popen.wait(15)
        got = _messages(sock, lambda g: any(m.startswith("STOPPING=1") for m in g), 5.0)
        assert any(m.startswith("STOPPING=1\nSTATUS=stopping at sample") for m in got), got[-3:]
    finally:
        for p in reversed(procs):
            p.stop()
        sock.close()
    assert gw2.popen.returncode == 1                                    # a fault latched in the run
    assert not (state / "cnc-virtual.running").exists()                 # ... but it ended cleanly
    r = records.load(rec)
    first = r["events"][0]
    assert (first["k"], first["kind"], first["latched"]) == (0, "unclean_restart", True)
    assert "pid " in first["detail"] and "did not end cleanly" in first["detail"] and "hil reset" in first["detail"]
    assert os.environ.get("NOTIFY_SOCKET") == str(tmp_path / "notify")
