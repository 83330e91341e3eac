"""Configuration loading: every bad value fails with file, key path and allowed range."""

import copy

import pytest
import yaml
from hypothesis import given, settings, strategies as st

from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine, load_profile
from core.schema import ConfigError
from tests.helpers import examples

MACHINE = yaml.safe_load(open(DEFAULT_MACHINE))
PROFILE = yaml.safe_load(open(DEFAULT_PROFILE))


def machine_with(path, value):
    d = copy.deepcopy(MACHINE)
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


def test_defaults_load():
    m = load_machine()
    assert m.crank_encoder.pulses_per_rev == 10000
    assert m.linear_encoder.mm_per_count == 0.02
    p = load_profile()
    assert len(p.via_points) == 8 and p.segments == 250


@pytest.mark.parametrize(
    "path,value,pattern",
    [
        (("servo", "max_torque_nm"), 5000.0, r"servo\.max_torque_nm: 5000\.0 is out of range \(allowed number 0\.1 \.\. 3000 N\*m\)"),
        (("servo", "max_torque_nm"), "fifty", r"servo\.max_torque_nm: expected a number"),
        (("ballscrew", "lead_mm"), KeyError, r"ballscrew\.lead_mm: missing required key"),
        (("linkage", "crank_radius"), 40.0, r"linkage\.crank_radius: unknown key"),
        (("crank_encoder", "pulses_per_rev"), 10000.5, r"crank_encoder\.pulses_per_rev: expected an integer"),
        (("crank_encoder", "index_offset_pulses"), 10000, r"crank_encoder\.index_offset_pulses: 10000 is out of range \(allowed integer 0 \.\. 9999"),
        (("servo", "max_speed_rpm"), 1000.0, r"servo\.max_speed_rpm: 1000\.0 is below rated_speed_rpm"),
        (("servo_command", "slider_max_mm"), -10.0, r"servo_command\.slider_max_mm: -10\.0 must be greater"),
        (("crank_drive", "motor_rated_speed_rpm"), 1600.0, r"synchronous speed 1500"),
    ],
)
def test_machine_errors_name_file_key_and_range(path, value, pattern):
    with pytest.raises(ConfigError, match=pattern) as exc:
        load_machine(DEFAULT_MACHINE, data=machine_with(path, value))
    assert str(exc.value).startswith(str(DEFAULT_MACHINE))


def test_profile_angles_must_increase():
    d = copy.deepcopy(PROFILE)
    d["via_points"][2]["angle_deg"] = 100.0
    with pytest.raises(ConfigError, match=r"via_points\[2\]\.angle_deg: 100\.0 does not increase"):
        load_profile(DEFAULT_PROFILE, data=d)


def test_profile_point_cannot_take_velocity_and_acceleration():
    d = copy.deepcopy(PROFILE)
    d["via_points"][3]["acceleration_mm_s2"] = 0.0
    with pytest.raises(ConfigError, match=r"via_points\[3\]: a cubic section end takes a velocity"):
        load_profile(DEFAULT_PROFILE, data=d)


def test_yaml_errors_and_missing_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("servo: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml:2: not valid YAML \(column 1\): (did not find )?expected ',' or ']'"):
        load_machine(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_machine(tmp_path / "none.yaml")


def test_a_file_that_is_not_utf8_or_holds_a_control_character_is_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"servo:\n  gain: 1\xff2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not UTF-8 text: byte 0xff at offset 16") as e:
        load_machine(bad)
    assert "\n" not in str(e.value)
    bad.write_bytes(b"servo:\n  gain: 1\x142\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml:2: not valid YAML \(column 10\): character #x0014") as e:
        load_machine(bad)
    assert "\n" not in str(e.value)


def test_yaml12_floats_are_numbers(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(open(DEFAULT_PROFILE).read().replace("max_jerk_rad_s3: 40000.0", "max_jerk_rad_s3: 4.0e4"))
    assert load_profile(f).servo_limits.max_jerk_rad_s3 == 40000.0


NUMERIC_LEAVES = [
    (section, key)
    for section, body in MACHINE.items()
    for key, v in body.items()
    if isinstance(v, (int, float)) and not isinstance(v, bool) and "seed" not in key  # any integer seeds
]


@settings(max_examples=examples(150), deadline=None)
@given(
    leaf=st.sampled_from(NUMERIC_LEAVES),
    bad=st.one_of(st.just(1e12), st.just(-1e12), st.just(float("nan")), st.text(max_size=5), st.none(),
                  st.lists(st.integers(), max_size=2)),
)
def test_any_wild_machine_value_is_rejected_with_its_key(leaf, bad):
    with pytest.raises(ConfigError) as exc:
        load_machine(DEFAULT_MACHINE, data=machine_with(leaf, bad))
    assert f"{leaf[0]}.{leaf[1]}" in str(exc.value)


def test_a_config_error_is_one_line_whatever_value_it_quotes():
    """A value read from a file can hold line breaks or control characters
    (the fuzzer's plan: a signal name 'SensorFrame.Crank' + ten newlines +
    'Count'); the error stays one line and shows them escaped."""
    e = ConfigError("plan.yaml", "rules[0].copy.X", "SensorFrame.Crank\n\n\rCount\x07 is not a signal", 15)
    assert str(e) == "plan.yaml:15: rules[0].copy.X: SensorFrame.Crank\\n\\n\\rCount\\x07 is not a signal"
    assert ConfigError("f.yaml", "k", "caf\u00e9 \u00fc").detail == "caf\u00e9 \u00fc"   # printable text unchanged
