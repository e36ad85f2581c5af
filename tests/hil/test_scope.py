"""``hil scope`` in a real headless Chromium (Debian's package): the page opens, its plotted data
advances at least 20 times a second with a realtime gateway, a stopped gateway is shown as
stopped, and a lockstep gateway started on the same rig is picked up again. Screenshots are kept
in ``out/test-artifacts/`` (``HIL_REQUIRE_CHROMIUM=1``, as CI sets it, makes a missing browser a
failure instead of a skip)."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hiltools import launch

from .browser import Chromium, chromium_path

pytestmark = pytest.mark.hil
ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts"
STATE = "JSON.stringify({u: scope.updates, k: scope.lastK, p: scope.points, s: scope.state, d: scope.drawn, " \
        "x: scope.x.length ? Math.max(...scope.x.map(v => v[0])) - Math.min(...scope.x.map(v => v[0])) : null, r: scope.r.some(v => v !== null), f: scope.status && scope.status.faults})"
#: open loop, both axes: +-2 V at 1 Hz (past the stiction: about +-0.6 mm at up to 3.8 mm/s), for a minute
SINE = ["signal=\"sine\"", "amplitude_V=2.0", "frequency_hz=1.0", "duration_s=60", "repeat=true"]


@pytest.fixture
def browser():
    if chromium_path() is None:
        if os.environ.get("HIL_REQUIRE_CHROMIUM") == "1":
            pytest.fail("HIL_REQUIRE_CHROMIUM=1 and no chromium on PATH (apt-get install chromium)")
        pytest.skip("no chromium on PATH (apt-get install chromium; README, Install)")
    b = Chromium()
    yield b
    b.close()


def test_the_scope_shows_a_live_gateway_and_says_when_it_stops(browser):
    import json
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    rig, over = launch.load_private("cnc-virtual", [], "scope")
    procs = []
    try:
        virt = launch.start_virtual(rig, "cnc-virtual", over)
        procs.append(virt)
        gw = launch.start_gateway("cnc-virtual", over, "realtime", None, 60.0)
        procs.append(gw)
        ctl = launch.start_controller("playback", "cnc-virtual", over, SINE, idle_exit_s=30.0)
        procs.append(ctl)
        cmd = [sys.executable, "-m", "hiltools", "scope", "--rig", "cnc-virtual", "--port", "0"]
        for o in over:
            cmd += ["--set", o]
        scope = launch._spawn("scope", cmd, "SCOPE")
        procs.append(scope)
        url = scope.ready_line.split()[1]
        browser.open(url)
        browser.wait_for("scope.state === 'live' && scope.points > 100")
        a = json.loads(browser.eval(STATE))
        time.sleep(1.0)
        b = json.loads(browser.eval(STATE))
        assert b["u"] - a["u"] >= 20, (a, b)                 # at least 20 updates a second
        assert b["d"] - a["d"] >= 20 and b["k"] - a["k"] > 500 and b["p"] > a["p"], (a, b)   # the plot advances
        assert b["r"], (a, b)                                # requested outputs are plotted         # the axis moves (mm over the window); requested outputs
        assert browser.eval("document.querySelectorAll('#charts canvas').length") >= 1
        assert browser.eval("document.getElementById('timing').textContent").count("playback (connected)") == 1
        browser.screenshot(ARTIFACTS / "scope_live.png")
        gw.stop()
        ctl.stop()
        virt.stop()
        browser.wait_for("scope.state === 'stopped'", timeout_s=5.0)
        assert browser.eval("document.getElementById('state').textContent") == "STOPPED"
        browser.screenshot(ARTIFACTS / "scope_stopped.png")
        # a lockstep gateway on the same rig, with its own device node and controller: the scope joins it by itself
        procs.append(launch.start_virtual(rig, "cnc-virtual", over))
        procs.append(launch.start_gateway("cnc-virtual", over, "lockstep", None, 30.0))
        procs.append(launch.start_controller("playback", "cnc-virtual", over, SINE, idle_exit_s=30.0))
        browser.wait_for("scope.state === 'live' && scope.rig.mode === 'lockstep' && scope.lastK > 1000", timeout_s=20.0)
        c = json.loads(browser.eval(STATE))
        time.sleep(1.0)
        d = json.loads(browser.eval(STATE))
        assert d["k"] > c["k"] + 500 and d["u"] - c["u"] >= 20, (c, d)
        # lockstep is deterministic: the axis moves (mm over the window), no fault stops it (in
        # realtime on this VM a stall can latch a spurious speed_limit: docs/tools.md)
        assert d["x"] > 0.5 and d["f"] == [] and d["r"], d
        assert browser.eval("document.getElementById('where').textContent").endswith("(lockstep)")
        browser.screenshot(ARTIFACTS / "scope_lockstep.png")
    finally:
        for p in reversed(procs):
            p.stop()
    assert all((ARTIFACTS / f"scope_{n}.png").stat().st_size > 20_000 for n in ("live", "stopped", "lockstep"))


def test_the_scope_refuses_a_port_it_cannot_use():
    r = subprocess.run([sys.executable, "-m", "hiltools", "scope", "--rig", "cnc-virtual", "--port", "70000"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--port 70000" in r.stderr
