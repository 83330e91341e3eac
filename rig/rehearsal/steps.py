"""The step runner of a rehearsal: one method per scenario step kind, each acting and then checking its outcome.

``Rehearsal(sc, opts, session, station)`` runs ``sc.steps`` in order
(``run_steps``): a step waits for its ``at_count`` first when it has one,
then acts through the operator station (rig/operator.py) and waits, within
its timeout, for what the bus must show (the state ControllerStatus
reports, the parameter acknowledgement, the index pulses of a run); a
failed step fails the rest as skipped.  Each ``StepResult`` keeps the
step's span in bus.log (frames at its start, action and end) for the
expectations.  ``bring_up`` starts the emulated nodes through the session
(up when their heartbeats are on the bus) or waits for the external side's
heartbeats.  ``inject`` arms the injection plan of an emulated node
(SIGUSR2; each inject step's rules are dormant until their trigger).
``teardown`` lets the plant finish its cycles (SIGUSR1), then stops the
controller before the press.  State, command and mode codes are the DBC's
(the station's value tables).
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from core.config import DEFAULT_MACHINE, REPO_ROOT
from firmware import param_store as PR
from firmware.config import to_q
from firmware.faults import decode
from plant.node import CYCLES_DONE

from .. import junit
from ..operator import OperatorStation
from ..procs import press_argv
from ..scenario import RehearsalScenario, Step
from ..session import RunFailed, RunSession, realtime_args, resolve_fifo

ALIGN_COUNTS = 500          # a run step starting within this many counts after the index counts that cycle
AT_COUNT_TIMEOUT_S = 120.0  # a step's at_count: at most one revolution away, in lockstep on a busy machine too
FINISH_WAIT_S = 10.0        # teardown: time the plant has to finish its cycles after SIGUSR1
STOP_GRACE_S = 10.0


#: how long the arm step waits for ARMED before pressing ARM again
ARM_RETRY_S = 0.5


@dataclass
class Options:
    runs_dir: Path = Path("runs")
    name: str | None = None
    external: str | None = None           # None, "firmware" or "plant"
    bus_args: list[str] = field(default_factory=list)
    hub: bool = False                     # no bus_args: the loopback hub instead of a press_ipc channel
    fifo: int | None = None               # real time: the nodes' SCHED_FIFO (None: 80 where permitted; 0: off)
    mode: str | None = None               # overrides the scenario's
    external_timeout_s: float = 10.0
    mirror: dict | None = None            # bus.mirror open_bus kwargs
    plots: bool = True
    junit: Path | None = None             # default: run_dir/report.xml
    image_dir: Path = REPO_ROOT / "out" / "plan"
    deadline_ms: float = 1000.0
    hub_port: int | None = None           # the loopback hub's fixed TCP port (None: a free one)
    impl: str = "python"                  # the emulated controller's ISR: python or c (firmware/c)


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


class Rehearsal:
    def __init__(self, sc: RehearsalScenario, opts: Options, session: RunSession, log) -> None:
        self.sc, self.opts, self.ses, self.log = sc, opts, session, log
        self.run_dir = session.run_dir
        self.mode = opts.mode or sc.mode
        self.nodes = session.nodes
        self.station: OperatorStation | None = None
        self.results = [StepResult(s) for s in sc.steps]
        self.plan = None
        self.rpm = 0.0                   # the run's crank speed (the scenario's rpm or the profile's)
        self.image = None
        self.image_path: Path | None = None
        self.controller_file: Path | None = None
        self.seed = 0
        self.hostlat = None          # real time: rig.hostlat Timeline of the cyclictest beside the run
        self.end_pos: int | None = None
        self.injections: list[dict] = []

    # -- helpers ----------------------------------------------------------------
    @property
    def emulates(self) -> set[str]:
        return {"firmware", "plant"} - {self.opts.external}

    @property
    def bus_args(self) -> list[str]:
        return self.ses.bus_args

    def _state(self, name: str) -> int:
        return self.station.state_codes[name]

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
        return ", ".join(decode(self.station.fault_flags)) or "none"

    def _expect_state(self, want: str, timeout_s: float) -> None:
        """Wait for a state; on the way to another state a FAULT fails at once."""
        code, fault = self._state(want), self._state("FAULT")
        self._wait(lambda s: s.state == code or s.state == fault, timeout_s, want)
        if self.station.state != code:
            raise StepFailed(f"{want}: the controller went to FAULT ({self._faults()})")

    def _hb_names(self, *roles: str) -> dict[int, str]:
        db = self.ses.db
        ids = [self.station.hb[r] for r in roles]
        return {i: f"{db.get_message_by_frame_id(i).name} 0x{i:03X}" for i in ids}

    # -- steps ----------------------------------------------------------------
    def step_bring_up(self, st: Step, o: dict) -> str:
        """The emulated firmware first (the plant's first frame needs an
        answer), then the plant.  An external firmware is waited for after
        the plant has started: a lockstep controller's clock only runs with
        the sensor frames, so its periodic heartbeat needs the press turning."""
        bus_desc = " ".join(self.bus_args)
        try:
            if "firmware" in self.emulates:
                self.ses.start_node("firmware", self._firmware_argv(), ["controller"], o["timeout_s"])
            if "plant" in self.emulates:
                self.ses.start_node("plant", self._plant_argv(), ["amplifier", "plant"], o["timeout_s"])
        except RunFailed as exc:
            raise StepFailed(f"the emulated node did not come up: {exc}") from None
        if "plant" not in self.emulates:
            self._external_heartbeat(self._hb_names("amplifier", "plant"), "plant", bus_desc)
        if "firmware" not in self.emulates:
            self._external_heartbeat(self._hb_names("controller"), "firmware", bus_desc)
        # the controller arms only on a ServoPosition confirmed by the next one
        # (docs/command-invariant.md): an Arm before the second is refused
        self._wait(lambda s: s.sensor_frames > 0 and s.status_frames > 0 and s.servo_positions >= 2, o["timeout_s"],
                   "the first SensorFrame and ControllerStatus and two ServoPositions")
        return (f"controller {self.station.state_name()}, crank count {self.station.k}; "
                f"emulated: {', '.join(sorted(self.emulates)) or 'none'}")

    def _firmware_argv(self) -> list[str]:
        return press_argv("firmware", "--config", str(self.controller_file), "--image", str(self.image_path),
                          "--out", str(self.run_dir / "firmware"), "--rpm", f"{self.rpm:g}", "--impl", self.opts.impl,
                          *(["--lockstep"] if self.mode == "lockstep" else []), *self.bus_args,
                          *self._rt_args("firmware"), *self._inject_args("firmware"))

    def _plant_argv(self) -> list[str]:
        sc = self.sc
        machine = self.plan.machine
        start_pulse = int(machine.simulation.start_crank_pulse)
        slider = float(self.plan.s_pulse[start_pulse % len(self.plan.s_pulse)])
        return press_argv("plant", "--machine", str(sc.machine or DEFAULT_MACHINE), "--mode", self.mode,
                          "--seed", str(self.seed), "--slider-mm", f"{slider:.6f}", "--out",
                          str(self.run_dir / "plant"), "--deadline-ms", f"{self.opts.deadline_ms:g}", "--linger",
                          "--rpm", f"{self.rpm:g}", *self.bus_args,
                          *self._rt_args("plant"), *self._inject_args("plant"))

    def _rt_args(self, who: str) -> list[str]:
        """Real time: the node's set-up (rig/session.py realtime_args)."""
        if self.mode != "realtime":
            return []
        return realtime_args(who, resolve_fifo(self.opts.fifo))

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
        """Press ARM, and again every ARM_RETRY_S while the controller stays in
        INIT, as an operator does: the firmware refuses to arm until it holds a
        confirmed servo position (two ServoPosition frames that agree), which
        right after bring-up it may not have yet."""
        end = time.monotonic() + o["timeout_s"]
        init, armed, fault = self._state("INIT"), self._state("ARMED"), self._state("FAULT")
        presses = 0
        while True:
            self.station.command("arm")
            presses += 1
            left = end - time.monotonic()
            if self._wait_quiet(lambda s: s.state in (armed, fault), min(ARM_RETRY_S, max(left, 0.0))):
                break
            if self.station.state != init or time.monotonic() >= end:
                break
        self._expect_state("ARMED", max(end - time.monotonic(), 0.0))
        return "ARMED" if presses == 1 else f"ARMED (ARM pressed {presses} times)"

    def _wait_quiet(self, pred, timeout_s: float) -> bool:
        try:
            return self.station.wait_for(pred, timeout_s, self._alive)
        except RuntimeError as exc:
            raise StepFailed(str(exc)) from None

    def step_start(self, st: Step, o: dict) -> str:
        self.station.command("start")
        self._expect_state("RUNNING", o["timeout_s"])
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
        m = self.station.modes[o["mode"]]
        fault = self._state("FAULT")
        self.station.command("set_mode", m)
        self._wait(lambda s: s.mode == m or s.state == fault, o["timeout_s"], f"mode {o['mode']}")
        if self.station.mode != m:
            raise StepFailed(f"the controller went to FAULT ({self._faults()}) instead of mode {o['mode']}")
        return f"mode {o['mode']}"

    def step_set_gains(self, st: Step, o: dict) -> str:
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
            want = "ARMED" if self.station.state == self._state("RUNNING") else "FAULT"
        self.station.command("stop")
        self._expect_state(want, o["timeout_s"])
        return want

    def step_fault_reset(self, st: Step, o: dict) -> str:
        want = o["expect_state"]
        code = self._state(want)
        self.station.command("fault_reset")
        self._wait(lambda s: s.state == code, o["timeout_s"], want)
        return want

    def step_inject(self, st: Step, o: dict) -> str:
        node = o["node"]
        proc = self.ses.node(node)
        if proc is None or not proc.alive():
            raise StepFailed(f"the {node} is not running here (external, or not brought up): cannot inject")
        n = [s.index for s in self._inject_steps(node)].index(st.index) + 1
        os.kill(proc.proc.pid, signal.SIGUSR2)
        self.injections.append({"step": st.name, "node": node, "trigger": n, "plan": str(o["plan"]),
                                "log_frame": self.station.position(), "crank_count": self.station.k})
        return f"{Path(o['plan']).name} armed in the {node} (trigger {n}) at crank count {self.station.k}"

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
        plant = self.ses.node("plant")
        if plant is not None and plant.alive():
            try:
                os.kill(plant.proc.pid, signal.SIGUSR1)
            except ProcessLookupError:
                pass
            end = time.monotonic() + FINISH_WAIT_S
            done = self.run_dir / "plant" / CYCLES_DONE
            while time.monotonic() < end and plant.alive() and not done.exists():
                time.sleep(0.02)
        return self.ses.stop(("firmware", "plant"), STOP_GRACE_S)
