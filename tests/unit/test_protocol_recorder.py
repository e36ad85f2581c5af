import json
import math
import os
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from gateway.recorder import Recorder
from gateway.safety import FAULT_BITS
from hillink.protocol import PROTOCOL_VERSION, ProtocolError, endpoints_from_table, pack, rig_endpoints, unpack
from hiltools import records


def test_envelope_round_trip():
    msg = unpack(pack({"type": "command", "k": 3, "u": [1.0, 2.0]}))
    assert msg == {"type": "command", "k": 3, "u": [1.0, 2.0], "v": PROTOCOL_VERSION}


@pytest.mark.parametrize("data,words", [
    (b"\xc1garbage", "not msgpack"),
    (msgpack.packb([1, 2]), "expected a map"),
    (msgpack.packb({"v": 99, "type": "hello"}), "version 99"),
    (msgpack.packb({"v": PROTOCOL_VERSION, "type": "launch"}), "unknown"),
])
def test_bad_envelopes_are_refused_with_a_reason(data, words):
    with pytest.raises(ProtocolError) as e:
        unpack(data)
    assert words in e.value.reason


def test_endpoints_default_to_ipc_and_never_all_interfaces(tmp_path):
    eps = endpoints_from_table("cnc-virtual", {})
    assert all(e.startswith("ipc://") for e in (eps.control, eps.observe, eps.status))
    key = "8L>[i36UCMlFY^!y]GUm71/qX}N(Bf[fJilQp%U@"
    eps = endpoints_from_table("r", {"tcp_port": 5600, "curve_public_key": key})
    assert eps.control == "tcp://127.0.0.1:5600" and eps.curve.server_public_key == key
    with pytest.raises(ValueError, match="curve_public_key"):              # TCP only with CURVE
        endpoints_from_table("r", {"tcp_port": 5600})
    with pytest.raises(ValueError, match="not a CURVE public key"):
        endpoints_from_table("r", {"tcp_port": 5600, "curve_public_key": "short"})
    with pytest.raises(ValueError, match="all interfaces"):
        endpoints_from_table("r", {"control": "tcp://*:5555"})
    assert rig_endpoints("cnc-virtual", ['gateway.control="ipc:///tmp/x"']).control == "ipc:///tmp/x"
    with pytest.raises(ValueError, match="cnc-virtual"):
        rig_endpoints("cnc-virtul")


def test_recorder_writes_every_row_and_event(tmp_path):
    path = tmp_path / "r.h5"
    rec = Recorder(path, ["x_mm", "x_mm_s"], ["mm", "mm/s"], ["u_x"], {"rig": {"rig": {"name": "t"}}, "mode": "lockstep",
                                                                        "sample_period_s": 1e-3})
    for k in range(3000):
        rec.append(k, k * 1e-3, [k * 0.1, 1.0], [0.5] if k % 7 else [math.nan], [0.5], 0, 0, k % 7 == 0,
                   k * 1e-3, 1.0, 20.0, 0)
        if k == 1234:
            rec.event(k, "watchdog", "no command for 10 samples", True)
    rec.close()
    r = records.load(path)
    assert list(r["k"]) == list(range(3000))
    assert np.allclose(r["signals"][:, 0], np.arange(3000) * 0.1)
    assert r["events"] == [{"k": 1234, "kind": "watchdog", "detail": "no command for 10 samples", "latched": True}]
    s = records.summary(path)
    assert s["samples"] == 3000 and s["missed_commands"] == len(range(0, 3000, 7)) and s["mode"] == "lockstep"
    assert s["signals"]["x_mm"]["max"] == pytest.approx(299.9)
    assert s["integrity"] == [] and rec.status()["unrecorded"] == 0       # closed whole: nothing wrong


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_recorder_ring_keeps_up_with_a_fast_loop(tmp_path, writer):
    """A loop that outruns the writer by a whole ring: rows are lost and counted, and every row in
    the file is whole (its sample number, signal and output all of one append), in order, unique."""
    for trial in range(8):                          # the writer's copy racing the loop: several tries
        path = tmp_path / f"f{trial}.h5"
        rec = Recorder(path, ["a"], [""], ["u"], {}, capacity=256, flush_s=0.002, writer=writer)
        for k in range(20000):
            rec.append(k, k * 1e-3, [float(k)], [float(-k)], [0.5 * k], 0, 0, 0, 0.0, 0.0, 0.0, 0)
        rec.close()
        s = records.summary(path)
        r = records.load(path)
        assert s["samples"] + rec.lost == 20000       # anything lost is counted, never silently
        assert np.all(np.diff(r["k"]) > 0) and r["k"][-1] == 19999, trial
        assert np.array_equal(r["signals"][:, 0], r["k"]) and np.array_equal(r["requested"][:, 0], -r["k"])
        assert np.array_equal(r["applied"][:, 0], 0.5 * r["k"]) and np.allclose(r["t_s"], r["k"] * 1e-3)


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_the_record_names_a_labs_fault_kinds_whoever_writes_it(tmp_path, monkeypatch, writer):
    """A lab's interlock (an entry point loaded in the gateway's process) has its own bit: the
    record's ``fault_bits`` name it also when a writer process, which never loads the lab's
    entry points, makes the file (it did not: a record of such a fault could not say what it was)."""
    monkeypatch.setitem(FAULT_BITS, "lab_band", 1 << 12)
    path = tmp_path / "bits.h5"
    rec = Recorder(path, ["a"], [""], ["u"], {}, writer=writer)
    rec.append(0, 0.0, [0.0], [0.0], [0.0], 1 << 12, 0, 0, 0.0, 0.0, 0.0, 0)
    rec.close()
    r = records.load(path)
    assert r["fault_bits"]["lab_band"] == 1 << 12 and r["fault_bits"]["watchdog"] == FAULT_BITS["watchdog"]


def test_the_writer_process_leaves_the_loops_cpu_and_priority(tmp_path):
    """A gateway started SCHED_FIFO and pinned (``chrt``, ``taskset``, a systemd unit) hands both to
    its children: the writer process goes back to SCHED_OTHER and off the loop's CPUs, so its h5py
    bursts never run on the loop's CPU above it. Also: ``hil bench soak`` finds the writer among the gateway's children (its memory is read)."""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("needs two CPUs")
    script = f"""
import os, json
from gateway.recorder import Recorder
from hiltools.soak import writer_pid
rec = Recorder({str(tmp_path / "w.h5")!r}, ["a"], [""], ["u"], {{}}, writer="process", loop_cpus=(0,))
pid = int(rec.status()["writer"].split()[1])
import time; time.sleep(0.3)
tids = [int(t) for t in os.listdir(f"/proc/{{pid}}/task")]
print(json.dumps({{"found": writer_pid(os.getpid()) == pid, "threads": len(tids),
                  "policy": sorted({{os.sched_getscheduler(t) for t in tids}}),
                  "cpus": sorted(set().union(*(os.sched_getaffinity(t) for t in tids))),
                  "mine": sorted(os.sched_getaffinity(0))}}))
rec.close()
"""
    cmd = ["taskset", "-c", "0", sys.executable, "-c", script]
    fifo = subprocess.run(["chrt", "-f", "1", "true"], capture_output=True).returncode == 0
    r = subprocess.run((["chrt", "-f", "1"] if fifo else []) + cmd, capture_output=True, text=True, timeout=60,
                       cwd=str(Path(__file__).resolve().parents[2]))
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["mine"] == [0] and got["found"]
    assert 0 not in got["cpus"] and got["cpus"], got          # off the loop's CPU, though it was born on it
    assert got["policy"] == [os.SCHED_OTHER], got             # every thread of it
    if not fifo:
        pytest.skip("SCHED_FIFO not permitted here: the policy half ran at normal priority only")


def test_plot_writes_a_png(tmp_path):
    path = tmp_path / "p.h5"
    rec = Recorder(path, ["x_mm", "x_mm_s"], ["mm", "mm/s"], ["u_x"], {"rig": json.dumps({"rig": {"name": "t"}})})
    for k in range(500):
        rec.append(k, k * 1e-3, [math.sin(k / 50), 0.0], [1.0], [1.0], 0, 0, 0, 0.0, 0.0, 0.0, 0)
    rec.event(200, "speed_limit", "test", True)
    rec.close()
    out = records.plot(path, tmp_path / "p.png")
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _anonymous_MB() -> float:
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            if line.startswith("Anonymous:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no Anonymous line in /proc/self/smaps_rollup")


def test_recorder_memory_is_bounded_whatever_the_run_length(tmp_path):
    """Rows written in the writer's 50-row blocks, as at 1 kHz with a 50 ms flush: after the first
    minute's rows the process's anonymous memory stays flat (h5py's default 1 MiB chunk cache with
    4096-row chunks grew ~2.5 MB over these 160 s of' rows and ~4 MB a minute in a gateway)."""
    rec = Recorder(tmp_path / "long.h5", [f"s{i}" for i in range(7)], ["mm"] * 7, ["u_x", "u_y"], {}, flush_s=1e6,
                   writer="thread")
    sig, u = [0.1] * 7, [0.0, 0.0]
    start = None
    try:
        for k in range(200_000):
            rec.append(k, k * 1e-3, sig, u, u, 0, 0, 0, 0.0, 1.0, 1.0, 0, 0, (1.0, 2.0))
            if k % 50 == 49:
                rec._write_new()                 # (the writer thread's step, in this thread: no timing)
            if k == 40_000:
                start = _anonymous_MB()
        growth = _anonymous_MB() - start
    finally:
        rec.close()
    assert rec.written == 200_000 and rec.lost == 0
    assert growth < 1.0, f"the recorder's memory grew {growth:.2f} MB over 160 000 rows after warm-up"


def test_wait_status_without_a_gateway_gives_up_at_its_time_out(tmp_path):
    import time

    from hillink.protocol import wait_status
    t0 = time.monotonic()
    st, ok = wait_status(f"ipc://{tmp_path}/nobody", lambda st: True, timeout_s=0.3, every_s=0.05, ask_timeout_s=0.1)
    assert (st, ok) == (None, False) and 0.3 <= time.monotonic() - t0 < 2.0


FULL_DISK = """
import resource, signal, sys, json
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)        # a write past the limit fails (EFBIG), as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))
from gateway.recorder import Recorder
rec = Recorder(sys.argv[1], [f"s{i}" for i in range(7)], ["mm"] * 7, ["u_x", "u_y"], {}, flush_s=1e6,
               reserve_bytes=150_000, writer="thread")
sig, u = [0.1] * 7, [0.5, -0.5]
for k in range(20_000):
    rec.append(k, k * 1e-3, sig, u, u, 0, 0, 0, k * 1e-3, 1.0, 1.0, 0, 0, (1.0, 2.0))
    if k % 100 == 0:
        rec.event(k, "controller", f"event at {k}", False)
    if k % 50 == 49:
        rec._write_new()                                 # (the writer thread's step, in this thread)
rec.close()
print(json.dumps(rec.status()))
"""


def test_a_full_disk_stops_recording_cleanly_with_an_aligned_readable_record(tmp_path):
    """Recording until the file cannot grow (a size-limited file: RLIMIT_FSIZE, as a full disk;
    the gateway's test fills a real tmpfs): the writer stops while it can still close the file (its
    reserve: libhdf5 crashed the process at exit over a file whose writes had failed), says why,
    every dataset holds the same rows and the events all those written (a dataset was resized
    before it was written and events dropped before they were: one failed write misaligned them),
    the file reads, and ``hil record summary`` says what is wrong with exit 1."""
    import subprocess
    import sys
    path = tmp_path / "full.h5"
    r = subprocess.run([sys.executable, "-c", FULL_DISK, str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout.strip().splitlines()[-1])
    assert st["failed"] and 0 < st["rows"] < 20_000 and st["served"] == 20_000 and st["unrecorded"] == 20_000 - st["rows"]
    rec = records.load(path)
    assert len(rec["k"]) == st["rows"] and np.array_equal(rec["k"], np.arange(st["rows"]))   # aligned, no zero rows
    assert len(rec["applied"]) == len(rec["wall_s"]) == len(rec["trace"]) == st["rows"]
    assert [e["k"] for e in rec["events"]] == list(range(0, 100 * len(rec["events"]), 100))   # none lost between
    assert all(e["kind"] == "controller" for e in rec["events"])
    problems = records.integrity(path)
    assert problems and "recording stopped early: the record's disk is nearly full" in problems[0], problems
    assert len(problems) == 1, problems
    out = subprocess.run([sys.executable, "-m", "hiltools", "record", "summary", str(path)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 1 and "recording stopped early" in out.stderr, out


KILLED_WRITER_PARENT = """
import os, signal, sys, time
from gateway.recorder import Recorder
rec = Recorder(sys.argv[1], ["a"], [""], ["u"], {}, flush_s=0.01)
for k in range(3000):
    rec.append(k, k * 1e-3, [float(k)], [0.0], [0.0], 0, 0, 0, 0.0, 0.0, 0.0, 0)
rec.event(2999, "controller", "the last event", False)
print(rec.status()["writer"].split()[1], flush=True)
os.kill(os.getpid(), signal.SIGKILL)                # a gateway killed: its writer closes the file
"""


def test_the_writer_process_closes_the_record_whole_when_the_gateway_is_killed(tmp_path):
    """The writer is a process of its own (its h5py calls never hold the loop's GIL); a gateway
    SIGKILLed with rows in the ring leaves a file its writer closed, every row and event in it,
    marked whole (``closed_rows``), and the writer gone."""
    import subprocess
    import sys
    import time
    path = tmp_path / "killed.h5"
    r = subprocess.run([sys.executable, "-c", KILLED_WRITER_PARENT, str(path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == -9, r.stderr
    writer = int(r.stdout.split()[0])

    def alive() -> bool:               # (a zombie no one reaped yet has ended)
        try:
            with open(f"/proc/{writer}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False
    t0 = time.monotonic()
    while alive() and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    assert not alive(), "the writer outlived its gateway"
    rec = records.load(path)
    assert list(rec["k"]) == list(range(3000)) and rec["events"][-1]["detail"] == "the last event"
    assert rec["attrs"]["closed_rows"] == 3000 == rec["attrs"]["served_rows"]
    # whole, and honest that its gateway did not close it (it said no FINISH)
    assert records.integrity(path) == ["the gateway ended without closing the record (killed, or it crashed): its "
                                       "writer closed it, every row the loop had appended in it"]


def test_a_writer_process_that_dies_is_a_failure_the_loop_sees(tmp_path):
    """The writer killed under a running loop: ``failed`` says so (the service then latches the
    ``recorder`` fault), appending goes on harmlessly, and ``status()`` counts what is unrecorded."""
    import signal
    import time
    rec = Recorder(tmp_path / "w.h5", ["a"], [""], ["u"], {}, flush_s=0.01)
    for k in range(100):
        rec.append(k, k * 1e-3, [float(k)], [0.0], [0.0], 0, 0, 0, 0.0, 0.0, 0.0, 0)
    t0 = time.monotonic()
    while rec.rows < 100 and time.monotonic() - t0 < 30:
        time.sleep(0.01)
    assert rec.failed is None and rec.rows == 100
    os.kill(rec._proc.pid, signal.SIGKILL)
    rec._proc.wait(10)
    assert rec.failed == "the record's writer process ended (exit status -9)"
    for k in range(100, 200):
        rec.append(k, k * 1e-3, [float(k)], [0.0], [0.0], 0, 0, 0, 0.0, 0.0, 0.0, 0)
    rec.event(150, "watchdog", "not recorded", True)
    rec.close()
    st = rec.status()
    assert st["rows"] == 100 and st["served"] == 200 and st["unrecorded"] == 100 and st["failed"] == rec.failed
    assert len(records.load(tmp_path / "w.h5")["k"]) == 100


def test_a_relative_record_path_is_the_callers_and_a_closed_record_is_whole(tmp_path, monkeypatch):
    """The writer process once ran in the repository's folder: a relative path landed there."""
    monkeypatch.chdir(tmp_path)
    rec = Recorder("rel.h5", ["a"], [""], ["u"], {})
    rec.append(0, 0.0, [1.0], [0.0], [0.0], 0, 0, 0, 0.0, 0.0, 0.0, 0)
    rec.close()
    assert rec.status()["path"] == "rel.h5" and rec.failed is None
    assert len(records.load(tmp_path / "rel.h5")["k"]) == 1 and records.integrity(tmp_path / "rel.h5") == []


def test_a_record_that_cannot_be_made_is_refused_with_its_path_and_reason(tmp_path):
    from gateway.recorder import RecordError
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(RecordError, match=r"cannot record to .*a-file/r\.h5: .*(File exists|Not a directory)"):
        Recorder(blocker / "r.h5", ["a"], [""], ["u"], {})
    with pytest.raises(ValueError, match="'process' or 'thread'"):
        Recorder(tmp_path / "r.h5", ["a"], [""], ["u"], {}, writer="fork")


def test_the_resume_bench_counts_a_stale_sensor_that_no_kill_caused_as_spurious(tmp_path):
    """`hil bench resume` grouped its cycles by every stale_sensor latch, so a device that went
    silent on its own after a reset read as one more cycle, not as the spurious fault it is; the
    kills' samples now say which latch is a kill's."""
    from hiltools.resume import measure
    path = tmp_path / "cycles.h5"
    rec = Recorder(path, ["x_mm"], ["mm"], ["u_x"], {}, writer="thread", flush_s=1e6)
    for k in range(1000):
        rec.append(k, k * 1e-3, [0.0], [0.0], [0.0], 0, 0, 0, k * 1e-3, 0.0, 0.0, 0)
    for k, kind, latched in ((150, "stale_sensor", True), (300, "reset", False), (450, "stale_sensor", True),
                             (600, "reset", False)):
        rec.event(k, kind, "x (CNC_ENCODER) silent for 50 samples" if latched else "cleared", latched)
    rec.close()
    m = measure(str(path), 200, [100])
    assert [c["kill_k"] for c in m["cycles"]] == [150] and m["cycles"][0]["resets_k"] == [300, 600]
    assert [(e["k"], e["kind"]) for e in m["spurious"]] == [(450, "stale_sensor")]
    assert [c["kill_k"] for c in measure(str(path), 200)["cycles"]] == [150, 450]      # (without the kills' samples)


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_a_rotating_record_is_parts_each_whole_and_readable_that_together_hold_every_row(tmp_path, writer):
    """Rotation by rows (the gateway's ``record_rotate_s``): ``run-0000.h5``, ``run-0001.h5``, ...
    each laid out whole (names, units, attributes, its integrity marks: ``hil record summary``
    finds nothing wrong in any), linked by ``next_part``/``previous_part``, sorting by name, and
    together every row served and every event, once."""
    path = tmp_path / "run.h5"
    rec = Recorder(path, ["x_mm"], ["mm"], ["u_x"], {"mode": "realtime", "sample_period_s": 1e-3}, flush_s=0.005,
                   writer=writer, rotate_rows=1000)
    for k in range(4500):
        rec.append(k, k * 1e-3, [k * 0.1], [0.5], [0.5], 0, 0, 0, k * 1e-3, 1.0, 20.0, 0)
        if k % 500 == 0:
            rec.event(k, "controller", f"event at {k}", False)
        if k % 100 == 0:
            import time
            time.sleep(0.004)                     # (the loop's pace, roughly: the writer cuts parts as it goes)
    st = rec.status()
    rec.close()
    assert st["part"] >= 1 and st["part_path"].endswith(f"run-{st['part']:04d}.h5") and not path.exists()
    parts = sorted(tmp_path.glob("run-*.h5"))
    assert len(parts) >= 4 and [p.name for p in parts][:2] == ["run-0000.h5", "run-0001.h5"]
    ks, events = [], []
    for i, p in enumerate(parts):
        assert records.integrity(p) == [], (p, records.integrity(p))
        r = records.load(p)
        assert r["signal_names"] == ["x_mm"] and r["attrs"]["mode"] == "realtime" and r["attrs"]["part"] == i
        if i + 1 < len(parts):
            assert r["attrs"]["next_part"] == parts[i + 1].name and len(r["k"]) >= 1000
        if i:
            assert r["attrs"]["previous_part"] == parts[i - 1].name
        ks.append(r["k"])
        events += [e["k"] for e in r["events"]]
    assert np.array_equal(np.concatenate(ks), np.arange(4500))
    assert events == list(range(0, 4500, 500)) and rec.status()["rows"] == 4500


def test_the_parts_of_a_record_are_its_chain_not_an_older_runs_leftovers(tmp_path):
    """A rotating record reusing a name: the new run's parts are found along ``next_part`` from
    part 0, not by the name's pattern (an older, longer run's part 2 is left on disk)."""
    for n_rows in (3500, 1500):                              # the longer run first, then a shorter one
        rec = Recorder(tmp_path / "run.h5", ["a"], [""], ["u"], {}, writer="thread", flush_s=1e6, rotate_rows=1000)
        for k in range(n_rows):
            rec.append(k, k * 1e-3, [float(n_rows)], [0.0], [0.0], 0, 0, 0, 0.0, 0.0, 0.0, 0)
            if k % 100 == 99:
                rec._write_new()
        rec.close()
    assert (tmp_path / "run-0003.h5").exists()               # the first run's
    got = records.parts(tmp_path / "run.h5")
    assert [p.name for p in got] == ["run-0000.h5", "run-0001.h5"]
    r = records.load_parts(tmp_path / "run.h5")
    assert r["parts"] == 2 and np.array_equal(r["k"], np.arange(1500)) and np.all(r["signals"] == 1500.0)
