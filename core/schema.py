"""Declarative validation of YAML configuration files.

Every configuration file of the project (machine, profile, controller, bus,
scenario) is described by a schema built from the node types below.  Loading
walks the parsed YAML against the schema and fails on the *first* problem with
one message that names the file, the line, the key path and what is allowed:

    config/press.yaml:42: servo.max_torque_nm: 5000.0 is out of range
    (allowed 0.1 .. 1000 N*m)

The line comes from the YAML parser's marks: ``read_yaml`` keeps the line of
every key and list item (``Marked``), and ``load`` puts the line of the
longest key path it knows in front of the message.  An unknown key or a
string outside its choices names the closest allowed spelling
(``difflib.get_close_matches``: "did you mean ...").

There are no silent defaults for machine data: a key is either required, or
the schema marks it optional and states the default it takes.  Unknown keys
are errors (a misspelt key would otherwise be ignored).
"""

from __future__ import annotations

import contextlib
import copy
import difflib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import yaml


class _Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """SafeLoader that also reads YAML 1.2 floats such as ``1.0e6`` (YAML 1.1,
    PyYAML's default, needs a signed exponent and would return a string).
    libyaml's parser when PyYAML was built with it (the wheels are; about four
    times faster on the machine file), the pure-Python one otherwise: the
    resolvers and constructors are the same Python classes either way."""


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


def one_line(text: str) -> str:
    """``text`` with line breaks and other control characters escaped
    (``\\n``, ``\\x07``): what a file held, echoed in an error, cannot
    break the error's one line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or holds a bad value.
    One line by construction: the key path and the message have their
    control characters escaped (``one_line``), whatever value they quote."""

    def __init__(self, file: str | Path, path: str, message: str, line: int | None = None):
        self.file = str(file)
        path, message = one_line(str(path)), one_line(str(message))
        self.key_path = path
        self.detail = message
        self.line = line
        where = f"{self.file}:{line}" if line else self.file
        where = f"{where}: {path}" if path else where
        super().__init__(f"{where}: {message}")

    def at_line(self, line: int | None) -> "ConfigError":
        """The same error with the file's line number (None: unchanged)."""
        if line is None or self.line is not None:
            return self
        return ConfigError(self.file, self.key_path, self.detail, line)


def did_you_mean(word: str, allowed: Iterable[str]) -> str:
    """``"did you mean 'x'? "`` for the closest allowed spelling, else ``""``."""
    close = difflib.get_close_matches(str(word), [str(a) for a in allowed], n=1, cutoff=0.6)
    return f"did you mean {close[0]!r}? " if close else ""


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
            hint = did_you_mean(value, self.choices)
            raise ConfigError(file, path, f"{value!r} is not allowed ({hint}allowed: {', '.join(self.choices)})")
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
                hint = did_you_mean(key, self.fields)
                raise ConfigError(file, _join(path, str(key)), f"unknown key ({hint}allowed keys here: {known})")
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


class Marked:
    """Parsed YAML and the line of each key path (``"a.b[0].c"`` -> 1-based line)."""

    __slots__ = ("data", "lines")

    def __init__(self, data: Any, lines: dict[str, int]):
        self.data = data
        self.lines = lines

    def line_of(self, path: str) -> int | None:
        """The line of ``path`` or of its longest known prefix (None: not known)."""
        while True:
            if path in self.lines:
                return self.lines[path]
            if not path:
                return None
            cut = max(path.rfind("."), path.rfind("["))
            path = path[:cut] if cut > 0 else ""


def _marks(node: yaml.Node, path: str, out: dict[str, int]) -> None:
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            sub = _join(path, str(k.value))
            out.setdefault(sub, k.start_mark.line + 1)
            _marks(v, sub, out)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            sub = f"{path}[{i}]"
            out.setdefault(sub, v.start_mark.line + 1)
            _marks(v, sub, out)


def read_marked(file: str | Path) -> Marked:
    """Parse a YAML file keeping the line of every key; I/O and syntax problems are ConfigError
    (``file:LINE: not valid YAML (column C): problem``).  A text parsed before (the same
    characters) is not parsed a third time: a text parsed twice is kept (``PARSED_KEEP``
    texts, LRU) and handed out as deep copies (a caller may change what it gets)."""
    p = Path(file)
    text = read_text(p)
    seen = text in _parsed
    hit = _parsed.pop(text, None)
    if hit is not None:
        _parsed[text] = hit                     # the most recently used last
        return Marked(copy.deepcopy(hit.data), hit.lines)
    loader = None
    try:
        loader = _Loader(text)                  # the reader checks every character here
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        line, (problem, col) = yaml_problem(exc, text)
        if line is not None:
            raise ConfigError(p, "", f"not valid YAML (column {col}): {problem}", line=line) from None
        raise ConfigError(p, "", f"not valid YAML: {problem}") from None
    finally:
        if loader is not None:
            loader.dispose()
    lines: dict[str, int] = {}
    if node is not None:
        _marks(node, "", lines)
    if len(_parsed) >= PARSED_KEEP:
        del _parsed[next(iter(_parsed))]        # the least recently used
    # kept from the second time a text is parsed: a text read once (a fuzzer's input) costs no copy
    _parsed[text] = Marked(copy.deepcopy(data), lines) if seen else None
    return Marked(data, lines)


#: parses kept by read_marked (text -> Marked, or None: parsed once), least recently used first
PARSED_KEEP = 32
_parsed: dict[str, Marked] = {}


def read_yaml(file: str | Path) -> Any:
    """Parse a YAML file, turning every I/O or syntax problem into ConfigError."""
    return read_marked(file).data


def read_text(p: Path) -> str:
    """The file's UTF-8 text; a missing, unreadable or non-UTF-8 file is a ConfigError.
    A path given to ``overlay`` is served from memory (same decoding, same errors)."""
    try:
        raw = _overlay.get(str(p))
        if raw is not None:
            return raw.decode("utf-8")
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(p, "", "file not found") from None
    except IsADirectoryError:
        raise ConfigError(p, "", "is a directory, not a YAML file") from None
    except OSError as exc:
        raise ConfigError(p, "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(p, "", f"not UTF-8 text: byte {exc.object[exc.start]:#04x} at offset {exc.start} "
                                 f"({exc.reason})") from None


_overlay: dict[str, bytes] = {}


@contextlib.contextmanager
def overlay(path: str | Path, raw: bytes):
    """Within the block, ``read_text(path)`` -- so every loader -- reads ``raw``
    instead of the disk: a file's bytes go through the loaders' own decode,
    parse and validate path without being written (the fuzzers)."""
    key = str(path)
    _overlay[key] = raw
    try:
        yield Path(path)
    finally:
        _overlay.pop(key, None)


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
    """Read ``file`` (or validate ``data`` as if it came from ``file``); errors carry the line."""
    if data is not _MISSING:
        return schema.check(data, str(file), "")
    marked = read_marked(file)
    try:
        return schema.check(marked.data, str(file), "")
    except ConfigError as exc:
        if exc.file != str(file):
            raise
        raise exc.at_line(marked.line_of(exc.key_path)) from None


def increasing(values: Sequence[float]) -> int | None:
    """Index of the first element that is not strictly greater than its
    predecessor, or None."""
    for i in range(1, len(values)):
        if not values[i] > values[i - 1]:
            return i
    return None
