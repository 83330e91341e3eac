"""A node's command line for fault injection: ``--inject FILE``, ``--inject-rule SPEC``, ``--inject-seed N``.

``plan_from_args`` merges the file and the rule strings into one plan (None:
no injection); ``wrap_from_args`` wraps a bus in a ``FaultyBus`` when asked;
``install_trigger_signal`` maps SIGUSR2 to ``FaultyBus.trigger()``.
"""

from __future__ import annotations

import argparse
from typing import Any
import signal

import can

from core.schema import ConfigError

from .faulty_bus import FaultyBus
from .plan import InjectPlan, load_plan, parse_rule_arg, plan_from_data


def add_inject_arguments(parser: argparse.ArgumentParser) -> None:
    """``--inject FILE.yaml``, ``--inject-rule SPEC`` (repeatable), ``--inject-seed N``."""
    g = parser.add_argument_group("fault injection (bus/inject/)")
    g.add_argument("--inject", metavar="FILE.yaml", default=None,
                   help="wrap this node's bus in a FaultyBus applying the plan's rules")
    g.add_argument("--inject-rule", metavar="SPEC", action="append", default=[],
                   help="one more rule, e.g. 'drop ids=[SensorFrame] probability=0.01' or a YAML flow mapping")
    g.add_argument("--inject-seed", type=int, default=None, metavar="N",
                   help="seed of the injector's random choices (default: the plan's seed, else 0)")


def plan_from_args(args: argparse.Namespace, db=None) -> InjectPlan | None:
    """The plan of ``--inject`` and ``--inject-rule`` (None: no injection)."""
    path = getattr(args, "inject", None)
    extra = getattr(args, "inject_rule", None) or []
    if not path and not extra:
        return None
    plan = load_plan(path, db) if path else InjectPlan(source="--inject-rule")
    for i, text in enumerate(extra):
        more = plan_from_data({"rules": [parse_rule_arg(text, i)]}, f"--inject-rule[{i}]", db)
        plan.rules.extend(more.rules)
    seed = getattr(args, "inject_seed", None)
    if seed is not None:
        if not 0 <= seed < (1 << 63):
            raise ConfigError("--inject-seed", "", f"{seed} is out of range (allowed integer 0 .. 2**63-1)")
        plan.seed = seed
    return plan


def install_trigger_signal(bus: "FaultyBus") -> None:
    """SIGUSR2 -> ``bus.trigger()`` (main thread only; elsewhere a no-op)."""
    try:
        signal.signal(signal.SIGUSR2, lambda signum, frame: bus.trigger())
    except (ValueError, AttributeError):      # not the main thread, or no SIGUSR2 here
        pass


def wrap_from_args(bus: can.BusABC, args: argparse.Namespace, db=None, **kw: Any) -> can.BusABC:
    """``bus`` itself, or a FaultyBus around it when the command line asks."""
    plan = plan_from_args(args, db)
    if plan is None:
        return bus
    return FaultyBus(bus, plan, plan.seed, db=db, **kw)
