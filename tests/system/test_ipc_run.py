"""python-can's stock tools on a `press run`: can.logger on the run's press_ipc channel records it frame for frame;
a `press hub --bridge` shows the run to a stock socketcand client."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest

from bus import ipc
from rig.procs import press_argv
from rig.run import RunSpec, execute
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


@pytest.fixture
def channel():
    name = f"run-{os.getpid()}-{uuid.uuid4().hex[:10]}"
    yield name
    assert not ipc.channel_dir(name).exists(), f"{ipc.channel_dir(name)} left behind"


def _by_id(frames):
    out: dict[int, list[bytes]] = {}
    for i, data in frames:
        out.setdefault(i, []).append(data)
    return out


def _read(path: Path):
    return [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(path))]


def _peers(channel: str) -> int:
    return len([p for p in ipc.channel_dir(channel).iterdir() if not p.name.startswith(".")]) \
        if ipc.channel_dir(channel).exists() else 0


def test_stock_can_logger_records_a_press_run_frame_for_frame(channel, tmp_path):
    out = tmp_path / "logger.log"
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "press_ipc", "-c", channel, "-f", str(out)],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: _peers(channel) >= 1 or logger.poll() is not None, 30.0, "can.logger to join")
        assert logger.poll() is None, logger.communicate()
        run_dir, s = execute(RunSpec(name="logged", runs_dir=tmp_path / "runs", cycles=0.3, seed=3, progress=False,
                                     plots=False, bus_args=["-i", "press_ipc", "-c", channel]), log=lambda *_: None)
        assert s["status"] == "completed", s.get("reason")
    finally:
        logger.send_signal(signal.SIGINT)
        _, err = logger.communicate(timeout=60)
    assert logger.returncode == 0, err
    logged, recorded = _read(out), _read(run_dir / "bus.log")
    assert len(recorded) > 5000
    # two receivers of the same bus: every frame, each sender's in its order
    # (how the firmware's and the plant's frames interleave is per receiver)
    assert len(logged) == len(recorded)
    assert _by_id(logged) == _by_id(recorded)


def test_hub_bridge_shows_a_press_run_to_a_socketcand_client(channel, tmp_path):
    hub = subprocess.Popen(press_argv("hub", "--port", "0", "--bridge", channel),
                           cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        line = hub.stdout.readline()
        m = re.search(r"listening on [\d.]+:(\d+)", line)
        assert m, (line, hub.poll())
        assert "bridging press_ipc channel " + channel in hub.stdout.readline()
        client = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=int(m.group(1)))
        seen: list[tuple[int, bytes]] = []
        notifier = can.Notifier(client, [lambda msg: seen.append((msg.arbitration_id, bytes(msg.data)))])
        try:
            run_dir, s = execute(RunSpec(name="bridged", runs_dir=tmp_path / "runs", cycles=0.2, seed=3,
                                         progress=False, plots=False, bus_args=["-i", "press_ipc", "-c", channel]),
                                 log=lambda *_: None)
            assert s["status"] == "completed", s.get("reason")
            recorded = _read(run_dir / "bus.log")
            wait_until(lambda: len(seen) >= len(recorded), 30.0, "the socketcand client to see the whole run")
        finally:
            notifier.stop()
        assert _by_id(seen) == _by_id(recorded)
    finally:
        if client is not None:
            client.shutdown()
        hub.send_signal(signal.SIGTERM)
        hub.communicate(timeout=30)
    assert hub.returncode == 0
