"""Controller checks the fault scenarios tightened:

* a linear-encoder jump is detected and the jumped reading is never used
  (it used to be marked used and become the reference for the next frame:
  a step offset was taken as the punch's position at once); later readings
  are judged against the last good one, with the motion the punch could have
  made since;
* without a valid image the controller reports bad_image only (every frame
  used to latch sensor_plausibility too, n being 1);
* an image planned for another machine is refused when the machine file is
  given (`press firmware --machine`, which `press run` passes).
"""

import dataclasses

import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from firmware import faults as F
from firmware import telemetry as T
from firmware.cli import load_image
from firmware.config import load_params
from firmware.isr import Ports, make_controller
from firmware.supervisor import CMD_ARM, CMD_START, FAULT, INIT, RUNNING
from firmware.synthetic import synthetic_image
from core.config import load_machine

DB = load_database()
CODEC = Codec(DB)
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")
IMAGE = synthetic_image()


def _isr(image=IMAGE):
    ports = Ports(lambda d: int(e2e.OK), SENSOR.unpack, COMMAND.pack, lambda d: None, int(e2e.OK),
                  int(e2e.OK_SOME_LOST))
    return make_controller(image, load_params(), ports, ring_records=1024)


def _last(isr):
    off = isr.ring.last_offset()
    return T.to_array(bytes(isr.ring.buf[off:off + T.SIZE]))[0]


def _running(k0=1000, ticks=20):
    isr = _isr()
    sup = isr.sup
    sup.on_servo_heartbeat(5, 0)
    for _ in range(2):      # twice: a disabled servo's position is confirmed by the next
        # where the feed-forward's first target is (no catch-up: the loop starts at once)
        isr.on_servo_position(isr.tab[k0][1], 0)
    assert sup.on_operator(CMD_ARM, 0, 0) and sup.on_operator(CMD_START, 0, 0)
    t, k = 0, k0
    for _ in range(ticks):
        t += 300
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k]), t)
        k += 1
    assert sup.state == RUNNING
    return isr, t, k


@pytest.mark.parametrize("jump", [25, 1000, -1000])
def test_jumped_reading_is_never_used(jump):
    isr, t, k = _running()
    y_ref, thr = isr.y_prev, load_params().jump_counts
    for i in range(30):                                   # a step offset: every later reading is off
        t += 300
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k] + jump), t)
        k += 1
        rec = _last(isr)
        assert not rec["flags"] & T.F_LOOP                  # nothing it reads reaches the slider
        if thr * (i + 1) < abs(jump) - 3:                   # beyond what the punch can move since the last good one
            assert not rec["flags"] & T.F_USED and isr.y_prev == y_ref, i
    assert isr.faults.active(F.ENCODER_JUMP) and isr.sup.state == FAULT
    assert isr.faults.first_k[F.ENCODER_JUMP] == 1020


def test_a_spike_recovers_a_step_latches_again_after_reset_and_never_starts():
    from firmware.supervisor import ARMED, CMD_RESET
    for step in (False, True):
        isr, t, k = _running()
        sup = isr.sup
        for i in range(4):
            t += 300
            off = 400 if (i == 0 or step) else 0
            isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k] + off), t)
            k += 1
        assert isr.faults.active(F.ENCODER_JUMP)
        assert bool(_last(isr)["flags"] & T.F_USED) is not step     # a spike: tracking resumed at once
        sup.on_servo_heartbeat(5, t)
        assert sup.on_operator(CMD_RESET, 0, t)
        t += 300
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k] + (400 if step else 0)), t)
        k += 1
        assert sup.state == (FAULT if step else ARMED)              # the cause still present latches again
    # a step seen long enough is motion the punch could have made; the start
    # interlock (|e| within the following-error limit) still never closes the loop
    sup.on_servo_heartbeat(5, t)
    for _ in range(40):
        t += 300
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k] + 400), t)
        k += 1
    assert sup.on_operator(CMD_RESET, 0, t) and sup.on_operator(CMD_START, 0, t)
    for _ in range(200):
        t += 300
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k] + 400), t)
        k += 1
        sup.on_servo_heartbeat(5, t)
        assert sup.state == ARMED and not _last(isr)["flags"] & T.F_LOOP


def test_no_image_reports_bad_image_only():
    isr = _isr(image=None)
    for k in range(50):
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, 3000 + k, 0, -1000), 300 * (k + 1))
    assert isr.sup.state == INIT and F.decode(isr.faults.flags) == ["bad_image"]
    assert COMMAND.unpack(isr.tx)[COMMAND.index["Enable"]] == 0


def test_image_of_another_machine_is_refused(tmp_path):
    from rig.bench import setup
    _, img, machine, _ = setup()
    assert img.machine_mismatches(machine) == []
    good = tmp_path / "good.img"
    img.write(good)
    assert load_image(str(good), machine)[1] is None
    for field, value, key in (("index_offset_pulses", 9000, "index_offset_pulses"), ("lead_nm", 5_000_000, "lead_nm"),
                              ("slider_max_cu", img.slider_max_cu + 1, "slider_max_cu"), ("n", None, None)):
        if field == "n":
            other = load_machine(data={**machine.to_dict(), "crank_encoder": {"pulses_per_rev": 12000,
                                                                                 "index_offset_pulses": 8700}})
            assert any(m.startswith("n (crank_encoder.pulses_per_rev): image 10000, machine 12000")
                       for m in img.machine_mismatches(other))
            continue
        bad = tmp_path / f"{field}.img"
        dataclasses.replace(img, **{field: value}).write(bad)
        loaded, err = load_image(str(bad), machine)
        assert loaded is None and f"planned for another machine: {key}" in err
        assert load_image(str(bad))[1] is None                    # without the machine nothing can tell
