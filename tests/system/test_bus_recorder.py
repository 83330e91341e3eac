"""Logging: a log written during the test is read back by python-can's LogReader
and decoded by cantools; flushing on the way, on Ctrl-C/SIGTERM and when the hub dies."""

from __future__ import annotations

import csv
import io
import signal
import subprocess
import sys
import threading
from pathlib import Path

import can
import pytest

from bus.codec import Codec
from bus.dbc import DEFAULT_DBC, load_database
from bus.e2e import protector_for
from bus.hub import Hub
from bus.recorder import BusLog, decode_log, record
from bus.transport import open_bus
from tests.helpers import hub_ready, wait_until

REPO = Path(__file__).resolve().parents[2]
DB = load_database()
CODEC = Codec(DB)


def traffic(n: int = 60) -> list[tuple[str, dict, can.Message]]:
    """A deterministic mix of DBC frames (protected ones sealed), plus one unknown id."""
    prot = {name: protector_for(DB, name) for name in ("SensorFrame", "ServoCommand")}
    out = []
    for k in range(n):
        sensor = {"SensorCRC": 0, "SensorAlive": 0, "IndexSeen": k % 2, "EncoderFault": 0, "CrankCount": k * 97 % 10000,
                  "RevCounter": k // 3, "LinearCount": (k * 1234) % 40000 - 20000}
        cmd = {"CommandCRC": 0, "CommandAlive": 0, "Enable": 1, "QuickStop": 0, "CrankCountEcho": k * 97 % 10000,
               "TargetPosition": -(k * 100003)}
        timing = {"IsrTimeLast": 100 + k, "IsrTimeWorst": 900, "LatencyLast": 55, "LatencyWorst": 65535}
        for name, vals in (("SensorFrame", sensor), ("ServoCommand", cmd), ("ControllerTiming", timing)):
            data = CODEC.encode(name, vals)
            if name in prot:
                data = prot[name].seal(data)
            p = CODEC.packer(name)
            raw = dict(zip(p.signals, p.unpack(data)))
            out.append((name, raw, can.Message(arbitration_id=p.frame_id, data=data, is_extended_id=False)))
    out.append(("", {}, can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False)))
    return out


def record_virtual(path: Path, frames, **kw) -> None:
    channel = f"rec-{path.name}"
    rx = open_bus("virtual", channel)
    tx = open_bus("virtual", channel)
    try:
        t = threading.Thread(target=record, args=(rx, path), kwargs=dict(max_frames=len(frames), **kw))
        t.start()
        for _, _, m in frames:
            tx.send(m)
        t.join(10)
        assert not t.is_alive()
    finally:
        rx.shutdown()
        tx.shutdown()


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_log_round_trip_through_logreader_and_cantools(tmp_path, suffix):
    frames = traffic()
    path = tmp_path / f"bus{suffix}"
    record_virtual(path, frames)
    back = [m for m in can.LogReader(str(path)) if not m.is_error_frame]
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data))
                                                                  for _, _, m in frames]
    for (name, raw, _), m in zip(frames, back):
        if not name:
            continue
        decoded = DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False, scaling=False)
        assert decoded == raw
    # and the CSV: one row per frame, physical values from cantools
    buf = io.StringIO()
    s = decode_log(path, DB, buf)
    assert (s.frames, s.decoded, s.unknown, s.errors) == (len(frames), len(frames) - 1, 1, 0)
    rows = list(csv.DictReader(io.StringIO(buf.getvalue())))
    assert len(rows) == len(frames)
    for (name, raw, m), row in zip(frames, rows):
        assert row["arbitration_id"] == f"0x{m.arbitration_id:03X}" and row["data"] == bytes(m.data).hex().upper()
        assert row["message"] == name
        assert row["e2e"] == ("OK" if name in ("SensorFrame", "ServoCommand") else "")
        if name:
            phys = DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
            for sig, v in phys.items():
                assert float(row[f"{name}.{sig}"]) == pytest.approx(float(v), rel=1e-12, abs=1e-12)


def test_log_is_on_disk_while_recording(tmp_path):
    path = tmp_path / "live.log"
    log = BusLog(path, flush_interval=0.1)
    try:
        for _, _, m in traffic(5):
            log(m)
        # the timer flushes even though no more frames arrive
        wait_until(lambda: len(list(can.LogReader(str(path)))) == 16, 5.0, "the flush timer to write 16 frames")
    finally:
        log.close()
    log.close()  # idempotent


def test_decode_flags_corrupted_and_lost_frames(tmp_path):
    frames = traffic(6)
    sensors = [m for name, _, m in frames if name == "SensorFrame"]
    bad = bytearray(sensors[2].data)
    bad[5] ^= 0x10
    seq = [sensors[0], sensors[1], can.Message(arbitration_id=0x010, data=bytes(bad), is_extended_id=False),
           sensors[3], sensors[3]]  # 1 -> 3: one lost (the corrupted one)
    path = tmp_path / "e2e.log"
    record_virtual(path, [("", {}, m) for m in seq])
    buf = io.StringIO()
    decode_log(path, DB, buf)
    assert [r["e2e"] for r in csv.DictReader(io.StringIO(buf.getvalue()))] == [
        "OK", "OK", "CRC_ERROR", "OK_SOME_LOST", "REPEATED"]


def test_cantools_decode_reads_our_candump_log(tmp_path):
    path = tmp_path / "c.log"
    record_virtual(path, traffic(3))
    r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DEFAULT_DBC)],
                       stdin=open(path), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "SensorFrame(" in r.stdout and "ServoCommand(" in r.stdout and "TargetPosition:" in r.stdout


def test_press_decode_cli(tmp_path):
    path = tmp_path / "d.log"
    record_virtual(path, traffic(4))
    out = tmp_path / "d.csv"
    r = subprocess.run([sys.executable, "-m", "rig.cli", "decode", str(path), "-o", str(out), "--choices"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 13 and rows[0]["message"] == "SensorFrame"
    assert "12 decoded, 1 unknown" in r.stderr
    r = subprocess.run([sys.executable, "-m", "rig.cli", "decode", str(tmp_path / "missing.log")], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "argument log:" in r.stderr and "missing.log: file not found" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def _start_recorder(port: int, out: Path, *extra: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "rig.cli", "record", "-i", "socketcand", "--bus-kwargs",
                          f"port={port}", "-o", str(out), "--flush-interval", "0.1", *extra],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stderr.readline()
    assert "recording" in line, line
    return p


def _send_frames(hub: Hub, n: int) -> None:
    """``n`` frames to the recorder (its client and ours settled first), all of them handed to its socket."""
    tx = open_bus("socketcand", port=hub.port)
    try:
        hub_ready(hub, 2, timeout=30.0)
        out0 = hub.stats().frames_out
        for k in range(n):
            tx.send(can.Message(arbitration_id=0x100 + k % 16, data=k.to_bytes(2, "little"), is_extended_id=False))
        wait_until(lambda: hub.stats().frames_out - out0 >= n and not any(c.queued for c in hub.stats().clients),
                   30.0, f"the hub to pass {n} frames on to the recorder")
    finally:
        tx.shutdown()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_press_record_flushes_on_ctrl_c_and_sigterm(tmp_path, sig):
    with Hub(port=0, settle_s=0.05) as hub:
        out = tmp_path / "r.log"
        p = _start_recorder(hub.port, out)
        _send_frames(hub, 500)
        wait_until(lambda: len(list(can.LogReader(str(out)))) == 500, 10.0, "the recorder to take 500 frames")
        p.send_signal(sig)
        _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert "500 frames" in err and "interrupted" in err
    got = [int.from_bytes(m.data, "little") for m in can.LogReader(str(out))]
    assert got == list(range(500))


def test_press_record_survives_the_hub_dying(tmp_path):
    hub = Hub(port=0, settle_s=0.05)
    hub.start()
    out = tmp_path / "crash.blf"
    p = _start_recorder(hub.port, out)
    _send_frames(hub, 300)
    hub.stop()  # the peer goes away mid-run
    _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert "closed by the other side" in err
    assert len(list(can.LogReader(str(out)))) == 300


def test_recorder_killed_outright_loses_at_most_the_flush_interval(tmp_path):
    with Hub(port=0, settle_s=0.05) as hub:
        out = tmp_path / "killed.log"
        p = _start_recorder(hub.port, out)
        _send_frames(hub, 200)
        # no more frames: the flush timer (0.1 s) writes them before the kill
        wait_until(lambda: len(list(can.LogReader(str(out)))) == 200, 10.0, "the recorder's timer to flush 200 frames")
        p.kill()
        p.communicate(timeout=30)
    assert len(list(can.LogReader(str(out)))) == 200
