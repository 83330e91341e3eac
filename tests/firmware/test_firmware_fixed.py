"""firmware/fixed.py against exact and float references, edges and random operands."""

from fractions import Fraction

import pytest
from hypothesis import given, settings, strategies as st

from firmware import fixed as fx
from firmware.fixed import INT32_MAX, INT32_MIN
from tests.helpers import examples

i32 = st.integers(INT32_MIN, INT32_MAX)
EDGES = [INT32_MIN, INT32_MIN + 1, -65536, -2, -1, 0, 1, 2, 65536, INT32_MAX - 1, INT32_MAX]


def clamp32(x):
    return max(INT32_MIN, min(INT32_MAX, x))


def rhaz(fr: Fraction) -> int:
    """Round half away from zero, exactly."""
    a = abs(fr)
    n = int(a)
    if a - n >= Fraction(1, 2):
        n += 1
    return n if fr >= 0 else -n


def test_saturation_and_wrap_edges():
    assert fx.sat32(INT32_MAX + 1) == INT32_MAX
    assert fx.sat32(INT32_MIN - 1) == INT32_MIN
    assert fx.wrap32(INT32_MAX + 1) == INT32_MIN
    assert fx.wrap32(INT32_MIN - 1) == INT32_MAX
    assert fx.add_sat(INT32_MAX, 1) == INT32_MAX
    assert fx.add_sat(INT32_MIN, -1) == INT32_MIN
    assert fx.sub_sat(INT32_MIN, 1) == INT32_MIN
    assert fx.sub_sat(INT32_MAX, -1) == INT32_MAX
    assert fx.add_wrap(INT32_MAX, 1) == INT32_MIN
    assert fx.sub_wrap(INT32_MIN, 1) == INT32_MAX
    assert fx.neg_sat(INT32_MIN) == INT32_MAX
    assert fx.abs_sat(INT32_MIN) == INT32_MAX
    assert fx.abs_sat(-1) == 1 and fx.neg_sat(1) == -1
    assert fx.sat16(1 << 20) == fx.INT16_MAX and fx.sat16(-(1 << 20)) == fx.INT16_MIN
    assert fx.satu(5000, 4095) == 4095 and fx.satu(-3, 4095) == 0


def test_mul_edges():
    # Q16 x Q16 with shift 16 keeps Q16: 1.0 * 1.0 = 1.0
    one = fx.ONE_Q16
    assert fx.mul_q(one, one, 16) == one
    assert fx.mul_q(INT32_MIN, INT32_MIN, 0) == INT32_MAX          # 2**62 saturates
    assert fx.mul_q(INT32_MIN, INT32_MIN, 62) == 1                 # exactly 2**62 / 2**62
    assert fx.mul_q(INT32_MIN, INT32_MAX, 31) == INT32_MIN + 1     # -(2**31-1) exactly
    assert fx.mul_q(-1, 1, 1) == -1                                # -0.5 rounds away from zero
    assert fx.mul_q(1, 1, 1) == 1                                  # +0.5 rounds away from zero
    assert fx.mul_q(1, 1, 2) == 0                                  # 0.25 rounds to 0
    assert fx.mul_q(-1, 1, 2) == 0
    assert fx.mul_q(3, 1, 1) == 2 and fx.mul_q(-3, 1, 1) == -2     # ±1.5 -> ±2


@pytest.mark.parametrize("a", EDGES)
@pytest.mark.parametrize("b", EDGES)
@pytest.mark.parametrize("s", [0, 1, 16, 31, 32, 48, 62])
def test_mul_q_exact_on_edges(a, b, s):
    assert fx.mul_q(a, b, s) == clamp32(rhaz(Fraction(a * b, 1 << s)))


@settings(max_examples=examples(3000), deadline=None)
@given(i32, i32, st.integers(0, 62))
def test_mul_q_exact_and_within_one_lsb_of_float(a, b, s):
    got = fx.mul_q(a, b, s)
    assert got == clamp32(rhaz(Fraction(a * b, 1 << s)))
    ref = float(a) * float(b) / 2.0 ** s
    assert abs(got - max(float(INT32_MIN), min(float(INT32_MAX), ref))) <= 1.0
    assert INT32_MIN <= got <= INT32_MAX and isinstance(got, int)


@settings(max_examples=examples(2000), deadline=None)
@given(i32, i32)
def test_add_sub_saturate_and_wrap(a, b):
    assert fx.add_sat(a, b) == clamp32(a + b)
    assert fx.sub_sat(a, b) == clamp32(a - b)
    w = fx.add_wrap(a, b)
    assert INT32_MIN <= w <= INT32_MAX and (w - (a + b)) % (1 << 32) == 0
    w = fx.sub_wrap(a, b)
    assert INT32_MIN <= w <= INT32_MAX and (w - (a - b)) % (1 << 32) == 0
    assert fx.mul_wrap(a, b) == fx.wrap32(a * b)


@settings(max_examples=examples(2000), deadline=None)
@given(st.integers(-(1 << 62), 1 << 62), st.integers(0, 62))
def test_shifts(x, s):
    assert fx.shr_rhaz(x, s) == rhaz(Fraction(x, 1 << s))
    assert fx.shr_sat(x, s) == clamp32(rhaz(Fraction(x, 1 << s)))


@settings(max_examples=examples(2000), deadline=None)
@given(i32, st.integers(0, 31))
def test_shl_sat(a, s):
    assert fx.shl_sat(a, s) == clamp32(a * (1 << s))


def test_wrapped_time_difference_is_exact_across_the_wrap():
    t0 = fx.wrap32((1 << 32) - 100)        # just below the wrap of a uint32 µs counter
    t1 = fx.add_wrap(t0, 250)
    assert fx.sub_wrap(t1, t0) == 250


def test_popcount():
    assert fx.popcount32(0) == 0
    assert fx.popcount32(0xFFFFFFFF) == 32
    assert fx.popcount32(-1) == 32
    assert fx.popcount32(0b1011) == 3
