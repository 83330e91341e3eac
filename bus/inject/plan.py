"""The rule model and plan loading: ``Rule``, ``InjectPlan``, ``load_plan``.

``plan_from_data`` validates a parsed plan against ``INJECT_SCHEMA`` (a bare
list of rules is accepted too) and resolves DBC message names to
identifiers; ``Rule.make`` builds a rule from Python through the same
schema; ``parse_rule_arg`` turns one ``--inject-rule`` string (a YAML flow
mapping or ``ACTION key=value ...``) into the rule mapping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from core.schema import ConfigError, read_marked

from .schema import _COMMON, INJECT_SCHEMA, RX, _RuleNode
from ..dbc import load_database

@dataclass
class Rule:
    """A validated rule (see the module docstring); ``patterns`` only from Python."""

    action: str
    direction: str = RX
    ids: tuple | None = None
    probability: float = 1.0
    start: int = 0
    count: int | None = None
    start_s: float | None = None
    duration_s: float | None = None
    after_trigger: int | None = None
    options: dict = field(default_factory=dict)
    patterns: Iterable[tuple[int, ...]] | None = None
    comment: str = ""

    @classmethod
    def make(cls, action: str, **kw: Any) -> "Rule":
        """A rule from Python, validated by the same schema as YAML."""
        patterns = kw.pop("patterns", None)
        data = {"action": action, **kw}
        if patterns is not None and action == "corrupt":
            data.setdefault("bits", 1)
        rule = _rule_from_checked(_RuleNode().check(_plain(data), "<Rule.make>", ""))
        rule.patterns = patterns
        return rule


def _plain(d: dict) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _rule_from_checked(r: dict) -> Rule:
    common = {k: r[k] for k in ("action", "direction", "probability", "start", "count", "start_s", "duration_s",
                                "after_trigger")}
    ids = tuple(r["ids"]) if r["ids"] else None
    opts = {k: v for k, v in r.items() if k not in _COMMON}
    return Rule(ids=ids, options=opts, comment=r.get("comment") or "", **common)


@dataclass
class InjectPlan:
    rules: list[Rule] = field(default_factory=list)
    seed: int | None = None
    source: str = ""

    def describe(self) -> str:
        parts = []
        for r in self.rules:
            what = r.action + (f" p={r.probability:g}" if r.probability < 1 else "")
            if r.ids:
                what += " ids=" + ",".join(i if isinstance(i, str) else f"0x{i:03X}" for i in r.ids)
            parts.append(f"{r.direction}:{what}")
        return "; ".join(parts) or "no rules"


def plan_from_data(data: Any, source: str = "<inject plan>", db=None) -> InjectPlan:
    """Validate a parsed plan (a mapping with ``rules``; a bare list of rules
    is accepted too) and resolve message names with the DBC."""
    if isinstance(data, list):
        data = {"rules": data}
    checked = INJECT_SCHEMA.check(data, source, "")
    rules = [_rule_from_checked(r) for r in checked["rules"]]
    plan = InjectPlan(rules=rules, seed=checked["seed"], source=source)
    _resolve_names(plan, db, source)
    return plan


def load_plan(path: str | Path, db=None) -> InjectPlan:
    """Read and validate an injection plan YAML file."""
    marked = read_marked(path)
    try:
        return plan_from_data(marked.data, str(path), db)
    except ConfigError as exc:
        if exc.file != str(path):
            raise
        raise exc.at_line(marked.line_of(exc.key_path)) from None


def parse_rule_arg(text: str, index: int = 0) -> dict:
    """One ``--inject-rule`` string -> the rule mapping (not yet validated)."""
    where = f"--inject-rule[{index}]"
    s = text.strip()
    if not s:
        raise ConfigError(where, "", "empty rule (form: 'ACTION key=value ...')")
    try:
        if s.startswith("{"):
            value = yaml.safe_load(s)
        else:
            head, *pairs = s.split()
            value = {"action": head}
            for p in pairs:
                if "=" not in p:
                    raise ConfigError(where, "", f"{p!r} is not KEY=VALUE (form: 'ACTION key=value ...')")
                k, v = p.split("=", 1)
                value[k] = yaml.safe_load(v) if v else None
    except yaml.YAMLError as exc:
        raise ConfigError(where, "", f"not a YAML mapping: {exc}") from None
    if not isinstance(value, dict):
        raise ConfigError(where, "", f"expected a mapping, got {value!r}")
    return value


def _resolve_names(plan: InjectPlan, db, source: str) -> None:
    need = any(r.ids and any(isinstance(i, str) for i in r.ids) for r in plan.rules) or any(
        r.action in ("offset", "spoof") for r in plan.rules)
    if not need:
        return
    if db is None:
        db = load_database()
    names = {m.name: m for m in db.messages}
    for i, r in enumerate(plan.rules):
        if r.ids:
            out = []
            for j, x in enumerate(r.ids):
                if isinstance(x, str):
                    if x not in names:
                        raise ConfigError(source, f"rules[{i}].ids[{j}]",
                                          f"{x!r} is not a message of the DBC (allowed: {', '.join(names)})")
                    out.append(names[x].frame_id)
                else:
                    out.append(x)
            r.ids = tuple(out)
        if r.action == "spoof":
            msg = names.get(r.options["message"])
            if msg is None:
                raise ConfigError(source, f"rules[{i}].message",
                                  f"{r.options['message']!r} is not a message of the DBC (allowed: {', '.join(names)})")
            sigs = {s.name for s in msg.signals}
            for k in list(r.options["signals"]) + list(r.options["copy"]):
                if k not in sigs:
                    raise ConfigError(source, f"rules[{i}].signals.{k}",
                                      f"{k!r} is not a signal of {msg.name} (allowed: {', '.join(sorted(sigs))})")
            for k, (m, s) in r.options["copy"].items():
                src = names.get(m)
                if src is None or s not in {x.name for x in src.signals}:
                    raise ConfigError(source, f"rules[{i}].copy.{k}", f"{m + '.' + s!r} is not a signal of the DBC")
        if r.action == "offset":
            sig = r.options["signal"]
            if not any(sig in {s.name for s in m.signals} for m in db.messages):
                raise ConfigError(source, f"rules[{i}].signal", f"{sig!r} is not a signal of the DBC")

