# The linear encoder's read head loses the scale for 50 pulses inside the
# second cycle's dwell (the plant's 16,200th SensorFrame: crank count 6200 of
# revolution 2 when the run starts at the index, as `press run` and
# `press sweep` do): the sensor node flags EncoderFault, the controller must
# latch sensor_plausibility and retract.
rules:
  - action: offset
    direction: tx
    ids: [SensorFrame]
    signal: EncoderFault
    add: 1
    start: 16200
    count: 50
    comment: read head lost the scale for 50 pulses in the second dwell
