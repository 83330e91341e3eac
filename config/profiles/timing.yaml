# Timing profile (`press timing`'s default): a motion every speed of the
# sweep can plan, 10-60 r/min, so each speed measures whether the loop keeps
# up, not whether the planner or the servo can follow sheet_forging there.
#
# Why not sheet_forging: its dwell sits at the crank's bottom dead centre,
# where the mechanism's curvature is largest (d2y/dtheta2 = 0.0147 mm/deg^2,
# dy/ds = -0.315 at s = 31.45 mm); holding the punch still there asks the
# servo 1,693 rad/s^2 at 40 r/min and 3,810 at 60 (the box allows 2,000; it
# scales with the speed squared), and the jerk at the dwell edges more.  The
# planner refuses it above 30-35 r/min.
#
# This one: the punch follows the mechanism's own path at the start slider
# position (the via points below are mech.forward(theta, 31.4478 mm), every
# 15 deg), with a 3.6 deg dwell at top dead centre, 0.0 .. 3.6 deg, where the
# curvature is a third of BDC's (0.0047 mm/deg^2, dy/ds = -0.497): the servo
# holds it with 0.12 mm of slider travel.  Planned accelerations (press plan
# --profile config/profiles/timing.yaml --rpm R): 10 r/min 42 rad/s^2,
# 20: 169, 40: 835, 60: 1,661 (jerk revised into the box above 30 r/min).  The punch still
# passes the workpiece's onset at BDC (-783.98 mm at 165 deg), so the plant's
# forming load acts in every cycle.
name: timing
description: Natural crank path with a 3.6 deg dwell at TDC; plans at 10-60 r/min (press timing).
crank_speed_rpm: 20.0
segments: 250
window_deg:
  start: 0.0
  end: 40.0
return_blend_deg: 40.0
via_points:
  - {point: 1,  angle_deg: 0.0,   position_mm: -705.46, velocity_mm_s: 0.0}
  - {point: 2,  angle_deg: 6.0,   position_mm: -705.631, velocity_mm_s: 0.0}
  - {point: 3,  angle_deg: 9.6,   position_mm: -705.631, velocity_mm_s: 0.0}
  - {point: 4,  angle_deg: 30.0,  position_mm: -709.972}
  - {point: 5,  angle_deg: 45.0,  position_mm: -715.862}
  - {point: 6,  angle_deg: 60.0,  position_mm: -724.171}
  - {point: 7,  angle_deg: 75.0,  position_mm: -734.517}
  - {point: 8,  angle_deg: 90.0,  position_mm: -746.11}
  - {point: 9,  angle_deg: 105.0, position_mm: -757.823}
  - {point: 10, angle_deg: 120.0, position_mm: -768.401}
  - {point: 11, angle_deg: 135.0, position_mm: -776.731}
  - {point: 12, angle_deg: 150.0, position_mm: -782.04}
  - {point: 13, angle_deg: 165.0, position_mm: -783.982}
  - {point: 14, angle_deg: 180.0, position_mm: -782.618}
  - {point: 15, angle_deg: 195.0, position_mm: -778.336}
  - {point: 16, angle_deg: 210.0, position_mm: -771.734}
  - {point: 17, angle_deg: 225.0, position_mm: -763.511}
  - {point: 18, angle_deg: 240.0, position_mm: -754.376}
  - {point: 19, angle_deg: 255.0, position_mm: -744.973}
  - {point: 20, angle_deg: 270.0, position_mm: -735.848}
  - {point: 21, angle_deg: 285.0, position_mm: -727.434}
  - {point: 22, angle_deg: 300.0, position_mm: -720.059}
  - {point: 23, angle_deg: 315.0, position_mm: -713.974}
  - {point: 24, angle_deg: 330.0, position_mm: -709.382}
  - {point: 25, angle_deg: 345.0, position_mm: -706.477}
  - {point: 26, angle_deg: 360.0, position_mm: -705.46, velocity_mm_s: 0.0}
dwells:
  - {from_point: 2, to_point: 3}
servo_limits:                    # as sheet_forging (the machine's servo)
  max_speed_rpm: 2000.0
  max_accel_rad_s2: 2000.0
  max_jerk_rad_s3: 40000.0
revision:
  candidates: 100
  max_passes: 20
forming_load:                    # as sheet_forging: the workpiece the plant forms
  peak_force_kn: 40.0
  onset_position_mm: -783.1
