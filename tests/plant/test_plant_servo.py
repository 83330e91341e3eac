"""Servo amplifier, motor and ballscrew: torque and speed limits, backlash, watchdog."""

import math
from dataclasses import replace

import numpy as np
import pytest

from plant.amplifier import ENABLED, FAULT_COMMAND_TIMEOUT, QUICK_STOP, Amplifier, AmplifierParams
from plant.ballscrew import ScrewParams, ScrewSlider
from plant.press import PressPlant
from core.config import load_machine


@pytest.fixture(scope="module")
def machine():
    return load_machine()


def test_torque_saturation_limits_the_acceleration(machine):
    plant = PressPlant.from_machine(machine, slider_mm=20.0)
    a, sc = plant.amp, plant.screw
    cu_per_mm = 131072 / 10.0
    # enable at the current position, then ask for a 10 mm jump
    plant.step_pulse(round(20.0 * cu_per_mm - sc.p.half_backlash_mm * cu_per_mm), True, False)
    for _ in range(5):
        plant.step_pulse(plant.last_target_cu, True, False)
    speeds, torques = [], []
    target = round(30.0 * cu_per_mm)
    for _ in range(40):
        plant.step_pulse(target, True, False)
        speeds.append(plant.servo_speed_rad_s)
        torques.append(plant.servo_torque_nm)
    tmax = machine.servo.max_torque_nm
    assert max(torques) <= tmax + 1e-9
    assert max(torques) > 0.999 * tmax                  # it does saturate
    # while saturated the acceleration is (T_max - T_load) / J, with the
    # slider's weight helping (+s is down) and the thread friction against
    t = np.array([plant.params.pulses_per_rev])  # noqa: F841 (documentation)
    w = np.array(speeds)
    dt = 2 * math.pi / 10000 / plant.crank.omega
    acc = np.diff(w) / dt
    sat = np.array(torques[1:]) > 0.999 * tmax
    P = plant.params
    fs = P.frame.slider_weight_n - P.frame.ram_weight_n * plant.dy_ds
    load = -fs * P.screw.r_m + (1 - P.screw.efficiency) * abs(fs) * P.screw.r_m
    bound = (tmax - load) / P.screw.contact_inertia
    assert acc[sat].max() <= bound * 1.001
    assert acc[sat].max() > bound * 0.98                  # and it is the torque that limits it
    # the commanded speed limit holds
    for _ in range(300):
        plant.step_pulse(target, True, False)
    assert max(abs(plant.servo_speed_rad_s), max(map(abs, speeds))) <= P.amplifier.max_speed * 1.01


def _screw(machine, backlash_mm):
    p = ScrewParams.from_machine(machine)
    p = type(p)(**{**p.__dict__, "half_backlash_mm": backlash_mm / 2})
    return ScrewSlider(p, 30.0, 1e-4, side=1)


def test_backlash_is_a_dead_band_on_reversal(machine):
    """Drive the screw up and down slowly with no external force (weightless
    slider): on each reversal the slider stands still while the screw crosses
    the play, then follows with the offset of the other flank."""
    b = 0.008
    sc = _screw(machine, b)
    r_mm = sc.p.r_mm
    h = 1e-4
    ap = AmplifierParams.from_machine(machine, sc.p.contact_inertia)
    amp = Amplifier(ap)
    amp.post(0.0, round(sc.x / ap.rad_per_cu), True, False)
    xs, ss = [], []
    # triangle wave of the motor target: +-0.05 mm of screw travel, 0.2 s period
    n = 4000
    for i in range(n):
        t = i * h
        phase = (t % 0.2) / 0.2
        tri = 4 * phase - 1 if phase < 0.5 else 3 - 4 * phase
        if i % 3 == 0:
            amp.post(t, round((30.0 + 0.05 * tri) / r_mm / ap.rad_per_cu), True, False)
        u = amp.sample(t, sc.x, sc.w)
        sc.step(u, 0.0, False)
        xs.append(sc.x * r_mm)
        ss.append(sc.s)
    xs, ss = np.array(xs), np.array(ss)
    gap = ss - xs
    assert gap.max() <= b / 2 + 1e-12 and gap.min() >= -b / 2 - 1e-12
    assert gap.max() > b / 2 - 1e-9 and gap.min() < -b / 2 + 1e-9     # both flanks used
    # during a crossing the slider stands still while the screw moves by the play
    crossing = (gap > -b / 2 + 1e-7) & (gap < b / 2 - 1e-7)
    runs = np.flatnonzero(np.diff(crossing.astype(int)) == 1)
    assert len(runs) >= 2
    for start in runs[1:3]:
        end = start + 1 + np.argmax(~crossing[start + 1:])
        assert abs(xs[end] - xs[start]) == pytest.approx(b, rel=0.05)
        assert abs(ss[end] - ss[start]) < 0.05 * b
    # the slider's peak-to-peak travel is the screw's less the play
    assert (ss.max() - ss.min()) == pytest.approx(xs.max() - xs.min() - b, abs=0.002)


def test_no_backlash_means_rigid_screw(machine):
    sc = _screw(machine, 0.0)
    for _ in range(100):
        sc.step(5.0, -3000.0, False)
    assert sc.s == pytest.approx(sc.x * sc.p.r_mm, abs=1e-12) and sc.side == 1


def test_gravity_holds_the_slider_on_the_lower_flank_until_the_forming_force_reverses_it(machine):
    sc = _screw(machine, 0.008)
    for _ in range(50):                     # weight pulls down (+s): stays on +b/2
        sc.step(-1.0, 2000.0, False)
    assert sc.side == 1 and sc.gap_mm == pytest.approx(0.004)
    for _ in range(2000):                   # the punch force pushes the slider up (-s)
        sc.step(0.0, -5000.0, False)
    assert sc.side == -1 and sc.gap_mm == pytest.approx(-0.004)


def test_quick_stop_on_command_timeout(machine):
    plant = PressPlant.from_machine(machine, slider_mm=25.0)
    # the amplifier alone: its alarm would stop the crank (tests/plant/test_plant_clutch_brake.py)
    plant.clutch.p = replace(plant.clutch.p, stop_on_amplifier_alarm=False)
    target = round(25.0 * 13107.2)
    for _ in range(10):
        plant.step_pulse(target + 5000, True, False)
    assert plant.amp.mode == ENABLED
    timeout = machine.amplifier.command_timeout_ms * 1e-3
    t_last = plant.t
    while plant.t - t_last < timeout * 0.9:
        plant.step_pulse(None)
    assert plant.amp.mode == ENABLED
    while plant.t - t_last < timeout * 1.1 + 0.0005:
        plant.step_pulse(None)
    assert plant.amp.mode == QUICK_STOP and plant.amp.fault == FAULT_COMMAND_TIMEOUT
    for _ in range(1000):
        plant.step_pulse(None)
    assert abs(plant.servo_speed_rad_s) < 0.5          # stopped and holding
    # a command with Enable = 0 clears it, then Enable again
    plant.step_pulse(target, False, False)
    plant.step_pulse(target, False, False)
    assert plant.amp.fault == 0
    plant.step_pulse(target, True, False)
    plant.step_pulse(target, True, False)
    assert plant.amp.mode == ENABLED
