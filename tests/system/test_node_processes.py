"""The node commands as processes: `press hub`, `press firmware` and `press plant` on SIGTERM and bad ports."""

from __future__ import annotations

import json
import signal
import os
import socket
import subprocess
import sys
import uuid

import can
import pytest

from bus.dbc import load_database
from bus.hub import Hub
from bus.transport import open_bus
from bus.wiring import Wiring
from core.config import REPO_ROOT
from plant.trace import load_trace
from tests.helpers import wait_until

REPO = REPO_ROOT


def msg(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def test_press_hub_process_clean_shutdown_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "hub", "--port", "0", "-q"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    port = int(line.split("listening on 127.0.0.1:")[1].split()[0])
    a = open_bus("socketcand", port=port)
    b = open_bus("socketcand", port=port)

    sent = 0

    def passes():       # both clients settled: a frame sent now reaches the other one
        nonlocal sent
        a.send(msg(0x20, b"\x01\x02\x03"))
        sent += 1
        m = b.recv(0.2)
        return m is not None and m.data == b"\x01\x02\x03"

    wait_until(passes, timeout=10, what="a frame through the hub process")
    a.shutdown()
    b.shutdown()
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "stopped; 0 client(s) connected" in err and f"frames in {sent}," in err
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=2)


def test_press_hub_process_reports_port_in_use():
    with Hub(port=0) as hub:
        r = subprocess.run([sys.executable, "-m", "rig.cli", "hub", "--port", str(hub.port)], cwd=REPO,
                           capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "already in use" in r.stderr


def _first_frame(bus: can.BusABC, frame_id: int, what: str, timeout: float = 30.0) -> None:
    def seen():
        m = bus.recv(0.1)
        return m is not None and m.arbitration_id == frame_id
    wait_until(seen, timeout=timeout, what=what)


def test_press_firmware_process_writes_summary_on_sigterm(tmp_path):
    out = tmp_path / "fw"
    bad = tmp_path / "corrupt.img"          # a missing file is refused (exit 2); a bad image keeps INIT
    bad.write_bytes(b"not a table image\n" * 4)
    channel = f"sigterm-{uuid.uuid4().hex[:12]}"
    with can.Bus(interface="press_ipc", channel=channel) as watch:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rig.cli", "firmware", "--image", str(bad),
             "--out", str(out), "-i", "press_ipc", "-c", channel],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # its heartbeat on the bus: the node is in its run loop, its signal handlers in place
            _first_frame(watch, Wiring(load_database()).heartbeats()["controller"], "the controller's heartbeat")
        except BaseException:
            proc.kill()
            raise
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summ = json.loads((out / "summary.json").read_text())
    assert summ["state"] == "INIT" and "bad_image" in summ["faults"]["active"]
    assert summ["meta"]["stopped_by"] == "SIGTERM"
    assert "table image rejected" in err


def test_press_plant_command_leaves_its_summary_on_sigterm(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    out = tmp_path / "run"
    channel = f"sigterm-{uuid.uuid4().hex[:12]}"
    watch = can.Bus(interface="press_ipc", channel=channel)
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "plant", "-i", "press_ipc", "-c", channel,
                             "--deadline-ms", "1", "--out", str(out)], cwd=REPO_ROOT, env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()               # the start banner: the node is running
        assert "press plant: lockstep" in line and "seed 1" in line
        # a SensorFrame on the bus: at least one pulse published, unanswered
        _first_frame(watch, Wiring(load_database()).packer("SensorFrame").frame_id, "a SensorFrame")
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        watch.shutdown()
    s = json.loads((out / "summary.json").read_text())
    assert s["meta"]["stopped_by"] == "SIGTERM"
    assert s["pulses"] > 0 and s["missed_deadlines"] == s["pulses"]   # nobody answered
    cols, _ = load_trace(out / "trace.npz")
    assert len(cols["pulse"]) == s["pulses"]

