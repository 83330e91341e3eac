# Production-readiness rehearsal of sheet forging (config/profiles/sheet_forging.yaml):
# bring the press up, arm and start it from the operator station, run
# production cycles with the paper's piecewise PID, stop it as an operator
# would.  Pass: the punch holds BDC within +-1 linear-encoder count (0.02 mm)
# through every dwell after the first cycle (paper section 4.4, Fig. 19), no
# fault, the servo's torque never on its clamp and its peak at most 50 % of
# rated above the plan's prediction (over the whole rehearsal, the Arm's
# catch-up included), no late tick.
name: sheet forging production readiness
description: operator bring-up, three production cycles, operator stop
profile: ../profiles/sheet_forging.yaml
mode: lockstep
steps:
  - bring_up
  - arm
  - start
  - run: {cycles: 3, name: production}
  - stop
expect:
  - dwell_accuracy: {max_counts: 1, skip_cycles: 1, step: production}
  - no_fault
  - servo_torque: {over_plan_percent_rated: 50}
  - deadline_misses: {max: 0}
