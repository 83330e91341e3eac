# The paper's controller exactly as the paper ran it (§4.4): per-tick gains
# tuned at 20 r/min, no gain schedule, no smoothing, no amplifier-lag lead.
# `press experiment` runs its open-loop, P, PD and piecewise rows with this
# file; config/controller.yaml is the project's controller (its last row).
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

slider:
  # |u_p(k) - u_p(k-1)| bound per crank pulse: 1600 cu/tick is 2440 r/min of
  # the servo at 20 r/min of the crank (servo max 2500 r/min).
  rate_limit_cu_per_tick: 1600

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
