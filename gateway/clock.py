"""The two sample clocks, and what each makes of a sample's waits.

The sample loop (:mod:`gateway.service`) is the same in both modes; where they differ (when a
slot starts, how long the measurements and the command are waited for, and whether late answers
are taken after the DAC frames) is one of two objects with the same four methods:
:class:`LockstepSampleClock` and :class:`RealtimeSampleClock`.

``RealtimeClock``: slot k starts at ``t0 + k T`` on the monotonic clock. ``wait(k)`` sleeps to just
before the slot (``spin_s`` early) and spins the rest. If the loop is already more than half a period
past the slot (the VM stalled, or a sample overran), the clock does not pretend: it skips to the next
slot and says how many were skipped, so the SYNC counter jumps, the devices advance by the missed
periods, and the record shows the gap.

``LockstepSampleClock``: no wall time at all: the next sample starts when the previous one is done
(``RealtimeSampleClock`` is the loop's realtime one, over ``RealtimeClock``).

Realtime helpers: :func:`realtime_setup` asks for SCHED_FIFO and a CPU where permitted and says what
it got; nothing here is required (this VM stalls 1-5 ms a few times in 10 000 cycles regardless).
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable


#: how long before a slot the realtime clock stops sleeping and spins (``transport.wait = "sleep"``)
CLOCK_SPIN_S = 200e-6


class RealtimeClock:
    """``spin_s``: the last part of the wait for a slot spent spinning, not asleep (a period or
    more: it never sleeps)."""

    def __init__(self, period_s: float, spin_s: float = CLOCK_SPIN_S, max_late_fraction: float = 0.5):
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


class LockstepSampleClock:
    """Lockstep: no wall time. A sample waits (bounded by ``lockstep_timeout_s``) for the frame of
    every live input and every heartbeat due from a declared node (first ones included), then
    for the command of a connected controller. Deterministic: the same rig, controller and
    seed give the same record."""

    mode = "lockstep"

    def __init__(self, bus, dispatcher, nodes, link, timeout_s: float, stopped: Callable[[], bool]):
        self.bus, self.disp, self.nodes, self.link = bus, dispatcher, nodes, link
        self.timeout_s = timeout_s
        self.stopped = stopped
        self.skipped = 0

    def start(self) -> None:
        pass

    def next_slot(self, k: int) -> tuple[int, int, int]:
        """(k, lateness ns, slots skipped): lockstep never skips."""
        return k, 0, 0

    def collect(self, k: int, live: list, before: list) -> None:
        bus, disp = self.bus, self.disp
        t_end = time.monotonic() + self.timeout_s
        # the heartbeats due this sample too (a node sends its NODE_STATUS after its measurements):
        # waited for, so none straggles into the next sample
        due = self.nodes.due(k)
        pairs = tuple(zip(live, before))
        while True:
            for d, b in pairs:
                if d.frames <= b:
                    break
            else:
                for s in due:
                    if s.last_k != k:
                        break
                else:
                    break                       # every live input and due heartbeat is in
            f = bus.recv(max(0.0, min(0.05, t_end - time.monotonic())))
            if f is not None:
                disp.dispatch(f, k)
            elif time.monotonic() >= t_end:
                break
        disp.poll(bus, k)

    def await_command(self, k: int) -> None:
        link = self.link
        if not link.controlled:
            link.service(0.0, k)
            return
        t_end = time.monotonic() + self.timeout_s
        # (a controller that says bye while it is waited for is not waited for any longer)
        while link.command is None and link.controlled and not self.stopped():
            left = t_end - time.monotonic()
            if left <= 0:
                break
            link.service(max(0.001, left), k)

    def after_apply(self, k: int) -> None:
        pass


class RealtimeSampleClock:
    """Realtime: slot k at ``t0 + k T`` (:class:`RealtimeClock`); measurements until
    ``measure_budget`` of the period (or every live input answered), the command until
    ``command_deadline`` (else the previous one holds and the miss is counted); answers that came
    after the window are taken after the DAC frames, off the next slot's critical path."""

    mode = "realtime"

    def __init__(self, period_s: float, bus, dispatcher, link, measure_budget: float, command_deadline: float,
                 spin_s: float = CLOCK_SPIN_S):
        self.clock = RealtimeClock(period_s, spin_s)
        self.bus, self.disp, self.link = bus, dispatcher, link
        T_ns = self.clock.T_ns
        self.measure_ns = round(measure_budget * T_ns)
        self.command_ns = round(command_deadline * T_ns)
        self._slot_ns = 0

    @property
    def skipped(self) -> int:
        return self.clock.skipped

    def start(self) -> None:
        self.clock.start()

    def next_slot(self, k: int) -> tuple[int, int, int]:
        k, late_ns, skipped = self.clock.wait(k)
        self._slot_ns = self.clock.slot_start_ns(k)
        return k, late_ns, skipped

    def collect(self, k: int, live: list, before: list) -> None:
        bus, disp = self.bus, self.disp
        until = self._slot_ns + self.measure_ns
        while True:
            left = until - time.monotonic_ns()
            if left <= 0:
                break
            f = bus.recv(left / 1e9)
            if f is None:
                break
            disp.dispatch(f, k)
            if live and all(d.frames > b for d, b in zip(live, before)):
                break

    def await_command(self, k: int) -> None:
        link = self.link
        until = self._slot_ns + self.command_ns
        while link.command is None:
            left = until - time.monotonic_ns()
            if left <= 0:
                break
            link.service(left / 1e9, k)

    def after_apply(self, k: int) -> None:
        # answers that came late (after the measurement window) belong to this sample: take them
        # now, so none passes for the next SYNC's answer (lockstep waits for every answer)
        self.disp.poll(self.bus, k)


def set_timer_slack_ns(ns: int = 1) -> bool:
    """Linux timer slack (default 50 us) delays every sleep and select wake-up; ask for ``ns``."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0      # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def _cpu_list(path: str) -> set[int]:
    """A sysfs CPU list ("0-3,6") as a set; empty when the file is missing or empty."""
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return set()
    out: set[int] = set()
    for part in filter(None, text.split(",")):
        lo, _, hi = part.partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


def usable_cpus() -> set[int]:
    """The CPUs a process may be scheduled on by default: online and not isolated (``isolcpus``)."""
    online = _cpu_list("/sys/devices/system/cpu/online") or set(range(os.cpu_count() or 1))
    return (online - _cpu_list("/sys/devices/system/cpu/isolated")) or online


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
