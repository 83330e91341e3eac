"""The controller on a family of profiles and speeds (slow tier, in-process bench).

rig/profile_family.py: dwells of 10, 20 and 30 deg centred on 180 deg, at
two depths within the blank, at 10, 20 and 30 r/min.  Every member the
planner accepts runs three revolutions on the in-process bench (rig/bench.py,
lockstep, the real firmware and plant nodes); members it refuses must fail
a named check.  Targets (the control brief): the dwell within +-1 count in
every cycle, never on the torque clamp, peak torque <= the plan's
prediction + 50 % of rated.  Members measured to miss the dwell target are
xfailed with the measured figure in the reason (DWELL_MISSES, docs/control.md).
"""

from __future__ import annotations

import pytest

from core.config import load_machine, DEFAULT_MACHINE
from planner.plan import plan_files
from rig.bench import BenchSpec, run_bench, setup
from rig.control_figures import torque_figures
from rig.profile_family import GRID, write_family_profile

MACHINE = load_machine(DEFAULT_MACHINE)
# members measured to miss the dwell target (none: the 30 deg dwell at -784 mm,
# 10 r/min, held 2 counts while the table's reference left the dwell depth by
# 2.4 counts between the grid points; the revision now holds it, docs/control.md)
DWELL_MISSES: set = set()


@pytest.fixture(scope="module")
def profiles(tmp_path_factory):
    return tmp_path_factory.mktemp("family")


@pytest.mark.parametrize("dwell,depth,rpm", GRID, ids=[f"d{d:g}-y{-y:g}-{r:g}rpm" for d, y, r in GRID])
def test_family_member(profiles, dwell, depth, rpm):
    path = write_family_profile(dwell, depth, profiles)
    p = plan_files(DEFAULT_MACHINE, path, rpm=rpm)
    if not p.feasible:
        bad = [c for c in p.checks if not c["ok"]]
        assert bad and all(c["where"] for c in bad)      # refused, naming where
        pytest.skip(f"outside the workspace: {[c['check'] for c in bad]}")
    out = run_bench(BenchSpec(name="family", pulses=30000, settle_pulses=None, start_k=0, profile_path=str(path),
                              rpm=rpm))
    plan, image, machine, _ = setup(None, str(path), rpm)
    tf = torque_figures(out.trace, image, machine, plan)
    assert out.state == "RUNNING" and not out.faults
    assert tf["clamp_pulses"] == 0, tf
    assert tf["peak_torque_nm"] <= tf["plan_peak_torque_nm"] + 0.5 * machine.servo.rated_torque_nm, tf
    errors = [d["max_abs_error_counts"] for d in out.dwell]
    assert len(errors) >= 2
    if (dwell, depth, rpm) in DWELL_MISSES and max(errors) > 1:
        pytest.xfail(f"dwell max |e| {max(errors)} counts at {rpm:g} r/min (target 1)")
    assert max(errors) <= 1, errors
