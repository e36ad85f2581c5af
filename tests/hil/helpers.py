"""What the HIL tests share: the three processes of a run (:func:`run_three`, on a private bus and
endpoints: :func:`session`) and a minimal lockstep bus master for tests of the virtual devices as
separate processes."""
from __future__ import annotations

import subprocess
import sys
import time

from drivers.transport import open_transport
from gateway.config import load_rig
from hillink.protocol import wait_status
from hiltools import launch


def session(rig="cnc-virtual", *overrides):
    """The rig's config and the --set values of a private bus and endpoints for one test."""
    return launch.load_private(rig, list(overrides), "test")


def run_three(tmp_path, name, rig="cnc-virtual", mode="lockstep", duration=1.0, controller="pid", settings=(),
              overrides=(), virtual_rig=None, controller_extra=None):
    """The virtual rig, the gateway (``mode``, ``duration`` s, recording ``tmp_path/name.h5``) and
    ``controller`` with ``settings``, each its own process; -> (the gateway's JSON, the record)."""
    cfg, over = session(rig, *overrides)
    rec = str(tmp_path / f"{name}.h5")
    procs = []
    try:
        vcfg = load_rig(virtual_rig or rig, over) if virtual_rig else cfg
        procs.append(launch.start_virtual(vcfg, virtual_rig or rig, over))
        gw = launch.start_gateway(rig, over, mode, rec, duration)
        procs.append(gw)
        procs.append(launch.start_controller(controller, rig, over, list(settings), extra=controller_extra))
        gw.popen.wait(timeout=120)
        time.sleep(0.05)
        out = gw.last_json()
    finally:
        for p in reversed(procs):
            p.stop()
    return out, rec


def start_virtual(machine: str, rig: str, bus: list[str], *overrides: str) -> subprocess.Popen:
    """``hil virtual MACHINE --rig RIG`` on a private bus (``bus``: the --set values that make it
    private, see the ``private_bus`` fixture); returns once it is READY."""
    cmd = [sys.executable, "-m", "hiltools", "virtual", machine, "--rig", rig, "--idle-exit", "5"]
    for o in bus:
        cmd += ["--set", o]
    for o in overrides:
        cmd += ["--set", o]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if not line.startswith("READY"):
        p.kill()
        raise RuntimeError(f"virtual {machine} did not start: {line!r} {p.stderr.read()}")
    return p


class LockstepMaster:
    """SYNC(k), wait until every awaited input driver has a frame of sample k, then commands."""

    def __init__(self, rig_cfg, drivers, awaited: list[str], timeout_s: float = 5.0):
        self.bus = open_transport(rig_cfg.transport)
        self.ds = drivers
        self.awaited = [drivers.inputs[n] for n in awaited]
        self.timeout_s = timeout_s
        self.k = 0

    def sample(self, volts: dict) -> None:
        k = self.k
        sid, data = self.ds.sync_frame(k)
        self.bus.send(sid, data)
        deadline = time.monotonic() + self.timeout_s
        resend = time.monotonic() + 0.2
        while any(d.last_k != k for d in self.awaited):
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"no answer to SYNC({k}) within {self.timeout_s} s")
            f = self.bus.recv(0.02)
            if f is not None:
                self.ds.dispatcher.dispatch(f, k)
            elif k == 0 and now > resend:          # the node may not have joined yet
                self.bus.send(sid, data)
                resend = now + 0.2
        self.ds.dispatcher.poll(self.bus, k)
        for fid, payload in self.ds.command_frames(volts):
            self.bus.send(fid, payload)
        self.k += 1

    def close(self):
        self.bus.close()


def check_golden(suite, results: dict) -> None:
    """Compare each case's figures (``results``: case -> the run's metrics) with ``suite``'s golden
    file (``experiments/golden/<suite>.json``), by the file's tolerances: the comparison ``hil
    regress`` makes. The files are derived from measured spread by ``hil build golden``, not
    written from one run."""
    path = suite.golden_path()
    assert path.exists(), f"no golden file {path}: derive it with hil build golden --suite {suite.name}"
    want = suite.golden()
    bad = [f"{c} {f.describe()}" for c, m in results.items() for f in suite.compare(c, m, want.get(c)) if f.ok is False]
    assert not bad, "\n".join(bad)


def status_until(eps, pred, what: str, timeout_s: float = 30.0) -> dict:
    """The running gateway's status once ``pred(status)`` holds (asked every 50 ms, for at most
    ``timeout_s``); fails naming ``what`` and what the gateway last said."""
    st, _ = wait_status(eps.status, pred, timeout_s, 0.05, 10.0)
    assert st is not None and pred(st), (f"the gateway never showed {what}: "
                                         f"{st and {k: st.get(k) for k in ('state', 'faults', 'bus')}}")
    return st

