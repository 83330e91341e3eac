"""The run session's default bus: a press_ipc channel of its own, no broker process."""

from __future__ import annotations

import os

import can
import pytest

from core.schema import ConfigError
from rig.run import add_run_arguments, spec_from_args
from rig.session import RunSession, ipc_bus_args


def test_default_bus_is_a_press_ipc_channel_of_the_session(tmp_path):
    ses = RunSession.create(tmp_path, "run-1")
    args = ses.open_bus([])
    assert args == ["-i", "press_ipc", "-c", f"press-{os.getpid()}-run-1"]
    assert ses.hub_port is None and ses.nodes.nodes == []          # nothing started
    assert ses.bus_label() == " ".join(args)
    a, b = ses.client(), ses.client()
    try:
        a.send(can.Message(arbitration_id=0x701, is_extended_id=False, data=b"\x05"))
        m = b.recv(5.0)
        assert m is not None and m.arbitration_id == 0x701
    finally:
        a.shutdown()
        b.shutdown()


def test_given_bus_options_win(tmp_path):
    ses = RunSession.create(tmp_path, "run-2")
    assert ses.open_bus(["-i", "virtual", "-c", "x"], hub=True) == ["-i", "virtual", "-c", "x"]
    assert ses.hub_port is None


@pytest.mark.parametrize("name", ["a" * 80, ".hidden", "x_y.z-1"])
def test_channel_names_are_valid_press_ipc_names(tmp_path, name):
    ch = ipc_bus_args(tmp_path / name)[3]
    assert len(ch) <= 64 and not ch.startswith(".")
    b = can.Bus(interface="press_ipc", channel=ch)
    b.shutdown()


def _parse(argv):
    import argparse

    p = argparse.ArgumentParser()
    add_run_arguments(p)
    return p.parse_args(argv)


def test_hub_flag_and_bus_options_exclude_each_other():
    assert spec_from_args(_parse(["--hub"])).hub is True
    assert spec_from_args(_parse([])).hub is False and spec_from_args(_parse([])).bus_args == []
    with pytest.raises(ConfigError, match="--hub"):
        spec_from_args(_parse(["--hub", "-i", "press_ipc", "-c", "x"]))


def test_realtime_set_up_per_node(monkeypatch):
    from rig import session

    monkeypatch.setattr(session, "available_cpus", lambda: 2)
    assert session.realtime_args("firmware", 80) == ["--rt-gc", "freeze", "--rt-timer-slack-ns", "1", "--rt-spin", "--rt-cpus", "1",
                                                     "--rt-fifo", "80"]
    assert session.realtime_args("plant", 0) == ["--rt-gc", "freeze", "--rt-timer-slack-ns", "1", "--rt-cpus", "0"]
    monkeypatch.setattr(session, "available_cpus", lambda: 1)
    assert session.realtime_args("plant", 5) == ["--rt-gc", "freeze", "--rt-timer-slack-ns", "1", "--rt-fifo", "5"]


def test_fifo_default_follows_the_permission(monkeypatch):
    from rig import session

    monkeypatch.setattr(session, "fifo_permitted", lambda prio: True)
    assert session.resolve_fifo(None) == session.DEFAULT_FIFO
    monkeypatch.setattr(session, "fifo_permitted", lambda prio: False)
    assert session.resolve_fifo(None) == 0
    assert session.resolve_fifo(0) == 0 and session.resolve_fifo(99) == 99
    with pytest.raises(ConfigError, match="--fifo"):
        session.resolve_fifo(100)
