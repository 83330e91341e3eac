# Gain-change rehearsal: retune the piecewise PID between cycles from the
# operator station (ControllerParameter 0x040, applied by the controller
# while the loop is open, bumpless), then switch the controller mode, and
# check that the punch still holds BDC through every dwell and nothing
# faults.  The retune: the second segment (from crank count 6300, mid-dwell)
# from Kp 3, Ki 0.5 to Kp 4, Ki 0.4; then the fixed-gain PID mode.
name: gain change
description: baseline cycle, segment-1 retune, mode change to PID, all between cycles
profile: ../profiles/sheet_forging.yaml
mode: lockstep
steps:
  - bring_up
  - arm
  - start
  - run: {cycles: 1, name: baseline}
  - set_gains: {segment: 1, kp: 4.0, ki: 0.4, name: retune}
  - run: {cycles: 1, name: retuned}
  - set_mode: {mode: pid}
  - run: {cycles: 1, name: fixed-pid}
  - stop
expect:
  - dwell_accuracy: {max_counts: 1, step: baseline}
  - dwell_accuracy: {max_counts: 1, step: retuned}
  - dwell_accuracy: {max_counts: 2, step: fixed-pid}
  - no_fault
  - deadline_misses: {max: 0}
