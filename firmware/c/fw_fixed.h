/* fw_fixed.h -- fixed-point arithmetic of the controller (C99 port of
 * firmware/fixed.py).
 *
 * Every value on the interrupt path is an int32_t in a named Q format
 * (Qm.n: n fractional bits, value = raw / 2**n).  Products are formed exactly
 * in an int64_t (|a*b| <= 2**62 for int32 operands) and brought back with one
 * rounded shift.  Each function states its Q format, its overflow policy
 * (SATURATE: clamp to INT32_MIN..INT32_MAX; WRAP: modulo 2**32, two's
 * complement) and its rounding.
 *
 * Rounding of every right shift: round half away from zero (RHAZ),
 * x >= 0 ? (x + h) >> s : -((h - x) >> s), h = 1 << (s - 1): symmetric, so a
 * sign-symmetric error sequence integrates without drift.  The shifted
 * operand is never negative, so the result does not depend on how the
 * compiler shifts negative values.  The one place that needs an arithmetic
 * (floor) shift of a negative value, the crank-period EMA in fw_isr.c, uses
 * fw_asr64, written without relying on implementation-defined behaviour.
 *
 * No floating point, no division, no library calls: static inline functions
 * the compiler folds into the callers.
 */
#ifndef FW_FIXED_H
#define FW_FIXED_H

#include <stdint.h>

#define FW_Q0 0
#define FW_Q16 16

/* Clamp an int64 intermediate to int32.  Q: unchanged.  Overflow: SATURATE. */
static inline int32_t fw_sat32(int64_t x)
{
    if (x > INT32_MAX) return INT32_MAX;
    if (x < INT32_MIN) return INT32_MIN;
    return (int32_t)x;
}

/* Clamp to int16 (a 16-bit frame signal).  Q: unchanged.  Overflow: SATURATE. */
static inline int32_t fw_sat16(int64_t x)
{
    if (x > INT16_MAX) return INT16_MAX;
    if (x < INT16_MIN) return INT16_MIN;
    return (int32_t)x;
}

/* Reduce an int64 to int32 modulo 2**32.  Q: unchanged.  Overflow: WRAP.
 * Written without the implementation-defined uint32 -> int32 conversion. */
static inline int32_t fw_wrap32(int64_t x)
{
    uint32_t u = (uint32_t)(uint64_t)x;
    if (u <= (uint32_t)INT32_MAX) return (int32_t)u;
    return (int32_t)(u - 0x80000000u) - INT32_MAX - 1;
}

/* Clamp x to lo..hi (lo <= hi, same Q).  No overflow possible. */
static inline int32_t fw_clamp(int32_t x, int32_t lo, int32_t hi)
{
    if (x > hi) return hi;
    if (x < lo) return lo;
    return x;
}

/* a + b, same Q.  Overflow: SATURATE.  Exact otherwise. */
static inline int32_t fw_add_sat(int32_t a, int32_t b) { return fw_sat32((int64_t)a + b); }

/* a - b, same Q.  Overflow: SATURATE.  Exact otherwise. */
static inline int32_t fw_sub_sat(int32_t a, int32_t b) { return fw_sat32((int64_t)a - b); }

/* a + b, same Q.  Overflow: WRAP (free-running counters, time stamps). */
static inline int32_t fw_add_wrap(int32_t a, int32_t b) { return fw_wrap32((int64_t)a + b); }

/* a - b, same Q.  Overflow: WRAP.  Exact for stamps < 2**31 apart. */
static inline int32_t fw_sub_wrap(int32_t a, int32_t b) { return fw_wrap32((int64_t)a - b); }

/* -a.  Overflow: SATURATE (-INT32_MIN gives INT32_MAX). */
static inline int32_t fw_neg_sat(int32_t a) { return a == INT32_MIN ? INT32_MAX : -a; }

/* |a|.  Overflow: SATURATE (|INT32_MIN| gives INT32_MAX). */
static inline int32_t fw_abs_sat(int32_t a)
{
    if (a < 0) return a == INT32_MIN ? INT32_MAX : -a;
    return a;
}

/* x / 2**s rounded half away from zero, |x| <= 2**62, 0 <= s <= 62.
 * Q: Qn -> Q(n-s).  Not saturated (callers saturate or know the range). */
static inline int64_t fw_shr_rhaz(int64_t x, int32_t s)
{
    int64_t h;
    if (s <= 0) return x;
    h = (int64_t)1 << (s - 1);
    if (x >= 0) return (x + h) >> s;
    return -((h - x) >> s);
}

/* x / 2**s rounded half away from zero, then clamped to int32.
 * Q: Qn -> Q(n-s), 0 <= s <= 62, |x| <= 2**62.  Overflow: SATURATE. */
static inline int32_t fw_shr_sat(int64_t x, int32_t s) { return fw_sat32(fw_shr_rhaz(x, s)); }

/* a * 2**s, 0 <= s <= 31.  Q: Qn -> Q(n+s).  Exact when it fits.
 * Overflow: SATURATE.  (A multiply, not <<: a may be negative.) */
static inline int32_t fw_shl_sat(int32_t a, int32_t s) { return fw_sat32((int64_t)a * ((int64_t)1 << s)); }

/* (a * b) / 2**s: exact int64 product, right shift by s (0..62) rounded half
 * away from zero, clamped to int32.  Q: Qm * Qn -> Q(m+n-s).
 * Overflow: SATURATE. */
static inline int32_t fw_mul_q(int32_t a, int32_t b, int32_t s) { return fw_shr_sat((int64_t)a * b, s); }

/* Floor of x / 2**s (an arithmetic shift) for any int64 x with
 * |x| < 2**62, 0 <= s <= 62: -((-x - 1) >> s) - 1 for negative x (the
 * operand of >> is never negative).  Q: Qn -> Q(n-s).  No overflow. */
static inline int64_t fw_asr64(int64_t x, int32_t s)
{
    if (x >= 0) return x >> s;
    return -((-x - 1) >> s) - 1;
}

/* Number of set bits of a uint32 (SWAR, no builtin).  Q0. */
static inline int32_t fw_popcount32(uint32_t x)
{
    x = x - ((x >> 1) & 0x55555555u);
    x = (x & 0x33333333u) + ((x >> 2) & 0x33333333u);
    x = (x + (x >> 4)) & 0x0F0F0F0Fu;
    return (int32_t)((x * 0x01010101u) >> 24);
}

/* floor(sqrt(x)), exact, bit by bit (fixed.isqrt64). */
static inline uint32_t fw_isqrt64(uint64_t x)
{
    uint64_t r = 0, bit = (uint64_t)1 << 62;
    while (bit > x)
        bit >>= 2;
    while (bit) {
        if (x >= r + bit) {
            x -= r + bit;
            r = (r >> 1) + bit;
        } else {
            r >>= 1;
        }
        bit >>= 2;
    }
    return (uint32_t)r;
}

#endif /* FW_FIXED_H */
