"""firmware/pid.py: eq. 14 against the positional eq. 12, separation,
anti-windup, rate limit, bumpless gain switching."""

import random

from hypothesis import given, settings, strategies as st

from firmware import fixed as fx
from firmware import pid as P
from firmware.pid import Pid
from tests.helpers import examples

Q = 1 << 16
BIG = (1 << 31) - (1 << 16)   # limits that never bind


def q(v):
    return int(round(v * Q))


def test_incremental_equals_positional_form_without_limits():
    # eq. 12: u(k) = Kp e(k) + Ki sum e(i) + Kd (e(k) - e(k-1)), the loop
    # engaged as if it had run on zero error (e(-1) = 0) -- in floats.
    kp, ki, kd = 2.0, 1.0, 0.5
    rng = random.Random(4)
    es = [rng.randint(-15, 15) for _ in range(500)]
    pid = Pid(BIG, BIG)
    pid.start(es[0])
    acc = 0.0
    prev = 0
    for e in es:
        u = pid.step(e, q(kp), q(ki), q(kd), 1000, 0)
        acc += e
        ref = kp * e + ki * acc + kd * (e - prev)
        prev = e
        assert u == q(ref)          # exact: every product is a multiple of 2**-16


def test_terms_are_eq14_terms():
    pid = Pid(BIG, BIG)
    pid.start(0)
    pid.step(4, q(2), q(1), q(0.5), 10, 0)
    pid.step(7, q(2), q(1), q(0.5), 10, 0)
    # Δe = 3, Δ²e = 3 - 4 = -1
    assert (pid.p, pid.i, pid.d) == (q(6), q(7), q(-0.5))
    assert pid.du == q(6 + 7 - 0.5)
    assert pid.flags & P.F_INTEGRAL


def test_integral_separation():
    pid = Pid(BIG, BIG)
    pid.start(30)
    pid.step(30, q(2), q(1), q(0.5), 20, 0)
    assert pid.i == 0 and not pid.flags & P.F_INTEGRAL        # |e| > eps: PD
    pid.step(20, q(2), q(1), q(0.5), 20, 0)
    assert pid.i == q(20) and pid.flags & P.F_INTEGRAL        # |e| <= eps: PID
    pid.step(-21, q(2), q(1), q(0.5), 20, 0)
    assert pid.i == 0


def test_output_limit_and_anti_windup():
    lim = q(100)
    pid = Pid(lim, BIG)
    pid.start(10)
    for _ in range(50):
        u = pid.step(10, q(2), q(1), 0, 20, 0)
    assert u == lim and pid.flags & P.F_I_HELD and pid.i == 0
    # The integral did not wind up: the first step of an opposite error moves
    # u off the limit at once.
    u = pid.step(-10, q(2), q(1), 0, 20, 0)
    assert u == lim + q(2) * -20 + q(1) * -10
    # Downstream clamp reported by the ISR holds the integral too.
    pid2 = Pid(BIG, BIG)
    pid2.start(5)
    pid2.step(5, q(2), q(1), 0, 20, +1)
    assert pid2.i == 0 and pid2.flags & P.F_I_HELD
    pid2.step(5, q(2), q(1), 0, 20, -1)      # clamp in the other direction: integral allowed
    assert pid2.i == q(5)


def test_rate_limit():
    pid = Pid(BIG, q(3))
    pid.start(0)
    u = pid.step(50, q(2), q(1), q(0.5), 100, 0)
    assert u == q(3) and pid.flags & P.F_RATE
    u = pid.step(50, q(2), q(1), q(0.5), 100, 0)
    assert u == q(6)


def test_gain_switch_is_bumpless():
    # At the switch the incremental law multiplies Δe by the new Kp; the
    # positional form would jump by (Kp' - Kp) e.  With a constant error the
    # step across the switch is only the integral increment.
    pid = Pid(BIG, BIG)
    pid.start(8)
    for _ in range(5):
        pid.step(8, q(2), q(1), q(0.5), 20, 0)
    before = pid.u
    after = pid.step(8, q(3), q(0.5), q(0.5), 20, 0)
    assert after - before == q(0.5) * 8
    assert pid.p == 0 and pid.d == 0


def test_start_and_fade():
    pid = Pid(q(100), q(2))
    pid.start(40)
    pid.step(40, q(2), q(1), q(0.5), 20, 0)
    # Engaged on an existing error: P acts on all of it (positional eq. 12),
    # and the output rate limit (2 units per tick) keeps it from a step.
    assert pid.p == q(80) and pid.d == q(20)
    assert pid.u == q(2) and pid.flags & P.F_RATE
    pid.step(40, q(2), q(1), q(0.5), 20, 0)
    assert pid.p == 0 and pid.d == -q(20)       # the D kick is taken back
    pid.u = q(5)
    seq = [pid.fade() for _ in range(4)]
    assert seq == [q(3), q(1), 0, 0]
    pid.u = -q(3)
    assert pid.fade() == -q(1)


@settings(max_examples=examples(300), deadline=None)
@given(st.lists(st.integers(fx.INT32_MIN, fx.INT32_MAX), min_size=1, max_size=40),
       st.integers(0, 1 << 30), st.integers(0, 1 << 30), st.integers(0, 1 << 30),
       st.integers(0, fx.INT32_MAX), st.integers(0, (1 << 31) - 1), st.integers(0, (1 << 31) - 1))
def test_state_stays_int32_for_any_input(es, kp, ki, kd, eps, lim, rl):
    pid = Pid(lim, rl)
    pid.start(es[0])
    for e in es:
        pid.step(e, kp, ki, kd, eps, 0)
        for name in Pid.__slots__:
            v = getattr(pid, name)
            assert type(v) is int and fx.INT32_MIN <= v <= fx.INT32_MAX, name
        assert -lim <= pid.u <= lim
