"""The whole plant: determinism, the fast path, and the feed-forward acceptance figures.

Acceptance: with the planned feed-forward an ideal plant keeps the
punch on the reference within quantisation; with the default plant the
open-loop feed-forward alone shows a measurable deviation at the rear of the
dwell.  The feed-forward is the planner's (planner.plan: u_c(k) and r(k) per
crank count), sent as the firmware sends it in open loop: the command that
answers pulse k carries u_c(k).
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from plant.mechanism import as_built_mechanism, forward_jacobian_scalar, nominal_mechanism
from plant.press import PlantParams, PressPlant
from core.config import load_machine, load_profile

N = 10000


@pytest.fixture(scope="module")
def machine():
    return load_machine()


@pytest.fixture(scope="module")
def tables(machine):
    from planner.plan import plan
    p = plan(machine, load_profile())
    r, uc, _ = p.table_arrays()
    return p, [int(v) for v in r], [int(v) for v in uc]


def run_open_loop(params, uc, cycles=2, look_ahead=0):
    """Feed-forward only; returns per-pulse arrays of the last cycle, by pulse after TDC."""
    plant = PressPlant(params)
    rd = plant.reading
    rows = []
    for i in range(cycles * N):
        k = rd.crank_count
        if i >= (cycles - 1) * N:
            rows.append((plant.pulse % N, k, plant.punch_y, rd.linear_count, plant.forming_force_n,
                         plant.crank_speed_rpm))
        rd = plant.step_pulse(uc[(k + look_ahead) % N], True, False)
    a = np.array(rows)
    return a[np.argsort(a[:, 0])]


def start_slider(machine, uc):
    k0 = (machine.simulation.start_crank_pulse - machine.crank_encoder.index_offset_pulses) % N
    return uc[k0] * machine.ballscrew.lead_mm / machine.servo_command.units_per_motor_rev


def dwell_segments(a):
    deg = a[:, 0] * 360.0 / N
    return {"front": (deg >= 172.8) & (deg < 180.0), "rear": (deg >= 180.0) & (deg <= 187.2)}


def test_scalar_kernel_matches_the_vectorised_kinematics(machine):
    mech = as_built_mechanism(machine)
    th = np.radians(np.linspace(0, 360, 721))
    s = np.linspace(-5, 62, 721)
    y = mech.forward(th, s)
    jt, js = mech.jacobian(th, s)
    got = np.array([forward_jacobian_scalar(mech, float(a), float(b)) for a, b in zip(th, s)])
    assert np.abs(got[:, 0] - y).max() < 1e-10
    assert np.abs(got[:, 1] - jt).max() < 1e-9
    assert np.abs(got[:, 2] - js).max() < 1e-12


def test_fast_path_equals_the_reference_path_bit_for_bit(machine, tables):
    _, _, uc = tables
    # start before the working window so the run covers forming, flow,
    # unloading and the backlash crossing; a quick stop and a re-enable at the end
    p0 = 158 * N // 360
    k0 = (p0 - machine.crank_encoder.index_offset_pulses) % N
    params = PlantParams.from_machine(machine, start_pulse=p0, slider_mm=uc[k0] * 10 / 131072)
    traces = []
    for fast in (True, False):
        plant = PressPlant(params)
        plant.fast = fast
        rows = []
        rd = plant.reading
        for i in range(1500):
            k = rd.crank_count
            qs = 1300 <= i < 1400
            en = not (1400 <= i < 1410)
            rd = plant.step_pulse(uc[k] if i % 97 else None, en, qs)
            rows.append((rd, plant.t, plant.punch_y, plant.slider_mm, plant.servo_torque_nm, plant.servo_speed_rad_s,
                         plant.forming_force_n, plant.crank.omega, plant.screw.side, plant.amp.integral))
        traces.append(rows)
    sides = {r[8] for r in traces[0]}
    assert {1, -1} <= sides                      # the run crossed the backlash
    assert max(r[6] for r in traces[0]) > 10e3    # and formed
    assert traces[0] == traces[1]


def test_same_seed_same_readings(machine, tables):
    _, _, uc = tables
    def readings(seed):
        params = PlantParams.from_machine(machine, seed=seed, slider_mm=start_slider(machine, uc))
        params = replace(params, noise_rms_mm=0.005)
        plant = PressPlant(params)
        out = []
        rd = plant.reading
        for _ in range(3000):
            rd = plant.step_pulse(uc[rd.crank_count], True, False)
            out.append(tuple(rd))
        return out
    a = readings(3)
    assert a == readings(3)
    assert a != readings(4)


def test_ideal_plant_keeps_the_punch_on_the_reference(machine, tables):
    plan_, r, uc = tables
    params = PlantParams.ideal_from_machine(machine, slider_mm=start_slider(machine, uc))
    # The command answering pulse k is reached about one pulse later (the
    # amplifier's one-period interpolation).  The image's u_c(k) already
    # leads by servo_command.lead_pulses (1): sent as is, the ideal servo is
    # on the plan; one pulse late (look -1, no lead), it is one pulse behind.
    assert machine.servo_command.lead_pulses == 1
    for look, tol_um in ((0, 0.1), (-1, 15.0)):
        a = run_open_loop(params, uc, cycles=2, look_ahead=look)
        y_ref = plan_.y_ref_pulse[a[:, 0].astype(int)]
        err_um = (a[:, 2] - y_ref) * 1e3
        assert np.abs(err_um).max() < tol_um
        counts = a[:, 3].astype(int) - np.array(r)[a[:, 1].astype(int)]
        assert np.abs(counts).max() <= 1              # within quantisation
        if look == 0:
            # on the reference's count except where the reference itself sits
            # within 0.1 um of a count boundary
            le = machine.linear_encoder
            frac = ((y_ref - le.zero_position_mm) / le.mm_per_count + 0.5) % 1.0
            near_edge = np.minimum(frac, 1.0 - frac) * le.mm_per_count * 1e3 < 0.1
            assert np.all(near_edge[counts != 0])


def test_default_plant_open_loop_deviates_at_the_rear_of_the_dwell(machine, tables):
    plan_, r, uc = tables
    params = PlantParams.from_machine(machine, slider_mm=start_slider(machine, uc))
    a = run_open_loop(params, uc, cycles=2)
    err = a[:, 3].astype(int) - np.array(r)[a[:, 1].astype(int)]       # counts, + is above the reference
    seg = dwell_segments(a)
    front, rear = err[seg["front"]].mean(), err[seg["rear"]].mean()
    assert rear >= 5                 # the punch is off BDC by several counts
    assert rear > front + 1          # and more so at the rear of the dwell
    # the blank unloads at the rear: the punch is leaving it
    f = a[:, 4]
    assert f[seg["rear"]].min() < 0.5 * f[seg["front"]].max()
