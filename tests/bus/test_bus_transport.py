"""bus.transport: python-can configuration sources, CLI options, virtual/socketcand/socketcan buses."""

from __future__ import annotations

import argparse
import json

import can
import pytest

from bus.hub import Hub
from bus.transport import (DEFAULT_SOCKETCAND_PORT, add_bus_arguments, af_can_available, bus_from_args, open_bus,
                           resolve_bus_config)
from core.schema import ConfigError
from tests.helpers import hub_ready, wait_until


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    """No python-can configuration from this machine leaks into a test."""
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / ".canrc")])
    monkeypatch.setattr(can, "rc", {})
    return tmp_path


def test_arguments_win_over_environment(clean_env, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    monkeypatch.setenv("CAN_BITRATE", "250000")
    cfg = resolve_bus_config()
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "from-env", 250000)
    cfg = resolve_bus_config(channel="mine", bitrate=500000)
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "mine", 500000)


def test_can_config_json_and_config_file(clean_env, monkeypatch):
    (clean_env / ".canrc").write_text("[default]\ninterface = socketcand\nchannel = vcan7\nport = 30001\n")
    cfg = resolve_bus_config()
    assert cfg["interface"] == "socketcand" and cfg["channel"] == "vcan7" and cfg["port"] == 30001
    assert cfg["host"] == "127.0.0.1" and cfg["tcp_tune"] is True  # hub defaults fill the gaps only
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"host": "10.0.0.9"}))
    assert resolve_bus_config()["host"] == "10.0.0.9"
    other = clean_env / "other.ini"
    other.write_text("[default]\ninterface = virtual\nchannel = fromfile\n")
    assert resolve_bus_config(config_file=str(other))["interface"] == "virtual"


def test_socketcand_defaults_match_the_hub(clean_env):
    cfg = resolve_bus_config("socketcand")
    assert cfg["port"] == DEFAULT_SOCKETCAND_PORT == 29536 and cfg["channel"] == "can0"


def test_no_interface_is_a_clear_config_error(clean_env):
    with pytest.raises(ConfigError, match=r"no CAN interface given: pass -i/--interface"):
        open_bus()
    with pytest.raises(ConfigError, match=r"Unknown interface type \"nonesuch\""):
        open_bus("nonesuch")


def test_virtual_bus_exchange(clean_env):
    a = open_bus("virtual", "t-virt")
    b = open_bus("virtual", "t-virt")
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        m = b.recv(1.0)
        assert m.arbitration_id == 0x123 and bytes(m.data) == b"\x01\x02"
        assert a.recv(0.05) is None  # python-can's virtual bus does not echo either
    finally:
        a.shutdown()
        b.shutdown()


def test_cli_options_follow_python_can_conventions(clean_env):
    ap = argparse.ArgumentParser()
    add_bus_arguments(ap)
    args = ap.parse_args(["-i", "virtual", "-c", "t-cli", "-b", "500000", "--bus-kwargs",
                          "receive_own_messages=True"])
    assert (args.interface, args.channel, args.bitrate) == ("virtual", "t-cli", 500000)
    bus = bus_from_args(args)
    try:
        bus.send(can.Message(arbitration_id=0x7, data=b"", is_extended_id=False))
        assert bus.recv(1.0).arbitration_id == 0x7  # receive_own_messages reached the interface
    finally:
        bus.shutdown()
    none = ap.parse_args([])
    assert not hasattr(none, "interface")  # absent options fall back to python-can's configuration


def test_socketcand_through_the_hub(clean_env):
    with Hub(port=0, settle_s=0.05) as hub:
        ap = argparse.ArgumentParser()
        add_bus_arguments(ap)
        a = bus_from_args(ap.parse_args(["-i", "socketcand", "--bus-kwargs", f"port={hub.port}"]))
        b = open_bus("socketcand", "can0", port=hub.port)
        try:
            hub_ready(hub, 2)
            a.send(can.Message(arbitration_id=0x1FFFFFFF, data=b"\xff" * 8, is_extended_id=True))
            m = b.recv(2.0)
            assert m.arbitration_id == 0x1FFFFFFF and m.is_extended_id and bytes(m.data) == b"\xff" * 8
        finally:
            a.shutdown()
            b.shutdown()


def test_socketcan_vcan0():
    ok, why = af_can_available()
    if not ok:
        pytest.skip(f"SocketCAN unavailable here: {why}")
    try:
        a = open_bus("socketcan", "vcan0")
        b = open_bus("socketcan", "vcan0")
    except OSError as exc:
        pytest.skip(f"no vcan0 interface: {exc}")
    try:
        a.send(can.Message(arbitration_id=0x42, data=b"\x42", is_extended_id=False))
        m = b.recv(1.0)
        assert m is not None and m.arbitration_id == 0x42
    finally:
        a.shutdown()
        b.shutdown()


def test_af_can_probe_gives_a_reason():
    ok, why = af_can_available()
    assert ok or why


def test_cantools_monitor_style_bus_options_reach_the_hub(clean_env):
    """`cantools monitor DBC -i socketcand -c can0 --bus-kwargs host=... port=...` builds its
    bus with python-can's can.cli helpers; the same namespace talks to our hub."""
    import can.cli

    with Hub(port=0, settle_s=0.05) as hub:
        ap = argparse.ArgumentParser()
        can.cli.add_bus_arguments(ap, filter_arg=True)
        ns = ap.parse_args(["-i", "socketcand", "-c", "can0", "--bus-kwargs", "host=127.0.0.1",
                            f"port={hub.port}"])
        mon = can.cli.create_bus_from_namespace(ns)
        tx = open_bus("socketcand", port=hub.port)
        try:
            hub_ready(hub, 2)
            tx.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
            assert mon.recv(2.0).arbitration_id == 0x181
        finally:
            mon.shutdown()
            tx.shutdown()


def test_peer_closed_tells_quiet_from_gone(clean_env):
    from bus.transport import peer_closed

    hub = Hub(port=0, settle_s=0.0)
    hub.start()
    bus = open_bus("socketcand", port=hub.port)
    try:
        assert bus.recv(0.05) is None and not peer_closed(bus)
        hub.stop()
        wait_until(lambda: bus.recv(0.01) is None and peer_closed(bus), what="the client to see the hub gone")
    finally:
        bus.shutdown()
    v = open_bus("virtual", "t-peer")
    assert not peer_closed(v)
    v.shutdown()
