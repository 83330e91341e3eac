"""config/bus.yaml: the shipped file loads; bad values name the file, key and allowed range."""

from __future__ import annotations

import copy

import pytest

from bus.config import DEFAULT_BUS_CONFIG, load_bus_config
from core.schema import ConfigError, read_yaml

RAW = read_yaml(DEFAULT_BUS_CONFIG)


def test_shipped_file_loads_and_points_at_the_dbc():
    cfg = load_bus_config()
    assert cfg.dbc.endswith("config/press.dbc")
    assert cfg.hub.port == 29536 and cfg.hub.host == "127.0.0.1"
    assert cfg.busload.control_divider == 1 and cfg.busload.crank_speed_rpm == 20.0


@pytest.mark.parametrize("path,value,message", [
    (("busload", "bitrate"), 2_000_000, r"busload\.bitrate: 2000000 is out of range \(allowed integer 10000 \.\. "),
    (("busload", "control_divider"), 0, r"busload\.control_divider: 0 is out of range"),
    (("busload", "dividers"), [1, 1], r"busload\.dividers: entries must be distinct"),
    (("busload", "jitter_us"), {"ServoCommand": -1}, r"busload\.jitter_us\.ServoCommand: -1 is out of range"),
    (("hub", "port"), 70000, r"hub\.port: 70000 is out of range \(allowed integer 0 .. 65535\)"),
    (("e2e", "m_errors"), 11, r"e2e\.m_errors: 11 must not exceed window 10"),
    (("hub", "colour"), "red", r"hub\.colour: unknown key"),
])
def test_bad_values_are_reported_with_key_and_range(path, value, message):
    data = copy.deepcopy(RAW)
    node = data
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(ConfigError, match=message) as e:
        load_bus_config(DEFAULT_BUS_CONFIG, data=data)
    assert str(DEFAULT_BUS_CONFIG) in str(e.value)
