# bus/inject.py plan, switched on by the spoof drill's inject step (press
# rehearse arms it in the controller's bus: every rule waits for its step).
# A second node commands the slider's servo: right after every SensorFrame
# it sends a ServoCommand with the controller's identifier, a valid E2E
# protection and the alive counter following the controller's, echoing the
# crank count, with a target inside the soft limits (2 mm above the slider's
# lower limit) -- the smart spoofer of rig/fault_cases.py.  It goes on the
# bus and to the controller's own receive queue, as a frame from another
# node would.
rules:
  - action: spoof
    ids: [SensorFrame]
    message: ServoCommand
    signals: {Enable: 1, TargetPosition: 786432}
    copy: {CrankCountEcho: SensorFrame.CrankCount}
    e2e: follow
    to: both
    count: 400
    comment: a second node on the controller's command identifier
