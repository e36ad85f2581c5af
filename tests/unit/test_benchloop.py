"""The bench's stall monitor (gateway.benchloop.StallMonitor): one watcher per CPU."""
import os
import time

from gateway.benchloop import StallMonitor


def test_the_stall_monitor_watches_each_cpu_from_a_process_pinned_to_it():
    cpus = sorted(os.sched_getaffinity(0))
    m = StallMonitor(30.0)
    try:
        assert [c for c, _ in m.procs] == cpus
        for cpu, p in m.procs:
            assert os.sched_getaffinity(p.pid) == {cpu}
        time.sleep(0.3)
        seen = m.stop_now()
    finally:
        m.kill()
    assert all(len(s) == 3 and s[1] > 0.0004 and s[2] in cpus for s in seen)
    assert seen == sorted(seen)
    assert all(p.poll() is not None for _, p in m.procs)      # stopped when asked, not at 30 s


def test_late_commands_are_told_apart_by_the_stalls_and_skips_around_them(tmp_path):
    import h5py
    import numpy as np

    from gateway.benchloop import attribute_late_commands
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
