"""Cheap reset of a node between fuzz inputs: ``Snapshot(root).restore()``.

Building a firmware node costs ~50 ms (E2E CRC tables, gain tables); a fuzz
input costs well under one.  So each target builds its nodes once and
snapshots them: ``Snapshot`` walks the object graph from ``root`` through
instance attributes (``__dict__`` and ``__slots__``), containers (dict, list,
tuple, set, deque) and bound methods, and keeps, for every object of the
project's packages (``PACKAGES``), the value of each attribute, and for every
mutable container reached a copy of its contents.  ``restore()`` puts every
attribute back and refills every container in place (so aliases stay
aliases); objects of ``FIXED_MODULES`` and frozen dataclasses are not
walked (immutable); random generators (``random.Random``, numpy's) get their state
back.  Byte buffers larger than ``BIG`` (the telemetry ring) keep their
contents: no control decision reads them back; a big ``array`` column is cut
back to its length (appends undone).

Contract: after ``restore()`` the graph behaves as it did when snapshotted;
the targets check this on their first inputs (each run twice, the outputs
compared: ``Target.self_check``).
"""

from __future__ import annotations

import array
import collections
import random
import types

import numpy as np

PACKAGES = ("firmware", "plant", "bus", "fuzz", "rig")
#: modules whose objects are fixed once built (generated packers, the DBC's checks): not walked
FIXED_MODULES = ("bus.codec", "bus.dbc")
BIG = 1 << 16
_SKIP_TYPES = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType)


def _ours(obj) -> bool:
    mod = type(obj).__module__ or ""
    if mod in FIXED_MODULES:
        return False
    dp = getattr(type(obj), "__dataclass_params__", None)
    if dp is not None and dp.frozen:
        return False            # immutable; an attribute holding it is restored by its owner
    return mod.split(".")[0] in PACKAGES


def _attrs(obj):
    names = []
    for cls in type(obj).__mro__:
        names.extend(getattr(cls, "__slots__", ()))
    out = {}
    for n in names:
        if n in ("__dict__", "__weakref__"):
            continue
        try:
            out[n] = object.__getattribute__(obj, n)
        except AttributeError:
            pass
    d = getattr(obj, "__dict__", None)
    if isinstance(d, dict):
        out.update(d)
    return out


class Snapshot:
    """The reachable state of ``root`` (module docstring)."""

    def __init__(self, root) -> None:
        self.objects: list[tuple[object, dict]] = []
        self.containers: list[tuple[object, object]] = []
        seen: set[int] = set()
        stack = [root]
        while stack:
            o = stack.pop()
            if id(o) in seen or o is None or isinstance(o, (int, float, str, bytes, bool, complex, range)):
                continue
            if isinstance(o, _SKIP_TYPES):
                continue
            seen.add(id(o))
            if isinstance(o, types.MethodType):
                stack.append(o.__self__)
            elif isinstance(o, dict):
                self.containers.append((o, dict(o)))
                stack.extend(o.values())
            elif isinstance(o, (list, collections.deque)):
                self.containers.append((o, list(o)))
                stack.extend(o)
            elif isinstance(o, set):
                self.containers.append((o, set(o)))
                stack.extend(o)
            elif isinstance(o, tuple):
                stack.extend(o)
            elif isinstance(o, bytearray):
                if len(o) <= BIG:
                    self.containers.append((o, bytes(o)))
            elif isinstance(o, array.array):
                self.containers.append((o, array.array(o.typecode, o) if len(o) * o.itemsize <= BIG else len(o)))
            elif isinstance(o, np.ndarray):
                if o.nbytes <= BIG and o.flags.writeable:
                    self.containers.append((o, o.copy()))
            elif isinstance(o, random.Random):
                self.containers.append((o, o.getstate()))
            elif isinstance(o, np.random.Generator):
                self.containers.append((o, o.bit_generator.state))
            elif _ours(o):
                a = _attrs(o)
                self.objects.append((o, a))
                stack.extend(a.values())

    def restore(self) -> None:
        setattr_ = object.__setattr__
        for o, a in self.objects:
            for k, v in a.items():
                setattr_(o, k, v)
        for c, v in self.containers:
            if isinstance(c, dict):
                c.clear()
                c.update(v)
            elif isinstance(c, bytearray):
                c[:] = v
            elif isinstance(c, array.array):
                if isinstance(v, int):
                    del c[v:]           # a big column: only appends are undone
                else:
                    c[:] = v
            elif isinstance(c, np.ndarray):
                c[...] = v
            elif isinstance(c, random.Random):
                c.setstate(v)
            elif isinstance(c, np.random.Generator):
                c.bit_generator.state = v
            elif isinstance(c, collections.deque):
                c.clear()
                c.extend(v)
            elif isinstance(c, set):
                c.clear()
                c.update(v)
            else:
                c[:] = v
