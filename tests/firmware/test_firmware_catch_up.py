"""The slider's catch-up (firmware/isr.py step 4) on the synthetic image.

Where the enabled output starts following the plan from a target away from
it (an Arm with the servo standing elsewhere, the re-arm after a FaultReset
from the retract position), the target is the plan plus an offset that goes
to 0 from the speed the held target had, its speed relative to the plan
changing by at most the acceleration per tick and bounded by the speed; the
start interlock closes the loop only once the offset is 0.  Off
(``catch_accel`` 0) the slider rate limit alone takes the slider to the plan
(tests/firmware/test_firmware_isr.py).
"""

from __future__ import annotations

import dataclasses

from bus.codec import Codec
from bus.dbc import load_database
from bus.e2e import OK, OK_SOME_LOST
from firmware import telemetry as T
from firmware.config import load_params
from firmware.isr import Ports, make_controller
from firmware.supervisor import ARMED, CMD_ARM, CMD_RESET, CMD_START, CMD_STOP, FAULT, RUNNING
from firmware.synthetic import synthetic_image

CODEC = Codec(load_database())
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")
TARGET = COMMAND.index["TargetPosition"]
IMAGE = synthetic_image()
PARAMS = load_params()              # config/controller.yaml at 20 r/min


def controller(**over):
    params = dataclasses.replace(PARAMS, **over)
    ports = Ports(lambda d: int(OK), SENSOR.unpack, COMMAND.pack, lambda d: None, int(OK), int(OK_SOME_LOST))
    return make_controller(IMAGE, params, ports, ring_records=8192), params


class Run:
    def __init__(self, isr, k0):
        self.isr, self.k, self.t = isr, k0, 0
        self.targets, self.plan, self.states, self.flags = [], [], [], []

    def alive(self, pos=None):
        isr = self.isr
        isr.sup.on_servo_heartbeat(5, self.t)
        p = isr.up_prev if pos is None else pos
        for _ in range(2):          # a disabled servo's position is confirmed by the next
            isr.on_servo_position(p, self.t)

    def tick(self):
        k = self.k % IMAGE.n
        self.t += 300
        out = self.isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k]), self.t)
        rec = T.to_array(bytes(self.isr.ring.buf[self.isr.ring.last_offset():][:T.SIZE]))[0]
        self.targets.append(COMMAND.unpack(out)[TARGET])
        self.plan.append(int(rec["uc"]) + int(rec["corr"]))
        self.states.append(self.isr.sup.state)
        self.flags.append(int(rec["flags"]))
        self.k += 1
        if self.k % 300 == 0:
            self.alive()


def steps(xs):
    return [b - a for a, b in zip(xs, xs[1:])]


def catch_up_run(isr, k0, standing, ticks):
    r = Run(isr, k0)
    r.alive(standing)
    assert isr.sup.on_operator(CMD_ARM, 0, r.t) and isr.sup.on_operator(CMD_START, 0, r.t)
    for _ in range(ticks):
        r.tick()
    return r


def check_profile(isr, p, r, k0, standing):
    """The offset from the plan reaches 0 and stays there; from the standing
    slider, its speed relative to the plan changes by at most the
    acceleration per tick and stays within the speed bound; the start
    interlock closes the loop at the tick it reaches 0.  Returns that tick."""
    off = [t - w for t, w in zip(r.targets, r.plan)]
    done = next(i for i, d in enumerate(off) if d == 0)
    assert all(d == 0 for d in off[done:])
    a_cu, v_cu = p.catch_accel / 256, p.catch_speed / 256
    assert abs(r.targets[0] - standing) <= a_cu + 1              # starts from rest
    rel = steps([standing - isr.tab[k0 - 1][1]] + off[:done + 1])
    assert max(abs(b - a) for a, b in zip(rel, rel[1:])) <= a_cu + 1
    assert max(abs(v) for v in rel) <= v_cu + 1
    assert all((d < 0) == (off[0] < 0) for d in off[:done])      # no overshoot of the plan
    assert not any(f & T.F_SLIDER_RATE for f in r.flags)
    assert r.states[:done] == [ARMED] * done and r.states[done] == RUNNING
    return done


def test_catch_up_reaches_the_plan_at_bounded_acceleration_then_closes_the_loop():
    k0 = 1000                                   # outside the working window: corr = 0
    for standing in (IMAGE.uc[k0] - 60_000, IMAGE.uc[k0] + 25_000, IMAGE.uc[k0] - 3):
        isr, p = controller()
        r = catch_up_run(isr, k0, standing, 1500)
        assert check_profile(isr, p, r, k0, standing) < 1400


def test_catch_up_after_a_fault_reset_from_the_retract_position():
    isr, p = controller()
    k0 = 4000
    r = Run(isr, k0)
    r.alive(isr.tab[k0][1])                     # on the feed-forward: follows at once
    assert isr.sup.on_operator(CMD_ARM, 0, r.t) and isr.sup.on_operator(CMD_START, 0, r.t)
    for _ in range(50):
        r.tick()
    assert r.states[-1] == RUNNING
    isr.sup.on_operator(CMD_STOP, 0, r.t)
    isr.sup.on_operator(CMD_STOP, 0, r.t)       # ARMED: OperatorStop -> FAULT, the retract
    for _ in range(200):
        r.tick()
    assert r.states[-1] == FAULT and r.targets[-1] == isr.retract_cu
    assert isr.sup.on_operator(CMD_RESET, 0, r.t) and isr.sup.state == ARMED     # re-arms
    isr.sup.on_operator(CMD_START, 0, r.t)
    r2 = Run(isr, r.k)
    r2.t = r.t
    for _ in range(1500):
        r2.tick()
    check_profile(isr, p, r2, r.k, isr.retract_cu)


def test_without_the_catch_up_the_rate_limit_steps_to_the_plan():
    isr, p = controller(catch_accel=0)
    k0 = 1000
    standing = IMAGE.uc[k0] - 60_000
    r = Run(isr, k0)
    r.alive(standing)
    assert isr.sup.on_operator(CMD_ARM, 0, r.t)
    for _ in range(60):
        r.tick()
    assert r.targets[0] == standing + p.slider_rate_cu and r.flags[0] & T.F_SLIDER_RATE
    assert r.targets[-1] == r.plan[-1]
