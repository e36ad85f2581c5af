"""The bench's stall monitor (hiltools.benchloop.StallMonitor): one watcher per CPU."""
import os
import time

from hiltools.benchloop import StallMonitor


def test_the_stall_monitor_watches_each_cpu_from_a_process_pinned_to_it():
    """Each CPU's watcher reports a stall made on purpose (the watcher stopped for 20 ms), with
    its start, its length and its CPU; the stalls come back in time order across the CPUs (the
    last CPU's watcher is stopped first, so the watchers' own order is not time order)."""
    import signal
    cpus = sorted(os.sched_getaffinity(0))
    m = StallMonitor(30.0)
    made = {}
    try:
        assert [c for c, _ in m.procs] == cpus
        for cpu, p in m.procs:
            assert os.sched_getaffinity(p.pid) == {cpu}
        time.sleep(0.3)                               # the watchers are up and sleeping
        for cpu, p in reversed(m.procs):
            made[cpu] = time.monotonic()
            p.send_signal(signal.SIGSTOP)
            time.sleep(0.02)
            p.send_signal(signal.SIGCONT)
            time.sleep(0.02)
        seen = m.stop_now()
    finally:
        m.kill()
    assert all(len(s) == 3 and s[1] > 0.0004 and s[2] in cpus for s in seen)
    for cpu, t in made.items():
        assert any(s[2] == cpu and s[1] >= 0.015 and t - 0.01 <= s[0] <= t + 0.001 for s in seen), (cpu, t, seen)
    assert [s[0] for s in seen] == sorted(s[0] for s in seen)
    if len(cpus) > 1:
        assert made[cpus[0]] > made[cpus[-1]]       # made in the reverse of the watchers' order
    assert all(p.poll() is not None for _, p in m.procs)      # stopped when asked, not at 30 s


def test_late_commands_are_told_apart_by_the_stalls_and_skips_around_them(tmp_path):
    import h5py
    import numpy as np

    from hiltools.benchloop import attribute_late_commands
    rec = tmp_path / "r.h5"
    with h5py.File(rec, "w") as f:
        f.attrs["wall_origin_monotonic_s"] = 100.0
        f["samples/k"] = np.arange(10)
        f["samples/missed"] = np.array([0, 1, 0, 1, 0, 0, 1, 0, 0, 1], dtype=np.uint8)
        f["timing/overrun"] = np.array([0, 0, 0, 0, 0, 2, 0, 0, 0, 0], dtype=np.uint16)
        f["timing/wall_s"] = np.arange(10) * 1e-3 + 0.001
    stalls = [(100.0015, 0.0005, 0)]             # covers sample 1's end (and, with the margin, 3's)
    got = attribute_late_commands(str(rec), stalls, margin_s=0.0025)
    assert got == {"late": 4, "in_stalls": 2, "after_a_skip": 1, "neither": 1, "neither_at_k": [9]}


def test_a_repeated_lockstep_bench_reports_the_median_run_and_every_runs_factor(monkeypatch):
    import types

    from hiltools import benchloop
    factors = iter([9.1, 12.3, 10.7, 11.0, 8.4])
    monkeypatch.setattr(benchloop, "_bench_lockstep_once",
                        lambda args: (lambda f: {"realtime_factor": f, "breakdown": {"gateway": {"cpu_us": 100 / f}}})(next(factors)))
    res = benchloop.bench_lockstep(types.SimpleNamespace(repeat=5))
    assert res["realtime_factor"] == 10.7 and res["breakdown"]["gateway"]["cpu_us"] == 100 / 10.7
    assert res["runs"] == [9.1, 12.3, 10.7, 11.0, 8.4] and res["median_of"] == 5
    assert (res["min_realtime_factor"], res["max_realtime_factor"]) == (8.4, 12.3)


def test_bench_lockstep_refuses_a_repeat_below_one():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "hiltools", "bench", "lockstep", "--repeat", "0"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "--repeat 0: at least 1" in r.stderr
