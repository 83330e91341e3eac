"""The fuzzers' regression corpus and a short seeded run of every target.

tests/fuzz_corpus/<target>/<name>: inputs the fuzzers found (a violation or
an escaped exception), replayed through the same target (fuzz/targets.py):
each must now pass.  An input is a byte string the target decodes into
frames, datagrams or file mutations, so a change to a target's decoding
invalidates its corpus: regenerate it (docs/fuzzing.md).
"""

from __future__ import annotations

import functools
import random
from pathlib import Path

import pytest

from fuzz.targets import TARGETS, Finding, make

CORPUS = Path(__file__).resolve().parents[1] / "fuzz_corpus"
FILES = sorted(p for p in CORPUS.glob("*/*") if p.is_file() and p.suffix not in (".txt", ".md"))
#: inputs that reproduce a defect whose fix is not merged yet (they must fail until it is)
PENDING: set[str] = set()


@functools.lru_cache(maxsize=None)
def target(name: str):
    return make(name)


def _id(p: Path) -> str:
    return f"{p.parent.name}/{p.name}"


def test_the_corpus_is_not_empty():
    assert len(FILES) >= 10
    assert {p.parent.name for p in FILES} <= set(TARGETS)


@pytest.mark.parametrize("path", FILES, ids=_id)
def test_corpus_input_passes(path):
    if _id(path) in PENDING:
        with pytest.raises(Finding, match="enabled_outside_soft_limits"):
            target(path.parent.name)(path.read_bytes())
        return
    target(path.parent.name)(path.read_bytes())


@pytest.mark.parametrize("name", list(TARGETS))
def test_seeded_inputs_find_nothing(name):
    t = target(name)
    rng = random.Random(f"fast-tier:{name}")
    for _ in range(25):
        t(rng.randbytes(rng.randint(0, 400)))


@pytest.mark.parametrize("name", ["firmware", "plant"])
def test_the_per_input_reset_is_exact(name):
    t = target(name)
    rng = random.Random(f"reset:{name}")
    for _ in range(8):
        data = rng.randbytes(rng.randint(50, 400))
        out = []
        for _ in range(2):
            try:
                t(data)
            except Finding as exc:
                out.append(str(exc))
            out.append(t.digest())
        assert out[: len(out) // 2] == out[len(out) // 2:]


def test_the_firmware_target_reaches_every_supervisor_state():
    t = target("firmware")
    rng = random.Random("states")
    for _ in range(60):
        try:
            t(rng.randbytes(rng.randint(100, 800)))
        except Finding:
            pass
    reached = {k for k in t.stats()["states_reached"] if not k.startswith("any:")}
    assert reached == {"ARMED", "RUNNING", "FAULT", "INIT"}


@pytest.mark.parametrize("name", ["machine", "controller", "inject_plan", "scenario"])
def test_tree_mutation_lists_key_paths_again_whenever_the_shape_changed(name):
    """The tree mutator re-lists the key paths only after a change of shape;
    it must draw exactly what listing them before every mutation draws."""
    from fuzz.targets import Reader, _mutate_tree

    t = target(name)
    rng = random.Random(f"paths:{name}")
    for _ in range(300):
        data = rng.randbytes(rng.randint(0, 200))
        ra, rb = Reader(data), Reader(data)
        fast = _mutate_tree(t.base, ra, t.base_paths)
        ref = _mutate_tree(t.base, rb, relist=True)
        assert repr(fast) == repr(ref) and ra.i == rb.i


def test_a_text_input_is_served_from_memory_and_named_in_the_error():
    t = target("machine")
    before = set(t.file.parent.iterdir())
    rng = random.Random("text-mode")
    rejected = t.rejected
    for _ in range(40):
        t(b"\x00" + rng.randbytes(rng.randint(1, 200)))     # first draw 0: text mode
    assert t.by_mode["text"] >= 40 and t.rejected > rejected
    assert set(t.file.parent.iterdir()) == before and not t.file.exists()
