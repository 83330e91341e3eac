"""`press rehearse SCENARIO.yaml`: a scripted rehearsal with a pass or fail.

Modules, one job each: ``evidence`` (the recorded bus the verdict reads),
``steps`` (the step runner), ``expectations`` (the verdict), ``job`` (the
whole run: prepare, drive, report), ``cli`` (the command line).

Steps, in the order ``rehearse`` runs them:
  1. Load the scenario (rig/scenario.py): any unknown step, bad value or
     impossible expectation fails here, naming the file and line, before
     anything starts.
  2. Make the run directory ``runs/<name>`` (like ``press run``'s) with copies
     of the scenario and of every configuration file; the controller file
     is written there with ``auto_start: false`` -- the rig is the operator
     station and arms and starts the press itself.  Plan the profile if its
     image is stale (rig.session.ensure_image).
  3. Bus: the loopback hub, or the bus named by ``-i/-c/-b`` (one role may
     be external: real hardware on that bus).  The operator station
     (rig/operator.py) joins it: it records ``bus.log`` and is the only
     thing that talks to the controller.
  4. The steps, in order (``bring_up`` starts the emulated firmware and/or
     plant as separate processes, or waits for the external side's
     heartbeat).  Each step acts, then checks its own outcome (the state
     ControllerStatus reports, the acknowledgement, the cycles passing)
     within its timeout; a failed step skips the rest.  ``run`` counts
     index pulses from the SensorFrame's RevCounter; the steps after a run
     therefore act right after the index, far from the dwell.
  5. The end of the scenario is marked in the log (the evaluation stops
     there); the plant finishes its cycles (SIGUSR1), then the firmware and
     the plant are stopped, the controller first.
  6. Evaluate every expectation on the recorded bus (``Evidence``: the
     SensorFrames, ControllerStatus and ServoStatus frames up to the end
     mark) -- the same evidence whichever side was real -- plus the plant's
     truth trace for the servo torque when the plant is emulated; write
     ``summary.json`` (press run's analysis plus the rehearsal),
     ``report.xml`` (JUnit) and print each step's and expectation's result.
Exit status 0 when every step and expectation passed, 1 otherwise, 2 for a
bad scenario or options, 130 when interrupted (the run directory is still
complete).
"""

from __future__ import annotations

from .cli import cmd_rehearse, register
from .evidence import Evidence
from .job import rehearse
from .steps import Options, Rehearsal, StepFailed, StepResult

__all__ = ["Evidence", "Options", "Rehearsal", "StepFailed", "StepResult", "cmd_rehearse", "register", "rehearse"]
