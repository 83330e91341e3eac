"""Integer arithmetic only, no allocation, no clock in the interrupt path.

1. Syntax (AST) of the ISR's modules: no float literal, no true division,
   no float()/complex()/round() call, no import of math, time, random,
   decimal or fractions.
2. The tick-path functions build no container: no list/dict/set/tuple
   display (unpacking targets aside), comprehension, f-string, lambda, and
   call no constructor (list, dict, bytes, ...).
3. A long run through every state keeps every integer state value within
   int32, and allocates nothing that stays (tracemalloc).
"""

import ast
import dataclasses
import inspect
import tracemalloc
from pathlib import Path

import pytest

import firmware
from firmware import faults, fixed, isr, pid, supervisor, telemetry
from firmware.fixed import INT32_MAX, INT32_MIN

ISR_MODULES = [fixed, pid, isr, supervisor, faults, telemetry]
TICK_PATH = [
    (isr.Isr, "on_sensor_frame"),
    (pid.Pid, "step"),
    (pid.Pid, "fade"),
    (pid.Pid, "start"),
    (supervisor.Supervisor, "latch"),
    (faults.FaultRegistry, "latch"),
]
FORBIDDEN_IMPORTS = {"math", "time", "random", "decimal", "fractions", "datetime", "cmath", "statistics"}
FORBIDDEN_CALLS = {"float", "complex", "round", "list", "dict", "set", "tuple", "bytes", "bytearray", "str",
                   "frozenset", "sorted", "reversed", "enumerate", "zip", "map", "filter", "print", "open",
                   "format", "repr", "array", "memoryview", "range"}


def _tree(mod):
    return ast.parse(Path(mod.__file__).read_text())


@pytest.mark.parametrize("mod", ISR_MODULES, ids=lambda m: m.__name__)
def test_module_has_integer_arithmetic_only(mod):
    bad = []
    for node in ast.walk(_tree(mod)):
        if isinstance(node, ast.Constant) and isinstance(node.value, (float, complex)):
            bad.append(f"line {node.lineno}: float literal {node.value!r}")
        if isinstance(node, (ast.BinOp, ast.AugAssign)) and isinstance(node.op, ast.Div):
            bad.append(f"line {node.lineno}: true division")
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in {"float", "complex", "round"}:
            bad.append(f"line {node.lineno}: {node.func.id}() call")
        if isinstance(node, ast.Import):
            bad += [f"line {node.lineno}: import {a.name}" for a in node.names if a.name.split(".")[0] in FORBIDDEN_IMPORTS]
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in FORBIDDEN_IMPORTS:
            bad.append(f"line {node.lineno}: from {node.module} import")
    assert not bad, f"{mod.__name__}: " + "; ".join(bad)


def _function_node(cls, name):
    src = Path(inspect.getsourcefile(cls)).read_text()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.ClassDef) and node.name == cls.__name__:
            for f in node.body:
                if isinstance(f, ast.FunctionDef) and f.name == name:
                    return f
    raise AssertionError(f"{cls.__name__}.{name} not found")


@pytest.mark.parametrize("cls,name", TICK_PATH, ids=lambda x: getattr(x, "__name__", x))
def test_tick_path_builds_no_container(cls, name):
    fn = _function_node(cls, name)
    bad = []
    for node in ast.walk(fn):
        if isinstance(node, (ast.List, ast.Dict, ast.Set, ast.ListComp, ast.DictComp, ast.SetComp,
                             ast.GeneratorExp, ast.JoinedStr, ast.Lambda)):
            bad.append(f"line {node.lineno}: {type(node).__name__}")
        if isinstance(node, ast.Tuple) and not isinstance(node.ctx, ast.Store):
            bad.append(f"line {node.lineno}: tuple display")
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
            bad.append(f"line {node.lineno}: {node.func.id}() call")
        if isinstance(node, ast.Starred) and not isinstance(node.ctx, ast.Store):
            bad.append(f"line {node.lineno}: star-args")
    assert not bad, f"{cls.__name__}.{name}: " + "; ".join(bad)


def _int_state(obj):
    wide = getattr(type(obj), "INT64_CONSTANTS", ())
    for name in type(obj).__slots__:
        v = getattr(obj, name)
        if name in wide:
            assert isinstance(v, int) and -(1 << 62) <= v < (1 << 62), name
            continue
        if isinstance(v, int):       # bools are ints too
            yield name, v
        elif isinstance(v, list) and all(isinstance(x, int) for x in v):
            for i, x in enumerate(v):
                yield f"{name}[{i}]", x


def _assert_int32(isr_obj):
    for obj in (isr_obj, isr_obj.pid, isr_obj.sup, isr_obj.faults):
        for name, v in _int_state(obj):
            assert INT32_MIN <= v <= INT32_MAX, f"{type(obj).__name__}.{name} = {v}"
    assert 0 <= isr_obj.ring.head < isr_obj.ring.capacity and 0 <= isr_obj.ring.written <= INT32_MAX


def test_run_through_every_state_stays_int32_and_allocates_nothing():
    from tests.firmware.test_firmware_isr import IMAGE, Driver, controller
    from firmware.supervisor import ARMED, CMD_RESET, CMD_START, FAULT, RUNNING

    isr_obj, check = controller()
    d = Driver(isr_obj, check, 5000)
    isr_obj.on_servo_position(IMAGE.uc[5000], d.t)
    seen = set()

    def run(ticks, offset):
        for i in range(ticks):
            d.heartbeat()
            d.tick(offset=offset + (i % 3) - 1)
            seen.add(isr_obj.sup.state)
            _assert_int32(isr_obj)

    run(20, 0)
    d.run_state(ARMED)
    run(50, 0)
    isr_obj.sup.on_operator(CMD_START, 0, d.t)
    run(3000, -8)                       # the interlock closes the loop on the first tick                       # through the window, both segments
    d.tick(offset=400)                  # encoder jump -> FAULT
    run(20, 400)
    isr_obj.sup.on_operator(CMD_RESET, 0, d.t)
    isr_obj.sup.on_operator(CMD_START, 0, d.t)
    run(200, 400)
    assert {0, ARMED, RUNNING, FAULT} <= seen

    # allocation: after warm-up, many ticks leave no memory behind
    run(500, -8)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for i in range(3000):
        d.tick(offset=-8 + (i % 3) - 1)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename")
                if s.traceback[0].filename.startswith(str(Path(firmware.__file__).parent)))
    # Python's ints are objects: the state holds a few dozen of them, whose
    # replacements may differ in size by a few bytes.  Anything kept per
    # tick (a record, a list) would be >= 3000 x 28 bytes.
    assert grown < 1024, f"firmware code kept {grown} bytes after 3000 ticks"
