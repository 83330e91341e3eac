"""Kinematics of the linkage against docs/press-model.md's figures and identities."""

import math

import numpy as np
import pytest

from plant.mechanism import KinematicsError, Linkage, Mechanism, as_built_mechanism, nominal_mechanism
from core.config import load_machine

S_REF = 31.4478


@pytest.fixture(scope="module")
def mech():
    return nominal_mechanism(load_machine())


@pytest.fixture(scope="module")
def grid():
    th = np.radians(np.linspace(0.0, 360.0, 721))
    s = np.linspace(-10.0, 65.0, 151)
    return np.meshgrid(th, s)


def test_natural_stroke_figures(mech):
    assert mech.forward(0.0, S_REF) == pytest.approx(-705.460, abs=5e-4)
    assert mech.forward(math.radians(166.0), S_REF) == pytest.approx(-783.991, abs=5e-4)
    th = np.radians(np.linspace(0, 360, 36001))
    y = mech.forward(th, S_REF)
    assert y.max() - y.min() == pytest.approx(78.53, abs=0.005)


def test_slider_figures_along_dwell(mech):
    # docs/press-model.md: slider positions that hold the punch at -784.0 mm.
    for deg, s in [(172.8, 32.540), (180.0, 36.12), (187.2, 42.22)]:
        assert mech.inverse(math.radians(deg), -784.0) == pytest.approx(s, abs=0.006)


def test_loop_closure_and_round_trip(mech, grid):
    TH, S = grid
    assert mech.loop_closure_residual(TH, S).max() < 1e-9
    y = mech.forward(TH, S)
    assert np.abs(mech.inverse(TH, y) - S).max() < 1e-9
    s_back = mech.inverse(TH, y)
    assert np.abs(mech.forward(TH, s_back) - y).max() < 1e-9


def test_jacobian_matches_central_differences(mech, grid):
    TH, S = grid
    dy_dt, dy_ds = mech.jacobian(TH, S)
    h_t, h_s = 1e-6, 1e-5
    fd_t = (mech.forward(TH + h_t, S) - mech.forward(TH - h_t, S)) / (2 * h_t)
    fd_s = (mech.forward(TH, S + h_s) - mech.forward(TH, S - h_s)) / (2 * h_s)
    assert np.abs(dy_dt - fd_t).max() < 1e-5
    assert np.abs(dy_ds - fd_s).max() < 1e-6


def test_authority_and_transmission_angles(mech):
    _, a_tdc = mech.jacobian(0.0, S_REF)
    assert a_tdc == pytest.approx(-0.50, abs=0.01)
    th = np.radians(np.linspace(0, 360, 3601))
    mu24, mu25 = mech.transmission_angles(th, S_REF)
    assert 30 < mu24.min() and mu24.max() < 90
    assert 90 < mu25.min() and mu25.max() < 150


def test_vectorised_equals_scalar(mech):
    th = np.radians([10.0, 170.0, 300.0])
    s = np.array([0.0, 35.0, 60.0])
    vec = mech.forward(th, s)
    assert [mech.forward(t, x) for t, x in zip(th, s)] == list(vec)


def test_outside_workspace_raises_clear_error(mech):
    with pytest.raises(KinematicsError, match=r"outside the workspace at theta1 = 180\.000000 deg, s = 900"):
        mech.forward(math.pi, 900.0)
    with pytest.raises(KinematicsError, match="inverse kinematics"):
        mech.inverse(0.0, -2000.0)
    # Vector input: the message names the first offending element.
    with pytest.raises(KinematicsError, match="s = 900"):
        mech.forward(np.array([0.0, math.pi]), np.array([30.0, 900.0]))


def test_singularity_raises_not_nan():
    # Choose a linkage whose links 2 and 4 can straighten: a long upper link.
    base = Linkage.from_config(load_machine().linkage)
    m = Mechanism(base)
    # Find the slider position where |AB| = L2 + L4 at theta1 = 0 (collinear).
    ax, ay = m.crank_pin(np.array(0.0))
    dy = math.sqrt((m.L2 + m.L4) ** 2 - (m.xB - float(ax)) ** 2)
    s_sing = m.slider_s(float(ay) - dy)
    with pytest.raises(KinematicsError, match="singular|outside"):
        m.forward(0.0, s_sing)


def test_as_built_differs_by_tens_of_micrometres():
    machine = load_machine()
    nom, built = nominal_mechanism(machine), as_built_mechanism(machine)
    th = np.radians(np.linspace(0, 360, 361))
    d = np.abs(built.forward(th, S_REF) - nom.forward(th, S_REF))
    assert 0.005 < d.max() < 0.5
