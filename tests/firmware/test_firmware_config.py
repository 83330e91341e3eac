"""config/controller.yaml: the shipped file loads; bad values fail naming
file, key path and allowed range; conversion to Q formats."""

import copy

import pytest
import yaml

from firmware.config import (CONTROLLER_SCHEMA, DEFAULT_CONTROLLER, MODES, build_params, check_against_image,
                             load_controller, to_q)
from core.schema import ConfigError

RAW = yaml.safe_load(DEFAULT_CONTROLLER.read_text())


def load(mutate):
    d = copy.deepcopy(RAW)
    mutate(d)
    return build_params(load_controller(DEFAULT_CONTROLLER, data=d), source=str(DEFAULT_CONTROLLER))


def test_shipped_file_has_the_papers_defaults():
    p = build_params(load_controller())
    assert p.mode == MODES["piecewise"] and p.output_shift == 5
    assert [(s.from_count, s.kp, s.ki, s.kd) for s in p.segments] == [
        (0, 2 << 16, 1 << 16, 1 << 15), (6300, 3 << 16, 1 << 15, 1 << 15)]
    assert p.u_limit == 100 * 32 << 16 and p.du_limit == 32 << 16
    assert p.status_period_us == 10_000 and p.timing_period_us == 100_000 and p.heartbeat_period_us == 100_000


@pytest.mark.parametrize("mutate,key,text", [
    (lambda d: d.update(mode="pi"), "mode", "allowed: open_loop, p, pd, pid, piecewise"),
    (lambda d: d["pid"].update(output_shift=13), "pid.output_shift", "allowed integer 0 .. 12"),
    (lambda d: d["pid"]["fixed"].update(kp=-1), "pid.fixed.kp", "allowed number 0 .. 1000"),
    (lambda d: d["pid"]["segments"][1].update(from_count=0), "pid.segments[1].from_count", "does not increase"),
    (lambda d: d["pid"]["segments"][0].update(from_count=5), "pid.segments[0].from_count", "must be 0"),
    (lambda d: d["pid"].update(output_limit_counts=2000), "pid.output_limit_counts", "allowed <= 1023 counts"),
    (lambda d: d["supervisor"]["e2e"].update(window=32), "supervisor.e2e.window", "allowed integer 1 .. 31"),
    (lambda d: d["supervisor"]["e2e"].update(max_errors=31), "supervisor.e2e.max_errors", "must be below window"),
    (lambda d: d["node"].update(status_period_ms=0), "node.status_period_ms", "allowed integer 1 .. 10000 ms"),
    (lambda d: d.update(extra=1), "extra", "unknown key"),
    (lambda d: d["slider"].pop("rate_limit_cu_per_tick"), "slider.rate_limit_cu_per_tick", "missing required key"),
])
def test_bad_values_name_file_key_and_range(mutate, key, text):
    with pytest.raises(ConfigError) as ei:
        load(mutate)
    msg = str(ei.value)
    assert msg.startswith(str(DEFAULT_CONTROLLER)) and f": {key}:" in msg and text in msg, msg


def test_segment_beyond_the_image_is_a_config_error():
    p = load(lambda d: d["pid"]["segments"][1].update(from_count=12000))
    with pytest.raises(ConfigError, match=r"pid\.segments\[1\]\.from_count: 12000 is out of range \(allowed integer 0 \.\. 9999"):
        check_against_image(p, 10000)


def test_to_q_rounds_half_away_and_refuses_overflow():
    assert to_q(0.5, 0) == 1 and to_q(-0.5, 0) == -1 and to_q(2.0, 16) == 131072
    assert to_q(1 / 3, 16) == 21845
    with pytest.raises(ConfigError, match="does not fit Q16"):
        to_q(40000.0, 16, file="f.yaml", key="pid.fixed.kp")


@pytest.mark.parametrize("rpm", [1.0, 20.0, 120.0])
def test_the_largest_stop_deceleration_the_schema_takes_fits_at_every_speed(rpm):
    """slider.stop_decel_cu_per_s2 becomes Q16 cu per tick^2 at the run's speed:
    whatever the schema accepts must fit int32, at the slowest tick too."""
    data = yaml.safe_load(DEFAULT_CONTROLLER.read_text())
    hi = CONTROLLER_SCHEMA.fields["slider"].fields["stop_decel_cu_per_s2"].hi
    data["slider"]["stop_decel_cu_per_s2"] = hi
    p = build_params(load_controller(DEFAULT_CONTROLLER, data=data), rpm=rpm)
    assert 0 < p.stop_decel <= 2**31 - 1
