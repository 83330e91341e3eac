"""rig/invariants.py: the checks the soak and the fuzzers apply to a firmware node."""

from __future__ import annotations

from bus.codec import Codec
from bus.dbc import load_database
from firmware.supervisor import ARMED, FAULT, INIT, RUNNING
from firmware.synthetic import synthetic_image
from rig.invariants import Invariants, reachable

DB = load_database()
CMD = Codec(DB).packer("ServoCommand")
IMAGE = synthetic_image()


def cmd(enable: int, target: int, quick_stop: int = 0) -> bytes:
    return CMD.pack(0, 0, enable, quick_stop, 0, target)


def test_an_enabled_command_outside_the_soft_limits_is_a_violation():
    inv = Invariants(DB, IMAGE)
    inv.on_command(cmd(1, IMAGE.slider_min_cu), RUNNING)
    inv.on_command(cmd(1, IMAGE.slider_max_cu), FAULT)
    inv.on_command(cmd(0, IMAGE.slider_max_cu + 10**6), RUNNING)      # not enabled: no check
    assert inv.count == 0
    inv.on_command(cmd(1, IMAGE.slider_max_cu + 1), FAULT)
    inv.on_command(cmd(1, IMAGE.slider_min_cu - 1, quick_stop=1), ARMED)
    assert inv.by_kind == {"enabled_outside_soft_limits": 2}
    assert inv.enabled_commands == 4 and inv.commands == 5


def test_enable_in_init_is_a_violation():
    inv = Invariants(DB, IMAGE)
    inv.on_command(cmd(0, 0), INIT)
    inv.on_command(cmd(1, IMAGE.uc[0]), INIT)
    assert inv.by_kind == {"enabled_in_init": 1}


def test_only_the_diagrams_edges_pass():
    inv = Invariants(DB, IMAGE)
    for a, b in [(INIT, ARMED), (ARMED, RUNNING), (RUNNING, ARMED), (ARMED, FAULT), (RUNNING, FAULT),
                 (FAULT, ARMED), (FAULT, INIT), (INIT, INIT)]:
        inv.on_state(a, b)
    assert inv.count == 0 and inv.transitions == 7
    for a, b in [(INIT, RUNNING), (INIT, FAULT), (RUNNING, INIT), (ARMED, INIT), (FAULT, RUNNING)]:
        inv.on_state(a, b)
    assert inv.by_kind == {"transition": 5}
    assert reachable(INIT, RUNNING, 2) and not reachable(INIT, RUNNING, 1)


def test_armed_without_a_verified_image_is_a_violation():
    inv = Invariants(DB, None)
    inv.on_state(INIT, ARMED)
    assert inv.by_kind == {"armed_without_image": 1}


def test_the_true_slider_past_a_soft_limit_is_one_violation_per_excursion():
    inv = Invariants(DB, IMAGE, slider_limits_mm=(-5.0, 62.0))
    inv.on_slider(12.0, 54.9)
    inv.on_slider(-5.0, 62.0)                  # on the limits: inside
    assert inv.count == 0
    inv.on_slider(55.0, 62.4, "cycle 10")
    inv.on_slider(60.0, 64.2)                  # the same excursion goes on
    inv.on_slider(50.0, 61.0)                  # back inside
    inv.on_slider(-5.9, 10.0, "cycle 40")      # a second one
    assert inv.by_kind == {"true_slider_outside_soft_limits": 2}
    assert inv.summary()["true_slider"] == {"excursions": 2, "worst_mm": (-5.9, 64.2), "soft_limits_mm": [-5.0, 62.0]}
    assert Invariants(DB, IMAGE).summary()["true_slider"]["excursions"] == 0      # no limits given: no check
