"""Crank drive: the induction motor's slip, the flywheel and the load the linkage reflects."""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from plant.crank_drive import CrankDrive, CrankDriveParams
from plant.press import PlantParams, PressPlant
from core.config import load_machine, load_profile

N = 10000


@pytest.fixture(scope="module")
def machine():
    return load_machine()


def test_drive_figures_from_the_machine_file(machine):
    p = CrankDriveParams.from_machine(machine)
    assert p.inertia_kgm2 == pytest.approx(2100, rel=0.01)          # docs/press-model.md: ~2100 kg m^2
    assert p.ratio == 72.0
    assert p.rated_torque_motor_nm == pytest.approx(4000 / (1440 * 2 * math.pi / 60))
    # rated slip 60 r/min at the motor: rated torque at the crank costs 4 % of speed
    drop = p.efficiency * p.ratio * p.rated_torque_motor_nm / p.damping_nms
    assert drop / (20 * 2 * math.pi / 60) == pytest.approx(0.04, rel=0.05)
    assert 0.05 < p.time_constant_s < 0.2


def test_speed_drop_under_a_load_step_is_the_closed_form(machine):
    p = CrankDriveParams.from_machine(machine)
    w0 = 20 * 2 * math.pi / 60
    drive = CrankDrive(p, w0)
    load, dtheta = 1500.0, 2 * math.pi / N
    t, ts, ws = 0.0, [], []
    while t < 0.3:
        t += drive.advance_angle(dtheta, load)
        ts.append(t)
        ws.append(drive.omega)
    ts, ws = np.array(ts), np.array(ws)
    expected = w0 - load / p.damping_nms * (1 - np.exp(-ts / p.time_constant_s))
    assert np.abs(ws - expected).max() < 1e-12
    for _ in range(3 * N):                    # and it recovers when the load goes
        drive.advance_angle(dtheta, 0.0)
    assert drive.omega == pytest.approx(w0, abs=1e-9)


def _cycle(params, uc, cycles=2):
    plant = PressPlant(params)
    rd = plant.reading
    t, w, tl, f = [], [], [], []
    for i in range(cycles * N):
        rd = plant.step_pulse(uc[rd.crank_count], True, False)
        if i >= (cycles - 1) * N:
            t.append(plant.t)
            w.append(plant.crank.omega)
            tl.append(plant.crank.load_torque_nm)
            f.append(plant.forming_force_n)
    return np.array(t), np.array(w), np.array(tl), np.array(f), plant


def test_flywheel_speed_under_a_forming_stroke_matches_the_linear_drive_model(machine):
    from planner.plan import plan
    _, uc, _ = plan(machine, load_profile()).table_arrays()
    uc = [int(v) for v in uc]
    k0 = (machine.simulation.start_crank_pulse - machine.crank_encoder.index_offset_pulses) % N
    base = PlantParams.from_machine(machine, slider_mm=uc[k0] * 10 / 131072)
    t, w, tl, f, plant = _cycle(base, uc)
    no_load = replace(base, workpiece=replace(base.workpiece, peak_force_n=0.0))
    t0, w0, tl0, _, _ = _cycle(no_load, uc)
    assert f.max() > 20e3
    # The forming force's share of the crank load, and the drive's linear
    # response to it: J dw/dt = -B dw - dT (scipy's lsim, an independent
    # solution of the same first-order model on the pulse times).
    p = plant.params.crank
    dT = tl - np.interp(t, t0, tl0)        # dT[i] acted over (t[i-1], t[i]]
    dw_sim = w - np.interp(t, t0, w0)
    grid = np.arange(t[0], t[-1], 1e-4)
    u = dT[np.minimum(np.searchsorted(t, grid, side="right"), len(t) - 1)]
    sys1 = signal.lti([-1.0 / p.inertia_kgm2], [1.0, p.damping_nms / p.inertia_kgm2])
    _, dw_model, _ = signal.lsim(sys1, u, grid - grid[0], interp=False)
    dw_model = np.interp(t, grid, dw_model)
    scale = np.abs(dw_model).max()
    assert scale > 1e-4                                    # the forming stroke is felt at the crank
    assert np.abs(dw_sim - dw_model).max() < 0.02 * scale
    drop = -dw_sim.min() / w0.mean() * 100
    rise = dw_sim.max() / w0.mean() * 100
    # Before BDC (the crank drives the punch into the blank) the speed
    # drops; in the dwell the servo, pushing the slider against the
    # forming force, drives the crank through the linkage and it speeds up.
    # The hybrid linkage puts the blank's force on the crank only through
    # dy/dtheta1, which passes through zero at the natural BDC (166 deg):
    # before it the crank drives the punch into the blank and slows a little;
    # through the dwell (dy/dtheta1 > 0) the servo, pushing the slider
    # against ~0.3 F, drives the crank through the linkage and it speeds up.
    assert drop > 0.0 and rise > 0.0 and np.argmin(dw_sim) < np.argmax(dw_sim)
    assert drop < 0.1 and rise < 1.0
    bound = np.abs(dT[1:] * np.diff(t)).sum() / p.inertia_kgm2       # no recovery at all
    assert max(-dw_sim.min(), dw_sim.max()) <= bound


def test_a_conventional_forming_stroke_drops_the_flywheel_a_few_percent(machine):
    """The drive alone under a full-tonnage stroke the crank works itself
    (slider held, 245 kN rising over the last 6 mm before the natural BDC):
    for a torque pulse T of duration D the speed deficit at its end lies
    between e^(-D/tau) and 1 times int(T dt) / J (first-order drive), and the
    maximum deficit below int(T dt) / J."""
    from plant.mechanism import nominal_mechanism
    mech = nominal_mechanism(machine)
    p = CrankDriveParams.from_machine(machine)
    w_idle = 20 * 2 * math.pi / 60
    drive = CrankDrive(p, w_idle)
    s = machine.linkage.slider_ref_s_mm
    p_bdc = round(166.0 / 360 * N)
    y_bdc = mech.forward(math.radians(166.0), s)
    dtheta = 2 * math.pi / N
    t, impulse, worst, t_start, t_end = 0.0, 0.0, 0.0, None, None
    for pulse in range(0, N):
        th = pulse * dtheta
        y = mech.forward(th, s)
        pen = y_bdc + 6.0 - y
        torque = 0.0
        if 0.0 < pen and pulse <= p_bdc:
            jt, _ = mech.jacobian(th, s)
            torque = -245e3 * pen / 6.0 * jt * 1e-3                # resisting: jt < 0 before BDC
            t_start = t if t_start is None else t_start
        dt = drive.advance_angle(dtheta, torque)
        t += dt
        impulse += torque * dt
        if torque > 0.0:
            t_end = t
        worst = max(worst, w_idle - drive.omega)
        if t_end is not None and torque == 0.0 and pulse == p_bdc + 1:
            at_end = w_idle - drive.omega
    D = t_end - t_start
    upper = impulse / p.inertia_kgm2
    assert math.exp(-D / p.time_constant_s) * upper <= at_end <= upper
    assert worst <= upper
    assert 1.0 < worst / w_idle * 100 < 10.0                          # a few percent
