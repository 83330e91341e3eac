"""Key-path overrides of the configuration files, validated by their own schemas.

A key path names one leaf of the machine, profile or controller file:
``machine.as_built.crank_radius_mm``, ``controller.pid.segments[1].from_count``,
``profile.crank_speed_rpm``.  ``resolve(path)`` walks the file's schema
(core.schema nodes: ``Check`` -> its inner node, ``Map`` -> the field, ``List``
-> the item, whose index must exist in the base file) to the leaf node, so a
value is checked exactly as the loader would check it, and an error names the
key path and the allowed range.  ``apply(raw, sets)`` writes values into a deep
copy of the parsed file; ``validate(kind, raw, where)`` runs the whole-file
schema (cross-field rules included) on the result.

`press sweep` uses it for every parameter of a sweep file and `press run
--set KEY=VALUE` for the command that reruns one case.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, MACHINE_SCHEMA_CHECKED, PROFILE_SCHEMA
from core.schema import Bool, Check, ConfigError, List, Map, Node, Num, Str, read_yaml
from firmware.config import CONTROLLER_SCHEMA, DEFAULT_CONTROLLER

KINDS = ("machine", "profile", "controller")
_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def default_files() -> dict[str, Path]:
    return {"machine": Path(DEFAULT_MACHINE), "profile": Path(DEFAULT_PROFILE), "controller": Path(DEFAULT_CONTROLLER)}


def schema_of(kind: str) -> Node:
    if kind == "machine":
        return MACHINE_SCHEMA_CHECKED
    if kind == "profile":
        return PROFILE_SCHEMA
    return CONTROLLER_SCHEMA


@dataclass(frozen=True)
class Target:
    """A resolved key path: the file kind, the path inside it and its leaf node."""

    kind: str
    tokens: tuple            # str keys and int indexes
    node: Node

    @property
    def key(self) -> str:
        return self.kind + "." + inner_key(self.tokens)


def inner_key(tokens) -> str:
    out = ""
    for t in tokens:
        out += f"[{t}]" if isinstance(t, int) else (("." if out else "") + t)
    return out


def parse_tokens(text: str, where: str, key: str) -> list:
    tokens: list = []
    for part in text.split("."):
        m = _TOKEN.fullmatch(part)
        if not m:
            raise ConfigError(where, key, f"{text!r} is not a key path (form: section.key or section.list[0].key)")
        tokens.append(m.group(1))
        tokens += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return tokens


def resolve(path: str, base: dict[str, Any], where: str, key: str | None = None) -> Target:
    """The leaf of ``path`` (``machine.…``, ``profile.…``, ``controller.…``);
    ``base`` holds the parsed base files by kind (for list lengths)."""
    key = path if key is None else key
    kind, _, rest = path.partition(".")
    if kind not in KINDS or not rest:
        raise ConfigError(where, key, "unknown parameter (allowed: rpm, load.peak_kn, load.onset_mm, faults, or a key "
                                      "path machine.…, profile.…, controller.… into those files)")
    tokens = parse_tokens(rest, where, key)
    node: Node = schema_of(kind)
    data: Any = base.get(kind)
    walked: list = []
    for t in tokens:
        while isinstance(node, Check):
            node = node.inner
        here = f"{kind}.{inner_key(walked)}" if walked else kind
        if isinstance(node, Map):
            if not isinstance(t, str) or t not in node.fields:
                raise ConfigError(where, key, f"{here} has no key {t!r} in its schema (allowed keys here: "
                                              f"{', '.join(node.fields)})")
            node = node.fields[t]
            data = data.get(t) if isinstance(data, dict) else None
        elif isinstance(node, List):
            n = len(data) if isinstance(data, list) else 0
            if not isinstance(t, int) or not 0 <= t < n:
                raise ConfigError(where, key, f"{here} is a list of {n} entries in the base file (allowed index "
                                              f"0 .. {n - 1})")
            node = node.item
            data = data[t]
        else:
            raise ConfigError(where, key, f"{here} is a value, it has no key {t!r}")
        walked.append(t)
    while isinstance(node, Check):
        node = node.inner
    if not isinstance(node, (Num, Str, Bool)):
        raise ConfigError(where, key, f"{path} is a {type(node).__name__.lower()}, not a single value "
                                      "(name one of its keys)")
    return Target(kind, tuple(tokens), node)


def describe(node: Node) -> str:
    if isinstance(node, Num):
        return node.allowed()
    if isinstance(node, Str):
        return ", ".join(node.choices) if node.choices else "a string"
    return "true or false"


def apply(raw: dict, sets: list[tuple[Target, Any]]) -> dict:
    """A deep copy of ``raw`` with every (target, value) written in."""
    out = copy.deepcopy(raw)
    for target, value in sets:
        d = out
        for t in target.tokens[:-1]:
            d = d[t]
        d[target.tokens[-1]] = value
    return out


def validate(kind: str, raw: dict, where: str) -> dict:
    """The whole-file schema on an overridden file (``where`` names it in errors)."""
    return schema_of(kind).check(raw, where, "")


def load_bases(files: dict[str, Path]) -> dict[str, dict]:
    return {k: read_yaml(p) for k, p in files.items()}


# -- press run --set KEY=VALUE ------------------------------------------------------

def parse_sets(items: list[str], files: dict[str, Path]) -> list[tuple[Target, Any]]:
    """``--set machine.key=value`` strings -> validated (target, value); the
    overridden files must pass their whole schemas too."""
    bases = load_bases(files)
    out = []
    for i, text in enumerate(items):
        if "=" not in text:
            raise ConfigError("--set", "", f"{text!r} is not KEY=VALUE (e.g. machine.ballscrew.backlash_mm=0.01)")
        path, raw = text.split("=", 1)
        path = path.strip()
        target = resolve(path, bases, "--set", path)
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        out.append((target, target.node.check(value, "--set", path)))
    for kind in KINDS:
        mine = [(t, v) for t, v in out if t.kind == kind]
        if mine:
            validate(kind, apply(bases[kind], mine), f"--set ({kind} {files[kind]})")
    return out


def write_overridden(sets: list[tuple[Target, Any]], files: dict[str, Path], dest: Path) -> dict[str, Path]:
    """Write each overridden file into ``dest`` (same base name); returns the
    new paths by kind (only the kinds that were overridden)."""
    dest.mkdir(parents=True, exist_ok=True)
    out = {}
    for kind in KINDS:
        mine = [(t, v) for t, v in sets if t.kind == kind]
        if not mine:
            continue
        raw = apply(read_yaml(files[kind]), mine)
        p = dest / Path(files[kind]).name
        lines = "".join(f"#   {t.key} = {v!r}\n" for t, v in mine)
        p.write_text(f"# {files[kind]} with --set overrides:\n{lines}" + yaml.safe_dump(raw, sort_keys=False))
        out[kind] = p
    return out
