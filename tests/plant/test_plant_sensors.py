"""Sensors at their hardware resolutions: crank encoder pulses, index, linear-encoder quantisation."""

import math

import numpy as np
import pytest

from plant.crank_drive import CrankDrive, CrankDriveParams
from plant.press import PressPlant
from plant.sensors import CrankEncoder, LinearEncoder
from core.config import load_machine


@pytest.fixture(scope="module")
def machine():
    return load_machine()


def test_crank_count_and_index_rule():
    enc = CrankEncoder(10000, 8700, start_pulse=8700)
    assert enc.count(8700) == 0 and enc.count(8699) == 9999 and enc.count(18700) == 0
    assert enc.count(0) == 1300                      # TDC is count 10000 - 8700
    # the start pulse on the index counts as the first index pulse seen
    assert enc.revs(8700) == 1 and enc.revs(18699) == 1 and enc.revs(18700) == 2
    before = CrankEncoder(10000, 8700, start_pulse=100)
    assert before.revs(100) == 0 and before.revs(8699) == 0 and before.revs(8700) == 1


def test_plant_counts_exactly_10000_per_revolution(machine):
    plant = PressPlant.from_machine(machine, rpm=60.0)     # servo disabled, brake on: the crank alone
    counts, revs, index_frames = [], [], 0
    rd = plant.reading
    assert (rd.crank_count, rd.rev_counter, rd.index_seen) == (0, 1, 1)
    for _ in range(3 * 10000):
        rd = plant.step_pulse(None)
        counts.append(rd.crank_count)
        revs.append(rd.rev_counter)
    counts = np.array(counts)
    assert np.all(np.diff(counts) % 10000 == 1)            # +1 per pulse, wrapping at 10000
    assert np.count_nonzero(counts == 0) == 3               # one index per revolution
    assert revs[-1] == 4 and plant.pulse == 8700 + 30000
    assert np.all(np.diff(np.flatnonzero(counts == 0)) == 10000)


def test_pulse_grid_does_not_drift_over_many_revolutions(machine):
    # The crank's angle lives on the integer pulse grid; the time between
    # pulses comes from the drive's exact solution.  With a constant load
    # the speed settles and every revolution takes the same time: after
    # 100 revolutions (a million pulses) the accumulated time equals
    # 100 periods at the equilibrium speed to well under a pulse.
    p = CrankDriveParams.from_machine(machine)
    drive = CrankDrive(p, 20.0 * 2 * math.pi / 60.0)
    load = 300.0
    dtheta = 2 * math.pi / 10000
    for _ in range(20000):                          # settle (2 revolutions, ~30 time constants)
        drive.advance_angle(dtheta, load)
    w_eq = drive.equilibrium(load)
    t = 0.0
    for _ in range(100 * 10000):
        t += drive.advance_angle(dtheta, load)
    expected = 100 * 2 * math.pi / w_eq
    assert abs(t - expected) < 1e-7                 # a pulse lasts ~3e-4 s
    assert abs(drive.omega - w_eq) < 1e-12


def test_linear_encoder_rounds_half_up_relative_to_zero():
    enc = LinearEncoder(0.02, -705.46)
    assert enc.count(-705.46) == 0
    assert enc.count(-784.0) == -3927                           # the dwell: a count centre
    assert enc.count(-784.0 + 0.0099) == -3927
    assert enc.count(-784.0 - 0.0099) == -3927
    assert enc.count(-705.46 + 0.01 + 1e-9) == 1                # half a count up: next count
    assert enc.count(-705.46 + 0.0099) == 0
    assert enc.count(-705.46 - 0.0101) == -1
    # one count per 0.02 mm over the stroke
    y = np.linspace(-790.0, -700.0, 9001)
    c = np.array([enc.count(v) for v in y])
    assert set(np.diff(c)) <= {0, 1}
    assert c[-1] - c[0] == round(90.0 / 0.02)


def test_linear_encoder_noise_is_seeded():
    a = LinearEncoder(0.02, 0.0, noise_rms_mm=0.005, seed=7)
    b = LinearEncoder(0.02, 0.0, noise_rms_mm=0.005, seed=7)
    c = LinearEncoder(0.02, 0.0, noise_rms_mm=0.005, seed=8)
    ys = np.full(10000, 0.0099)                 # just below a boundary: noise flips some readings
    ra = [a.count(y) for y in ys]
    assert ra == [b.count(y) for y in ys]
    assert ra != [c.count(y) for y in ys]
    frac = np.mean(np.array(ra) == 1)
    assert 0.4 < frac < 0.6                     # 0.1 um below the boundary with 5 um rms noise
    quiet = LinearEncoder(0.02, 0.0)
    assert all(quiet.count(y) == 0 for y in ys)
