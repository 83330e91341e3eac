"""Live monitoring of a running rig: `cantools monitor config/press.dbc` and
`python -m can.viewer` attached to the rig's hub show its traffic (each runs
for real, in a pseudo-terminal, and its screen is read), and `press run`'s
mirror forwards every frame to a second python-can bus (``virtual`` here,
the run's own bus being the hub)."""

import fcntl
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import uuid

import can
import cantools
import pytest

from bus.dbc import DEFAULT_DBC
from bus.hub import Hub
from rig.run import RunSpec, execute
from tests.helpers import hub_ready, poll

pytestmark = pytest.mark.slow
CANTOOLS = os.path.join(os.path.dirname(sys.executable), "cantools")


class Screen:
    """A curses program in a pseudo-terminal; its output is collected."""

    def __init__(self, argv):
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 120, 220, 0, 0))
        env = {**os.environ, "TERM": "xterm", "LINES": "120", "COLUMNS": "220"}
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env,
                                     start_new_session=True, close_fds=True)
        os.close(slave)
        self.master = master
        self.out = bytearray()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.1)
            if r:
                try:
                    chunk = os.read(self.master, 65536)
                except OSError:
                    return
                if not chunk:
                    return
                self.out += chunk

    def text(self) -> str:
        # drop the escape sequences; what is left is the text curses drew
        return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]|\x1b[=>]", " ", self.out.decode("utf-8", "replace"))

    def close(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self._stop.set()
        self._t.join(2)
        os.close(self.master)


@pytest.fixture(scope="module")
def monitored_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("mon")
    channel = f"mirror-{uuid.uuid4()}"
    got = []
    stop = threading.Event()
    mirror_rx = can.Bus(interface="virtual", channel=channel)

    def collect():
        while not stop.is_set():
            m = mirror_rx.recv(0.05)
            if m is not None:
                got.append((m.arbitration_id, bytes(m.data)))

    t = threading.Thread(target=collect, daemon=True)
    with Hub(port=0, settle_s=0.05) as hub:
        hub_args = ["--bus-kwargs", "host=127.0.0.1", f"port={hub.port}"]
        mon = Screen([CANTOOLS, "monitor", str(DEFAULT_DBC), "-i", "socketcand", "-c", "can0", *hub_args])
        viewer = Screen([sys.executable, "-m", "can.viewer", "-i", "socketcand", "-c", "can0", *hub_args])
        t.start()
        try:
            hub_ready(hub, 2, "can0", timeout=60)     # both connected before the run starts
            run_dir, summary = execute(RunSpec(name="mon", runs_dir=root, cycles=0.3, progress=False, plots=False,
                                               bus_args=["-i", "socketcand", "-c", "can0", *hub_args],
                                               mirror={"interface": "virtual", "channel": channel}),
                                       log=lambda s: None)
            # both screens redrawn with the run's traffic
            poll(lambda: all(x in mon.text() for x in ("SensorFrame", "ServoCommand", "ControllerStatus",
                                                       "ServoStatus", "CrankCount", "TargetPosition"))
                 and all(x in viewer.text() for x in ("0x010", "0x020", "0x181")), timeout=10)
            screens = (mon.text(), viewer.text())
        finally:
            stop.set()
            t.join(2)
            mon.close()
            viewer.close()
            mirror_rx.shutdown()
    return run_dir, summary, got, screens


def test_mirror_forwards_every_frame_of_the_run(monitored_run):
    run_dir, s, got, _ = monitored_run
    assert s["status"] == "completed", s.get("reason")
    logged = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(run_dir / "bus.log"))]
    assert s["mirror"]["dropped"] == 0 and s["mirror"]["sent"] == len(logged)
    assert got == logged                                   # every frame, in the recorder's order
    db = cantools.database.load_file(DEFAULT_DBC)
    names = {db.get_message_by_frame_id(i).name for i, d in got if db.decode_message(i, d) is not None}
    assert {"SensorFrame", "ServoCommand", "ControllerStatus", "ServoStatus"} <= names


def test_cantools_monitor_shows_the_rig_decoded(monitored_run):
    _, _, _, (mon, _) = monitored_run
    for name in ("SensorFrame", "ServoCommand", "ControllerStatus", "ServoStatus"):
        assert name in mon, f"{name} not on cantools monitor's screen"
    # decoded signals, not raw bytes
    assert "CrankCount" in mon and "TargetPosition" in mon


def test_can_viewer_shows_the_rig(monitored_run):
    _, _, _, (_, viewer) = monitored_run
    assert "Count" in viewer and "ID" in viewer
    for fid in ("0x010", "0x020", "0x181"):
        assert fid in viewer, f"{fid} not on can.viewer's screen"
