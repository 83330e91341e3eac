"""Rehearsal scenarios (``press rehearse SCENARIO.yaml``): format, schema, line-aware loading.

A scenario is a YAML mapping::

    name: sheet forging, production readiness      # optional (default: the file name)
    description: ...                               # optional
    profile: ../profiles/sheet_forging.yaml        # optional, relative to this file
    machine: ../press.yaml                         # optional
    controller: ../controller.yaml                 # optional (auto_start is always off)
    mode: lockstep                                 # lockstep | realtime
    rpm: 20                                        # optional crank speed
    seed: 1                                        # optional plant noise seed
    steps:                                         # executed in order
      - bring_up
      - arm
      - start
      - run: {cycles: 3, name: production}
      - stop
    expect:                                        # evaluated on the recorded bus
      - dwell_accuracy: {max_counts: 1, skip_cycles: 1}
      - no_fault
      - deadline_misses: {max: 0}

A step or an expectation is either a bare name or a one-key mapping of its
name to its options (``STEPS`` and ``EXPECTATIONS`` below list them with their
options, ranges and defaults).  Every step takes ``name`` (to refer to it)
and ``at_count`` (wait for that crank count, in the next revolution if
already past it, before acting).

Loading fails before anything runs, with ``file:line: where: what`` (the
line of the offending value; ``yaml.compose`` nodes carry their marks):

* YAML syntax, unknown top-level keys, a step or expectation that is not
  known, an unknown option, a value of the wrong type or out of range
  (rig/schema.py checks the values);
* an impossible rehearsal: no ``bring_up`` first, a second ``bring_up``, a
  step name used twice, an expectation naming a step that does not exist
  (or is not a ``run`` where a run is needed), ``skip_cycles`` not below
  the cycles run, ``no_fault`` together with an expected fault, a ``fault``
  expected after a step that comes after every run (nothing is watched
  then) or a ``dwell_accuracy`` without any run step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bus.dbc import load_database
from bus.inject import load_plan
from bus.wiring import Wiring
from core.schema import Bool, ConfigError, Int, List, Map, Node, Num, Str, _Loader, read_text, yaml_problem
from firmware.faults import NAMES as FAULT_NAMES

# the DBC's value tables: OperatorCommand.Mode (YAML spelling) and ControllerStatus.State
_WIRING = Wiring(load_database())
CONTROLLER_MODES = tuple(_WIRING.values("OperatorCommand", "Mode"))
STATES = tuple(_WIRING.names("ControllerStatus", "State").values())

_COMMON = {
    "name": Str(optional=True, default=None, doc="name to refer to the step by"),
    "at_count": Int(lo=0, hi=9999, unit="crank counts", optional=True, default=None,
                    doc="wait for this crank count before acting (at most 120 s)"),
}


def _timeout(default: float) -> Num:
    return Num(lo=0.1, hi=3600.0, unit="s", optional=True, default=default)


def _gain(doc: str) -> Num:
    return Num(lo=0.0, hi=1000.0, optional=True, default=None, doc=doc)


STEPS: dict[str, Map] = {
    "bring_up": Map(fields={**_COMMON, "timeout_s": _timeout(30.0)},
                    doc="start the emulated nodes (or wait for the external side's heartbeat)"),
    "arm": Map(fields={**_COMMON, "timeout_s": _timeout(10.0)}, doc="Arm; expects ARMED"),
    "start": Map(fields={**_COMMON, "timeout_s": _timeout(10.0)}, doc="Start; expects RUNNING"),
    "run": Map(fields={**_COMMON, "cycles": Int(lo=1, hi=1000, unit="cycles"),
                       "timeout_s": _timeout(None)},
               doc="let N press cycles pass (index to index); aligned to the next index first"),
    "set_mode": Map(fields={**_COMMON, "mode": Str(choices=CONTROLLER_MODES), "timeout_s": _timeout(10.0)},
                    doc="SetMode; expects ControllerStatus.Mode"),
    "set_gains": Map(fields={
        **_COMMON,
        "segment": Int(lo=0, hi=31, optional=True, default=None, doc="piecewise segment index"),
        "fixed": Bool(optional=True, default=False, doc="the fixed gains of the P/PD/PID modes"),
        "kp": _gain("Kp"), "ki": _gain("Ki"), "kd": _gain("Kd"),
        "epsilon_counts": Int(lo=1, hi=100000, unit="counts", optional=True, default=None),
        "from_count": Int(lo=0, hi=9999, unit="crank counts", optional=True, default=None),
        "timeout_s": _timeout(10.0),
    }, doc="ControllerParameter per value; expects Applied acknowledgements"),
    "inject": Map(fields={
        **_COMMON,
        "node": Str(choices=("firmware", "plant")),
        "plan": Str(doc="injection plan (bus/inject/), relative to the scenario file"),
        "timeout_s": _timeout(10.0),
    }, doc="switch on the fault-injection plan of an emulated node"),
    "wait_crank_stop": Map(fields={
        **_COMMON,
        "quiet_s": Num(lo=0.05, hi=60.0, unit="s", optional=True, default=1.0,
                       doc="no SensorFrame for this long: the crank stands"),
        "timeout_s": _timeout(60.0),
    }, doc="wait until the press's clutch-brake has stopped the crank (no more crank pulses); nothing turns "
           "after it, so only stop/fault_reset may follow"),
    "stop": Map(fields={**_COMMON, "expect_state": Str(choices=STATES, optional=True, default=None),
                        "timeout_s": _timeout(10.0)},
                doc="Stop; expects ARMED (from RUNNING) or FAULT (from ARMED), or expect_state"),
    "fault_reset": Map(fields={**_COMMON, "expect_state": Str(choices=STATES, optional=True, default="ARMED"),
                               "timeout_s": _timeout(10.0)},
                       doc="FaultReset; expects expect_state (default ARMED)"),
}

EXPECTATIONS: dict[str, Map] = {
    "dwell_accuracy": Map(fields={
        "max_counts": Int(lo=0, hi=100000, unit="counts"),
        "skip_cycles": Int(lo=0, hi=1000, unit="cycles", optional=True, default=0),
        "step": Str(optional=True, default=None, doc="only the cycles of this run step"),
    }, doc="max |r(k) - y(k)| through the dwell, per cycle RUNNING through it"),
    "no_fault": Map(fields={}, doc="no controller fault flag and no amplifier fault, the whole rehearsal"),
    "fault": Map(fields={
        "name": Str(choices=FAULT_NAMES),
        "after": Str(doc="the step from whose action the time runs"),
        "within_ms": Num(lo=0.001, hi=3_600_000.0, unit="ms"),
    }, doc="the fault's flag appears in ControllerStatus within the time (press time)"),
    "crank_stop": Map(fields={
        "after": Str(doc="the step from whose action the angle runs"),
        "within_deg": Num(lo=0.001, hi=3600.0, unit="deg"),
    }, doc="the crank pulses end (the clutch-brake stopped the crank) within this crank angle after the step"),
    "servo_peak_torque": Map(fields={
        "max_percent_rated": Num(lo=0.0, hi=10000.0, unit="% of rated"),
    }, doc="peak servo torque of the rehearsal below the bound"),
    "servo_torque": Map(fields={
        "over_plan_percent_rated": Num(lo=0.0, hi=1000.0, unit="% of rated", optional=True, default=50.0,
                                       doc="peak above the plan's per-pulse prediction allowed"),
        "clamp_pulses_max": Int(lo=0, hi=1 << 31, unit="pulses", optional=True, default=0,
                                doc="pulses with the torque on the servo's clamp allowed"),
    }, doc="the servo's torque over the whole rehearsal: peak <= the plan's prediction + the margin, and "
           "(at most clamp_pulses_max) no pulse on the torque clamp (|T| >= 98 % of the maximum)"),
    "deadline_misses": Map(fields={"max": Int(lo=0, hi=1 << 31, optional=True, default=0)},
                           doc="controller late ticks (DeadlineMisses) + plant missed pulses"),
}

class _Any(Node):
    """Any value (steps and expectations are checked one by one, by kind)."""

    def check(self, value: Any, file: str, path: str) -> Any:
        return value


TOP = Map(fields={
    "name": Str(optional=True, default=None),
    "description": Str(optional=True, default=""),
    "profile": Str(optional=True, default=None),
    "machine": Str(optional=True, default=None),
    "controller": Str(optional=True, default=None),
    "mode": Str(choices=("lockstep", "realtime"), optional=True, default="lockstep"),
    "rpm": Num(lo=1.0, hi=120.0, unit="r/min", optional=True, default=None),
    "seed": Int(lo=0, hi=(1 << 63) - 1, optional=True, default=None),
    "steps": List(item=_Any(), min_len=1, max_len=1000),
    "expect": List(item=_Any(), min_len=0, max_len=1000, optional=True, default=[]),
})


class ScenarioError(ConfigError):
    """A scenario problem, ``file:line: where: what``."""

    def __init__(self, file: str | Path, line: int | None, where: str, message: str):
        super().__init__(file, where, message)
        self.line = line
        loc = f"{file}:{line}" if line else str(file)
        self.args = (f"{loc}: {where}: {message}" if where else f"{loc}: {message}",)

    def __str__(self) -> str:
        return self.args[0]


@dataclass
class Step:
    index: int            # 1-based
    kind: str
    options: dict
    line: int

    @property
    def name(self) -> str:
        return self.options.get("name") or f"{self.index}-{self.kind}"

    @property
    def label(self) -> str:
        return f"step {self.index} '{self.kind}'" + (f" ({self.options['name']})" if self.options.get("name") else "")


@dataclass
class Expectation:
    index: int
    kind: str
    options: dict
    line: int

    @property
    def label(self) -> str:
        return f"expect {self.index} '{self.kind}'"


@dataclass
class RehearsalScenario:
    path: Path
    name: str
    description: str
    mode: str
    profile: Path | None
    machine: Path | None
    controller: Path | None
    rpm: float | None
    seed: int | None
    steps: list[Step] = field(default_factory=list)
    expect: list[Expectation] = field(default_factory=list)

    def step(self, name: str) -> Step | None:
        for s in self.steps:
            if s.name == name:
                return s
        return None


# -- line-aware YAML ------------------------------------------------------------

class _Lines:
    """Line numbers (1-based) of every value of a composed YAML document, by key path."""

    def __init__(self) -> None:
        self.at: dict[tuple, int] = {}

    def walk(self, node: yaml.Node, path: tuple = ()) -> None:
        self.at[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = k.value if isinstance(k, yaml.ScalarNode) else str(k.value)
                self.at[path + (key, "<key>")] = k.start_mark.line + 1
                self.walk(v, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                self.walk(v, path + (i,))

    def line(self, path: tuple) -> int | None:
        while path:
            if path in self.at:
                return self.at[path]
            path = path[:-1]
        return self.at.get(())


def _split_path(key_path: str) -> tuple:
    """'steps[2].run.cycles' -> ('steps', 2, 'run', 'cycles')."""
    out: list = []
    for part in key_path.replace("[", ".[").split("."):
        if not part:
            continue
        if part.startswith("[") and part.endswith("]"):
            out.append(int(part[1:-1]))
        else:
            out.append(part)
    return tuple(out)


def load_scenario(path: str | Path) -> RehearsalScenario:
    """Read and validate a scenario (see the module docstring)."""
    p = Path(path)
    file = str(path)
    try:
        text = read_text(p)
    except ConfigError as exc:
        raise ScenarioError(file, None, "", exc.detail) from None
    loader = None
    try:
        loader = _Loader(text)          # one parse: the nodes (their lines) and the data built from them
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        line, (problem, _col) = yaml_problem(exc, text)
        raise ScenarioError(file, line, "", f"not valid YAML: {problem}") from None
    finally:
        if loader is not None:
            loader.dispose()
    lines = _Lines()
    if node is not None:
        lines.walk(node)

    def fail(path: tuple, where: str, message: str):
        raise ScenarioError(file, lines.line(path), where, message)

    def checked(schema: Node, value: Any, path: tuple, where: str, prefix: str = "") -> Any:
        try:
            return schema.check(value, file, prefix)
        except ScenarioError:
            raise
        except ConfigError as exc:
            sub = _split_path(exc.key_path)
            extra = exc.key_path
            if prefix and extra.startswith(prefix):
                extra = extra[len(prefix):].lstrip(".")
            where_full = f"{where}: {extra}" if where and extra else (where or extra)
            fail(path + sub, where_full, exc.detail)

    if not isinstance(data, dict):
        fail((), "", f"expected a mapping with steps (and expect), got {type(data).__name__}")
    top = checked(TOP, data, (), "")
    steps = [_entry(v, i, "steps", STEPS, lines, file, checked, fail) for i, v in enumerate(top["steps"])]
    expect = [_entry(v, i, "expect", EXPECTATIONS, lines, file, checked, fail) for i, v in enumerate(top["expect"])]
    base = p.parent

    def rel(v: str | None) -> Path | None:
        return None if v is None else (base / v if not Path(v).is_absolute() else Path(v))

    sc = RehearsalScenario(path=p, name=top["name"] or p.stem, description=top["description"], mode=top["mode"],
                  profile=rel(top["profile"]), machine=rel(top["machine"]), controller=rel(top["controller"]),
                  rpm=top["rpm"], seed=top["seed"],
                  steps=[Step(i + 1, k, o, ln) for i, (k, o, ln) in enumerate(steps)],
                  expect=[Expectation(i + 1, k, o, ln) for i, (k, o, ln) in enumerate(expect)])
    for key in ("profile", "machine", "controller"):
        f = getattr(sc, key)
        if f is not None and not f.is_file():
            fail((key,), key, f"{top[key]!r}: file not found (relative to {base})")
    for st in sc.steps:
        if st.kind == "inject":
            plan = rel(st.options["plan"])
            if not plan.is_file():
                fail(("steps", st.index - 1, "inject", "plan"), f"{st.label}: plan",
                     f"{st.options['plan']!r}: file not found (relative to {base})")
            load_plan(plan)          # a bad plan fails here too, naming its own file and key
            st.options["plan"] = plan
    _check_feasible(sc, lines, fail)
    return sc


def _entry(value: Any, i: int, section: str, kinds: dict[str, Map], lines: _Lines, file: str, checked, fail):
    what = "step" if section == "steps" else "expect"
    path = (section, i)
    if isinstance(value, str):
        kind, opts = value, {}
    elif isinstance(value, dict) and len(value) == 1:
        kind, opts = next(iter(value.items()))
        path = path + (kind,)
    else:
        fail(path, f"{what} {i + 1}", "expected a name or a one-key mapping 'name: {options}' "
                                      f"(allowed: {', '.join(kinds)})")
    if kind not in kinds:
        fail(path, f"{what} {i + 1}", f"unknown {'step' if what == 'step' else 'expectation'} {kind!r} "
                                      f"(allowed: {', '.join(kinds)})")
    where = f"{what} {i + 1} '{kind}'"
    opts = checked(kinds[kind], opts if opts is not None else {}, path, where)
    return kind, opts, lines.line(path) or 0


def _check_feasible(sc: RehearsalScenario, lines: _Lines, fail) -> None:
    """Cross-checks: rehearsals that cannot run or expectations that cannot hold."""
    def at(st) -> tuple:
        return ("steps", st.index - 1)

    if sc.steps[0].kind != "bring_up":
        fail(at(sc.steps[0]), sc.steps[0].label, "the first step must be 'bring_up' (nothing is on the bus before)")
    seen: dict[str, Step] = {}
    for st in sc.steps:
        if st.kind == "bring_up" and st.index != 1:
            fail(at(st), st.label, "'bring_up' may only be the first step")
        if st.name in seen:
            fail(at(st), st.label, f"step name {st.name!r} is used twice (first by {seen[st.name].label})")
        seen[st.name] = st
        if st.kind == "set_gains":
            o = st.options
            values = [k for k in ("kp", "ki", "kd", "epsilon_counts", "from_count") if o[k] is not None]
            if not values:
                fail(at(st), st.label, "gives no value to set (kp, ki, kd, epsilon_counts, from_count)")
            if o["fixed"] and o["segment"] is not None:
                fail(at(st), st.label, "give either segment (piecewise) or fixed: true, not both")
            if not o["fixed"] and o["segment"] is None:
                fail(at(st), st.label, "needs segment (a piecewise gain segment index) or fixed: true")
            if o["fixed"] and o["from_count"] is not None:
                fail(at(st), f"{st.label}: from_count", "the fixed gains have no from_count (segments only)")
            if o["segment"] == 0 and o["from_count"] not in (None, 0):
                fail(at(st), f"{st.label}: from_count", f"{o['from_count']}: segment 0 starts at the index (0)")
    stood = next((s for s in sc.steps if s.kind == "wait_crank_stop"), None)
    if stood is not None:
        for st in sc.steps[stood.index:]:
            if st.kind not in ("stop", "fault_reset"):
                fail(at(st), st.label, f"follows {stood.label}: the crank stands, so only 'stop' or 'fault_reset' "
                                       "can follow")
    runs = [s for s in sc.steps if s.kind == "run"]
    expected_faults = [e for e in sc.expect if e.kind == "fault"]
    for e in sc.expect:
        path = ("expect", e.index - 1, e.kind)
        o = e.options
        if e.kind == "dwell_accuracy":
            if not runs:
                fail(path, e.label, "there is no 'run' step: no dwell is run to measure")
            scope = runs
            if o["step"] is not None:
                st = sc.step(o["step"])
                if st is None:
                    fail(path + ("step",), f"{e.label}: step", f"{o['step']!r} is not a step of this scenario "
                                                               f"(steps: {', '.join(s.name for s in sc.steps)})")
                if st.kind != "run":
                    fail(path + ("step",), f"{e.label}: step", f"{o['step']!r} is a '{st.kind}' step; dwell "
                                                               "accuracy needs a 'run' step")
                scope = [st]
            total = sum(s.options["cycles"] for s in scope)
            if o["skip_cycles"] >= total:
                fail(path + ("skip_cycles",), f"{e.label}: skip_cycles",
                     f"{o['skip_cycles']} is not below the {total} cycle(s) run: nothing would be measured")
        elif e.kind == "crank_stop":
            st = sc.step(o["after"])
            if st is None:
                fail(path + ("after",), f"{e.label}: after", f"{o['after']!r} is not a step of this scenario "
                                                             f"(steps: {', '.join(s.name for s in sc.steps)})")
            if stood is None or stood.index < st.index:
                fail(path, e.label, f"needs a 'wait_crank_stop' step after {st.label}")
        elif e.kind == "no_fault" and expected_faults:
            fail(path, e.label, f"contradicts {expected_faults[0].label}, which expects a fault")
        elif e.kind == "fault":
            st = sc.step(o["after"])
            if st is None:
                fail(path + ("after",), f"{e.label}: after", f"{o['after']!r} is not a step of this scenario "
                                                             f"(steps: {', '.join(s.name for s in sc.steps)})")
            if not any(s.index >= st.index for s in sc.steps if s.kind in ("run", "wait_crank_stop")) \
                    and st.kind != "run":
                fail(path + ("after",), f"{e.label}: after", f"no 'run' step follows {st.label}: the press is "
                                                             "not watched after it")
