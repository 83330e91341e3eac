"""press rehearse: scenario validation (file:line messages, nothing started),
the shipped scenarios against the emulated nodes, a deliberately failing
expectation, one role external (a firmware process the test starts itself),
the external side's heartbeat timeout, and a replay of a rehearsal log."""

import json
import re
import subprocess
import sys
import uuid
import xml.etree.ElementTree as ET

import can
import pytest

from bus import e2e
from bus.dbc import load_database
from bus.hub import Hub
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, REPO_ROOT
from rig.operator import OperatorStation
from rig.rehearsal import Options, rehearse
from rig.replay import replay
from rig.scenario import ScenarioError, load_scenario
from rig.session import ensure_image

SCENARIOS = sorted((REPO_ROOT / "config" / "scenarios").glob("*.yaml"))
PROFILE = DEFAULT_PROFILE


def press(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO_ROOT)


# -- validation: fails before anything runs ------------------------------------------

BAD = [
    ("steps:\n  - bring_up\n  - arm\n  - run:\n      cycles: -1\n",
     r":5: step 3 'run': cycles: -1 is out of range \(allowed integer 1 \.\. 1000 cycles\)"),
    ("steps:\n  - bring_up\n  - jump: {height: 2}\n", r":3: step 2: unknown step 'jump' \(allowed: bring_up, arm"),
    ("steps:\n  - bring_up\n  - set_mode: {mode: pid, speed: 3}\n",
     r":3: step 2 'set_mode': speed: unknown key \(allowed keys here: name, at_count, mode, timeout_s\)"),
    ("steps:\n  - bring_up\n  - set_mode: {mode: fast}\n",
     r":3: step 2 'set_mode': mode: 'fast' is not allowed \(allowed: open_loop, p, pd, pid, piecewise\)"),
    ("steps:\n  - arm\n", r":2: step 1 'arm': the first step must be 'bring_up'"),
    ("steps:\n  - bring_up\n  - run: {cycles: 2, name: a}\nexpect:\n  - dwell_accuracy: {max_counts: 1, skip_cycles: 2}\n",
     r":5: expect 1 'dwell_accuracy': skip_cycles: 2 is not below the 2 cycle\(s\) run"),
    ("steps:\n  - bring_up\n  - run: {cycles: 1}\nexpect:\n  - dwell_accuracy: {max_counts: 1, step: nope}\n",
     r":5: expect 1 'dwell_accuracy': step: 'nope' is not a step of this scenario"),
    ("steps:\n  - bring_up\n  - arm\nexpect:\n  - dwell_accuracy: {max_counts: 1}\n",
     r":5: expect 1 'dwell_accuracy': there is no 'run' step"),
    ("steps:\n  - bring_up\n  - run: {cycles: 1, name: a}\nexpect:\n  - no_fault\n"
     "  - fault: {name: sensor_timeout, after: a, within_ms: 5}\n",
     r":5: expect 1 'no_fault': contradicts expect 2 'fault', which expects a fault"),
    ("steps:\n  - bring_up\n  - run: {cycles: 1, name: a}\nexpect:\n  - fault: {name: sensor_timeot, after: a, within_ms: 5}\n",
     r":5: expect 1 'fault': name: 'sensor_timeot' is not allowed"),
    ("steps:\n  - bring_up\n  - set_gains: {segment: 1}\n", r":3: step 2 'set_gains': gives no value to set"),
    ("steps:\n  - bring_up\n  - set_gains: {segment: 1, kp: 2000}\n",
     r":3: step 2 'set_gains': kp: 2000 is out of range \(allowed number 0 \.\. 1000\)"),
    ("steps:\n  - bring_up\n  - run: {cycles: 1, name: a}\n  - run: {cycles: 1, name: a}\n",
     r":4: step 3 'run' \(a\): step name 'a' is used twice"),
    ("steps:\n  - bring_up\n  - run: {cycles: 1}\nexpect:\n  - servo_peak_torque: {max_percent_rated: -3}\n",
     r":5: expect 1 'servo_peak_torque': max_percent_rated: -3 is out of range"),
    ("steps:\n  - bring_up\n  - wait_crank_stop\n  - run: {cycles: 1}\n",
     r":4: step 3 'run': follows step 2 'wait_crank_stop': the crank stands"),
    ("steps:\n  - bring_up\n  - run: {cycles: 1, name: a}\nexpect:\n  - crank_stop: {after: a, within_deg: 15}\n",
     r":5: expect 1 'crank_stop': needs a 'wait_crank_stop' step after step 2 'run' \(a\)"),
    ("mode: fast\nsteps: [bring_up]\n", r":1: mode: 'fast' is not allowed \(allowed: lockstep, realtime\)"),
    ("steps:\n  - bring_up\n  -  [unclosed\n", r":4: not valid YAML"),
    ("steps:\n  - bring_up\nexpected: []\n", r":3: expected: unknown key"),
]


@pytest.mark.parametrize("text,pattern", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_bad_scenario_names_file_and_line(tmp_path, text, pattern):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    msg = str(info.value)
    assert msg.startswith(str(f) + ":"), msg
    assert re.search(pattern, msg), msg


def test_bad_scenario_fails_before_anything_runs(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text(BAD[0][0])
    r = press("rehearse", str(f), "--runs-dir", str(tmp_path / "runs"))
    assert r.returncode == 2
    assert f"{f}:5: step 3 'run': cycles: -1 is out of range" in r.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenarios_validate(path):
    sc = load_scenario(path)
    assert sc.steps[0].kind == "bring_up" and sc.expect


def test_four_scenarios_are_shipped():
    assert {p.stem for p in SCENARIOS} >= {"sheet_forging_readiness", "encoder_loss_drill", "gain_change",
                                           "spoof_drill"}


# -- the shipped scenarios against the emulated nodes -----------------------------------

_REHEARSED: dict[str, tuple] = {}


@pytest.fixture
def shipped(request, tmp_path_factory):
    """One shipped scenario rehearsed (``request.param``: its file's stem).
    Each runs once, in the first test that names it, so it counts against
    that test's timeout alone; later tests read the same run."""
    stem = request.param
    if stem not in _REHEARSED:
        lines = []
        run_dir, summary = rehearse(REPO_ROOT / "config" / "scenarios" / f"{stem}.yaml",
                                    Options(runs_dir=tmp_path_factory.mktemp(f"rehearse-{stem}"), name=stem,
                                            plots=False), log=lines.append)
        _REHEARSED[stem] = (stem, run_dir, summary, lines)
    return _REHEARSED[stem]


@pytest.mark.parametrize("shipped", [p.stem for p in SCENARIOS], indirect=True)
def test_shipped_scenario_passes(shipped):
    stem, run_dir, s, lines = shipped
    assert s["rehearsal"]["passed"], "\n".join(lines)
    assert s["status"] == "completed"
    sc = load_scenario(REPO_ROOT / "config" / "scenarios" / f"{stem}.yaml")
    suite = ET.parse(run_dir / "report.xml").getroot().find("testsuite")
    assert int(suite.get("tests")) == len(sc.steps) + len(sc.expect)
    assert suite.get("failures") == "0" and suite.get("skipped") == "0"
    for name in ("bus.log", "summary.json", "scenario.yaml", "config/controller.yaml", "firmware/telemetry.npz",
                 "plant/trace.npz"):
        assert (run_dir / name).stat().st_size > 0, name
    # every step and expectation printed with its result
    assert sum(1 for x in lines if x.lstrip().startswith("PASSED")) == len(sc.steps) + len(sc.expect)


@pytest.mark.parametrize("shipped", ["gain_change"], indirect=True)
def test_gain_change_reaches_the_controller(shipped):
    _, run_dir, s, _ = shipped
    fw = json.loads((run_dir / "firmware" / "summary.json").read_text())
    seg1 = fw["parameters"]["gains"]["segments"][1]
    assert seg1["kp"] == 4.0 and abs(seg1["ki"] - 0.4) < 1e-4
    assert fw["parameters"]["applied"] == 2 and fw["parameters"]["rejected"] == 0
    assert fw["mode"] == "pid"


@pytest.mark.parametrize("shipped", ["encoder_loss_drill"], indirect=True)
def test_encoder_loss_drill_injected_in_the_plant(shipped):
    _, run_dir, s, _ = shipped
    inj = json.loads((run_dir / "plant" / "inject.json").read_text())
    assert [r["applied"] for r in inj["rules"]] == [50]          # 50 SensorFrames with EncoderFault
    assert s["rehearsal"]["injections"][0]["node"] == "plant"
    fw = json.loads((run_dir / "firmware" / "summary.json").read_text())
    assert fw["faults"]["latch_counts"] == {"sensor_plausibility": 1}   # one latch, recovered by FaultReset


@pytest.mark.parametrize("shipped", ["spoof_drill"], indirect=True)
def test_spoof_drill_stops_the_crank(shipped):
    """Both channels drop the clutch-brake; the crank stands, the run ends there."""
    _, run_dir, s, _ = shipped
    pl = json.loads((run_dir / "plant" / "summary.json").read_text())
    cb = pl["clutch_brake"]
    assert cb["state"] == "stopped" and cb["stopping_angle_deg"] < 10.0
    assert "controller CrankStopRequest" in cb["requests"] and any(r.startswith("amplifier") for r in cb["requests"])
    assert pl["meta"]["stopped_by"].startswith("crank stopped")
    fw = json.loads((run_dir / "firmware" / "summary.json").read_text())
    assert fw["state"] == "FAULT" and "command_spoof" in fw["faults"]["active"]


def test_rehearsal_log_replays_bit_for_bit(tmp_path):
    """Operator commands and parameter changes are inputs too: the replay
    of the gain-change rehearsal gives the same commands, frame by frame.
    On the hub: it serialises every sender's frames into one order that all
    receivers share, as a CAN bus does.  press_ipc keeps each sender's
    frames in order but not the order between senders, so the logger may
    hold an Arm and a ServoPosition the other way round from the firmware
    (docs/ipc.md)."""
    run_dir, _ = rehearse(REPO_ROOT / "config" / "scenarios" / "gain_change.yaml",
                          Options(runs_dir=tmp_path, name="gain_change_hub", plots=False, hub=True),
                          log=lambda m: None)
    res = replay(run_dir / "bus.log")
    assert res.identical, res.report()
    assert res.commands_logged > 29_000 and res.status_differing == 0


@pytest.mark.parametrize("shipped", ["sheet_forging_readiness"], indirect=True)
def test_readiness_torque_check_passes_on_the_project_loop(shipped):
    _, _, s, lines = shipped
    msg = next(x for x in lines if "expect 3 servo_torque" in x)
    assert msg.lstrip().startswith("PASSED") and "0 pulses on the clamp" in msg, msg
    assert s["rehearsal_servo_clamp_pulses"] == 0


def test_readiness_torque_check_fails_on_the_paper_loop(tmp_path):
    """The readiness scenario with the paper's controller (config/controller_paper.yaml):
    it holds the dwell but rides the servo's torque clamp, so the torque
    check (peak <= the plan + 50 % of rated, no pulse on the clamp) fails."""
    text = (REPO_ROOT / "config" / "scenarios" / "sheet_forging_readiness.yaml").read_text()
    text = text.replace("profile: ../profiles/sheet_forging.yaml",
                        f"profile: {REPO_ROOT / 'config' / 'profiles' / 'sheet_forging.yaml'}\n"
                        f"controller: {REPO_ROOT / 'config' / 'controller_paper.yaml'}")
    f = tmp_path / "readiness_paper.yaml"
    f.write_text(text)
    lines = []
    _, s = rehearse(f, Options(runs_dir=tmp_path, name="paper", plots=False), log=lines.append)
    assert not s["rehearsal"]["passed"]
    by = {x["name"].split()[1]: x for x in s["rehearsal"]["expectations"]}
    assert by["dwell_accuracy"]["status"] == "passed" and by["no_fault"]["status"] == "passed"
    t = by["servo_torque"]
    assert t["status"] == "failed" and "% of rated > the plan's" in t["message"], t
    assert s["rehearsal_servo_clamp_pulses"] > 100


# -- one role external, and a deliberately failing expectation ----------------------------

EXTERNAL = f"""\
name: external firmware
profile: {PROFILE}
steps:
  - bring_up
  - arm
  - start
  - run: {{cycles: 1, name: one}}
  - stop
expect:
  - dwell_accuracy: {{max_counts: 2, step: one}}
  - no_fault
  - dwell_accuracy: {{max_counts: 0, step: one}}
  - servo_peak_torque: {{max_percent_rated: 50}}
"""


def test_external_firmware_and_a_failing_expectation(tmp_path):
    """The test plays the real controller: `press firmware` on a hub, started
    by hand; `press rehearse --external firmware` starts only the plant and
    the operator station.  The last two expectations are impossible for
    this press (0 counts in the dwell, 50 % torque): the rehearsal fails
    with a clear report and exit status 1, the first two pass."""
    image, _ = ensure_image(PROFILE, DEFAULT_MACHINE, REPO_ROOT / "out" / "plan", log=lambda s: None)
    f = tmp_path / "ext.yaml"
    f.write_text(EXTERNAL)
    with Hub(port=0, settle_s=0.05) as hub:
        bus = ["-i", "socketcand", "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={hub.port}"]
        fw = subprocess.Popen([sys.executable, "-m", "rig.cli", "firmware", "--lockstep", "--image", str(image),
                               "--out", str(tmp_path / "hw"), *bus], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, cwd=REPO_ROOT)
        try:
            r = press("rehearse", str(f), "--external", "firmware", *bus, "--runs-dir", str(tmp_path),
                      "--name", "ext", "--no-plots", "--junit", str(tmp_path / "junit.xml"))
        finally:
            fw.terminate()
            fw.wait(20)
    out = r.stdout
    assert r.returncode == 1, out + r.stderr
    assert "external firmware" in out and "emulated: plant" in out
    assert sum(1 for x in out.splitlines() if x.lstrip().startswith("PASSED  step")) == 5
    assert "PASSED  expect 1 dwell_accuracy" in out and "PASSED  expect 2 no_fault" in out
    # the run step sees one or two dwells: the one before the index it aligns to too, when RUNNING through it
    assert "FAILED  expect 3 dwell_accuracy" in out and re.search(r"counts > 0 over [12] cycle\(s\) in step 'one'", out)
    assert "FAILED  expect 4 servo_peak_torque" in out and "% of rated > 50 %" in out
    assert "rehearsal FAILED: external firmware" in out and "2 failed" in out
    suite = ET.parse(tmp_path / "junit.xml").getroot().find("testsuite")
    assert suite.get("failures") == "2" and suite.get("tests") == "9"
    fails = {tc.get("name"): tc.find("failure").get("message") for tc in suite.iter("testcase")
             if tc.find("failure") is not None}
    assert any(n.startswith("3 dwell_accuracy") and "max |r - y| through the dwell" in m for n, m in fails.items())
    run_dir = tmp_path / "ext"
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["rehearsal"]["passed"] is False and s["status"] == "completed" and s["external"] == "firmware"
    assert not (run_dir / "firmware").exists() and (run_dir / "plant" / "trace.npz").exists()


def test_external_side_missing_times_out_with_a_clear_message(tmp_path):
    f = tmp_path / "ext.yaml"
    f.write_text(EXTERNAL)
    with Hub(port=0, settle_s=0.05) as hub:
        bus = ["-i", "socketcand", "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={hub.port}"]
        run_dir, s = rehearse(f, Options(runs_dir=tmp_path, name="none", external="plant", bus_args=bus,
                                         external_timeout_s=1.0, plots=False), log=lambda x: None)
    assert not s["rehearsal"]["passed"] and s["status"] == "failed"
    reason = s["reason"]
    assert "no heartbeat from the external plant (AmplifierHeartbeat 0x702, PlantHeartbeat 0x703) within 1 s" in reason
    steps = s["rehearsal"]["steps"]
    assert steps[0]["status"] == "failed" and all(x["status"] == "skipped" for x in steps[1:])
    suite = ET.parse(run_dir / "report.xml").getroot().find("testsuite")
    assert int(suite.get("skipped")) == len(steps) - 1


REJECTED = f"""\
profile: {PROFILE}
steps:
  - bring_up
  - set_gains: {{segment: 5, kp: 2.5}}
  - arm
"""


def test_a_gain_the_controller_rejects_fails_the_step(tmp_path):
    """Segment 5 does not exist in the controller: the ControllerParameterAck
    says so, the step fails with the controller's reason, the rest is skipped."""
    f = tmp_path / "rej.yaml"
    f.write_text(REJECTED)
    run_dir, s = rehearse(f, Options(runs_dir=tmp_path, name="rej", plots=False), log=lambda x: None)
    steps = s["rehearsal"]["steps"]
    assert steps[1]["status"] == "failed"
    assert steps[1]["message"] == "kp = 2.5 rejected by the controller: rejected_segment"
    assert steps[2]["status"] == "skipped" and not s["rehearsal"]["passed"]
    fw = json.loads((run_dir / "firmware" / "summary.json").read_text())
    assert fw["parameters"]["rejected"] == 1 and fw["parameters"]["by_result"]["rejected_segment"] == 1


def test_station_protects_and_paces_its_frames():
    """Operator frames pass the controller's E2E check and keep the DBC's
    minimum interval (GenMsgDelayTime: 100 ms for ControllerParameter)."""
    db = load_database()
    ch = f"op-{uuid.uuid4()}"
    peer = can.Bus(interface="virtual", channel=ch)
    st = OperatorStation(can.Bus(interface="virtual", channel=ch), db, None)
    try:
        for v in (1, 2, 3):
            st.parameter(0, 1, 0, v << 16)
        st.command("arm")
        got = []
        while (m := peer.recv(0.5)) is not None:
            got.append(m)
    finally:
        st.close()
        peer.shutdown()
    assert [m.arbitration_id for m in got] == [0x040, 0x040, 0x040, 0x030]
    pc, oc = e2e.checker_for(db, "ControllerParameter"), e2e.checker_for(db, "OperatorCommand")
    assert [pc.check(m.data) for m in got[:3]] == [e2e.OK] * 3 and oc.check(got[3].data) == e2e.OK
    assert got[2].timestamp - got[0].timestamp >= 0.19        # the station paces its parameter frames
