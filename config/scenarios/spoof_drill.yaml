# Spoof drill: right after the dwell (crank count 6600, the slider low on
# its return) a second node starts commanding the slider's servo with the
# controller's own identifier and a valid E2E protection.  The controller
# must see a ServoCommand it did not send at once (command_spoof) and take
# its safe state; the amplifier sees the conflicting alive counters and
# stops itself.  With the slider frozen low, the next stroke would take the
# punch below the die floor, so the press must stop its crank: the
# controller's CrankStopRequest and the amplifier's alarm both drop the
# clutch-brake (plant/clutch_brake.py), and the crank stands within 15
# degrees of the first spoofed frame.  The rehearsal ends there: a stopped
# press is restarted by the operator's run command, not by the controller.
name: spoof drill
description: a second node on the controller's command identifier after the dwell; safe state, the crank stops
profile: ../profiles/sheet_forging.yaml
mode: lockstep
steps:
  - bring_up
  - arm
  - start
  - run: {cycles: 1, name: before}
  - inject: {node: firmware, plan: inject/spoofed_command.yaml, at_count: 6600, name: spoof}
  - wait_crank_stop: {name: stopped}
expect:
  - dwell_accuracy: {max_counts: 1, step: before}
  - fault: {name: command_spoof, after: spoof, within_ms: 11}
  - crank_stop: {after: spoof, within_deg: 15}
