"""The clutch-brake (plant/clutch_brake.py): the braked crank's exact step
against a numerical integration, the safety relay on the amplifier's alarm,
the stand-still after the stop, and the plant node ending the run there."""

import math
from dataclasses import replace

import can
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bus import e2e
from bus.dbc import load_database
from bus.wiring import Wiring
from plant.amplifier import QUICK_STOP
from plant.clutch_brake import BRAKING, ENGAGED, RESPONDING, STOPPED
from plant.crank_drive import CrankDrive, CrankDriveParams
from plant.node import NMT_BOOTUP, NMT_OPERATIONAL, PlantNode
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


def _node_stopped_by_request(bus, plant, db) -> PlantNode:
    """A lockstep node run 30 pulses (no commands), then its crank stopped by a request and the stand time run."""
    node = PlantNode(bus, plant, db)
    node.start()
    for _ in range(30):
        node._lockstep_step(None, True, False)
    plant.clutch.request(plant.t, plant.pulse, plant.crank_speed_rpm, "test")
    while not node.done:
        node._lockstep_step(None, True, False)
    return node


def test_the_node_ends_the_run_where_the_crank_stood(machine):
    """Lockstep: after the stop no SensorFrame goes out; the trace runs on in
    nominal pulse periods for record_after_stop_ms, then the node is done."""
    db = load_database()
    ch = "clutch-node-test"
    plant = _plant(machine)
    with can.Bus(interface="virtual", channel=ch) as bus, can.Bus(interface="virtual", channel=ch) as peer:
        node = _node_stopped_by_request(bus, plant, db)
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


def _stopped(machine):
    """A crank stopped by a request, the servo disabled (no command: no watchdog alarm)."""
    p = _plant(machine)
    for _ in range(30):
        p.step_pulse(None)
    p.clutch.request(p.t, p.pulse, p.crank_speed_rpm, "test")
    while p.advance() is not None:
        pass
    p.stand(0.05)
    return p


def test_reengage_locks_the_crank_up_with_the_flywheel(machine):
    p = _stopped(machine)
    k, pulse, mode, slider = p.crank_count, p.pulse, p.amp.mode, p.slider_mm
    stopped_pulse = p.clutch.stopped_pulse
    w = p.reengage()
    # momentum kept: the flywheel side at the drive's idle speed, the crank side at rest
    J, Jb = p.params.crank.inertia_kgm2, p.clutch.p.inertia_kgm2
    w_idle = 2.0 * math.pi * p.params.idle_rpm / 60.0
    assert 0.0 < Jb < J
    assert w == pytest.approx(w_idle * (J - Jb) / J, rel=1e-12) and p.crank.omega == w
    cb = p.clutch
    assert cb.state == ENGAGED and cb.engagements == 1 and cb.requested_at_s is None
    assert len(cb.stops) == 1 and cb.stops[0]["stopped_pulse"] == stopped_pulse
    assert cb.stops[0]["reason"] == "test"
    # the next edge is one pulse on; the amplifier and the slider ran on, nothing reset
    assert p.amp.mode == mode and p.slider_mm == slider
    r = p.step_pulse(None)
    assert r is not None and p.pulse == pulse + 1 and r.crank_count == (k + 1) % N
    for _ in range(2000):                           # back towards idle speed, the crank turns on
        assert p.step_pulse(None) is not None
    assert w < p.crank.omega <= w_idle * 1.001
    assert p.clutch.summary(N)["engagements"] == 1


def test_reengage_only_on_a_stopped_crank(machine):
    p = _plant(machine)
    with pytest.raises(RuntimeError, match="allowed: crank_stopped"):
        p.reengage()


def test_a_standing_alarm_stops_the_reengaged_crank_again(machine):
    """The safety relay decides, not the run command."""
    p = _plant(machine)
    p.step_pulse(p.servo_position_cu, True, False)
    for _ in range(4):
        p.step_pulse(p.last_target_cu, True, True)      # QuickStop: the alarm stands
    while p.advance() is not None:
        pass
    assert p.amp.mode == QUICK_STOP
    p.reengage()
    p.advance()
    assert p.clutch.state == RESPONDING and p.clutch.reason == "amplifier quick stop"


def test_the_node_resumes_without_a_boot(machine):
    """Lockstep: after the stop, resume() publishes the next pulse's
    SensorFrame; its E2E counter and crank count follow the last frame
    (a fresh checker that saw every frame passes them all), the heartbeats
    stay operational, and frames that came while the crank stood are
    handled first (a CrankStopRequest then is not acted on)."""
    db = load_database()
    w = Wiring(db)
    sensor = w.packer("SensorFrame")
    check = e2e.lean_checker_for(db, "SensorFrame")
    hb = w.packer("AmplifierHeartbeat")
    status, prot = w.packer("ControllerStatus"), w.protector("ControllerStatus")
    ch = "clutch-node-resume"
    plant = _plant(machine)
    frames, beats = [], []

    def drain(peer):
        while (m := peer.recv(0)) is not None:
            if m.arbitration_id == sensor.frame_id:
                frames.append(bytes(m.data))
            elif m.arbitration_id == hb.frame_id:
                beats.append(hb.unpack(m.data)[0])

    with can.Bus(interface="virtual", channel=ch) as bus, can.Bus(interface="virtual", channel=ch) as peer:
        node = _node_stopped_by_request(bus, plant, db)
        drain(peer)
        n_before = len(frames)
        fields = [0] * len(status.index)
        fields[status.index["CrankStopRequest"]] = 1
        peer.send(can.Message(arbitration_id=status.frame_id, is_extended_id=False,
                              data=prot.seal(status.pack(*fields))))
        node.resume()
        assert not node.done and plant.clutch.state == ENGAGED   # the stop request came while it stood
        assert node.controller_status_rejected == 0
        for _ in range(50):
            node._lockstep_step(None, True, False)
        drain(peer)
        s = node.summary()
    assert len(frames) == n_before + 51
    counts = [sensor.unpack(f)[sensor.index["CrankCount"]] for f in frames]
    assert all((b - a) % N == 1 for a, b in zip(counts, counts[1:]))
    assert [check.check(bytearray(f)) for f in frames] == [int(e2e.E2EStatus.OK)] * len(frames)
    assert beats[0] == NMT_BOOTUP and len(beats) > 2 and set(beats[1:]) == {NMT_OPERATIONAL}  # one boot-up
    assert s.meta["reengaged"] == 1 and "stopped_by" not in s.meta
    assert s.clutch_brake["engagements"] == 1


def test_resume_refuses_a_turning_crank(machine):
    db = load_database()
    with can.Bus(interface="virtual", channel="clutch-node-refuse") as bus:
        node = PlantNode(bus, _plant(machine), db)
        node.start()
        with pytest.raises(RuntimeError, match="allowed: after the clutch-brake stopped it"):
            node.resume()
