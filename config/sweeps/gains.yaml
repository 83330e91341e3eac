# press sweep config/sweeps/gains.yaml -- the first gain segment's Kp x Ki
# grid around the paper's Kp 2, Ki 1 (section 4.4; the second segment, from
# count 6300, keeps Kp 3, Ki 0.5): 7 x 5 = 35 cases of 2 cycles, the
# nominal machine of config/press.yaml, one encoder-noise seed for all so the
# cells differ by the gains only.  report.png has the heat map.
name: gains
description: Kp x Ki of pid.segments[0] around the paper's gains
seed: 11
noise_seed: 1
cycles: 2
parameters:
  controller.pid.segments[0].kp: {grid: {from: 0.5, to: 3.5, steps: 7}}
  controller.pid.segments[0].ki: {grid: {from: 0.0, to: 2.0, steps: 5}}
outputs: [dwell_max, truth_error, peak_torque, torque_clamp, flywheel_drop, faults]
yield: {metric: dwell_max_counts, max_counts: 1}
