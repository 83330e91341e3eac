# press sweep config/sweeps/tolerance.yaml -- Monte Carlo over the as-built
# tolerances of config/press.yaml: 500 machines, each drawn from the
# distributions below (case seed = SeedSequence(seed, spawn_key=(case,)), also
# its encoder-noise seed), 2 press cycles each under the paper's piecewise PID.
# About 15-25 min on 2 cores: run it in the background,
#   nohup press sweep config/sweeps/tolerance.yaml > tolerance.log 2>&1 &
# and continue an interrupted one with --resume.
name: tolerance
description: as-built linkage, ballscrew backlash and friction, frame stiffness, encoder noise, amplifier gains
seed: 2026
cycles: 2
samples: 500
parameters:
  # Machined link lengths and guide positions: ground to +-0.05 mm (3 sd),
  # around the measured deviations of config/press.yaml.
  machine.as_built.crank_radius_mm: {normal: {mean: 0.015, sd: 0.017, clip: [-0.05, 0.08]}}
  machine.as_built.upper_link_mm: {normal: {mean: -0.030, sd: 0.017, clip: [-0.10, 0.04]}}
  machine.as_built.middle_link_mm: {normal: {mean: 0.040, sd: 0.017, clip: [-0.03, 0.11]}}
  machine.as_built.lower_link_mm: {normal: {mean: 0.025, sd: 0.017, clip: [-0.045, 0.095]}}
  machine.as_built.slider_guide_x_mm: {normal: {mean: 0.050, sd: 0.017, clip: [-0.02, 0.12]}}
  machine.as_built.slider_ref_y_mm: {normal: {mean: -0.020, sd: 0.017, clip: [-0.09, 0.05]}}
  machine.as_built.punch_guide_x_mm: {normal: {mean: -0.030, sd: 0.017, clip: [-0.10, 0.04]}}
  machine.as_built.crank_phase_deg: {normal: {mean: 0.010, sd: 0.01, clip: [-0.03, 0.05]}}
  # A ground single nut without preload: 5 .. 15 um of play.
  machine.ballscrew.backlash_mm: {uniform: {low: 0.005, high: 0.015}}
  machine.ballscrew.guide_friction_n: {normal: {mean: 200.0, sd: 50.0, clip: [50.0, 400.0]}}
  # Frame, linkage and pins: +-25 % (3 sd) on the 400 kN/mm design figure.
  machine.frame.stiffness_kn_per_mm: {normal: {mean: 400.0, sd: 33.0, clip: [300.0, 500.0]}}
  # Read head of the linear scale: 0.2 .. 1 um rms.
  machine.linear_encoder.noise_rms_mm: {uniform: {low: 0.0002, high: 0.001}}
  # Amplifier tuning as commissioned: +-30 % (3 sd) around the auto-tuned values.
  machine.amplifier.position_gain_rad_s: {normal: {mean: 70.0, sd: 7.0, clip: [49.0, 91.0]}}
  machine.amplifier.speed_gain_rad_s: {normal: {mean: 817.0, sd: 80.0, clip: [572.0, 1062.0]}}
  machine.amplifier.speed_integral_ms: {normal: {mean: 48.0, sd: 5.0, clip: [33.0, 63.0]}}
outputs: [dwell_max, truth_error, peak_torque, torque_clamp, flywheel_drop, faults]
yield: {metric: dwell_max_counts, max_counts: 1}
