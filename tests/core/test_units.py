"""core/units.py: the derived units against the components that use the same rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from core import units
from firmware import fixed
from plant.sensors import LinearEncoder
from tests.helpers import examples


def test_pulse_period_of_the_default_machine():
    assert units.pulse_period_us(20000, 10000) == 300          # 20 r/min, N = 10000
    assert units.pulse_period_us(60000, 10000) == 100
    assert units.pulse_period_us(7, 10000) == 857142           # floor
    assert units.pulse_period_us(10**9, 10**6) == 1            # at least 1 µs


def test_crank_count_and_angle():
    n = 10000
    assert units.crank_angle_deg(2500, n) == 90.0
    assert units.crank_angle_rad(5000, n) == pytest.approx(math.pi)
    assert units.crank_count(180.0, n) == 5000 and units.crank_count(360.0, n) == n
    assert units.crank_delta(3, 9998, n) == 5 and units.crank_delta(9998, 3, n) == 9995
    assert units.crank_delta(42, 42, n) == 0


def test_slider_units():
    assert units.cu_per_mm(131072, 10.0) == 13107.2
    assert units.mm_to_cu(10.0, 131072, 10.0) == 131072
    assert units.cu_to_mm(131072, 131072, 10.0) == 10.0
    assert units.mm_to_cu(units.cu_to_mm(12345, 131072, 10.0), 131072, 10.0) == 12345


@settings(max_examples=examples(500), deadline=None)
@given(st.floats(-800.0, -600.0, allow_nan=False))
def test_linear_counts_follow_the_plant_encoder(y):
    enc = LinearEncoder(0.02, -705.46, 0.0)
    assert int(units.counts_from_mm(y, -705.46, 0.02)) == enc.count(y)
    c = enc.count(y)
    assert abs(units.mm_from_counts(c, -705.46, 0.02) - y) <= 0.01 + 1e-9


def test_counts_from_mm_takes_arrays():
    y = [-705.46, -705.44, -705.48, -705.455, -705.435]
    got = units.counts_from_mm(np.array(y), -705.46, 0.02)
    assert got.dtype == np.int64 and got.tolist() == [0, 1, -1, 0, 1]
    assert got.tolist() == [units.count_from_mm(v, -705.46, 0.02) for v in y]


@settings(max_examples=examples(2000), deadline=None)
@given(st.integers(-(1 << 40), 1 << 40))
def test_wrap_and_saturation_match_the_fixed_point_module(x):
    assert units.wrap32(x) == fixed.wrap32(x)
    assert units.sat32(x) == fixed.sat32(x) == units.sat(x, units.INT32_MIN, units.INT32_MAX)
    assert units.sat(x, -32768, 32767) == fixed.sat16(x)
    assert units.INT32_MIN == fixed.INT32_MIN and units.INT32_MAX == fixed.INT32_MAX
