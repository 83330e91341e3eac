# press sweep config/sweeps/smoke.yaml -- a quick check of the whole path (8 cases, ~1 min on 2 cores):
# a replanned crank speed, a machine tolerance, a controller gain drawn at random,
# and a fault plan in the second cycle's dwell.  `press sweep --help`, README "Sweeps".
name: smoke
description: 2 speeds x 2 backlashes x (no fault, linear-encoder loss), Kp of segment 0 drawn per case
seed: 7
cycles: 2
parameters:
  rpm: {values: [18, 20]}
  machine.ballscrew.backlash_mm: {values: [0.008, 0.015]}
  faults:
    values:
      - none
      - {plant: inject/encoder_loss_cycle2.yaml}
  controller.pid.segments[0].kp: {uniform: {low: 1.5, high: 2.5}}
outputs: [dwell_max, truth_error, peak_torque, torque_clamp, flywheel_drop, faults]
yield: {metric: dwell_max_counts, max_counts: 1}
