"""Sweep files (config/sweeps/*.yaml): schema, validation and expansion into cases.

A sweep file names the base files (machine, profile, controller; paths
relative to the sweep file, default the shipped ones), the sweep ``seed``,
``cycles`` per case (``skip_cycles`` of them not counted), the ``outputs``, the
``yield`` criterion and the ``parameters``.  Each parameter is one of

    grid:    {from: A, to: B, steps: N}     N evenly spaced values, A and B included
    values:  [v1, v2, ...]                  a list
    uniform: {low: A, high: B}              Monte Carlo: uniform draw
    normal:  {mean: M, sd: S, clip: [A, B]} Monte Carlo: normal draw, clipped (clip
                                            optional when M +- 6 S is inside the range)

and names what it changes: a key path into one of the files
(``machine.ballscrew.backlash_mm``, ``controller.pid.segments[0].kp``,
``profile.…``: rig/sweep/overrides.py), ``rpm`` (the crank speed: the image is
planned for it and the plant runs at it), ``load.peak_kn`` / ``load.onset_mm``
(the forming load: machine.workpiece.peak_force_kn / top_surface_mm) or
``faults`` (values only: ``none`` or ``{firmware: PLAN, plant: PLAN}``,
bus/inject/ plans).  Every value -- grid ends, list entries, distribution
bounds -- is checked by the target file's own schema node (the error names the
sweep file, the key path and the allowed range), and every expanded case's
files pass their whole schemas, before any case runs.

Expansion: the cross product of the grid and list parameters (in file order,
the last varying fastest) times ``samples`` Monte Carlo draws; case i has the
seed ``SeedSequence(seed, spawn_key=(i,))`` (two 32-bit words, 63 bits kept),
drawn from in file order by ``numpy.random.default_rng(case seed)``; the
case seed is also the plant noise seed (unless ``noise_seed`` fixes one) and
the injectors' seed.  A case is a self-contained, JSON-able dict (the merged
file contents, not paths, so a remote worker needs no files) with a content
hash (``hash``) that identifies it for ``--resume``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus.inject import plan_from_data
from core.config import load_machine, load_profile
from core.schema import ConfigError, Int, List, Map, Node, Num, Str, load, read_yaml
from firmware.config import load_controller

from . import overrides as ov
from .case import dbc

OUTPUTS = ("dwell_max", "truth_error", "peak_torque", "torque_clamp", "flywheel_drop", "faults")
YIELD_METRICS = ("dwell_max_counts", "truth_max_counts")
ALIASES = {"load.peak_kn": "machine.workpiece.peak_force_kn", "load.onset_mm": "machine.workpiece.top_surface_mm"}
SPECIAL = ("rpm", "faults")
MAX_CASES = 100_000
#: the fields of a case that determine its result (its hash)
HASHED = ("seed", "noise_seed", "inject_seed", "cycles", "skip_cycles", "rpm", "machine", "profile", "controller",
          "faults", "values")


class _Any(Node):
    def check(self, value: Any, file: str, path: str) -> Any:
        return value


def _one_kind(p: dict) -> str | None:
    given = [k for k in ("grid", "values", "uniform", "normal") if p[k] is not None]
    if len(given) != 1:
        return "needs exactly one of grid, values, uniform, normal" + (f" (got {', '.join(given)})" if given else "")
    return None


_PARAM = Map(fields={
    "grid": Map(optional=True, fields={"from": Num(), "to": Num(), "steps": Int(lo=1, hi=10000)}),
    "values": List(optional=True, item=_Any(), min_len=1, max_len=10000),
    "uniform": Map(optional=True, fields={"low": Num(), "high": Num()}),
    "normal": Map(optional=True, fields={"mean": Num(), "sd": Num(lo=0.0),
                                         "clip": List(optional=True, item=Num(), min_len=2, max_len=2)}),
    "doc": Str(optional=True, default=""),
})


class _Params(Node):
    def check(self, value: Any, file: str, path: str) -> Any:
        if not isinstance(value, dict) or not value:
            raise ConfigError(file, path, "expected a mapping of at least one parameter (key path: grid/values/"
                                          "uniform/normal)")
        out = {}
        for k, v in value.items():
            out[str(k)] = _PARAM.check(v, file, f"{path}.{k}")
            problem = _one_kind(out[str(k)])
            if problem:
                raise ConfigError(file, f"{path}.{k}", problem)
        return out


SWEEP_SCHEMA = Map(fields={
    "name": Str(optional=True, default=None),
    "description": Str(optional=True, default=""),
    "seed": Int(lo=0, hi=(1 << 63) - 1),
    "cycles": Int(lo=1, hi=100, unit="cycles"),
    "skip_cycles": Int(lo=0, hi=99, unit="cycles", optional=True, default=0),
    "samples": Int(lo=1, hi=MAX_CASES, optional=True, default=1),
    "noise_seed": Int(lo=0, hi=(1 << 63) - 1, optional=True, default=None),
    "machine": Str(optional=True, default=None),
    "profile": Str(optional=True, default=None),
    "controller": Str(optional=True, default=None),
    "parameters": _Params(),
    "outputs": List(item=Str(choices=OUTPUTS), min_len=1, max_len=len(OUTPUTS), optional=True,
                    default=list(OUTPUTS)),
    "yield": Map(optional=True, default={"metric": "dwell_max_counts", "max_counts": 1.0}, fields={
        "metric": Str(choices=YIELD_METRICS, optional=True, default="dwell_max_counts"),
        "max_counts": Num(lo=0.0, hi=1e6, unit="counts", optional=True, default=1.0),
    }),
})


@dataclass
class Param:
    key: str                 # as written (the results column)
    kind: str                # grid | values | uniform | normal
    spec: dict
    target: ov.Target | None  # None for rpm and faults
    axis: list = field(default_factory=list)   # grid / values: the values (faults: labels)
    plans: list = field(default_factory=list)  # faults: per value {firmware: raw, plant: raw, paths}

    @property
    def random(self) -> bool:
        return self.kind in ("uniform", "normal")

    @property
    def integer(self) -> bool:
        return self.target is not None and isinstance(self.target.node, Num) and self.target.node.integer


@dataclass
class Sweep:
    path: Path
    name: str
    seed: int
    cycles: int
    skip_cycles: int
    samples: int
    noise_seed: int | None
    outputs: list[str]
    yield_metric: str
    yield_max: float
    files: dict[str, Path]
    params: list[Param]
    cases: list[dict]
    raw: dict

    @property
    def grid_params(self) -> list[Param]:
        return [p for p in self.params if not p.random]


def case_seed(seed: int, index: int) -> int:
    a, b = np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(2, dtype=np.uint32)
    return ((int(a) << 32) | int(b)) & ((1 << 63) - 1)


def case_hash(case: dict) -> str:
    blob = json.dumps({k: case[k] for k in HASHED}, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _rpm_node() -> Num:
    inner = ov.schema_of("profile").inner
    return inner.fields["crank_speed_rpm"]


def _check_param(p: Param, file: str, base: dict, sweep_dir: Path) -> None:
    where = f"parameters.{p.key}"
    node = p.target.node if p.target is not None else (_rpm_node() if p.key == "rpm" else None)
    if p.key == "faults":
        if p.kind != "values":
            raise ConfigError(file, where, "faults take a list of values (none, or {firmware: PLAN, plant: PLAN})")
        for i, v in enumerate(p.spec["values"]):
            label, plans = _fault_value(v, file, f"{where}.values[{i}]", sweep_dir)
            p.axis.append(label)
            p.plans.append(plans)
        return
    if p.kind in ("uniform", "normal") and not isinstance(node, Num):
        raise ConfigError(file, where, f"a {p.kind} draw needs a number (allowed: {ov.describe(node)}); use values")
    if p.kind == "grid":
        g = p.spec["grid"]
        if not isinstance(node, Num):
            raise ConfigError(file, where, f"a grid needs a number (allowed: {ov.describe(node)}); use values")
        a = node.check(g["from"], file, f"{where}.grid.from")
        b = node.check(g["to"], file, f"{where}.grid.to")
        if g["steps"] == 1 and a != b:
            raise ConfigError(file, f"{where}.grid.steps", "1 step needs from == to (allowed integer 2 .. 10000 "
                                                            "for a range)")
        vals = [float(v) for v in np.linspace(a, b, g["steps"])]
        if node.integer:
            if any(abs(v - round(v)) > 1e-9 for v in vals):
                raise ConfigError(file, f"{where}.grid", f"{a:g} .. {b:g} in {g['steps']} steps is not integer "
                                                         f"(allowed {node.allowed()})")
            vals = [int(round(v)) for v in vals]
        else:
            vals = [round(v, 12) for v in vals]
        p.axis = vals
    elif p.kind == "values":
        p.axis = [node.check(v, file, f"{where}.values[{i}]") for i, v in enumerate(p.spec["values"])]
        if len(set(map(repr, p.axis))) != len(p.axis):
            raise ConfigError(file, f"{where}.values", "lists a value twice")
    elif p.kind == "uniform":
        u = p.spec["uniform"]
        lo = node.check(u["low"], file, f"{where}.uniform.low")
        hi = node.check(u["high"], file, f"{where}.uniform.high")
        if not lo < hi:
            raise ConfigError(file, f"{where}.uniform.high", f"{hi!r} must be above low {lo!r}")
    else:
        n = p.spec["normal"]
        node.check(n["mean"], file, f"{where}.normal.mean")
        if n["clip"] is not None:
            lo = node.check(n["clip"][0], file, f"{where}.normal.clip[0]")
            hi = node.check(n["clip"][1], file, f"{where}.normal.clip[1]")
            if not lo < hi:
                raise ConfigError(file, f"{where}.normal.clip[1]", f"{hi!r} must be above clip[0] {lo!r}")
        else:
            for sign in (-1, 1):
                edge = n["mean"] + sign * 6 * n["sd"]
                if not node.lo <= edge <= node.hi:
                    raise ConfigError(file, f"{where}.normal", f"mean {n['mean']:g} {'-+'[sign > 0]} 6 sd = {edge:g} "
                                      f"leaves the allowed {node.allowed()}: give a clip: [lo, hi] inside it")


def _fault_value(v: Any, file: str, where: str, sweep_dir: Path) -> tuple[str, dict]:
    if v is None or v == "none":
        return "none", {}
    if not isinstance(v, dict) or not v or set(v) - {"firmware", "plant"}:
        raise ConfigError(file, where, f"expected none or a mapping {{firmware: PLAN, plant: PLAN}}, got {v!r}")
    plans, label = {}, []
    for node_name in ("firmware", "plant"):
        if node_name not in v:
            continue
        path = (sweep_dir / str(v[node_name])).resolve() if not Path(str(v[node_name])).is_absolute() \
            else Path(str(v[node_name]))
        raw = read_yaml(path)
        plan = plan_from_data(raw, str(path), dbc())
        for i, r in enumerate(plan.rules):
            if r.after_trigger is not None:
                raise ConfigError(path, f"rules[{i}].after_trigger", "nothing triggers a rule in a sweep (allowed: "
                                  "no after_trigger; place the fault with start / start_s)")
        plans[node_name] = {"path": str(path), "rules": raw if isinstance(raw, list) else raw.get("rules", [])}
        label.append(f"{node_name}:{path.stem}")
    return "+".join(label), plans


def load_sweep(path: str | Path, name: str | None = None, max_cases: int = MAX_CASES) -> Sweep:
    """Read, validate and expand a sweep file; every error is a ConfigError.
    ``max_cases``: the most cases a sweep may expand to (a smaller bound for
    the fuzzer, which validates sweeps of a few cases)."""
    path = Path(path)
    raw = read_yaml(path)
    s = load(path, SWEEP_SCHEMA, data=raw)
    file = str(path)
    here = path.resolve().parent
    files = ov.default_files()
    for kind in ov.KINDS:
        if s[kind] is not None:
            files[kind] = (here / s[kind]) if not Path(s[kind]).is_absolute() else Path(s[kind])
    # the base files must load as they are
    load_machine(files["machine"]), load_profile(files["profile"]), load_controller(files["controller"])
    base = ov.load_bases(files)
    if s["skip_cycles"] >= s["cycles"]:
        raise ConfigError(file, "skip_cycles", f"{s['skip_cycles']} must be below cycles {s['cycles']} "
                                               f"(allowed integer 0 .. {s['cycles'] - 1})")

    params: list[Param] = []
    targets: dict[str, str] = {}
    for key, spec in s["parameters"].items():
        kind = next(k for k in ("grid", "values", "uniform", "normal") if spec[k] is not None)
        target = None
        if key not in SPECIAL:
            target = ov.resolve(ALIASES.get(key, key), base, file, f"parameters.{key}")
            if target.key in targets:
                raise ConfigError(file, f"parameters.{key}", f"changes {target.key} as parameter "
                                                             f"{targets[target.key]} does")
            targets[target.key] = key
            if target.kind == "profile" and target.tokens == ("crank_speed_rpm",):
                raise ConfigError(file, f"parameters.{key}", "use the parameter rpm (it plans the image and runs "
                                                             "the plant at the speed)")
        p = Param(key=key, kind=kind, spec=spec, target=target)
        _check_param(p, file, base, here)
        params.append(p)

    axes = [p for p in params if not p.random]
    n_combo = math.prod(len(p.axis) for p in axes)
    n = n_combo * s["samples"]
    if n > max_cases:
        raise ConfigError(file, "parameters", f"expands to {n} cases (allowed 1 .. {max_cases})")

    sweep = Sweep(path=path, name=name or s["name"] or path.stem, seed=s["seed"], cycles=s["cycles"],
                  skip_cycles=s["skip_cycles"], samples=s["samples"], noise_seed=s["noise_seed"],
                  outputs=list(s["outputs"]), yield_metric=s["yield"]["metric"],
                  yield_max=float(s["yield"]["max_counts"]), files=files, params=params, cases=[], raw=raw)
    width = max(4, len(str(n - 1)))
    validated: dict[str, set] = {k: set() for k in ov.KINDS}
    for combo_i, combo in enumerate(itertools.product(*[range(len(p.axis)) for p in axes])):
        for sample in range(s["samples"]):
            i = combo_i * s["samples"] + sample
            sweep.cases.append(_case(sweep, i, width, dict(zip((p.key for p in axes), combo)), base, file,
                                     validated))
    return sweep


def _case(sw: Sweep, i: int, width: int, pick: dict[str, int], base: dict, file: str, validated: dict) -> dict:
    seed = case_seed(sw.seed, i)
    rng = np.random.default_rng(seed)
    values: dict[str, Any] = {}
    sets: list[tuple[ov.Target, Any]] = []
    rpm = None
    faults = None
    for p in sw.params:
        if p.random:
            if p.kind == "uniform":
                v = float(rng.uniform(p.spec["uniform"]["low"], p.spec["uniform"]["high"]))
            else:
                nrm = p.spec["normal"]
                v = float(rng.normal(nrm["mean"], abs(nrm["sd"])))     # sd -0.0 passes lo=0 but numpy refuses it
                if nrm["clip"] is not None:
                    v = min(max(v, nrm["clip"][0]), nrm["clip"][1])
            v = int(round(v)) if p.integer else v
        else:
            j = pick[p.key]
            v = p.axis[j]
            if p.key == "faults":
                faults = {"label": v, **p.plans[j]} if p.plans[j] else None
        values[p.key] = v
        if p.key == "rpm":
            rpm = float(v)
        elif p.target is not None:
            sets.append((p.target, v))
    merged = {}
    for kind in ov.KINDS:
        mine = [(t, v) for t, v in sets if t.kind == kind]
        raw = ov.apply(base[kind], mine) if mine else base[kind]
        if kind == "profile" and rpm is not None:
            raw = {**raw, "crank_speed_rpm": rpm}
        if mine or (kind == "profile" and rpm is not None):
            key = json.dumps(raw, sort_keys=True, default=str)
            if key not in validated[kind]:
                try:
                    ov.validate(kind, raw, f"{sw.files[kind]}")
                except ConfigError as exc:
                    raise ConfigError(file, "parameters", f"case {i} (seed {seed}, {_show(values)}) makes "
                                      f"{exc.file}: {exc.key_path}: {exc.detail}") from None
                validated[kind].add(key)
        merged[kind] = raw
    case = {
        "index": i, "id": f"c{i:0{width}d}", "seed": seed,
        "noise_seed": sw.noise_seed if sw.noise_seed is not None else seed, "inject_seed": seed,
        "cycles": sw.cycles, "skip_cycles": sw.skip_cycles, "rpm": rpm, "faults": faults, "values": values,
        **merged,
        "yield": {"metric": sw.yield_metric, "max_counts": sw.yield_max}, "outputs": list(sw.outputs),
        "sets": [(t.key, v) for t, v in sets],
    }
    case["hash"] = case_hash(case)
    return case


def _show(values: dict) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in values.items())
