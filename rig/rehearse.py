"""`press rehearse SCENARIO.yaml`: a scripted rehearsal with a pass or fail.

Steps, in the order ``rehearse`` runs them:
  1. Load the scenario (rig/scenario.py): any unknown step, bad value or
     impossible expectation fails here, naming the file and line, before
     anything starts.
  2. Make the run directory ``runs/<name>`` (like ``press run``'s) with copies
     of the scenario and of every configuration file; the controller file
     is written there with ``auto_start: false`` -- the rig is the operator
     station and arms and starts the press itself.  Plan the profile if its
     image is stale (rig.run.ensure_image).
  3. Bus: the loopback hub, or the bus named by ``-i/-c/-b`` (one role may
     be external: real hardware on that bus).  The operator station
     (rig/operator.py) joins it: it records ``bus.log`` and is the only
     thing that talks to the controller.
  4. The steps, in order (``bring_up`` starts the emulated firmware and/or
     plant as separate processes, or waits for the external side's
     heartbeat).  Each step acts, then checks its own outcome (the state
     ControllerStatus reports, the acknowledgement, the cycles passing)
     within its timeout; a failed step skips the rest.  ``run`` counts
     index pulses from the SensorFrame's RevCounter; the steps after a run
     therefore act right after the index, far from the dwell.
  5. The end of the scenario is marked in the log (the evaluation stops
     there); the plant finishes its cycles (SIGUSR1), then the firmware and
     the plant are stopped, the controller first.
  6. Evaluate every expectation on the recorded bus (``Evidence``: the
     SensorFrames, ControllerStatus and ServoStatus frames up to the end
     mark) -- the same evidence whichever side was real -- plus the plant's
     truth trace for the servo torque when the plant is emulated; write
     ``summary.json`` (press run's analysis plus the rehearsal),
     ``report.xml`` (JUnit) and print each step's and expectation's result.
Exit status 0 when every step and expectation passed, 1 otherwise, 2 for a
bad scenario or options, 130 when interrupted (the run directory is still
complete).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import yaml

from . import junit
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, REPO_ROOT, load_machine
from .operator import HB_AMPLIFIER, HB_CONTROLLER, HB_PLANT, STATE_NAMES, OperatorStation
from .procs import NodeSet, press_argv
from .run import DEFAULT_CONTROLLER, RunFailed, _free_port_hub, _hub_bus_args, _run_name, ensure_image
from .scenario import Expectation, Scenario, ScenarioError, Step, load_scenario
from core.schema import ConfigError

INIT, ARMED, RUNNING, FAULT = range(4)
MODE_VALUE = {"open_loop": 0, "p": 1, "pd": 2, "pid": 3, "piecewise": 4}
ALIGN_COUNTS = 500          # a run step starting within this many counts after the index counts that cycle
AT_COUNT_TIMEOUT_S = 120.0  # a step's at_count: at most one revolution away, in lockstep on a busy machine too


@dataclass
class Options:
    runs_dir: Path = Path("runs")
    name: str | None = None
    external: str | None = None           # None, "firmware" or "plant"
    bus_args: list[str] = field(default_factory=list)
    mode: str | None = None               # overrides the scenario's
    external_timeout_s: float = 10.0
    mirror: dict | None = None            # bus.mirror open_bus kwargs
    plots: bool = True
    junit: Path | None = None             # default: run_dir/report.xml
    image_dir: Path = REPO_ROOT / "out" / "plan"
    deadline_ms: float = 1000.0


@dataclass
class StepResult:
    step: Step
    status: str = junit.SKIPPED
    message: str = ""
    pos_start: int = 0
    pos_action: int = 0
    pos_end: int = 0
    rev_start: int | None = None
    rev_end: int | None = None
    k_action: int | None = None
    wall_s: float = 0.0

    def as_dict(self) -> dict:
        return {"index": self.step.index, "kind": self.step.kind, "name": self.step.name, "status": self.status,
                "message": self.message, "log_frames": [self.pos_start, self.pos_action, self.pos_end],
                "revolutions": [self.rev_start, self.rev_end], "crank_count_at_action": self.k_action,
                "wall_s": round(self.wall_s, 3)}


class StepFailed(Exception):
    pass


# -- evidence: the recorded bus ----------------------------------------------------

@dataclass
class Evidence:
    """The frames of bus.log the expectations read, up to the end mark."""

    sensor_pos: np.ndarray
    sensor_k: np.ndarray
    sensor_rev: np.ndarray       # unwrapped revolution number (RevCounter steps)
    sensor_y: np.ndarray
    sensor_t: np.ndarray
    status_pos: np.ndarray
    status_state: np.ndarray
    status_flags: np.ndarray
    status_misses: np.ndarray
    status_t: np.ndarray
    servo_pos: np.ndarray
    servo_torque_pct: np.ndarray
    servo_fault: np.ndarray
    servo_fault_code: np.ndarray
    frames: int

    @classmethod
    def read(cls, log: Path, db, end: int | None = None) -> "Evidence":
        import can

        from bus import e2e
        from bus.codec import Codec
        from bus.dbc import e2e_data_id

        c = Codec(db)
        sensor, status, servo = c.packer("SensorFrame"), c.packer("ControllerStatus"), c.packer("ServoStatus")
        crc = {p.frame_id: e2e.frame_crc_function(e2e_data_id(p.message), 8) for p in (sensor, status, servo)}
        fault_sig = [status.index[s] for s in status.signals if s.startswith("Fault") and s != "FaultReserved"]
        si, sx, ti, tx, vi, vx = status.index["State"], status.index["DeadlineMisses"], servo.index["Torque"], \
            servo.index["Fault"], servo.index["FaultCode"], sensor.index
        S: list = []
        C: list = []
        V: list = []
        n = 0
        rev_last = None
        rev_total = 0
        for i, msg in enumerate(can.LogReader(str(log))):
            if end is not None and i >= end:
                break
            n = i + 1
            aid, d = msg.arbitration_id, bytes(msg.data)
            if aid not in crc or len(d) != 8 or crc[aid](d) != d[0]:
                continue
            if aid == 0x010:
                v = sensor.unpack(d)
                rev = v[vx["RevCounter"]]
                if rev_last is not None:
                    rev_total += (rev - rev_last) % 4096
                rev_last = rev
                S.append((i, v[vx["CrankCount"]], rev_total, v[vx["LinearCount"]], msg.timestamp))
            elif aid == 0x181:
                v = status.unpack(d)
                flags = 0
                for b, j in enumerate(fault_sig):
                    flags |= v[j] << b
                C.append((i, v[si], flags, v[sx], msg.timestamp))
            else:
                v = servo.unpack(d)
                V.append((i, v[ti] / 10.0, v[tx], v[vi]))

        def cols(rows, k):
            return [np.array([r[j] for r in rows]) for j in range(k)] if rows else [np.zeros(0)] * k

        s, st, sv = cols(S, 5), cols(C, 5), cols(V, 4)
        return cls(*s, *st, *sv, frames=n)

    def state_at(self, pos: np.ndarray) -> np.ndarray:
        """Controller state last reported before each log position (-1: none yet)."""
        j = np.searchsorted(self.status_pos, pos) - 1
        out = np.full(len(pos), -1)
        ok = j >= 0
        out[ok] = self.status_state[j[ok]]
        return out

    def dwell_cycles(self, image) -> list[dict]:
        """Per revolution with a complete dwell: max |r - y| and whether the
        controller reported RUNNING through it."""
        k = self.sensor_k
        m = (k >= image.dwell_start_k) & (k <= image.dwell_end_k)
        if not m.any():
            return []
        ref = np.asarray(image.ref, dtype=np.int64)
        e = ref[k[m].astype(np.int64)] - self.sensor_y[m].astype(np.int64)
        revs = self.sensor_rev[m]
        pos = self.sensor_pos[m]
        state = self.state_at(pos)
        need = image.dwell_end_k - image.dwell_start_k + 1
        out = []
        for r in np.unique(revs):
            sel = revs == r
            if sel.sum() < need:
                continue
            out.append({"revolution": int(r), "max_abs_error_counts": int(np.abs(e[sel]).max()),
                        "running": bool((state[sel] == RUNNING).all()),
                        "first_pos": int(pos[sel][0]), "last_pos": int(pos[sel][-1])})
        return out


# -- the rehearsal ------------------------------------------------------------------

class Rehearsal:
    def __init__(self, sc: Scenario, opts: Options, run_dir: Path, log) -> None:
        self.sc, self.opts, self.run_dir, self.log = sc, opts, run_dir, log
        self.mode = opts.mode or sc.mode
        self.nodes = NodeSet(run_dir)
        self.station: OperatorStation | None = None
        self.results = [StepResult(s) for s in sc.steps]
        self.bus_args: list[str] = []
        self.plan = None
        self.rpm = 0.0                   # the run's crank speed (scenario rpm or the profile's)
        self.image = None
        self.image_path: Path | None = None
        self.controller_file: Path | None = None
        self.seed = 0
        self.end_pos: int | None = None
        self.injections: list[dict] = []

    # -- helpers ----------------------------------------------------------------
    @property
    def emulates(self) -> set[str]:
        return {"firmware", "plant"} - {self.opts.external}

    def _alive(self) -> str | None:
        for n in self.nodes.nodes:
            if n.name in ("firmware", "plant") and not n.alive():
                return f"the {n.name} exited (status {n.returncode}):\n{n.tail()}"
        return None

    def _wait(self, pred, timeout_s: float, what: str) -> None:
        st = self.station
        try:
            ok = st.wait_for(pred, timeout_s, self._alive)
        except RuntimeError as exc:
            raise StepFailed(str(exc)) from None
        if not ok:
            raise StepFailed(f"{what} not reached within {timeout_s:g} s (controller {st.state_name()}, "
                             f"faults {self._faults()})")

    def _faults(self) -> str:
        from firmware.faults import decode

        return ", ".join(decode(self.station.fault_flags)) or "none"

    def _expect_state(self, want: int, timeout_s: float, what: str) -> None:
        """Wait for a state; on the way to another state a FAULT fails at once."""
        self._wait(lambda s: s.state == want or s.state == FAULT, timeout_s, what)
        if self.station.state != want:
            raise StepFailed(f"{what}: the controller went to FAULT ({self._faults()})")

    # -- steps ----------------------------------------------------------------
    def step_bring_up(self, st: Step, o: dict) -> str:
        """The emulated firmware first (the plant's first frame needs an
        answer), then the plant.  An external firmware is waited for after
        the plant has started: a lockstep controller's clock only runs with
        the sensor frames, so its periodic heartbeat needs the press turning."""
        bus_desc = " ".join(self.bus_args)
        if "firmware" in self.emulates:
            self._start_firmware()
            self._wait(lambda s: HB_CONTROLLER in s.heartbeat_first, o["timeout_s"],
                       "the emulated firmware's heartbeat (ControllerHeartbeat 0x701)")
        if "plant" in self.emulates:
            self._start_plant()
            self._wait(lambda s: HB_AMPLIFIER in s.heartbeat_first and HB_PLANT in s.heartbeat_first,
                       o["timeout_s"], "the emulated plant's heartbeats (0x702, 0x703)")
        else:
            self._external_heartbeat({HB_AMPLIFIER: "AmplifierHeartbeat 0x702", HB_PLANT: "PlantHeartbeat 0x703"},
                                     "plant", bus_desc)
        if "firmware" not in self.emulates:
            self._external_heartbeat({HB_CONTROLLER: "ControllerHeartbeat 0x701"}, "firmware", bus_desc)
        self._wait(lambda s: s.sensor_frames > 0 and s.status_frames > 0, o["timeout_s"],
                   "the first SensorFrame and ControllerStatus")
        return (f"controller {self.station.state_name()}, crank count {self.station.k}; "
                f"emulated: {', '.join(sorted(self.emulates)) or 'none'}")

    def _start_firmware(self) -> None:
        argv = press_argv("firmware", "--config", str(self.controller_file), "--image", str(self.image_path),
                          "--out", str(self.run_dir / "firmware"), "--rpm", f"{self.rpm:g}",
                          *(["--lockstep"] if self.mode == "lockstep" else []), *self.bus_args,
                          *self._inject_args("firmware"))
        self.nodes.start("firmware", argv)

    def _start_plant(self) -> None:
        sc = self.sc
        machine = self.plan.machine
        start_pulse = int(machine.simulation.start_crank_pulse)
        slider = float(self.plan.s_pulse[start_pulse % len(self.plan.s_pulse)])
        argv = press_argv("plant", "--machine", str(sc.machine or DEFAULT_MACHINE), "--mode", self.mode,
                          "--seed", str(self.seed), "--slider-mm", f"{slider:.6f}", "--out",
                          str(self.run_dir / "plant"), "--deadline-ms", f"{self.opts.deadline_ms:g}", "--linger",
                          "--rpm", f"{self.rpm:g}", *self.bus_args,
                          *self._inject_args("plant"))
        self.nodes.start("plant", argv)

    def _external_heartbeat(self, ids: dict[int, str], role: str, bus_desc: str) -> None:
        t = self.opts.external_timeout_s
        ok = self.station.wait_for(lambda s: all(i in s.heartbeat_first for i in ids), t, self._alive)
        if not ok:
            missing = [name for i, name in ids.items() if i not in self.station.heartbeat_first]
            raise StepFailed(
                f"no heartbeat from the external {role} ({', '.join(missing)}) within {t:g} s on "
                f"{bus_desc or 'the bus'}: is it powered, connected to this bus, at this bit rate, and "
                f"sending its heartbeat as config/press.dbc says?")

    def step_arm(self, st: Step, o: dict) -> str:
        self.station.command("arm")
        self._expect_state(ARMED, o["timeout_s"], "ARMED")
        return "ARMED"

    def step_start(self, st: Step, o: dict) -> str:
        self.station.command("start")
        self._expect_state(RUNNING, o["timeout_s"], "RUNNING")
        return "RUNNING"

    def step_run(self, st: Step, o: dict, res: StepResult) -> str:
        s = self.station
        n = o["cycles"]
        timeout = o["timeout_s"] or (60.0 + 30.0 * n)
        t_end = time.monotonic() + timeout
        aligned = ""
        if s.k is not None and s.k > ALIGN_COUNTS:
            r0 = s.revolutions
            self._wait(lambda x: x.revolutions > r0, max(0.1, t_end - time.monotonic()), "the next index pulse")
            aligned = " (aligned to the next index first)"
        r0 = s.revolutions
        res.rev_start = r0
        self._wait(lambda x: x.revolutions >= r0 + n, max(0.1, t_end - time.monotonic()), f"{n} cycle(s)")
        return f"{n} cycle(s) passed{aligned}, controller {s.state_name()}"

    def step_wait_crank_stop(self, st: Step, o: dict) -> str:
        """No SensorFrame for ``quiet_s``: the clutch-brake stopped the crank."""
        s = self.station
        n0, k0 = s.sensor_frames, s.k
        end = time.monotonic() + o["timeout_s"]
        while True:
            last = s.last_sensor_t
            now = time.monotonic()
            if last is not None and now - last >= o["quiet_s"]:
                break
            if now >= end:
                raise StepFailed(f"the crank still turns after {o['timeout_s']:g} s (crank count {s.k}, "
                                 f"{s.sensor_frames - n0} crank pulses since the step began)")
            why = self._alive()
            if why:
                raise StepFailed(why)
            time.sleep(0.02)
        return (f"the crank stands at crank count {s.k} ({s.sensor_frames - n0} crank pulses after count {k0}), "
                f"controller {s.state_name()}")

    def step_set_mode(self, st: Step, o: dict) -> str:
        m = MODE_VALUE[o["mode"]]
        self.station.command("set_mode", m)
        self._wait(lambda s: s.mode == m or s.state == FAULT, o["timeout_s"], f"mode {o['mode']}")
        if self.station.mode != m:
            raise StepFailed(f"the controller went to FAULT ({self._faults()}) instead of mode {o['mode']}")
        return f"mode {o['mode']}"

    def step_set_gains(self, st: Step, o: dict) -> str:
        from firmware import param_store as PR
        from firmware.config import to_q

        gain_set = PR.FIXED if o["fixed"] else PR.SEGMENTS
        seg = 0 if o["fixed"] else o["segment"]
        done = []
        for key, param in (("from_count", PR.FROM_COUNT), ("kp", PR.KP), ("ki", PR.KI), ("kd", PR.KD),
                           ("epsilon_counts", PR.EPSILON)):
            v = o[key]
            if v is None:
                continue
            raw = to_q(v, 16, file=str(self.sc.path), key=key) if param in (PR.KP, PR.KI, PR.KD) else int(v)
            tag = self.station.parameter(gain_set, seg, param, raw)

            def answered(s, tag=tag):
                a = s.acks_for(tag)
                return any(x["ParamResult"] != PR.ACCEPTED for x in a)
            self._wait(answered, o["timeout_s"], f"the acknowledgement of {key} = {v:g}")
            final = [x for x in self.station.acks_for(tag) if x["ParamResult"] != PR.ACCEPTED][-1]
            if final["ParamResult"] != PR.APPLIED:
                raise StepFailed(f"{key} = {v:g} rejected by the controller: "
                                 f"{PR.RESULT_NAMES[final['ParamResult']]}")
            done.append(f"{key} {v:g}")
        where = "fixed gains" if o["fixed"] else f"segment {seg}"
        return f"{where}: {', '.join(done)} applied"

    def step_stop(self, st: Step, o: dict) -> str:
        want = o["expect_state"]
        if want is None:
            want = "ARMED" if self.station.state == RUNNING else "FAULT"
        self.station.command("stop")
        self._expect_state(STATE_NAMES.index(want), o["timeout_s"], want)
        return want

    def step_fault_reset(self, st: Step, o: dict) -> str:
        want = o["expect_state"]
        self.station.command("fault_reset")
        self._wait(lambda s: s.state == STATE_NAMES.index(want), o["timeout_s"], want)
        return want

    def step_inject(self, st: Step, o: dict) -> str:
        return self._inject(st, o)

    # -- fault injection (bus/inject.py) ------------------------------------------
    def _inject_steps(self, node: str) -> list[Step]:
        return [s for s in self.sc.steps if s.kind == "inject" and s.options["node"] == node]

    def _inject_args(self, node: str) -> list[str]:
        """The node's injection plan: the rules of every inject step for it,
        each dormant until its step's trigger (``after_trigger`` n: the n-th
        SIGUSR2 the rig sends the node)."""
        steps = self._inject_steps(node)
        if not steps:
            return []
        rules, seed = [], None
        for n, st in enumerate(steps, start=1):
            raw = yaml.safe_load(Path(st.options["plan"]).read_text())
            if isinstance(raw, dict):
                seed = raw.get("seed", seed)
                raw = raw.get("rules") or []
            for r in raw:
                rules.append({**r, "after_trigger": n})
        out = self.run_dir / "config" / f"inject-{node}.yaml"
        out.write_text(f"# Written by press rehearse: the plans of the inject steps for the {node}, "
                       "each armed by its step (after_trigger)\n"
                       + yaml.safe_dump({"seed": seed if seed is not None else self.seed, "rules": rules},
                                        sort_keys=False))
        return ["--inject", str(out)]

    def _inject(self, st: Step, o: dict) -> str:
        node = o["node"]
        proc = next((n for n in self.nodes.nodes if n.name == node), None)
        if proc is None or not proc.alive():
            raise StepFailed(f"the {node} is not running here (external, or not brought up): cannot inject")
        n = [s.index for s in self._inject_steps(node)].index(st.index) + 1
        os.kill(proc.proc.pid, signal.SIGUSR2)
        self.injections.append({"step": st.name, "node": node, "trigger": n, "plan": str(o["plan"]),
                                "log_frame": self.station.position(), "crank_count": self.station.k})
        return f"{Path(o['plan']).name} armed in the {node} (trigger {n}) at crank count {self.station.k}"

    # -- driving -----------------------------------------------------------------
    def run_steps(self) -> None:
        st = self.station
        failed = False
        for res in self.results:
            step = res.step
            if failed:
                res.status, res.message = junit.SKIPPED, "skipped: an earlier step failed"
                continue
            t0 = time.monotonic()
            res.pos_start = st.position()
            try:
                if step.options.get("at_count") is not None:
                    k = step.options["at_count"]
                    if not st.wait_count(k, AT_COUNT_TIMEOUT_S, self._alive):
                        raise StepFailed(f"crank count {k} not reached within {AT_COUNT_TIMEOUT_S:g} s "
                                         f"(crank count {st.k}, {st.sensor_frames} sensor frames seen)")
                res.pos_action = st.position()
                res.k_action = st.k
                if res.rev_start is None:
                    res.rev_start = st.revolutions
                fn = getattr(self, f"step_{step.kind}")
                msg = fn(step, step.options, res) if step.kind == "run" else fn(step, step.options)
                res.status, res.message = junit.PASSED, msg
            except StepFailed as exc:
                res.status, res.message = junit.FAILED, str(exc)
                failed = True
            except RuntimeError as exc:        # a node died while waiting
                res.status, res.message = junit.FAILED, str(exc)
                failed = True
            res.pos_end = st.position()
            res.rev_end = st.revolutions
            res.wall_s = time.monotonic() - t0
            self.log(f"  {res.status.upper():7s} {step.label}: {res.message}")

    def teardown(self) -> dict:
        """Plant finishes its cycles, then the controller stops, then the plant."""
        exit_codes = {}
        plant = next((n for n in self.nodes.nodes if n.name == "plant"), None)
        if plant is not None and plant.alive():
            try:
                os.kill(plant.proc.pid, signal.SIGUSR1)
            except ProcessLookupError:
                pass
            end = time.monotonic() + 10.0
            while time.monotonic() < end and plant.alive() and "cycles done" not in plant.tail(3):
                time.sleep(0.02)
        for name in ("firmware", "plant"):
            for n in self.nodes.nodes:
                if n.name == name:
                    exit_codes[name] = self.nodes.stop(n, grace_s=10.0)
        return exit_codes


# -- expectations ---------------------------------------------------------------------

def evaluate(sc: Scenario, rh: Rehearsal, ev: Evidence, analysis: dict) -> list[junit.Case]:
    cases = []
    period_s = 60.0 / (rh.rpm * rh.image.n)
    by_name = {r.step.name: r for r in rh.results}
    cycles = ev.dwell_cycles(rh.image)
    for e in sc.expect:
        t0 = time.monotonic()
        try:
            ok, msg = _EXPECT[e.kind](e, e.options, rh, ev, analysis, cycles, by_name, period_s)
        except Exception as exc:  # an evaluation bug must show as a failed expectation, not a crash
            ok, msg = False, f"could not evaluate: {type(exc).__name__}: {exc}"
        cases.append(junit.Case(classname=f"rehearse.{_slug(sc.name)}.expect", name=_expect_title(e),
                                status=junit.PASSED if ok else junit.FAILED, message=msg, detail=msg,
                                time_s=time.monotonic() - t0))
    return cases


def _expect_title(e: Expectation) -> str:
    opts = ", ".join(f"{k} {v}" for k, v in e.options.items() if v is not None and v != 0)
    return f"{e.index} {e.kind}" + (f" ({opts})" if opts else "")


def _x_dwell(e, o, rh, ev, analysis, cycles, by_name, period_s):
    if o["step"]:
        r = by_name[o["step"]]
        scope = [c for c in cycles if c["first_pos"] >= r.pos_action and c["last_pos"] < r.pos_end]
        where = f"in step '{o['step']}'"
    else:
        runs = [r for r in rh.results if r.step.kind == "run"]
        scope = [c for c in cycles if any(c["first_pos"] >= r.pos_action and c["last_pos"] < r.pos_end
                                          for r in runs)]
        where = "in the run steps"
    running = [c for c in scope if c["running"]][o["skip_cycles"]:]
    if not running:
        return False, (f"no complete dwell with the controller RUNNING {where} "
                       f"(after skipping {o['skip_cycles']}): {len(scope)} dwell(s) seen")
    worst = max(c["max_abs_error_counts"] for c in running)
    per = " ".join(str(c["max_abs_error_counts"]) for c in running)
    verdict = "<=" if worst <= o["max_counts"] else ">"
    return worst <= o["max_counts"], (f"max |r - y| through the dwell {worst} counts {verdict} {o['max_counts']} "
                                      f"over {len(running)} cycle(s) {where} (per cycle: {per})")


def _x_no_fault(e, o, rh, ev, analysis, cycles, by_name, period_s):
    from firmware.faults import decode

    bad = np.nonzero(ev.status_flags != 0)[0]
    if len(bad):
        i = bad[0]
        k = _k_at(ev, ev.status_pos[i])
        return False, (f"controller fault {', '.join(decode(int(ev.status_flags[i])))} reported at log frame "
                       f"{int(ev.status_pos[i])} (crank count {k}, state {STATE_NAMES[int(ev.status_state[i])]})")
    sf = np.nonzero(ev.servo_fault != 0)[0]
    if len(sf):
        i = sf[0]
        return False, f"amplifier fault code {int(ev.servo_fault_code[i])} at log frame {int(ev.servo_pos[i])}"
    return True, f"no fault in {len(ev.status_pos)} ControllerStatus and {len(ev.servo_pos)} ServoStatus frames"


def _k_at(ev: Evidence, pos) -> int | None:
    j = np.searchsorted(ev.sensor_pos, pos) - 1
    return int(ev.sensor_k[j]) if j >= 0 else None


def _x_fault(e, o, rh, ev, analysis, cycles, by_name, period_s):
    from firmware.faults import NAMES

    bit = 1 << NAMES.index(o["name"])
    r = by_name[o["after"]]
    if r.status != junit.PASSED:
        return False, f"step '{o['after']}' did not pass ({r.status}): nothing to time the fault from"
    t_pos = r.pos_action
    before = ev.status_pos < t_pos
    if before.any() and ev.status_flags[before][-1] & bit:
        return False, f"{o['name']} was already set before step '{o['after']}'"
    hits = np.nonzero((ev.status_pos >= t_pos) & ((ev.status_flags & bit) != 0))[0]
    if not len(hits):
        return False, f"{o['name']} never reported after step '{o['after']}'"
    pos = ev.status_pos[hits[0]]
    if rh.mode == "lockstep":
        pulses = int(((ev.sensor_pos >= t_pos) & (ev.sensor_pos < pos)).sum())
        dt_ms = pulses * period_s * 1e3
        how = f"{pulses} crank pulses x {period_s * 1e6:.0f} us"
    else:
        t0 = _time_at(ev, t_pos)
        dt_ms = (ev.status_t[hits[0]] - t0) * 1e3
        how = "wall clock"
    ok = dt_ms <= o["within_ms"]
    return ok, (f"{o['name']} reported {dt_ms:.1f} ms after step '{o['after']}' ({how}; ControllerStatus every "
                f"10 ms) {'<=' if ok else '>'} {o['within_ms']:g} ms")


def _time_at(ev: Evidence, pos) -> float:
    j = np.searchsorted(ev.sensor_pos, pos)
    return float(ev.sensor_t[min(j, len(ev.sensor_t) - 1)]) if len(ev.sensor_t) else 0.0


def _x_crank_stop(e, o, rh, ev, analysis, cycles, by_name, period_s):
    r = by_name[o["after"]]
    if r.status != junit.PASSED:
        return False, f"step '{o['after']}' did not pass ({r.status}): nothing to measure the stop from"
    stood = next((x for x in rh.results if x.step.kind == "wait_crank_stop"), None)
    if stood is None or stood.status != junit.PASSED:
        return False, "the crank was not seen to stand (wait_crank_stop did not pass)"
    pulses = int((ev.sensor_pos >= r.pos_action).sum())
    deg = pulses * 360.0 / rh.image.n
    ok = deg <= o["within_deg"]
    cb = (analysis.get("plant") or {}).get("clutch_brake") or {} if "plant" in rh.emulates else {}
    by = f"; the plant's clutch-brake, asked by {', '.join(cb['requests'])}" if cb.get("requests") else ""
    return ok, (f"the crank pulses ended {pulses} pulses = {deg:.2f} deg after step '{o['after']}' "
                f"{'<=' if ok else '>'} {o['within_deg']:g} deg{by}")


def _x_torque(e, o, rh, ev, analysis, cycles, by_name, period_s):
    bound = o["max_percent_rated"]
    if "plant" in rh.emulates and analysis.get("rehearsal_servo_peak_torque_pct") is not None:
        peak = analysis["rehearsal_servo_peak_torque_pct"]
        src = "plant truth trace, every crank pulse"
    elif len(ev.servo_torque_pct):
        peak = float(np.abs(ev.servo_torque_pct).max())
        src = f"ServoStatus.Torque, {len(ev.servo_torque_pct)} frames"
    else:
        return False, "no servo torque seen (no ServoStatus frame, no plant trace)"
    ok = peak <= bound
    return ok, f"servo peak torque {peak:.1f} % of rated {'<=' if ok else '>'} {bound:g} % ({src})"


def _x_misses(e, o, rh, ev, analysis, cycles, by_name, period_s):
    fw = int(ev.status_misses.max()) if len(ev.status_misses) else 0
    plant = (analysis.get("plant") or {}).get("missed_deadlines") if "plant" in rh.emulates else None
    total = fw + (plant or 0)
    ok = total <= o["max"]
    return ok, (f"{total} deadline miss(es) {'<=' if ok else '>'} {o['max']}: controller DeadlineMisses {fw}"
                + (f", plant missed pulses {plant}" if plant is not None else ""))


_EXPECT = {"dwell_accuracy": _x_dwell, "no_fault": _x_no_fault, "fault": _x_fault,
           "servo_peak_torque": _x_torque, "deadline_misses": _x_misses, "crank_stop": _x_crank_stop}


def _slug(s: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in s).strip("_").lower() or "scenario"


# -- the whole job ----------------------------------------------------------------------

def _write_controller(src: Path, dest_dir: Path) -> Path:
    from firmware.config import load_controller

    load_controller(src)
    raw = yaml.safe_load(Path(src).read_text())
    raw["auto_start"] = False          # the rig is the operator station
    out = dest_dir / "controller.yaml"
    out.write_text(f"# Written by press rehearse from {src}: auto_start off (the rig arms and starts)\n"
                   + yaml.safe_dump(raw, sort_keys=False))
    load_controller(out)
    return out


def rehearse(scenario: Scenario | str | Path, opts: Options, log=print) -> tuple[Path, dict]:
    """Run a rehearsal (see the module docstring); returns (run directory, report)."""
    from bus.dbc import load_database
    from bus.mirror import open_mirror
    from bus.transport import add_bus_arguments, bus_from_args

    from .analysis import analyse, load_trace, write_plots

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    for st in sc.steps:
        if st.kind == "inject" and st.options["node"] == opts.external:
            raise ScenarioError(sc.path, st.line, st.label, f"injects into the {opts.external}, which is external "
                                f"(--external {opts.external}): only an emulated node's bus can be wrapped")
    if opts.external and not opts.bus_args:
        log("note: no -i/-c given: the external side must join the loopback hub started here")
    name = _run_name(SimpleNamespace(name=opts.name)) if opts.name else \
        f"{_slug(sc.name)}-{time.strftime('%Y%m%d-%H%M%S')}"       # press run's name rules
    run_dir = opts.runs_dir / name
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError("--name", "", f"run directory {run_dir} already exists and is not empty")
    run_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    profile = sc.profile or DEFAULT_PROFILE
    machine_path = sc.machine or DEFAULT_MACHINE
    seed = sc.seed if sc.seed is not None else int(load_machine(machine_path).simulation.noise_seed)
    rh = Rehearsal(sc, opts, run_dir, log)
    rh.seed = seed
    roles = "emulated firmware and plant" if not opts.external else f"external {opts.external}"
    log(f"rehearse {sc.path} -> {run_dir} ({rh.mode}, {roles}, seed {seed})")
    cfg = run_dir / "config"
    cfg.mkdir()
    shutil.copy2(sc.path, run_dir / "scenario.yaml")
    for src in (profile, machine_path):
        shutil.copy2(src, cfg / Path(src).name)
    rh.controller_file = _write_controller(sc.controller or DEFAULT_CONTROLLER, cfg)
    from .run import run_rpm
    rh.rpm = run_rpm(Path(profile), sc.rpm)
    image_path, rh.plan = ensure_image(Path(profile), Path(machine_path), opts.image_dir, log, rpm=rh.rpm)
    shutil.copy2(image_path, run_dir / image_path.name)
    from firmware.table_image import TableImage
    rh.image_path = run_dir / image_path.name
    rh.image = TableImage.load(rh.image_path)
    db = load_database()

    status = {"status": "running", "reason": None}
    interrupted = False
    exit_codes: dict = {}
    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    mirror = None
    try:
        try:
            if opts.bus_args:
                rh.bus_args = list(opts.bus_args)
            else:
                port = _free_port_hub(rh.nodes, run_dir)
                rh.bus_args = _hub_bus_args(port)
                who = f"the external {opts.external}" if opts.external else "a monitor (cantools monitor, can.viewer)"
                log(f"bus: loopback hub on 127.0.0.1:{port}; connect {who} with "
                    f"-i socketcand -c can0 --bus-kwargs host=127.0.0.1 port={port}")
            ap = argparse.ArgumentParser()
            add_bus_arguments(ap)
            mirror = open_mirror(opts.mirror)
            ns = ap.parse_args(rh.bus_args)
            rx = bus_from_args(ns)
            # socketcand (hub or daemon): send on a second connection so the
            # station's frames are recorded in the order the nodes get them
            tx = bus_from_args(ns) if ns.interface in ("socketcand", "press_socketcand") else None
            rh.station = OperatorStation(rx, db, run_dir / "bus.log", mirror=mirror, tx_bus=tx)
            rh.run_steps()
            rh.end_pos = rh.station.position()
            failed_steps = [r for r in rh.results if r.status == junit.FAILED]
            status = {"status": "completed" if not failed_steps else "failed",
                      "reason": f"{failed_steps[0].step.label}: {failed_steps[0].message}" if failed_steps else None}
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
        if rh.station is not None:
            time.sleep(0.2)
            rh.station.close()
        exit_codes.update(rh.nodes.stop_all())
        signal.signal(signal.SIGTERM, old_term)

    # 6. evaluation
    summary: dict = {**status, "run_dir": str(run_dir), "scenario": str(sc.path), "name": sc.name, "seed": seed,
                     "mode": rh.mode, "external": opts.external, "bus": " ".join(opts.bus_args) or "hub",
                     "exit_codes": exit_codes, "wall_time_s": time.time() - t_start, "image": str(image_path)}
    try:
        summary.update(analyse(run_dir, rh.plan))
    except Exception as exc:
        summary["analysis_error"] = f"{type(exc).__name__}: {exc}"
    trace = load_trace(run_dir / "plant")
    if trace is not None and len(trace.get("pulse", [])):
        rated = rh.plan.machine.servo.rated_torque_nm
        summary["rehearsal_servo_peak_torque_pct"] = float(np.abs(trace["servo_torque_nm"]).max()) / rated * 100
    step_cases = [junit.Case(classname=f"rehearse.{_slug(sc.name)}.steps", name=f"{r.step.index} {r.step.kind}"
                             + (f" ({r.step.options['name']})" if r.step.options.get("name") else ""),
                             status=r.status, message=r.message, detail=r.message, time_s=r.wall_s)
                  for r in rh.results]
    log_path = run_dir / "bus.log"
    if log_path.exists() and not interrupted:
        ev = Evidence.read(log_path, db, end=rh.end_pos)
        exp_cases = evaluate(sc, rh, ev, summary)
    else:
        exp_cases = [junit.Case(classname=f"rehearse.{_slug(sc.name)}.expect", name=_expect_title(e),
                                status=junit.SKIPPED, message="not evaluated: no bus log" if not interrupted
                                else "not evaluated: interrupted") for e in sc.expect]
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
                        properties={"scenario": sc.path, "run_dir": run_dir, "mode": rh.mode, "seed": seed,
                                    "external": opts.external or "none", "bus": summary["bus"]},
                        system_out=f"{status['status']}: {status['reason'] or ''}")
    report = junit.write(suite, opts.junit or run_dir / "report.xml")
    summary["rehearsal"]["junit"] = str(report)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    if opts.plots and "analysis_error" not in summary and not interrupted:
        try:
            write_plots(run_dir, rh.plan)
        except Exception as exc:
            summary["plot_error"] = f"{type(exc).__name__}: {exc}"
    n_fail = sum(c.status == junit.FAILED for c in step_cases + exp_cases)
    log(f"rehearsal {'PASSED' if passed else 'FAILED'}: {sc.name} -- {len(step_cases)} steps, {len(exp_cases)} "
        f"expectations, {n_fail} failed; {run_dir / 'summary.json'}, {report}")
    if interrupted:
        raise KeyboardInterrupt
    return run_dir, summary


# -- command line ------------------------------------------------------------------------

def register(sub) -> None:
    from bus.mirror import add_mirror_arguments

    p = sub.add_parser("rehearse", help="run a rehearsal scenario (steps + expectations): pass or fail, JUnit XML",
                       description=__doc__.splitlines()[0])
    p.add_argument("scenario", help="scenario YAML (e.g. config/scenarios/sheet_forging_readiness.yaml)")
    p.add_argument("--external", choices=("firmware", "plant"), default=None,
                   help="this role is real hardware on the bus: start only the other side and the operator station")
    p.add_argument("--external-timeout", type=float, default=10.0,
                   help="seconds to wait for the external side's heartbeat (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None, help="override the scenario's mode")
    p.add_argument("--runs-dir", default="runs", help="parent of the run directories (default: %(default)s)")
    p.add_argument("--name", default=None, help="run directory name (default: scenario name + timestamp)")
    p.add_argument("--junit", default=None, help="JUnit XML report path (default: RUN_DIR/report.xml)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--check", action="store_true", help="only validate the scenario file and exit")
    p.add_argument("-i", "--interface", default=None, help="python-can interface (default: start a loopback hub)")
    p.add_argument("-c", "--channel", default=None, help="python-can channel")
    p.add_argument("-b", "--bitrate", type=int, default=None, help="bit rate")
    p.add_argument("--bus-kwargs", nargs="+", default=None, metavar="KEY=VALUE", help="extra bus arguments")
    add_mirror_arguments(p)
    p.set_defaults(func=cmd_rehearse)


def cmd_rehearse(args) -> int:
    from bus.mirror import bus_args_from

    from .run import node_bus_args

    sc = load_scenario(args.scenario)
    if args.check:
        print(f"{args.scenario}: {len(sc.steps)} steps, {len(sc.expect)} expectations: valid")
        return 0
    bus_args = node_bus_args(args)
    if not 0.1 <= args.external_timeout <= 3600:
        raise ConfigError("--external-timeout", "", f"{args.external_timeout} is out of range (allowed 0.1 .. 3600 s)")
    opts = Options(runs_dir=Path(args.runs_dir), name=args.name, external=args.external, bus_args=bus_args,
                   mode=args.mode, external_timeout_s=args.external_timeout, mirror=bus_args_from(args),
                   plots=not args.no_plots, junit=Path(args.junit) if args.junit else None)
    _, summary = rehearse(sc, opts, log=lambda s: print(s, flush=True))
    return 0 if summary["rehearsal"]["passed"] else 1
