# Sheet forging (paper §2.4, Table 3): smooth pressing, a dwell at BDC while the
# crank turns 14.4 deg, slow release.  Angles are crank angles from TDC.
name: sheet_forging
description: Paper Table 3 - dwell at -784.0 mm from 172.8 to 187.2 deg, 20 rpm.
crank_speed_rpm: 20.0          # paper §4.4
segments: 250                  # 251 discretised points, 1.44 deg apart (paper §3)
window_deg:                    # planning matters only around BDC (paper §3)
  start: 160.0
  end: 200.0
# Outside the window the slider returns uniformly; it leaves and rejoins the
# window's motion through transitions of this crank angle (§3, Fig. 5).
return_blend_deg: 40.0

# Each cubic section (eqs. 1-7) runs between section ends: the cycle ends and
# the dwell ends.  A section end takes either a velocity (clamped) or an
# acceleration (natural when 0, eq. 7); with neither it is natural.  Table 3
# asks for zero velocity at TDC and at both dwell ends; the dwell's zero
# acceleration cannot also be imposed on a cubic, and the jump it leaves at the
# dwell edges is what the criterion box and the revision (§3) deal with.
via_points:
  - {point: 1, angle_deg: 0.0,    position_mm: -705.46, velocity_mm_s: 0.0}
  - {point: 2, angle_deg: 112.32, position_mm: -749.1}
  - {point: 3, angle_deg: 162.72, position_mm: -783.1}
  - {point: 4, angle_deg: 172.8,  position_mm: -784.0, velocity_mm_s: 0.0}
  - {point: 5, angle_deg: 187.2,  position_mm: -784.0, velocity_mm_s: 0.0}
  - {point: 6, angle_deg: 197.28, position_mm: -783.0}
  - {point: 7, angle_deg: 247.68, position_mm: -749.86}
  - {point: 8, angle_deg: 360.0,  position_mm: -705.46, velocity_mm_s: 0.0}
dwells:
  - {from_point: 4, to_point: 5}

# Servo limits of the criterion box (paper §3, Fig. 8), at the motor shaft.
servo_limits:
  max_speed_rpm: 2000.0          # rated speed of the HC-SFS352
  # Torque budget: (50.1 N*m maximum - 21 N*m to hold the 40 kN forming load
  # through the dwell) / 0.0133 kg*m^2 (rotor + screw + slider reflected)
  # = 2190 rad/s^2, rounded down.
  max_accel_rad_s2: 2000.0
  # Smoothness bound: the acceleration may not swing through a_max in less
  # than 50 ms (S-curve jerk time a_max / j_max).
  max_jerk_rad_s3: 40000.0

revision:                        # paper §3, Figs. 9-10; method optimal (default) or paper
  candidates: 100
  max_passes: 20

forming_load:                    # for the kineto-static torque estimate
  peak_force_kn: 40.0
  onset_position_mm: -783.1      # top surface of the workpiece (Table 3 point 3)
