"""The rig's subcommands: `press run`, `press experiment`, `press timing`, `press rehearse`, `press replay`, `press faults`,
`press sweep`, `press soak`."""

from __future__ import annotations

from .experiment import register as register_experiment
from .fault_table import register as register_faults
from .rehearsal import register as register_rehearse
from .replay import register as register_replay
from .run import MODES, add_override_arguments, add_run_arguments, cmd_run, controller_mode
from .soak import register as register_soak
from .sweep.cli import register as register_sweep
from .timing import register as register_timing


def register(sub) -> None:
    p = sub.add_parser(
        "run", help="end-to-end run: plant and firmware as separate processes on one bus, N press cycles",
        description="Plans the profile if its image is missing or stale, opens a press_ipc channel of the run's "
                    "own (the loopback hub with --hub, or the bus named by -i/-c), starts the plant and the firmware as separate processes, runs N press "
                    "cycles and collects bus log, telemetry, truth trace, summary.json and plots in "
                    "runs/<name>/.",
    )
    add_run_arguments(p)
    p.add_argument("--controller", type=controller_mode, default=None, metavar="{" + ",".join(MODES) + "}",
                   help="controller mode, the DBC's OperatorCommand.Mode spelling (default: the controller "
                        "file's, piecewise; the old spelling open-loop is still accepted)")
    add_override_arguments(p)
    p.set_defaults(func=cmd_run)

    register_experiment(sub)
    register_timing(sub)
    register_rehearse(sub)
    register_replay(sub)
    register_faults(sub)
    register_sweep(sub)
    register_soak(sub)
