"""The rig's subcommands: `press run`, `press experiment`, `press timing`, `press rehearse`, `press replay`, `press faults`,
`press sweep`."""

from __future__ import annotations

from .run import MODES, add_override_arguments, add_run_arguments, cmd_run


def register(sub) -> None:
    p = sub.add_parser(
        "run", help="end-to-end run: hub, plant and firmware as separate processes, N press cycles",
        description="Plans the profile if its image is missing or stale, starts the loopback hub (or uses the bus "
                    "named by -i/-c), starts the plant and the firmware as separate processes, runs N press "
                    "cycles and collects bus log, telemetry, truth trace, summary.json and plots in "
                    "runs/<name>/.",
    )
    add_run_arguments(p)
    p.add_argument("--controller", choices=MODES, default=None,
                   help="controller mode (default: the controller file's, piecewise)")
    add_override_arguments(p)
    p.set_defaults(func=cmd_run)

    try:
        from .experiment import register as register_experiment
    except ModuleNotFoundError as exc:
        if exc.name != "rig.experiment":
            raise
    else:
        register_experiment(sub)

    from .timing import register as register_timing
    register_timing(sub)

    from .rehearse import register as register_rehearse
    from .replay import register as register_replay

    register_rehearse(sub)
    register_replay(sub)

    from .faults import register as register_faults
    register_faults(sub)

    from .sweep.cli import register as register_sweep
    register_sweep(sub)
