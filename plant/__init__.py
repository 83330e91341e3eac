"""The press as the controller sees it: physics, sensors, servo amplifier, CAN node.

One module per component, in the order a crank pulse runs them
(``press.PressPlant.step_pulse`` states the steps):

    crank_drive   induction motor (torque ~ slip), belt, flywheel, gearing; exact per pulse
    frame         punch force -> crank torque and slider force (virtual work); ram weight
    forming       sheet forging: elastic-plastic blank in series with the frame's stiffness
    amplifier     MR-J2S-class digital position (P + speed feed-forward) and speed PI loops,
                  torque and speed limits, command watchdog, quick stop
    servo_motor   current-loop lag and rotor motion, integrated exactly over a sample
    ballscrew     screw, nut backlash (flight across the play), slider, guide friction, brake
    mechanism     linkage kinematics, nominal and as built (scalar kernel for the plant)
    sensors       crank encoder (10,000 pulses/rev, index offset), linear encoder (0.02 mm)
    press         PressPlant: the pure simulation object (no clock, seeded noise only)
    trace         the truth trace written by the node (trace.npz)
    node          PlantNode: Plant + Amplifier CAN nodes, lockstep and real time
    cli           ``press plant``
"""
