"""Step 3 of ``PressPlant.step_pulse`` with the common case inlined: ``samples_fast``.

The common case: amplifier ENABLED, slider on a flank (contact), brake off,
no following error, the watchdog not expired.  The same arithmetic, in the
same order, on local variables, as ``Amplifier.sample`` (ENABLED branch),
``frame.slider_force``, ``Workpiece.force`` (elastic part), ``ScrewSlider.step``
and ``ScrewSlider.peek`` (contact); anything else stores the state back and
takes the components' reference methods.  Contract: the trace equals the
reference path (``PressPlant.fast = False``) bit for bit
(tests/plant/test_plant_press.py); speed: benchmarks/bench_plant.py.
``FastConstants`` holds the per-sample constants, built once per plant from
the components' public parameters, unpacked once per call.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .amplifier import ENABLED

INF = math.inf


class FastConstants(NamedTuple):
    """The constants of the inlined step (a tuple: one unpack per call)."""

    h: float             # amplifier sample period, s
    ks: float            # workpiece series stiffness, N/mm
    y_top: float         # blank top, mm
    w_slider: float      # slider weight, N
    w_ram: float         # ram weight, N
    kp: float            # amplifier position gain, 1/s
    ff: float            # speed feed-forward factor
    max_w: float         # speed limit, rad/s
    tmax: float          # torque limit, N m
    gain: float          # speed-loop gain, N m s/rad
    ti: float            # speed-loop integral time, s
    fe_lim: float        # following-error limit, rad
    r_m: float           # screw lead / 2 pi, m/rad
    r_mm: float          # screw lead / 2 pi, mm/rad
    eta1: float          # 1 - screw efficiency
    J: float             # inertia in contact, kg m^2
    hb: float            # half backlash, mm
    m_rh: float          # slider mass * r_m / h (flight test)
    a: float             # current-lag step coefficients (ballscrew.Coefficients)
    b1: float
    b2: float
    hdt2: float
    tau: float           # current lag, s
    fgr: float           # guide friction torque, N m
    fg: float            # guide friction, N

    @classmethod
    def of(cls, plant) -> "FastConstants":
        P = plant.params
        amp, screw = plant.amp, plant.screw
        ap, sp, c = amp.p, screw.p, screw.coef
        return cls(
            plant.h, P.workpiece.series_stiffness_n_per_mm, P.workpiece.y_top_mm, P.frame.slider_weight_n,
            P.frame.ram_weight_n, ap.kp, ap.ff, ap.max_speed, ap.max_torque, amp.gain, ap.ti, ap.fe_limit,
            sp.r_m, sp.r_mm, 1.0 - sp.efficiency, sp.contact_inertia, sp.half_backlash_mm, screw.m_rh,
            c.a, c.b1, c.b2, c.half_dt2, sp.current_lag_s, sp.guide_friction_n * sp.r_m,
            sp.guide_friction_n,
        )


def samples_fast(self, t1: float, t0: float, y0: float, s0: float, jt_w: float, js: float) -> None:
    """Step 3 with the common case inlined on local variables: amplifier
    enabled, slider on a flank, brake off.  The same arithmetic, in the
    same order, as ``Amplifier.sample`` (ENABLED branch), ``frame.slider_force``,
    ``Workpiece.force``, ``ScrewSlider.step`` and ``ScrewSlider.peek``
    (contact): tests prove the trace equal to ``_samples`` bit for bit.
    Anything else (quick stop, brake, flight, following error, the
    watchdog) stores the state back and takes the reference path."""
    amp, sc, wk = self.amp, self.screw, self.work
    (h, ks, y_top, w_slider, w_ram, kp, ff, max_w, tmax, gain, ti, fe_lim,
     r_m, r_mm, eta1, J, hb, m_rh, a, b1, b2, hdt2, tau, fgr, fg) = self._fast_constants
    near = y0 < self._contact_above
    pending = amp.pending
    next_due = pending[0][0] if pending else INF
    n, u, fs, brake = self.n, self._u, self._fs, self._brake
    x, w, T, s, side = sc.x, sc.w, sc.T, sc.s, sc.side
    integ, ref_from, ref_to, ref_t0, ref_T = amp.integral, amp.ref_from, amp.ref_to, amp.ref_t0, amp.ref_T
    deadline = amp.deadline
    fast = amp.mode == ENABLED and side != 0
    q, yld = wk.plastic_mm, wk.yield_n
    while True:
        tn = n * h
        if u is None:
            if tn >= next_due:
                amp.integral = integ
                while pending and pending[0][0] <= tn:
                    amp.activate(*pending.popleft(), x, w)
                next_due = pending[0][0] if pending else INF
                integ, ref_from, ref_to, ref_t0, ref_T = amp.integral, amp.ref_from, amp.ref_to, amp.ref_t0, amp.ref_T
                deadline = amp.deadline
                fast = amp.mode == ENABLED and side != 0
            slow = not fast or tn > deadline
            if not slow:
                # Amplifier.sample, ENABLED
                dt = tn - ref_t0
                if dt < ref_T:
                    slope = (ref_to - ref_from) / ref_T
                    xr = ref_from + slope * dt
                else:
                    slope = 0.0
                    xr = ref_to
                e = xr - x
                if e > fe_lim or e < -fe_lim:
                    slow = True
                else:
                    # Workpiece.force
                    if near:
                        y_r = y0 + jt_w * (tn - t0) + js * (s - s0)
                        f = ks * (y_top - y_r - q)
                        if f <= 0.0:
                            f = 0.0
                        elif f > yld:
                            f = wk.force(y_r)
                            q, yld = wk.plastic_mm, wk.yield_n
                    else:
                        f = 0.0
                    fs = w_slider + (f - w_ram) * js
                    amp.x_ref = xr
                    wr = kp * e + ff * slope
                    if wr > max_w:
                        wr = max_w
                    elif wr < -max_w:
                        wr = -max_w
                    ew = wr - w
                    u = gain * (ew + integ / ti)
                    if u > tmax:
                        u = tmax
                        if ew < 0.0:
                            integ += ew * h
                    elif u < -tmax:
                        u = -tmax
                        if ew > 0.0:
                            integ += ew * h
                    else:
                        integ += ew * h
                    amp.w_ref = wr
                    brake = False
            if slow:
                amp.integral = integ
                sc.x, sc.w, sc.T, sc.s = x, w, T, s
                self._sample(tn, t0, y0, s0, jt_w, js)
                u, fs, brake = self._u, self._fs, self._brake
                integ, ref_from, ref_to, ref_t0, ref_T = amp.integral, amp.ref_from, amp.ref_to, amp.ref_t0, amp.ref_T
                deadline = amp.deadline
                q, yld = wk.plastic_mm, wk.yield_n
                fast = amp.mode == ENABLED and side != 0
        # the screw's load in contact (ScrewSlider.step/peek): this state's,
        # for the next step or, at the pulse, the partial step after the loop
        contact = side and not brake
        if contact:
            fr = fs * r_m
            sat = w  # / W_EPS = 1 rad/s
            if sat > 1.0:
                sat = 1.0
            elif sat < -1.0:
                sat = -1.0
            load = -fr + (eta1 * abs(fr) + fgr) * sat
        if (n + 1) * h > t1:
            break
        if contact:
            # ScrewSlider.step, contact
            d = T - u
            w1 = w + (u * h + d * b1 - load * h) / J
            x = x + w * h + (u * hdt2 + d * b2 - load * hdt2) / J
            T = u + d * a
            s = x * r_mm + side * hb
            if hb > 0.0:
                nn = m_rh * (w1 - w) - fs + fg * sat
                if (side > 0 and nn > 0.0) or (side < 0 and nn < 0.0):
                    side = sc.side = 0
                    sc.vs = w1 * r_mm
                    fast = False
            w = w1
            sc.locked = False
        else:
            sc.x, sc.w, sc.T, sc.s = x, w, T, s
            sc.step(u, fs, brake)
            x, w, T, s, side = sc.x, sc.w, sc.T, sc.s, sc.side
            fast = amp.mode == ENABLED and side != 0
        n += 1
        u = None
    amp.integral = integ
    sc.x, sc.w, sc.T, sc.s = x, w, T, s
    self.n, self._u, self._fs, self._brake = n, u, fs, brake
    # ScrewSlider.peek, contact
    dt = t1 - tn
    if contact and dt > 0.0:
        e = math.exp(-dt / tau)
        b1p = tau * (1.0 - e)
        hd2 = 0.5 * dt * dt
        d = T - u
        w1 = w + (u * dt + d * b1p - load * dt) / J
        x1 = x + w * dt + (u * hd2 + d * (tau * (dt - b1p)) - load * hd2) / J
        self.x_rad, self.servo_speed_rad_s, self.servo_torque_nm = x1, w1, u + d * e
        self.slider_mm = x1 * r_mm + side * hb
    else:
        self._peek(t1)
