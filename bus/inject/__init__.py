"""Fault injection on any python-can bus: ``FaultyBus(inner, plan, seed)``.

``FaultyBus`` wraps another bus and applies the rules of an injection plan
to the frames its node sends (``tx``) or receives (``rx``): drop, silence,
duplicate, delay, reorder, corrupt, dlc, offset, inject, spoof.  Every
random choice comes from one seeded generator per rule, so a plan, a seed
and an injected clock give the same faults on the same frame sequence.  The
plan format, the selection order and the counters are in
docs/fault-injection.md.

Modules: ``schema`` (``INJECT_SCHEMA``), ``plan`` (``Rule``, ``InjectPlan``,
loading), ``faulty_bus`` (the runtime), ``cli`` (the node's options).
"""

from .cli import add_inject_arguments, install_trigger_signal, plan_from_args, wrap_from_args
from .faulty_bus import MAX_EMIT_PER_CALL, FaultyBus
from .plan import InjectPlan, Rule, load_plan, parse_rule_arg, plan_from_data
from .schema import ACTIONS, INJECT_SCHEMA, MAX_ID, RX, TX

__all__ = [
    "FaultyBus", "InjectPlan", "Rule", "INJECT_SCHEMA", "ACTIONS", "MAX_ID", "MAX_EMIT_PER_CALL", "RX", "TX",
    "load_plan", "plan_from_data", "parse_rule_arg", "add_inject_arguments", "plan_from_args",
    "install_trigger_signal", "wrap_from_args",
]
