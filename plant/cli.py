"""`press plant`: the press simulator and its servo amplifier as a CAN node."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from bus.dbc import load_database
from bus.inject import FaultyBus, add_inject_arguments, plan_from_args
from bus.transport import add_bus_arguments, bus_from_args
from core import rtsetup
from core.cliargs import add_lockstep_poll, deadline_ms_arg, existing_file, from_node, number
from core.config import CRANK_SPEED_RPM, DEFAULT_MACHINE, load_machine
from core.schema import ConfigError

from .node import ANSWER_SPIN_MAX_S, PlantNode
from .press import PressPlant

DEFAULT_OUT = "runs/plant"


def register(sub) -> None:
    p = sub.add_parser(
        "plant", help="run the press simulator node (sensors + servo amplifier)",
        description="The plant: crank drive, linkage, servo amplifier and motor, ballscrew, frame, workpiece "
                    "and sensors, on a CAN bus. Lockstep (default) answers each SensorFrame's command with "
                    "exactly one crank pulse; real time paces the crank by the wall clock. Writes trace.npz "
                    "(truth per pulse) and summary.json into --out on every exit (also Ctrl-C / SIGTERM).")
    p.add_argument("--machine", type=existing_file, default=str(DEFAULT_MACHINE), help="machine file (default: %(default)s)")
    p.add_argument("--dbc", type=existing_file, default=None, help="DBC file (default: config/press.dbc)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: one pulse per answered frame, deterministic; realtime: wall-clock paced "
                        "(default: %(default)s)")
    p.add_argument("--rpm", type=from_node(CRANK_SPEED_RPM), default=None,
                   help="idle crank speed, r/min (default: the machine file's simulation.crank_speed_rpm)")
    p.add_argument("--cycles", type=number(0, unit="crank revolutions", lo_open=True), default=None, help="stop after this many crank revolutions")
    p.add_argument("--duration", type=number(0, unit="s", lo_open=True), default=None, help="stop after this many seconds of wall time")
    p.add_argument("--seed", type=int, default=None, help="sensor noise seed (default: simulation.noise_seed)")
    p.add_argument("--slider-mm", type=float, default=None,
                   help="slider position at start, mm (the rig passes the feed-forward's first value; "
                        "default: simulation.start_slider_mm)")
    p.add_argument("--start-pulse", type=int, default=None,
                   help="crank pulse after TDC at start (default: simulation.start_crank_pulse)")
    p.add_argument("--deadline-ms", type=deadline_ms_arg, default=200.0,
                   help="lockstep: wall time to wait for a pulse's command before counting a missed "
                        "deadline (default: %(default)s)")
    add_lockstep_poll(p)
    p.add_argument("--ideal", action="store_true",
                   help="the ideal plant: nominal linkage, rigid frame, no backlash, ideal servo, no noise")
    p.add_argument("--linger", action="store_true",
                   help="after the last cycle write the trace, print 'cycles done' and stay on the bus until "
                        "SIGINT/SIGTERM before announcing NMT Stopped (the rig stops the controller first)")
    p.add_argument("--answer-poll-max-us", type=number(0, 10_000, "us"), default=ANSWER_SPIN_MAX_S * 1e6,
                   metavar="US",
                   help="real time: poll the bus for the answer to a published pulse (twice the average answer "
                        "time + 20 us, at most this long; the controller's send then wakes no one) before "
                        "sleeping for it; 0: sleep at once (default: %(default)g)")
    p.add_argument("--out", default=DEFAULT_OUT, help="trace.npz and summary.json directory (default: %(default)s)")
    add_bus_arguments(p)
    add_inject_arguments(p)
    rtsetup.add_arguments(p)
    p.set_defaults(func=cmd_plant)


def _range_check(args, machine) -> None:
    if args.rpm is not None and not 1.0 <= args.rpm <= 120.0:
        raise ConfigError("--rpm", "", f"{args.rpm} is out of range (allowed 1 .. 120 r/min)")
    n = machine.crank_encoder.pulses_per_rev
    if args.start_pulse is not None and not 0 <= args.start_pulse < n:
        raise ConfigError("--start-pulse", "", f"{args.start_pulse} is out of range (allowed 0 .. {n - 1})")
    if args.cycles is not None and not args.cycles > 0:
        raise ConfigError("--cycles", "", f"{args.cycles} must be positive")
    sc = machine.servo_command
    if args.slider_mm is not None and not sc.slider_min_mm <= args.slider_mm <= sc.slider_max_mm:
        raise ConfigError("--slider-mm", "", f"{args.slider_mm} is out of range (allowed "
                                             f"{sc.slider_min_mm:g} .. {sc.slider_max_mm:g} mm, servo_command)")


def cmd_plant(args: argparse.Namespace) -> int:
    machine = load_machine(args.machine)
    _range_check(args, machine)
    db = load_database(args.dbc) if args.dbc else load_database()
    plant = PressPlant.from_machine(machine, ideal=args.ideal, rpm=args.rpm, start_pulse=args.start_pulse,
                                    slider_mm=args.slider_mm, seed=args.seed)
    P = plant.params
    meta = {"machine": args.machine, "ideal": args.ideal, "argv": sys.argv[1:]}
    print(f"press plant: {args.mode}, {P.idle_rpm:g} r/min, seed {P.seed}, start pulse {P.start_pulse}, "
          f"slider {P.start_slider_mm:g} mm, sample {P.amplifier.sample_s * 1e6:g} us, out {args.out}",
          file=sys.stderr, flush=True)
    plan = plan_from_args(args, db)
    bus = bus_from_args(args)
    hooks = {}
    if plan is not None:      # injector events on the simulated clock
        bus = FaultyBus(bus, plan, plan.seed, db=db, clock=lambda: plant.t)
        hooks[signal.SIGUSR2] = lambda name: bus.trigger()    # SIGUSR2 arms the after_trigger rules
        meta["inject"] = {"seed": bus.seed, "plan": plan.source, "rules": plan.describe()}
        print(f"press plant: injecting faults ({plan.describe()}), seed {bus.seed}", file=sys.stderr, flush=True)
    try:
        node = PlantNode(bus, plant, db, mode=args.mode, cycles=args.cycles, deadline_s=args.deadline_ms / 1e3,
                         out_dir=args.out, meta=meta, answer_poll_max_s=args.answer_poll_max_us * 1e-6,
                         lockstep_poll_s=args.lockstep_poll_us * 1e-6)
        node.meta["timing_setup"] = rtsetup.apply_from_args(args)
        rc = node.run(duration_s=args.duration, linger=args.linger, hooks=hooks)
    finally:
        bus.shutdown()
        if plan is not None:
            bus.write_stats(Path(args.out) / "inject.json")
    s = node.summary()
    print(f"press plant: {s.pulses} pulses ({s.cycles:.2f} rev), missed {s.missed_deadlines}, "
          f"rejected {s.commands.rejected_total}, late {s.commands.late}, flywheel drop "
          f"{s.crank.flywheel_drop_percent:.2f} %, stopped by {s.meta.get('stopped_by')}",
          file=sys.stderr)
    return rc
