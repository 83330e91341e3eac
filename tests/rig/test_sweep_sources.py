"""Every parameter source of a sweep file reaches the bench: the case's bench
spec (rig.sweep.case.bench_spec), read back with the loaders the bench itself
uses, differs from the nominal case in exactly the quantity swept.

Sources: the as-built tolerances (link lengths, backlash, frame stiffness,
encoder noise, amplifier gains), the forming load (peak, onset), the crank
speed, the controller's gains, epsilon and gain-switch count, and fault
plans.  tests/system/test_sweep_sources.py runs the same cases and checks that
the outputs move."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from core.config import load_machine, load_profile
from firmware.config import load_params
from plant.press import PlantParams
from rig.sweep.case import bench_spec
from rig.sweep.spec import load_sweep

REPO = Path(__file__).resolve().parents[2]
PLAN = REPO / "config" / "sweeps" / "inject" / "encoder_loss_cycle2.yaml"

# the nominal case: one parameter set to its value in the shipped files
NOMINAL = ("controller.pid.segments[0].kd", 0.5)


def one_case(tmp_path: Path, key: str, value) -> dict:
    """The single case of a one-parameter sweep (same sweep seed: same case seed)."""
    p = tmp_path / "one.yaml"
    p.write_text(f"seed: 3\ncycles: 1\nparameters:\n  {key}: {{values: [{value}]}}\n")
    return load_sweep(p).cases[0]


class Seen:
    """What the bench builds from a case's spec: plant parameters, controller
    parameters, the planned profile's speed, the injectors' rules."""

    def __init__(self, case: dict):
        spec = bench_spec(case)
        self.spec = spec
        self.plant = PlantParams.from_machine(load_machine(spec.machine_path), rpm=spec.rpm)
        self.ctl = load_params(spec.controller_path)
        self.profile = load_profile(spec.profile_path)


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    return Seen(one_case(tmp_path_factory.mktemp("nominal"), *NOMINAL))


NOMINAL_LINKAGE = load_machine().linkage


def _link(s: Seen, name: str) -> float:
    return getattr(s.plant.mechanism.linkage, name)


SOURCES = [
    # (source, key, value, what the bench sees, what it must be)
    ("link length", "machine.as_built.upper_link_mm", 0.08,
     lambda s: _link(s, "upper_link_mm"), NOMINAL_LINKAGE.upper_link_mm + 0.08),
    ("crank radius", "machine.as_built.crank_radius_mm", -0.04,
     lambda s: _link(s, "crank_radius_mm"), NOMINAL_LINKAGE.crank_radius_mm - 0.04),
    ("backlash", "machine.ballscrew.backlash_mm", 0.02, lambda s: s.plant.screw.half_backlash_mm, 0.01),
    ("frame stiffness", "machine.frame.stiffness_kn_per_mm", 300.0,
     lambda s: s.plant.workpiece.frame_stiffness_n_per_mm, 300e3),
    ("encoder noise", "machine.linear_encoder.noise_rms_mm", 0.002, lambda s: s.plant.noise_rms_mm, 0.002),
    ("amplifier position gain", "machine.amplifier.position_gain_rad_s", 50.0, lambda s: s.plant.amplifier.kp, 50.0),
    ("amplifier speed gain", "machine.amplifier.speed_gain_rad_s", 600.0, lambda s: s.plant.amplifier.kv, 600.0),
    ("amplifier speed integral", "machine.amplifier.speed_integral_ms", 30.0, lambda s: s.plant.amplifier.ti, 0.030),
    ("load peak", "load.peak_kn", 60.0, lambda s: s.plant.workpiece.peak_force_n, 60e3),
    ("load onset", "load.onset_mm", -783.5, lambda s: s.plant.workpiece.y_top_mm, -783.5),
    ("crank speed", "rpm", 18, lambda s: (s.plant.idle_rpm, s.profile.crank_speed_rpm, s.spec.rpm),
     (18.0, 18.0, 18.0)),
    ("controller kp", "controller.pid.segments[0].kp", 2.5, lambda s: s.ctl.segments[0].kp, round(2.5 * 65536)),
    ("controller ki", "controller.pid.segments[1].ki", 0.25, lambda s: s.ctl.segments[1].ki, round(0.25 * 65536)),
    ("epsilon", "controller.pid.segments[0].epsilon_counts", 5, lambda s: s.ctl.segments[0].eps, 5),
    ("gain-switch count", "controller.pid.segments[1].from_count", 6000,
     lambda s: s.ctl.segments[1].from_count, 6000),
    ("fault plan (plant)", "faults", "{plant: %s}" % PLAN,
     lambda s: (len(s.spec.plant_rules), len(s.spec.firmware_rules), s.spec.plant_rules[0].start), (1, 0, 16200)),
    ("fault plan (firmware)", "faults", "{firmware: %s}" % PLAN,
     lambda s: (len(s.spec.plant_rules), len(s.spec.firmware_rules)), (0, 1)),
]


@pytest.mark.parametrize("source,key,value,seen,expected", SOURCES, ids=[s[0] for s in SOURCES])
def test_every_source_reaches_the_bench(tmp_path, nominal, source, key, value, seen, expected):
    case = one_case(tmp_path, key, value)
    got = Seen(case)
    have = seen(got)
    if isinstance(expected, tuple):
        assert have == expected, (source, have)
    else:
        assert math.isclose(have, expected, rel_tol=1e-12, abs_tol=1e-12), (source, have, expected)
    # the nominal case has another value there: the source changes the case
    assert seen(nominal) != have if key != "faults" else nominal.spec.plant_rules == nominal.spec.firmware_rules == []
    # the case seed does not depend on the parameter: only the swept quantity differs
    assert got.spec.noise_seed == nominal.spec.noise_seed


def test_nominal_case_is_the_shipped_files(nominal):
    shipped = PlantParams.from_machine(load_machine())
    assert nominal.plant.mechanism.linkage == shipped.mechanism.linkage
    assert nominal.plant.screw == shipped.screw and nominal.plant.amplifier == shipped.amplifier
    assert nominal.spec.plant_rules == [] and nominal.spec.firmware_rules == [] and nominal.spec.rpm is None
    assert nominal.ctl.segments == load_params().segments
