"""Evidence for the PID unit choice (firmware/pid.py docstring): the paper's
gains, closed once per crank pulse around a servo that lags by several ticks.

The servo here is a toy (first-order lag tau plus two ticks of frame delay,
unit gain from correction to punch as g(k) makes it); the point is the unit:
with one PID unit = 1/32 count (output_shift 5) the loop settles to within
one linear-encoder count, with one unit = 1 count (shift 0) it limit-cycles.
"""

import math

import pytest

from firmware.pid import Pid

Q = 1 << 16
T = 300e-6          # one crank pulse at 20 r/min


def closed_loop(shift, tau_ms, ticks=1500, disturbance=10, delay=2):
    a = math.exp(-T / (tau_ms * 1e-3))
    pid = Pid(100 * (1 << shift) * Q, 1 * (1 << shift) * Q)   # 100 counts, 1 count/tick
    x, line, errors = 0.0, [0.0] * delay, []
    pid.start(0)
    for _ in range(ticks):
        y = round(x - disturbance)          # an offset pushes the punch 10 counts down
        e = -y                              # r = 0
        u = pid.step(e, 2 * Q, 1 * Q, Q // 2, 20, 0)
        line.append(u / 2 ** (16 + shift))  # correction in counts
        x = a * x + (1 - a) * line.pop(0)
        errors.append(e)
    return errors


def settle_tick(errors):
    for i in range(len(errors)):
        if all(abs(v) <= 1 for v in errors[i:]):
            return i
    return None


@pytest.mark.parametrize("tau_ms", [2, 5, 10, 20])
def test_one_unit_is_a_32nd_count_settles_within_one_count(tau_ms):
    errors = closed_loop(5, tau_ms)
    t = settle_tick(errors)
    assert t is not None and t < 400          # inside one 14.4 deg dwell (400 ticks)
    assert max(abs(v) for v in errors[-500:]) == 0


@pytest.mark.parametrize("tau_ms", [2, 5, 10, 20])
def test_one_unit_is_one_count_oscillates(tau_ms):
    tail = closed_loop(0, tau_ms)[-500:]
    # a limit cycle: the error keeps swinging, off zero most of the time and
    # two counts off again and again (the rate and output limits bound it)
    assert sum(abs(v) >= 1 for v in tail) > 300
    assert sum(abs(v) >= 2 for v in tail) > 50
