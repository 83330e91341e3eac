"""The ``press`` command line: every subcommand and every option has help text, one spelling everywhere."""

from __future__ import annotations

import argparse

import pytest

from rig.cli import build_parser, subcommand_parser


def _subcommands(parser):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    raise AssertionError("no subcommands")


def test_every_subcommand_and_option_has_help():
    parser = build_parser()
    sub = _subcommands(parser)
    helped = {c.dest for c in sub._choices_actions if c.help}
    missing = [name for name in sub.choices if name not in helped]
    assert not missing, f"subcommands without help: {missing}"
    bare = []
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.help in (None, "") and a.help is not argparse.SUPPRESS:
                bare.append(f"press {name} {'/'.join(a.option_strings) or a.dest}")
    assert not bare, "options without help:\n" + "\n".join(bare)


def test_bus_subcommands_share_one_interface_option():
    parser = build_parser()
    for name in ("firmware", "plant", "record", "run", "experiment", "rehearse", "timing"):
        p = subcommand_parser(parser, name)
        (iface,) = [a for a in p._actions if "--interface" in a.option_strings]
        assert iface.choices is None and iface.type.__name__ == "interface_name", name
        assert iface.type("press_ipc") == "press_ipc" and iface.type("virtual") == "virtual"
        with pytest.raises(argparse.ArgumentTypeError, match="did you mean 'socketcand'"):
            iface.type("socketcandd")


def test_rt_options_have_one_spelling():
    parser = build_parser()
    for name in ("firmware", "plant", "hub", "timing"):
        opts = {o for a in subcommand_parser(parser, name)._actions for o in a.option_strings}
        assert {"--rt-gc", "--rt-cpus", "--rt-fifo", "--rt-timer-slack-ns"} <= opts, name


def test_profile_is_an_option_everywhere():
    parser = build_parser()
    for name in ("plan", "run", "experiment"):
        opts = {o for a in subcommand_parser(parser, name)._actions for o in a.option_strings}
        assert "--profile" in opts, name


def test_one_controller_mode_spelling_from_the_dbc():
    from bus.dbc import load_database
    from bus.wiring import Wiring
    from rig.run import MODES, controller_mode

    assert set(MODES) == set(Wiring(load_database()).values("OperatorCommand", "Mode"))
    assert controller_mode("open-loop") == "open_loop"       # the old spelling, still accepted
    with pytest.raises(argparse.ArgumentTypeError, match="did you mean 'open_loop'"):
        controller_mode("openloop")


@pytest.mark.parametrize("argv,want", [
    (["runn"], "press: error: argument COMMAND: invalid choice: 'runn' (did you mean 'run'? allowed: plan,"),
    (["run", "--mode", "lockstepp"], "press run: error: argument --mode: invalid choice: 'lockstepp' "
                                     "(did you mean 'lockstep'? allowed: lockstep, realtime)"),
    (["run", "--rmp", "3"], "press run: error: unrecognized arguments: --rmp 3 (did you mean --rpm?)"),
    (["plan", "--out"], "press plan: error: argument --out: expected one argument (see press plan --help)"),
])
def test_argument_errors_are_one_line_with_a_hint(capsys, argv, want):
    from rig.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and err.startswith(want), err
    assert "usage:" not in err
