# Encoder-loss drill: the linear encoder fails inside the dwell (crank count
# 6200, mid-forming) for 15 ms.  The controller must see it at once
# (sensor_plausibility: the sensor node flags EncoderFault) and take its
# safe state (retract); the operator resets the fault once the encoder is
# back, later in the same stroke (the controller arms again), lets the
# press make one cycle armed so that the slider is back on the cam
# (feed-forward, loop open), starts, and production resumes holding BDC
# within +-1 count.  The fault is timed on the bus: ControllerStatus comes
# every 10 ms, so "within 11 ms" is "in the first status after the loss".
name: encoder loss drill
description: linear-encoder loss in the dwell, safe state, fault reset, one cycle armed, restart, production again
profile: ../profiles/sheet_forging.yaml
mode: lockstep
steps:
  - bring_up
  - arm
  - start
  - run: {cycles: 1, name: before}
  - inject: {node: plant, plan: inject/linear_encoder_loss.yaml, at_count: 6200, name: loss}
  - fault_reset: {expect_state: ARMED, at_count: 9000}
  - run: {cycles: 1, name: re-home}
  - start
  - run: {cycles: 1, name: after}
  - stop
expect:
  - fault: {name: sensor_plausibility, after: loss, within_ms: 11}
  - dwell_accuracy: {max_counts: 1, step: before}
  - dwell_accuracy: {max_counts: 1, step: after}
  - deadline_misses: {max: 0}
