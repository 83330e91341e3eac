"""The real cyclictest probe places a stall we cause where we caused it (rig/hostlat.py).

A child process pinned to the probe's CPU runs SCHED_FIFO and spins for
STALL_S at a moment it records on CLOCK_MONOTONIC; the probe's thread on that
CPU (normal policy) cannot run meanwhile, so a stall window must overlap the
spin.  That checks the second-aligned anchoring (an anchor off by a second,
or a wrong clock, would put the window elsewhere).  Skipped where cyclictest
is missing and cannot be installed or SCHED_FIFO is refused.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from rig.hostlat import Probe, attribute, stall_windows

pytestmark = pytest.mark.slow

STALL_S = 0.03

SPIN = r"""
import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
t0 = time.monotonic()
while time.monotonic() - t0 < float(sys.argv[2]):
    pass
print(t0, time.monotonic(), flush=True)
"""


def test_probe_sees_an_induced_fifo_stall_at_its_time(tmp_path):
    if not shutil.which("cyclictest") and os.geteuid() != 0:
        pytest.skip("cyclictest missing and not root")
    cpu = sorted(os.sched_getaffinity(0))[-1]
    probe = Probe(tmp_path, cpus=[cpu], interval_us=200)
    probe.start()
    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < max(probe.start_s + 0.3, time.monotonic()) and time.monotonic() < deadline:
            time.sleep(0.01)
        r = subprocess.run([sys.executable, "-c", SPIN, str(cpu), str(STALL_S)], capture_output=True, text=True,
                           timeout=30)
        if r.returncode != 0:
            pytest.skip(f"SCHED_FIFO refused: {r.stderr.strip()[-200:]}")
        t0, t1 = map(float, r.stdout.split())
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            time.sleep(0.01)
    finally:
        tl = probe.stop()
    assert len(tl) > 1000
    w = stall_windows(tl, threshold_us=0.5 * STALL_S * 1e6)
    hit = attribute([t0 + 0.002], [t1 - 0.002], w)
    assert hit[0], f"no stall window over the spin [{t0:.4f}, {t1:.4f}]; windows {w.tolist()[:10]}"
    # the window that covers it begins no earlier than one interval before the spin
    i = max(i for i in range(len(w)) if w[i, 0] <= t1)
    assert w[i, 0] >= t0 - 0.0005 - 0.035   # (or an unrelated host stall of up to 35 ms just before)
