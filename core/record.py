"""Typed JSON records: dataclasses that are written as, and read back from, plain JSON objects.

A ``Record`` subclass is a dataclass whose fields are JSON values or other
records (``X``, ``X | None``).  ``to_dict()`` gives the fields in their
declared order (so the file keeps its key order), nested records as
objects; ``from_dict(d)`` builds the record from such an object: keys it
does not declare are kept in ``extra`` (read, never lost on a round trip),
keys it declares but the object lacks take the field's default.
``to_json`` / ``from_json`` are the same through a JSON string, ``load(path)``
reads a file (``None`` when it is missing or not JSON).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

R = TypeVar("R", bound="Record")


def _record_type(tp: Any) -> type | None:
    """The Record class in ``X`` or ``X | None`` (else None)."""
    if isinstance(tp, type) and issubclass(tp, Record):
        return tp
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            if isinstance(a, type) and issubclass(a, Record):
                return a
    return None


@dataclasses.dataclass
class Record:
    """Base of the typed JSON records (see the module docstring)."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "extra":
                continue
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, Record) else v
        out.update(getattr(self, "extra", None) or {})
        return out

    @classmethod
    def from_dict(cls: type[R], d: dict[str, Any]) -> R:
        hints = typing.get_type_hints(cls)
        kw: dict[str, Any] = {}
        names = set()
        for f in dataclasses.fields(cls):
            names.add(f.name)
            if f.name == "extra" or f.name not in d:
                continue
            v = d[f.name]
            sub = _record_type(hints[f.name])
            kw[f.name] = sub.from_dict(v) if sub is not None and isinstance(v, dict) else v
        rec = cls(**kw)
        rest = {k: v for k, v in d.items() if k not in names}
        if rest and "extra" in names:
            rec.extra = rest
        return rec

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), **kw)

    @classmethod
    def from_json(cls: type[R], text: str) -> R:
        return cls.from_dict(json.loads(text))

    @classmethod
    def load(cls: type[R], path: str | Path) -> R | None:
        try:
            return cls.from_json(Path(path).read_text())
        except (OSError, ValueError):
            return None
