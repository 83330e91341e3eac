"""Fault scenarios with the real nodes as separate processes (`press run`'s
``execute`` with injection plans per node): 1 % drops are tolerated and the
injectors decide exactly as on the in-process bench; a spoofer is detected,
the controller retracts and no spoofed target reaches the slider."""

import json

import pytest

from rig.fault_scenarios import BY_NAME

pytestmark = pytest.mark.slow


def test_drops_one_percent_between_processes():
    r = BY_NAME["process-drops-1"].fn(1)
    assert r.passed, (r.checks, r.notes)
    assert r.invariant
    s = json.loads((__import__("pathlib").Path(r.details["run_dir"]) / "summary.json").read_text())
    assert s["inject"]["seed"] == 1 and s["inject"]["firmware"]["plan"].endswith("firmware.yaml")
    # the telemetry is the bench's, but for ticks near a deadline that expired on the wall clock by itself
    assert r.details["same_records"] >= 0.95 * r.details["records"]


def test_spoof_between_processes():
    r = BY_NAME["process-spoof"].fn(1)
    assert r.passed, (r.checks, r.notes)
    assert r.latency_pulses == 0 and r.invariant
