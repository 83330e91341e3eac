"""`press timing`'s two verdicts per speed and the highest speed of each.

The timing verdict (no missed pulse outside a host stall over a full run)
and the control verdict (completed, no fault, every dwell within +-1) are
judged apart: a control fault does not hide a clean timing figure, host
stalls do not excuse a fault.  The default profile is one the planner
accepts at every speed of the default sweep.
"""

from __future__ import annotations

import pytest

from core.config import load_machine, load_profile
from planner.plan import plan
from rig.timing import DEFAULT_RPMS, TIMING_PROFILE, TimingSpec, format_summary, highest_speeds, verdicts

N = 10_000


def _entry(rpm=20.0, *, pulses=30_000, missed=5, ours=0, status="completed", dwell=(1, 1, 0), bus="press_ipc",
           reason=None):
    return {"rpm": rpm, "bus": bus, "period_us": 60e6 / (rpm * N), "pulses": pulses, "status": status,
            "reason": reason, "faults": None, "misses": {"plant_missed": missed, "plant_missed_rate": missed / pulses,
                                                          "firmware_late": 0},
            "attribution": {"ours": ours, "host_stall": missed - ours, "misses": missed},
            "dwell_max_abs_error_counts": list(dwell), "figures": {}, "plant_send_lag": None,
            "clean": False, "clean_attributed": status == "completed" and ours == 0}


def test_misses_all_in_host_stalls_and_a_held_dwell_pass_both():
    v = verdicts(_entry(), 3 * N)
    assert v["timing_ok"] and v["control_ok"]
    assert "all in host stalls" in v["timing_reason"]


def test_a_control_fault_fails_control_only():
    v = verdicts(_entry(status="faulted", reason="following_error"), 3 * N)
    assert v["timing_ok"] and not v["control_ok"]
    assert "following_error" in v["control_reason"]


def test_a_miss_of_ours_fails_timing_only():
    v = verdicts(_entry(ours=1), 3 * N)
    assert not v["timing_ok"] and v["control_ok"]
    assert "1 missed pulses not in a host stall" == v["timing_reason"]


def test_a_dwell_beyond_one_count_fails_control():
    v = verdicts(_entry(dwell=(1, 2, 1)), 3 * N)
    assert v["timing_ok"] and not v["control_ok"]


def test_a_run_stopped_early_is_not_timing_clean():
    v = verdicts(_entry(pulses=12_000, missed=0), 3 * N)
    assert not v["timing_ok"]
    assert "12000 of 30000" in v["timing_reason"]


def test_without_attribution_every_miss_is_ours():
    e = _entry(missed=3)
    e["attribution"] = {}
    assert not verdicts(e, 3 * N)["timing_ok"]
    e = _entry(missed=0)
    e["attribution"] = {}
    assert verdicts(e, 3 * N)["timing_ok"]


def test_highest_speeds_per_bus_and_verdict_in_the_summary():
    speeds = []
    for rpm, kw in ((20.0, {}), (40.0, {"status": "faulted", "reason": "following_error"}), (60.0, {"ours": 7})):
        e = _entry(rpm, **kw)
        e.update(verdicts(e, 3 * N))
        speeds.append(e)
    hub = _entry(20.0, bus="hub", ours=100)
    hub.update(verdicts(hub, 3 * N))
    speeds.append(hub)
    h = highest_speeds(speeds, ["press_ipc", "hub"])
    assert h["highest_timing_rpm"] == {"press_ipc": 40.0, "hub": None}
    assert h["highest_control_rpm"] == {"press_ipc": 60.0, "hub": 20.0}
    doc = {"settings": {"bus": "press_ipc, hub", "cycles": 3, "gc": "freeze", "timer_slack_ns": 1,
                        "affinity_plan": {}, "fifo": None, "recorder": False, "rpms": [20, 40, 60],
                        "profile": str(TIMING_PROFILE)},
           "conditions_start": {"loadavg": (1.0, 1.0, 1.0), "cpus": 2}, "conditions_end": {"loadavg": (1, 1, 1)},
           "speeds": speeds, "target_budget": None, **h}
    text = format_summary(doc)
    assert "press_ipc: highest speed with no unattributed miss (timing) 40 r/min; with the control held" in text
    assert "(dwell +-1, no fault) 60 r/min" in text
    assert "press_ipc 40 r/min: timing yes" in text and "control no (faulted: following_error)" in text


def test_the_default_profile_is_the_timing_profile():
    assert TimingSpec().profile == TIMING_PROFILE


@pytest.mark.parametrize("rpm", DEFAULT_RPMS)
def test_the_timing_profile_plans_at_every_default_speed(rpm):
    p = plan(load_machine(), load_profile(TIMING_PROFILE), rpm=rpm)
    assert p.feasible, [c for c in p.checks if not c["ok"]]
