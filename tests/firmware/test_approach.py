"""Isr.approach: a step towards a soft limit is one the servo can still brake inside it.

With b the stopping deceleration (Q16 cu/tick^2, the amplifier's quick stop)
and d the distance from the last target to the limit minus the margin, the
step s towards the limit obeys s^2 <= 2 b (d - s): a servo moving at s per
tick stops before the limit minus the margin.  Steps away from a limit pass;
inside the margin no step goes towards the limit.  The C port runs the same
code (tests/firmware/test_c_isr.py, generated sequences with the approach on).
"""

from __future__ import annotations

import dataclasses

from firmware import sil
from firmware.config import load_params
from firmware.fixed import isqrt64
from firmware.isr import make_controller
from firmware.synthetic import synthetic_image

IMAGE = synthetic_image()


def isr(**over):
    params = dataclasses.replace(load_params(), **over)
    return make_controller(IMAGE, params, sil.ports(params=params), ring_records=8)


def test_isqrt64_is_the_exact_floor():
    for x in list(range(0, 5000)) + [2**36 - 1, 2**36, 2**52 + 12345, 2**63 - 1, 2**64 - 1]:
        r = isqrt64(x)
        assert r * r <= x < (r + 1) * (r + 1), x


def test_every_step_towards_a_limit_can_be_braked_inside_it():
    c = isr()
    b = c.stop_decel / 65536
    top = c.smax - c.stop_margin
    for up in range(top - 400_000, top + 1000, 997):
        s = c.approach(up, up + 10**6) - up
        d = top - up
        assert s == 0 if d <= 0 else 0 <= s and s * s <= 2 * b * (d - s), (up, s)
        # the largest such step, within ceil(b) + 1
        if d > 0:
            assert s >= int((2 * b * d) ** 0.5) - 2 * c.stop_ceil - 1, (up, s)
    bot = c.smin + c.stop_margin
    for up in range(bot - 1000, bot + 400_000, 1009):
        s = up - c.approach(up, up - 10**6)
        d = up - bot
        assert s == 0 if d <= 0 else 0 <= s and s * s <= 2 * b * (d - s), (up, s)


def test_steps_away_from_the_limits_and_far_from_them_pass():
    c = isr()
    mid = (c.smin + c.smax) // 2
    assert c.approach(mid, mid + c.rate) == mid + c.rate                 # 33 mm from the top: the rate's step
    assert c.approach(c.smax - 10, c.smax - 500) == c.smax - 500         # away from the top (a slow step)
    assert c.approach(c.smin + 10, c.smin + 500) == c.smin + 500         # away from the bottom
    assert c.approach(c.smax - 10, c.smax) == c.smax - 10                # inside the margin: no step towards it
    assert c.approach(mid, mid) == mid


def test_the_retract_steps_tick_by_tick_along_the_limit():
    """retract_step(up, n) is n single ticks (the frameless safe command
    covers several elapsed periods): far from the limits n rate steps, near
    the lower one each tick on the braking curve -- and without the
    deceleration exactly the rate-limited step."""
    c = isr()
    start = c.retract_cu + 400_000
    one = start
    for _ in range(7):
        one = c.retract_step(one, 1)
    assert c.retract_step(start, 7) == one == start - 7 * c.rate
    low = isr(stop_margin_cu=0)
    low.retract_cu = low.smin + 5_000                  # a die-safe position near the lower limit
    up, prev = low.smin + 120_000, None
    while up != prev:
        prev, up = up, low.retract_step(up, 1)
        step = prev - up
        d = prev - low.smin
        assert step * step <= 2 * (low.stop_decel / 65536) * (d - step), (prev, step)
    assert up > low.smin
    off = isr(stop_decel=0)
    assert off.retract_step(off.retract_cu + 400_000, 7) == off.retract_cu + 400_000 - 7 * off.rate
