"""The record's writer process: ``python -m gateway.record_writer FD``, started by the gateway's
:class:`gateway.recorder.Recorder`. It maps the ring in the memfd ``FD``, reads the record's
layout as one JSON line on stdin, makes the file and says ``READY`` (or ``ERROR why``) on stdout,
then writes what is new every ``flush_s`` seconds until its stdin ends, writes the last rows and
closes the file whole. The gateway says ``FINISH`` before it closes the pipe; an end without it
(the gateway killed, or crashed) is marked in the file (``ended``: ``hil record summary`` says so).

It is a process of its own so that its h5py calls never hold the gateway loop's GIL. It ignores
SIGINT and SIGTERM (a terminal's Ctrl-C, a service manager stopping the group): the gateway's
stop ends it, after the last row."""
from __future__ import annotations

import json
import logging
import os
import select
import signal
import sys

from gateway.clock import usable_cpus
from hilconf.shm import runs_realtime
from gateway.recorder import RecordFile, Ring


def off_the_loop(loop_cpus) -> dict:
    """Leave the loop's CPUs and its priority: a writer started by a gateway already SCHED_FIFO or
    pinned (``chrt``, ``taskset``, a systemd unit's ``CPUSchedulingPolicy``/``CPUAffinity``) inherits
    both, and its h5py bursts would then run on the loop's CPU, unpreempted. Every thread of the
    process (numpy's pool is started by the imports) goes to SCHED_OTHER, and to the CPUs it may use
    less ``loop_cpus`` (else the usable CPUs less them: online, not isolated; kept where the system
    allows none). Never raises: the record matters more than where it is written. Returns what it did."""
    got: dict = {}
    tids = [int(t) for t in os.listdir("/proc/self/task")]
    try:
        if runs_realtime():
            for t in tids:
                os.sched_setscheduler(t, os.SCHED_OTHER, os.sched_param(0))
            got["policy"] = "SCHED_OTHER"
    except OSError as exc:
        got["policy_error"] = str(exc)
    avoid = set(loop_cpus)
    if avoid:
        for allowed in (os.sched_getaffinity(0), usable_cpus()):
            want = allowed - avoid
            try:
                if want:
                    for t in tids:
                        os.sched_setaffinity(t, want)
                    got["cpus"] = sorted(want)
                    break
            except OSError as exc:         # (a cpuset that does not have them)
                got["cpus_error"] = str(exc)
    return got


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    out = sys.stdout
    try:
        fd = int(argv[0])
        spec = json.loads(sys.stdin.buffer.readline())
        ring = Ring(len(spec["signal_names"]), len(spec["output_names"]), spec["capacity"], fd, fresh=False)
        if ring.size != spec["size"]:
            raise RuntimeError(f"the ring's layout differs from the gateway's ({ring.size} against {spec['size']} bytes)")
        os.close(fd)
        moved = off_the_loop(spec.get("loop_cpus", ()))
        if moved:
            (logging.warning if any(k.endswith("_error") for k in moved) else logging.info)(
                "the record's writer keeps off the loop: %s", moved)
        rf = RecordFile(ring, spec["path"], spec["signal_names"], spec["signal_units"], spec["output_names"],
                        spec["attrs"], spec["reserve_bytes"], spec["fault_bits"],
                        spec.get("rotate_rows", 0), spec.get("rotate_bytes", 0))
    except Exception as exc:  # said to the gateway, which raises it as the record's error
        out.write(f"ERROR {type(exc).__name__}: {exc}"[:1000].replace("\n", " ") + "\n")
        out.flush()
        return 1
    out.write("READY\n")
    out.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)      # (nothing reads the pipe from here on)
    os.dup2(devnull, 1)
    os.close(devnull)
    stdin = sys.stdin.buffer.fileno()
    flush_s = float(spec["flush_s"])
    said = b""
    while True:
        ready, _, _ = select.select([stdin], [], [], flush_s)
        if ready:
            data = os.read(stdin, 4096)
            if not data:                            # its end: the gateway is done, or gone
                break
            said = (said + data)[-64:]
        rf.write_new()
    rf.close(None if b"FINISH" in said else "the gateway ended without closing the record (killed, or it crashed)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
