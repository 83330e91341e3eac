"""Sweep files: validation before anything runs, expansion, seeds, case hashes,
the rerun command, and `press run --set`."""

from pathlib import Path

import pytest

from core.schema import ConfigError
from rig.cli import main
from rig.sweep.report import rerun_command, sensitivity, text_report, worst, yield_of
from rig.sweep.spec import case_seed, load_sweep

REPO = Path(__file__).resolve().parents[2]
SWEEPS = REPO / "config" / "sweeps"


def _write(tmp_path, text: str, name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_sweeps_expand():
    smoke = load_sweep(SWEEPS / "smoke.yaml")
    assert 1 <= len(smoke.cases) <= 8
    tol = load_sweep(SWEEPS / "tolerance.yaml")
    assert 400 <= len(tol.cases) <= 600
    gains = load_sweep(SWEEPS / "gains.yaml")
    kp, ki = (p for p in gains.grid_params)
    assert kp.key.endswith(".kp") and ki.key.endswith(".ki")
    # around the paper's gains of the first segment (Kp 2, Ki 1)
    assert min(kp.axis) < 2.0 < max(kp.axis) and min(ki.axis) < 1.0 < max(ki.axis)
    assert len(gains.cases) == len(kp.axis) * len(ki.axis) * gains.samples


def test_grid_list_and_draws(tmp_path):
    p = _write(tmp_path, """
seed: 3
cycles: 2
skip_cycles: 1
samples: 3
parameters:
  controller.pid.segments[0].kp: {grid: {from: 1.0, to: 3.0, steps: 5}}
  rpm: {values: [18, 20]}
  machine.as_built.crank_radius_mm: {uniform: {low: -0.02, high: 0.02}}
  machine.linear_encoder.noise_rms_mm: {normal: {mean: 0.0005, sd: 0.0002, clip: [0.0, 0.002]}}
""")
    sw = load_sweep(p)
    assert len(sw.cases) == 5 * 2 * 3
    kps = sorted({c["values"]["controller.pid.segments[0].kp"] for c in sw.cases})
    assert kps == [1.0, 1.5, 2.0, 2.5, 3.0]
    for c in sw.cases:
        assert c["seed"] == case_seed(3, c["index"]) and c["noise_seed"] == c["seed"]
        v = c["values"]
        assert -0.02 <= v["machine.as_built.crank_radius_mm"] <= 0.02
        assert 0.0 <= v["machine.linear_encoder.noise_rms_mm"] <= 0.002
        # the values are in the merged files the worker gets
        assert c["machine"]["as_built"]["crank_radius_mm"] == v["machine.as_built.crank_radius_mm"]
        assert c["controller"]["pid"]["segments"][0]["kp"] == v["controller.pid.segments[0].kp"]
        assert c["profile"]["crank_speed_rpm"] == c["rpm"] == float(v["rpm"])
    assert len({c["hash"] for c in sw.cases}) == len(sw.cases)
    assert len({c["seed"] for c in sw.cases}) == len(sw.cases)
    # a pure function of the file: the same cases, draws and hashes again
    again = load_sweep(p)
    assert [c["hash"] for c in again.cases] == [c["hash"] for c in sw.cases]
    # another sweep seed draws other values
    other = load_sweep(_write(tmp_path, p.read_text().replace("seed: 3", "seed: 4"), "o.yaml"))
    assert other.cases[0]["values"] != sw.cases[0]["values"]


def test_rerun_command_carries_every_override(tmp_path):
    p = _write(tmp_path, """
seed: 1
cycles: 3
parameters:
  rpm: {values: [18]}
  load.peak_kn: {values: [45.0]}
  controller.pid.segments[1].from_count: {values: [6400]}
  faults: {values: [{plant: %s}]}
""" % (SWEEPS / "inject" / "encoder_loss_cycle2.yaml"))
    sw = load_sweep(p)
    cmd = rerun_command(sw, sw.cases[0])
    c = sw.cases[0]
    for part in ("press run", "--cycles 3", f"--seed {c['noise_seed']}", "--set machine.workpiece.peak_force_kn=45.0",
                 "--set controller.pid.segments[1].from_count=6400", "--rpm 18.0",
                 "--set profile.crank_speed_rpm=18.0", "--inject-plant", f"--inject-seed {c['inject_seed']}"):
        assert part in cmd.replace("'", ""), (part, cmd)


BAD = [
    ("unknown parameter", "  machine.ballscrew.backlash_um: {values: [0.01]}\n",
     "parameters.machine.ballscrew.backlash_um", "allowed keys here"),
    ("outside the schema's range", "  machine.as_built.crank_radius_mm: {grid: {from: 0.0, to: 3.0, steps: 4}}\n",
     "parameters.machine.as_built.crank_radius_mm.grid.to", "allowed number -2 .. 2 mm"),
    ("empty list", "  controller.pid.segments[0].kp: {values: []}\n",
     "parameters.controller.pid.segments[0].kp.values", "allowed 1 .."),
    ("empty grid", "  controller.pid.segments[0].ki: {grid: {from: 0.5, to: 1.5, steps: 0}}\n",
     "parameters.controller.pid.segments[0].ki.grid.steps", "allowed integer 1 .. 10000"),
    ("not a key path", "  speed: {values: [20]}\n", "parameters.speed", "allowed: rpm"),
    ("rpm out of range", "  rpm: {values: [20, 200]}\n", "parameters.rpm.values[1]", "allowed number 1 .. 120 r/min"),
    ("normal past the range", "  machine.ballscrew.backlash_mm: {normal: {mean: 0.01, sd: 0.01}}\n",
     "parameters.machine.ballscrew.backlash_mm.normal", "give a clip"),
    ("list index", "  controller.pid.segments[2].kp: {values: [1.0]}\n", "parameters.controller.pid.segments[2].kp",
     "allowed index 0 .. 1"),
]


@pytest.mark.parametrize("what,line,key,allowed", BAD, ids=[b[0] for b in BAD])
def test_bad_sweep_file_rejected_before_any_case(tmp_path, what, line, key, allowed):
    p = _write(tmp_path, "seed: 1\ncycles: 1\nparameters:\n" + line)
    with pytest.raises(ConfigError) as exc:
        load_sweep(p)
    assert exc.value.key_path == key and allowed in str(exc.value), str(exc.value)


CLI_BAD = [b for b in BAD if b[0] in ("unknown parameter", "outside the schema's range", "empty grid")]


@pytest.mark.parametrize("what,line,key,allowed", CLI_BAD, ids=[b[0] for b in CLI_BAD])
def test_bad_sweep_file_exits_2_one_line(tmp_path, capsys, what, line, key, allowed):
    p = _write(tmp_path, "seed: 1\ncycles: 1\nparameters:\n" + line)
    runs = tmp_path / "runs"
    assert main(["sweep", str(p), "--runs-dir", str(runs), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("press sweep: error: ") and str(p) in lines[0], lines[0]
    assert key in lines[0] and allowed in lines[0], lines[0]
    assert not runs.exists()          # nothing started, no run directory


def test_case_that_breaks_a_cross_field_rule_is_rejected(tmp_path):
    # the blank's top must stay above its full depth (-784.0): machine schema's own rule
    p = _write(tmp_path, "seed: 1\ncycles: 1\nparameters:\n  load.onset_mm: {values: [-783.1, -784.5]}\n")
    with pytest.raises(ConfigError) as exc:
        load_sweep(p)
    assert "case 1" in str(exc.value) and "full_depth_mm" in str(exc.value)


def test_press_run_set_is_validated(tmp_path, capsys):
    for bad, key in (("machine.servo.max_torque_nm=5000", "allowed number 0.1 .. 3000 N*m"),
                     ("machine.servo.max_torque=50", "allowed keys here"),
                     ("controller.pid.segments[0].kp=-1", "allowed number 0 .. 1000")):
        assert main(["run", "--set", bad, "--runs-dir", str(tmp_path), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert "--set" in err and key in err, err
    assert not any(tmp_path.iterdir())


def test_report_yield_worst_and_sensitivity(tmp_path):
    p = _write(tmp_path, """
name: r
seed: 2
cycles: 1
samples: 6
parameters:
  machine.amplifier.position_gain_rad_s: {uniform: {low: 50.0, high: 90.0}}
  machine.ballscrew.backlash_mm: {uniform: {low: 0.005, high: 0.015}}
""")
    sw = load_sweep(p)
    rows = []
    for c in sw.cases:          # synthetic outcomes: the error falls with the position gain
        g = c["values"]["machine.amplifier.position_gain_rad_s"]
        rows.append({"case": c["id"], "index": c["index"], "hash": c["hash"], "seed": c["seed"], "status": "ok",
                     "error": None, **c["values"], "dwell_max_counts": 2 if g < 60 else 1,
                     "truth_max_counts": 100.0 / g, "within": g >= 60})
    rows[-1].update(status="failed", error="RevisionError: x", dwell_max_counts=None, truth_max_counts=None,
                    within=False)
    ok, total = yield_of(rows)
    assert total == 6 and ok == sum(1 for r in rows if r["within"])
    assert worst(rows, "dwell_max_counts")[0]["status"] == "failed"
    sens = sensitivity(sw, rows)
    assert sens[0][0] == "machine.amplifier.position_gain_rad_s" and sens[0][2] < -0.9
    text = text_report(sw, rows, {})
    assert f"yield: {ok}/6" in text and "FAILED: RevisionError" in text and "press run --name r-c0005" in text


def test_a_normal_draw_with_sd_minus_zero_is_a_fixed_value(tmp_path):
    # -0.0 passes the schema's sd >= 0; numpy's normal() refuses a negative-signed scale
    p = _write(tmp_path, """
seed: 1
cycles: 2
samples: 2
parameters:
  machine.ballscrew.guide_friction_n: {normal: {mean: 200.0, sd: -0.0}}
""")
    sw = load_sweep(p)
    assert [c["values"]["machine.ballscrew.guide_friction_n"] for c in sw.cases] == [200.0, 200.0]


def test_max_cases_bounds_the_expansion(tmp_path):
    p = _write(tmp_path, "seed: 1\ncycles: 2\nsamples: 5\nparameters:\n  rpm: {values: [18, 20]}\n")
    assert len(load_sweep(p).cases) == 10
    with pytest.raises(ConfigError, match=r"expands to 10 cases \(allowed 1 \.\. 8\)"):
        load_sweep(p, max_cases=8)
