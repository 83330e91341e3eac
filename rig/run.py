"""`press run`: the end-to-end run, plant and firmware as separate processes.

Steps, in the order ``execute`` runs them:
  1. Make the run directory ``runs/<name>`` and copy into it every
     configuration file the run uses (the controller file is written there
     with the run's mode, so the run can be repeated from its directory).
  2. Plan the profile if its table image is missing, unreadable or stale
     (the image header carries the SHA-256 of the profile and machine files).
  3. Bus: a ``press_ipc`` channel of the run's own (no broker process), or
     the loopback hub (``press hub --port 0``) with ``--hub``, unless a bus
     was named with ``-i/-c``; the rig joins the bus itself to record it
     (candump ``bus.log``) and to follow progress.
  4. Start the firmware (lockstep timers, auto start) and wait for its
     heartbeat; then start the plant with the slider at the feed-forward's
     value for its first pulse.  The plant runs ``cycles`` revolutions and
     exits; a node that dies early stops the run, which is marked failed with
     the reason.  Ctrl-C (or SIGTERM) stops the nodes cleanly: each writes its
     telemetry / truth trace and summary on the way out.
  5. Stop the firmware, the recorder and the hub; analyse the artefacts
     (``rig.analysis``) into ``summary.json``, print the summary table and
     write the plots.
Whatever happens, the run directory ends with a ``summary.json`` saying how
the run ended (``completed``: the cycles ran and the controller latched no
fault; ``faulted``: they ran, but it did, the faults are the reason;
``failed`` with the reason; ``interrupted``).  In real time the plant keeps
publishing after its cycles (its epilogue, recorded nowhere) until the rig has
stopped the controller, so the end of a run latches nothing.

Before step 1, ``check_spec`` validates everything a user can get wrong --
the profile, machine, controller and injection files, the mode, cycles,
speed and seed ranges, the SCHED_FIFO priority, the run name and the bus
(interface, SocketCAN, socketcand server; none given: the run's own
press_ipc channel, or ``--hub``) -- and raises ConfigError (exit 2) before a
directory or a process exists; a run refused later in steps 1-2 removes its
directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import yaml
from tqdm import tqdm

from bus.inject import load_plan
from bus.mirror import add_mirror_arguments, bus_args_from, open_mirror
from bus.node_runner import atomic_write_json
from bus.recorder import BusLog
from bus.transport import interface_name
from core.cliargs import (DEFAULT_LOCKSTEP_POLL_US, MAX_LOCKSTEP_POLL_US, add_lockstep_poll, deadline_ms_arg,
                          existing_file, from_node, number)
from core.config import CRANK_SPEED_RPM, DEFAULT_MACHINE, DEFAULT_PROFILE, REPO_ROOT, load_machine, load_profile
from core.schema import ConfigError
from firmware.config import load_controller
from plant.node import CYCLES_DONE
from planner.errors import RevisionError

from .analysis import analyse, print_table, write_plots
from .procs import press_argv
from .scenario import CONTROLLER_MODES
from .session import (RunFailed, RunSession, boost_listener, check_bus, check_run_name,  # noqa: F401 (re-exports)
                      ensure_image, realtime_args, resolve_fifo, run_rpm)
from .sweep.overrides import parse_sets, write_overridden

DEFAULT_CONTROLLER = REPO_ROOT / "config" / "controller.yaml"
#: controller modes, the DBC's OperatorCommand.Mode value table in the YAML spelling (open_loop, p, ...)
MODES = CONTROLLER_MODES
#: old command-line spellings still accepted (README before the one-spelling rule used --controller open-loop)
MODE_ALIASES = {"open-loop": "open_loop"}


#: --cycles: crank revolutions, more than 0 and at most this many
MAX_CYCLES = 1000.0
cycles_arg = number(0.0, MAX_CYCLES, "crank revolutions", lo_open=True)
rpm_arg = from_node(CRANK_SPEED_RPM)
seed_arg = number(0, (1 << 63) - 1, integer=True)


def controller_mode(text: str) -> str:
    """argparse type of ``--controller``: the mode's one spelling, or an old alias of it."""
    mode = MODE_ALIASES.get(text, text)
    if mode not in MODES:
        close = difflib.get_close_matches(text, [*MODES, *MODE_ALIASES], n=1, cutoff=0.6)
        hint = f"did you mean {MODE_ALIASES.get(close[0], close[0])!r}? " if close else ""
        raise argparse.ArgumentTypeError(f"{text!r} is not a controller mode ({hint}allowed: {', '.join(MODES)})")
    return mode


def _in(value, arg_type, option: str):
    """A RunSpec field checked with its command-line type (RunSpec is also built in code)."""
    try:
        return arg_type(str(value))
    except argparse.ArgumentTypeError as exc:
        raise ConfigError(option, "", str(exc)) from None


def check_spec(spec: "RunSpec") -> None:
    """Every user mistake in ``spec``, as ConfigError, before anything is made or started."""
    for option, path in (("--profile", spec.profile), ("--machine", spec.machine),
                         ("--controller-config", spec.controller),
                         ("--inject-firmware", spec.inject_firmware), ("--inject-plant", spec.inject_plant)):
        if path is not None:
            _in(path, existing_file, option)
    load_machine(spec.machine)
    load_profile(spec.profile)
    load_controller(spec.controller)
    for plan_path in (spec.inject_firmware, spec.inject_plant):
        if plan_path is not None:
            load_plan(plan_path)
    if spec.mode not in ("lockstep", "realtime"):
        raise ConfigError("--mode", "", f"{spec.mode!r} is not allowed (allowed: lockstep, realtime)")
    if spec.controller_mode is not None and spec.controller_mode not in MODES:
        raise ConfigError("--controller", "", f"{spec.controller_mode!r} is not allowed (allowed: {', '.join(MODES)})")
    _in(spec.cycles, cycles_arg, "--cycles")
    _in(spec.deadline_ms, deadline_ms_arg, "--deadline-ms")
    _in(spec.lockstep_poll_us, number(0.0, MAX_LOCKSTEP_POLL_US, "us"), "--lockstep-poll-us")
    if spec.rpm is not None:
        _in(spec.rpm, rpm_arg, "--rpm")
    if spec.seed is not None:
        _in(spec.seed, seed_arg, "--seed")
    if spec.name is not None:
        run_dir = Path(spec.runs_dir) / check_run_name(spec.name)
        if run_dir.exists() and any(run_dir.iterdir()):
            raise ConfigError("--name", "", f"run directory {run_dir} already exists and is not empty "
                                            "(choose another --name or remove it)")
    if spec.fifo is not None:
        resolve_fifo(spec.fifo)
    check_bus(spec.bus_args)


@dataclass
class RunSpec:
    name: str | None = None
    runs_dir: Path = Path("runs")
    profile: Path = DEFAULT_PROFILE
    machine: Path = DEFAULT_MACHINE
    controller: Path = DEFAULT_CONTROLLER
    mode: str = "lockstep"               # lockstep | realtime
    controller_mode: str | None = None   # one of MODES; None keeps the controller file's
    fixed_gains: dict | None = None      # overrides pid.fixed (experiment)
    cycles: float = 3.0
    rpm: float | None = None
    seed: int | None = None
    bus_args: list[str] = field(default_factory=list)   # -i/-c/-b ... for the nodes; empty: press_ipc
    hub: bool = False                    # no bus_args: start a loopback hub instead of a press_ipc channel
    # real time: the nodes' set-up (rig/session.py realtime_args) with SCHED_FIFO
    # at fifo (None: 80 where permitted; 0: normal scheduling); off for callers
    # that pass their own set-up in firmware_args / plant_args (press timing)
    fifo: int | None = None
    rt_setup: bool = True
    plots: bool = True
    progress: bool = True
    image_dir: Path = REPO_ROOT / "out" / "plan"
    deadline_ms: float = 1000.0
    # lockstep: both nodes poll the bus this long before blocking (bus/waiting.py AdaptivePoll; 0: block)
    lockstep_poll_us: float = DEFAULT_LOCKSTEP_POLL_US
    startup_timeout_s: float = 30.0      # wait for the firmware's first heartbeat (an emulated guest needs more)
    stop_grace_s: float = 10.0           # SIGTERM to SIGKILL: time a node has to write its telemetry and summary
    mirror: dict | None = None           # forward the bus to a second python-can bus (bus/mirror.py)
    # timing runs (rig/timing.py): extra arguments per process, and whether the
    # rig records the bus itself (a recorder is one more receiver of every frame)
    firmware_args: list[str] = field(default_factory=list)
    plant_args: list[str] = field(default_factory=list)
    hub_args: list[str] = field(default_factory=list)
    record: bool = True
    relative_timestamps: bool = False     # bus.log timestamps from the first frame (default: Unix epoch)
    hub_client: str = "socketcand"        # python-can interface the nodes use on the hub (or press_socketcand)
    # fault injection (bus/inject.py): an injection plan per node process (its
    # bus is wrapped in a FaultyBus) and the injectors' seed (None: the plans')
    inject_firmware: Path | None = None
    inject_plant: Path | None = None
    inject_seed: int | None = None
    impl: str = "python"                  # the firmware's ISR: python, or c (firmware/c, via firmware/c_isr.py)
    # --set KEY=VALUE overrides of the machine, profile and controller files
    # (rig/sweep/overrides.py: validated (target, value) pairs); the overridden
    # files are written into the run directory and the image is planned there
    overrides: list = field(default_factory=list)


# -- helpers ---------------------------------------------------------------------

def _run_name(spec: RunSpec) -> str:
    return spec.name or time.strftime("%Y%m%d-%H%M%S")


def _write_controller(spec: RunSpec, dest: Path) -> Path:
    load_controller(spec.controller)  # validate the source first: errors name the user's file
    raw = yaml.safe_load(Path(spec.controller).read_text())
    raw["auto_start"] = True
    if spec.controller_mode:
        raw["mode"] = spec.controller_mode
    if spec.fixed_gains:
        raw["pid"]["fixed"] = {**raw["pid"]["fixed"], **spec.fixed_gains}
    out = dest / "controller.yaml"
    out.write_text("# Written by press run from " + str(spec.controller) + "\n" + yaml.safe_dump(raw, sort_keys=False))
    load_controller(out)
    return out


class _Watcher:
    """The rig's own bus client: records every frame, counts sensor frames and
    notes the first heartbeat of each node (and forwards every frame to a
    mirror bus, when given)."""

    def __init__(self, bus, log_path: Path, sensor_id: int, heartbeat_ids: dict[str, int], mirror=None,
                 relative: bool = False):
        self.bus = bus
        self.log = BusLog(log_path, relative=relative)
        self.sensor_frames = 0
        self.heartbeat_first: dict[int, float] = {}     # frame id -> monotonic s of its first heartbeat
        self._sensor_id = sensor_id
        self._hb_ids = frozenset(heartbeat_ids.values())
        self.mirror = mirror
        self._notifier = can.Notifier(bus, [self.log, self._count] + ([mirror] if mirror else []), timeout=0.05)

    def _count(self, msg) -> None:
        aid = msg.arbitration_id
        if aid == self._sensor_id:
            self.sensor_frames += 1
        elif aid in self._hb_ids:
            self.heartbeat_first.setdefault(aid, time.monotonic())

    def close(self) -> None:
        try:
            self._notifier.stop(timeout=1.0)
        finally:
            self.log.close()
            self.bus.shutdown()
            if self.mirror is not None:
                self.mirror.stop()


# -- the run -----------------------------------------------------------------------

def execute(spec: RunSpec, log=print) -> tuple[Path, dict]:
    """Run end to end; returns (run directory, summary).  Never leaves a node running.
    Bad input raises ConfigError before anything is made (``check_spec``); a run refused later in its
    set-up removes its directory again."""
    check_spec(spec)
    ses = None
    try:
        if spec.overrides:
            # the overridden files live in the run directory: it is made first
            ses = RunSession.create(spec.runs_dir, _run_name(spec), log)
            files = {"machine": spec.machine, "profile": spec.profile, "controller": spec.controller}
            spec = dataclasses.replace(spec, **write_overridden(spec.overrides, files, ses.run_dir / "set"),
                                       image_dir=ses.run_dir / "plan")
        # 2 (first: a plan the machine cannot run stops here, before any node, and
        # without overrides before any directory)
        rpm = run_rpm(Path(spec.profile), spec.rpm)
        image_src, the_plan = ensure_image(Path(spec.profile), Path(spec.machine), spec.image_dir, log, rpm=rpm)
        if ses is None:
            ses = RunSession.create(spec.runs_dir, _run_name(spec), log)
        return _execute(spec, ses, log, rpm, image_src, the_plan)
    except ConfigError:
        if ses is not None:
            ses.discard()       # refused at its configuration check: leave nothing behind
        raise


def _execute(spec: RunSpec, ses: RunSession, log, rpm: float, image_src: Path, the_plan) -> tuple[Path, dict]:
    run_dir = ses.run_dir
    t_start = time.time()
    status = {"status": "running", "reason": None}
    summary: dict = {}
    seed = spec.seed if spec.seed is not None else int(load_machine(spec.machine).simulation.noise_seed)
    log(f"run {run_dir} (seed {seed}, {spec.mode}, {spec.cycles:g} cycles, {rpm:g} r/min, firmware {spec.impl})")

    # 1. configuration copies
    ses.copy_config(spec.profile, spec.machine)
    controller_file = _write_controller(spec, ses.cfg_dir)
    inject_argv = {}
    for node_name, plan_path in (("firmware", spec.inject_firmware), ("plant", spec.inject_plant)):
        if plan_path is not None:
            load_plan(plan_path)          # validate first: errors name the user's file
            dest = ses.cfg_dir / f"inject-{node_name}.yaml"
            shutil.copy2(plan_path, dest)
            inject_argv[node_name] = ["--inject", str(dest)] + (
                ["--inject-seed", str(spec.inject_seed)] if spec.inject_seed is not None else [])

    # 2. image (planned above)
    image = ses.copy_image(image_src)
    machine = the_plan.machine
    # from here on the run has started: a problem is a failed run (exit 1), recorded in summary.json
    start_pulse = int(machine.simulation.start_crank_pulse)
    start_slider = float(the_plan.s_pulse[start_pulse % len(the_plan.s_pulse)])

    watcher = None
    interrupted = False
    try:
        with ses.signals():
            # 3. bus
            bus_args = ses.open_bus(spec.bus_args, spec.hub_args, spec.hub_client, hub=spec.hub)
            rt = {"firmware": [], "plant": []}
            if spec.mode == "realtime" and spec.rt_setup:
                fifo = resolve_fifo(spec.fifo)
                rt = {who: realtime_args(who, fifo) for who in rt}
                log(f"real time: SCHED_FIFO {fifo or 'off'}; firmware {' '.join(rt['firmware'])}; "
                    f"plant {' '.join(rt['plant'])}")
            if spec.record:
                watcher = _Watcher(ses.client(), run_dir / "bus.log", ses.wiring.frame_id("SensorFrame"),
                                   ses.heartbeat_ids, mirror=open_mirror(spec.mirror),
                                   relative=spec.relative_timestamps)
                ses.listener = watcher
                if rt["firmware"]:
                    boost_listener(watcher._notifier, fifo)   # real time: the recorder keeps reading

            # 4. firmware (up when its heartbeat is on the bus), then plant
            poll = ["--lockstep-poll-us", f"{spec.lockstep_poll_us:g}"] if spec.mode == "lockstep" else []
            fw_argv = press_argv(
                "firmware", "--config", str(controller_file), "--image", str(image),
                "--machine", str(spec.machine), "--rpm", f"{rpm:g}",
                "--out", str(run_dir / "firmware"), "--auto-start", "--impl", spec.impl,
                *(["--lockstep"] if spec.mode == "lockstep" else []), *poll, *bus_args, *rt["firmware"],
                *spec.firmware_args,
                *inject_argv.get("firmware", []),
            )
            ses.start_node("firmware", fw_argv, ["controller"], spec.startup_timeout_s)
            plant_argv = press_argv(
                "plant", "--machine", str(spec.machine), "--mode", spec.mode, "--cycles", f"{spec.cycles:g}",
                "--seed", str(seed), "--slider-mm", f"{start_slider:.6f}", "--out", str(run_dir / "plant"),
                "--deadline-ms", f"{spec.deadline_ms:g}", "--linger",
                "--rpm", f"{rpm:g}", *poll, *bus_args, *rt["plant"], *spec.plant_args,
                *inject_argv.get("plant", []),
            )
            plant = ses.start_node("plant", plant_argv)

            total = int(round(spec.cycles * machine.crank_encoder.pulses_per_rev))
            bar = None
            if spec.progress:
                # counted in sensor frames, shown in cycles (crank revolutions)
                ppr = machine.crank_encoder.pulses_per_rev
                bar = tqdm(total=total, unit="cycle", unit_scale=1.0 / ppr, desc="press run", file=sys.stderr,
                           leave=False, mininterval=0.25, dynamic_ncols=True,
                           bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} cycles "
                                      "[{elapsed}<{remaining}]")
            shown = 0
            # The plant lingers after its last cycle: stop the controller first
            # (as an operator would), then the press.
            cycles_done = run_dir / "plant" / CYCLES_DONE
            while not cycles_done.exists():
                dead = ses.nodes.dead()
                if dead:
                    n = dead[0]
                    raise RunFailed(f"{n.name} died (status {n.returncode}) during the run:\n{n.tail()}")
                if bar is not None and watcher is not None and watcher.sensor_frames > shown:
                    bar.update(min(watcher.sensor_frames, total) - shown)
                    shown = min(watcher.sensor_frames, total)
                time.sleep(0.01)
            if bar is not None:
                bar.update(total - shown)
                bar.close()
            status = {"status": "completed", "reason": None}
    except KeyboardInterrupt:
        interrupted = True
        status = {"status": "interrupted", "reason": "interrupted by the operator (SIGINT/SIGTERM)"}
        log("interrupted: stopping the nodes")
    except RunFailed as exc:
        status = {"status": "failed", "reason": str(exc)}
        log(f"run failed: {exc}")
    except (ConfigError, ConnectionError, OSError) as exc:
        status = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
        log(f"run failed: {exc}")
    finally:
        # 5. stop everything (firmware first, then the plant, then the hub)
        exit_codes = ses.stop(("firmware", "plant"), spec.stop_grace_s)
        if watcher is not None:
            time.sleep(0.2)  # let the last frames reach the recorder
            watcher.close()
        exit_codes.update(ses.stop_all())
        summary = {
            **status,
            "run_dir": str(run_dir),
            "seed": seed,
            "mode": spec.mode,
            "controller_mode": spec.controller_mode,
            "cycles_requested": spec.cycles,
            "rpm": rpm,
            "rpm_source": "--rpm" if spec.rpm else "profile",
            "bus": ses.bus_label(),
            "exit_codes": exit_codes,
            "wall_time_s": time.time() - t_start,
            "image": str(spec.image_dir / image.name),
        }
        if watcher is not None and watcher.mirror is not None:
            summary["mirror"] = watcher.mirror.stats()
        if inject_argv:
            summary["inject"] = _inject_summary(run_dir, spec)
        try:
            summary.update(analyse(run_dir, the_plan))
        except Exception as exc:  # analysis must never cost the run its summary
            summary["analysis_error"] = f"{type(exc).__name__}: {exc}"
        if summary["status"] == "completed":
            summary.update(_fault_status(summary))
        atomic_write_json(run_dir / "summary.json", summary, trailing_newline=False)
    if spec.plots and "analysis_error" not in summary:
        try:
            write_plots(run_dir, the_plan)
        except Exception as exc:
            summary["plot_error"] = f"{type(exc).__name__}: {exc}"
            atomic_write_json(run_dir / "summary.json", summary, trailing_newline=False)
    print_table(summary, log)
    if interrupted:
        raise KeyboardInterrupt
    return run_dir, summary


def _fault_status(summary: dict) -> dict:
    """``completed`` means the cycles ran and no fault was latched: a
    controller that ended in FAULT (or with a latched fault) makes the run
    ``faulted``, with the faults as the reason."""
    fw = summary.get("firmware") or {}
    faults = fw.get("faults")
    active = (faults.get("active") if isinstance(faults, dict) else faults) or []
    if fw.get("state") == "FAULT" or active:
        return {"status": "faulted",
                "reason": f"the controller ended in {fw.get('state')} with faults {', '.join(active) or 'none'}"}
    return {}


def _inject_summary(run_dir: Path, spec: RunSpec) -> dict:
    """Plans, seeds and counters of the nodes' injectors (their inject.json)."""
    out: dict = {"seed": spec.inject_seed}
    for name, plan in (("firmware", spec.inject_firmware), ("plant", spec.inject_plant)):
        if plan is None:
            continue
        try:
            st = json.loads((run_dir / name / "inject.json").read_text())
        except (OSError, ValueError):
            st = {"error": "no inject.json (the node did not exit cleanly)"}
        ev = st.pop("events", [])
        out[name] = {"plan": str(plan), **st, "events": len(ev), "first_events": ev[:20]}
    return out


# -- command line -------------------------------------------------------------------

def add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", type=existing_file, default=str(DEFAULT_PROFILE),
                   help="motion profile (default: %(default)s)")
    p.add_argument("--machine", type=existing_file, default=str(DEFAULT_MACHINE),
                   help="machine file (default: %(default)s)")
    p.add_argument("--controller-config", type=existing_file, default=str(DEFAULT_CONTROLLER),
                   help="controller file (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep (deterministic) or realtime (paced by the wall clock); default %(default)s")
    p.add_argument("--cycles", type=cycles_arg, default=3.0,
                   help=f"press cycles (crank revolutions, more than 0, at most {MAX_CYCLES:g}; default 3)")
    p.add_argument("--rpm", type=rpm_arg, default=None,
                   help=f"crank speed, {CRANK_SPEED_RPM.allowed()} (default: the profile's crank_speed_rpm; another "
                        "speed re-plans the profile, or fails with the planner's message)")
    p.add_argument("--seed", type=seed_arg, default=None, help="plant noise seed (default: the machine file's)")
    p.add_argument("--runs-dir", default="runs", help="parent of the run directories (default: %(default)s)")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="firmware ISR implementation: python or its C port (default %(default)s)")
    p.add_argument("--name", default=None, help="run directory name (default: a timestamp)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--relative-timestamps", action="store_true",
                   help="bus.log timestamps in seconds from the first frame (default: Unix epoch)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (shown in cycles only when stderr is a terminal)")
    add_lockstep_poll(p)
    add_node_bus_arguments(p)
    add_fifo_argument(p)
    add_mirror_arguments(p)


def add_node_bus_arguments(p: argparse.ArgumentParser) -> None:
    """-i/-c/-b/--bus-kwargs of the rig's commands, passed on to the nodes as given."""
    g = p.add_argument_group("bus (default: a press_ipc channel of the run's own; --hub: a loopback hub)")
    g.add_argument("-i", "--interface", type=interface_name, default=None, metavar="INTERFACE",
                   help="python-can interface for the nodes, any python-can knows (press_ipc, socketcand, "
                        "virtual, socketcan, pcan ...); default: a press_ipc channel of the run's own")
    g.add_argument("-c", "--channel", default=None, help="python-can channel (e.g. can0, vcan0)")
    g.add_argument("-b", "--bitrate", type=number(1000, 1_000_000, "bit/s", integer=True), default=None,
                   metavar="BIT/S", help="bit rate, bit/s")
    g.add_argument("--bus-kwargs", nargs="+", default=None, metavar="KEY=VALUE",
                   help="extra bus arguments, e.g. host=127.0.0.1 port=29536 for socketcand")
    add_hub_argument(g)


def add_override_arguments(p: argparse.ArgumentParser) -> None:
    """`press run`'s --set and fault-plan options (the rerun of a `press sweep` case)."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one value of the machine, profile or controller file by its key path, e.g. "
                        "machine.ballscrew.backlash_mm=0.012 or controller.pid.segments[0].kp=2.5 (repeatable; "
                        "validated by the file's schema)")
    p.add_argument("--inject-firmware", default=None, metavar="PLAN.yaml",
                   help="fault-injection plan (bus/inject/) for the firmware's bus")
    p.add_argument("--inject-plant", default=None, metavar="PLAN.yaml",
                   help="fault-injection plan (bus/inject/) for the plant's bus")
    p.add_argument("--inject-seed", type=int, default=None, metavar="N",
                   help="the injectors' seed (default: the plans')")


def add_fifo_argument(p) -> None:
    p.add_argument("--fifo", type=number(0, 99, integer=True), default=None, metavar="PRIO",
                   help="real time: the nodes SCHED_FIFO at PRIO, 0: normal scheduling (default: 80 where "
                        "permitted, as root or with RLIMIT_RTPRIO)")


def add_hub_argument(p) -> None:
    p.add_argument("--hub", action="store_true",
                   help="without -i/-c: start the loopback socketcand hub (press hub) instead of a press_ipc channel")


def node_bus_args(args) -> list[str]:
    """The nodes' bus options from the rig's -i/-c/-b/--bus-kwargs (empty:
    the session's press_ipc channel, or the hub with ``--hub``)."""
    bus_args: list[str] = []
    if args.interface:
        bus_args += ["-i", args.interface]
    if args.channel:
        bus_args += ["-c", str(args.channel)]
    if args.bitrate:
        bus_args += ["-b", str(args.bitrate)]
    if args.bus_kwargs:
        bus_args += ["--bus-kwargs", *args.bus_kwargs]
    if bus_args and not args.interface:
        raise ConfigError("-c/-b", "", "a channel or bitrate needs -i/--interface too")
    if bus_args and getattr(args, "hub", False):
        raise ConfigError("--hub", "", "--hub starts a loopback hub for the nodes: not with -i/-c")
    return bus_args


def spec_from_args(args) -> RunSpec:
    bus_args = node_bus_args(args)
    overrides = []
    if getattr(args, "set", None):
        overrides = parse_sets(args.set, {"machine": Path(args.machine), "profile": Path(args.profile),
                                          "controller": Path(args.controller_config)})
    inject = {}
    for node in ("firmware", "plant"):
        plan = getattr(args, f"inject_{node}", None)
        if plan is not None:
            inject[f"inject_{node}"] = Path(plan)      # validated by check_spec
    spec = RunSpec(
        name=args.name, runs_dir=Path(args.runs_dir), profile=Path(args.profile), machine=Path(args.machine),
        controller=Path(args.controller_config), mode=args.mode,
        controller_mode=getattr(args, "controller", None), cycles=args.cycles, rpm=args.rpm, seed=args.seed,
        bus_args=bus_args, hub=args.hub, fifo=args.fifo, plots=not args.no_plots,
        relative_timestamps=args.relative_timestamps, progress=not args.no_progress and sys.stderr.isatty(),
        mirror=bus_args_from(args), impl=getattr(args, "impl", "python"), overrides=overrides,
        inject_seed=getattr(args, "inject_seed", None),
        lockstep_poll_us=getattr(args, "lockstep_poll_us", DEFAULT_LOCKSTEP_POLL_US),
        **inject,
    )
    check_spec(spec)
    return spec


def cmd_run(args) -> int:
    spec = spec_from_args(args)
    try:
        _, summary = execute(spec, log=lambda s: print(s, file=sys.stderr, flush=True))
    except RevisionError as exc:
        print(f"press run: {spec.profile}: {exc}", file=sys.stderr)
        return 1
    return 0 if summary.get("status") == "completed" else 1
