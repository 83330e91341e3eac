"""The controller's integer parameters: what the ISR, PID and supervisor read.

Plain frozen dataclasses of int32 values in named Q formats (firmware/fixed.py),
with no YAML and no I/O: ``firmware/config.py`` builds them from
config/controller.yaml, a test or a replay may build them directly.  Importing
this module (and so ``firmware.isr``) pulls in neither YAML nor the schema
machinery.
"""

from __future__ import annotations

from dataclasses import dataclass

#: DBC ControllerMode value of each mode name (OperatorCommand.Mode too).
MODES = {"open_loop": 0, "p": 1, "pd": 2, "pid": 3, "piecewise": 4}
MODE_NAMES = {v: k for k, v in MODES.items()}


@dataclass(frozen=True)
class Gains:
    """One gain segment in firmware units: Q16 gains, Q0 epsilon."""

    from_count: int
    kp: int
    ki: int
    kd: int
    eps: int


@dataclass(frozen=True)
class ControllerParams:
    """Everything the ISR, PID and supervisor read, as ints (Q noted)."""

    mode: int                   # DBC ControllerMode value
    auto_start: bool
    armed_hold: bool            # armed_output == hold
    safe_quick_stop: bool       # safe_state == quick_stop
    output_shift: int
    pid_always: bool            # pid.active == always
    fixed: Gains
    segments: tuple[Gains, ...]
    u_limit: int                # Q16 PID units
    du_limit: int               # Q16 PID units per tick
    slider_rate_cu: int         # Q0 cu per tick
    timeout_pulses: int
    timeout_max_us: int
    e2e_window: int
    e2e_max_errors: int
    e2e_max_delta: int
    jump_counts: int
    ferr_limit: int             # counts
    ferr_time_us: int
    servo_hb_timeout_us: int
    servo_pos_window_cu: int    # |ServoPosition - commanded target| accepted while enabled
    servo_pos_still_cu: int     # |ServoPosition - the previous one| that confirms it while disabled
    servo_pos_max_age_us: int   # arming needs an accepted ServoPosition at most this old
    status_period_us: int
    timing_period_us: int
    heartbeat_period_us: int
    deadline_pulses: int
    ring_records: int
    source: str = ""
    safe_retract: bool = False  # safe_state == retract
    crank_stop_mask: int = 0    # fault bits whose safe state also asks the press to stop the crank
    # Smooth engagement and output (firmware/isr.py step 3); 0 = off (the paper's loop as it was):
    engage_bleed: int = 0       # Q16 counts per tick: the engagement offset moves to 0 at this rate
    fade_limit: int = 0         # Q16 PID units per tick: |u| fades at this rate outside the loop (0: du_limit)
    corr_filter: int = 0        # Q16 coefficient a = 1 - exp(-T/tau) of the two-stage correction filter
    ff_lead: int = 0            # Q16 ticks: amplifier-lag lead of the feed-forward (isr.py step 3)
    # Catch-up (firmware/isr.py step 4); 0 = off (the slider rate limit alone):
    catch_accel: int = 0        # Q8 cu per tick^2: acceleration of the catch-up offset
    catch_speed: int = 0        # Q8 cu per tick: its speed bound
    rpm: float = 0.0            # crank speed the per-tick values were scheduled for (0: unscheduled)
    # Approach to the soft limits (firmware/isr.py Isr.approach); 0 = off:
    stop_decel: int = 0         # Q16 cu per tick^2: the servo's guaranteed stopping deceleration
    stop_margin_cu: int = 0     # cu kept between a stop and the soft limit
