"""What one process of a HIL run costs per sample, measured by the process itself.

:class:`LoopCost` takes two snapshots of ``getrusage(RUSAGE_SELF)`` (all threads, ZeroMQ's I/O
threads included): when the process's sample loop starts and when it ends (the gateway's last
sample, a node's or controller's last SYNC or sample before it went idle), and reports per sample:

- ``cpu_us``: user + system CPU time, us (``user_us`` and ``sys_us`` apart);
- ``wakeups``: voluntary context switches: each is one blocking wait the process woke up from
  (a ``select``, ``poll``, ``recv`` or futex that had to sleep);
- ``preempted``: involuntary context switches: the process was runnable and the kernel ran
  another one (on this 2-core VM, three busy processes preempt each other);
- ``wall_us``: wall time per sample over the same span.

Nothing here is on the per-sample path: a snapshot is taken at the start and the end only (a
node or controller takes its end snapshot when it first waits without a sample, not per sample).

:class:`Profile` runs pyinstrument over the loop when ``HIL_PROFILE_DIR`` is set (``hil bench
lockstep --profile DIR``), and writes ``DIR/<role>.txt`` and ``DIR/<role>.html`` at the end.
"""
from __future__ import annotations

import os
import resource
import time

#: Environment variable naming the folder a process writes its profile to (unset: no profile).
PROFILE_ENV = "HIL_PROFILE_DIR"


def _snap() -> tuple[float, float, int, int, float]:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime, r.ru_stime, r.ru_nvcsw, r.ru_nivcsw, time.perf_counter()


class LoopCost:
    """CPU time and context switches of this process over its sample loop."""

    def __init__(self):
        self._start: tuple | None = None
        self._end: tuple | None = None
        self._n0 = 0
        self._n1 = 0

    def start(self, samples: int = 0) -> None:
        """The loop starts (``samples``: the count so far, normally 0)."""
        self._start, self._end, self._n0 = _snap(), None, samples

    @property
    def started(self) -> bool:
        return self._start is not None

    @property
    def ended(self) -> bool:
        """The end snapshot is taken (the loop ended or went idle)."""
        return self._end is not None

    def stop(self, samples: int) -> None:
        """The loop ended (or went idle) after ``samples`` samples in all."""
        if self._start is not None:
            self._end, self._n1 = _snap(), samples

    def resume(self) -> None:
        """Samples came again after an idle spell: the span goes on (the end snapshot is dropped)."""
        self._end = None

    def report(self, samples: int | None = None) -> dict | None:
        """Per-sample figures over the span (to the end snapshot, or to now with ``samples`` the
        count so far), or None before the loop ran a sample."""
        if self._start is None:
            return None
        if self._end is not None:
            end, n = self._end, self._n1 - self._n0
        else:
            end, n = _snap(), (samples or 0) - self._n0
        if n <= 0:
            return None
        u0, s0, v0, i0, t0 = self._start
        u1, s1, v1, i1, t1 = end
        return {
            "samples": n,
            "cpu_us": round(1e6 * ((u1 - u0) + (s1 - s0)) / n, 1),
            "user_us": round(1e6 * (u1 - u0) / n, 1),
            "sys_us": round(1e6 * (s1 - s0) / n, 1),
            "wakeups": round((v1 - v0) / n, 2),
            "preempted": round((i1 - i0) / n, 2),
            "wall_us": round(1e6 * (t1 - t0) / n, 1),
        }


class Profile:
    """pyinstrument over this process's loop when ``HIL_PROFILE_DIR`` is set; otherwise nothing."""

    def __init__(self, role: str):
        self.role = role
        self.dir = os.environ.get(PROFILE_ENV) or None
        self._p = None

    def start(self) -> None:
        if self.dir is None or self._p is not None:
            return
        from pyinstrument import Profiler      # only when profiling (never on a normal run)

        self._p = Profiler(interval=0.001)
        self._p.start()

    def stop(self) -> str | None:
        """Stop and write ``<dir>/<role>.txt`` and ``.html``; returns the text file's path."""
        if self._p is None:
            return None
        p, self._p = self._p, None
        p.stop()
        os.makedirs(self.dir, exist_ok=True)
        base = os.path.join(self.dir, self.role)
        with open(base + ".txt", "w", encoding="utf-8") as f:
            f.write(p.output_text(unicode=True, color=False, show_all=False))
        with open(base + ".html", "w", encoding="utf-8") as f:
            f.write(p.output_html())
        return base + ".txt"
