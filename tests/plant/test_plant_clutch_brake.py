"""The clutch-brake (plant/clutch_brake.py): the braked crank's exact step
against a numerical integration, the safety relay on the amplifier's alarm,
the stand-still after the stop, and the plant node ending the run there."""

import math
from dataclasses import replace

import can
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bus.dbc import load_database
from plant.amplifier import QUICK_STOP
from plant.clutch_brake import BRAKING, ENGAGED, RESPONDING, STOPPED
from plant.crank_drive import CrankDrive, CrankDriveParams
from plant.node import PlantNode
from plant.press import PressPlant
from core.config import load_machine

N = 10000


@pytest.fixture(scope="module")
def machine():
    return load_machine()


def _braked_reference(w0, J, Tb, c, TL):
    """(t_stop, angle) of J w' = -Tb - c w - TL by an ODE solver."""
    def rhs(t, y):
        return [y[1], (-Tb - c * y[1] - TL) / J]

    def halt(t, y):
        return y[1]
    halt.terminal, halt.direction = True, -1
    sol = solve_ivp(rhs, (0, 10), [0.0, w0], events=halt, rtol=1e-12, atol=1e-14)
    return sol.t_events[0][0], sol.y_events[0][0][0]


@pytest.mark.parametrize("c", [0.0, 91.0, 400.0])
@pytest.mark.parametrize("TL", [-300.0, 0.0, 500.0])
def test_braked_steps_match_the_ode(machine, c, TL):
    p = CrankDriveParams.from_machine(machine)
    w0, J, Tb = 2.0 * math.pi * 20 / 60, 40.0, 1200.0
    drive = CrankDrive(p, w0)
    dtheta = 2 * math.pi / N
    t, turned, steps = 0.0, 0.0, 0
    while True:
        dt, frac = drive.advance_angle_braked(dtheta, TL, J, Tb, c)
        t += dt
        steps += 1
        if frac is not None:
            turned += frac * dtheta
            break
        turned += dtheta
        assert 0.0 < drive.omega < w0
    t_ref, a_ref = _braked_reference(w0, J, Tb, c, TL)
    assert drive.omega == 0.0
    assert t == pytest.approx(t_ref, rel=1e-9, abs=1e-12)
    assert turned == pytest.approx(a_ref, rel=1e-9)
    assert steps == math.floor(a_ref / dtheta) + 1


def test_no_inertia_stands_at_once(machine):
    drive = CrankDrive(CrankDriveParams.from_machine(machine), 2.0)
    assert drive.advance_angle_braked(1e-3, 0.0, 0.0, 1200.0, 91.0) == (0.0, 0.0)
    assert drive.omega == 0.0


def _plant(machine, **kw):
    return PressPlant.from_machine(machine, start_pulse=8700, **kw)


def test_a_request_stops_the_crank_after_the_response(machine):
    p = _plant(machine)
    for _ in range(50):
        p.step_pulse(None)
    p.clutch.request(p.t, p.pulse, p.crank_speed_rpm, "test")
    t_req, states = p.t, []
    while (rd := p.advance()) is not None:
        states.append(p.clutch.state)
    s = p.clutch.summary(N)
    # still coupled for the response time: the speed holds; then braking
    assert states[0] == RESPONDING and STOPPED not in states[:-1] and BRAKING in states
    assert s["released_at_s"] - t_req == pytest.approx(0.030, abs=0.0004)
    assert p.crank_stopped and p.crank_speed_rad_s == 0.0
    # as shipped (20 r/min, 30 ms, 1200 N m on 40 kg m^2): ~7.3 deg, ~93 ms
    assert 6.5 < s["stopping_angle_deg"] < 8.0 and 85.0 < s["stopping_time_ms"] < 100.0
    # no more edges; time moves on in stand(), the crank count stays
    k = p.crank_count
    assert p.advance() is None
    t = p.t
    p.stand(0.01)
    assert p.t == pytest.approx(t + 0.01) and p.crank_count == k and p.pulse == s["stopped_pulse"]


def test_the_amplifier_alarm_drops_the_clutch(machine):
    p = _plant(machine)
    p.step_pulse(p.servo_position_cu, True, False)
    for _ in range(20):
        p.step_pulse(p.last_target_cu, True, False)
    assert p.clutch.state == ENGAGED
    p.step_pulse(p.last_target_cu, True, True)           # the controller's QuickStop
    for _ in range(3):
        p.step_pulse(p.last_target_cu, True, True)
    assert p.amp.mode == QUICK_STOP
    assert p.clutch.state == RESPONDING and p.clutch.reason == "amplifier quick stop"
    while p.advance() is not None:
        pass
    assert p.crank_stopped


def test_unwired_alarm_leaves_the_crank_turning(machine):
    p = _plant(machine)
    p.clutch.p = replace(p.clutch.p, stop_on_amplifier_alarm=False)
    p.step_pulse(p.servo_position_cu, True, False)
    for _ in range(200):
        p.step_pulse(p.last_target_cu, True, True)
    assert p.amp.mode == QUICK_STOP and p.clutch.state == ENGAGED and not p.crank_stopped


def test_the_node_ends_the_run_where_the_crank_stood(machine):
    """Lockstep: after the stop no SensorFrame goes out; the trace runs on in
    nominal pulse periods for record_after_stop_ms, then the node is done."""
    db = load_database()
    ch = "clutch-node-test"
    plant = _plant(machine)
    with can.Bus(interface="virtual", channel=ch) as bus, can.Bus(interface="virtual", channel=ch) as peer:
        node = PlantNode(bus, plant, db)
        node.start()
        for _ in range(30):
            node._lockstep_step(None, True, False)
        plant.clutch.request(plant.t, plant.pulse, plant.crank_speed_rpm, "test")
        while not node.done:
            node._lockstep_step(None, True, False)
        sent = node.tx["SensorFrame"]
        node.poll()
        assert node.tx["SensorFrame"] == sent
        s = node.summary()
        tr = node.trace.arrays()
        while peer.recv(0) is not None:
            pass
    cb = s.clutch_brake
    assert cb["state"] == "stopped" and s.meta["stopped_by"] == "crank stopped (clutch-brake: test)"
    assert s.crank.min_rpm > 19.0             # the flywheel runs on uncoupled
    st = tr["clutch"] == STOPPED
    assert st.sum() > 900 and (np.diff(tr["t_s"][st]) > 0).all() and (tr["pulse"][st] == cb["stopped_pulse"]).all()
    assert tr["t_s"][-1] == pytest.approx(cb["stopped_at_s"] + 0.3, abs=1e-9)
    assert (tr["crank_rpm"][st] == 0.0).all()
    assert sent == cb["stopped_pulse"] - 8700 + 1
