"""`press run` on a real SocketCAN interface: firmware and plant as separate
processes on -i socketcan -c vcan0, candump -L recording beside the rig's
own logger, can-utils injecting what the reliability scenarios inject.

Lockstep (one full cycle, 10,000 pulses): the dwell accuracy, the faults and
the frame counts are checked as in the end-to-end test on the hub
(tests/system/test_rig_run.py).  While it runs, cansend puts a SensorFrame with a
wrong DLC and an error frame on the bus and cangen floods it with frames of
identifiers nobody owns (a standard 0x7E5 and the extended 0x00000010, which
must not pass for the SensorFrame 0x010); as rig/fault_scenarios/ requires,
the controller rejects and counts the wrong DLC, both nodes ignore and count
the rest, nothing trips, and lockstep stays exact.  The flood is a burst at
cangen's full speed, sized to fit the receivers' kernel queues
(net.core.rmem_default): beyond that the kernel drops frames for every
socket, the control frames too, which is the loss scenario, not this one.

Real time (one cycle at 20 r/min, a 300 µs interrupt period): the run ends
and the nodes' counts agree with each other and with the bus; the misses are
measured, not asserted (no timed assertions: the guest of `make test-vcan`
is emulated, ~30x slower than its host, and cannot keep a 300 µs loop).
Where the loop cannot keep up, the commands come later than the amplifier's
20 ms watchdog or the controller's own timeouts: the controller latches a
fault (servo fault, heartbeat, following error), and the press must then
stop its crank (plant/clutch_brake.py) -- so the run either
completes the cycle or ends early with the crank stopped by the clutch-brake
and the controller in FAULT; anything else fails.  The figures go to the
suite's summary.
"""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bus.dbc import DEFAULT_DBC
from plant.trace import CMD_NONE
from rig.run import RunSpec, execute
from vcan_tools import CHANNEL, Candump, Rec, bus_args, compare_logs, not_in, read_log, run_tool

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

SENSOR, COMMAND = 0x010, 0x020
FLOOD_STD, FLOOD_EXT = 0x7E5, 0x00000010
MALFORMED = (SENSOR, bytes.fromhex("DEADBE"))          # a SensorFrame with DLC 3
ERROR_FRAME = (0x20000080, bytes(8))                   # CAN_ERR_FLAG | CAN_ERR_BUSERROR
LOCKSTEP_DEADLINE_MS = 120_000   # lockstep's wall-time watchdog; the flood holds the loop for a while
STARTUP_TIMEOUT_S = 300.0        # a node's start-up (imports) in an emulated guest: tens of seconds
STOP_GRACE_S = 300.0             # and its close (telemetry, summary) after a real-time cycle


def _load(p: Path) -> dict:
    return json.loads(p.read_text())


def _flood_size() -> int:
    """Frames per cangen burst: both bursts fit in one socket's receive queue
    (a CAN skb takes under 1 KiB of it)."""
    try:
        rmem = int(Path("/proc/sys/net/core/rmem_default").read_text())
    except OSError:
        rmem = 212_992
    return max(50, min(2000, rmem // 1024 // 2 - 20))


class Injector(threading.Thread):
    """Follows the rig's own bus.log as it is written (flushed every 0.5 s)
    and, once it holds a given number of SensorFrames, runs can-utils
    commands (reading the log costs the loop nothing; one more socket would
    be one more receiver of every frame)."""

    SENSOR_LINE = re.compile(rb" 010#[0-9A-F]{16}")

    def __init__(self, log: Path, steps: list[tuple[int, str, list[str]]]):
        super().__init__(daemon=True)
        self.log, self.steps = log, steps
        self.done: list[dict] = []
        self.error: str | None = None
        self._halt = threading.Event()

    def run(self) -> None:
        n, i, pos, tail = 0, 0, 0, b""
        try:
            while not self._halt.wait(0.25) and i < len(self.steps):
                try:
                    with open(self.log, "rb") as f:
                        f.seek(pos)
                        chunk = f.read()
                except FileNotFoundError:
                    continue
                pos += len(chunk)
                lines = (tail + chunk).split(b"\n")
                tail = lines.pop()
                n += sum(1 for line in lines if self.SENSOR_LINE.search(line))
                while i < len(self.steps) and n >= self.steps[i][0]:
                    _, name, argv = self.steps[i]
                    t = time.monotonic()
                    run_tool(*argv)
                    self.done.append({"name": name, "at_pulse": n, "argv": argv,
                                      "seconds": round(time.monotonic() - t, 3)})
                    i += 1
        except Exception as exc:  # reported by the test, never lost in a thread
            self.error = f"{type(exc).__name__}: {exc}"

    def stop(self) -> None:
        self._halt.set()
        self.join(10.0)


@dataclass
class Run:
    run_dir: Path
    summary: dict
    candump: list[Rec]
    candump_other: list[str]
    buslog: list[Rec]
    firmware: dict
    plant: dict
    injected: list[dict] = field(default_factory=list)
    flood: int = 0

    def frames(self, log: str, can_id: int, extended: bool = False, dlc: int | None = None) -> list[Rec]:
        return [r for r in getattr(self, log) if r.can_id == can_id and r.extended == extended
                and (dlc is None or len(r.data) == dlc)]


def _run(root: Path, mode: str, steps=None, **spec) -> Run:
    root.mkdir(parents=True, exist_ok=True)
    inj = Injector(root / mode / "bus.log", steps) if steps else None
    with Candump(root / "candump.log"):
        if inj:
            inj.start()
        try:
            run_dir, s = execute(RunSpec(name=mode, runs_dir=root, cycles=1, progress=False, plots=False,
                                         mode=mode, bus_args=bus_args(), startup_timeout_s=STARTUP_TIMEOUT_S,
                                         stop_grace_s=STOP_GRACE_S,
                                         **spec), log=lambda m: None)
        finally:
            if inj:
                inj.stop()
    if inj and inj.error:
        raise AssertionError(f"injection failed: {inj.error}")
    cd, other = read_log(root / "candump.log")
    bl, _ = read_log(run_dir / "bus.log")
    return Run(run_dir, s, cd, other, bl, _load(run_dir / "firmware" / "summary.json"),
               _load(run_dir / "plant" / "summary.json"), inj.done if inj else [])


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory, can_utils) -> Run:
    n = _flood_size()
    steps = [
        (2000, "malformed SensorFrame (DLC 3)", ["cansend", CHANNEL, "010#DEADBE"]),
        (2500, "error frame (bus error)", ["cansend", CHANNEL, "20000080#0000000000000000"]),
        (3000, f"flood: {n} x 0x7E5 DLC 0", ["cangen", CHANNEL, "-I", "7E5", "-L", "0", "-g", "0", "-n", str(n)]),
        (3000, f"flood: {n} x extended 0x00000010 DLC 8",
         ["cangen", CHANNEL, "-e", "-I", "10", "-L", "8", "-g", "0", "-n", str(n)]),
    ]
    run = _run(tmp_path_factory.mktemp("vcan-lockstep"), "lockstep", steps, deadline_ms=LOCKSTEP_DEADLINE_MS)
    run.flood = n
    return run


@pytest.fixture(scope="module")
def realtime(tmp_path_factory, can_utils) -> Run:
    return _run(tmp_path_factory.mktemp("vcan-realtime"), "realtime", rpm=20.0)


def _ticks_per_s(sensor: list[Rec], lo: int = 0, hi: int | None = None) -> float:
    ts = [r.ts_us for r in sensor[lo:hi]]
    return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e6) if len(ts) > 1 and ts[-1] > ts[0] else float("nan")


# -- lockstep ---------------------------------------------------------------------------

def test_lockstep_cycle_holds_the_dwell(lockstep, figures):
    s = lockstep.summary
    assert s["status"] == "completed", s.get("reason")
    assert len(s["dwell"]) == 1
    assert s["dwell"][0]["max_abs_error_counts"] <= 1          # paper: +-1 linear-encoder count
    assert s["firmware"]["faults"]["active"] == []
    assert s["firmware"]["deadline_misses"] == 0 and s["plant"]["missed_deadlines"] == 0
    sensor = lockstep.frames("candump", SENSOR, dlc=8)
    figures["lockstep"] = {
        "ticks_per_s": round(_ticks_per_s(sensor), 1),
        "ticks_per_s_first_2000": round(_ticks_per_s(sensor, 0, 2000), 1),          # TCG still translating
        "ticks_per_s_last_5000": round(_ticks_per_s(sensor, 5000), 1),              # after the floods
        "plant_wall_s": round(lockstep.plant["wall_s"], 1),
        "dwell_max_abs_error_counts": s["dwell"][0]["max_abs_error_counts"],
        "frames": len(lockstep.candump),
    }


def test_lockstep_one_sensor_and_one_command_frame_per_pulse(lockstep):
    pulses = lockstep.summary["plant"]["pulses"]
    assert pulses == 10000
    sensors = lockstep.frames("buslog", SENSOR, dlc=8)
    commands = lockstep.frames("buslog", COMMAND)
    assert len(sensors) == pulses and len(commands) == pulses
    db = cantools.database.load_file(DEFAULT_DBC)
    k = [db.decode_message(SENSOR, r.data)["CrankCount"] for r in sensors]
    echo = [db.decode_message(COMMAND, r.data)["CrankCountEcho"] for r in commands]
    assert k == echo                                           # every command answers its pulse, in order
    assert lockstep.firmware["ticks"] == pulses and lockstep.firmware["tx"]["ServoCommand"] == pulses


def test_candump_and_the_rig_logger_hold_the_same_frames(lockstep):
    assert not [l for l in lockstep.candump_other if "DROP" in l.upper()], lockstep.candump_other[:5]
    cd, bl = lockstep.candump, lockstep.buslog
    assert len(cd) > 20000 and len(cd) == len(bl)
    # Same frames, each with the same kernel timestamp of the same skb: candump
    # reads it in µs (SO_TIMESTAMP), python-can in ns (SO_TIMESTAMPNS) and
    # writes it rounded to µs.
    problems = compare_logs(cd, bl)
    assert problems == [], problems[:10]
    # Each sender's frames in the same order in both logs.
    for fid in (SENSOR, COMMAND):
        assert [r.data for r in cd if r.can_id == fid] == [r.data for r in bl if r.can_id == fid]


def test_malformed_sensor_frame_is_rejected_and_counted(lockstep):
    names = [d["name"] for d in lockstep.injected]
    assert names[0].startswith("malformed"), lockstep.injected
    for log in ("candump", "buslog"):
        got = [r for r in getattr(lockstep, log) if (r.can_id, r.data) == MALFORMED and not r.extended]
        assert len(got) == 1, log
    fw = lockstep.firmware
    assert fw["rejected_dlc"] == {"SensorFrame": 1}
    assert fw["ticks"] == lockstep.summary["plant"]["pulses"]     # not taken for a pulse


def test_error_frame_reaches_everyone_and_trips_nothing(lockstep):
    for log in ("candump", "buslog"):
        errs = [r for r in getattr(lockstep, log) if r.is_error]
        assert [(r.can_id, r.data) for r in errs] == [ERROR_FRAME], log
    assert lockstep.firmware["ignored"] >= 1 and lockstep.plant["ignored"] >= 1
    assert lockstep.summary["firmware"]["faults"]["active"] == []


def test_flood_of_unknown_identifiers_is_ignored_and_counted(lockstep, figures):
    n = lockstep.flood
    assert len(lockstep.injected) == 4, lockstep.injected
    for log in ("candump", "buslog"):
        assert len(lockstep.frames(log, FLOOD_STD, dlc=0)) == n, log
        assert len(lockstep.frames(log, FLOOD_EXT, extended=True, dlc=8)) == n, log
    unknown = 2 * n + 1                                            # the floods and the error frame
    assert lockstep.firmware["ignored"] >= unknown
    assert lockstep.plant["ignored"] >= unknown + 1                # + the malformed 0x010 (not the plant's)
    assert lockstep.firmware["rx"].get("SensorFrame") == 10000     # the extended 0x10 never passed for it
    s = lockstep.summary
    assert s["status"] == "completed" and s["firmware"]["faults"]["active"] == []
    assert s["plant"]["missed_deadlines"] == 0 and s["dwell"][0]["max_abs_error_counts"] <= 1
    figures["lockstep_injection"] = {d["name"]: f"at pulse {d['at_pulse']}, {d['seconds']} s"
                                     for d in lockstep.injected}


# -- real time ---------------------------------------------------------------------------

def test_realtime_cycle_completes_and_the_counts_agree(realtime, figures):
    s, fw, pl = realtime.summary, realtime.firmware, realtime.plant
    dw = s.get("dwell") or []
    figures["realtime_20rpm"] = {
        "plant_missed_pulses": pl["missed_deadlines"],
        "plant_missed_while_catching_up": pl.get("missed_while_catching_up"),
        "plant_late_commands": pl["commands"]["late"],
        "plant_real_time_factor": round(pl["real_time_factor"], 4) if pl.get("real_time_factor") else None,
        "firmware_late_ticks": fw["deadline_misses"],
        "firmware_ticks": fw["ticks"],
        "firmware_latency_us": fw.get("latency"),
        "firmware_state": fw["state"], "faults": (fw.get("faults") or {}).get("active"),
        "dwell_max_abs_error_counts": [d["max_abs_error_counts"] for d in dw] or "no complete dwell",
        "frames_candump": len(realtime.candump), "frames_rig_logger": len(realtime.buslog),
        "run_wall_s": round(s.get("wall_time_s", 0), 1),
    }
    assert s["status"] in ("completed", "faulted"), s.get("reason")
    pulses = pl["pulses"]
    cb = pl["clutch_brake"]
    figures["realtime_20rpm"]["clutch_brake"] = {k: cb.get(k) for k in ("state", "requests", "stopped_pulse",
                                                                         "stopping_angle_deg", "stopping_time_ms")}
    if pulses < 10000:
        # the loop did not keep real time: the press stopped safely
        assert cb["state"] == "stopped" and pl["meta"]["stopped_by"].startswith("crank stopped"), cb
        # whichever detection came first (servo fault, heartbeat, following error, sensor timeout)
        assert fw["state"] == "FAULT" and (fw.get("faults") or {}).get("active"), fw["faults"]
        assert s["status"] == "faulted"
    elif fw["faults"]["active"]:
        # a full cycle the loop did not keep up with: the guest stalled (one
        # CI run: 6,286 of 10,000 pulses missed, a 1.5 s firmware latency),
        # frames came with gaps and the controller latched a fault whose safe
        # state leaves the crank turning (there: sensor_plausibility, in
        # INIT).  The run says so; a cycle that kept real time must not end
        # with a fault (below)
        assert pulses == 10000 and pl["missed_deadlines"] >= 0.1 * pulses, (pl["missed_deadlines"], fw["faults"])
        assert s["status"] == "faulted" and fw["state"] in ("INIT", "FAULT"), (s["status"], fw["state"])
    else:
        # a full cycle: the plant published on until the controller was
        # stopped (its epilogue), so nothing latched at the last pulse
        assert pulses == 10000 and cb["state"] == "engaged"
        assert s["status"] == "completed", s.get("reason")
    assert not [l for l in realtime.candump_other if "DROP" in l.upper()], realtime.candump_other[:5]
    on_bus_sensor = realtime.frames("candump", SENSOR, dlc=8)
    on_bus_cmd = realtime.frames("candump", COMMAND)
    # The plant published every pulse, every command the firmware sent is on the bus.
    # (a cycle publishes one frame per pulse; a stop has published the
    # frame of the pulse it stood after too)
    # (and the epilogue after a full cycle, until the controller stopped)
    total = (pl.get("epilogue") or {}).get("sensor_frames_total") or pl["tx"]["SensorFrame"]
    assert len(on_bus_sensor) == total
    assert pl["tx"]["SensorFrame"] == (pulses if pulses == 10000 else pulses + 1)
    assert len(on_bus_cmd) == fw["tx"].get("ServoCommand", 0)
    # The firmware answered each sensor frame it received once (plus its safe
    # state's own commands, if it faulted while the frames stopped).
    assert fw["rx"].get("SensorFrame", 0) == fw["ticks"] <= total
    assert fw["tx"].get("ServoCommand", 0) == fw["ticks"] + fw.get("safe_commands", 0)
    assert 0 <= fw["deadline_misses"] <= fw["ticks"]
    # The plant's miss counter agrees with its per-pulse record, and it took
    # no more commands than reached it.
    with np.load(realtime.run_dir / "plant" / "trace.npz") as z:
        cmd = z["command"][z["clutch"] < 3]         # one row per published pulse (then the stand-still)
    assert len(cmd) == pl["tx"]["SensorFrame"]
    assert pl["missed_deadlines"] == int((cmd == CMD_NONE).sum())
    assert pl["commands"]["taken"] <= pl["rx"].get("ServoCommand", 0) <= len(on_bus_cmd)
    # The rig's logger holds nothing candump did not see (it may have lost
    # frames of its own under load: reported).
    extra = not_in(realtime.candump, realtime.buslog)
    assert extra == [], extra[:5]
