"""The run's own check of its spec agrees with the nodes' option ranges, so a
value the plant would refuse after start-up is refused before anything starts."""

from __future__ import annotations

import argparse

import pytest

from core.cliargs import MAX_DEADLINE_MS, deadline_ms_arg
from core.schema import ConfigError
from rig.run import RunSpec, check_spec


@pytest.mark.parametrize("ms", [0.5, 200.0, 120_000.0, MAX_DEADLINE_MS])
def test_a_deadline_the_plant_takes_passes_the_run_check(tmp_path, ms):
    check_spec(RunSpec(runs_dir=tmp_path, deadline_ms=ms))
    assert deadline_ms_arg(f"{ms:g}") == ms


@pytest.mark.parametrize("ms", [0.0, -1.0, MAX_DEADLINE_MS * 2])
def test_a_deadline_out_of_range_is_refused_before_the_run(tmp_path, ms):
    with pytest.raises(ConfigError, match="--deadline-ms"):
        check_spec(RunSpec(runs_dir=tmp_path, deadline_ms=ms))
    with pytest.raises(argparse.ArgumentTypeError):
        deadline_ms_arg(f"{ms:g}")
    assert not any(tmp_path.iterdir())
