"""Generated bad (and good) configuration files: the `bad configuration` fault scenario.

``invalid(kind, rng)`` takes the shipped file of a kind (``machine``
config/press.yaml, ``profile`` config/profiles/sheet_forging.yaml,
``controller`` config/controller.yaml) and breaks exactly one thing, chosen
by walking its schema (rig/config.py, firmware/config.py) next to the data:

* a number out of its range (just beyond a bound, or far beyond it),
* a value of the wrong type (a string, a bool, a list, a mapping, null),
* an integer key given a fraction, a string not among its choices,
* an unknown key, a missing required key.

The file is written to disk and loaded with the project's own loader (for
the controller also converted to firmware parameters, as `press firmware`
does); the load must fail with a ``ConfigError`` whose message starts with
the file name and the key path and says what is allowed: the range (with its
unit), the choices, "true or false", the keys allowed there, or that a
required key is missing.  ``valid(kind, rng)`` redraws one number inside its
range, away from the keys that cross-field rules tie together; it must load.
``run_campaign`` does both for every kind (`press faults`); the tests drive
the same functions from hypothesis.
"""

from __future__ import annotations

import copy
import math
import random
import re
import tempfile
from pathlib import Path
from typing import Any

import yaml

from core.schema import Bool, Check, ConfigError, List, Map, Num, Str
from firmware.config import CONTROLLER_SCHEMA, DEFAULT_CONTROLLER, build_params, load_controller
from core.config import (
    DEFAULT_MACHINE, DEFAULT_PROFILE, MACHINE_SCHEMA_CHECKED, PROFILE_SCHEMA, load_machine, load_profile,
)

KINDS = ("machine", "profile", "controller")

#: Keys that cross-field rules tie to others: a valid redraw avoids them.
RULE_KEYS = {
    "machine": ("servo.", "servo_command.slider_", "crank_drive.supply_hz", "crank_drive.motor_poles",
                "crank_drive.motor_rated_speed_rpm", "workpiece.top_surface_mm", "workpiece.full_depth_mm",
                "crank_encoder.", "simulation.start_crank_pulse", "safety.", "linkage.", "as_built.",
                "ballscrew.lead_mm", "amplifier.command_conflict"),
    "profile": ("via_points", "dwells", "window_deg", "crank_speed_rpm", "segments", "return_blend_deg",
                "servo_limits", "revision", "forming_load"),
    "controller": ("pid.", "supervisor.e2e.", "supervisor.sensor_timeout"),
}


def _kind(kind: str):
    if kind == "machine":
        return DEFAULT_MACHINE, MACHINE_SCHEMA_CHECKED, load_machine
    if kind == "profile":
        return DEFAULT_PROFILE, PROFILE_SCHEMA, load_profile
    if kind == "controller":
        return DEFAULT_CONTROLLER, CONTROLLER_SCHEMA, lambda p: build_params(load_controller(p), source=str(p))
    raise ValueError(kind)


def _unwrap(node):
    while isinstance(node, Check):
        node = node.inner
    return node


def _join(path: str, key) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


def walk(schema, data, path: str = ""):
    """(path, keys, node, value) of every node under ``schema`` present in ``data``."""
    node = _unwrap(schema)
    yield path, node, data
    if isinstance(node, Map) and isinstance(data, dict):
        for key, sub in node.fields.items():
            if key in data:
                yield from ((p, n, v) for p, n, v in walk(sub, data[key], _join(path, key)))
    elif isinstance(node, List) and isinstance(data, list):
        for i, v in enumerate(data):
            yield from walk(node.item, v, _join(path, i))


def _set(data, path_keys: list, value) -> None:
    d = data
    for k in path_keys[:-1]:
        d = d[k]
    if value is _DELETE:
        del d[path_keys[-1]]
    else:
        d[path_keys[-1]] = value


_DELETE = object()


def _keys(path: str) -> list:
    out: list = []
    for part in path.replace("]", "").split("."):
        name, *idx = part.split("[")
        if name:
            out.append(name)
        out += [int(i) for i in idx]
    return out


def _beyond(node: Num, rng: random.Random) -> Any:
    sides = [s for s in ("lo", "hi") if math.isfinite(getattr(node, s))]
    side = rng.choice(sides)
    bound = getattr(node, side)
    far = rng.random() < 0.5
    if node.integer:
        d = rng.randint(1, 10 ** 6) if far else 1
    else:
        d = abs(bound) * rng.uniform(0.5, 100) + 1.0 if far else max(abs(bound) * 1e-6, 1e-9) * rng.uniform(1, 10)
    return (bound - d) if side == "lo" else (bound + d)


def invalid(kind: str, rng: random.Random) -> tuple[dict, str, str, list[str]]:
    """(data, key path, what was broken, texts the error message must contain)."""
    base_file, schema, _ = _kind(kind)
    data = yaml.safe_load(Path(base_file).read_text())
    nodes = [(p, n, v) for p, n, v in walk(schema, data) if p]
    choice = rng.random()
    maps = [(p, n, v) for p, n, v in [("", _unwrap(schema), data)] + nodes if isinstance(n, Map) and isinstance(v, dict)]
    if choice < 0.12:                                   # unknown key
        p, n, v = rng.choice(maps)
        key = rng.choice(["spare", "colour", "max_torque", "gain", "typo_key"])
        _set(data, _keys(p) + [key], 1.0) if p else data.__setitem__(key, 1.0)
        return data, _join(p, key), "unknown key", ["unknown key", "allowed keys here"]
    if choice < 0.22:                                   # missing required key
        cands = [(p, n) for p, n, v in nodes if not n.optional and "[" not in p.rsplit(".", 1)[-1]]
        p, n = rng.choice(cands)
        _set(data, _keys(p), _DELETE)
        want = ["missing required key"] + ([n.allowed()] if isinstance(n, Num) else [])
        return data, p, "missing key", want
    leaves = [(p, n, v) for p, n, v in nodes if isinstance(n, (Num, Str, Bool))]
    p, n, v = rng.choice(leaves)
    if isinstance(n, Num) and (choice < 0.7) and (math.isfinite(n.lo) or math.isfinite(n.hi)):
        bad = _beyond(n, rng)
        _set(data, _keys(p), bad)
        return data, p, "out of range", ["is out of range", f"allowed {n.allowed()}"]
    if isinstance(n, Num) and n.integer and rng.random() < 0.3:
        _set(data, _keys(p), float(v) + 0.5)
        return data, p, "fraction for an integer", ["expected an integer", n.allowed()]
    if isinstance(n, Str) and n.choices and rng.random() < 0.5:
        _set(data, _keys(p), "not-" + rng.choice(n.choices))
        return data, p, "not a choice", ["is not allowed"] + list(n.choices)
    wrong = rng.choice(["fast", True, [1, 2], {"a": 1}, None]) if not isinstance(n, Str) else rng.choice(
        [5, 2.5, True, [1], None])
    if isinstance(n, Bool) and isinstance(wrong, bool):
        wrong = "yes"
    if isinstance(n, Num) and isinstance(wrong, str) is False and isinstance(wrong, (int, float)) and not isinstance(
            wrong, bool):
        wrong = "fast"
    _set(data, _keys(p), wrong)
    want = {Num: lambda: ["expected a", n.allowed()], Bool: lambda: ["expected true or false"],
            Str: lambda: ["expected a string"] + list(n.choices)}[type(n)]()
    return data, p, "wrong type", want


def valid(kind: str, rng: random.Random) -> tuple[dict, str]:
    """(data, key path) with one free number redrawn inside its range."""
    base_file, schema, _ = _kind(kind)
    data = yaml.safe_load(Path(base_file).read_text())
    free = [(p, n, v) for p, n, v in walk(schema, data)
            if isinstance(n, Num) and p and not any(p.startswith(r) for r in RULE_KEYS[kind])
            and math.isfinite(n.lo) and math.isfinite(n.hi)]
    if not free:
        return data, ""
    p, n, v = rng.choice(free)
    val = rng.randint(int(n.lo), int(n.hi)) if n.integer else rng.uniform(n.lo, n.hi)
    _set(data, _keys(p), val)
    return data, p


def load_file(kind: str, data: dict, directory: Path, name: str) -> tuple[Path, Exception | None]:
    _, _, loader = _kind(kind)
    f = directory / name
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        loader(f)
    except ConfigError as exc:
        return f, exc
    return f, None


def check_invalid(kind: str, rng: random.Random, directory: Path, name: str) -> tuple[bool, str]:
    """Write one broken file and load it: (the error was right, the message)."""
    data, path, what, want = invalid(kind, rng)
    f, exc = load_file(kind, data, directory, name)
    if exc is None:
        return False, f"{f}: {path} ({what}) was accepted"
    msg = str(exc)
    # the message names the file, the line the key is on, the key path and what is allowed
    # (a missing key: the line of the mapping it is missing from)
    parts = [x for x in re.split(r"[.\[]", path) if x]
    if "missing required key" in msg:
        parts = parts[:-1]
    if not parts:
        return msg.startswith(f"{f}: {path}") and all(w in msg for w in want), msg
    ok = exc.line is not None and msg.startswith(f"{f}:{exc.line}: {path}") and all(w in msg for w in want)
    if ok and not parts[-1].endswith("]"):
        ok = parts[-1] in f.read_text().splitlines()[exc.line - 1]
    return ok, msg


def check_valid(kind: str, rng: random.Random, directory: Path, name: str) -> tuple[bool, str]:
    data, path = valid(kind, rng)
    f, exc = load_file(kind, data, directory, name)
    return exc is None, (str(exc) if exc else f"{f}: {path} accepted")


def run_campaign(seed: int = 1, per_file: int = 60) -> dict:
    rng = random.Random(seed)
    rep = {"invalid": 0, "invalid_ok": 0, "valid": 0, "valid_ok": 0, "failures": [], "example": None}
    with tempfile.TemporaryDirectory(prefix="badconfig-") as tmp:
        d = Path(tmp)
        for kind in KINDS:
            for i in range(per_file):
                ok, msg = check_invalid(kind, rng, d, f"{kind}-{i}.yaml")
                rep["invalid"] += 1
                rep["invalid_ok"] += ok
                if not ok:
                    rep["failures"].append(msg)
                elif rep["example"] is None or (kind == "machine" and "out of range" in msg and "kind" not in rep):
                    rep["example"] = msg.replace(str(d) + "/", "")
                    if "out of range" in msg:
                        rep["kind"] = kind
            for i in range(per_file // 3):
                ok, msg = check_valid(kind, rng, d, f"{kind}-valid-{i}.yaml")
                rep["valid"] += 1
                rep["valid_ok"] += ok
                if not ok:
                    rep["failures"].append(msg)
    rep.pop("kind", None)
    return rep
