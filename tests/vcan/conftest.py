"""The vcan suite: the project's own processes on a real SocketCAN interface.

Run by ``make test-vcan`` inside a small VM that has vcan0 (vm/guest.py),
or directly on a Linux host that has one (``make test-vcan VM=0``).  Not
collected by plain ``make test`` (pyproject.toml ``norecursedirs``).
Every test skips, with the reason, where the interface is missing
(``VCAN_CHANNEL``, default vcan0); the tests that drive can-utils skip
where can-utils is not installed.

The figures the suite measures (lockstep ticks/s, real-time misses, dwell
accuracy, frame counts) are printed at the end of the run and written to
``$VCAN_FIGURES`` (JSON) when that is set.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import pytest

from vcan_tools import CHANNEL, missing_can_utils, vcan_status

_FIGURES: dict = {}


def pytest_collection_modifyitems(config, items):
    ok, why = vcan_status(CHANNEL)
    if not ok:
        skip = pytest.mark.skip(reason=f"vcan suite: {why}")
        for item in items:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def figures() -> dict:
    return _FIGURES


@pytest.fixture(scope="session")
def can_utils() -> None:
    missing = missing_can_utils()
    if missing:
        pytest.skip(f"can-utils missing ({', '.join(missing)}): apt-get install can-utils")


def _where() -> str:
    virt = "the make test-vcan guest (QEMU)" if os.environ.get("PRESS_VM") else "this host"
    try:
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load = "?"
    return (f"{virt}: kernel {platform.release()}, {os.cpu_count()} CPU, load {load}, "
            f"channel {CHANNEL}")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not _FIGURES:
        return
    doc = {"where": _where(), **_FIGURES}
    tr = terminalreporter
    tr.section("vcan figures")
    tr.write_line(doc["where"])
    for key, val in _FIGURES.items():
        tr.write_line(f"  {key}: {json.dumps(val, default=str)}")
    out = os.environ.get("VCAN_FIGURES")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(doc, indent=2, default=str) + "\n")
