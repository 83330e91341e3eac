"""Crash consistency: `press run` with one node killed by SIGKILL at a random moment.

Trial i (seed ``CRASH_SEED`` + i, printed; `press run --hub`, so the hub is a
node too): the victim is the firmware,
the plant or the hub in turn; it is killed ``uniform(0, 4) s`` after the
plant's process appears (the run under way), or, one trial in four, after
its own process appears (start-up), and the rig is left to notice.  Then:

* the run is marked failed (exit status 1, summary.json status "failed")
  and its reason names the victim and SIGKILL's status (-9);
* the bus log the rig recorded is readable to its end (python-can's
  reader), and holds frames when the victim died after the plant started
  (a victim killed before the rig's recorder connected: start-up failure,
  no log);
* summary.json is written (valid JSON);
* no process of the run is left (none whose command line names the run
  directory) and the hub's port is free (nothing accepts on it, a listener
  binds it).

``CRASH_TRIALS`` (default 50) sets the number of trials.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import can
import pytest

from rig.procs import press_argv
from tests.helpers import wait_until

pytestmark = pytest.mark.slow

TRIALS = int(os.environ.get("CRASH_TRIALS", "50"))
SEED = int(os.environ.get("CRASH_SEED", "20"))
VICTIMS = ("firmware", "plant", "hub")


def _procs_naming(text: str) -> list[int]:
    """PIDs of live processes whose command line contains ``text``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmd and state not in ("Z", "X"):
            out.append(int(d.name))
    return out


def _node_pid(run_dir: Path, name: str) -> int | None:
    marker = {"hub": "rig.cli hub", "firmware": "rig.cli firmware", "plant": "rig.cli plant"}[name]
    for pid in _procs_naming(str(run_dir)) + (_procs_naming(marker) if name == "hub" else []):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmd and (name != "hub" or str(run_dir) in cmd):
            return pid
    return None


@pytest.mark.parametrize("trial", range(TRIALS))
def test_a_node_killed_at_a_random_moment_leaves_a_consistent_run(trial, tmp_path):
    seed = SEED + trial
    rng = random.Random(f"crash:{seed}")
    victim = VICTIMS[trial % len(VICTIMS)]
    delay = rng.uniform(0.0, 4.0)
    anchor = victim if rng.random() < 0.25 else "plant"
    print(f"crash trial {trial}: seed {seed}, kill -9 {victim} {delay:.2f} s after the {anchor} appears")
    name = f"crash-{trial}"
    run_dir = tmp_path / name
    rig = subprocess.Popen(press_argv("run", "--hub", "--cycles", "50", "--runs-dir", str(tmp_path), "--name", name,
                                      "--no-plots", "--no-progress"),
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    killed_at = None
    try:
        deadline = time.monotonic() + 120
        for who in dict.fromkeys((victim, anchor)):
            pid = None
            while pid is None and rig.poll() is None and time.monotonic() < deadline:
                pid = _node_pid(run_dir, who)
                time.sleep(0.01)
            assert pid is not None, f"{who} never started: {rig.stderr.read().decode()[-2000:] if rig.poll() else ''}"
        pid = _node_pid(run_dir, victim)
        assert pid is not None, f"{victim} gone before the kill"
        time.sleep(delay)
        plant_up = (run_dir / "plant.stderr.log").exists()
        os.kill(pid, signal.SIGKILL)
        killed_at = time.time()
        err = rig.communicate(timeout=180)[1].decode(errors="replace")
    finally:
        if rig.poll() is None:
            os.killpg(rig.pid, signal.SIGKILL)
            rig.wait()
    assert rig.returncode == 1, err[-2000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed", summary
    assert victim in summary["reason"] and "-9" in summary["reason"], summary["reason"]
    log = run_dir / "bus.log"
    if log.exists():
        frames = list(can.LogReader(str(log)))
        if plant_up and victim != "hub":
            assert frames, "no frame recorded before the kill"
        assert all(m.timestamp <= killed_at + 5.0 for m in frames[-5:])
    else:
        assert "start-up" in summary["reason"], summary["reason"]
    assert _procs_naming(str(run_dir)) == []
    m = re.search(r"listening on [\d.]+:(\d+)", (run_dir / "hub.stderr.log").read_text())
    if m:
        port = int(m.group(1))
        wait_until(lambda: _port_free(port), timeout=10, what=f"the hub's port {port} to be free")
    else:
        assert victim == "hub" and "start-up" in summary["reason"], summary["reason"]


def _port_free(port: int) -> bool:
    c = socket.socket()
    try:
        c.settimeout(0.5)
        if c.connect_ex(("127.0.0.1", port)) == 0:
            return False
    finally:
        c.close()
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind(("127.0.0.1", port))
        s.listen(1)
        return True
    except OSError:
        return False
    finally:
        s.close()
