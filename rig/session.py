"""A run session: what `press run`, `rehearse`, `timing`, `experiment` and `faults` set up and tear down alike.

``RunSession.create(runs_dir, name)`` makes ``runs/<name>`` (a name of
letters, digits, ``. _ -``; an existing non-empty directory is an error)
with a ``config/`` directory; then, in the order a run uses them:

* ``copy_config(*paths)``: copies of the configuration files used;
* ``image(profile, machine, image_dir, rpm)``: the profile's table image at
  the run's crank speed (``run_rpm``: ``--rpm`` or the profile's), planned
  again when missing, unreadable or stale (``ensure_image``: the image
  header carries the SHA-256 of the profile and machine files and the speed
  it was planned for), copied into the run directory; returns (copy, plan);
  a plan the machine cannot run raises with the planner's message;
* ``open_bus(bus_args, hub=False)``: the nodes' bus options; with none, a
  ``press_ipc`` channel of the session's own (``-i press_ipc -c
  press-<pid>-<run name>``: no broker process), or with ``hub=True`` a
  loopback hub (``press hub --port 0``, its port read from its start line);
  ``client()`` opens one more connection for the rig itself;
* ``start_node(name, argv, roles, timeout_s)``: starts a node process and
  waits until the heartbeats of ``roles`` (``"controller"``, ``"amplifier"``,
  ``"plant"``: the DBC's ``<Node>Heartbeat`` messages) are on the bus: seen
  by the rig's listener (``listener.heartbeat_first``, the recorder or the
  operator station), or, without one, by a probe connection opened for the
  wait only; a node that exits first, or the timeout, raises ``RunFailed``;
* ``discard()``: a run refused at its configuration check leaves nothing
  behind: the directory is removed again (so the same ``--name`` can be
  used once the mistake is fixed);
* ``realtime_args(who, fifo)``: a real-time run's set-up options for the
  firmware or the plant (core/rtsetup): the collector frozen and off in the
  loop, a timer slack of 1 ns, plant and firmware each pinned to a CPU of its own where there are
  two, the firmware polling for the expected frame (``--rt-spin``), and
  SCHED_FIFO at ``fifo``; ``resolve_fifo(None)`` is ``DEFAULT_FIFO`` where
  this process may use it (root, or RLIMIT_RTPRIO), else 0 (normal
  scheduling).  A shared host preempts a normal-priority node for
  milliseconds at a time under load (other jobs' processes), which no
  300 µs loop survives; SCHED_FIFO leaves only the host's own stalls.
* ``signals()``: while inside, SIGTERM raises KeyboardInterrupt (the rig's
  Ctrl-C path), restored on exit;
* ``stop(names, grace_s)``: SIGTERM, then SIGKILL after the grace, per node
  in the order given (each writes its telemetry and summary on the way
  out); ``stop_all()`` whatever is left, the hub last.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import resource
import shutil
import signal
import time
from pathlib import Path
from typing import Iterable, Iterator

import can

from bus.dbc import load_database
from bus.transport import add_bus_arguments, bus_from_args, check_reachable, resolve_bus_config
from bus.wiring import Wiring
from core.config import file_sha256, load_machine, load_profile
from core.schema import ConfigError
from firmware.table_image import ImageError, TableImage

from .procs import Node, NodeSet, press_argv

HUB_START_TIMEOUT_S = 15.0
DEFAULT_FIFO = 80               # a real-time run's SCHED_FIFO priority where permitted (cyclictest's usual)


class RunFailed(RuntimeError):
    pass


def run_rpm(profile_path: Path, rpm: float | None) -> float:
    """The run's one crank speed: ``--rpm`` if given, else the profile's."""
    return float(rpm) if rpm else float(load_profile(profile_path).crank_speed_rpm)


def image_name(profile_name: str, rpm: float, profile_rpm: float) -> str:
    """``<profile>.img`` at the profile's own speed, ``<profile>@<rpm>rpm.img`` at another."""
    return f"{profile_name}.img" if rpm == profile_rpm else f"{profile_name}@{rpm:g}rpm.img"


def ensure_image(profile_path: Path, machine_path: Path, image_dir: Path, log=print,
                 rpm: float | None = None) -> tuple[Path, object]:
    """Path of an up-to-date image for the profile at the run's crank speed
    (``rpm``, default the profile's), planning it if needed; and the Plan
    (always computed: the rig needs the slider's start position).  A plan
    the machine cannot run raises planner.plan.PlanInfeasible (or the
    revision's RevisionError) with the planner's message."""
    # the planner pulls in scipy (about 2 s): imported where it is used, not by every `press` process
    from planner.plan import plan, require_feasible

    machine = load_machine(machine_path)
    profile = load_profile(profile_path)
    rpm = float(profile.crank_speed_rpm if rpm is None else rpm)
    path = image_dir / image_name(profile.name, rpm, profile.crank_speed_rpm)
    p = require_feasible(plan(machine, profile, rpm=rpm))
    reason = None
    try:
        img = TableImage.load(path)
        if img.profile_sha256.hex() != file_sha256(profile_path):
            reason = "profile changed"
        elif img.machine_sha256.hex() != file_sha256(machine_path):
            reason = "machine file changed"
        elif img.crank_speed_mrpm != int(round(rpm * 1000)):
            reason = f"planned for {img.crank_speed_mrpm / 1000:g} r/min, the run is at {rpm:g}"
    except ImageError as exc:
        reason = "missing" if not path.exists() else f"unreadable ({exc})"
    if reason:
        image_dir.mkdir(parents=True, exist_ok=True)
        p.image(profile_path, machine_path).write(path)
        log(f"planned {profile.name} ({reason}): {path}")
    return path, p


def fifo_permitted(prio: int) -> bool:
    """Whether this process (and so its children) may set SCHED_FIFO at ``prio``."""
    if os.geteuid() == 0:
        return True
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (AttributeError, OSError):
        return False
    return soft == resource.RLIM_INFINITY or soft >= prio


def resolve_fifo(fifo: int | None) -> int:
    """The SCHED_FIFO priority of a real-time run's nodes: ``fifo`` as given
    (0: normal scheduling), None: ``DEFAULT_FIFO`` where permitted, else 0."""
    if fifo is None:
        return DEFAULT_FIFO if fifo_permitted(DEFAULT_FIFO) else 0
    if not 0 <= fifo <= 99:
        raise ConfigError("--fifo", "", f"{fifo} is out of range (allowed 0 = normal scheduling, 1 .. 99)")
    return fifo


def affinity_plan(spec: str, ncpu: int) -> dict[str, str]:
    """CPU lists per process ('firmware', 'plant', 'hub') for an affinity spec."""
    if spec == "none" or ncpu < 2:
        return {}
    if spec == "auto":
        if ncpu >= 3:
            return {"plant": "0", "firmware": "1", "hub": "2"}
        return {"plant": "0", "firmware": "1"}          # the hub floats
    plan = {}
    for part in spec.split(","):
        name, _, cpus = part.partition("=")
        if name not in ("firmware", "plant", "hub") or not cpus:
            raise ConfigError("--affinity", "", f"{part!r}: expected none, auto or e.g. firmware=1,plant=0,hub=0")
        plan[name] = cpus.replace("+", ",")
    return plan


def available_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def realtime_args(who: str, fifo: int) -> list[str]:
    """A real-time run's set-up options for ``who`` (see the module docstring)."""
    a = ["--rt-gc", "freeze", "--rt-timer-slack-ns", "1"]
    if who == "firmware":
        a += ["--rt-spin"]
    cpus = affinity_plan("auto", available_cpus()).get(who)
    if cpus is not None:
        a += ["--rt-cpus", cpus]
    if fifo:
        a += ["--rt-fifo", str(fifo)]
    return a


LISTENER_FIFO_BELOW = 10       # the rig's receive thread: this much below the nodes' priority


def boost_listener(notifier, fifo: int) -> list[int]:
    """Real time: the receive threads of a ``can.Notifier`` (the rig's
    recorder / operator station) to SCHED_FIFO ``fifo - LISTENER_FIFO_BELOW``
    (at least 1), so that on a loaded host the rig keeps reading while the
    nodes, above it, keep their pace; a press_ipc receive queue holds 77 ms
    at 20 r/min, and a normal-priority reader at a load of 17 on 2 CPUs lost
    half the frames.  Returns the thread ids changed ([] with fifo 0)."""
    if not fifo:
        return []
    prio = max(1, fifo - LISTENER_FIFO_BELOW)
    done = []
    for t in getattr(notifier, "_readers", ()):
        tid = getattr(t, "native_id", None)
        if tid is None:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
            done.append(tid)
        except (OSError, AttributeError):
            pass
    return done


def check_run_name(name: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ConfigError("--name", "", f"{name!r} is not a valid run name (letters, digits, . _ -)")
    return name


def hub_bus_args(port: int, interface: str = "socketcand") -> list[str]:
    return ["-i", interface, "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={port}"]


class _BusArgsParser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        raise ConfigError("bus options", "", message)
def ipc_bus_args(run_dir: Path) -> list[str]:
    """A press_ipc channel for one session: unique per rig process and run
    name (press_ipc names: 1-64 of A-Z a-z 0-9 _ . -)."""
    tail = re.sub(r"[^A-Za-z0-9_.-]", "_", run_dir.name)[-40:].lstrip(".") or "run"
    return ["-i", "press_ipc", "-c", f"press-{os.getpid()}-{tail}"]


def bus_namespace(bus_args: list[str]) -> argparse.Namespace:
    """The nodes' bus options parsed as the nodes will parse them (a bad one: ConfigError, one line)."""
    ap = _BusArgsParser(prog="press", add_help=False)
    add_bus_arguments(ap)
    return ap.parse_args(bus_args)


def check_bus(bus_args: list[str]) -> None:
    """Refuse now a bus the nodes could not open (unknown interface, SocketCAN without AF_CAN,
    a socketcand server nobody runs): before a run directory or a process exists."""
    if not bus_args:
        return
    ns = bus_namespace(bus_args)
    kw = {k: getattr(ns, k) for k in ("interface", "channel", "bitrate") if getattr(ns, k, None) is not None}
    check_reachable(resolve_bus_config(**kw, **(getattr(ns, "bus_kwargs", None) or {})))


class RunSession:
    """One run directory, its bus and its node processes (see the module docstring)."""

    def __init__(self, run_dir: Path, log=print, db=None) -> None:
        self.run_dir = run_dir
        self.cfg_dir = run_dir / "config"
        self.log = log
        self.nodes = NodeSet(run_dir)
        self.db = db if db is not None else load_database()
        self.wiring = Wiring(self.db)
        self.heartbeat_ids = self.wiring.heartbeats()       # "controller" -> 0x701 ...
        self.bus_args: list[str] = []
        self.hub_port: int | None = None
        self.listener = None        # the rig's own client with .heartbeat_first {id: monotonic s}

    @classmethod
    def create(cls, runs_dir: Path, name: str, log=print, db=None) -> "RunSession":
        run_dir = Path(runs_dir) / check_run_name(name)
        if run_dir.exists() and any(run_dir.iterdir()):
            raise ConfigError("--name", "", f"run directory {run_dir} already exists and is not empty")
        created = not run_dir.exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        s = cls(run_dir, log, db)
        s._created = created
        s.cfg_dir.mkdir()
        return s

    def discard(self) -> None:
        """Remove what the session wrote (a run refused before any node started)."""
        if getattr(self, "_created", False):
            shutil.rmtree(self.run_dir, ignore_errors=True)
        else:                       # an empty directory the user made: leave it empty
            for p in self.run_dir.iterdir():
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)

    # -- configuration -------------------------------------------------------------
    def copy_config(self, *paths: Path | str) -> list[Path]:
        out = []
        for src in paths:
            dest = self.cfg_dir / Path(src).name
            shutil.copy2(src, dest)
            out.append(dest)
        return out

    def image(self, profile: Path, machine: Path, image_dir: Path,
              rpm: float | None = None) -> tuple[Path, object]:
        """(the image at ``rpm`` copied into the run directory, the plan)."""
        src, the_plan = ensure_image(Path(profile), Path(machine), image_dir, self.log, rpm=rpm)
        return self.copy_image(src), the_plan

    def copy_image(self, src: Path) -> Path:
        """A copy of an image planned beforehand (``ensure_image``) in the run directory."""
        dest = self.run_dir / Path(src).name
        shutil.copy2(src, dest)
        return dest

    # -- the bus ------------------------------------------------------------------------
    def open_bus(self, bus_args: list[str], hub_args: Iterable[str] = (), hub_client: str = "socketcand",
                 hub: bool = False) -> list[str]:
        if bus_args:
            self.bus_args = list(bus_args)
        elif not hub:
            self.bus_args = ipc_bus_args(self.run_dir)
        else:
            self.hub_port = self._start_hub(list(hub_args))
            self.bus_args = hub_bus_args(self.hub_port, hub_client)
        return self.bus_args

    def bus_label(self) -> str:
        """The bus as the summaries name it: ``hub 127.0.0.1:PORT`` or the nodes' bus options."""
        return f"hub 127.0.0.1:{self.hub_port}" if self.hub_port is not None else " ".join(self.bus_args)

    def _start_hub(self, extra: list[str]) -> int:
        hub = self.nodes.start("hub", press_argv("hub", "--port", "0", "-q", "--stats-json",
                                                 str(self.run_dir / "hub.json"), *extra))
        deadline = time.monotonic() + HUB_START_TIMEOUT_S
        while time.monotonic() < deadline:
            m = re.search(r"listening on [\d.]+:(\d+)", hub.tail(50))
            if m:
                return int(m.group(1))
            if not hub.alive():
                raise RunFailed(f"the hub exited at start-up (status {hub.returncode}): {hub.tail()}")
            time.sleep(0.02)
        raise RunFailed(f"the hub did not report its port within {HUB_START_TIMEOUT_S:g} s")

    def client(self) -> can.BusABC:
        """One more connection to the session's bus (for the rig itself)."""
        return bus_from_args(bus_namespace(self.bus_args))

    # -- nodes ----------------------------------------------------------------------------
    def start_node(self, name: str, argv: list[str], roles: Iterable[str] = (), timeout_s: float = 30.0) -> Node:
        """Start ``press <argv>`` as node ``name``; wait for the heartbeats of ``roles``."""
        roles = list(roles)
        probe = self.client() if roles and self.listener is None else None
        try:
            node = self.nodes.start(name, argv)
            if roles:
                self.wait_heartbeats(roles, timeout_s, node, probe)
        finally:
            if probe is not None:
                probe.shutdown()
        return node

    def wait_heartbeats(self, roles: Iterable[str], timeout_s: float, node: Node | None = None,
                        probe: can.BusABC | None = None) -> None:
        ids = {self.heartbeat_ids[r]: r for r in roles}
        seen: dict[int, float] = {} if probe is not None else self.listener.heartbeat_first
        deadline = time.monotonic() + timeout_s
        while not all(i in seen for i in ids):
            if node is not None and not node.alive():
                # a node that cannot reach a dead hub exits too: name the hub, the cause
                hub = next((n for n in self.nodes.dead() if n.name == "hub" and n is not node), None)
                who = hub if hub is not None else node
                raise RunFailed(f"{who.name} exited at start-up (status {who.returncode}):\n{who.tail()}")
            if time.monotonic() > deadline:
                missing = ", ".join(f"{r} 0x{i:03X}" for i, r in ids.items() if i not in seen)
                raise RunFailed(f"no heartbeat ({missing}) within {timeout_s:g} s of starting the "
                                f"{node.name if node is not None else 'nodes'}")
            if probe is not None:
                msg = probe.recv(0.01)
                if msg is not None and msg.arbitration_id in ids:
                    seen.setdefault(msg.arbitration_id, time.monotonic())
            else:
                time.sleep(0.01)

    def node(self, name: str) -> Node | None:
        return next((n for n in self.nodes.nodes if n.name == name), None)

    def stop(self, names: Iterable[str], grace_s: float) -> dict[str, int | None]:
        codes = {}
        for name in names:
            for n in self.nodes.nodes:
                if n.name == name:
                    codes[name] = self.nodes.stop(n, grace_s=grace_s)
        return codes

    def stop_all(self) -> dict[str, int | None]:
        return self.nodes.stop_all()

    # -- signals ----------------------------------------------------------------------------
    @contextlib.contextmanager
    def signals(self) -> Iterator[None]:
        def on_term(signum, frame):  # noqa: ARG001
            raise KeyboardInterrupt

        old = signal.signal(signal.SIGTERM, on_term)
        try:
            yield
        finally:
            signal.signal(signal.SIGTERM, old)
