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
