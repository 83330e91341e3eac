"""press replay: a run's recorded log through the lockstep firmware again --
no difference with the controller it was recorded with; a changed gain
shows where the commands first differ."""

import json
import subprocess
import sys

import pytest
import yaml

from core.config import REPO_ROOT
from rig.replay import replay
from rig.run import RunSpec, execute
from core.schema import ConfigError

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    run_dir, s = execute(RunSpec(name="rec", runs_dir=root, cycles=0.7, seed=7, progress=False, plots=False),
                         log=lambda x: None)
    assert s["status"] == "completed", s.get("reason")
    return run_dir


def test_replay_of_a_run_has_no_difference(recorded):
    res = replay(recorded / "bus.log")
    assert res.identical, res.report()
    assert res.commands_logged == res.commands_replayed == 7000
    assert res.commands_differing == 0 and res.first is None
    assert res.status_logged == res.status_replayed and res.status_differing == 0
    assert res.config == str(recorded / "config" / "controller.yaml")


def test_changed_gain_reports_the_first_difference(recorded, tmp_path):
    raw = yaml.safe_load((recorded / "config" / "controller.yaml").read_text())
    assert raw["pid"]["segments"][1]["from_count"] == 6300
    raw["pid"]["segments"][1]["kp"] = 3.5             # segment 1: from crank count 6300 (mid-dwell)
    changed = tmp_path / "changed.yaml"
    changed.write_text(yaml.safe_dump(raw))
    res = replay(recorded / "bus.log", config=changed)
    assert not res.identical
    first = res.first
    assert first is not None and first.crank_count >= 6300          # nothing differs before the new gain applies
    assert "TargetPosition" in first.fields
    assert res.commands_identical >= 6300 and res.commands_differing > 0
    # the first difference is the earliest one, and every command before it is identical
    assert first.index == min(d.index for d in res.differences)
    assert res.commands_identical >= first.index
    assert first.revolution is not None
    assert res.max_target_diff_cu > 0
    text = res.report()
    assert f"first difference: ServoCommand #{first.index + 1}" in text and "DIFFERENT" in text


def test_cli_exit_status_and_json(recorded, tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "rig.cli", "replay", str(recorded / "bus.log"), "--json", str(out)],
                       capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "result: identical" in r.stdout
    assert json.loads(out.read_text())["identical"] is True
    raw = yaml.safe_load((recorded / "config" / "controller.yaml").read_text())
    raw["pid"]["segments"][1]["ki"] = 0.25
    changed = tmp_path / "c.yaml"
    changed.write_text(yaml.safe_dump(raw))
    r = subprocess.run([sys.executable, "-m", "rig.cli", "replay", str(recorded / "bus.log"), "--config", str(changed)],
                       capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert r.returncode == 1 and "first difference: ServoCommand #" in r.stdout and "DIFFERENT" in r.stdout


def test_missing_log_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="log file not found"):
        replay(tmp_path / "nope.log")


def test_replay_with_the_stock_controller_file_warns_about_auto_start(recorded):
    from firmware.config import DEFAULT_CONTROLLER

    res = replay(recorded / "bus.log", config=DEFAULT_CONTROLLER)
    assert any("auto_start is False here, True in the run" in w for w in res.warnings), res.warnings
    assert not any("pid." in w for w in res.warnings)
    assert "warning: " in res.report()
    assert replay(recorded / "bus.log").warnings == []           # the run's own copy: nothing to say
