# bus/inject.py plan, switched on by the encoder-loss drill's inject step
# (press rehearse arms it in the plant's bus: every rule waits for its step).
# The punch's linear-encoder read head loses the scale for 50 crank pulses
# (15 ms at 20 r/min): the sensor node keeps sending valid SensorFrames
# (E2E resealed) with EncoderFault set, as an encoder interface that monitors
# its signal does.  The frames are changed on their way out of the plant, so
# the bus (and bus.log) carries what the controller saw.
rules:
  - action: offset
    direction: tx
    ids: [SensorFrame]
    signal: EncoderFault
    add: 1
    count: 50
    comment: linear encoder read head lost the scale for 50 pulses
