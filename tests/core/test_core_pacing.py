"""The precise wait's logic on a fake clock (core/pacing.py)."""

from __future__ import annotations

import pytest

from core.pacing import MAX_MARGIN_S, MIN_MARGIN_S, Pacer, calibrate


class FakeHost:
    """A clock that a sleep advances by the asked time plus a wake-up latency,
    a yield by ``yield_s`` and a clock read by ``read_s``."""

    def __init__(self, wake=(50e-6,), yield_s=2e-6, read_s=0.1e-6):
        self.t = 0.0
        self.wake = list(wake)
        self.i = 0
        self.yield_s, self.read_s = yield_s, read_s
        self.sleeps, self.yields = [], 0

    def clock(self):
        self.t += self.read_s
        return self.t

    def sleep(self, dt):
        self.sleeps.append(dt)
        self.t += dt + self.wake[self.i % len(self.wake)]
        self.i += 1

    def yield_(self):
        self.yields += 1
        self.t += self.yield_s

    def cpu(self):
        return self.t


def _pacer(h, margin_s, **kw):
    return Pacer(margin_s, clock=h.clock, sleep=h.sleep, yield_=h.yield_, cpu_clock=h.cpu, **kw)


def test_sleeps_to_the_margin_then_spins_to_the_due_time():
    h = FakeHost(wake=(50e-6,))
    p = _pacer(h, 100e-6)
    late = p.wait_until(1e-3)
    assert h.sleeps and abs(h.sleeps[0] - (1e-3 - 100e-6)) < 1e-6     # one coarse sleep to the margin
    assert 0 <= late < 1e-6                                            # spun the last ~50 µs
    assert h.yields > 0 and p.stats.spin_s > 40e-6 and p.stats.late == 0


def test_the_last_busy_stretch_does_not_yield():
    h = FakeHost(wake=(0.0,), yield_s=1e-6)
    p = _pacer(h, 100e-6, busy_s=20e-6)
    p.wait_until(1e-3)
    # 100 µs of fine phase: yields only while more than 20 µs remained (~80 µs of 1 µs yields)
    assert 70 <= h.yields <= 82


def test_a_late_coarse_wake_returns_at_once_and_counts():
    h = FakeHost(wake=(500e-6,))
    p = _pacer(h, 100e-6)
    late = p.wait_until(1e-3)
    assert late == pytest.approx(400e-6, abs=2e-6) and h.yields == 0
    assert p.stats.late == 1 and p.stats.lateness_max_s == pytest.approx(late)


def test_a_due_time_already_past_neither_sleeps_nor_spins():
    h = FakeHost()
    h.t = 5.0
    p = _pacer(h, 100e-6)
    assert p.wait_until(4.0) == pytest.approx(1.0, abs=1e-6)
    assert h.sleeps == [] and h.yields == 0


def test_coarse_callback_replaces_the_sleep_and_is_repeated_until_the_margin():
    h = FakeHost()
    calls = []

    def coarse(dt):          # a receive that returns early (a frame came) after a tenth of dt
        calls.append(dt)
        h.t += dt / 10

    p = _pacer(h, 100e-6)
    p.wait_until(1e-3, coarse=coarse)
    assert len(calls) > 3 and h.sleeps == [] and all(c > 0 for c in calls)
    assert h.t >= 1e-3


def test_calibrate_takes_the_quantile_of_the_wake_latency_bounded():
    h = FakeHost(wake=[10e-6 * i for i in range(1, 11)])       # 10 .. 100 µs
    cal = calibrate(n=100, probe_s=200e-6, quantile=0.9, clock=h.clock, sleep=h.sleep)
    assert cal["margin_us"] == pytest.approx(100.0, abs=1.0) and cal["median_us"] == pytest.approx(60, abs=1)
    quiet = FakeHost(wake=(1e-6,))
    assert calibrate(n=10, clock=quiet.clock, sleep=quiet.sleep)["margin_us"] == MIN_MARGIN_S * 1e6
    stalled = FakeHost(wake=(0.1,))
    assert calibrate(n=10, clock=stalled.clock, sleep=stalled.sleep)["margin_us"] == MAX_MARGIN_S * 1e6


def test_coarse_or_spin_returning_true_ends_the_wait_early():
    h = FakeHost(wake=(0.0,))
    p = _pacer(h, 100e-6)
    assert p.wait_until(1e-3, coarse=lambda dt: True) < 0          # the frame came during the coarse wait
    h2 = FakeHost(wake=(0.0,))
    p2 = _pacer(h2, 100e-6)
    n = []

    def spin():
        n.append(1)
        h2.t += 1e-6
        return len(n) >= 5

    late = p2.wait_until(1e-3, spin=spin)
    assert len(n) == 5 and late < -50e-6 and h2.yields == 0


def test_spin_until_polls_without_sleeping_however_far_off():
    h = FakeHost(yield_s=1e-6)
    p = _pacer(h, 20e-6)
    polls = []

    def poll():
        polls.append(h.t)
        h.t += 1e-6
        return len(polls) == 50          # the frame is there at the 50th poll
    assert p.spin_until(1e-3, poll) is True
    assert not h.sleeps and len(polls) == 50 and h.t < 100e-6
    assert p.stats.spin_s > 45e-6 and p.stats.waits == 0


def test_spin_until_gives_up_at_its_time_and_not_before():
    h = FakeHost()
    p = _pacer(h, 20e-6)
    assert p.spin_until(300e-6, lambda: (setattr(h, "t", h.t + 1e-6), False)[1]) is False
    assert 300e-6 <= h.t < 310e-6 and not h.sleeps
    assert p.spin_until(h.t - 1e-6, lambda: True) is False      # already past: no poll at all
