"""The realtime sample clock (gateway.clock): when it sleeps, when it spins, when it skips."""
import time

import pytest

import gateway.clock as clock
from gateway.clock import CLOCK_SPIN_S, RealtimeClock


def _sleeps(monkeypatch) -> list:
    slept = []
    real = time.sleep
    monkeypatch.setattr(clock.time, "sleep", lambda s: (slept.append(s), real(s)))
    return slept


class _FakeTime:
    """A monotonic clock that moves only when read (``step_ns`` a read: a spin's iteration) or slept
    on (exactly the time asked): the clock's decisions without the host's stalls in them."""

    def __init__(self, step_ns: int = 20_000):
        self.now, self.step, self.slept = 10**12, step_ns, []

    def monotonic_ns(self) -> int:
        self.now += self.step
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += round(s * 1e9)


def test_by_default_the_clock_sleeps_to_just_before_the_slot_and_spins_the_rest(monkeypatch):
    fake = _FakeTime()
    monkeypatch.setattr(clock.time, "monotonic_ns", fake.monotonic_ns)
    monkeypatch.setattr(clock.time, "sleep", fake.sleep)
    c = RealtimeClock(2e-3)
    c.start(lead_s=0.0)
    for k in range(1, 4):
        before = fake.now
        got, late_ns, skipped = c.wait(k)
        assert (got, skipped) == (k, 0)
        assert 0 <= late_ns < fake.step                     # the spin ends at the slot, within one read
        woke = before + fake.step + round(fake.slept[-1] * 1e9)
        assert c.slot_start_ns(k) - woke == pytest.approx(CLOCK_SPIN_S * 1e9, abs=fake.step)   # asleep to spin_s before it
    assert len(fake.slept) == 3


def test_the_real_clock_never_returns_before_its_slot(monkeypatch):
    """On the real clock (the host may stall it: late by how much is not asserted), each wait
    returns at or after its slot and sleeps no longer than to spin_s before it."""
    slept = _sleeps(monkeypatch)
    c = RealtimeClock(2e-3)
    c.start(lead_s=0.0)
    for k in range(1, 4):
        got, late_ns, skipped = c.wait(k)
        assert got == k + skipped and late_ns >= 0 and time.monotonic_ns() >= c.slot_start_ns(got)
    assert all(s < 2e-3 - CLOCK_SPIN_S + 1e-4 for s in slept)


def test_a_clock_that_spins_the_whole_period_never_sleeps(monkeypatch):
    """transport.wait = "spin": the gateway gives its clock spin_s = the period."""
    slept = _sleeps(monkeypatch)
    c = RealtimeClock(1e-3, spin_s=1e-3)
    c.start(lead_s=0.0)
    t0 = time.monotonic()
    for k in range(1, 6):
        got, _, skipped = c.wait(k)
        assert got >= k
    assert slept == [] and time.monotonic() - t0 >= 4e-3


@pytest.mark.parametrize("spin_s", [CLOCK_SPIN_S, 1e-3])
def test_a_loop_late_by_more_than_half_a_period_skips_to_the_next_slot(spin_s):
    c = RealtimeClock(1e-3, spin_s=spin_s)
    c.start(lead_s=0.0)
    time.sleep(3.6e-3)                     # a stall: slots 1-3 have passed
    got, late_ns, skipped = c.wait(1)
    assert got >= 4 and skipped == got - 1 and c.skipped == skipped and late_ns < 1e6
