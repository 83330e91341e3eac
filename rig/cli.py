"""The ``press`` command: one entry point, one subcommand per job.

Each package contributes its subcommands through a ``register(subparsers)``
function in its own ``cli`` module, so the command grows with the packages
and no module needs to know all the others.  Subcommands that touch a bus
take python-can's ``-i/--interface``, ``-c/--channel`` and ``-b/--bitrate``.

Exit status: 0 success, 1 the job ran and failed (an expectation, a fault),
2 bad input (configuration, arguments), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from core.schema import ConfigError

#: Modules whose ``register(subparsers)`` adds subcommands, in help order.
COMMAND_MODULES = (
    "planner.cli",
    "bus.cli",
    "firmware.cli",
    "plant.cli",
    "rig.commands",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="press",
        description="Hybrid mechanical press emulator: planner, CAN layer, firmware, plant and rig.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"press {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"press {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
