"""End-to-end: `press run` with plant and firmware as separate processes (on press_ipc, the default bus)."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from bus.dbc import DEFAULT_DBC
from rig.run import RunSpec, execute
from tests.helpers import poll

pytestmark = pytest.mark.slow


def frames(log: Path):
    return [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]


@pytest.fixture(scope="module")
def one_cycle(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    run_dir, summary = execute(RunSpec(name="one", runs_dir=root, cycles=1, progress=False, plots=True),
                               log=lambda s: None)
    return run_dir, summary


def test_one_cycle_holds_the_dwell(one_cycle):
    run_dir, s = one_cycle
    assert s["status"] == "completed", s.get("reason")
    assert len(s["dwell"]) == 1
    assert s["dwell"][0]["max_abs_error_counts"] <= 1          # paper: +-1 linear-encoder count
    assert s["firmware"]["faults"]["active"] == []
    assert s["firmware"]["deadline_misses"] == 0 and s["plant"]["missed_deadlines"] == 0
    for name in ("bus.log", "summary.json", "firmware/telemetry.npz", "plant/trace.npz", "punch_bdc.png",
                 "servo_torque_speed.png", "tracking_error.png", "config/controller.yaml"):
        assert (run_dir / name).stat().st_size > 0, name


def test_log_has_one_sensor_and_one_command_frame_per_pulse_and_decodes(one_cycle):
    run_dir, s = one_cycle
    got = frames(run_dir / "bus.log")
    pulses = s["plant"]["pulses"]
    assert pulses == 10000
    n_sensor = sum(1 for i, _ in got if i == 0x010)
    n_cmd = sum(1 for i, _ in got if i == 0x020)
    assert n_sensor == pulses and n_cmd == pulses
    db = cantools.database.load_file(DEFAULT_DBC)
    names = set()
    for i, data in got:
        names.add(db.decode_message(i, data) and db.get_message_by_frame_id(i).name)
    assert {"SensorFrame", "ServoCommand", "ServoStatus", "ControllerStatus", "AmplifierHeartbeat"} <= names
    # Every command echoes the sensor frame it answers, in order.
    sensors = [db.decode_message(i, d)["CrankCount"] for i, d in got if i == 0x010]
    echoes = [db.decode_message(i, d)["CrankCountEcho"] for i, d in got if i == 0x020]
    assert sensors == echoes


@pytest.mark.parametrize("hub", [False, True], ids=["press_ipc", "hub"])
def test_same_seed_same_frames(tmp_path, hub):
    logs = []
    for name in ("a", "b"):
        run_dir, s = execute(RunSpec(name=name, runs_dir=tmp_path, cycles=0.7, seed=7, progress=False,
                                     plots=False, hub=hub), log=lambda s: None)
        assert s["status"] == "completed"
        assert s["bus"].startswith("hub" if hub else "-i press_ipc -c press-")
        logs.append(frames(run_dir / "bus.log"))
    assert len(logs[0]) > 14000
    # Each sender's frames are identical, payload for payload; how two
    # processes' frames interleave on the bus is up to the OS scheduler.
    by_id = [{}, {}]
    for log, d in zip(logs, by_id):
        for i, data in log:
            d.setdefault(i, []).append(data)
    assert by_id[0].keys() == by_id[1].keys()
    for i in by_id[0]:
        assert by_id[0][i] == by_id[1][i], f"0x{i:03X} differs"


def _children_of(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text().split(")")[-1].split()
                if int(stat[1]) == pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def test_sigint_mid_cycle_leaves_a_readable_run(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "run", "--cycles", "3", "--name", "cut", "--runs-dir", str(tmp_path),
         "--no-plots", "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True,
    )
    run_dir = tmp_path / "cut"
    log = run_dir / "bus.log"
    poll(lambda: log.exists() and log.stat().st_size > 200_000, timeout=60)   # well into the first cycle
    children = _children_of(proc.pid)
    assert children, "the rig should have started its nodes"
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out.decode(errors="replace")
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "interrupted"
    got = frames(log)
    assert len(got) > 1000
    assert (run_dir / "firmware" / "summary.json").exists()
    assert (run_dir / "plant" / "trace.npz").exists()
    def alive():
        out = []
        for c in children:
            try:
                if "Z" not in Path(f"/proc/{c}/stat").read_text().split(")")[-1].split()[0]:
                    out.append(c)
            except FileNotFoundError:
                pass
        return out

    assert poll(lambda: not alive(), timeout=10), f"orphan processes {alive()}"
