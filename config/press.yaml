# The machine: a 25 t hybrid mechanical press (paper §2.1, Fig. 1).
# Nominal numbers are the designed geometry of docs/press-model.md;
# the planner uses `linkage`, the plant uses `linkage` + `as_built`.
# Frame: origin at the crank axis, x right, y up, millimetres; the slider
# coordinate s is positive downward along the vertical ballscrew guide;
# the crank angle theta1 is 0 at TDC and grows with the crank's rotation.

linkage:
  crank_radius_mm: 40.0          # r, R1 to crank pin A
  upper_link_mm: 175.0           # L2, A to knee C (joint R3)
  middle_link_mm: 690.0          # L4, C to slider pin B
  lower_link_mm: 638.3267        # L5, C to punch pin D
  slider_guide_x_mm: -490.0      # vertical slider guide x = -490
  slider_ref_y_mm: -397.0        # y_B = slider_ref_y - (s - slider_ref_s)
  slider_ref_s_mm: 31.4478
  punch_guide_x_mm: 81.5         # vertical punch guide
  crank_phase_deg: 149.7068      # phi = phi0 + theta1

# As built: deviations from nominal (added to the nominal values), in mm / deg.
# Machined link lengths and guide positions off by tens of micrometres.
as_built:
  crank_radius_mm: 0.015
  upper_link_mm: -0.030
  middle_link_mm: 0.040
  lower_link_mm: 0.025
  slider_guide_x_mm: 0.050
  slider_ref_y_mm: -0.020
  punch_guide_x_mm: -0.030
  crank_phase_deg: 0.010

servo:                           # Mitsubishi HC-SFS352 with an MR-J2S-class amplifier
  rated_power_kw: 3.5
  rated_torque_nm: 16.7
  max_torque_nm: 50.1
  rated_speed_rpm: 2000.0
  max_speed_rpm: 2500.0
  rotor_inertia_kgm2: 0.0082     # 82e-4 kg m^2
  encoder_counts_per_rev: 131072 # 17-bit absolute encoder

ballscrew:
  lead_mm: 10.0                  # 50 x 10 mm, direct drive
  efficiency: 0.9
  screw_inertia_kgm2: 0.0048     # 50 mm x ~1 m steel screw
  slider_mass_kg: 120.0          # adjusting slider and nut
  # Axial play between screw and nut (plant/ballscrew.py): a ground single nut
  # without preload has 5..15 um; the slider rests on one flank under its
  # weight and crosses to the other when the forming load reverses the force.
  backlash_mm: 0.008
  # Coulomb friction of the slider's gibs in its guide (the link pushes it
  # sideways): it holds a free slider still inside the play (the dead band
  # on reversal) and loads the screw while moving.
  guide_friction_n: 200.0

crank_drive:                     # constant-speed motor, belt, flywheel, gearing
  motor_rated_power_kw: 4.0
  motor_poles: 4
  supply_hz: 50.0
  motor_rated_speed_rpm: 1440.0  # 4 % slip at rated load
  belt_ratio: 3.6                # motor : flywheel
  flywheel_inertia_kgm2: 5.0     # at 400 r/min
  gear_ratio: 20.0               # flywheel : crank
  # Dynamics of the drive (plant/crank_drive.py).  With the flywheel's
  # 5 x 20^2 = 2000 kg m^2 these give the ~2100 kg m^2 at the crank of
  # docs/press-model.md.
  motor_rotor_inertia_kgm2: 0.012  # 4 kW 4-pole (IEC 112M) rotor, catalogue 0.011..0.015; x 72^2 = 62 at the crank
  crank_inertia_kgm2: 40.0       # crankshaft, bull gear and pinion shaft at the crank (design estimate)
  drive_efficiency: 0.93         # V-belt ~0.96 x two spur stages 0.985^2
  idle_loss_kw: 0.4              # no-load losses at speed (bearings, gears, belt, linkage): ~10 % of the motor rating

clutch_brake:                    # pneumatic combination clutch-brake on the flywheel shaft (plant/clutch_brake.py)
  # The safety relay drops the valve; after the response time the clutch is
  # open and the spring-applied brake stops the crank side (the crank,
  # bull gear and pinion shaft: crank_drive.crank_inertia_kgm2).
  response_ms: 30.0              # relay + valve exhaust (pneumatic units: 20..50 ms)
  brake_torque_nm: 1200.0        # dynamic, at the crank: 60 N m on the flywheel shaft x gear_ratio 20
  # The amplifier's ALM output (a fault or a quick stop; also a dead
  # amplifier) is wired into the safety chain.  false: only an explicit
  # request stops the crank (shows the hazard of a frozen slider under a
  # turning crank).
  stop_on_amplifier_alarm: true
  # After the crank stood the plant runs the servo on for this long (the
  # slider comes to rest), then ends the run.
  record_after_stop_ms: 300.0

crank_encoder:
  pulses_per_rev: 10000          # paper §4.3
  # The index pulse (count 0) sits this many pulses after TDC.  The paper does
  # not say; 8700 puts the paper's gain switch at count 6300 on 180 deg, the
  # middle of the dwell (docs/press-model.md, "Results the paper reports").
  index_offset_pulses: 8700

linear_encoder:
  mm_per_count: 0.02             # paper §4.4
  # The punch position y (mm, crank-axis frame) that reads count 0.
  zero_position_mm: -705.46
  # Read-head noise before quantisation (plant/sensors.py), Gaussian, rms.
  # 0.5 um is typical of an interpolated optical scale; 0 turns it off.
  noise_rms_mm: 0.0005

servo_command:
  # One servo command unit is one count of the 17-bit motor encoder
  # (electronic gear 1:1): lead / 131072 = 0.0763 um of slider travel.
  units_per_motor_rev: 131072
  # Slider soft limits enforced by the controller (slider coordinate s).
  slider_min_mm: -5.0
  slider_max_mm: 62.0
  # The command sent at crank pulse k takes effect over the next pulse period
  # (two CAN frames and the ISR, then the amplifier's ramp over one command
  # period): its feed-forward is the slider position planned for pulse
  # k + lead_pulses.  Without it the slider trails the plan by one pulse
  # (10.5 um at the punch through the dwell on the ideal plant).
  lead_pulses: 1

safety:
  # Die protection: the punch must never go below this height (y up, the
  # crank-axis frame).  1.0 mm under the planned dwell at -784.0 (the blank's
  # full depth, workpiece.full_depth_mm): deeper, the blank's flow curve asks
  # for about 120 kN, three times the planned 40 kN and more than the servo
  # can hold at the punch (~94 kN, docs/press-model.md).  `press faults` checks the
  # true punch against it in every scenario, and the stroke the punch would
  # make from where the slider comes to rest.
  die_floor_mm: -785.0

# ---------------------------------------------------------------------------
# Plant dynamics (plant/): what the simulator needs beyond the drives' data.
# ---------------------------------------------------------------------------

amplifier:                       # MR-J2S-class amplifier of the slider servo (paper Fig. 15)
  # The amplifier is digital: its position and speed loops run at this period,
  # which is also the plant's fixed integration step (the linear parts are
  # integrated exactly over each step, plant/servo_motor.py).  10 kHz resolves
  # the speed loop below (omega*T = 0.08).
  sample_us: 100.0
  # Position loop: omega_ref = Kp (x_ref - x) + FF * dx_ref/dt.  70 rad/s is a
  # middle auto-tuning response for a ballscrew axis of this inertia ratio;
  # the speed feed-forward is set, as for contouring axes, to cut the droop
  # (MR-J2S-class: 0..100 %, 100 % only with >= 1 s acceleration times, which
  # this trajectory does not have).
  position_gain_rad_s: 70.0
  feed_forward_gain: 0.5
  # Speed PI: torque* = J (Kv e + Kv/Ti integral e); MR-J2S-class amplifiers
  # ship with a speed gain near 800 rad/s and an integral time near 50 ms.
  # J is the true reflected inertia (auto-tuning estimates it).
  speed_gain_rad_s: 817.0
  speed_integral_ms: 48.0
  # Current loop as a first-order lag of the torque: ~800 Hz bandwidth.
  current_lag_ms: 0.2
  # SensorFrame and ServoCommand, 8-byte frames of 111..135 bits at 1 Mbit/s
  # (docs/press-model.md, CAN facts), plus ~20 us of controller ISR: the target
  # answering crank pulse k reaches the amplifier this long after the pulse.
  command_latency_us: 250.0
  # No valid ServoCommand for this long: the amplifier quick-stops (fault
  # CommandTimeout).  20 ms is ~67 crank pulses at 20 rpm.
  command_timeout_ms: 20.0
  # Quick stop: the speed reference ramps to zero at this deceleration time
  # from rated speed (2000 r/min in 100 ms = 2094 rad/s^2, inside the torque
  # limit's 50.1 / 0.0133 = 3770 rad/s^2), then the position is held.
  quick_stop_ms: 100.0
  # |x_ref - x| beyond this many motor revolutions is the "error excessive"
  # alarm (fault FollowingError, quick stop).
  following_error_limit_rev: 10.0
  # Holding brake (vertical axis), engaged while the servo is disabled; of
  # the order of 2.5 x the rated torque for this motor size.
  brake_torque_nm: 43.0
  # Command conflicts (plant/node.py): a ServoCommand repeating the alive
  # counter of the last one taken with other data (a second sender on the
  # identifier), or out of sequence, is refused; more than `max` of the last
  # `window` commands refused so: quick stop, fault CommandRejected.
  command_conflict_window: 16
  command_conflict_max: 3

frame:                           # plant/frame.py
  # Press frame, linkage and pins at the punch, lumped: the punch rises by
  # F / k relative to the die under the forming force F.  400 kN/mm makes the
  # default 40 kN peak a 0.1 mm (5-count) deflection, and 245 kN (25 t) 0.6 mm.
  stiffness_kn_per_mm: 400.0
  # Ram (punch) with its share of the lower link: its weight tensions the
  # linkage and preloads the ballscrew; its inertia force (< 60 N) is neglected.
  ram_mass_kg: 250.0

workpiece:                       # plant/forming.py: sheet forging, one blank per cycle
  top_surface_mm: -783.1         # paper Table 3 point 3: the punch meets the blank
  # The flow curve reaches peak_force_kn at this depth of plastic penetration
  # (the planned dwell height, Table 3 points 4-5): 0.9 mm below the top.
  full_depth_mm: -784.0
  # 40 kN: the planner's kineto-static estimate (profile forming_load); 16 %
  # of the 245 kN rating; the servo can hold ~94 kN at the punch (docs/press-model.md).
  peak_force_kn: 40.0
  # Flow curve F = F_peak (p / p_full)^n of the plastic penetration p: the
  # contact area and work hardening grow together (n between 1 and 2).
  hardening_exponent: 1.5
  # Elastic unloading of blank and die set; in series with the frame.
  elastic_stiffness_kn_per_mm: 3000.0

simulation:                      # plant start state and defaults of `press plant`
  crank_speed_rpm: 20.0          # idle crank speed (paper 4.4); --rpm overrides
  # The crank starts on this pulse after TDC, at idle speed (8700 = the
  # encoder index, crank count 0).
  start_crank_pulse: 8700
  # Slider position at start (servo disabled, brake on); the rig passes the
  # feed-forward's first value instead (--slider-mm).
  start_slider_mm: 31.4478
  noise_seed: 1                  # linear encoder noise; --seed overrides
