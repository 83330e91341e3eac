"""A new user's mistakes, typed as a user would: exit 2 before anything starts, one line, no traceback.

Each case runs ``press ...`` as a child process in a fresh directory and
checks the exit status, that stderr is exactly one line holding the option
or file (and line), the value and what is allowed, that no traceback is
printed and that nothing (``runs/``) is left behind.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, REPO_ROOT
from bus.transport import af_can_available

pytestmark = pytest.mark.slow


def press(cwd: Path, *argv: str, timeout: float = 60) -> tuple[int, str, str, float]:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    t = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "rig.cli", *argv], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=timeout)
    return r.returncode, r.stdout, r.stderr, time.monotonic() - t


def refused(tmp_path: Path, *argv: str, want: list[str], prefix: str | None = None) -> str:
    """Run; assert exit 2, one line on stderr containing every ``want``, no traceback, no runs/."""
    rc, out, err, _ = press(tmp_path, *argv)
    assert "Traceback" not in err + out, err
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith(prefix or f"press {argv[0]}: error: "), line
    for w in want:
        assert w in line, (w, line)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir()), \
        list((tmp_path / "runs").rglob("*"))
    return line


def test_run_with_a_missing_profile(tmp_path):
    refused(tmp_path, "run", "--profile", "nope.yaml", "--name", "x",
            want=["--profile", "nope.yaml", "file not found"])


@pytest.mark.parametrize("rpm", ["0", "-20", "500"])
def test_run_rpm_out_of_range(tmp_path, rpm):
    refused(tmp_path, "run", "--rpm", rpm, "--name", "x",
            want=["argument --rpm", f"{rpm} is out of range", "allowed 1 .. 120 r/min"])


def test_run_cycles_zero(tmp_path):
    line = refused(tmp_path, "run", "--cycles", "0", want=["argument --cycles", "0 is out of range", "above 0",
                                                            "at most 1000"])
    assert "0.0" not in line


def test_run_interface_typo(tmp_path):
    line = refused(tmp_path, "run", "-i", "socketcann", "--name", "x",
                   want=["-i/--interface", "'socketcann'", "did you mean 'socketcan", "socketcand", "virtual"])
    assert "usage:" not in line


@pytest.mark.parametrize("cmd", ["firmware", "plant", "record", "run", "rehearse"])
def test_every_subcommand_takes_any_interface_and_refuses_a_typo_alike(tmp_path, cmd):
    extra = [str(REPO_ROOT / "config/scenarios/sheet_forging_readiness.yaml")] if cmd == "rehearse" else []
    refused(tmp_path, cmd, *extra, "-i", "virtuall", want=["'virtuall' is not a python-can interface",
                                                            "did you mean 'virtual'", "press_ipc"])


@pytest.mark.skipif(af_can_available()[0], reason="this host has SocketCAN")
@pytest.mark.parametrize("cmd", ["run", "firmware", "record"])
def test_socketcan_without_af_can_names_the_channel_and_socketcan(tmp_path, cmd):
    extra = []
    if cmd == "firmware":        # an image that exists (rejected by its checks: the node would stay in INIT)
        (tmp_path / "some.img").write_bytes(b"not an image")
        extra = ["--image", "some.img"]
    refused(tmp_path, cmd, *extra, "-i", "socketcan", "-c", "vcan0",
            want=["vcan0", "SocketCAN", "AF_CAN", "press hub"])


def test_record_with_no_server_is_refused_at_once(tmp_path):
    # a port nothing listens on: bind one and close it again
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    rc, _, err, wall = press(tmp_path, "record", "-i", "socketcand", "--bus-kwargs", "host=127.0.0.1",
                             f"port={port}")
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"nothing listens at 127.0.0.1:{port}" in err and "press hub" in err
    assert wall < 9.5        # python-can alone retries for 10 s before it gives up


def test_firmware_with_a_missing_image_exits_instead_of_waiting_in_init(tmp_path):
    refused(tmp_path, "firmware", "--image", "missing.img", "-i", "virtual",
            want=["--image", "missing.img", "file not found", "press plan"])


def test_yaml_error_names_file_line_key_and_the_closest_key(tmp_path):
    text = DEFAULT_PROFILE.read_text()
    assert "\nsegments:" in text
    bad = tmp_path / "profile.yaml"
    bad.write_text(text.replace("\nsegments:", "\nsegmets:"))
    line_no = bad.read_text().splitlines().index(next(x for x in bad.read_text().splitlines()
                                                     if x.startswith("segmets:"))) + 1
    line = refused(tmp_path, "run", "--profile", str(bad), "--name", "y",
                   want=[f"{bad}:{line_no}: segmets: unknown key", "did you mean 'segments'?", "allowed keys here"])
    assert line


def test_machine_value_out_of_range_names_the_line(tmp_path):
    bad = tmp_path / "press.yaml"
    lines = DEFAULT_MACHINE.read_text().splitlines()
    i = next(n for n, x in enumerate(lines) if x.strip().startswith("max_torque_nm:"))
    lines[i] = re.sub(r"max_torque_nm:.*", "max_torque_nm: 5000.0", lines[i])
    bad.write_text("\n".join(lines) + "\n")
    refused(tmp_path, "plan", "--machine", str(bad), "--no-plots", "--out", str(tmp_path / "out"),
            want=[f"{bad}:{i + 1}: servo.max_torque_nm: 5000.0 is out of range", "allowed number 0.1 .. 3000 N*m"])


def test_refused_run_leaves_nothing_and_the_name_can_be_used_again(tmp_path):
    bad = tmp_path / "controller.yaml"
    good = (REPO_ROOT / "config/controller.yaml").read_text()
    bad.write_text(good.replace("mode:", "mod:", 1))
    refused(tmp_path, "run", "--controller-config", str(bad), "--name", "again", want=["mod: unknown key",
                                                                                       "did you mean 'mode'?"])
    assert not (tmp_path / "runs" / "again").exists()
    # the same name is not blocked: the next refusal is about the next mistake, not the directory
    refused(tmp_path, "run", "--name", "again", "--rpm", "0", want=["--rpm"])
    assert not (tmp_path / "runs" / "again").exists()


def test_controller_mode_one_spelling_with_a_hint(tmp_path):
    refused(tmp_path, "run", "--controller", "openloop", want=["'openloop' is not a controller mode",
                                                               "did you mean 'open_loop'?", "piecewise"])


def test_unknown_option_names_the_closest(tmp_path):
    refused(tmp_path, "run", "--rmp", "20", want=["unrecognized arguments: --rmp 20", "did you mean --rpm?"])


def test_plan_takes_profile_as_an_option_and_positionally(tmp_path):
    refused(tmp_path, "plan", "--profile", "nope.yaml", want=["argument --profile: nope.yaml: file not found"])
    refused(tmp_path, "plan", "nope.yaml", want=["nope.yaml: file not found"])


def test_timing_takes_the_nodes_rt_options(tmp_path):
    refused(tmp_path, "timing", "--rt-fifo", "100", want=["argument --rt-fifo", "100 is out of range", "0 .. 99"])


def test_timing_profile_is_checked_before_anything_starts(tmp_path):
    refused(tmp_path, "timing", "--profile", "nope.yaml", want=["argument --profile: nope.yaml: file not found"])
    (tmp_path / "bad.yaml").write_text("name: x\n")
    refused(tmp_path, "timing", "--profile", "bad.yaml", "--no-target",
            want=["bad.yaml", "crank_speed_rpm: missing required key"])


def test_version(tmp_path):
    rc, out, err, _ = press(tmp_path, "--version")
    assert rc == 0 and re.fullmatch(r"press \d+\.\d+\.\d+\S*\n", out), (out, err)


def test_replay_given_a_directory(tmp_path):
    refused(tmp_path, "replay", str(tmp_path), want=[str(tmp_path), "is a directory, not a file"])


def test_rehearse_port_in_use_or_with_an_interface(tmp_path):
    import socket
    scenario = str(REPO_ROOT / "config/scenarios/sheet_forging_readiness.yaml")
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    try:
        refused(tmp_path, "rehearse", scenario, "--port", str(port),
                want=[f"--port: {port}: already in use", "allowed: a free TCP port"])
    finally:
        s.close()
    refused(tmp_path, "rehearse", scenario, "--port", "29999", "-i", "virtual",
            want=["--port", "do not combine it with -i/-c"])
