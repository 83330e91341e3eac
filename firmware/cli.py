"""`press firmware`, `press firmware-vectors`, `press firmware-golden`."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from pathlib import Path

from bus.dbc import DEFAULT_DBC, load_database
from bus.inject import FaultyBus, add_inject_arguments, plan_from_args
from bus.transport import add_bus_arguments, bus_from_args
from core import rtsetup
from core.cliargs import add_lockstep_poll, existing_file, from_node, number
from core.config import CRANK_SPEED_RPM, REPO_ROOT, load_machine
from core.schema import ConfigError

from . import c_isr, golden
from .config import DEFAULT_CONTROLLER, build_params, check_against_image, load_controller
from .node import FirmwareNode
from .table_image import ImageError, TableImage
from .vectors import export

DEFAULT_IMAGE = "out/plan/sheet_forging.img"


def register(sub) -> None:
    p = sub.add_parser("firmware", help="run the controller CAN node (fixed-point ISR, supervisor)",
                       description="The controller node: answers every SensorFrame with a ServoCommand, "
                                   "sends ControllerStatus/Timing/Heartbeat, writes telemetry.npz and "
                                   "summary.json on exit (also on Ctrl-C / SIGTERM).")
    p.add_argument("--config", type=existing_file, default=str(DEFAULT_CONTROLLER), help="controller YAML (default: %(default)s)")
    p.add_argument("--image", default=DEFAULT_IMAGE,
                   help="table image from `press plan` (default: %(default)s); a missing file is refused, an "
                        "image that fails its checks keeps the node in INIT with bad_image")
    p.add_argument("--machine", type=existing_file, default=None,
                   help="machine file the image must fit (encoder, lead, soft limits); a mismatch is a bad image")
    p.add_argument("--rpm", type=from_node(CRANK_SPEED_RPM), default=None,
                   help="the press's crank speed, r/min (the run configuration: `press run` passes the plant's); "
                        "an image planned for another speed is a bad image")
    p.add_argument("--dbc", type=existing_file, default=None, help="DBC file (default: config/press.dbc)")
    p.add_argument("--out", default="runs/firmware", help="telemetry and summary directory (default: %(default)s)")
    p.add_argument("--lockstep", action="store_true",
                   help="timers from the crank tick count, not the clock (bit-for-bit reproducible)")
    p.add_argument("--measure", action="store_true", help="measure ISR time and latency in lockstep mode too")
    add_lockstep_poll(p)
    p.add_argument("--auto-start", action="store_true", help="arm and start without an operator station")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="ISR implementation: the Python firmware or its C port (firmware/c, built on first use); "
                        "default %(default)s")
    p.add_argument("--duration", type=number(0, unit="s", lo_open=True), default=None,
                   help="stop after this many seconds")
    p.add_argument("--max-ticks", type=number(1, integer=True), default=None,
                   help="stop after this many sensor frames")
    p.add_argument("--rt-spin", action="store_true",
                   help="real time: poll the bus (yielding) from the host's wake-up margin before the next "
                        "expected SensorFrame instead of blocking (firmware/node.py _loop_spin)")
    add_bus_arguments(p)
    add_inject_arguments(p)
    rtsetup.add_arguments(p)
    p.set_defaults(func=cmd_firmware)

    v = sub.add_parser("firmware-vectors", help="export fixed-point test vectors (CSV) for a C port")
    v.add_argument("--out", default="out/firmware-vectors", help="output directory (default: %(default)s)")
    v.add_argument("--seed", type=int, default=1, help="operand seed (default: %(default)s)")
    v.add_argument("--count", type=number(1, 1_000_000, integer=True), default=400, help="random operands per op (default: %(default)s)")
    v.set_defaults(func=cmd_vectors)

    g = sub.add_parser("firmware-golden", help="check the ISR golden trace, or regenerate it (--write)")
    g.add_argument("--write", action="store_true", help="regenerate tests/fixtures/firmware/golden_trace.csv")
    g.set_defaults(func=cmd_golden)


def load_image(path: str, machine=None, rpm: float | None = None):
    """(image, error message): a bad image is not fatal -- the node runs in
    INIT with BadImage and refuses to arm.  With a machine (a loaded
    machine file) an image planned for another machine is bad too, and with
    the press's crank speed (``rpm``) one planned for another speed."""
    try:
        img = TableImage.load(path)
    except ImageError as exc:
        return None, str(exc)
    if machine is not None:
        bad = img.machine_mismatches(machine)
        if bad:
            return None, f"{path}: planned for another machine: " + "; ".join(bad)
    if rpm is not None:
        bad_speed = img.speed_mismatch(rpm)
        if bad_speed:
            return None, f"{path}: {bad_speed}"
    return img, None


def cmd_firmware(args) -> int:
    if not Path(args.image).is_file():     # a user's mistake: refused before the node starts
        raise ConfigError("--image", "", f"{args.image}: file not found (make one with `press plan`)")
    cfg = load_controller(args.config)
    # the gain schedule and the smoothing rates at the press's speed (--rpm)
    params = build_params(cfg, source=args.config, rpm=args.rpm)
    if args.auto_start:
        params = dataclasses.replace(params, auto_start=True)
    machine = None
    if args.machine:
        machine = load_machine(args.machine)
    image, err = load_image(args.image, machine, args.rpm)
    if not err:
        check_against_image(params, image.n)
    if args.impl == "c":      # build (make is incremental) and load the C controller before the bus opens
        try:
            c_isr.lib()
        except c_isr.BuildError as exc:
            print(f"press firmware: --impl c: {str(exc).splitlines()[0]} (see make -C firmware/c host)",
                  file=sys.stderr)
            return 2 if isinstance(exc, c_isr.ImplError) else 1
    db = load_database(args.dbc or DEFAULT_DBC)
    plan = plan_from_args(args, db)
    bus = bus_from_args(args)            # a bus that cannot be opened: refused before the node says anything
    if err:
        print(f"press firmware: table image rejected, staying in INIT: {err}", file=sys.stderr)
    hooks = {}
    if plan is not None:
        bus = FaultyBus(bus, plan, plan.seed, db=db)
        hooks[signal.SIGUSR2] = lambda name: bus.trigger()    # SIGUSR2 arms the after_trigger rules
    try:
        node = FirmwareNode(bus, image, params, db, lockstep=args.lockstep, spin=args.rt_spin,
                            measure=True if args.measure else None, out_dir=args.out, image_error=err,
                            meta={"config": args.config, "image": args.image, "argv": sys.argv[1:]},
                            impl=args.impl, lockstep_poll_s=args.lockstep_poll_us * 1e-6)
        if plan is not None:
            bus.clock = lambda: node.now_us() * 1e-6      # injector events in the node's time base
            node.meta["inject"] = {"seed": bus.seed, "plan": plan.source, "rules": plan.describe()}
            print(f"press firmware: injecting faults ({plan.describe()}), seed {bus.seed}", file=sys.stderr)
        print(f"press firmware: {'lockstep' if args.lockstep else 'real-time'} on "
              f"{getattr(args, 'interface', '?')}:{getattr(args, 'channel', '?')}, "
              f"out {args.out}", file=sys.stderr)
        node.meta["timing_setup"] = rtsetup.apply_from_args(args)
        rc = node.run(duration_s=args.duration, max_ticks=args.max_ticks, hooks=hooks)
    finally:
        bus.shutdown()
        if plan is not None:
            bus.write_stats(Path(args.out) / "inject.json")
    s = node.summary()
    isr = s.isr_time
    timing = f", ISR median {isr.median_us:.1f} us p99 {isr.p99_us:.1f} us" if isr else ""
    print(f"press firmware: {s.ticks} ticks, state {s.state}, faults {s.faults['active'] or 'none'}"
          f"{timing}, late ticks {s.deadline_misses}; wrote {Path(args.out) / 'summary.json'}", file=sys.stderr)
    return rc


def cmd_vectors(args) -> int:
    for p in export(args.out, seed=args.seed, count=args.count):
        print(p)
    return 0


def cmd_golden(args) -> int:
    if args.write:
        path = golden.write()
        print(f"wrote {path.relative_to(REPO_ROOT)}: review the diff before committing")
        return 0
    diffs = golden.compare()
    if diffs:
        print("golden trace differs:\n" + "\n".join(diffs), file=sys.stderr)
        return 1
    print(f"golden trace {golden.TRACE.relative_to(REPO_ROOT)} matches")
    return 0


__all__ = ["register", "ConfigError"]
