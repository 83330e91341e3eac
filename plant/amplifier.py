"""The slider servo's amplifier (MR-J2S class): its own digital loops.

Paper Fig. 15: the current and speed loops are inside the amplifier; the
controller outside sends a position target per crank pulse.  The amplifier
runs at a fixed sample period h (``amplifier.sample_us``).  Positions are
motor angles in rad (1 servo command unit = 2 pi / units_per_motor_rev rad).

Steps of one sample at time t_n (``Amplifier.sample``), in the order run:
  1. Commands whose arrival time is <= t_n take effect, oldest first
     (``activate``): the state machine below, and for an enabled amplifier a
     new reference ramp from the current reference to the target, lasting the
     measured interval between command arrivals (the pulse-train / cyclic
     position interface: linear interpolation over one command period).
  2. Command watchdog: no valid command for ``command_timeout_ms`` while
     enabled -> quick stop, fault CommandTimeout.
  3. Position loop: x_ref(t_n) on the ramp, droop e = x_ref - x;
     |e| > following_error_limit -> quick stop, fault FollowingError;
        w_ref = Kp e + FF dx_ref/dt,  clamped to +-max speed.
     Quick stop: w_ref ramps to 0 at the quick-stop deceleration from the
     motor's actual speed (not from the speed reference, which a far target
     saturates at the maximum speed: ramping down from there would first
     accelerate the motor), then the position where it stopped is held
     (w_ref = Kp (x_hold - x)).
  4. Speed PI: T* = J Kv (e_w + integral(e_w) / Ti), e_w = w_ref - w, clamped
     to +-max torque; the integral stops while the output saturates in the
     direction of the error (conditional integration, no windup).
  5. The torque command goes to the current loop, a first-order lag of
     ``current_lag_ms`` integrated with the mechanics (plant/servo_motor.py).
  Disabled: no torque, the holding brake is engaged (plant/servo_motor.py).

Command conflicts (``command_fault``, decided by plant/node.py): quick stop
with FaultCode CommandRejected, as for the watchdog.

Software stroke limits (``accepts``): a target outside the slider's soft
limits (``servo_command.slider_min_mm .. slider_max_mm``, in servo command
units as the planner rounds them for the image: ceil / floor) is refused
before it reaches the loops; the node counts it (ServoStatus
RejectedCommands) and the amplifier keeps its last target.  The targets
taken are tracked (``target_min_cu`` / ``target_max_cu``) for the fault
scenarios' invariant.

State machine (CiA 402 flavoured): DISABLED --Enable--> ENABLED;
ENABLED --QuickStop, timeout or following error--> QUICK_STOP;
ENABLED --not Enable--> DISABLED; QUICK_STOP --a command with Enable = 0 and
QuickStop = 0--> DISABLED (clears the fault); from there Enable again.  A
fault found while DISABLED (a command conflict: ``command_fault``) sets the
FaultCode only, and the next command with Enable = 0 and QuickStop = 0 clears
it the same way (without that an alarm raised in DISABLED stood for good).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from core.units import cu_per_mm

DISABLED, ENABLED, QUICK_STOP = 0, 1, 2

# ServoStatus.FaultCode values (config/press.dbc, VAL_ 386 FaultCode)
FAULT_NONE = 0
FAULT_COMMAND_TIMEOUT = 1
FAULT_COMMAND_REJECTED = 2
FAULT_FOLLOWING_ERROR = 5

#: The longest interpolation ramp (s): a command after a long silence is
#: reached in this time rather than over the whole silence.
MAX_RAMP_S = 0.010


def _units_per_mm(machine) -> float:
    """Servo command units per mm of slider (planner/plan.py's conversion)."""
    return cu_per_mm(machine.servo_command.units_per_motor_rev, machine.ballscrew.lead_mm)


@dataclass(frozen=True)
class AmplifierParams:
    sample_s: float
    kp: float                  # 1/s, position loop
    ff: float                  # speed feed-forward gain 0..1
    kv: float                  # rad/s, speed loop gain
    ti: float                  # s, speed integral time
    inertia: float             # kg m^2, the amplifier's (auto-tuned) inertia: the true one
    max_torque: float          # N m
    max_speed: float           # rad/s
    rated_torque: float        # N m (for the torque monitor in %)
    timeout_s: float
    quick_stop_decel: float    # rad/s^2
    fe_limit: float            # rad
    rad_per_cu: float
    min_cu: int = -(1 << 31)   # software stroke limits, servo command units
    max_cu: int = (1 << 31) - 1
    conflict_window: int = 16  # command conflicts (plant/node.py)
    conflict_max: int = 3

    @classmethod
    def from_machine(cls, machine, inertia_kgm2: float) -> "AmplifierParams":
        a, sv = machine.amplifier, machine.servo
        rated_w = sv.rated_speed_rpm * 2.0 * math.pi / 60.0
        return cls(
            sample_s=a.sample_us * 1e-6,
            kp=a.position_gain_rad_s,
            ff=a.feed_forward_gain,
            kv=a.speed_gain_rad_s,
            ti=a.speed_integral_ms * 1e-3,
            inertia=inertia_kgm2,
            max_torque=sv.max_torque_nm,
            max_speed=sv.max_speed_rpm * 2.0 * math.pi / 60.0,
            rated_torque=sv.rated_torque_nm,
            timeout_s=a.command_timeout_ms * 1e-3,
            quick_stop_decel=rated_w / (a.quick_stop_ms * 1e-3),
            fe_limit=a.following_error_limit_rev * 2.0 * math.pi,
            rad_per_cu=2.0 * math.pi / machine.servo_command.units_per_motor_rev,
            min_cu=math.ceil(machine.servo_command.slider_min_mm * _units_per_mm(machine)),
            max_cu=math.floor(machine.servo_command.slider_max_mm * _units_per_mm(machine)),
            conflict_window=a.command_conflict_window,
            conflict_max=a.command_conflict_max,
        )


class Amplifier:
    """Digital position/speed loops and the command state machine."""

    def __init__(self, params: AmplifierParams):
        self.p = params
        self.mode = DISABLED
        self.fault = FAULT_NONE
        self.integral = 0.0            # rad (integral of the speed error)
        self.ref_from = 0.0            # rad
        self.ref_to = 0.0
        self.ref_t0 = 0.0              # s, start of the current ramp
        self.ref_T = params.sample_s   # s, its duration
        self.x_ref = 0.0               # reference at the last sample
        self.w_ref = 0.0
        self.last_arrival = -math.inf  # s, arrival of the last valid command
        self.deadline = math.inf       # s, last_arrival + timeout: the watchdog fires after it
        self.qs_speed = 0.0
        self.qs_holding = False
        self.hold_x = 0.0
        self.target_cu = None          # last target taken (servo command units)
        self.pending: deque = deque()
        self.commands_taken = 0
        self.target_min_cu: int | None = None
        self.target_max_cu: int | None = None
        self.gain = params.inertia * params.kv   # N m per rad/s of speed error

    # -- commands --------------------------------------------------------
    def accepts(self, target_cu: int) -> bool:
        """Whether a target lies inside the software stroke limits."""
        return self.p.min_cu <= target_cu <= self.p.max_cu

    def command_fault(self, code: int, w: float) -> None:
        """A fault the command interface found (plant/node.py: conflicting
        commands): quick stop from the motor speed ``w`` (rad/s) with that
        FaultCode; disabled, only the code."""
        if self.mode == ENABLED:
            self._enter_quick_stop(code, w)
        elif self.fault == FAULT_NONE:
            self.fault = code

    def post(self, arrival_s: float, target_cu: int, enable: bool, quick_stop: bool) -> None:
        """A valid (E2E-checked) command that reaches the amplifier at ``arrival_s``."""
        self.pending.append((arrival_s, target_cu, enable, quick_stop))

    def activate(self, t_a: float, target_cu: int, enable: bool, quick_stop: bool, x: float,
                  w: float | None = None) -> None:
        p = self.p
        period = t_a - self.last_arrival
        self.last_arrival = t_a
        self.deadline = t_a + p.timeout_s
        self.commands_taken += 1
        self.target_cu = target_cu
        if self.target_min_cu is None or target_cu < self.target_min_cu:
            self.target_min_cu = target_cu
        if self.target_max_cu is None or target_cu > self.target_max_cu:
            self.target_max_cu = target_cu
        mode = self.mode
        if mode == QUICK_STOP:
            if not enable and not quick_stop:
                self.mode = DISABLED
                self.fault = FAULT_NONE
            return
        if mode == DISABLED:
            if not enable or quick_stop:
                if not enable and not quick_stop:
                    self.fault = FAULT_NONE     # a fault found while disabled clears the same way
                return
            self.mode = ENABLED
            self.integral = 0.0
            self.ref_from = self.ref_to = self.x_ref = x
            self.ref_t0 = t_a
            self.ref_T = p.sample_s
            period = p.sample_s
        elif quick_stop:
            self._enter_quick_stop(FAULT_NONE, w)
            return
        elif not enable:
            self.mode = DISABLED
            return
        # ENABLED: a new ramp from the reference at t_a to the target
        phase = (t_a - self.ref_t0) / self.ref_T
        start = self.ref_to if phase >= 1.0 else self.ref_from + (self.ref_to - self.ref_from) * phase
        self.ref_from = start
        self.ref_to = target_cu * p.rad_per_cu
        self.ref_t0 = t_a
        self.ref_T = min(max(period, p.sample_s), MAX_RAMP_S)

    def _enter_quick_stop(self, fault: int, w: float | None) -> None:
        self.mode = QUICK_STOP
        self.fault = fault
        self.qs_speed = self.w_ref if w is None else w
        self.qs_holding = False

    # -- one sample ------------------------------------------------------
    def sample(self, t: float, x: float, w: float) -> float:
        """Torque command (N m) for the sample at ``t`` from the motor angle
        ``x`` (rad) and speed ``w`` (rad/s): steps 1-4 of the module doc."""
        p = self.p
        pending = self.pending
        while pending and pending[0][0] <= t:
            self.activate(*pending.popleft(), x, w)
        mode = self.mode
        if mode == ENABLED and t > self.deadline:
            self._enter_quick_stop(FAULT_COMMAND_TIMEOUT, w)
            mode = QUICK_STOP
        if mode == ENABLED:
            dt = t - self.ref_t0
            T = self.ref_T
            if dt < T:
                slope = (self.ref_to - self.ref_from) / T
                xr = self.ref_from + slope * dt
            else:
                slope = 0.0
                xr = self.ref_to
            self.x_ref = xr
            e = xr - x
            if e > p.fe_limit or e < -p.fe_limit:
                self._enter_quick_stop(FAULT_FOLLOWING_ERROR, w)
                return self._speed_loop(self.qs_speed, w)
            wr = p.kp * e + p.ff * slope
            if wr > p.max_speed:
                wr = p.max_speed
            elif wr < -p.max_speed:
                wr = -p.max_speed
            return self._speed_loop(wr, w)
        if mode == QUICK_STOP:
            if self.qs_holding:
                wr = p.kp * (self.hold_x - x)
            else:
                dv = p.quick_stop_decel * p.sample_s
                v = self.qs_speed
                v = v - dv if v > dv else (v + dv if v < -dv else 0.0)
                self.qs_speed = v
                wr = v
                if v == 0.0:
                    self.qs_holding = True
                    self.hold_x = x
            self.x_ref = x
            return self._speed_loop(wr, w)
        self.integral = 0.0
        self.w_ref = 0.0
        self.x_ref = x
        return 0.0

    def _speed_loop(self, wr: float, w: float) -> float:
        p = self.p
        self.w_ref = wr
        ew = wr - w
        u = self.gain * (ew + self.integral / p.ti)
        tmax = p.max_torque
        if u > tmax:
            u = tmax
            if ew < 0.0:
                self.integral += ew * p.sample_s
        elif u < -tmax:
            u = -tmax
            if ew > 0.0:
                self.integral += ew * p.sample_s
        else:
            self.integral += ew * p.sample_s
        return u

    # -- status ----------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self.mode == ENABLED
