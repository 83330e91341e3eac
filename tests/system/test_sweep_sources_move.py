"""Every parameter source of a sweep file moves the case's outputs: one press
cycle on the bench per source (the values of tests/rig/test_sweep_sources.py),
each against the nominal case with the same seeds.

A fault plan here acts in the first cycle's dwell: the shipped smoke plan's
rule at the plant's 6,200th sensor frame instead of the 16,200th, on the
frames the plant sends (tx) or the firmware receives (rx)."""

from __future__ import annotations

import pytest
import yaml

from core.schema import read_yaml
from rig.sweep.case import MEASURED, run_case
from tests.rig.test_sweep_sources import NOMINAL, PLAN, SOURCES, one_case

pytestmark = [pytest.mark.timeout(1500)]

#: the outputs compared (every output a sweep file can ask for)
RESULTS = ("dwell_max_per_cycle", "truth_max_per_cycle", "peak_torque_nm", "torque_clamp_ms", "flywheel_drop_pct",
           "faults_latched", "state", "amp_fault", "crank_stopped", "invariant_ok", "within")


def _outputs(row: dict) -> dict:
    assert row["status"] == "ok", row["error"]
    return {k: row[k] for k in RESULTS if k not in MEASURED}


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    return _outputs(run_case(one_case(tmp_path_factory.mktemp("nominal"), *NOMINAL)))


@pytest.fixture(scope="module")
def first_cycle_plans(tmp_path_factory):
    d = tmp_path_factory.mktemp("plans")
    out = {}
    for node, direction in (("plant", "tx"), ("firmware", "rx")):
        raw = read_yaml(PLAN)
        assert raw["rules"][0]["start"] == 16200 and raw["rules"][0]["direction"] == "tx"
        raw["rules"][0].update(start=6200, direction=direction)
        out[node] = d / f"encoder_loss_cycle1_{direction}.yaml"
        out[node].write_text(yaml.safe_dump(raw))
    return out


@pytest.mark.parametrize("source,key,value", [s[:3] for s in SOURCES], ids=[s[0] for s in SOURCES])
def test_every_source_moves_the_outputs(tmp_path, nominal, first_cycle_plans, source, key, value):
    if key == "faults":
        node = "plant" if "plant" in value else "firmware"
        value = value.replace(str(PLAN), str(first_cycle_plans[node]))
    got = _outputs(run_case(one_case(tmp_path, key, value)))
    moved = {k: (nominal[k], got[k]) for k in RESULTS if got[k] != nominal[k]}
    assert moved, f"{source}: {key}={value} gave the nominal outputs {got}"
    if key == "faults":     # the read head's loss is detected and latched
        assert "sensor_plausibility" in got["faults_latched"] and got["state"] == "FAULT", got
