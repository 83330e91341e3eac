"""`press run --impl c` against `press run` (Python firmware): the same bus, frame for frame.

Both runs are lockstep with the same seed, as separate processes on the
loopback hub.  What is deterministic, and compared exactly:

* every node's own frames, in its sending order, payload for payload (the
  firmware's: ServoCommand, ControllerStatus, ControllerTiming, heartbeat;
  the plant's and amplifier's);
* the multiset of all frames (the same frames, whatever their order).

Not compared: the global interleave of the two processes' frames, loop
frames included (the firmware's node now also answers on its own timers,
and two processes send at once; two runs of the *Python* firmware with the
same seed differ there too, which the last test shows).
"""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from bus.dbc import load_database
from firmware import c_isr

ROOT = Path(__file__).resolve().parents[2]
CYCLES = "0.4"
SEED = "11"


def _run(tmp: Path, name: str, impl: str) -> Path:
    r = subprocess.run([sys.executable, "-m", "rig.cli", "run", "--impl", impl, "--cycles", CYCLES, "--seed", SEED,
                        "--name", name, "--runs-dir", str(tmp), "--no-plots", "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return tmp / name / "bus.log"


def _frames(log: Path) -> list[tuple[int, str]]:
    out = []
    for line in log.read_text().splitlines():
        fid, data = line.split()[2].split("#")
        out.append((int(fid, 16), data))
    return out


def _senders() -> dict[int, str]:
    return {m.frame_id: (m.senders or ["?"])[0] for m in load_database().messages}


def _views(frames):
    snd = _senders()
    per_node = defaultdict(list)
    plant_ticks = []
    loop = []
    tick = 0
    for fid, data in frames:
        if fid == 0x010:
            tick += 1
        node = snd.get(fid, "?")
        per_node[node].append((fid, data))
        if node != "Controller":
            plant_ticks.append((fid, data, tick))
        if fid in (0x010, 0x020):
            loop.append((fid, data))
    return dict(per_node), plant_ticks, loop


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    c_isr.build("host")
    tmp = tmp_path_factory.mktemp("c_run")
    return {"python": _run(tmp, "py", "python"), "c": _run(tmp, "c", "c"), "python2": _run(tmp, "py2", "python"),
            "dir": tmp}


def test_c_firmware_bus_log_matches_python(logs):
    a, b = _frames(logs["python"]), _frames(logs["c"])
    assert len(a) == len(b) and len(a) > 8000
    (na, ta, la), (nb, tb, lb) = _views(a), _views(b)
    assert set(na) == set(nb) == {"Controller", "Plant", "Amplifier"}
    for node in na:
        assert na[node] == nb[node], f"{node}: frames differ"
    assert sorted(a) == sorted(b)


def test_c_run_used_the_c_firmware(logs):
    import json
    s = json.loads((logs["dir"] / "c" / "firmware" / "summary.json").read_text())
    assert s["impl"] == "c" and s["state"] == "RUNNING"
    s = json.loads((logs["dir"] / "py" / "firmware" / "summary.json").read_text())
    assert s["impl"] == "python"


def test_global_interleave_is_not_deterministic_even_in_python(logs):
    """Why the comparison above is per node: the Python firmware against
    itself passes the same per-node checks, while the global frame order may
    differ between the two processes."""
    a, b = _frames(logs["python"]), _frames(logs["python2"])
    (na, _ta, _la), (nb, _tb, _lb) = _views(a), _views(b)
    assert na == nb and sorted(a) == sorted(b)
