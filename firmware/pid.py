"""Integral-separated, piecewise, incremental PID in fixed point (paper §4.2).

Algorithm, in the order ``Pid.step`` runs it (paper eqs. 11-14):

1. Δe(k) = e(k) − e(k−1);  Δ²e(k) = Δe(k) − Δe(k−1)              (Q0 counts)
2. P = Kp·Δe(k);  D = Kd·Δ²e(k)                                   (eq. 14)
3. integral separation (§4.2): I = Ki·e(k) if |e(k)| <= ε else 0   (PD only)
4. anti-windup: I = 0 when it would push an output that is already at its
   limit (own limit, or the slider clamp downstream reported by the ISR)
   further out
5. Δu(k) = P + I + D, clamped to ±rate limit per tick
6. u(k) = u(k−1) + Δu(k), clamped to ±output limit                (eq. 14)

Gains come per call (the ISR picks the segment of crank count k, §4.4
"piecewise PID"); switching segments is bumpless by construction of the
incremental form: a new Kp multiplies Δe(k), not e(k), so u(k) does not jump
by (Kp' − Kp)·e(k) as the positional form (eq. 12) would; the accumulated
u(k−1), e(k−1) and Δe(k−1) carry across the switch.

Numbers (fixed.py): e in Q0 counts; Kp, Ki, Kd in Q15.16; every term, Δu and
u in Q15.16 PID units.  Products Q16 x Q0 are exact in 64 bits and saturated
to int32 (no shift, no rounding); sums saturate.  ε is Q0 counts.

Output unit: one PID unit (PU) is 2**-S linear-encoder counts of punch
correction, S = ``pid.output_shift`` (default 5: 1 PU = 1/32 count); why S
= 5, and the closed-loop results per mode: docs/pid-tuning.md.

The saturations are fixed.sat32 written out in line (a call per clamp would
double the cost of a step in Python); tests check them against fixed.py.

Porting to C: ``struct pid`` with the ``__slots__`` below as int32_t fields;
``step`` returns u and leaves the terms and flags in the struct (no tuple).
"""

from __future__ import annotations

from .fixed import INT32_MAX, INT32_MIN

# Status bits of one step (telemetry flags, low byte).
F_INTEGRAL = 1 << 0      # |e| <= ε: PID (integral on); clear: PD (separated)
F_I_HELD = 1 << 1        # anti-windup: integral withheld at a saturated output
F_RATE = 1 << 2          # Δu clamped to the rate limit
F_SAT_HI = 1 << 3        # u clamped to +limit
F_SAT_LO = 1 << 4        # u clamped to -limit


class Pid:
    """State and last outputs of the incremental PID (a C struct)."""

    __slots__ = ("u_limit", "du_limit", "fade_limit", "e1", "de1", "u", "p", "i", "d", "du", "flags")

    def __init__(self, u_limit: int, du_limit: int, fade_limit: int = 0) -> None:
        self.u_limit = u_limit      # Q16 PU, >= 0
        self.du_limit = du_limit    # Q16 PU per tick, >= 0
        self.fade_limit = fade_limit or du_limit   # Q16 PU per tick, > 0: the fade's rate
        self.e1 = 0                 # e(k-1), Q0 counts
        self.de1 = 0                # Δe(k-1), Q0 counts
        self.u = 0                  # u(k-1), Q16 PU
        self.p = 0
        self.i = 0
        self.d = 0
        self.du = 0
        self.flags = 0

    def start(self, e: int) -> None:
        """Engage at error e as if the loop had been running on zero error:
        e(k-1) = 0 and Δe(k-1) = 0, so the proportional term of eq. 14 acts on
        the whole error already there (the incremental form then equals the
        positional eq. 12 from the first step; with e(k-1) = e a P or PD
        controller would never correct the offset it was engaged on).  The
        output's rate limit keeps the engagement free of a step; u is kept.
        The derivative's kick Kd*e of the first step is taken back by the
        second (Kd*Δ²e sums to Kd*Δe)."""
        self.e1 = 0
        self.de1 = 0

    def fade(self) -> int:
        """Loop open (outside the window, or not RUNNING): move u towards 0
        by at most the fade limit (default: the rate limit), so the correction
        leaves without a step.
        Returns u.  Q16 PU.  Overflow: none (|u| <= u_limit)."""
        u = self.u
        lim = self.fade_limit
        if u > lim:
            u -= lim
        elif u < -lim:
            u += lim
        else:
            u = 0
        self.u = u
        self.p = 0
        self.i = 0
        self.d = 0
        self.du = 0
        self.flags = 0
        return u

    def step(self, e: int, kp: int, ki: int, kd: int, eps: int, ext_sat: int) -> int:
        """One tick of eq. 14 at error e (Q0 counts) with Q16 gains and
        threshold eps (Q0).  ext_sat is +1/-1 when the slider command was
        clamped last tick in the direction of +u/-u (0 otherwise).
        Returns u(k), Q16 PU.  All sums saturate at int32; u is bounded by
        ±u_limit."""
        # 1. differences (saturating subtracts)
        de = e - self.e1
        if not INT32_MIN <= de <= INT32_MAX:
            de = INT32_MAX if de > 0 else INT32_MIN
        dde = de - self.de1
        if not INT32_MIN <= dde <= INT32_MAX:
            dde = INT32_MAX if dde > 0 else INT32_MIN
        # 2. P and D: Q16 x Q0 -> Q16, exact, saturated
        p = kp * de
        if not INT32_MIN <= p <= INT32_MAX:
            p = INT32_MAX if p > 0 else INT32_MIN
        d = kd * dde
        if not INT32_MIN <= d <= INT32_MAX:
            d = INT32_MAX if d > 0 else INT32_MIN
        # 3. integral separation
        if -eps <= e <= eps:
            i = ki * e
            if not INT32_MIN <= i <= INT32_MAX:
                i = INT32_MAX if i > 0 else INT32_MIN
            flags = F_INTEGRAL
        else:
            i = 0
            flags = 0
        # 4. anti-windup: no integral push into an active saturation
        u = self.u
        lim = self.u_limit
        if i > 0:
            if u >= lim or ext_sat > 0:
                i = 0
                flags |= F_I_HELD
        elif i < 0:
            if u <= -lim or ext_sat < 0:
                i = 0
                flags |= F_I_HELD
        # 5. increment in 64 bits, clamped to the rate limit (which is inside
        #    int32, so this is also the int32 saturation)
        du = p + i + d
        rl = self.du_limit
        if not -rl <= du <= rl:
            du = rl if du > 0 else -rl
            flags |= F_RATE
        # 6. accumulate in 64 bits (C: int64_t), clamp to ±lim (inside int32)
        u += du
        if not -lim <= u <= lim:
            if u > 0:
                u = lim
                flags |= F_SAT_HI
            else:
                u = -lim
                flags |= F_SAT_LO
        self.e1 = e
        self.de1 = de
        self.u = u
        self.p = p
        self.i = i
        self.d = d
        self.du = du
        self.flags = flags
        return u
