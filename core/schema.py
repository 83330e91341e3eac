"""Declarative validation of YAML configuration files.

Every configuration file of the project (machine, profile, controller, bus,
scenario) is described by a schema built from the node types below.  Loading
walks the parsed YAML against the schema and fails on the *first* problem with
one message that names the file, the key path and what is allowed:

    config/press.yaml: servo.max_torque_nm: 5000.0 is out of range
    (allowed 0.1 .. 1000 N*m)

There are no silent defaults for machine data: a key is either required, or
the schema marks it optional and states the default it takes.  Unknown keys
are errors (a misspelt key would otherwise be ignored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import re

import yaml


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads YAML 1.2 floats such as ``1.0e6`` (YAML 1.1,
    PyYAML's default, needs a signed exponent and would return a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or holds a bad value."""

    def __init__(self, file: str | Path, path: str, message: str):
        self.file = str(file)
        self.key_path = path
        self.detail = message
        where = f"{self.file}: {path}" if path else self.file
        super().__init__(f"{where}: {message}")


_MISSING = object()


def _fmt(v: float) -> str:
    if isinstance(v, float) and (v == int(v)) and abs(v) < 1e15:
        return str(int(v))
    return f"{v:g}"


@dataclass(frozen=True)
class Node:
    """Base schema node."""

    doc: str = ""
    optional: bool = False
    default: Any = _MISSING

    def check(self, value: Any, file: str, path: str) -> Any:  # pragma: no cover
        raise NotImplementedError


@dataclass(frozen=True)
class Num(Node):
    """A real number with an inclusive allowed range and a unit."""

    lo: float = -math.inf
    hi: float = math.inf
    unit: str = ""
    integer: bool = False

    def allowed(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        kind = "integer" if self.integer else "number"
        if math.isinf(self.lo) and math.isinf(self.hi):
            return f"any {kind}{unit}"
        if math.isinf(self.hi):
            return f"{kind} >= {_fmt(self.lo)}{unit}"
        if math.isinf(self.lo):
            return f"{kind} <= {_fmt(self.hi)}{unit}"
        return f"{kind} {_fmt(self.lo)} .. {_fmt(self.hi)}{unit}"

    def check(self, value: Any, file: str, path: str) -> Any:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, path, f"expected a {self.allowed()}, got {type(value).__name__} {value!r}")
        if self.integer and not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(file, path, f"expected an integer ({self.allowed()}), got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(file, path, f"{value!r} is not finite (allowed {self.allowed()})")
        if not (self.lo <= value <= self.hi):
            raise ConfigError(file, path, f"{value!r} is out of range (allowed {self.allowed()})")
        return int(value) if self.integer else float(value)


def Int(lo: float = -math.inf, hi: float = math.inf, unit: str = "", **kw: Any) -> Num:
    return Num(lo=lo, hi=hi, unit=unit, integer=True, **kw)


@dataclass(frozen=True)
class Bool(Node):
    def check(self, value: Any, file: str, path: str) -> Any:
        if not isinstance(value, bool):
            raise ConfigError(file, path, f"expected true or false, got {value!r}")
        return value


@dataclass(frozen=True)
class Str(Node):
    choices: tuple[str, ...] = ()

    def check(self, value: Any, file: str, path: str) -> Any:
        if not isinstance(value, str):
            allowed = f" (allowed: {', '.join(self.choices)})" if self.choices else ""
            raise ConfigError(file, path, f"expected a string{allowed}, got {type(value).__name__} {value!r}")
        if self.choices and value not in self.choices:
            raise ConfigError(file, path, f"{value!r} is not allowed (allowed: {', '.join(self.choices)})")
        return value


@dataclass(frozen=True)
class Map(Node):
    """A mapping with a fixed set of keys (unknown keys are errors)."""

    fields: Mapping[str, Node] = field(default_factory=dict)

    def check(self, value: Any, file: str, path: str) -> Any:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(file, path or "(top level)", f"expected a mapping, got {type(value).__name__}")
        out: dict[str, Any] = {}
        for key in value:
            if key not in self.fields:
                known = ", ".join(self.fields)
                raise ConfigError(file, _join(path, str(key)), f"unknown key (allowed keys here: {known})")
        for key, node in self.fields.items():
            sub = _join(path, key)
            if key in value:
                out[key] = node.check(value[key], file, sub)
            elif node.optional:
                out[key] = node.default if node.default is not _MISSING else None
            else:
                what = node.allowed() if isinstance(node, Num) else type(node).__name__.lower()
                raise ConfigError(file, sub, f"missing required key ({what})")
        return out


@dataclass(frozen=True)
class List(Node):
    item: Node = field(default_factory=Node)
    min_len: int = 0
    max_len: int = 1_000_000

    def check(self, value: Any, file: str, path: str) -> Any:
        if not isinstance(value, list):
            raise ConfigError(file, path, f"expected a list, got {type(value).__name__}")
        if not (self.min_len <= len(value) <= self.max_len):
            raise ConfigError(
                file, path, f"has {len(value)} entries (allowed {self.min_len} .. {self.max_len})"
            )
        return [self.item.check(v, file, f"{path}[{i}]") for i, v in enumerate(value)]


@dataclass(frozen=True)
class Check(Node):
    """Wrap a node with a cross-field rule: ``rule(value)`` returns an error
    message (with its own key path suffix as ``(suffix, message)``) or None."""

    inner: Node = field(default_factory=Node)
    rule: Callable[[Any], tuple[str, str] | None] | None = None

    def check(self, value: Any, file: str, path: str) -> Any:
        out = self.inner.check(value, file, path)
        if self.rule is not None:
            problem = self.rule(out)
            if problem is not None:
                suffix, message = problem
                raise ConfigError(file, _join(path, suffix), message)
        return out


def _join(path: str, key: str) -> str:
    if not path:
        return key
    if key.startswith("["):
        return path + key
    return f"{path}.{key}"


def read_yaml(file: str | Path) -> Any:
    """Parse a YAML file, turning every I/O or syntax problem into ConfigError."""
    p = Path(file)
    text = read_text(p)
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        line, problem = yaml_problem(exc, text)
        where = f"line {line}, column {problem[1]}: " if line else ""
        raise ConfigError(p, "", f"not valid YAML: {where}{problem[0]}") from None


def read_text(p: Path) -> str:
    """The file's UTF-8 text; a missing, unreadable or non-UTF-8 file is a ConfigError."""
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(p, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(p, "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(p, "", f"not UTF-8 text: byte {exc.object[exc.start]:#04x} at offset {exc.start} "
                                 f"({exc.reason})") from None


def yaml_problem(exc: yaml.YAMLError, text: str) -> tuple[int | None, tuple[str, int]]:
    """(line, (problem on one line, column)) of a YAML error; line None when unknown."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None)
    if isinstance(exc, yaml.reader.ReaderError):        # a character YAML does not allow
        pos = exc.position
        line = text.count("\n", 0, pos) + 1
        col = pos - (text.rfind("\n", 0, pos) + 1) + 1
        ch = exc.character
        what = f"#x{ch:04x}" if isinstance(ch, int) else repr(ch)
        return line, (f"character {what} is not allowed ({exc.reason})", col)
    msg = " ".join(str(problem if problem else exc).split())
    if mark is None:
        return None, (msg, 0)
    return mark.line + 1, (msg, mark.column + 1)


def load(file: str | Path, schema: Node, *, data: Any = _MISSING) -> Any:
    """Read ``file`` (or validate ``data`` as if it came from ``file``)."""
    raw = read_yaml(file) if data is _MISSING else data
    return schema.check(raw, str(file), "")


def increasing(values: Sequence[float]) -> int | None:
    """Index of the first element that is not strictly greater than its
    predecessor, or None."""
    for i in range(1, len(values)):
        if not values[i] > values[i - 1]:
            return i
    return None
