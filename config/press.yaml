# The machine: a 25 t hybrid mechanical press (paper §2.1, Fig. 1).
# Nominal numbers are the designed geometry of ../shared/reference/press-model.md;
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

crank_drive:                     # constant-speed motor, belt, flywheel, gearing
  motor_rated_power_kw: 4.0
  motor_poles: 4
  supply_hz: 50.0
  motor_rated_speed_rpm: 1440.0  # 4 % slip at rated load
  belt_ratio: 3.6                # motor : flywheel
  flywheel_inertia_kgm2: 5.0     # at 400 r/min
  gear_ratio: 20.0               # flywheel : crank

crank_encoder:
  pulses_per_rev: 10000          # paper §4.3
  # The index pulse (count 0) sits this many pulses after TDC.  The paper does
  # not say; 8700 puts the paper's gain switch at count 6300 on 180 deg, the
  # middle of the dwell (press-model.md, "Results the paper reports").
  index_offset_pulses: 8700

linear_encoder:
  mm_per_count: 0.02             # paper §4.4
  # The punch position y (mm, crank-axis frame) that reads count 0.
  zero_position_mm: -705.46

servo_command:
  # One servo command unit is one count of the 17-bit motor encoder
  # (electronic gear 1:1): lead / 131072 = 0.0763 um of slider travel.
  units_per_motor_rev: 131072
  # Slider soft limits enforced by the controller (slider coordinate s).
  slider_min_mm: -5.0
  slider_max_mm: 62.0
