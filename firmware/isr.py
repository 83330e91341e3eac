"""The interrupt service routine: one call per crank pulse (paper §4.3, Fig. 16).

``Isr.on_sensor_frame(data, now_us) -> bytes`` takes the SensorFrame payload
and its arrival time (wrapped int32 µs, passed in: no clock is read here) and
returns the ServoCommand payload that answers it.  Steps, in code order:

1. Sensor frame: E2E check (bus.e2e via the injected port), unpack the raw
   signals, CrankCount k and LinearCount y(k).  An E2E failure counts in the
   E2E window; the frame's data is not used (the command holds).
   Plausibility: EncoderFault, k within 0..n-1, k advanced by 1 (OK) or by
   2..15 (frames lost), |Δy| within the physical bound times the pulses
   since the last reading used (a jump: the frame is not used and is not the
   reference for the next; the crank count is followed on).  After a frame the sensor node flags (EncoderFault) or
   whose count is out of range, the next valid frame is the new reference.
   A crank count that fails the check (SensorPlausibility, not used) is
   never a reference, but the crank is followed past it (``crank_resync``):
   an in-sequence frame advances the reference count by one pulse, so after
   a one-frame glitch the next frame passes; RESYNC_FRAMES consecutive
   failing frames that agree with each other (in sequence, count +1, y
   within the jump bound) re-reference it.  FaultReset does not re-seed.
2. Table look-up (firmware/table_image.py, loaded and CRC-verified once;
   BadImage keeps the controller in INIT): r(k), u_c(k), g(k).
3. e(k) = r(k) − y(k) (saturating).  The PID (pid.py, eq. 14 with
   integral separation and piecewise gains by crank count) runs when
   RUNNING, in a closed mode and inside the working window; otherwise its
   output fades to 0 at its rate limit.  The output u (Q16 PID units,
   2**-S counts of punch correction) becomes slider command units with
   g(k) = ∂s/∂y: corr = u·g / 2**(32+S), one rounded 64-bit product.
   Smoothing (each off when its parameter is 0, params.py):
   - engagement from the open-loop offset: at engagement the error found
     there, e0, becomes an offset ``off`` (Q16 counts) that moves to 0 by
     ``engage_bleed`` per tick; the PID acts on e - round(off), so it starts
     on zero error and the open-loop offset is removed at a bounded rate
     instead of at the output's rate limit (the old engagement stepped the
     slider by up to 1 count x g, ~870 cu, per tick);
   - the fade outside the loop runs at ``fade_limit`` (pid.py);
   - the correction passes two first-order stages, c += (x - c)·a >> 16
     (a = ``corr_filter``, Q16; states cf1, cf2 in Q8 cu, the products in
     64 bits): the ±1-count dither of y and the PID's per-tick steps reach
     the amplifier as ramps, not as steps its speed feed-forward turns into
     torque.  The filter runs on every used tick, also with the loop open.
   - amplifier-lag lead (``ff_lead``, Q16 ticks; ``lead_table``, built once
     at configuration time, not in the interrupt): the amplifier's position
     loop (gain Kp, speed feed-forward FF) trails a target moving at v by
     (1 - FF) v / Kp, so the flash records carry u_c(k) + lead(k), lead(k) =
     ff_lead x (u_c(k+m) - u_c(k-m)) / 2m (the table is known ahead: a
     central difference over 2m = 16 pulses, no lag and 1/16 of the rounding
     noise of a one-pulse difference), ff_lead = (1 - FF) / (Kp T).  The open
     loop then sits on the plan and the PID engages on a small offset.
4. u_p(k) = u_c(k) + corr (ARMED feed-forward, RUNNING) or the held target
   (ARMED hold, FAULT safe state), limited to the slider rate (per crank
   pulse elapsed), then, towards a soft limit, to a step the servo can
   still stop inside it from (``approach``: s^2 <= 2 b (d - s), d the
   distance left to the limit minus a margin, b the amplifier's quick-stop
   deceleration per tick^2; docs/command-invariant.md), and clamped to the
   image's soft limits (a clamp latches SoftLimit).  The limit direction is
   fed back to the PID's anti-windup.
   Catch-up (``catch_accel``, Q8 cu/tick^2, and ``catch_speed``, Q8 cu/tick;
   off when 0): where the output starts following the plan from a held
   target (INIT, ARMED hold, FAULT: an Arm with the slider elsewhere, the
   re-arm after a FaultReset from the retract position), the target is
   u_c + corr + d.  The offset d starts at the held target's distance from
   the plan, with the slider standing (its speed relative to the plan:
   minus the plan's); then per tick its speed towards 0, v (Q8), grows by
   ``catch_accel`` while the offset can still stop in time (from v, stepping
   v/256 and braking by a per tick, it travels v (v + a) / 2a / 256 cu),
   holds, or brakes by it, at most ``catch_speed``; d steps by round(v/256)
   (at least 1 cu while approaching), and arrives (d = 0) when the step
   reaches it at <= 2a + 2 cu/tick, else goes through and turns back.  The
   rate limit and the approach above still bound the target; d is what they
   leave.  Without it the rate limit alone moves the slider to the plan at
   its full speed from rest: the servo rides its torque clamp, overshoots the
   plan by millimetres and the start interlock closed the loop on the way
   through (following_error).
   Following error |e| > limit for longer than the time latches a fault
   (RUNNING only).
5. Pack and E2E-protect the ServoCommand (``Isr.command``, the only place
   one is built, also for ``safe_command``): Enable, QuickStop,
   CrankCountEcho = the frame's CrankCount (every frame is answered; the
   plant's lockstep waits for the echo), TargetPosition = u_p(k).  By
   construction an enabled command's target is inside the soft limits: one
   outside is clamped to the limit and latches SoftLimit (FAULT).
6. One telemetry record (telemetry.py) with one ``pack_into``.

Parameter changes (firmware/param_store.py): the node stages a ``Shadow``
(gain tables and flash records built outside the interrupt) with
``stage``; step 3 swaps it in at the first tick whose loop is open, before
a pending mode change, by reference assignments only, and counts the swap
in ``param_swaps``.

ServoPosition (``on_servo_position``, after the node's E2E check) seeds the
target: it is used only when inside the soft limits and, while the last
command sent was enabled, within ``servo_pos_window_cu`` of that command's
target; while disabled (the servo held by its brake) it is confirmed, and
used, only within ``servo_pos_still_cu`` of the plausible one before.  The
supervisor arms only on a fresh confirmed one.

Output per state: INIT Enable 0 (target: the servo's reported position, so
the first enable is bumpless); ARMED Enable, feed-forward or hold; RUNNING
Enable, closed loop; FAULT Enable (+ QuickStop if configured) at the last
safe target, or (``safe_state: retract``) moving from it at the slider rate
limit, one step per tick, to ``retract_cu``: the image's u_c extreme on the
side that raises the punch (min u_c where g = ds/dy < 0), a slider position
the plan visits, from which the punch's stroke clears the die whatever the
crank does.  ``safe_command`` is the same step without a sensor frame (the
node calls it when frames stop in FAULT).  A pending Start becomes RUNNING at the end of the first ARMED
tick whose target is the unclamped feed-forward (no rate clamp, the catch-up
done) and whose |e| is within the following-error limit (supervisor.py,
start interlock).

Integer arithmetic only, and no object is created in this path beyond
Python's own ints and the returned payload (the codec's and the E2E
port's work is the bus layer's): tests/firmware/test_firmware_nofloat.py checks the
modules' syntax and runs every state value against int32.  The
saturations are fixed.py's, written in line for speed.
"""

from __future__ import annotations

from . import faults as F
from . import telemetry as T
from .params import MODES, ControllerParams
from .fixed import INT32_MAX, INT32_MIN, isqrt64
from .param_store import Shadow
from .pid import Pid
from .supervisor import ARMED, FAULT, INIT, RUNNING, Supervisor

MODE_OPEN = MODES["open_loop"]
MODE_P = MODES["p"]
MODE_PD = MODES["pd"]
MODE_PID = MODES["pid"]
MODE_PIECEWISE = MODES["piecewise"]

RECORD_SIZE = T.SIZE
F_USED, F_LOOP, F_SLIDER_RATE = T.F_USED, T.F_LOOP, T.F_SLIDER_RATE
F_SOFT_MAX, F_SOFT_MIN, F_ENABLE, F_QUICKSTOP = T.F_SOFT_MAX, T.F_SOFT_MIN, T.F_ENABLE, T.F_QUICKSTOP
F_E2E, F_PLAUS, F_JUMP, F_FERR, F_SOFT = F.E2E, F.SENSOR_PLAUSIBILITY, F.ENCODER_JUMP, F.FOLLOWING_ERROR, F.SOFT_LIMIT

#: consecutive, mutually consistent frames that fail the crank-count check and
#: re-reference it (Isr.crank_resync)
RESYNC_FRAMES = 8

#: distances and steps beyond this (cu, 1280 mm of slider) count as this in
#: Isr.approach: its 64-bit products stay exact
APPROACH_CAP = 1 << 24

#: on_servo_position results: confirmed and used, outside the soft limits, away from the
#: commanded target, not confirmed (disabled: moved from the previous one; not used)
POS_OK, POS_RANGE, POS_DISAGREE, POS_UNCONFIRMED = 0, 1, 2, 3


class Ports:
    """The bus layer as the ISR sees it (plugged in by firmware/ports.py).

    check(data) -> int         E2E status of a SensorFrame payload
    unpack(data) -> tuple      raw SensorFrame signals in DBC order
    pack(*raw) -> bytes        ServoCommand payload from raw signals (DBC order)
    protect(bytearray) -> same alive counter and CRC written in place
    ok, some_lost              the statuses whose data may be used; every
                               status > some_lost is an error (bus.e2e order)
    """

    __slots__ = ("check", "unpack", "pack", "protect", "ok", "some_lost")

    def __init__(self, check, unpack, pack, protect, ok: int, some_lost: int) -> None:
        self.check = check
        self.unpack = unpack
        self.pack = pack
        self.protect = protect
        self.ok = ok
        self.some_lost = some_lost


def gain_tables(params: ControllerParams, mode: int) -> tuple[tuple[int, ...], ...]:
    """(kp, ki, kd, eps) per segment for a mode (configuration time)."""
    if mode == MODE_PIECEWISE:
        segs = params.segments
    else:
        segs = (params.fixed,)
    kp = tuple(s.kp for s in segs)
    ki = tuple(s.ki if mode in (MODE_PID, MODE_PIECEWISE) else 0 for s in segs)
    kd = tuple(s.kd if mode in (MODE_PD, MODE_PID, MODE_PIECEWISE) else 0 for s in segs)
    eps = tuple(s.eps for s in segs)
    return kp, ki, kd, eps


def segment_table(params: ControllerParams, n: int) -> bytes:
    """Segment index of every crank count (piecewise mode)."""
    out = bytearray(n)
    starts = [s.from_count for s in params.segments]
    j = 0
    for k in range(n):
        while j + 1 < len(starts) and k >= starts[j + 1]:
            j += 1
        out[k] = j
    return bytes(out)


def window_table(image, n: int, always: bool) -> bytes:
    """1 where the loop may close: the image's working window (cyclic), or
    everywhere."""
    if always:
        return bytes([1]) * n
    a, b = image.window_start_k, image.window_end_k
    return bytes(1 if ((a <= k <= b) if a <= b else (k >= a or k <= b)) else 0 for k in range(n))


class Isr:
    """The controller's interrupt: state, tables and the per-pulse routine."""

    #: configuration constants that are int64 in C (the rounding addend of
    #: the 64-bit correction product); everything else is int32
    INT64_CONSTANTS = ("half",)

    __slots__ = (
        # configuration and tables (flash)
        "params", "n", "ref", "uc", "gain", "win", "seg", "tab", "tables", "gains",
        "smin", "smax", "rate", "shift", "half", "jump", "ferr_limit", "ferr_time_us",
        "stop_decel", "stop_ceil", "stop_margin",
        "e2e_mask", "e2e_max", "armed_hold", "quick_stop", "retract", "retract_cu", "ports",
        "check", "unpack", "pack", "protect", "ok", "some_lost", "tx",
        # collaborators
        "sup", "faults", "pid", "ring", "rec",
        # state
        "mode", "seq", "k_prev", "y_prev", "ky_prev", "have_prev", "up_prev", "up_valid", "loop_was_on",
        "ext_sat", "e2e_hist", "ferr_on", "ferr_t0", "servo_actual", "servo_actual_valid",
        "last_e", "last_arrival", "image_ok", "cmd_enabled", "pos_window", "pos_still",
        "pos_candidate", "pos_candidate_valid",
        # crank-count resynchronisation (crank_resync): candidate chain, resyncs done
        "resync_k", "resync_y", "resync_n", "crank_resyncs",
        # smoothing (step 3): offset bleed, correction filter
        "bleed", "filt", "off", "cf1", "cf2",
        # catch-up (step 4): acceleration, speed; the output follows the plan, offset, speed
        "catch_accel", "catch_speed", "follow", "catch_off", "catch_v",
        # parameter changes (firmware/param_store.py): staged shadow, swaps done
        "shadow", "param_swaps",
    )

    def __init__(self, image, params: ControllerParams, sup: Supervisor, ring: T.Ring, ports: Ports) -> None:
        self.params = params
        self.sup = sup
        self.faults = sup.faults
        self.ring = ring
        self.rec = T.RECORD.pack_into
        self.ports = ports
        self.check, self.unpack, self.pack, self.protect = ports.check, ports.unpack, ports.pack, ports.protect
        self.ok, self.some_lost = ports.ok, ports.some_lost
        self.tx = bytearray(8)   # ServoCommand mailbox
        self.image_ok = image is not None
        n = image.n if image is not None else 1
        self.n = n
        if image is not None:
            self.ref, self.uc, self.gain = image.ref, image.uc, image.gain
            self.smin, self.smax = image.slider_min_cu, image.slider_max_cu
            self.win = window_table(image, n, params.pid_always)
        else:  # no image: INIT forever, outputs disabled
            self.ref = self.uc = self.gain = (0,)
            self.smin, self.smax = INT32_MIN, INT32_MAX
            self.win = bytes(1)
        self.seg = segment_table(params, n)
        # one flash record per crank count: r, u_c, g, and 0 outside the
        # window / 1 + piecewise segment inside (C: struct of 3 int32 + uint8)
        self.tab = tuple(zip(self.ref, lead_table(self.uc, params.ff_lead), self.gain,
                             (self.seg[k] + 1 if self.win[k] else 0 for k in range(n)))) if image is not None \
            else ((0, 0, 0, 0),)
        self.tables = {m: gain_tables(params, m) for m in MODES.values()}
        self.rate = params.slider_rate_cu
        self.shift = 32 + params.output_shift
        self.half = 1 << (self.shift - 1)
        self.jump = params.jump_counts
        self.ferr_limit = params.ferr_limit
        self.ferr_time_us = params.ferr_time_us
        self.stop_decel = params.stop_decel           # Q16 cu/tick^2 (0: no approach limit)
        self.stop_ceil = (params.stop_decel + 0xFFFF) >> 16
        self.stop_margin = params.stop_margin_cu
        self.e2e_mask = (1 << params.e2e_window) - 1
        self.e2e_max = params.e2e_max_errors
        self.armed_hold = params.armed_hold
        self.quick_stop = 1 if params.safe_quick_stop else 0
        self.retract = 1 if params.safe_retract and image is not None else 0
        self.retract_cu = retract_target(image) if image is not None else 0
        self.pid = Pid(params.u_limit, params.du_limit, params.fade_limit)
        self.bleed = params.engage_bleed
        self.filt = params.corr_filter
        self.off = 0            # Q16 counts: the engagement offset still to remove
        self.cf1 = 0            # Q8 cu: correction filter stages
        self.cf2 = 0
        self.catch_accel = params.catch_accel
        self.catch_speed = params.catch_speed
        self.follow = False     # the last target sent followed the plan (ARMED feed-forward, RUNNING)
        self.catch_off = 0      # cu: the catch-up offset of that target from the plan
        self.catch_v = 0        # Q8 cu per tick: its speed towards 0 (< 0: away)
        self.set_mode(params.mode)
        self.seq = 0
        self.k_prev = 0
        self.ky_prev = 0          # crank count of y_prev (the last reading used)
        self.y_prev = 0
        self.have_prev = False
        self.resync_k = 0         # the last frame that failed the crank-count check ...
        self.resync_y = 0
        self.resync_n = 0         # ... and how many consecutive ones agree with each other
        self.crank_resyncs = 0
        self.up_prev = 0
        self.up_valid = False
        self.loop_was_on = False
        self.ext_sat = 0
        self.e2e_hist = 0
        self.ferr_on = False
        self.ferr_t0 = 0
        self.servo_actual = 0
        self.servo_actual_valid = False
        self.cmd_enabled = 0          # the last ServoCommand sent had Enable = 1
        self.pos_window = params.servo_pos_window_cu
        self.pos_still = params.servo_pos_still_cu
        self.pos_candidate = 0        # the last plausible ServoPosition (confirmed or not)
        self.pos_candidate_valid = False
        self.last_e = 0
        self.last_arrival = 0
        self.shadow = None
        self.param_swaps = 0

    # -- outside the interrupt ---------------------------------------------------
    def set_mode(self, mode: int) -> None:
        """Switch the closed-loop mode (call only while the loop is open)."""
        self.mode = mode
        kp, ki, kd, eps = self.tables[mode]
        self.gains = tuple(zip(kp, ki, kd, eps))

    def build_shadow(self, params: ControllerParams):
        """Everything a parameter change swaps in, built now (outside the
        interrupt) for ``params``: gain tables of every mode, segment table
        and flash records.  Pass the result to ``stage``."""
        seg = segment_table(params, self.n)
        tab = self.tab
        if seg != self.seg and self.image_ok:
            win = self.win
            tab = tuple((r, uc, g, (seg[k] + 1 if win[k] else 0))
                        for k, (r, uc, g, _w) in enumerate(self.tab))
        tables = {m: gain_tables(params, m) for m in MODES.values()}
        gains = {m: tuple(zip(*t)) for m, t in tables.items()}
        return Shadow(params=params, tables=tables, gains=gains, seg=seg, tab=tab)

    def stage(self, shadow) -> None:
        """Hand a shadow to the interrupt; it swaps it in when the loop is
        open (a later stage before that replaces it)."""
        self.shadow = shadow

    def retract_step(self, up: int, steps: int) -> int:
        """The FAULT retract: from ``up`` towards ``retract_cu`` by at most
        ``steps`` slider-rate steps (int32: both ends are inside the soft
        limits -- ``up`` is a target ``command`` sent or a servo position
        ``on_servo_position`` range-checked -- so no sum leaves them)."""
        goal = self.retract_cu
        if self.stop_decel:
            # one tick after the other along the approach limit (steps > 1:
            # the frameless safe command after frames stopped)
            rate = self.rate
            while steps > 0 and up != goal:
                nxt = up + rate if goal - up > rate else (up - rate if up - goal > rate else goal)
                up = self.approach(up, nxt)
                steps -= 1
            return up
        lim = self.rate * steps
        if goal - up > lim:
            return up + lim
        if up - goal > lim:
            return up - lim
        return goal

    def approach(self, up: int, target: int) -> int:
        """The step from ``up`` (the target sent last) to ``target``, limited
        where it moves towards a soft limit so that the servo, if it had to
        stop now at ``stop_decel`` (b, Q16 cu/tick^2: the amplifier's quick
        stop, the weakest stop it makes), stops ``stop_margin`` (m) inside:
        with d = limit - m - up the distance left, the step s is at most
        isqrt(2 b d) - ceil(b), so s^2 <= 2 b (d - s) -- the speed after the
        step can still be braked before the limit.  Steps away from the
        limits are not touched.  d and s count at most APPROACH_CAP (the
        products stay within 64 bits); d <= 0 (already in the margin): no
        step towards the limit."""
        s = target - up
        if s > 0:
            d = self.smax - self.stop_margin - up
        elif s < 0:
            d = up - self.smin - self.stop_margin
            s = -s
        else:
            return target
        if d <= 0:
            return up
        if d > APPROACH_CAP:
            d = APPROACH_CAP
        x = (self.stop_decel * d) >> 15               # 2 b d, cu^2 (b Q16)
        c = self.stop_ceil
        if s <= APPROACH_CAP and (s + c) * (s + c) <= x:
            return target
        m = isqrt64(x) - c
        if m <= 0:
            return up
        return up + m if target > up else up - m

    def safe_command(self, steps: int, now_us: int):
        """The FAULT safe state without a sensor frame (the node's timer when
        frames stop): the target moves ``steps`` slider-rate steps towards
        ``retract_cu`` (retract) or holds, with the configured QuickStop,
        echoing the last crank count used.  Returns the ServoCommand payload
        (the mailbox, as on_sensor_frame); no telemetry record (no tick)."""
        up = self.up_prev if self.up_valid else (self.servo_actual if self.servo_actual_valid else self.retract_cu)
        target = self.retract_step(up, steps) if self.retract else up
        self.command(1, self.quick_stop, self.k_prev, target, now_us)
        return self.tx

    def crank_resync(self, k: int, y: int, in_sequence: bool, now_us: int) -> None:
        """Follow the crank past a frame that failed the crank-count check
        (not used; SensorPlausibility latched by the caller), so one glitch
        cannot leave the reference stale and every later frame failing.

        * In sequence (E2E OK: exactly one frame since the last), the crank
          moved one pulse whatever count the frame carried: the reference
          count advances by one (``k_prev``, ``last_arrival``), the y
          reference stays.  After a one-frame glitch the next frame passes.
        * A count that has really moved (the sensor re-referenced): the
          failing frames form a chain -- each in sequence, its count one
          after the one before and its y within ``jump`` of the one before.
          The RESYNC_FRAMES-th frame of a chain becomes the reference (k, y;
          not used itself), the next frame is checked against it.  A frame
          that passes the check ends a chain.  No jump is ever used as
          motion: a glitch is never the reference of a frame that is used."""
        n = self.n
        if in_sequence:
            kk = self.k_prev + 1
            self.k_prev = 0 if kk >= n else kk
            self.last_arrival = now_us
        kc = self.resync_k + 1
        if kc >= n:
            kc = 0
        dy = y - self.resync_y
        if self.resync_n and in_sequence and k == kc and -self.jump <= dy <= self.jump:
            self.resync_n += 1
        else:
            self.resync_n = 1
        self.resync_k = k
        self.resync_y = y
        if self.resync_n >= RESYNC_FRAMES:
            self.k_prev = k
            self.ky_prev = k
            self.y_prev = y
            self.last_arrival = now_us
            self.resync_n = 0
            if self.crank_resyncs < INT32_MAX:
                self.crank_resyncs += 1

    def command(self, enable: int, qs: int, k: int, target: int, now_us: int) -> int:
        """Build the ServoCommand in the mailbox ``tx`` -- the one place a
        command is built -- and return the target it carries.

        Invariant, by construction: an enabled command's target is inside
        the image's soft limits.  A target outside them is clamped to the
        limit it crossed and latches SoftLimit (ARMED/RUNNING -> FAULT, with
        the configured QuickStop from this command on).  The tick's own
        clamp (step 4) keeps every planned target inside and every held
        target was sent, so this fires only for a target seeded from outside
        that slipped past its checks.  The target sent becomes ``up_prev``;
        an enabled one is where the next rate limit, hold or retract starts,
        after a disabled one (INIT) the next enabled command starts from the
        servo position confirmed last (``up_valid`` False: bumpless).  (The
        approach to the limits, ``approach``, is applied where a target
        moves: the tick's step 4 and ``retract_step``, per tick elapsed;
        every other enabled command holds the last target.)"""
        if enable and (target > self.smax or target < self.smin):
            target = self.smax if target > self.smax else self.smin
            self.sup.latch(F_SOFT, k, now_us)
            if self.sup.state == FAULT:
                qs = self.quick_stop
        self.up_prev = target
        self.up_valid = enable == 1
        self.cmd_enabled = enable
        out = self.tx
        out[:] = self.pack(0, 0, enable, qs, k, target)
        self.protect(out)
        return target

    def on_servo_position(self, actual_cu: int, now_us: int) -> int:
        """A ServoPosition (0x282) ActualPosition that passed its E2E check
        (the node's), arriving at now_us.  Plausible: inside the image's
        soft limits and, while the last command sent was enabled, within
        ``servo_pos_window_cu`` of its target (the servo follows what it is
        commanded).  Confirmed: commanded and in agreement, or, the servo
        disabled (on its brake: it stands still), within
        ``servo_pos_still_cu`` of the plausible one before -- so one
        corrupted or spoofed frame is never used.  A confirmed one becomes
        the servo position (where INIT holds the target and the first enabled
        command starts) and the supervisor's freshness stamp, which arming
        needs; an unconfirmed one only withdraws the stamp; a rejected one
        changes nothing.  Returns POS_OK, POS_RANGE, POS_DISAGREE or
        POS_UNCONFIRMED."""
        if actual_cu > self.smax or actual_cu < self.smin:
            return POS_RANGE
        if self.cmd_enabled:
            d = actual_cu - self.up_prev
            if d > self.pos_window or -d > self.pos_window:
                return POS_DISAGREE
            confirmed = True
        else:
            d = actual_cu - self.pos_candidate
            confirmed = self.pos_candidate_valid and -self.pos_still <= d <= self.pos_still
        self.pos_candidate = actual_cu
        self.pos_candidate_valid = True
        if not confirmed:
            self.sup.withdraw_servo_position()
            return POS_UNCONFIRMED
        self.servo_actual = actual_cu
        self.servo_actual_valid = True
        self.sup.on_servo_position(now_us)
        return POS_OK

    # -- the interrupt -------------------------------------------------------------
    def on_sensor_frame(self, data, now_us: int):
        """Answer one SensorFrame payload arriving at now_us (wrapped int32
        µs).  Returns the ServoCommand payload in the ISR's transmit buffer
        (a preallocated bytearray, like a CAN mailbox: the next call
        overwrites it, so send or copy it first; can.Message copies)."""
        sup = self.sup
        pid = self.pid
        status = self.check(data)
        (_crc, _alive, _index, enc_fault, k, _rev, y) = self.unpack(data)
        used = status <= self.some_lost          # OK or OK_SOME_LOST (bus.e2e order)
        # E2E window: one bit per frame, 1 = failed
        hist = ((self.e2e_hist << 1) | (0 if used else 1)) & self.e2e_mask
        self.e2e_hist = hist
        if hist and hist.bit_count() > self.e2e_max:
            sup.latch(F_E2E, k, now_us)
        # 1. plausibility of a frame that passed E2E
        dk = 1
        flags = 0
        if used:
            if not self.image_ok:
                used = False                    # no tables (BadImage, INIT): nothing to check the frame against
            elif enc_fault or k >= self.n:
                sup.latch(F_PLAUS, k, now_us)
                used = False
                # the sensor node says its readings are not to be trusted: the
                # next frame it sends without EncoderFault is the new reference
                # (else every later frame fails the crank-count step from the
                # stale one, and no FaultReset can recover the sensor path)
                self.have_prev = False
            elif self.have_prev:
                dk = k - self.k_prev
                if dk < 0:
                    dk += self.n
                if dk != 1 and (status == self.ok or dk < 1 or dk > 15):
                    sup.latch(F_PLAUS, k, now_us)
                    used = False
                    self.crank_resync(k, y, status == self.ok, now_us)
                else:
                    self.resync_n = 0
                    # the punch moves at most `jump` counts per crank pulse since
                    # the last reading used (dky pulses ago)
                    dky = k - self.ky_prev
                    if dky <= 0:
                        dky += self.n
                    dy = y - self.y_prev
                    if dy > self.jump * dky or -dy > self.jump * dky:
                        # a reading the punch cannot have produced: not used, and
                        # not the reference for the next one; the crank count was
                        # fine, so the crank is still followed
                        sup.latch(F_JUMP, k, now_us)
                        used = False
                        self.k_prev = k
                        self.last_arrival = now_us
                    elif dk == 1:
                        dt = (now_us - self.last_arrival) & 0xFFFFFFFF
                        if 0 < dt <= INT32_MAX:
                            # crank-pulse period EMA, weight 1/8 (arithmetic shift: floor)
                            p = sup.period_us
                            sup.period_us = dt if p == 0 else p + ((dt - p) >> 3)
            if used:
                self.k_prev = k
                self.ky_prev = k
                self.y_prev = y
                self.last_arrival = now_us
                sup.sensor_last_us = now_us
                sup.last_k = k
                if not self.have_prev:
                    self.have_prev = True
                    sup.sensor_seen = True
                flags = F_USED
        state = sup.state                       # a latch above may have moved it to FAULT
        up_prev = self.up_prev
        # 2.-3. table look-up, error, PID, correction
        r = uc = g = e = corr = seg = 0
        if used and self.image_ok:
            r, uc, g, w = self.tab[k]
            e = r - y
            if not INT32_MIN <= e <= INT32_MAX:
                e = INT32_MAX if e > 0 else INT32_MIN
            self.last_e = e
            if w and state == RUNNING and self.mode != MODE_OPEN:
                if self.mode == MODE_PIECEWISE:
                    seg = w - 1
                ee = e
                if self.bleed:
                    if not self.loop_was_on:
                        # engage on the open-loop offset (|e| <= ferr limit: fits Q16)
                        self.off = (e if -32767 <= e <= 32767 else (32767 if e > 0 else -32767)) << 16
                    off = self.off
                    b = self.bleed
                    off = off - b if off > b else (off + b if off < -b else 0)
                    self.off = off
                    ee = e - ((off + 0x8000) >> 16)
                if not self.loop_was_on:
                    pid.start(ee)
                    self.loop_was_on = True
                kp, ki, kd, eps = self.gains[seg]
                u = pid.step(ee, kp, ki, kd, eps, self.ext_sat)
                flags |= pid.flags | F_LOOP
            else:
                self.loop_was_on = False
                u = pid.fade()
                sh = self.shadow
                if sh is not None:
                    # parameter change: swap the shadow in (loop open: bumpless)
                    self.params = sh.params
                    self.tables = sh.tables
                    self.seg = sh.seg
                    self.tab = sh.tab
                    self.gains = sh.gains[self.mode]
                    self.shadow = None
                    self.param_swaps = (self.param_swaps + 1) & INT32_MAX
                if sup.mode_request >= 0:
                    self.set_mode(sup.mode_request)
                    sup.mode_request = -1
            if u:
                # corr = u * g / 2**(32+S), rounded half away from zero, saturated
                c = u * g
                c = (c + self.half) >> self.shift if c >= 0 else -((self.half - c) >> self.shift)
                if not INT32_MIN <= c <= INT32_MAX:
                    c = INT32_MAX if c > 0 else INT32_MIN
                corr = c
            a = self.filt
            if a:
                # two first-order stages in Q8 cu (|corr| < 2**23: u_limit x g), 64-bit products
                c1 = self.cf1
                c1 += ((corr << 8) - c1) * a >> 16
                c2 = self.cf2
                c2 += (c1 - c2) * a >> 16
                self.cf1 = c1
                self.cf2 = c2
                corr = (c2 + 0x80) >> 8
            # following error (RUNNING only)
            if state == RUNNING and (e > self.ferr_limit or -e > self.ferr_limit):
                if not self.ferr_on:
                    self.ferr_on = True
                    self.ferr_t0 = now_us
                elif ((now_us - self.ferr_t0) & 0xFFFFFFFF) > self.ferr_time_us:
                    sup.latch(F_FERR, k, now_us)
                    state = sup.state
            elif self.ferr_on:
                self.ferr_on = False
        # 4. the slider target
        if not self.up_valid:
            # Nothing enabled sent yet, or the last command was disabled
            # (INIT): the rate limit starts where the servo is, else on the
            # plan -- never at 0.
            up_prev = self.servo_actual if self.servo_actual_valid else uc
        enable = 1
        qs = 0
        ext = 0
        if state == RUNNING or (state == ARMED and (not self.armed_hold or sup.start_pending)):
            if used:
                want = uc + corr
                if not INT32_MIN <= want <= INT32_MAX:
                    want = INT32_MAX if want > 0 else INT32_MIN
                target = want
                ca = self.catch_accel
                if ca:
                    # catch-up: the plan plus an offset d that goes to 0 at bounded
                    # acceleration and speed relative to the plan
                    if not self.follow:
                        # the output starts following here, from a held target: the
                        # slider stands, so the offset starts at minus the plan's
                        # speed (v: its speed towards d = 0, Q8)
                        d = up_prev - want
                        d = d if INT32_MIN <= d <= INT32_MAX else (INT32_MAX if d > 0 else INT32_MIN)
                        rel = self.tab[k - 1][1] - uc
                        v = -rel if d > 0 else rel
                        v = (v if -(1 << 22) <= v <= 1 << 22 else (1 << 22 if v > 0 else -(1 << 22))) << 8
                        self.catch_off = d
                        self.catch_v = v if d else 0
                        self.follow = True
                        target = up_prev if d else want     # this tick the slider stands
                    elif self.catch_off:
                        d = self.catch_off
                        m = d if d > 0 else -d
                        v = self.catch_v
                        # the fastest speed from which the offset still stops in time: from
                        # v, stepping v/256 and braking by a per tick it travels
                        # v (v + a) / 2a / 256 cu (Q16 compare with 2 a m)
                        reach = ca * m << 9
                        if v < 0:                   # moving away: turn
                            v += ca
                        elif (v + ca) * (v + ca + ca) <= reach:
                            v += ca
                        elif v * (v + ca) > reach:  # brake (creep on at a, so it ends)
                            v = v - ca if v > ca + ca else ca
                        vs = self.catch_speed
                        if v > vs:
                            v = v - ca if v - ca > vs else vs
                        step = (v + 0x80) >> 8
                        if step == 0 and v > 0:     # at least 1 cu while approaching: it ends
                            step = 1
                        if step < m:
                            d = d - step if d > 0 else d + step
                        elif v <= ca + ca + 512:    # arrived: within 2 a + 2 cu/tick of the plan's speed
                            d = 0
                            v = 0
                        else:                       # too fast to stop: through the plan, turn back
                            m = step - m if step > m else 1
                            d = -m if d > 0 else m
                            v = -v
                        self.catch_v = v
                        target = want + d
                        if not INT32_MIN <= target <= INT32_MAX:
                            target = INT32_MAX if target > 0 else INT32_MIN
            else:
                target = up_prev
            lim = self.rate * dk
            if target - up_prev > lim:
                target = up_prev + lim
                flags |= F_SLIDER_RATE
                ext = 1
            elif up_prev - target > lim:
                target = up_prev - lim
                flags |= F_SLIDER_RATE
                ext = -1
            if self.stop_decel:
                t = self.approach(up_prev, target)
                if t != target:
                    flags |= F_SLIDER_RATE
                    ext = 1 if target > up_prev else -1
                    target = t
            if used and self.catch_accel:
                d = target - want                   # what the rate limit and the approach left of the catch-up
                self.catch_off = d if INT32_MIN <= d <= INT32_MAX else (INT32_MAX if d > 0 else INT32_MIN)
            if target > self.smax:
                target = self.smax
                flags |= F_SOFT_MAX
                ext = 1
                sup.latch(F_SOFT, k, now_us)
            elif target < self.smin:
                target = self.smin
                flags |= F_SOFT_MIN
                ext = -1
                sup.latch(F_SOFT, k, now_us)
            if sup.state == FAULT:              # latched this tick: safe state now
                if not flags & (F_SOFT_MAX | F_SOFT_MIN):
                    target = up_prev            # the clamped target is safe; else the last one
                qs = self.quick_stop
                ext = 0
        elif state == ARMED or state == FAULT:
            # ARMED hold, or the FAULT safe state: the last target sent, inside
            # the soft limits (an enabled one by Isr.command, the INIT one a
            # range-checked servo position)
            self.follow = False
            target = up_prev
            if state == FAULT:
                qs = self.quick_stop
                if self.retract:                # towards retract_cu, inside the soft limits
                    target = self.retract_step(up_prev, 1)
        else:                                   # INIT: disabled, target where the servo is
            self.follow = False
            enable = 0
            if self.servo_actual_valid:
                target = self.servo_actual
            elif used and self.image_ok:
                target = uc
            else:
                target = up_prev
        # start interlock: the slider command is on the plan and |e| in limit
        if (state == ARMED and sup.start_pending and used and self.image_ok and not flags & F_SLIDER_RATE
                and not self.catch_off and -self.ferr_limit <= e <= self.ferr_limit):
            sup.go_running()
        # anti-windup feedback in PID direction: g < 0 flips it
        self.ext_sat = -ext if g < 0 else ext
        if enable:
            flags |= F_ENABLE
        if qs:
            flags |= F_QUICKSTOP
        # 5. the answer, echoing the frame's crank count (Isr.command: the
        # soft limits hold by construction)
        sent = self.command(enable, qs, k, target, now_us)
        if sent != target:
            flags |= (F_SOFT_MAX if target > sent else F_SOFT_MIN) | (F_QUICKSTOP if self.quick_stop else 0)
            target = sent
        out = self.tx
        # 6. telemetry
        ring = self.ring
        head = ring.head
        seq = self.seq
        self.rec(ring.buf, head * RECORD_SIZE, seq, now_us, k, r, y, e,
                 pid.p, pid.i, pid.d, pid.u, corr, uc, target, flags,
                 sup.state | (self.mode << 4) | (seg << 8), self.faults.flags, status, 0, 0, sup.period_us)
        head += 1
        ring.head = 0 if head == ring.capacity else head
        ring.written = (ring.written + 1) & 0x7FFFFFFF
        self.seq = seq + 1 if seq < INT32_MAX else 0
        return out


LEAD_HALF_SPAN = 8


def lead_table(uc, ff_lead: int) -> tuple[int, ...]:
    """u_c(k) + lead(k) (configuration time, module step 3): lead(k) =
    ff_lead (Q16 ticks) x (u_c(k+m) - u_c(k-m)) / 2m, rounded half up,
    m = LEAD_HALF_SPAN, cyclic.  ff_lead = 0: u_c unchanged."""
    if not ff_lead:
        return tuple(uc)
    n, m = len(uc), LEAD_HALF_SPAN
    den = 2 * m << 16
    return tuple(uc[k] + (((uc[(k + m) % n] - uc[(k - m) % n]) * ff_lead + den // 2) // den) for k in range(n))


def retract_target(image) -> int:
    """The die-safe slider target of an image (configuration time): the u_c
    extreme that raises the punch -- min u_c when the slider-per-punch gain
    g(k) = ds/dy is negative (the linkage of docs/press-model.md: larger s, lower
    punch, everywhere), max u_c when it is positive -- inside the soft limits."""
    neg = sum(1 for v in image.gain if v < 0)
    t = min(image.uc) if 2 * neg >= len(image.gain) else max(image.uc)
    return max(image.slider_min_cu, min(image.slider_max_cu, t))


def make_controller(image, params: ControllerParams, ports: Ports, *, ring_records: int | None = None) -> Isr:
    """Registry + supervisor + telemetry ring + ISR for an image (None: the
    image failed to load; the controller stays in INIT with BadImage)."""
    registry = F.FaultRegistry()
    sup = Supervisor(params, registry, image_ok=image is not None)
    ring = T.Ring(ring_records or params.ring_records)
    return Isr(image, params, sup, ring, ports)
