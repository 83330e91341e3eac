"""Fixed-point arithmetic of the controller: int32 values, int64 intermediates.

Every value the interrupt path touches is a 32-bit two's-complement integer in
a named Q format (``Qm.n``: n fractional bits, value = raw / 2**n).  Products
are formed exactly in a 64-bit intermediate (|a*b| <= 2**62 for int32
operands) and brought back with one rounded shift.  No function here rounds or
overflows implicitly: each docstring states

* the Q format of its operands and result,
* where it shifts,
* its overflow policy: SATURATE (clamp to INT32_MIN..INT32_MAX) or WRAP
  (modulo 2**32, two's complement, like C's uint32_t arithmetic cast back),
* its rounding rule.

Rounding rule of every right shift: round half away from zero (``RHAZ``):
``x >= 0 ? (x + h) >> s : -((-x + h) >> s)`` with ``h = 1 << (s - 1)``.
It is symmetric, so a sign-symmetric error sequence integrates without drift.

Named formats used by the firmware:

=======  ==========================================================
Q0       integers: linear-encoder counts, servo command units (cu),
         crank counts, microseconds
Q16      Q15.16: gains, PID terms and PID output (PID units, see pid.py),
         the image's g(k) (cu per linear count)
=======  ==========================================================

Porting to C: ``int32_t`` values, ``int64_t`` products, ``>>`` on signed
values is arithmetic (guaranteed since C23, and on every compiler in use for
32-bit MCUs); the Python ``>>`` on ints is arithmetic too.  The module uses
integer operations only (checked by tests/firmware/test_firmware_nofloat.py).
"""

from __future__ import annotations

INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1
INT16_MIN = -(1 << 15)
INT16_MAX = (1 << 15) - 1
UINT32_MASK = (1 << 32) - 1

Q0 = 0
Q16 = 16
ONE_Q16 = 1 << Q16


def sat32(x: int) -> int:
    """Clamp an int64 intermediate to int32.  Q: unchanged.  Overflow: SATURATE."""
    if x > INT32_MAX:
        return INT32_MAX
    if x < INT32_MIN:
        return INT32_MIN
    return x


def sat16(x: int) -> int:
    """Clamp to int16 (a 16-bit frame signal).  Q: unchanged.  Overflow: SATURATE."""
    if x > INT16_MAX:
        return INT16_MAX
    if x < INT16_MIN:
        return INT16_MIN
    return x


def satu(x: int, hi: int) -> int:
    """Clamp to the unsigned range 0..hi (a frame counter field).  Overflow: SATURATE."""
    if x > hi:
        return hi
    if x < 0:
        return 0
    return x


def wrap32(x: int) -> int:
    """Reduce to int32 modulo 2**32.  Q: unchanged.  Overflow: WRAP."""
    x &= UINT32_MASK
    return x - (1 << 32) if x > INT32_MAX else x


def clamp(x: int, lo: int, hi: int) -> int:
    """Clamp x to lo..hi (lo <= hi, all int32, same Q).  No overflow possible."""
    if x > hi:
        return hi
    if x < lo:
        return lo
    return x


def add_sat(a: int, b: int) -> int:
    """a + b, same Q format.  Overflow: SATURATE.  Exact otherwise."""
    s = a + b
    if s > INT32_MAX:
        return INT32_MAX
    if s < INT32_MIN:
        return INT32_MIN
    return s


def sub_sat(a: int, b: int) -> int:
    """a - b, same Q format.  Overflow: SATURATE.  Exact otherwise."""
    s = a - b
    if s > INT32_MAX:
        return INT32_MAX
    if s < INT32_MIN:
        return INT32_MIN
    return s


def add_wrap(a: int, b: int) -> int:
    """a + b, same Q format.  Overflow: WRAP (for free-running counters and
    time stamps, whose differences are taken with sub_wrap)."""
    return wrap32(a + b)


def sub_wrap(a: int, b: int) -> int:
    """a - b, same Q format.  Overflow: WRAP.  The difference of two wrapped
    time stamps less than 2**31 apart is exact."""
    return wrap32(a - b)


def neg_sat(a: int) -> int:
    """-a.  Overflow: SATURATE (-INT32_MIN gives INT32_MAX)."""
    return INT32_MAX if a == INT32_MIN else -a


def abs_sat(a: int) -> int:
    """|a|.  Overflow: SATURATE (|INT32_MIN| gives INT32_MAX)."""
    if a < 0:
        return INT32_MAX if a == INT32_MIN else -a
    return a


def shr_rhaz(x: int, s: int) -> int:
    """x / 2**s rounded half away from zero, for an int64 x and 0 <= s <= 62.
    Q: Qn -> Q(n-s).  Result is not saturated (callers saturate or know the
    range); use shr_sat for an int32 result."""
    if s <= 0:
        return x
    h = 1 << (s - 1)
    if x >= 0:
        return (x + h) >> s
    return -((h - x) >> s)


def shr_sat(x: int, s: int) -> int:
    """x / 2**s, rounded half away from zero, then clamped to int32.
    Q: Qn -> Q(n-s).  Shift: right by s (0..62).  Overflow: SATURATE."""
    return sat32(shr_rhaz(x, s))


def shl_sat(a: int, s: int) -> int:
    """a * 2**s for int32 a, 0 <= s <= 31.  Q: Qn -> Q(n+s).  Exact when it
    fits.  Overflow: SATURATE."""
    return sat32(a << s)


def mul_q(a: int, b: int, s: int) -> int:
    """(a * b) / 2**s: int32 x int32 -> exact int64 product -> right shift by
    s (0..62) rounded half away from zero -> int32.
    Q: Qm * Qn -> Q(m+n-s) (s = n multiplies by a Qn factor keeping a's Q).
    Overflow: SATURATE."""
    p = a * b
    if s > 0:
        h = 1 << (s - 1)
        if p >= 0:
            p = (p + h) >> s
        else:
            p = -((h - p) >> s)
    if p > INT32_MAX:
        return INT32_MAX
    if p < INT32_MIN:
        return INT32_MIN
    return p


def mul_wrap(a: int, b: int) -> int:
    """a * b keeping the low 32 bits (C's ``(int32_t)((uint32_t)a * b)``).
    Q: Q0 * Q0 -> Q0.  Overflow: WRAP.  (Hash-like uses only.)"""
    return wrap32(a * b)


def isqrt64(x: int) -> int:
    """floor(sqrt(x)) for 0 <= x < 2**64, exact, bit by bit (no division:
    the C port's loop, fw_isqrt64).  Q: Q2n -> Qn."""
    r = 0
    bit = 1 << 62
    while bit > x:
        bit >>= 2
    while bit:
        if x >= r + bit:
            x -= r + bit
            r = (r >> 1) + bit
        else:
            r >>= 1
        bit >>= 2
    return r


def popcount32(x: int) -> int:
    """Number of set bits of a uint32 bit field (C: __builtin_popcount)."""
    return (x & UINT32_MASK).bit_count()
