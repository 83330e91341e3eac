# Controller (firmware/) configuration: validated by firmware/config.py
# (CONTROLLER_SCHEMA).  Units are in the key names; counts are linear-encoder
# counts (0.02 mm at the punch), cu are servo command units (one 17-bit motor
# encoder count, 0.0763 um of slider), k is the crank count from the index.

# Closed-loop mode (DBC ControllerMode): open_loop | p | pd | pid | piecewise.
mode: piecewise
# Arm as soon as the image is verified and the amplifier's heartbeat is seen,
# then start, without an operator station (`press run`).
auto_start: false
# What the controller sends while ARMED: `feedforward` (Enable, u_c(k), zero
# correction: the slider follows the planned cam, open loop) or `hold` (Enable,
# hold the last slider target).
armed_output: feedforward
# The FAULT safe state.  `retract`: move the slider at its rate limit to the
# image's die-safe position (the planned slider position that holds the punch
# highest) and keep the amplifier commanded there, also when sensor frames
# stop (firmware/node.py).  The crank keeps turning in a fault (nothing here
# stops it), so a slider merely held low crashes the punch into the next
# blank below the die-protection floor one revolution later (press faults,
# scenario "hold after the dwell").  `hold` the last safe slider target, or
# `quick_stop` (hold with the amplifier's QuickStop): safe only where the
# crank is stopped by other means.
safe_state: retract

pid:
  # One PID output unit is 2**-output_shift linear-encoder counts of punch
  # correction (1/32 count = 0.625 um at the punch); see firmware/pid.py.
  output_shift: 5
  # Where the loop is closed: `window` (the image's working window, paper
  # section 4.4: "the control starts when the punch is close to the BDC") or
  # `always`.
  active: window
  # Gains of the fixed modes p (kp), pd (kp, kd) and pid (all).
  fixed: {kp: 2.0, ki: 1.0, kd: 0.5, epsilon_counts: 20}
  # Mode piecewise: each segment applies from its crank count to the next one.
  # Paper section 4.4: Kp 2, Ki 1, Kd 0.5, switching at pulse 6300 to
  # Kp 3, Ki 0.5, Kd 0.5 (6300 is 180 deg with the machine's index offset).
  segments:
    - {from_count: 0, kp: 2.0, ki: 1.0, kd: 0.5, epsilon_counts: 20}
    - {from_count: 6300, kp: 3.0, ki: 0.5, kd: 0.5, epsilon_counts: 20}
  # |correction| bound (anti-windup acts here) and its rate limit per tick.
  output_limit_counts: 100
  rate_limit_counts_per_tick: 1.0
  # The gains and the rate limit above are per tick at this crank speed (the
  # paper's 20 r/min); at another speed firmware/config.py build_params
  # scales ki and the rate limit with the tick period, kd with its inverse,
  # so the loop means the same in time at every speed.
  schedule: {reference_rpm: 20.0}
  # Smooth engagement and output (firmware/isr.py step 3), in time units.
  smoothing:
    engage_bleed_counts_per_s: 500.0   # the open-loop offset at engagement is removed at this rate
    # the correction leaves after the window at this rate: a constant-rate fade
    # starts with a slider speed step (rate x g(k), 100 counts/s ~ 6.6 mm/s of
    # slider) that the amplifier's speed feed-forward turns into a torque spike
    # (+10 N*m at 200 deg on the shipped profile at 30 r/min); 15 counts/s keeps
    # it within a few N*m and still clears a 4-count correction within ~0.3 s
    fade_counts_per_s: 15.0
    correction_filter_ms: 1.5          # each of the two correction filter stages
    # The amplifier's position loop trails a moving target by (1 - FF) v / Kp
    # (config/press.yaml amplifier: Kp 70 rad/s, FF 0.5 -> 7.14 ms): the
    # feed-forward leads by it, so the open loop sits on the plan.
    amplifier_lag_ms: 7.14

slider:
  # |u_p(k) - u_p(k-1)| bound per crank pulse: 1100 cu/tick is 1680 r/min of
  # the servo at 20 r/min of the crank (servo max 2500 r/min, rated 2000).
  # The transfer moves (FAULT retract, ARMED catching up with the plan) run at
  # it; the servo needs speed in hand over its target to make up the lag of
  # such a move's start: at 1600 cu/tick (2440 r/min, 98 % of max) it ran
  # saturated 13 mm behind and overshot by 9 mm where the target stopped
  # (press soak: the true slider at 64.2 mm against 62).  The plan itself
  # needs at most 481 cu/tick at 20 r/min.  docs/command-invariant.md.
  rate_limit_cu_per_tick: 1100
  # Approach to the soft limits (firmware/isr.py Isr.approach): a step towards
  # a limit is at most one from which the servo, stopping at
  # stop_decel_cu_per_s2, still stops stop_margin_cu inside the limit.  The
  # weakest stop the amplifier makes is its quick stop (config/press.yaml:
  # rated speed in quick_stop_ms = 2094 rad/s^2 = 4.37e7 cu/s^2); 4.0e7 is
  # 92 % of it.  At full rate the slider moves 407 mm/s and a quick stop takes
  # 25 mm -- more than the 7 mm between the plan's top and the upper limit.
  # The margin covers where the slider trails its target: the servo's droop
  # (1 - FF) v / Kp, 26,200 cu at 1100 cu/tick; 38,100 cu (2.9 mm) is the droop
  # at the former 1600 cu/tick.  docs/command-invariant.md.
  stop_decel_cu_per_s2: 40000000.0
  stop_margin_cu: 38100
  # Catch-up: where the enabled output starts away from the plan (an Arm
  # after the crank turned with the servo on its brake, the re-arm after a
  # FaultReset from the retract position, a press restarted where it stood)
  # the slider reaches the plan at this acceleration and speed relative to
  # it (26 cu/ms^2 ~ 2 m/s^2 of slider, the servo's rated torque on the
  # machine's inertia; 2000 cu/ms ~ 150 mm/s), starting from rest, and the
  # start interlock waits for it.  Without it the slider rate limit alone
  # steps the slider's speed to ~280 mm/s (~400 mm/s at the former 1600
  # cu/tick): the servo rides its torque clamp, overshoots the plan by
  # millimetres and the loop closed on the way through latches
  # following_error (docs/control.md, "Arming anywhere").
  catch_up: {accel_cu_per_ms2: 26.0, speed_cu_per_ms: 2000.0}

supervisor:
  sensor_timeout: {pulses: 30, max_ms: 50}
  # E2E: fault when more than max_errors of the last `window` sensor frames
  # failed (window <= 31: a bit field in an int32); an alive-counter jump up
  # to max_delta_counter is "frames lost", beyond it a wrong sequence.
  e2e: {window: 31, max_errors: 3, max_delta_counter: 3}
  # The punch moves at most ~1.5 counts per crank pulse from the crank alone;
  # 20 leaves room for the slider and speed fluctuation.
  encoder_jump: {max_counts_per_tick: 20}
  following_error: {limit_counts: 50, time_ms: 20}
  servo_heartbeat_timeout_ms: 300
  # ServoPosition (0x282, E2E protected) seeds the slider target: INIT holds
  # it and the first enabled command ramps from it.  Accepted only inside the
  # image's soft limits and, while the controller commands (Enable = 1), within
  # window_cu of the commanded target: the servo's following-error window.
  # 400000 cu (3.05 motor rev, 30.5 mm of slider) is about twice the largest
  # droop on the fault bench (218,000 cu, the full-rate FAULT retract at
  # 20 r/min; 12,700 cu in a clean run); the amplifier's own alarm is at
  # 10 rev.  While the servo is disabled (on its brake) a position is
  # confirmed only within still_cu (13107 cu: 1 mm) of the previous one, so
  # one corrupted or spoofed frame cannot arm the controller.  Arming (and a
  # FaultReset's re-arm) needs a confirmed one at most max_age_ms old (the
  # amplifier sends it every 10 ms).
  servo_position: {window_cu: 400000, still_cu: 13107, max_age_ms: 50}
  # Faults whose safe state also asks the press to stop the crank
  # (ControllerStatus CrankStopRequest -> the safety relay of the
  # clutch-brake, plant/clutch_brake.py): those where the slider may not obey
  # its retract -- it does not follow, or the servo is gone or commanded by
  # someone else.  For the others the retract makes the punch safe and the
  # crank idles on (the operator resets and restarts without re-engaging).
  crank_stop_faults: [following_error, servo_heartbeat, servo_fault, command_spoof]

node:
  status_period_ms: 10      # ControllerStatus 0x181 (DBC GenMsgCycleTime)
  timing_period_ms: 100     # ControllerTiming 0x281
  heartbeat_period_ms: 100  # ControllerHeartbeat 0x701
  # A tick is late when sensor-arrival-to-command-send exceeds this many
  # measured crank-pulse periods (DBC DeadlinePulses of SensorFrame).
  deadline_pulses: 1
  # Telemetry ring (records of firmware/telemetry.py); the node drains it to
  # disk while running, so this only bounds the memory between drains.
  telemetry_ring_records: 65536
