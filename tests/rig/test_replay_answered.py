"""press replay: each logged command is located in the revolution of the sensor frame it answered,
and a replay configuration that differs from the run's outside the controller's parameters is named."""

from __future__ import annotations

import can
import yaml

from bus.codec import Codec
from bus.dbc import load_database
from firmware.config import DEFAULT_CONTROLLER
from rig.replay import answered, config_warnings

CODEC = Codec(load_database())
SENSOR, CMD = CODEC.packer("SensorFrame"), CODEC.packer("ServoCommand")


def _sensor(k: int, rev: int) -> can.Message:
    v = [0] * len(SENSOR.signals)
    v[SENSOR.index["CrankCount"]], v[SENSOR.index["RevCounter"]] = k, rev
    return can.Message(arbitration_id=SENSOR.frame_id, data=SENSOR.pack(*v), is_extended_id=False)


def _command(k: int) -> can.Message:
    v = [0] * len(CMD.signals)
    v[CMD.index["CrankCountEcho"]] = k
    return can.Message(arbitration_id=CMD.frame_id, data=CMD.pack(*v), is_extended_id=False)


def test_the_same_crank_count_in_three_revolutions_gives_three_revolutions():
    frames = []
    for rev in (1, 2, 3):
        for k in (5000, 5001):
            frames += [_sensor(k, rev), _command(k)]
    got = answered(frames, SENSOR, CMD)
    assert [(k, r) for _, k, r in got] == [(5000, 1), (5001, 1), (5000, 2), (5001, 2), (5000, 3), (5001, 3)]
    assert [pos for pos, _, _ in got] == [1, 3, 5, 7, 9, 11]


def test_a_command_answering_an_unseen_count_has_no_revolution():
    assert answered([_sensor(10, 0), _command(11)], SENSOR, CMD) == [(1, 11, None)]


def test_config_warning_names_auto_start_but_not_the_gains(tmp_path):
    raw = yaml.safe_load(DEFAULT_CONTROLLER.read_text())
    run = dict(raw, auto_start=True)
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(run))
    changed = yaml.safe_load(DEFAULT_CONTROLLER.read_text())
    changed["pid"]["segments"][1]["kp"] = 3.5
    (tmp_path / "replay.yaml").write_text(yaml.safe_dump(changed))
    w = config_warnings(tmp_path / "run.yaml", tmp_path / "replay.yaml")
    assert len(w) == 1 and "auto_start is False here, True in the run" in w[0]
    (tmp_path / "same.yaml").write_text(yaml.safe_dump(dict(changed, auto_start=True)))
    assert config_warnings(tmp_path / "run.yaml", tmp_path / "same.yaml") == []      # only pid differs
