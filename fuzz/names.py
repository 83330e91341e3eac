"""The fuzz targets' names (fuzz/targets.py ``TARGETS``), importable without importing the code under test."""

TARGETS = ("firmware", "plant", "hub", "ipc", "image", "machine", "profile", "controller", "inject_plan",
           "scenario", "sweep")
