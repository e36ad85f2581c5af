"""The two sample clocks.

``RealtimeClock``: slot k starts at ``t0 + k T`` on the monotonic clock. ``wait(k)`` sleeps to just
before the slot (``spin_s`` early) and spins the rest. If the loop is already more than half a period
past the slot (the VM stalled, or a sample overran), the clock does not pretend: it skips to the next
slot and says how many were skipped, so the SYNC counter jumps, the devices advance by the missed
periods, and the record shows the gap.

``LockstepClock``: no wall time at all: the next sample starts when the previous one is done.

Realtime helpers: :func:`realtime_setup` asks for SCHED_FIFO and a CPU where permitted and says what
it got; nothing here is required (this VM stalls 1-5 ms a few times in 10 000 cycles regardless).
"""
from __future__ import annotations

import os
import time


class RealtimeClock:
    def __init__(self, period_s: float, spin_s: float = 200e-6, max_late_fraction: float = 0.5):
        self.T_ns = round(period_s * 1e9)
        self.spin_ns = round(spin_s * 1e9)
        self.max_late_ns = round(max_late_fraction * self.T_ns)
        self.t0_ns = 0
        self.skipped = 0

    def start(self, lead_s: float = 0.01) -> None:
        self.t0_ns = time.monotonic_ns() + round(lead_s * 1e9)

    def slot_start_ns(self, k: int) -> int:
        return self.t0_ns + k * self.T_ns

    def wait(self, k: int) -> tuple[int, int, int]:
        """Wait for slot ``k`` (or a later one after a stall): (k, lateness ns, slots skipped)."""
        now = time.monotonic_ns()
        target = self.t0_ns + k * self.T_ns
        skipped = 0
        if now - target > self.max_late_ns:
            k_new = -(-(now - self.t0_ns) // self.T_ns)        # the next slot boundary
            skipped = k_new - k
            self.skipped += skipped
            k, target = k_new, self.t0_ns + k_new * self.T_ns
        sleep_ns = target - self.spin_ns - now
        if sleep_ns > 0:
            time.sleep(sleep_ns / 1e9)
        while True:
            now = time.monotonic_ns()
            if now >= target:
                return k, now - target, skipped


def set_timer_slack_ns(ns: int = 1) -> bool:
    """Linux timer slack (default 50 us) delays every sleep and select wake-up; ask for ``ns``."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0      # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def realtime_setup(priority: int | None = None, cpu: int | None = None) -> dict:
    """Try SCHED_FIFO at ``priority`` and pinning to ``cpu``; report what took effect."""
    got = {"sched_fifo": False, "cpu": None, "timer_slack_1ns": set_timer_slack_ns(1)}
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except (OSError, AttributeError) as exc:
            got["cpu_error"] = str(exc)
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got["sched_fifo"] = True
        except (OSError, AttributeError) as exc:
            got["sched_fifo_error"] = str(exc)
    return got
