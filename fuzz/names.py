"""The fuzz targets' names (fuzz/targets.py ``TARGETS``), importable without importing the code under test."""

TARGETS = ("firmware", "plant", "hub", "ipc", "image", "machine", "profile", "controller", "inject_plan",
           "scenario", "sweep")

#: what the coverage-guided engine instruments for each target: the packages of the code under test.  Not the
#: harness (fuzz/) nor the checkers (rig/invariants.py): their branches are no coverage of the target, and an
#: instrumented line costs several times an uninstrumented one on every input.
INSTRUMENT = {
    "firmware": ("firmware", "bus"),
    "plant": ("plant", "bus"),
    "hub": ("bus",),
    "ipc": ("bus",),
    "image": ("firmware",),
    "machine": ("core",),
    "profile": ("core",),
    "controller": ("core", "firmware.config", "firmware.params"),
    "inject_plan": ("core", "bus.inject"),
    "scenario": ("core", "rig.scenario", "bus.inject"),
    "sweep": ("core", "rig.sweep", "bus.inject"),
}
