"""`press run`: the end-to-end run, plant and firmware as separate processes.

Steps, in the order ``execute`` runs them:
  1. Make the run directory ``runs/<name>`` and copy into it every
     configuration file the run uses (the controller file is written there
     with the run's mode, so the run can be repeated from its directory).
  2. Plan the profile if its table image is missing, unreadable or stale
     (the image header carries the SHA-256 of the profile and machine files).
  3. Bus: start the loopback hub (``press hub --port 0``) unless a bus was
     named with ``-i/-c``; the rig joins the bus itself to record it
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
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, REPO_ROOT, file_sha256, load_machine, load_profile
from .procs import NodeSet, press_argv
from core.schema import ConfigError

DEFAULT_CONTROLLER = REPO_ROOT / "config" / "controller.yaml"
MODES = ("open-loop", "p", "pd", "pid", "piecewise")
_MODE_KEY = {"open-loop": "open_loop", "p": "p", "pd": "pd", "pid": "pid", "piecewise": "piecewise"}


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
    bus_args: list[str] = field(default_factory=list)   # -i/-c/-b ... for the nodes; empty: start a hub
    plots: bool = True
    progress: bool = True
    image_dir: Path = REPO_ROOT / "out" / "plan"
    deadline_ms: float = 1000.0
    startup_timeout_s: float = 30.0      # wait for the firmware's first heartbeat (an emulated guest needs more)
    stop_grace_s: float = 10.0           # SIGTERM to SIGKILL: time a node has to write its telemetry and summary
    mirror: dict | None = None           # forward the bus to a second python-can bus (bus/mirror.py)
    # timing runs (rig/timing.py): extra arguments per process, and whether the
    # rig records the bus itself (a recorder is one more receiver of every frame)
    firmware_args: list[str] = field(default_factory=list)
    plant_args: list[str] = field(default_factory=list)
    hub_args: list[str] = field(default_factory=list)
    record: bool = True
    hub_client: str = "socketcand"        # python-can interface the nodes use on the hub (or press_socketcand)
    # fault injection (bus/inject.py): an injection plan per node process (its
    # bus is wrapped in a FaultyBus) and the injectors' seed (None: the plans')
    inject_firmware: Path | None = None
    inject_plant: Path | None = None
    inject_seed: int | None = None


class RunFailed(RuntimeError):
    pass


# -- step 2: the table image ---------------------------------------------------

def ensure_image(profile_path: Path, machine_path: Path, image_dir: Path, log=print) -> tuple[Path, object]:
    """Path of an up-to-date image for the profile, planning it if needed; and the Plan
    (always computed: the rig needs the slider's start position)."""
    from firmware.table_image import ImageError, TableImage
    from planner.plan import plan

    machine = load_machine(machine_path)
    profile = load_profile(profile_path)
    path = image_dir / f"{profile.name}.img"
    p = plan(machine, profile)
    reason = None
    try:
        img = TableImage.load(path)
        if img.profile_sha256.hex() != file_sha256(profile_path):
            reason = "profile changed"
        elif img.machine_sha256.hex() != file_sha256(machine_path):
            reason = "machine file changed"
    except ImageError as exc:
        reason = "missing" if not path.exists() else f"unreadable ({exc})"
    if reason:
        image_dir.mkdir(parents=True, exist_ok=True)
        p.image(profile_path, machine_path).write(path)
        log(f"planned {profile.name} ({reason}): {path}")
    return path, p


# -- helpers ---------------------------------------------------------------------

def _run_name(spec: RunSpec) -> str:
    if spec.name:
        if not re.fullmatch(r"[A-Za-z0-9._-]+", spec.name):
            raise ConfigError("--name", "", f"{spec.name!r} is not a valid run name (letters, digits, . _ -)")
        return spec.name
    return time.strftime("%Y%m%d-%H%M%S")


def _write_controller(spec: RunSpec, dest: Path) -> Path:
    from firmware.config import load_controller

    load_controller(spec.controller)  # validate the source first: errors name the user's file
    raw = yaml.safe_load(Path(spec.controller).read_text())
    raw["auto_start"] = True
    if spec.controller_mode:
        raw["mode"] = _MODE_KEY[spec.controller_mode]
    if spec.fixed_gains:
        raw["pid"]["fixed"] = {**raw["pid"]["fixed"], **spec.fixed_gains}
    out = dest / "controller.yaml"
    out.write_text("# Written by press run from " + str(spec.controller) + "\n" + yaml.safe_dump(raw, sort_keys=False))
    load_controller(out)
    return out


class _Watcher:
    """The rig's own bus client: records every frame and counts sensor frames
    (and forwards every frame to a mirror bus, when given)."""

    def __init__(self, bus, log_path: Path, mirror=None):
        import can

        from bus.recorder import BusLog

        self.bus = bus
        self.log = BusLog(log_path)
        self.sensor_frames = 0
        self.first_heartbeat: dict[int, float] = {}
        self.plant_stopped = threading.Event()
        self.mirror = mirror
        self._notifier = can.Notifier(bus, [self.log, self._count] + ([mirror] if mirror else []), timeout=0.05)

    def _count(self, msg) -> None:
        aid = msg.arbitration_id
        if aid == 0x010:
            self.sensor_frames += 1
        elif aid >= 0x700:
            self.first_heartbeat.setdefault(aid, time.monotonic())
            if aid == 0x703 and msg.dlc >= 1 and msg.data[0] == 4:   # NMT Stopped
                self.plant_stopped.set()

    def close(self) -> None:
        try:
            self._notifier.stop(timeout=1.0)
        finally:
            self.log.close()
            self.bus.shutdown()
            if self.mirror is not None:
                self.mirror.stop()


def _free_port_hub(nodes: NodeSet, run_dir: Path, timeout_s: float = 15.0, extra: list[str] = ()) -> int:
    hub = nodes.start("hub", press_argv("hub", "--port", "0", "-q", "--stats-json", str(run_dir / "hub.json"),
                                        *extra))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = re.search(r"listening on [\d.]+:(\d+)", hub.tail(50))
        if m:
            return int(m.group(1))
        if not hub.alive():
            raise RunFailed(f"the hub exited at start-up: {hub.tail()}")
        time.sleep(0.02)
    raise RunFailed("the hub did not report its port within 15 s")


def _hub_bus_args(port: int, interface: str = "socketcand") -> list[str]:
    return ["-i", interface, "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={port}"]


def _open_watch_bus(bus_args: list[str]):
    from bus.transport import add_bus_arguments, bus_from_args

    ap = argparse.ArgumentParser()
    add_bus_arguments(ap)
    return bus_from_args(ap.parse_args(bus_args))


# -- the run -----------------------------------------------------------------------

def execute(spec: RunSpec, log=print) -> tuple[Path, dict]:
    """Run end to end; returns (run directory, summary).  Never leaves a node running."""
    from .analysis import analyse, print_table, write_plots

    run_dir = spec.runs_dir / _run_name(spec)
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError("--name", "", f"run directory {run_dir} already exists and is not empty")
    run_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    status = {"status": "running", "reason": None}
    summary: dict = {}
    seed = spec.seed if spec.seed is not None else int(load_machine(spec.machine).simulation.noise_seed)
    log(f"run {run_dir} (seed {seed}, {spec.mode}, {spec.cycles:g} cycles)")

    # 1. configuration copies
    cfg_dir = run_dir / "config"
    cfg_dir.mkdir()
    for src in (spec.profile, spec.machine):
        shutil.copy2(src, cfg_dir / Path(src).name)
    controller_file = _write_controller(spec, cfg_dir)
    inject_argv = {}
    for node_name, plan_path in (("firmware", spec.inject_firmware), ("plant", spec.inject_plant)):
        if plan_path is not None:
            from bus.inject import load_plan
            load_plan(plan_path)          # validate first: errors name the user's file
            dest = cfg_dir / f"inject-{node_name}.yaml"
            shutil.copy2(plan_path, dest)
            inject_argv[node_name] = ["--inject", str(dest)] + (
                ["--inject-seed", str(spec.inject_seed)] if spec.inject_seed is not None else [])

    # 2. image
    image, the_plan = ensure_image(Path(spec.profile), Path(spec.machine), spec.image_dir, log)
    shutil.copy2(image, run_dir / image.name)
    machine = the_plan.machine
    start_pulse = int(machine.simulation.start_crank_pulse)
    start_slider = float(the_plan.s_pulse[start_pulse % len(the_plan.s_pulse)])

    nodes = NodeSet(run_dir)
    watcher = None
    interrupted = False
    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        # 3. bus
        if spec.bus_args:
            bus_args = list(spec.bus_args)
            hub_port = None
        else:
            hub_port = _free_port_hub(nodes, run_dir, extra=spec.hub_args)
            bus_args = _hub_bus_args(hub_port, spec.hub_client)
        if spec.record:
            from bus.mirror import open_mirror
            watcher = _Watcher(_open_watch_bus(bus_args), run_dir / "bus.log", mirror=open_mirror(spec.mirror))

        # 4. firmware, then plant
        fw_argv = press_argv(
            "firmware", "--config", str(controller_file), "--image", str(run_dir / image.name),
            "--machine", str(spec.machine),
            "--out", str(run_dir / "firmware"), "--auto-start",
            *(["--lockstep"] if spec.mode == "lockstep" else []), *bus_args, *spec.firmware_args,
            *inject_argv.get("firmware", []),
        )
        fw = nodes.start("firmware", fw_argv)
        deadline = time.monotonic() + spec.startup_timeout_s
        # without the recorder: the node prints its start line just before its loop sends the first heartbeat
        while (0x701 not in watcher.first_heartbeat) if watcher is not None else ("real-time on" not in fw.tail(5)
                                                                                and "lockstep on" not in fw.tail(5)):
            if not fw.alive():
                raise RunFailed(f"firmware exited at start-up (status {fw.returncode}):\n{fw.tail()}")
            if time.monotonic() > deadline:
                raise RunFailed(f"no controller heartbeat within {spec.startup_timeout_s:g} s of starting the firmware")
            time.sleep(0.01)
        plant_argv = press_argv(
            "plant", "--machine", str(spec.machine), "--mode", spec.mode, "--cycles", f"{spec.cycles:g}",
            "--seed", str(seed), "--slider-mm", f"{start_slider:.6f}", "--out", str(run_dir / "plant"),
            "--deadline-ms", f"{spec.deadline_ms:g}", "--linger",
            *(["--rpm", f"{spec.rpm:g}"] if spec.rpm else []), *bus_args, *spec.plant_args,
            *inject_argv.get("plant", []),
        )
        plant = nodes.start("plant", plant_argv)

        total = int(round(spec.cycles * machine.crank_encoder.pulses_per_rev))
        bar = None
        if spec.progress:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="pulse", desc="press run", file=sys.stderr, leave=False,
                       mininterval=0.25, dynamic_ncols=True)
        shown = 0
        # The plant lingers after its last cycle: stop the controller first
        # (as an operator would), then the press.
        while "cycles done" not in plant.tail(3):
            dead = nodes.dead()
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
        # 5. stop everything (plant first if still running, then firmware, then the hub)
        exit_codes = {}
        for name in ("firmware", "plant"):
            for n in nodes.nodes:
                if n.name == name:
                    exit_codes[name] = nodes.stop(n, grace_s=spec.stop_grace_s)
        if watcher is not None:
            time.sleep(0.2)  # let the last frames reach the recorder
            watcher.close()
        exit_codes.update(nodes.stop_all())
        signal.signal(signal.SIGTERM, old_term)
        summary = {
            **status,
            "run_dir": str(run_dir),
            "seed": seed,
            "mode": spec.mode,
            "controller_mode": spec.controller_mode,
            "cycles_requested": spec.cycles,
            "rpm": spec.rpm,
            "bus": "hub" if not spec.bus_args else " ".join(spec.bus_args),
            "exit_codes": exit_codes,
            "wall_time_s": time.time() - t_start,
            "image": str(image),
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
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    if spec.plots and "analysis_error" not in summary:
        try:
            write_plots(run_dir, the_plan)
        except Exception as exc:
            summary["plot_error"] = f"{type(exc).__name__}: {exc}"
            (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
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
    p.add_argument("--profile", default=str(DEFAULT_PROFILE), help="motion profile (default: %(default)s)")
    p.add_argument("--machine", default=str(DEFAULT_MACHINE), help="machine file (default: %(default)s)")
    p.add_argument("--controller-config", default=str(DEFAULT_CONTROLLER),
                   help="controller file (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep (deterministic) or realtime (paced by the wall clock); default %(default)s")
    p.add_argument("--cycles", type=float, default=3.0, help="press cycles (crank revolutions, default 3)")
    p.add_argument("--rpm", type=float, default=None, help="crank speed, r/min (default: the machine file's)")
    p.add_argument("--seed", type=int, default=None, help="plant noise seed (default: the machine file's)")
    p.add_argument("--runs-dir", default="runs", help="parent of the run directories (default: %(default)s)")
    p.add_argument("--name", default=None, help="run directory name (default: a timestamp)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-i", "--interface", default=None,
                   help="python-can interface for the nodes (default: start a loopback hub)")
    p.add_argument("-c", "--channel", default=None, help="python-can channel")
    p.add_argument("-b", "--bitrate", type=int, default=None, help="bit rate")
    p.add_argument("--bus-kwargs", nargs="+", default=None, metavar="KEY=VALUE", help="extra bus arguments")
    from bus.mirror import add_mirror_arguments
    add_mirror_arguments(p)


def node_bus_args(args) -> list[str]:
    """The nodes' bus options from the rig's -i/-c/-b/--bus-kwargs (empty:
    the rig starts a hub)."""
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
    return bus_args


def spec_from_args(args) -> RunSpec:
    bus_args = node_bus_args(args)
    if not args.cycles > 0 or args.cycles > 1000:
        raise ConfigError("--cycles", "", f"{args.cycles} is out of range (allowed 0 .. 1000)")
    return RunSpec(
        name=args.name, runs_dir=Path(args.runs_dir), profile=Path(args.profile), machine=Path(args.machine),
        controller=Path(args.controller_config), mode=args.mode,
        controller_mode=getattr(args, "controller", None), cycles=args.cycles, rpm=args.rpm, seed=args.seed,
        bus_args=bus_args, plots=not args.no_plots, progress=not args.no_progress and sys.stderr.isatty(),
        mirror=_mirror_from_args(args),
    )


def _mirror_from_args(args) -> dict | None:
    from bus.mirror import bus_args_from
    return bus_args_from(args)


def cmd_run(args) -> int:
    spec = spec_from_args(args)
    _, summary = execute(spec, log=lambda s: print(s, file=sys.stderr, flush=True))
    return 0 if summary.get("status") == "completed" else 1
