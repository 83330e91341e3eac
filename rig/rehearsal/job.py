"""The whole rehearsal job: prepare the session, drive the steps, judge and report.

``rehearse(scenario, opts)`` = ``prepare`` (scenario checks against the
options, run session with copies of the scenario and configuration, the
controller file with ``auto_start: false``, the image) -> ``drive`` (bus or
hub, the operator station recording bus.log, the steps, teardown; SIGTERM
and Ctrl-C end it as ``interrupted`` with everything stopped) -> ``report``
(press run's analysis, the expectations on the recorded bus, summary.json,
report.xml, plots).  Returns (run directory, summary); re-raises
KeyboardInterrupt after the report when interrupted.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import yaml

from bus.mirror import open_mirror
from bus.node_runner import atomic_write_json
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine, load_profile
from core.schema import ConfigError
from firmware.config import load_controller
from firmware.table_image import TableImage

from .. import junit
from ..analysis import analyse, load_trace, write_plots
from ..control_figures import CLAMP_FRACTION
from ..operator import OperatorStation
from ..run import DEFAULT_CONTROLLER
from ..scenario import RehearsalScenario, ScenarioError, load_scenario
from ..hostlat import Probe
from ..session import (RunFailed, RunSession, affinity_plan, available_cpus, boost_listener, bus_namespace,
                       resolve_fifo, run_rpm)
from .evidence import Evidence
from .expectations import evaluate, not_evaluated, slug
from .steps import Options, Rehearsal

SOCKETCAND = ("socketcand", "press_socketcand")


def write_controller(src: Path, dest_dir: Path) -> Path:
    load_controller(src)
    raw = yaml.safe_load(Path(src).read_text())
    raw["auto_start"] = False          # the rig is the operator station
    out = dest_dir / "controller.yaml"
    out.write_text(f"# Written by press rehearse from {src}: auto_start off (the rig arms and starts)\n"
                   + yaml.safe_dump(raw, sort_keys=False))
    load_controller(out)
    return out


def prepare(sc: RehearsalScenario, opts: Options, log) -> Rehearsal:
    for st in sc.steps:
        if st.kind == "inject" and st.options["node"] == opts.external:
            raise ScenarioError(sc.path, st.line, st.label, f"injects into the {opts.external}, which is external "
                                f"(--external {opts.external}): only an emulated node's bus can be wrapped")
    if opts.external and not opts.bus_args:
        log("note: no -i/-c given: the external side must join the bus started here (printed below)")
    name = opts.name or f"{slug(sc.name)}-{time.strftime('%Y%m%d-%H%M%S')}"
    profile = sc.profile or DEFAULT_PROFILE
    machine_path = sc.machine or DEFAULT_MACHINE
    # every file checked before the run directory exists: a refused rehearsal leaves nothing behind
    load_machine(machine_path)
    load_profile(profile)
    load_controller(sc.controller or DEFAULT_CONTROLLER)
    ses = RunSession.create(opts.runs_dir, name, log)
    try:
        return _prepared(sc, opts, ses, profile, machine_path, log)
    except ConfigError:
        ses.discard()
        raise


def _prepared(sc: RehearsalScenario, opts: Options, ses: RunSession, profile, machine_path, log) -> Rehearsal:
    rh = Rehearsal(sc, opts, ses, log)
    rh.seed = sc.seed if sc.seed is not None else int(load_machine(machine_path).simulation.noise_seed)
    roles = "emulated firmware and plant" if not opts.external else f"external {opts.external}"
    log(f"rehearse {sc.path} -> {ses.run_dir} ({rh.mode}, {roles}, seed {rh.seed})")
    shutil.copy2(sc.path, ses.run_dir / "scenario.yaml")
    ses.copy_config(profile, machine_path)
    rh.controller_file = write_controller(sc.controller or DEFAULT_CONTROLLER, ses.cfg_dir)
    rh.rpm = run_rpm(Path(profile), sc.rpm)
    rh.image_path, rh.plan = ses.image(Path(profile), Path(machine_path), opts.image_dir, rpm=rh.rpm)
    rh.image = TableImage.load(rh.image_path)
    return rh


def _start_probe(rh: Rehearsal, log):
    """Real time: cyclictest beside the rehearsal (rig/hostlat.py) on the
    nodes' CPUs at their priority, so deadline misses inside a host stall are
    told apart; None in lockstep or where cyclictest is not installed (make
    rt-packages)."""
    if rh.mode != "realtime":
        return None
    exe = shutil.which("cyclictest")
    if exe is None:
        log("note: cyclictest not installed (make rt-packages): deadline misses are not attributed to host stalls")
        return None
    cpus = sorted({int(c) for who in ("firmware", "plant") for c in
                   (affinity_plan("auto", available_cpus()).get(who) or "").split(",") if c}) or [0]
    probe = Probe(rh.run_dir / "hostlat", cpus, fifo=resolve_fifo(rh.opts.fifo) or None, exe=exe)
    probe.start()
    return probe


def drive(rh: Rehearsal, log) -> tuple[dict, dict, object, bool]:
    """(status, exit codes, mirror, interrupted)."""
    ses, opts = rh.ses, rh.opts
    status = {"status": "running", "reason": None}
    interrupted = False
    mirror = probe = None
    try:
        with ses.signals():
            try:
                ses.open_bus(opts.bus_args, ["--port", str(opts.hub_port)] if opts.hub_port else (), hub=opts.hub)
                if ses.hub_port is not None:
                    who = f"the external {opts.external}" if opts.external else "a monitor (press monitor, can.viewer)"
                    log(f"bus: loopback hub on 127.0.0.1:{ses.hub_port}; connect {who} with "
                        f"-i socketcand -c can0 --bus-kwargs host=127.0.0.1 port={ses.hub_port}")
                elif not opts.bus_args:
                    who = f"the external {opts.external}" if opts.external else "a monitor (cantools monitor, can.viewer)"
                    log(f"bus: connect {who} with {' '.join(ses.bus_args)}")
                mirror = open_mirror(opts.mirror)
                rx = ses.client()
                # socketcand (hub or daemon): send on a second connection so the
                # station's frames are recorded in the order the nodes get them
                tx = ses.client() if bus_namespace(ses.bus_args).interface in SOCKETCAND else None
                rh.station = OperatorStation(rx, ses.db, rh.run_dir / "bus.log", mirror=mirror, tx_bus=tx)
                ses.listener = rh.station
                if rh.mode == "realtime":
                    boost_listener(rh.station._notifier, resolve_fifo(opts.fifo))
                probe = _start_probe(rh, log)
                rh.run_steps()
                rh.end_pos = rh.station.position()
                failed = [r for r in rh.results if r.status == junit.FAILED]
                status = {"status": "completed" if not failed else "failed",
                          "reason": f"{failed[0].step.label}: {failed[0].message}" if failed else None}
            except RunFailed as exc:
                status = {"status": "failed", "reason": str(exc)}
                log(f"rehearsal failed: {exc}")
            except (ConnectionError, OSError) as exc:
                status = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
                log(f"rehearsal failed: {exc}")
    except KeyboardInterrupt:
        interrupted = True
        status = {"status": "interrupted", "reason": "interrupted by the operator (SIGINT/SIGTERM)"}
        log("interrupted: stopping the nodes")
    finally:
        if rh.end_pos is None and rh.station is not None:
            rh.end_pos = rh.station.position()
        exit_codes = rh.teardown()
        if probe is not None:
            rh.hostlat = probe.stop()
        if rh.station is not None:
            time.sleep(0.2)     # let the last frames reach the recorder
            rh.station.close()
        exit_codes.update(ses.stop_all())
    return status, exit_codes, mirror, interrupted


def report(rh: Rehearsal, status: dict, exit_codes: dict, mirror, interrupted: bool, t_start: float, log) -> dict:
    sc, opts, run_dir = rh.sc, rh.opts, rh.run_dir
    summary: dict = {**status, "run_dir": str(run_dir), "scenario": str(sc.path), "name": sc.name, "seed": rh.seed,
                     "mode": rh.mode, "external": opts.external, "bus": rh.ses.bus_label(),
                     "exit_codes": exit_codes, "wall_time_s": time.time() - t_start,
                     "image": str(opts.image_dir / rh.image_path.name)}
    try:
        summary.update(analyse(run_dir, rh.plan))
    except Exception as exc:
        summary["analysis_error"] = f"{type(exc).__name__}: {exc}"
    trace = load_trace(run_dir / "plant")
    if trace is not None and len(trace.get("pulse", [])):
        sv = rh.plan.machine.servo
        tq = np.abs(trace["servo_torque_nm"])
        summary["rehearsal_servo_peak_torque_pct"] = float(tq.max()) / sv.rated_torque_nm * 100
        summary["rehearsal_servo_clamp_pulses"] = int((tq >= CLAMP_FRACTION * sv.max_torque_nm).sum())
    step_cases = [junit.Case(classname=f"rehearse.{slug(sc.name)}.steps", name=f"{r.step.index} {r.step.kind}"
                             + (f" ({r.step.options['name']})" if r.step.options.get("name") else ""),
                             status=r.status, message=r.message, detail=r.message, time_s=r.wall_s)
                  for r in rh.results]
    log_path = run_dir / "bus.log"
    if log_path.exists() and not interrupted:
        exp_cases = evaluate(sc, rh, Evidence.read(log_path, rh.ses.db, end=rh.end_pos), summary)
    else:
        exp_cases = not_evaluated(sc, "interrupted" if interrupted else "no bus log")
    for c in exp_cases:
        log(f"  {c.status.upper():7s} expect {c.name}: {c.message}")
    passed = status["status"] == "completed" and all(c.status == junit.PASSED for c in exp_cases)
    summary["rehearsal"] = {
        "passed": passed, "steps": [r.as_dict() for r in rh.results],
        "expectations": [{"name": c.name, "status": c.status, "message": c.message} for c in exp_cases],
        "end_of_scenario_log_frame": rh.end_pos, "mirror": mirror.stats() if mirror else None,
        "injections": rh.injections,
    }
    suite = junit.Suite(name=f"rehearse {sc.name}", cases=step_cases + exp_cases,
                        properties={"scenario": sc.path, "run_dir": run_dir, "mode": rh.mode, "seed": rh.seed,
                                    "external": opts.external or "none", "bus": summary["bus"]},
                        system_out=f"{status['status']}: {status['reason'] or ''}")
    path = junit.write(suite, opts.junit or run_dir / "report.xml")
    summary["rehearsal"]["junit"] = str(path)
    atomic_write_json(run_dir / "summary.json", summary, trailing_newline=False)
    if opts.plots and "analysis_error" not in summary and not interrupted:
        try:
            write_plots(run_dir, rh.plan)
        except Exception as exc:
            summary["plot_error"] = f"{type(exc).__name__}: {exc}"
    n_fail = sum(c.status == junit.FAILED for c in step_cases + exp_cases)
    log(f"rehearsal {'PASSED' if passed else 'FAILED'}: {sc.name} -- {len(step_cases)} steps, {len(exp_cases)} "
        f"expectations, {n_fail} failed; {run_dir / 'summary.json'}, {path}")
    return summary


def rehearse(scenario: RehearsalScenario | str | Path, opts: Options, log=print) -> tuple[Path, dict]:
    """Run a rehearsal (see the module docstring); returns (run directory, report)."""
    sc = scenario if isinstance(scenario, RehearsalScenario) else load_scenario(scenario)
    t_start = time.time()
    rh = prepare(sc, opts, log)
    status, exit_codes, mirror, interrupted = drive(rh, log)
    summary = report(rh, status, exit_codes, mirror, interrupted, t_start, log)
    if interrupted:
        raise KeyboardInterrupt
    return rh.run_dir, summary

