"""Fuzzing harness (`make fuzz`, `python -m fuzz`): hostile input for every parser and node.

fuzz/targets.py holds the targets (firmware node, plant node and
amplifier, hub protocol parser, press_ipc receive path, table-image loader,
YAML loaders), fuzz/engine.py the engines (atheris, coverage guided; a
seeded random one) and the per-input checks, fuzz/snapshot.py the cheap
reset of a node between inputs.  Findings become files in
tests/fuzz_corpus/<target>/, which the fast tier replays.  Results:
docs/fuzzing.md.
"""
