"""The supervisor: controller states, operator commands and timed faults.

States (DBC ControllerState):

    INIT ──Arm──▶ ARMED ──Start──▶ RUNNING
     ▲              ▲  ◀──Stop───────┘ │
     │              │                  │ any fault (from ARMED too)
     │              └───FaultReset─── FAULT ◀┘
     └────────FaultReset (arming conditions not met)

* INIT: the ISR answers every sensor frame with Enable = 0.  Arm is accepted
  when the table image verified (no BadImage), an amplifier heartbeat is
  alive, a ServoPosition the ISR accepted and confirmed (E2E-valid,
  plausible and, the servo disabled, within ``servo_pos_still_cu`` of the one
  before: ``Isr.on_servo_position``) is at most ``servo_pos_max_age_us`` old -- the
  held target starts there --, no fault flag is set and the amplifier
  reports no alarm (Fault or QuickStopActive in its last valid ServoStatus).
  The same conditions decide whether a FaultReset re-arms; under the
  amplifier's alarm it goes to INIT, whose Enable = 0 commands clear the
  amplifier's quick stop (plant/amplifier.py), and Arm follows.
* ARMED: Enable with the open-loop feed-forward u_c(k) and zero correction
  (``armed_output: feedforward``), or hold the last target (``hold``).  A
  hybrid press's crank keeps turning while armed, so the slider follows the
  planned cam: when Start closes the loop the mechanism is already on the
  plan and nothing jumps.  The sensor and servo are supervised; the
  following error is not (the loop is open).
* RUNNING: the loop is closed (mode, window: isr.py).
* FAULT: the safe state of ``safe_state``: retract the slider to the image's
  die-safe position at its rate limit (isr.py), hold the last safe slider
  target, or hold it with QuickStop.  Only FaultReset leaves it (clearing the
  sticky flags; a cause still present latches again).

Start is interlocked: it arms a pending start, and the ISR closes the loop
(ARMED→RUNNING, ``go_running``) at the first tick where the slider command
is on the plan (u_p = u_c, no rate clamp: the slider has reached the cam
after arming from wherever it stood) and |e| is within the following-error
limit -- a press does not start out of position.

Operator commands (DBC OperatorCmd): Start ARMED→(interlock)→RUNNING; Stop
RUNNING→ARMED
at once (the correction fades out at the PID rate limit), and Stop while
ARMED latches OperatorStop (the operator wants the slider to stop: safe
state); FaultReset FAULT→ARMED (or INIT when the arming conditions are not
met) and clears flags in INIT; SetMode asks the ISR for a mode, applied at
the next tick where the loop is open; Arm INIT→ARMED.  Commands not valid in
the current state are counted in ``rejected`` and change nothing.

``auto_start`` arms and starts (through the interlock) once after power-up,
as soon as arming is possible (a rig without an operator station).

Timed faults are checked in ``poll(now_us)`` (the node calls it between
frames, with time passed in; nothing here reads a clock): sensor timeout and
amplifier heartbeat timeout.  Time stamps are wrapped int32 microseconds
(fixed.sub_wrap differences).  Integer-only module (AST-checked).
"""

from __future__ import annotations

from . import faults as F
from .fixed import INT32_MAX

INIT, ARMED, RUNNING, FAULT = 0, 1, 2, 3
STATE_NAMES = ("INIT", "ARMED", "RUNNING", "FAULT")

CMD_NONE, CMD_START, CMD_STOP, CMD_RESET, CMD_SETMODE, CMD_ARM = 0, 1, 2, 3, 4, 5
#: why arming is refused (``arm_blocker``), in the order checked; the node's
#: summary counts refused Arm commands and re-arms by these names
ARM_OK, ARM_BAD_IMAGE, ARM_FAULTS, ARM_HEARTBEAT, ARM_SERVO_POSITION, ARM_SERVO_ALARM = 0, 1, 2, 3, 4, 5
ARM_BLOCKERS = ("ok", "bad_image", "faults", "heartbeat", "servo_position", "servo_alarm")
NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0, 4, 5, 127


def _wrapdiff(a: int, b: int) -> int:
    """a - b of wrapped int32 µs stamps (fixed.sub_wrap, in line)."""
    d = (a - b) & 0xFFFFFFFF
    return d - 0x100000000 if d > INT32_MAX else d


class Supervisor:
    """State machine and timed supervision (a C struct plus functions)."""

    __slots__ = (
        "state", "faults", "image_ok", "auto_pending", "start_pending", "mode_request",
        "hb_seen", "hb_last_us", "hb_nmt", "hb_timeout_us", "pos_seen", "pos_last_us", "pos_max_age_us",
        "servo_fault_code", "servo_ready", "servo_alarm", "servo_enabled_seen",
        "timeout_pulses", "timeout_max_us",
        "sensor_seen", "sensor_last_us", "period_us", "last_k",
        "rejected", "transitions", "arm_refused",
    )

    def __init__(self, params, registry: F.FaultRegistry, image_ok: bool) -> None:
        self.state = INIT
        self.faults = registry
        self.image_ok = image_ok
        self.auto_pending = bool(params.auto_start)
        self.start_pending = False
        self.mode_request = -1            # SetMode value waiting for the ISR, -1 none
        self.hb_seen = False
        self.hb_last_us = 0
        self.hb_nmt = -1
        self.hb_timeout_us = params.servo_hb_timeout_us
        self.pos_seen = False             # an accepted ServoPosition (the ISR's check) ...
        self.pos_last_us = 0              # ... and when it arrived
        self.pos_max_age_us = params.servo_pos_max_age_us
        self.servo_fault_code = 0
        self.servo_ready = False
        self.servo_alarm = False          # the last valid ServoStatus: Fault or QuickStopActive
        self.servo_enabled_seen = False   # ServoStatus Enabled seen since arming
        self.timeout_pulses = params.timeout_pulses
        self.timeout_max_us = params.timeout_max_us
        self.sensor_seen = False          # the ISR keeps these three current
        self.sensor_last_us = 0
        self.period_us = 0                # measured crank-pulse period, µs
        self.last_k = -1
        self.rejected = 0
        self.transitions = 0
        self.arm_refused = [0] * len(ARM_BLOCKERS)   # refused Arm / re-arm, by ARM_BLOCKERS reason
        if not image_ok:
            registry.latch(F.BAD_IMAGE, -1, 0)

    # -- faults -------------------------------------------------------------
    def latch(self, bit: int, k: int, now_us: int) -> None:
        """Set a sticky flag; from ARMED or RUNNING go to FAULT."""
        self.faults.latch(bit, k, now_us)
        if self.state == ARMED or self.state == RUNNING:
            self.state = FAULT
            self.start_pending = False
            self.transitions += 1

    def arm_blocker(self, now_us: int) -> int:
        """What keeps the controller from arming now (ARM_OK: nothing): the
        image, a fault flag, the amplifier's heartbeat (none, too old or
        Stopped), no accepted ServoPosition at most ``pos_max_age_us`` old, or
        the amplifier's alarm (its last valid ServoStatus had Fault or
        QuickStopActive: only a disabled command clears it, and INIT sends
        those, so a FaultReset under the alarm goes to INIT)."""
        if not self.image_ok:
            return ARM_BAD_IMAGE
        if self.faults.flags != 0:
            return ARM_FAULTS
        if (not self.hb_seen or _wrapdiff(now_us, self.hb_last_us) > self.hb_timeout_us
                or self.hb_nmt == NMT_STOPPED):
            return ARM_HEARTBEAT
        if not self.pos_seen or _wrapdiff(now_us, self.pos_last_us) > self.pos_max_age_us:
            return ARM_SERVO_POSITION
        if self.servo_alarm:
            return ARM_SERVO_ALARM
        return ARM_OK

    def can_arm(self, now_us: int) -> bool:
        return self.arm_blocker(now_us) == ARM_OK

    def _refuse_arm(self, now_us: int) -> None:
        why = self.arm_blocker(now_us)
        if self.arm_refused[why] < INT32_MAX:
            self.arm_refused[why] += 1

    # -- inputs -------------------------------------------------------------
    def on_servo_heartbeat(self, nmt: int, now_us: int) -> None:
        """AmplifierHeartbeat (0x702).  BootUp or Stopped while ARMED or
        RUNNING means the amplifier rebooted or was stopped: a fault."""
        self.hb_seen = True
        self.hb_last_us = now_us
        self.hb_nmt = nmt
        if (nmt == NMT_BOOTUP or nmt == NMT_STOPPED) and (self.state == ARMED or self.state == RUNNING):
            self.latch(F.SERVO_HEARTBEAT, self.last_k, now_us)

    def on_servo_position(self, now_us: int) -> None:
        """A ServoPosition passed the ISR's checks and was confirmed at now_us
        (arming needs a fresh one)."""
        self.pos_seen = True
        self.pos_last_us = now_us

    def withdraw_servo_position(self) -> None:
        """A plausible ServoPosition the ISR could not confirm (the disabled
        servo moved from the previous one): arming waits for a confirmed one."""
        self.pos_seen = False

    def on_servo_status(self, ready: int, fault: int, fault_code: int, now_us: int,
                        enabled: int = 1, quick_stop: int = 0) -> None:
        """A ServoStatus (0x182) that passed its E2E check.  Fault = 1
        latches ServoFault; so does, in ARMED or RUNNING once it reported
        Enabled since arming, one with Enabled = 0 or QuickStopActive = 1:
        the amplifier stopped under a controller that commands it to move
        (its STO or another node), with or without a fault code."""
        self.servo_ready = bool(ready)
        self.servo_alarm = bool(fault) or bool(quick_stop)
        if fault:
            self.servo_fault_code = fault_code
            self.latch(F.SERVO_FAULT, self.last_k, now_us)
            return
        st = self.state
        if st == ARMED or st == RUNNING:
            if enabled and not quick_stop:
                self.servo_enabled_seen = True
            elif self.servo_enabled_seen:
                self.latch(F.SERVO_FAULT, self.last_k, now_us)

    def on_operator(self, cmd: int, mode: int, now_us: int) -> bool:
        """An OperatorCommand that passed its E2E check.  Returns whether it
        was accepted."""
        st = self.state
        if cmd == CMD_START and st == ARMED:
            self.start_pending = True
            return True
        elif cmd == CMD_STOP and st == RUNNING:
            self.state = ARMED
        elif cmd == CMD_STOP and st == ARMED and self.start_pending:
            self.start_pending = False          # cancel a start still waiting
            return True
        elif cmd == CMD_STOP and st == ARMED:
            self.latch(F.OPERATOR_STOP, self.last_k, now_us)
            return True
        elif cmd == CMD_ARM and st == INIT and self.can_arm(now_us):
            self._arm(now_us)
        elif cmd == CMD_ARM and st == INIT:
            self._refuse_arm(now_us)
            if self.rejected < INT32_MAX:
                self.rejected += 1
            return False
        elif cmd == CMD_RESET and (st == FAULT or st == INIT):
            self.faults.clear()
            if not self.image_ok:
                self.faults.latch(F.BAD_IMAGE, -1, now_us)
            if st == FAULT and self.can_arm(now_us):
                self._arm(now_us)
            else:
                if st == FAULT:
                    self._refuse_arm(now_us)
                self.state = INIT
        elif cmd == CMD_SETMODE and 0 <= mode <= 4:
            self.mode_request = mode
            return True
        elif cmd == CMD_NONE:
            return True
        else:
            if self.rejected < INT32_MAX:
                self.rejected += 1
            return False
        self.transitions += 1
        return True

    def go_running(self) -> None:
        """The start interlock is met (the ISR decides): close the loop."""
        if self.state == ARMED and self.start_pending:
            self.state = RUNNING
            self.start_pending = False
            self.transitions += 1

    def _arm(self, now_us: int) -> None:
        """Enter ARMED; the sensor timeout runs from here even if no sensor
        frame has arrived yet."""
        self.state = ARMED
        self.servo_enabled_seen = False
        if not self.sensor_seen:
            self.sensor_seen = True
            self.sensor_last_us = now_us

    # -- timers -------------------------------------------------------------
    def sensor_timeout_us(self) -> int:
        """min(pulses x measured period, max_ms), or max_ms before a period
        was measured."""
        lim = self.timeout_max_us
        p = self.period_us
        if p > 0:
            t = self.timeout_pulses * p
            if t < lim:
                lim = t
        return lim

    def poll(self, now_us: int) -> None:
        """Timed supervision and auto start; call between frames."""
        st = self.state
        if st == ARMED or st == RUNNING:
            if self.sensor_seen and _wrapdiff(now_us, self.sensor_last_us) > self.sensor_timeout_us():
                self.latch(F.SENSOR_TIMEOUT, self.last_k, now_us)
            if self.hb_seen and _wrapdiff(now_us, self.hb_last_us) > self.hb_timeout_us:
                self.latch(F.SERVO_HEARTBEAT, self.last_k, now_us)
        if self.auto_pending:
            if self.state == INIT and self.can_arm(now_us):
                self._arm(now_us)
                self.transitions += 1
            if self.state == ARMED:
                self.start_pending = True
                self.auto_pending = False
