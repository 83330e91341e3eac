"""The longest in-process fault scenarios (tests/rig/test_faults_scenarios.py's LONG), in the slow tier."""

import pytest

from rig.fault_scenarios import BY_NAME
from tests.rig.test_faults_scenarios import LONG, check_scenario


@pytest.mark.parametrize("name", LONG)
def test_long_scenario_meets_its_checks(name):
    check_scenario(BY_NAME[name].fn(1))
