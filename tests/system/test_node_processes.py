"""The node commands as processes: `press hub`, `press firmware` and `press plant` on SIGTERM and bad ports."""

from __future__ import annotations

import json
import signal
import os
import socket
import subprocess
import sys
import time

import can
import pytest

from bus.hub import Hub
from bus.transport import open_bus
from core.config import REPO_ROOT
from plant.trace import load_trace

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
    time.sleep(0.2)
    a.send(msg(0x20, b"\x01\x02\x03"))
    assert b.recv(2.0).data == b"\x01\x02\x03"
    a.shutdown()
    b.shutdown()
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "stopped; 0 client(s) connected" in err and "frames in 1" in err
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=2)


def test_press_hub_process_reports_port_in_use():
    with Hub(port=0) as hub:
        r = subprocess.run([sys.executable, "-m", "rig.cli", "hub", "--port", str(hub.port)], cwd=REPO,
                           capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "already in use" in r.stderr


def test_press_firmware_process_writes_summary_on_sigterm(tmp_path):
    out = tmp_path / "fw"
    bad = tmp_path / "corrupt.img"          # a missing file is refused (exit 2); a bad image keeps INIT
    bad.write_bytes(b"not a table image\n" * 4)
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "firmware", "--image", str(bad),
         "--out", str(out), "-i", "virtual", "-c", "sigterm-test"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not (out / "telemetry.bin").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.3)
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
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "plant", "-i", "virtual", "-c", "sigterm-test",
                             "--deadline-ms", "1", "--out", str(out)], cwd=REPO_ROOT, env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        line = proc.stderr.readline()               # the start banner: the node is running
        assert "press plant: lockstep" in line and "seed 1" in line
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
    s = json.loads((out / "summary.json").read_text())
    assert s["meta"]["stopped_by"] == "SIGTERM"
    assert s["pulses"] > 0 and s["missed_deadlines"] == s["pulses"]   # nobody answered
    cols, _ = load_trace(out / "trace.npz")
    assert len(cols["pulse"]) == s["pulses"]

