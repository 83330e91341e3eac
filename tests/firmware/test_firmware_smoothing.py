"""Gain schedule, smoothing and the amplifier-lag lead (firmware/config.py, firmware/isr.py)."""

from __future__ import annotations

import math

import pytest
import yaml

from core.schema import ConfigError
from firmware.config import DEFAULT_CONTROLLER, build_params, load_controller
from firmware.fixed import Q16 as _Q16

Q16 = 1 << _Q16
from firmware.isr import LEAD_HALF_SPAN, lead_table
from firmware.table_image import TableImage

RAW = yaml.safe_load(DEFAULT_CONTROLLER.read_text())


def params(rpm, raw=RAW):
    return build_params(load_controller(DEFAULT_CONTROLLER, data=raw), source="c.yaml", rpm=rpm)


def test_schedule_is_the_paper_per_tick_gains_at_20_rpm():
    p = params(20.0)
    seg = RAW["pid"]["segments"]
    assert [(g.kp, g.ki, g.kd) for g in p.segments] == [
        (round(s["kp"] * Q16), round(s["ki"] * Q16), round(s["kd"] * Q16)) for s in seg]


def test_schedule_keeps_the_loop_in_time_units():
    p20, p30, p10 = params(20.0), params(30.0), params(10.0)
    for a, b, c in zip(p20.segments, p30.segments, p10.segments):
        assert a.kp == b.kp == c.kp                       # on the increment of e: rate free
        assert abs(b.ki - a.ki * 20 / 30) <= 1 and abs(c.ki - a.ki * 2) <= 1      # per tick x T
        assert abs(b.kd - a.kd * 30 / 20) <= 1 and abs(c.kd - a.kd / 2) <= 1      # per tick / T
    assert abs(p30.du_limit - p20.du_limit * 2 / 3) <= 1
    # the rates in counts/s are the same per second
    assert abs(p30.engage_bleed * 30 - p20.engage_bleed * 20) <= 30
    t = 60.0 / (30 * 10000)
    assert p30.corr_filter == round((1 - math.exp(-t / 1.5e-3)) * Q16)
    assert p30.ff_lead == round(RAW["pid"]["smoothing"]["amplifier_lag_ms"] * 1e-3 / t * Q16)


def test_without_the_sections_the_values_are_the_configured_ones():
    raw = yaml.safe_load(DEFAULT_CONTROLLER.read_text())
    del raw["pid"]["schedule"], raw["pid"]["smoothing"], raw["slider"]["stop_decel_cu_per_s2"], raw["slider"]["catch_up"]
    a, b = params(10.0, raw), params(30.0, raw)
    assert a.segments == b.segments and a.du_limit == b.du_limit
    assert (a.engage_bleed, a.fade_limit, a.corr_filter, a.ff_lead, a.catch_accel, a.catch_speed) == (0,) * 6


def test_smoothing_needs_the_schedule():
    raw = yaml.safe_load(DEFAULT_CONTROLLER.read_text())
    del raw["pid"]["schedule"]
    with pytest.raises(ConfigError, match="pid.smoothing"):
        params(20.0, raw)
    del raw["pid"]["smoothing"]
    with pytest.raises(ConfigError, match="slider.catch_up"):
        params(20.0, raw)


def test_lead_table():
    uc = tuple(1000 * k for k in range(100))             # a ramp of 1000 cu per tick (cyclic jump at the end)
    assert lead_table(uc, 0) == uc
    led = lead_table(uc, 3 * Q16)                        # lead 3 ticks
    m = LEAD_HALF_SPAN
    assert all(led[k] == uc[k] + 3000 for k in range(m, 100 - m))


def test_image_refuses_another_speed(tmp_path):
    from firmware.cli import load_image
    from rig.bench import setup

    plan, image, machine, _ = setup()
    path = tmp_path / "a.img"
    image.write(path)
    assert load_image(str(path), machine, 20.0)[1] is None
    img, err = load_image(str(path), machine, 30.0)
    assert img is None and "planned for 20 r/min" in err
    assert TableImage.load(path).speed_mismatch(20.0) is None
