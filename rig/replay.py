"""`press replay LOG`: a recorded bus through the firmware again, commands compared frame by frame.

A regression check for a changed controller: the recorded run's inputs go
through today's firmware (or another controller file / image), and every
ServoCommand it answers with is compared with the one in the log.

Steps, in the order ``replay`` runs them:
  1. Configuration: the controller file and table image of the recording's
     run directory (``<run>/config/controller.yaml``, ``<run>/*.img``) when
     the log lies in one, else ``--config`` / ``--image`` (which also
     override them: that is how a changed controller is checked).
  2. The controller's own frames are every message whose DBC sender is
     ``Controller`` (ServoCommand, ControllerStatus, ControllerTiming,
     ControllerHeartbeat, ControllerParameterAck); they are the expected
     outputs.  Every other frame of the log -- SensorFrames, the amplifier's
     status, position and heartbeat, the operator station's commands and
     parameter changes -- is an input.
  3. A ``FirmwareNode`` in lockstep on a capturing bus gets the inputs in
     log order, with its timers after every frame exactly as ``press
     firmware --lockstep`` runs them (and once before the first), so a
     lockstep recording replays bit for bit: the firmware's time is its
     sensor-frame count, and the log's order is the order the firmware
     received its frames in (the hub fans out one order to every client;
     on press_ipc each sender's frames keep their order, which is what the
     firmware's inputs need, and the SensorFrame the last command answers
     is fed even when the recorder logged it after that answer).
  4. Compare the n-th ServoCommand produced with the n-th in the log (and
     the ControllerStatus frames likewise, as a second opinion): the first
     difference with the signals that differ, the sensor frame it answered
     (crank count, and the revolution of the latest SensorFrame with that
     count logged before the command: ``answered``) and the tick; a summary
     with the counts and the largest TargetPosition difference.
  5. Warnings: when the replay's controller file is not the run's own copy,
     every difference outside the controller's parameters (``pid``) is
     listed (``config_warnings``): e.g. ``auto_start`` (press run writes
     ``true`` into its copy; config/controller.yaml has ``false``, so that
     firmware waits for an operator and differs from ServoCommand #1, not
     from the gain under test), ``mode``, ``slider``, ``supervisor``, ``node``.
Exit status 0 when every command is identical (and the counts agree), 1
when anything differs, 2 for bad input.

A real-time recording replays approximately: its firmware's clock was the
wall clock, the replay's is the tick count, so timeouts and cyclic frames
may fall on other ticks.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import can

from core.cliargs import existing_file
from core.schema import ConfigError
from firmware.config import DEFAULT_CONTROLLER, build_params, check_against_image, load_controller
from firmware.cli import DEFAULT_IMAGE, load_image
from core.config import REPO_ROOT
from bus.codec import Codec
from bus.dbc import load_database
from bus.inproc import CaptureBus
from firmware.node import FirmwareNode


@dataclass
class Difference:
    index: int                # n-th ServoCommand (0-based)
    log_frame: int            # its position in the log
    crank_count: int | None
    revolution: int | None
    fields: dict              # signal -> (logged, replayed)

    def text(self) -> str:
        what = ", ".join(f"{k} logged {a} replayed {b}" for k, (a, b) in self.fields.items())
        where = f"ServoCommand #{self.index + 1} (log frame {self.log_frame}"
        if self.crank_count is not None:
            where += f", answering SensorFrame CrankCount {self.crank_count}, revolution {self.revolution}"
        return where + f"): {what}"


@dataclass
class ReplayResult:
    log: str
    config: str
    image: str
    inputs: int = 0
    commands_logged: int = 0
    commands_replayed: int = 0
    commands_identical: int = 0
    commands_differing: int = 0
    max_target_diff_cu: int = 0
    status_logged: int = 0
    inputs_after_the_controller_stopped: int = 0
    status_replayed: int = 0
    status_differing: int = 0
    first: Difference | None = None
    first_status: str | None = None
    differences: list[Difference] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return (self.commands_differing == 0 and self.commands_logged == self.commands_replayed
                and self.commands_logged > 0)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("first", "differences")}
        d["identical"] = self.identical
        d["first_difference"] = self.first.text() if self.first else None
        d["differences"] = [x.text() for x in self.differences]
        return d

    def report(self) -> str:
        lines = [f"replay {self.log}", f"  controller {self.config}", f"  image      {self.image}",
                 f"  inputs fed {self.inputs} frames ({self.inputs_after_the_controller_stopped} logged after the "
                 f"controller stopped: not fed)",
                 f"  ServoCommand: logged {self.commands_logged}, replayed {self.commands_replayed}, "
                 f"identical {self.commands_identical}, differing {self.commands_differing}, "
                 f"largest TargetPosition difference {self.max_target_diff_cu} cu",
                 f"  ControllerStatus: logged {self.status_logged}, replayed {self.status_replayed}, "
                 f"differing {self.status_differing}"]
        if self.first is not None:
            lines.append(f"  first difference: {self.first.text()}")
        elif self.commands_logged != self.commands_replayed:
            lines.append(f"  the command counts differ ({self.commands_logged} logged, "
                         f"{self.commands_replayed} replayed)")
        if self.first_status:
            lines.append(f"  first ControllerStatus difference: {self.first_status}")
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        lines.append("  result: " + ("identical" if self.identical else "DIFFERENT"))
        return "\n".join(lines)


def _defaults(log: Path, config: str | None, image: str | None) -> tuple[Path, Path]:
    run_dir = log.parent
    if config is None:
        c = run_dir / "config" / "controller.yaml"
        config = c if c.is_file() else DEFAULT_CONTROLLER
    if image is None:
        imgs = sorted(run_dir.glob("*.img"))
        if imgs:
            image = imgs[0]
        else:
            image = REPO_ROOT / DEFAULT_IMAGE
    return Path(config), Path(image)


#: controller-file sections that are the controller's parameters: a replay is meant to change them
PARAMETER_SECTIONS = ("pid",)


def _flat(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def config_warnings(run_config: Path, replay_config: Path) -> list[str]:
    """The differences between the run's controller file and the replay's outside ``PARAMETER_SECTIONS``."""
    if not run_config.is_file() or run_config.resolve() == replay_config.resolve():
        return []
    a, b = _flat(load_controller(run_config).to_dict()), _flat(load_controller(replay_config).to_dict())
    out = []
    for key in sorted(set(a) | set(b)):
        if key.split(".")[0] in PARAMETER_SECTIONS or a.get(key) == b.get(key):
            continue
        out.append(f"{replay_config} differs from the run's {run_config} outside the controller's parameters: "
                   f"{key} is {b.get(key)!r} here, {a.get(key)!r} in the run"
                   + (" (press run starts the controller itself: commands differ from the first one)"
                      if key == "auto_start" else ""))
    return out


def answered(frames: list[can.Message], sensor, command) -> list[tuple[int, int | None, int | None]]:
    """Per logged ServoCommand: (log position, CrankCountEcho, revolution of the SensorFrame it answered:
    the latest one with that crank count logged before it)."""
    last: dict[int, int] = {}        # crank count -> RevCounter of the latest SensorFrame with it
    out = []
    ki, ri = sensor.index["CrankCount"], sensor.index["RevCounter"]
    ei = command.index["CrankCountEcho"]
    for i, m in enumerate(frames):
        if m.is_error_frame or m.is_remote_frame:
            continue
        if m.arbitration_id == sensor.frame_id and len(m.data) == sensor.length:
            v = sensor.unpack(bytes(m.data))
            last[v[ki]] = v[ri]
        elif m.arbitration_id == command.frame_id and len(m.data) == command.length:
            k = command.unpack(bytes(m.data))[ei]
            rev = last.get(k)
            if rev is None:               # a broker-free bus: the answer may be logged before its frame
                rev = _next_revolution(frames, i + 1, k, sensor, ki, ri)
            out.append((i, k, rev))
    return out


def _next_revolution(frames, start: int, k: int, sensor, ki: int, ri: int, window: int = 64) -> int | None:
    """RevCounter of the first SensorFrame with CrankCount k among the next ``window`` frames."""
    for m in frames[start:start + window]:
        if (m.arbitration_id == sensor.frame_id and len(m.data) == sensor.length
                and not (m.is_error_frame or m.is_remote_frame)):
            v = sensor.unpack(bytes(m.data))
            if v[ki] == k:
                return v[ri]
    return None


def replay(log: str | Path, *, config: str | Path | None = None, image: str | Path | None = None,
           max_differences: int = 10, impl: str = "python") -> ReplayResult:
    log = Path(log)
    if not log.is_file():
        raise ConfigError(log, "", "log file not found")
    cfg_path, img_path = _defaults(log, None if config is None else str(config), None if image is None else str(image))
    params = build_params(load_controller(cfg_path), source=str(cfg_path))
    img, err = load_image(str(img_path))
    if err:
        raise ConfigError(img_path, "", f"table image rejected: {err}")
    check_against_image(params, img.n)
    db = load_database()
    codec = Codec(db)
    own = {m.frame_id for m in db.messages if "Controller" in (m.senders or [])}
    cmd = codec.packer("ServoCommand")
    status = codec.packer("ControllerStatus")
    sensor = codec.packer("SensorFrame")
    cap = CaptureBus()
    node = FirmwareNode(cap, img, params, db, lockstep=True, out_dir=None, impl=impl)
    node.timers(node.now_us())
    res = ReplayResult(log=str(log), config=str(cfg_path), image=str(img_path))
    res.warnings = config_warnings(log.parent / "config" / "controller.yaml", cfg_path)
    logged_cmds: list[tuple[int, bytes]] = []
    logged_status: list[bytes] = []
    try:
        frames = list(can.LogReader(str(log)))
    except Exception as exc:
        raise ConfigError(log, "", f"cannot read the log: {exc}") from None
    # Inputs logged after the controller's last frame reached a controller
    # that had already stopped (the rig stops it first; the plant's NMT
    # Stopped heartbeats come after): they are not fed.
    end = max((i for i, m in enumerate(frames) if m.arbitration_id in own and not m.is_error_frame), default=-1) + 1
    # ... except the SensorFrame the last logged command answers: on a bus
    # without one global order (press_ipc: every receiver gets each sender's
    # frames in order, the interleaving of two senders is its own) the
    # recorder may log an answer before the frame it answers
    last_cmd = next((m for m in reversed(frames[:end]) if m.arbitration_id == cmd.frame_id
                     and not (m.is_error_frame or m.is_remote_frame) and len(m.data) == cmd.length), None)
    if last_cmd is not None:
        echo = cmd.unpack(bytes(last_cmd.data))[cmd.index["CrankCountEcho"]]
        for j in range(end, len(frames)):
            m = frames[j]
            if m.arbitration_id in own:
                break
            if (m.arbitration_id == sensor.frame_id and len(m.data) == 8
                    and sensor.unpack(bytes(m.data))[sensor.index["CrankCount"]] == echo):
                end = j + 1
                break
    res.inputs_after_the_controller_stopped = sum(
        1 for m in frames[end:] if m.arbitration_id not in own and not (m.is_error_frame or m.is_remote_frame))
    for i, msg in enumerate(frames[:end]):
        aid = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame:
            continue
        if aid in own:
            if aid == cmd.frame_id:
                logged_cmds.append((i, bytes(msg.data)))
            elif aid == status.frame_id:
                logged_status.append(bytes(msg.data))
            continue
        node.handle(msg)
        node.timers(node.now_us())
        res.inputs += 1
    node.close()
    revolution = {pos: rev for pos, _, rev in answered(frames[:end], sensor, cmd)}
    replayed = [d for fid, d in cap.sent if fid == cmd.frame_id]
    replayed_status = [d for fid, d in cap.sent if fid == status.frame_id]
    res.commands_logged, res.commands_replayed = len(logged_cmds), len(replayed)
    res.status_logged, res.status_replayed = len(logged_status), len(replayed_status)
    ti = cmd.index["TargetPosition"]
    for n, ((pos, a), b) in enumerate(zip(logged_cmds, replayed)):
        if a == b:
            res.commands_identical += 1
            continue
        res.commands_differing += 1
        va, vb = cmd.unpack(a), cmd.unpack(b)
        res.max_target_diff_cu = max(res.max_target_diff_cu, abs(va[ti] - vb[ti]))
        if len(res.differences) < max_differences:
            fields = {s: (x, y) for s, x, y in zip(cmd.signals, va, vb) if x != y}
            k = va[cmd.index["CrankCountEcho"]]
            res.differences.append(Difference(n, pos, k, revolution.get(pos), fields))
    res.first = res.differences[0] if res.differences else None
    for n, (a, b) in enumerate(zip(logged_status, replayed_status)):
        if a != b:
            res.status_differing += 1
            if res.first_status is None:
                va, vb = status.unpack(a), status.unpack(b)
                diff = ", ".join(f"{s} logged {x} replayed {y}" for s, x, y in zip(status.signals, va, vb)
                                 if x != y)
                res.first_status = f"#{n + 1}: {diff}"
    return res


def register(sub) -> None:
    p = sub.add_parser("replay", help="feed a recorded log's inputs to the firmware, compare its commands",
                       description=__doc__.splitlines()[0])
    p.add_argument("log", type=existing_file, help="candump log (or any python-can log), e.g. runs/<name>/bus.log")
    p.add_argument("--config", type=existing_file, default=None,
                   help="controller file (default: the run directory's config/controller.yaml)")
    p.add_argument("--image", type=existing_file, default=None, help="table image (default: the run directory's *.img)")
    p.add_argument("--max-differences", type=int, default=10, help="differences listed (default: %(default)s)")
    p.add_argument("--json", default=None, help="also write the result as JSON to this file")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="the firmware's ISR: Python or its C port (default %(default)s)")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    if not 1 <= args.max_differences <= 100000:
        raise ConfigError("--max-differences", "", f"{args.max_differences} is out of range (allowed 1 .. 100000)")
    res = replay(args.log, config=args.config, image=args.image, max_differences=args.max_differences,
                 impl=args.impl)
    for w in res.warnings:
        print(f"press replay: warning: {w}", file=sys.stderr)
    print(res.report())
    if len(res.differences) > 1:
        print("  differences:")
        for d in res.differences:
            print(f"    {d.text()}")
    if args.json:
        Path(args.json).write_text(json.dumps(res.as_dict(), indent=2))
    return 0 if res.identical else 1


__all__ = ["replay", "ReplayResult", "register", "cmd_replay"]
