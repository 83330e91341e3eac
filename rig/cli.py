"""The ``press`` command: one entry point, one subcommand per job.

Each package contributes its subcommands through a ``register(subparsers)``
function in its own ``cli`` module, so the command grows with the packages
and no module needs to know all the others.  Subcommands that touch a bus
take python-can's ``-i/--interface``, ``-c/--channel`` and ``-b/--bitrate``.

Exit status: 0 success, 1 the job ran and failed (an expectation, a fault,
a node or a connection lost at run time), 2 bad input (configuration,
arguments), 130 interrupted.  Every error is one line on stderr,
``press COMMAND: error: ...``: argparse's own messages come without the
usage block (``PressParser.error``), a ``ConfigError`` (a file, line, key or
option, the value, what is allowed) exits 2, an ``OSError`` or ``RunFailed``
at run time exits 1; neither prints a traceback.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import importlib.metadata
import re
import sys

from core.schema import ConfigError

from .session import RunFailed

DISTRIBUTION = "hybrid-press-emulator"

#: Modules whose ``register(subparsers)`` adds subcommands, in help order.
COMMAND_MODULES = (
    "planner.cli",
    "bus.cli",
    "firmware.cli",
    "plant.cli",
    "rig.commands",
)


class PressParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``press run: error: argument --rpm: ... (see press run --help)``."""

    def error(self, message: str):  # type: ignore[override]
        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
        if m:
            close = difflib.get_close_matches(m.group(1), re.findall(r"'([^']*)'", m.group(2)), n=1, cutoff=0.6)
            if close:
                message = message[:m.start()] + f"invalid choice: {m.group(1)!r} (did you mean {close[0]!r}? " \
                                                f"allowed: {m.group(2).replace(chr(39), '')})"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def version() -> str:
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:   # run from a tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = PressParser(
        prog="press",
        description="Hybrid mechanical press emulator: planner, CAN layer, firmware, plant and rig.",
    )
    parser.add_argument("--version", action="version", version=f"press {version()}",
                        help="print the installed version and exit")
    # subparsers are made with the parent's class: every subcommand has one-line errors too
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                help="run `press COMMAND --help` for its options")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def subcommand_parser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(name)
    return None


def _unrecognized(parser: argparse.ArgumentParser, command: str, extra: list[str]) -> None:
    """Exit 2 naming the first unknown option and the closest one the subcommand takes."""
    sub = subcommand_parser(parser, command) or parser
    known = [o for a in sub._actions for o in a.option_strings]
    first = next((x for x in extra if x.startswith("-")), extra[0])
    close = difflib.get_close_matches(first.split("=")[0], known, n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]}?)" if close else ""
    sub.error(f"unrecognized arguments: {' '.join(extra)}{hint}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        _unrecognized(parser, args.command, extra)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"press {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (RunFailed, OSError) as exc:        # at run time: a node, a connection, a file lost
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"press {args.command}: failed: {reason}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"press {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
