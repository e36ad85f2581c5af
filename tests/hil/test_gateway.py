"""The gateway with the virtual rig and a controller, each its own process (lockstep unless noted)."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.transport import can_standin
from gateway.config import load_rig
from hillink import protocol
from hillink.protocol import GatewayClient, pack, request
from hiltools import launch, records
from hiltools.benchloop import StallMonitor

from .helpers import run_three, session

pytestmark = pytest.mark.hil
T = 1e-3


def wait_status(eps, pred, what="", timeout_s=20.0) -> dict:
    """Poll the gateway's status until ``pred(status)``; the last status either way."""
    # a loaded 2-core machine can keep a realtime gateway from answering for a while: 10 s an ask
    st, _ = protocol.wait_status(eps.status, pred, timeout_s, 0.05, 10.0)
    assert st is not None, f"the gateway never answered its status ({what})"
    return st


def connected(st: dict, commands: int) -> bool:
    c = st["controller"]
    return c is not None and c["connected"] and c["commands"] >= commands


DETERMINISM_CASES = {
    "cnc-virtual": ("pid", ["amplitude_mm=0.5", "frequency_hz=2.0"], "x_mm"),
    "fef-virtual": ("playback", ["signal=steps", "amplitude_V=3.0", "duration_s=1.0"], "ram_mm"),
}


@pytest.mark.parametrize("rig", sorted(DETERMINISM_CASES))
def test_lockstep_runs_are_deterministic(tmp_path, rig):
    """Three lockstep runs of one rig give identical records: two plain, and one whose nodes send
    every heartbeat 3 ms after their measurements (the race that once put an out_of_step event at
    k = 2 in one run of two: a first heartbeat taken in the next sample)."""
    controller, sets, moved = DETERMINISM_CASES[rig]
    runs = [run_three(tmp_path, f"{rig}-{i}", rig=rig, controller=controller, settings=sets, overrides=over)
            for i, over in enumerate([(), (), ("devices.faults.heartbeat_delay_s=0.003",)])]
    ra = records.load(runs[0][1])
    assert len(ra["k"]) == 1000
    for i, (summ, rec) in enumerate(runs):
        rb = records.load(rec)
        for key in ("k", "t_s", "signals", "requested", "applied", "faults", "clipped", "missed"):
            assert np.array_equal(ra[key], rb[key], equal_nan=True), (i, key)
        assert rb["events"] == ra["events"], i
        assert not [e for e in rb["events"] if e["kind"] == "out_of_step"], i      # lockstep: always in step
        assert summ["faults"] == [] and summ["timing"]["missed_commands"] == 0, i
        assert summ["timing"]["out_of_step_heartbeats"] == 0, i
    # and it did something: the axis or the ram moved
    x = ra["signals"][:, ra["signal_names"].index(moved)]
    assert x.max() - x.min() > 0.3 if rig.startswith("cnc") else x.max() - x.min() > 0.005


def test_the_carrier_and_the_controller_path_do_not_change_the_record(tmp_path):
    """The same lockstep run over shared memory with the controller's lane, and over the CAN
    stand-in (python-can, udp_multicast) with the controller on the socket: the same frames in
    the same order, so the same record, sample for sample."""
    controller, sets, _ = DETERMINISM_CASES["cnc-virtual"]
    fast = run_three(tmp_path, "fast", controller=controller, settings=sets)
    slow = run_three(tmp_path, "slow", controller=controller, settings=sets, overrides=can_standin("239.79.1.1", 47001),
                     controller_extra=["--no-lane"])
    assert fast[0]["carrier"]["carrier"] == "shm" and slow[0]["carrier"]["interface"] == "udp_multicast"
    ra, rb = records.load(fast[1]), records.load(slow[1])
    assert len(ra["k"]) == 1000
    for key in ("k", "t_s", "signals", "requested", "applied", "faults", "clipped", "missed"):
        assert np.array_equal(ra[key], rb[key], equal_nan=True), key
    assert [(e["k"], e["kind"]) for e in ra["events"]] == [(e["k"], e["kind"]) for e in rb["events"]]


def test_killed_controller_trips_the_watchdog_and_the_gateway_keeps_running(tmp_path):
    # lockstep waits lockstep_timeout_s for each command: short here, so N misses take 0.5 s
    cfg, over = session("cnc-virtual", "gateway.lockstep_timeout_s=0.05", "safety.watchdog.samples=10")
    rec = str(tmp_path / "wd.h5")
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "lockstep", rec, None)
        procs.append(gw)
        ctl = launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.2"])
        procs.append(ctl)
        eps = cfg.gateway.endpoints
        wait_status(eps, lambda st: st["samples"] > 300)
        os.kill(ctl.popen.pid, signal.SIGKILL)
        ctl.popen.wait(5)
        k_kill = request(eps.status, {"type": "status"})["status"]["sample"]
        st = wait_status(eps, lambda st: "watchdog" in st["faults"] and st["sample"] > k_kill + 10, "the watchdog")
        assert st["sample"] > k_kill + 10
        assert "watchdog" in st["faults"] and st["controller"]["connected"] is False    # the slot is free
        # one reset holds (the dead controller is not counted against again) ...
        k_reset = request(eps.status, {"type": "reset"})
        assert k_reset["result"]["cleared"] == ["watchdog"]
        k_reset = k_reset["status"]["sample"]
        assert wait_status(eps, lambda st: st["sample"] > k_reset + 200, "200 samples after the reset")["faults"] == []
        # ... and a new controller takes over without another
        ctl2 = launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.2"])
        procs.append(ctl2)
        st = wait_status(eps, lambda st: st["controller"]["connected"] and st["controller"]["commands"] > 200)
        assert st["controller"]["connected"] and st["controller"]["commands"] > 200 and st["faults"] == [], st
        gw.popen.send_signal(signal.SIGTERM)
        gw.popen.wait(10)
    finally:
        for p in reversed(procs):
            p.stop()
    r = records.load(rec)
    wd = [e for e in r["events"] if e["kind"] == "watchdog"]
    assert len(wd) == 1
    k_trip = wd[0]["k"]
    missed = r["missed"].astype(bool)
    first_missed = int(r["k"][np.argmax(missed & (r["k"] > 300))])
    N = cfg.safety.watchdog_samples
    assert k_trip - first_missed == N - 1                 # on the N-th missing command
    k_reset = [e for e in r["events"] if e["kind"] == "reset"][0]["k"]
    applied = r["applied"][(r["k"] >= k_trip) & (r["k"] <= k_reset)]
    assert np.all(applied == 0.0)                         # every output safe until the reset
    # the last command held for hold_command_samples, then a ramp to safe (0.5 V a sample), before the trip
    last = r["applied"][r["k"] == first_missed - 1][0]
    H = cfg.safety.hold_command_samples
    held = r["applied"][(r["k"] >= first_missed) & (r["k"] < first_missed + H)]
    assert np.all(held == last)
    ramp = r["applied"][(r["k"] >= first_missed + H - 1) & (r["k"] < k_trip)]
    steps = np.abs(np.diff(ramp, axis=0))
    assert np.all(np.abs(ramp[1:]) <= np.abs(ramp[:-1])) and steps.max() <= 0.5 + 1e-3
    assert [e for e in r["events"] if e["kind"] == "hold_expired" and e["k"] == first_missed + H]


def test_a_controller_the_watchdog_lost_comes_back_by_saying_hello_again(tmp_path):
    """A controller stopped (SIGSTOP) long enough for the watchdog, then continued: refused as
    lost, it says hello again, and the gateway takes its commands from then on (the outputs stay
    safe until a reset); once the watchdog counted its misses from before the hello, so it was
    lost again at the hello's own sample, every ~100 ms, for ever."""
    cfg, over = session("cnc-virtual", "gateway.lockstep_timeout_s=0.05", "safety.watchdog.samples=10")
    rec = str(tmp_path / "rehello.h5")
    eps = cfg.gateway.endpoints
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "lockstep", rec, None)
        procs.append(gw)
        ctl = launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.2"])
        procs.append(ctl)
        wait_status(eps, lambda st: connected(st, 300), "300 commands")
        os.kill(ctl.popen.pid, signal.SIGSTOP)
        st = wait_status(eps, lambda st: "watchdog" in st["faults"], "the watchdog")
        assert st["controller"]["connected"] is False
        os.kill(ctl.popen.pid, signal.SIGCONT)
        n = st["controller"]["commands"]
        st = wait_status(eps, lambda st: connected(st, n + 300), "300 commands after the hello")
        assert st["controller"]["connected"] and "watchdog" in st["faults"]        # taken; held safe until a reset
        # a couple of late commands after it are not a loss (the watchdog counts misses in a row:
        # it once lost such a controller at its first miss once the hello's grace had passed)
        os.kill(ctl.popen.pid, signal.SIGSTOP)
        time.sleep(0.12)
        os.kill(ctl.popen.pid, signal.SIGCONT)
        n = st["controller"]["commands"]
        st = wait_status(eps, lambda st: connected(st, n + 300), "300 commands after the pause")
        request(eps.status, {"type": "reset"})
        st = wait_status(eps, lambda st: st["faults"] == [] and connected(st, n + 600), "a reset, 300 more commands")
        gw.popen.send_signal(signal.SIGTERM)
        gw.popen.wait(10)
    finally:
        for p in reversed(procs):
            p.stop()
    ev = [(e["k"], e["detail"]) for e in records.load(rec)["events"] if e["kind"] == "controller"]
    lost = [k for k, d in ev if "lost (watchdog)" in d]
    again = [k for k, d in ev if "said hello again" in d]
    assert len(lost) == 1 and len(again) == 1 and again[0] > lost[0], ev


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_killed_gateway_leaves_a_readable_record(tmp_path, writer):
    """SIGKILLed while recording: the record opens (SWMR). A writer thread dies with the gateway
    (the file is as last flushed: at most its last 100 ms missing, marked not closed); a writer
    process (``gateway.record_writer = "process"``) sees its stdin end and closes the file whole."""
    cfg, over = session("cnc-virtual", f'gateway.record_writer="{writer}"')
    rec = str(tmp_path / "kill.h5")
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "realtime", rec, None)
        procs.append(gw)
        procs.append(launch.start_controller("pid", "cnc-virtual", over, []))
        k_status = wait_status(cfg.gateway.endpoints, lambda st: st["samples"] > 1000 and connected(st, 500),
                               "1000 samples, 500 commands")["sample"]
        os.kill(gw.popen.pid, signal.SIGKILL)
        gw.popen.wait(5)
    finally:
        for p in reversed(procs):
            p.stop()
    assert records.load(rec)["attrs"]["record_writer"] == writer      # the record says who wrote it
    if writer == "thread":
        s = records.summary(rec)                          # opens although never closed
        assert s["samples"] > 500 and s["last_k"] >= k_status - 100     # at most the last 100 ms missing
        assert "did not close the record" in records.integrity(rec)[0]
        return
    t0 = time.monotonic()
    while "closed_rows" not in records.load(rec)["attrs"] and time.monotonic() - t0 < 30:
        time.sleep(0.1)
    problems = records.integrity(rec)
    assert len(problems) == 1 and problems[0].startswith("the gateway ended without closing the record"), problems
    s = records.summary(rec)
    # (the status answered during sample k_status, whose row is appended during the next one's
    # wait; skipped slots between: a few samples)
    assert s["samples"] > 500 and s["last_k"] >= k_status - 10
    assert records.load(rec)["attrs"]["closed_rows"] == s["samples"]


def test_malformed_controller_messages_are_refused_with_reasons(tmp_path):
    cfg, over = session()
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "lockstep", None, None)
        procs.append(gw)
        ctl = cfg.gateway.endpoints.control
        good = GatewayClient(ctl, "good")
        rig = good.connect(10)
        assert rig.output_names == ("u_x", "u_y") and "x_mm" in rig.signal_names
        assert rig.sample_period_s == T and rig.output("u_x").maximum == pytest.approx(10.0, abs=1e-3)
        s = good.next_sample(5)
        assert s.k == 0
        other = GatewayClient(ctl, "intruder")

        def refused(link, data):
            link.send_raw(data)
            msg = link.recv_raw(3)
            assert msg is not None and msg["type"] == "error", msg
            return msg["reason"]

        assert "not msgpack" in refused(other, b"\x00\xc1junk")
        assert "version 7" in refused(other, pack({"v": 7, "type": "hello"}))
        assert "unknown" in refused(other, pack({"type": "take_over"}))
        assert "send hello first" in refused(other, pack({"type": "command", "k": 0, "u": [0, 0]}))
        reason = refused(other, pack({"type": "hello", "name": "intruder"}))
        assert "commanded by controller 'good'" in reason
        assert "answers sample 5" in refused(good, pack({"type": "command", "k": 5, "u": [0.0, 0.0]}))
        assert "must be 2 numbers" in refused(good, pack({"type": "command", "k": 0, "u": [0.0]}))
        assert "must be 2 numbers" in refused(good, pack({"type": "command", "k": 0, "u": ["a", 1.0]}))
        assert "unknown outputs" in refused(good, pack({"type": "command", "k": 0, "u": {"u_z": 1.0}}))
        # nothing changed: sample 0 is still waiting for its command, which is then taken
        good.send_command(0, {"u_x": 0.5, "u_y": -0.5})
        s1 = good.next_sample(5)
        assert s1.k == 1 and list(good.errors) == []
        st = request(cfg.gateway.endpoints.status, {"type": "status"})["status"]
        assert st["controller"]["name"] == "good" and st["controller"]["refused"] == 4
        other.close()
        good.close()
    finally:
        for p in reversed(procs):
            p.stop()


def test_observers_receive_samples_without_commanding(tmp_path):
    import zmq
    cfg, over = session()
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        procs.append(launch.start_gateway("cnc-virtual", over, "lockstep", None, 2.0))
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(cfg.gateway.endpoints.observe)
        procs.append(launch.start_controller("pid", "cnc-virtual", over, []))
        from hillink.protocol import unpack
        assert sub.poll(10_000)
        msg = unpack(sub.recv())
        assert msg["type"] == "sample" and len(msg["a"]) == 2
        sub.close(0)
    finally:
        for p in reversed(procs):
            p.stop()


def test_swap_virtual_for_real_the_controller_cannot_tell(tmp_path):
    """A socketcan rig whose bus is pointed at the udp_multicast group the virtual CNC runs on
    (the CAN stand-in: the python-can path, frame for frame what SocketCAN carries)."""
    import random
    port = random.Random(f"{os.getpid()}-{time.time_ns()}").randint(20000, 60000)
    standin = can_standin(f"239.78.{port >> 8 & 0xFF}.{port & 0xFF or 1}", port)
    cfg_v, over = session("cnc-virtual", *standin)
    eps = [o for o in over if o.startswith("gateway.")]
    real_over = eps + [o for o in over if o.startswith("transport.") and not o.startswith("transport.carrier")]
    rec = str(tmp_path / "swap.h5")
    procs = []
    try:
        procs.append(launch.start_virtual(cfg_v, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-socketcan", real_over, "lockstep", rec, 1.0)
        procs.append(gw)
        ctl = launch.start_controller("pid", "cnc-socketcan", real_over, ["amplitude_mm=0.3"])
        procs.append(ctl)
        gw.popen.wait(60)
        ctl.popen.wait(20)
    finally:
        for p in reversed(procs):
            p.stop()
    s = records.summary(rec)
    assert s["rig"] == "cnc-socketcan" and s["samples"] == 1000 and s["faults_seen"] == []
    assert s["signals"]["x_mm"]["max"] > 0.2
    assert json.loads(ctl.lines[-1])["samples"] >= 999


def test_status_and_reset_from_the_command_line(tmp_path):
    # realtime on a shared VM: a stall longer than the rig's 10 ms stale limit is rare but real
    # (it happened in a clean-clone run under load); this test is about status and reset, so the
    # encoders get a 200 ms limit and only the watchdog it provokes latches
    cfg, over = session("cnc-virtual", "drivers.x.stale_after_samples=200", "drivers.y.stale_after_samples=200")
    eps = cfg.gateway.endpoints
    procs = []
    hil = [sys.executable, "-m", "hiltools"]
    sets = sum((["--set", o] for o in over), [])
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        procs.append(launch.start_gateway("cnc-virtual", over, "realtime", None, None))
        wait_status(eps, lambda st: st["samples"] > 300, "300 samples")   # no controller: safe, and not a fault
        st = json.loads(subprocess.run(hil + ["status", "--rig", "cnc-virtual", "--json"] + sets,
                                       capture_output=True, text=True, timeout=20).stdout)["status"]
        assert st["mode"] == "realtime" and st["controller"] is None and st["faults"] == []
        ctl = launch.start_controller("pid", "cnc-virtual", over, [])
        procs.append(ctl)
        wait_status(eps, lambda st: connected(st, 300), "the first controller's 300 commands")
        ctl.stop()                                         # SIGTERM: it says bye, no watchdog
        assert wait_status(eps, lambda st: st["controller"] is None, "the bye")["faults"] == []
        ctl2 = launch.start_controller("pid", "cnc-virtual", over, [])
        procs.append(ctl2)
        wait_status(eps, lambda st: connected(st, 300), "the second controller's 300 commands")
        os.kill(ctl2.popen.pid, signal.SIGKILL)            # this one just dies: watchdog
        wait_status(eps, lambda st: "watchdog" in st["faults"], "the watchdog")
        out = subprocess.run(hil + ["status", "--rig", "cnc-virtual"] + sets, capture_output=True, text=True, timeout=20).stdout
        assert "watchdog" in out
        r = subprocess.run(hil + ["reset", "--rig", "cnc-virtual"] + sets, capture_output=True, text=True, timeout=20)
        assert r.returncode == 0 and "cleared: watchdog" in r.stdout
    finally:
        for p in reversed(procs):
            p.stop()


def test_status_without_a_gateway_says_so():
    cfg, over = session()
    r = subprocess.run([sys.executable, "-m", "hiltools", "status", "--rig", "cnc-virtual"]
                       + sum((["--set", o] for o in over), []), capture_output=True, text=True, timeout=20)
    assert r.returncode == 1 and "no gateway answered" in r.stderr


PASTES = ("alumina45", "alumina40", "gypsum25", "gypsum12", "gypsum-run", "alumina60-run")


@pytest.mark.parametrize("paste", PASTES)
def test_fef_force_interlock_holds_the_limit(tmp_path, paste):
    """10 V on the ram from rest, for every paste preset: the interlock trips on the force that
    stopping would reach, retracts the ram until the force is below release_N, then holds it safe;
    the peak force stays within 1.05 x 800 N."""
    out, rec = run_three(tmp_path, "force", rig="fef-virtual", duration=1.0, controller="playback",
                         settings=["signal=constant", "amplitude_V=10.0", "duration_s=1.0"],
                         overrides=(f"devices.fef.paste={paste}",))
    r = records.load(rec)
    F = r["signals"][:, r["signal_names"].index("force_N")]
    assert F.max() <= 1.05 * 800.0, F.max()
    assert "force_limit" in out["faults"]
    trip = [e for e in r["events"] if e["kind"] == "force_limit"][0]["k"]
    i = int(np.argmax(r["k"] == trip))
    u = r["applied"][:, 0]
    assert r["requested"][i, 0] == 10.0 and u[i] == -10.0 and np.all(u[:i][r["k"][:i] > 0] == 10.0)
    retract = np.nonzero(u == -10.0)[0]
    assert retract[0] == i and np.all(np.diff(retract) == 1)         # one retract, from the trip on
    end = retract[-1] + 1
    assert F[end] < 400.0 and np.all(u[end:] == 0.0)                  # below release_N: safe, and held
    assert [e["kind"] for e in r["events"] if e["kind"] == "retract"] == ["retract", "retract"]


@pytest.mark.parametrize("paste", ("gypsum-run", "alumina60-run"))
def test_a_fast_build_to_600_N_then_the_extrusion_speed_does_not_trip(tmp_path, paste):
    from virtual_hw.extruder import PASTES as presets
    ram = presets[paste].bulk_velocity_mm_s(600.0)
    out, rec = run_three(tmp_path, "build", rig="fef-virtual", duration=1.5, controller="force",
                         settings=["target_N=600.0", "kp_V_per_N=0.02", f"ram_mm_s={ram:.6f}"],
                         overrides=(f"devices.fef.paste={paste}",))
    r = records.load(rec)
    F = r["signals"][:, r["signal_names"].index("force_N")]
    t_550 = r["t_s"][np.argmax(F > 550.0)]
    assert 0.1 < t_550 < 0.6 and np.all(r["applied"][:50, 0][r["k"][:50] > 0] == 10.0)   # fast: full ram speed first
    assert out["faults"] == [] and not [e for e in r["events"] if e["kind"] in ("force_limit", "retract")]
    assert abs(np.mean(F[-200:]) - 600.0) < 15.0                       # and then it holds


def test_identify_recovers_paper1_tau_and_K():
    r = subprocess.run([sys.executable, "-m", "hiltools", "identify", "cnc", "--rig", "cnc-virtual", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    for axis, tau, K in (("x", 9.943e-3, 1.882), ("y", 1.044e-2, 1.764)):
        assert res[axis]["tau_s"] == pytest.approx(tau, rel=0.02), res
        assert res[axis]["K"] == pytest.approx(K, rel=0.02), res


def test_devices_bridged_over_zeromq(tmp_path):
    """The same rig with its [transport] on ZeroMQ: virtual node, gateway and controller unchanged."""
    import re

    from gateway.config import rig_path
    text = rig_path("cnc-virtual").read_text()
    text = re.sub(r"^\[transport\]\n.*?bitrate = 1000000[^\n]*\n",
                  f'[transport]\ncarrier = "zmq"\ndown = "ipc://{tmp_path}/down"\nup = "ipc://{tmp_path}/up"\n',
                  text, count=1, flags=re.S | re.M).replace('name = "cnc-virtual"', 'name = "cnc-zmq-test"')
    rigfile = tmp_path / "cnc-zmq.toml"
    rigfile.write_text(text)
    eps = [f'gateway.control="ipc://{tmp_path}/control"', f'gateway.observe="ipc://{tmp_path}/observe"',
           f'gateway.status="ipc://{tmp_path}/status"']
    rig = load_rig(rigfile, eps)
    assert rig.transport.carrier == "zmq"
    rec = str(tmp_path / "zmq.h5")
    procs = []
    try:
        procs.append(launch.start_virtual(rig, str(rigfile), eps))
        gw = launch.start_gateway(str(rigfile), eps, "lockstep", rec, 1.0)
        procs.append(gw)
        procs.append(launch.start_controller("pid", str(rigfile), eps, ["amplitude_mm=0.3"]))
        assert gw.popen.wait(60) == 0
    finally:
        for p in reversed(procs):
            p.stop()
    s = records.summary(rec)
    assert s["samples"] == 1000 and s["faults_seen"] == [] and s["signals"]["x_mm"]["max"] > 0.2


def test_a_rigs_slew_limit_bounds_every_applied_step_through_the_gateway(tmp_path):
    """A rig file with ``[safety.slew_limit] max_V_per_s = 200`` (0.2 V a sample at 1 kHz): a
    playback of 3 V steps passes through the gateway with no applied step above 0.2 V (each one
    ramps over 16 samples: 655 DAC codes an update); the limiting is an event (not a fault), and
    the axes still move."""
    from gateway.config import rig_path
    rigfile = tmp_path / "cnc-slew.toml"
    rigfile.write_text(rig_path("cnc-virtual").read_text() + "\n[safety.slew_limit]\nmax_V_per_s = 200\n")
    summ, rec = run_three(tmp_path, "slew", rig=str(rigfile), controller="playback",
                          settings=["signal=steps", "amplitude_V=3.0", "duration_s=1.0"])
    r = records.load(rec)
    steps = np.abs(np.diff(r["applied"], axis=0))
    assert steps.max() <= 0.2 + 1e-9, steps.max()
    req = r["requested"]
    both = np.isfinite(req[1:]) & np.isfinite(req[:-1])           # (commands in both samples)
    assert np.abs(np.diff(req, axis=0))[both].max() > 2.9          # the steps asked for more
    assert "slew_limited" in [e["kind"] for e in r["events"]] and summ["faults"] == []
    x = r["signals"][:, r["signal_names"].index("x_mm")]
    assert x.max() - x.min() > 0.05, (x.min(), x.max())


def test_a_lost_answer_reaches_the_controller_with_its_age(tmp_path):
    """The virtual CNC loses its answers to SYNC 50 and 51 (fault injection): lockstep gives up on
    them after lockstep_timeout_s, sends the last values with ``age`` 1 and 2, and goes on."""
    cfg, over = session("cnc-virtual", "devices.faults.lost_answers=[50, 51]", "gateway.lockstep_timeout_s=0.05")
    rec = str(tmp_path / "lost.h5")
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "lockstep", rec, 0.1)
        procs.append(gw)
        link = GatewayClient(cfg.gateway.endpoints.control, "probe")
        link.connect(10)
        seen = {}
        while True:
            s = link.next_sample(5)
            if s is None:
                break
            seen[s.k] = (s.age("x_mm"), s.age("y_mm_s"), s["x_mm"], s.ages)
            link.send_command(s.k, {"u_x": 1.0, "u_y": 0.0})        # x moves, so a stale value shows
        link.close()
        gw.popen.wait(30)
    finally:
        for p in reversed(procs):
            p.stop()
    assert sorted(seen) == list(range(100))
    assert [seen[k][:2] for k in (49, 50, 51, 52)] == [(0, 0), (1, 1), (2, 2), (0, 0)]
    assert seen[50][2] == seen[51][2] == seen[49][2] and seen[52][2] > seen[49][2]
    fresh = [k for k in seen if k not in (50, 51)]
    # every other sample: the encoders fresh; the dynamometer (no milling: absent) never answered
    assert all(seen[k][0] == 0 for k in fresh)
    r = records.load(rec)
    assert seen[10][3] is not None and seen[10][3][r["signal_names"].index("forces_x_N")] is None
    assert list(np.nonzero(r["late_inputs"])[0]) == [50, 51]            # the record says so too
    assert not [e for e in r["events"] if e["latched"]]                # two lost answers trip nothing


def test_device_killed_and_restarted_mid_move_resumes_bumplessly(tmp_path):
    """The virtual CNC is SIGKILLed while the PID tracks a sine: stale_sensor holds the outputs
    safe; the restarted plant comes back at 0 mm (an input_jump); after `hil reset` the outputs
    ramp from 0 V at no more than the slew limit, and the controller was told `resumed`."""
    cfg, over = session("cnc-virtual", "gateway.lockstep_timeout_s=0.01")
    rec = str(tmp_path / "resume.h5")
    eps = cfg.gateway.endpoints
    procs = []

    try:
        dev = launch.start_virtual(cfg, "cnc-virtual", over)
        procs.append(dev)
        gw = launch.start_gateway("cnc-virtual", over, "lockstep", rec, None)
        procs.append(gw)
        ctl = launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.5", "frequency_hz=2.0"], idle_exit_s=20)
        procs.append(ctl)
        # killed away from 0 mm (where the restarted plant comes back): a lockstep loop runs
        # several times real time, so "after 300 samples" alone could land on a zero crossing
        wait_status(eps, lambda st: st["samples"] > 300 and abs(st["drivers"]["inputs"]["x"]["position_mm"]) > 0.35,
                    "300 samples, x beyond 0.35 mm")
        os.kill(dev.popen.pid, signal.SIGKILL)
        dev.popen.wait(5)
        wait_status(eps, lambda st: any(f.startswith("stale_sensor") for f in st["faults"]), "stale_sensor")
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))           # the plant restarts at 0 mm
        wait_status(eps, lambda st: st["drivers"]["inputs"]["x"]["age_samples"] == 0
                    and "x" in st["safety"]["untrusted_inputs"], "the restarted device, its jump seen")
        time.sleep(0.3)
        res = request(eps.status, {"type": "reset"})
        assert {"stale_sensor:x", "stale_sensor:y"} <= set(res["result"]["cleared"]), res["result"]
        k_reset = res["status"]["sample"]
        wait_status(eps, lambda st: st["sample"] > k_reset + 500, "500 samples after the reset (the ramp)")
        gw.popen.send_signal(signal.SIGTERM)
        gw.popen.wait(10)
        ctl.popen.wait(30)
        time.sleep(0.1)
    finally:
        for p in reversed(procs):
            p.stop()
    summary = ctl.last_json()
    assert summary["resumes"] == 1, summary
    r = records.load(rec)
    kinds = [e["kind"] for e in r["events"]]
    assert "input_jump" in kinds
    k_reset = [e for e in r["events"] if e["kind"] == "reset"][0]["k"]
    after = r["k"] > k_reset
    u = r["applied"][after]
    req = r["requested"][after]
    before = r["applied"][r["k"] == k_reset][0]
    assert np.all(before == 0.0)                               # held safe up to the reset
    step = 500.0 * T + 1e-9                                     # the rig's resume_slew_V_per_s
    meets = np.all(np.abs(u - req) < 1e-9, axis=1)
    assert meets.any(), "the outputs never met the controller's request after the reset"
    met = int(np.argmax(meets))                                 # first sample that meets the request
    assert met >= 1                                             # the request was more than one step away: a ramp
    ramp = np.vstack([before, u[:met + 1]])
    assert np.all(np.abs(np.diff(ramp, axis=0)) <= step), np.abs(np.diff(ramp, axis=0)).max()


def need_fifo() -> None:
    """Skip unless this user may set SCHED_FIFO (root or CAP_SYS_NICE): the lab's realtime setting."""
    fifo = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))"],
                          capture_output=True, text=True)
    if fifo.returncode != 0:
        pytest.skip(f"SCHED_FIFO is not permitted here: {fifo.stderr.strip().splitlines()[-1:]}")


def lab_priorities(procs: dict) -> None:
    """The lab's realtime setting (``hil bench resume --rt-priority 10 --pin``): the gateway on a CPU
    of its own, the node and the controller on another, all SCHED_FIFO, the node one above."""
    launch.pin_processes(procs, launch.placement(True))
    got = launch.prioritise(procs, 10, {"device": 1})
    assert not [v for v in got.values() if v.startswith("not set")], got


def test_restart_and_reset_cycles_in_realtime_beside_a_busy_process_on_each_core():
    """`hil bench resume`: the virtual CNC killed mid-move, restarted and reset twice, in realtime
    beside a process spinning on each core (the lab's setting: the three at SCHED_FIFO, the gateway
    on a CPU of its own). In the 200 samples after each reset no applied step exceeds 0.6 V, and
    nothing latches but the stale_sensor the kill causes. (The issue measured 3.3-20 V steps and
    speed/force faults; the first runs of this bench, with no load: 4.97-11.6 V.)"""
    need_fifo()
    cycles = 2
    p = subprocess.run([sys.executable, "-m", "hiltools", "bench", "resume", "--cycles", str(cycles), "--busy",
                        str(len(os.sched_getaffinity(0))), "--rt-priority", "10", "--pin", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert p.stdout.strip(), p.stderr[-2000:]
    res = json.loads(p.stdout)
    assert len(res["cycles"]) == cycles, res
    assert res["max_step_V"] <= 0.6 and not res["spurious_faults"], res
    assert res["samples"] == res["recorded_rows"]
    assert p.returncode == 0 and res["ok"]


def second_gateway(overrides: list[str]) -> subprocess.CompletedProcess:
    """``hil gateway --rig cnc-virtual --mode realtime`` with ``overrides``, beside a running one."""
    return subprocess.run([sys.executable, "-m", "hiltools", "gateway", "--rig", "cnc-virtual", "--mode", "realtime",
                           *sum((["--set", o] for o in overrides), [])], capture_output=True, text=True, timeout=60)


def test_a_second_gateway_on_a_rig_is_refused_and_the_first_keeps_serving(tmp_path):
    cfg, over = session("cnc-virtual")
    eps = cfg.gateway.endpoints
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "realtime", None, None)
        procs.append(gw)
        second = second_gateway(over)
        assert second.returncode == 2, second
        assert f"PID {gw.popen.pid}" in second.stderr and eps.control in second.stderr and "Traceback" not in second.stderr
        st = request(eps.status, {"type": "status"})["status"]            # the first still answers
        assert st["rig"] == "cnc-virtual" and st["samples"] > 0
        gw.popen.send_signal(signal.SIGTERM)
        gw.popen.wait(10)
    finally:
        for p in reversed(procs):
            p.stop()
    ipc = [e[len("ipc://"):] for e in (eps.control, eps.observe, eps.status)]
    assert not [p for p in ipc + [ipc[0] + ".lock"] if os.path.exists(p)]   # a clean stop leaves no files


def test_a_second_gateway_on_the_same_bus_with_other_endpoints_is_refused(tmp_path):
    """The lock covers the device bus as well as the endpoints: a second gateway given its own
    endpoints but the first one's shared-memory segment is refused (exit 2, the first one's PID
    and bus named), and the first keeps serving on its segment."""
    cfg, over = session("cnc-virtual")
    eps = cfg.gateway.endpoints
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "realtime", None, None)
        procs.append(gw)
        other = [o for o in over if not o.startswith("gateway.")]
        other += [f'gateway.{e}="ipc://{tmp_path}/second-{e}"' for e in ("control", "observe", "status")]
        second = second_gateway(other)
        assert second.returncode == 2, second
        assert f"PID {gw.popen.pid}" in second.stderr and "device bus (shm:" in second.stderr, second.stderr
        assert "Traceback" not in second.stderr
        assert os.path.exists(f"/dev/shm/{cfg.transport.name}")                # the first one's segment stands
        st = request(eps.status, {"type": "status"})["status"]
        n = st["samples"]
        assert wait_status(eps, lambda st: st["samples"] > n + 100)["faults"] == []
        gw.popen.send_signal(signal.SIGTERM)
        assert gw.popen.wait(10) == 0
    finally:
        for p in reversed(procs):
            p.stop()


def test_a_dead_gateways_endpoints_are_cleaned_at_start(tmp_path):
    cfg, over = session("cnc-virtual")
    eps = cfg.gateway.endpoints
    gw = launch.start_gateway("cnc-virtual", over, "realtime", None, None)
    os.kill(gw.popen.pid, signal.SIGKILL)
    gw.popen.wait(5)
    assert os.path.exists(eps.control[len("ipc://"):])                 # left behind by the dead one
    dev = launch.start_virtual(cfg, "cnc-virtual", over)
    try:
        gw2 = launch.start_gateway("cnc-virtual", over, "realtime", None, 0.2)     # starts on the same paths
        assert gw2.popen.wait(20) == 0, gw2.errors
    finally:
        dev.stop()
    assert not os.path.exists(eps.control[len("ipc://"):])


def test_oversized_messages_are_dropped_and_the_controller_is_untouched(tmp_path):
    """A 100 MB frame and a hello of 5 million outputs, sent to a realtime gateway's control
    endpoint, are dropped unanswered, and the controller it serves keeps being served with no
    fault. The payloads are built before the realtime session starts: building them beside it
    (~0.5 s of CPU and 100 MB on a 2-core machine) once starved the device node for over 50 ms,
    and the gateway rightly latched stale_sensor:x, y (a fault of the test's load, not of the drop)."""
    import zmq
    big = b"\x00" * (100 * 1024 * 1024)
    many = pack({"type": "hello", "role": "controller", "outputs": ["u_x"] * 5_000_000})
    cfg, over = session("cnc-virtual")
    eps = cfg.gateway.endpoints
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "realtime", None, None)
        procs.append(gw)
        procs.append(launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.0"], idle_exit_s=10))
        st = wait_status(eps, lambda st: st["controller"] and st["controller"]["commands"] > 500)
        before = st["controller"]["commands"]
        ctx = zmq.Context.instance()
        for payload in (big, many):
            s = ctx.socket(zmq.DEALER)
            s.setsockopt(zmq.LINGER, 0)
            s.connect(eps.control)
            s.send(payload, copy=False)                               # (no 100 MB copy beside the loop)
            assert s.poll(500) == 0                                    # no reply, let alone an echo
            s.close(0)
        st = wait_status(eps, lambda st: st["controller"]["commands"] > before + 200, "200 more commands")
        assert st["faults"] == [], st["faults"]                        # the watchdog did not trip
        assert st["controller"]["connected"] and st["controller"]["commands"] > before
        gw.popen.send_signal(signal.SIGTERM)
        gw.popen.wait(10)
    finally:
        for p in reversed(procs):
            p.stop()


def test_a_realtime_session_whose_processes_spin_is_pinned_served_and_answered(tmp_path):
    """transport.wait = "spin" (no process of the loop sleeps): the launcher pins the gateway to
    one CPU and the node and the controller to another, the gateway's loop waits for the
    controller's hello (its imports are not beside the loop), the node attaches and answers (a
    spin longer than its receive's time-out once kept it from ever looking for the segment), and
    the controller takes its lane (said in its result: the result once read the closed link)."""
    cfg, over = session("cnc-virtual", 'transport.wait="spin"')
    rec = str(tmp_path / "spin.h5")
    keep: dict = {}
    gw, ctl = launch.run_session(cfg, "cnc-virtual", over, "realtime", rec, 1.0, "pid", ["amplitude_mm=0.2"], keep=keep)
    summ, c = gw.last_json(), ctl.last_json()
    dev = keep["virtual"].last_json()
    assert summ["carrier"]["wait"] == "spin" and summ["carrier"]["spin_us"] == 100_000.0
    if len(os.sched_getaffinity(0)) >= 2:
        cpus = sorted(os.sched_getaffinity(0))
        assert keep["placement"] == {"gateway": [cpus[0]], "device": [cpus[1]], "controller": [cpus[1]]}
    assert c["lane"] is True and c["samples"] > 500
    assert dev["syncs"] > 0.9 * summ["samples"], dev
    r = records.load(rec)
    connected = [e["k"] for e in r["events"] if e["kind"] == "controller" and "connected" in e["detail"]]
    assert connected and connected[0] <= 1                 # the loop started with the controller there


FLOOD = """
import os, sys, time
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))   # (before ZeroMQ's I/O thread: it inherits it)
if len(sys.argv) > 3:                                          # (and the CPUs it may run on, the same way)
    os.sched_setaffinity(0, {int(c) for c in sys.argv[3].split(",")})
import zmq
from hillink.protocol import pack
s = zmq.Context.instance().socket(zmq.DEALER)
s.setsockopt(zmq.LINGER, 0)
s.setsockopt(zmq.SNDHWM, 0)
s.connect(sys.argv[1])
cmd = pack({"type": "command", "k": 1, "u": [9, 9]})
t0 = time.monotonic()
n, replies, end = 0, 0, t0 + float(sys.argv[2])
while time.monotonic() < end:
    for _ in range(1000):
        s.send(cmd)
    n += 1000
    while s.poll(0):
        s.recv()
        replies += 1
t1 = time.monotonic()
end = t1 + 0.3
while time.monotonic() < end:
    if s.poll(50):
        s.recv()
        replies += 1
print(n, replies, t0, t1)
"""


def test_a_client_flooding_the_control_endpoint_does_not_starve_the_loop(tmp_path):
    """A local process that never said hello sends commands non-stop for 2 s at a realtime gateway
    serving PID (it once froze the loop for 2 s: 2010 skipped slots, no safety check, the DAC held).
    A sample handles at most 8 of a stranger's messages and drops the rest unread, and a stranger
    is answered 16 times a second, so the loop keeps serving: the controller's commands are taken,
    no fault latches, and no gap between served samples during the flood exceeds 5 ms beyond the
    part of it a watcher above the loop's priority on the loop's CPU was kept off it (the host took
    the CPU, not the link: at most 3 such gaps). The rig's settings are the shipped defaults (the
    record's writer a process, the node's spin 50 us at SCHED_FIFO; a writer thread holds the GIL 4-7 ms every
    50 ms: gaps of 5-6 ms with or without a flood); the processes are placed as docs/lab-pc.md
    says (pinned, SCHED_FIFO): at normal priority the node and the controller, spinning with
    ``sched_yield``, hand their CPU to any runnable task for up to a tick (the controller once
    missed 100 samples in a row: the watchdog then rightly latches). The flooder runs SCHED_IDLE,
    off the gateway's CPU (which a lab PC isolates: ``isolcpus``, docs/lab-pc.md)."""
    need_fifo()
    cfg, over = session("cnc-virtual")
    assert cfg.gateway.record_writer == "process" and cfg.transport.spin_us is None   # (300 us; 50 a realtime node)
    eps = cfg.gateway.endpoints
    rec = str(tmp_path / "flood.h5")
    procs, watch = [], None
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "realtime", rec, 8.0, wait_controller_s=30.0)
        procs.append(gw)
        procs.append(launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.2"], idle_exit_s=10))
        lab_priorities(dict(zip(("device", "gateway", "controller"), procs)))
        watch = StallMonitor(60.0, cpus=launch.placement(True)["gateway"])
        os.sched_setscheduler(watch.procs[0][1].pid, os.SCHED_FIFO, os.sched_param(20))
        wait_status(eps, lambda st: connected(st, 500), "the controller connected")
        others = ",".join(str(c) for c in sorted(set(os.sched_getaffinity(0)) - set(launch.placement(True)["gateway"])))
        flood = subprocess.run([sys.executable, "-c", FLOOD, eps.control, "2.0", others], capture_output=True,
                               text=True, timeout=60)
        n_sent, n_replies, t_from, t_to = flood.stdout.split()
        sent, replies = int(n_sent), int(n_replies)
        assert gw.popen.wait(60) == 0, "".join(gw.errors)
        stalls = watch.stop_now()
        time.sleep(0.05)
        st = gw.last_json()                                           # (its summary: the run's counts)
    finally:
        if watch is not None:
            watch.kill()
        for p in reversed(procs):
            p.stop()
    assert sent > 500_000, sent                                       # (1.4-1.6 M measured on the node's core)
    t = st["timing"]
    assert t["ignored_messages"] > 1000 and 1 <= replies <= 16 * 4, (replies, t)    # 16 refusals a second, at most
    r = records.load(rec)
    wall = r["wall_s"]
    gaps_ms = np.diff(wall) * 1e3
    assert gaps_ms.max() < 50.0, gaps_ms.max()
    t = float(r["attrs"]["wall_origin_monotonic_s"]) + wall
    flood = (t[1:] >= float(t_from)) & (t[1:] <= float(t_to))
    assert flood.sum() > 1500, flood.sum()                            # ~2000 samples served in its 2 s
    # the watcher kept off its CPU > 1.5 ms: each stall is from its last wake-up, a sleep before it
    host = [(t0 + 0.0005, g - 0.0005) for t0, g, _ in stalls if g > 0.002]
    long = [(float(t[i]), float(gaps_ms[i])) for i in np.nonzero(flood & (gaps_ms > 5.0))[0]]
    # a gap is the host's only as far as the watcher was kept off the CPU over it: what is left
    # of it is the loop's own, and no more than 5 ms of that
    ours = [(a, g) for a, g in long
            if g - 1e3 * sum(max(0.0, min(a + g / 1e3, t0 + d) - max(a, t0)) for t0, d in host) > 5.0]
    assert not ours, (ours, host[:10])                                # the loop itself: never a gap over 5 ms
    assert len(long) <= 3, (long, host[:10])                          # (and the host's: rare)
    assert not [e for e in r["events"] if e["latched"]], [e for e in r["events"] if e["latched"]]
    # the controller's commands taken: 99-100 % of the samples in this realtime setting (73-77 % in
    # the flood's seconds at normal priority, 45 % beside another job)
    served = np.isfinite(r["requested"][:, 0])
    assert served.mean() > 0.9, served.mean()
    assert len(r["k"]) > 0.9 * (r["k"][-1] + 1)                        # and the samples served


@pytest.fixture
def small_disk(tmp_path):
    """A 6 MB filesystem for a record: a tmpfs where this user may mount one (root), else None
    (the test then limits the gateway's file size instead, as ``ulimit -f`` does)."""
    d = tmp_path / "small"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(d)], capture_output=True)
    if r.returncode != 0:
        yield d, False
        return
    try:
        yield d, True
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_a_record_that_fills_its_disk_stops_cleanly_and_the_gateway_says_so(tmp_path, small_disk, writer):
    """Recording into a 6 MB filesystem until it fills (by either writer): the recorder stops while it can close the
    file (a `recorder` fault: every output safe), the loop runs on to its end, the gateway exits 1
    saying how many samples the record holds, with no crash (it once died of SIGBUS in libhdf5),
    its lock and ipc files removed; the record reads, aligned, and ``hil record summary`` says it
    stopped early (exit 1)."""
    import resource
    d, mounted = small_disk
    rec = str(d / "full.h5")
    limit = None if mounted else 6 * 1024 * 1024

    def limited():                       # (no tmpfs: the file-size limit stands in for the full disk)
        if limit:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    cfg, over = session("cnc-virtual", f'gateway.record_writer="{writer}"')
    eps = cfg.gateway.endpoints
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = subprocess.Popen([sys.executable, "-m", "hiltools", "gateway", "--rig", "cnc-virtual", "--mode", "lockstep",
                               "--json", "--record", rec, "--duration", "20", *sum((["--set", o] for o in over), [])],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=limited)
        procs.append(launch.start_controller("pid", "cnc-virtual", over, ["amplitude_mm=0.2"]))
        out, err = gw.communicate(timeout=180)
    finally:
        for p in reversed(procs):
            p.stop()
    assert gw.returncode == 1, err[-2000:]
    summ = json.loads(out.strip().splitlines()[-1])
    assert "recorder" in summ["faults"] and "disk is nearly full" in summ["recording"]["failed"], summ["recording"]
    r = summ["recording"]
    assert 0 < r["rows"] < r["served"] == summ["samples"] == 20_000
    latched = [e for e in summ["recent_events"] if e["kind"] == "recorder"]
    assert latched and latched[0]["latched"]
    ipc = [e[len("ipc://"):] for e in (eps.control, eps.observe, eps.status)]
    assert not [p for p in ipc + [ipc[0] + ".lock"] if os.path.exists(p)]
    rd = records.load(rec)
    assert len(rd["k"]) == r["rows"] and np.array_equal(rd["k"], np.arange(r["rows"]))
    assert len(rd["applied"]) == len(rd["wall_s"]) == len(rd["trace"]) == r["rows"]
    assert all(e["kind"] for e in rd["events"])
    s = subprocess.run([sys.executable, "-m", "hiltools", "record", "summary", rec], capture_output=True, text=True,
                       timeout=60)
    assert s.returncode == 1 and "recording stopped early" in s.stderr, s
