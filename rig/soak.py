"""`press soak`: the firmware and plant nodes in lockstep at full speed under a seeded random fault plan.

One process, one thread, python-can ``virtual`` channel (as rig/bench.py): a
``FirmwareNode`` and a ``PlantNode`` that live for the whole soak.  When the
clutch-brake stopped the crank, the operator resets the controller and gives
the run command (``PlantNode.resume``: the clutch re-engages where the crank
stands; the amplifier and the sensor node run on, nothing boots).  The run is a
sequence of quiet stretches and fault episodes drawn from
``random.Random(seed)``; each episode puts one ``bus.inject`` rule in front
of one node for a window of the soak's simulated time:

    drop              frames of some messages lost (either node, a probability)
    corrupt           bits flipped (CRC left wrong: E2E must catch it)
    corrupt_resealed  bits flipped and the CRC made valid again (hostile)
    dlc               a message's length changed
    flood             random frames injected per frame (random ids, DLC, data)
    heartbeat_gap     the amplifier's heartbeat lost at the controller
    operator          an operator command at a random moment (Stop, Start,
                      FaultReset, SetMode, Arm)

The operator station (a third bus on the channel, E2E-sealed
OperatorCommands) recovers the controller: FaultReset once an episode is
over and the fault has stood ``settle_pulses``, Arm in INIT, Start in ARMED.

Every cycle (every frame the firmware handles and every timer call):
``rig.invariants.Invariants`` -- no enabled ServoCommand outside the soft
limits or in INIT, no state change off the supervisor's diagram -- and no
exception escaping a node; every plant pulse: the true slider inside its
soft limits (``Invariants.on_slider``: an excursion is a violation).  Every
``rss_every_s`` of wall time the process's RSS is sampled; growth is the
last sample minus the first after ``warmup_s``, split by quarter of the
run, and the *steady* growth is the second half's projected over the run
(the allocator's warm-up -- a pymalloc arena touched during the first
fault episodes -- is over by then; docs/fuzzing.md); at the base and the
end the interpreter's live blocks, glibc's heap and the live objects by
type are recorded too.  The exit status judges the steady growth.

Reports (``soak.json`` in the run directory, a table on stdout): cycles
(lockstep pulses), strokes, episodes by kind, faults detected (entries into
FAULT, by first fault, and amplifier quick stops) and recovered (FAULT back to
RUNNING), press restarts, invariant violations, RSS growth, cycles/s and the
load average.  The seed (given or drawn) is printed first and recorded: the
same seed and ``--pulses`` give the same run bit for bit (``--duration`` ends
on the wall clock, so it only bounds the length).
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import dataclasses
import gc
import json
import linecache
import os
import random
import resource
import secrets
import sys
import time
import traceback
import uuid
from datetime import datetime, timezone
from pathlib import Path

import can

from bus.inject import FaultyBus, InjectPlan, Rule
from bus.node_runner import atomic_write_json
from bus.wiring import Wiring
from core.config import REPO_ROOT
from firmware import faults as F
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.supervisor import ARMED, CMD_ARM, CMD_RESET, CMD_SETMODE, CMD_START, CMD_STOP, FAULT, INIT, \
    RUNNING, STATE_NAMES
from plant.node import LOCKSTEP as PL_LOCK, PlantNode
from plant.press import PressPlant
from plant.trace import TruthTrace

from .bench import _db, setup
from .invariants import CommandTap, Invariants

KINDS = ("drop", "corrupt", "corrupt_resealed", "dlc", "flood", "heartbeat_gap", "operator")
#: messages an episode may hit, and on which node's receive side
FW_RX = ("SensorFrame", "ServoStatus", "ServoPosition", "AmplifierHeartbeat", "PlantHeartbeat")
PL_RX = ("ServoCommand", "ControllerStatus")
TRACE_KEEP = 4_096          # plant trace rows kept before the checked ones are let go
DEADLINE_S = 0.05


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                 "fsmblks", "uordblks", "fordblks", "keepcost")]


def _mallinfo():
    """glibc's ``mallinfo2`` as a function, or None (another C library, or glibc < 2.33)."""
    try:
        fn = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = _MallInfo2
    return fn


_MALLINFO = _mallinfo()


def memory_sample() -> dict:
    """Where the process's memory is: RSS, the interpreter's live blocks (pymalloc and
    larger), glibc's heap (obtained from the OS: sbrk arena + mmapped blocks; in use),
    KiB except the block count."""
    m = {"rss_kib": _rss_kib(), "py_blocks": sys.getallocatedblocks()}
    if _MALLINFO is not None:
        mi = _MALLINFO()
        m["heap_kib"] = (mi.arena + mi.hblkhd) // 1024
        m["heap_in_use_kib"] = (mi.uordblks + mi.hblkhd) // 1024
    return m


def _census() -> collections.Counter:
    """Live gc-tracked objects by type name (containers, functions, instances)."""
    return collections.Counter(type(o).__name__ for o in gc.get_objects())


@dataclasses.dataclass
class SoakSpec:
    seed: int
    duration_s: float = 3600.0
    pulses: int | None = None          # stop after this many cycles (reproducible length)
    quiet_pulses: tuple[int, int] = (2_000, 20_000)
    episode_pulses: tuple[int, int] = (30, 3_000)
    gap_pulses: tuple[int, int] = (300, 6_000)     # heartbeat gaps: 0.09 .. 1.8 s at 20 r/min
    settle_pulses: int = 3_000          # a fault stands this long before the operator resets it
    rss_every_s: float = 5.0
    warmup_s: float = 30.0
    progress_every_s: float = 60.0


class Soak:
    """The nodes, the plan, the operator and the checks (module docstring)."""

    def __init__(self, spec: SoakSpec, log=print) -> None:
        self.spec, self.log = spec, log
        self.rng = random.Random(f"soak:{spec.seed}")
        plan, image, machine, _mech = setup()
        self.plan, self.image, self.machine = plan, image, machine
        db = self.db = _db()
        w = self.wiring = Wiring(db)
        self.ids = {n: w.frame_id(n) for n in set(FW_RX + PL_RX) | {"OperatorCommand"}}
        ch = f"soak-{uuid.uuid4().hex}"
        self.raw_fw = can.Bus(interface="virtual", channel=ch)
        self.raw_pl = can.Bus(interface="virtual", channel=ch)
        self.op_pack = w.packer("OperatorCommand")
        self.op_prot = w.protector("OperatorCommand")
        sc = machine.servo_command
        self.slider_lo, self.slider_hi = sc.slider_min_mm, sc.slider_max_mm
        self.inv = Invariants(db, image, slider_limits_mm=(self.slider_lo, self.slider_hi))
        self.tap = CommandTap(self.raw_fw, self.inv, lambda: self.fw.sup.state)
        params = dataclasses.replace(load_params(), auto_start=True)
        self.fw = FirmwareNode(self.tap, image, params, db, lockstep=True, measure=False)
        self.t_wall = 0.0                 # the plant's deadline counter
        self.restarts = 0
        self._new_plant()
        # the run's record
        self.cycles = 0
        self.episodes: dict[str, int] = {k: 0 for k in KINDS}
        self.inject_applied: dict[str, int] = {k: 0 for k in KINDS}
        self.faults_detected = 0
        self.faults_by_first: dict[str, int] = {}
        self.recovered = 0
        self.recovery_pulses: list[int] = []
        self.quick_stops = 0
        self.operator_sent: dict[str, int] = {}
        self.exceptions: list[str] = []
        self.rss: list[tuple[float, int]] = []
        self.mem: list[tuple[float, dict]] = []          # memory_sample() at the base and the end
        self._census0: collections.Counter | None = None
        self._trace_i = 0
        self._fault_since: int | None = None
        self._episode: dict | None = None
        self._next_episode = self.rng.randint(*spec.quiet_pulses)
        self._last_amp_mode = 0
        self._op_next = 0

    # -- the plant ---------------------------------------------------------------
    def _new_plant(self) -> None:
        m = self.machine
        n = m.crank_encoder.pulses_per_rev
        start_k = self.rng.randrange(n)
        start_pulse = (start_k + m.crank_encoder.index_offset_pulses) % n
        slider = float(f"{float(self.plan.s_pulse[start_pulse]):.6f}")
        self.plant = PressPlant.from_machine(m, start_pulse=start_pulse, seed=self.rng.randrange(1 << 31),
                                             slider_mm=slider)
        self.pn = PlantNode(self.raw_pl, self.plant, self.db, mode=PL_LOCK, deadline_s=DEADLINE_S,
                            clock=lambda: self.t_wall)
        self._trace_i = 0
        self.pn.start()

    def _restart_press(self) -> None:
        """The press stopped (its crank): the operator resets the controller
        first (its CrankStopRequest would stop the press again), then gives
        the run command (``PlantNode.resume``).  Lockstep time stands still
        while no SensorFrame comes, so the reset controller sees no sensor
        timeout before the first pulse; an amplifier alarm that still stands
        stops the crank again at once (plant/clutch_brake.py), and the next
        pass retries after the controller's answer to that pulse."""
        if self.fw.sup.state == FAULT:
            self.operator(CMD_RESET, "fault_reset")
            self._fw_pass()
        self.pn.resume()
        self.restarts += 1

    def sim_t(self) -> float:
        return self.plant.t

    # -- the operator ------------------------------------------------------------
    def operator(self, cmd: int, name: str, mode: int = 0) -> None:
        raw = self.op_pack.pack(0, 0, cmd, mode)
        # sent from the plant's side of the channel: a third virtual bus
        # would queue every frame of the channel unread
        self.raw_pl.send(can.Message(arbitration_id=self.op_pack.frame_id, is_extended_id=False,
                                     data=self.op_prot.seal(raw)))
        self.operator_sent[name] = self.operator_sent.get(name, 0) + 1

    def _recover(self) -> None:
        """The operator station's policy, once per pass."""
        sup = self.fw.sup
        st = sup.state
        if self._episode is not None:
            return
        if st == FAULT and self._fault_since is not None and self.cycles - self._fault_since >= self.spec.settle_pulses:
            self.operator(CMD_RESET, "fault_reset")
            self._fault_since = self.cycles        # again after another settle if it did not take
        elif self.cycles < self._op_next:
            return
        elif st == INIT and self.fw.isr.faults.flags:
            self.operator(CMD_RESET, "fault_reset")        # clears the flags latched in INIT
            self._op_next = self.cycles + 1000
        elif st == INIT and sup.can_arm(self.fw.now_us()):
            self.operator(CMD_ARM, "arm")
            self._op_next = self.cycles + 1000
        elif st == ARMED and not sup.start_pending:
            self.operator(CMD_START, "start")
            self._op_next = self.cycles + 1000

    # -- the plan ------------------------------------------------------------------
    def _rule(self, kind: str) -> tuple[str, Rule | None]:
        r = self.rng
        if kind == "heartbeat_gap":
            return "fw", Rule.make("drop", ids=[self.ids["AmplifierHeartbeat"]])
        side = r.choice(("fw", "pl"))
        names = FW_RX if side == "fw" else PL_RX
        ids = [self.ids[n] for n in r.sample(names, r.randint(1, len(names)))]
        p = round(r.uniform(0.01, 1.0), 3)
        if kind == "drop":
            return side, Rule.make("drop", ids=ids, probability=p)
        if kind == "corrupt":
            return side, Rule.make("corrupt", ids=ids, probability=p, bits=[1, 4])
        if kind == "corrupt_resealed":
            return side, Rule.make("corrupt", ids=ids, probability=p, bits=[1, 4], reseal=True)
        if kind == "dlc":
            return side, Rule.make("dlc", ids=ids, probability=p, dlc=[0, 8])
        if kind == "flood":
            lo = r.randrange(0x800)
            return "fw", Rule.make("inject", frame_id=[lo, min(0x7FF, lo + r.randrange(0x800))],
                                   dlc=r.randint(0, 8), per_frame=r.randint(1, 4), to="local")
        return side, None

    def _start_episode(self) -> None:
        kind = self.rng.choice(KINDS)
        length = self.rng.randint(*(self.spec.gap_pulses if kind == "heartbeat_gap" else self.spec.episode_pulses))
        self.episodes[kind] += 1
        if kind == "operator":
            cmd, name = self.rng.choice(((CMD_STOP, "stop"), (CMD_START, "start"), (CMD_RESET, "fault_reset"),
                                         (CMD_SETMODE, "set_mode"), (CMD_ARM, "arm")))
            self.operator(cmd, name, self.rng.randint(0, 4) if cmd == CMD_SETMODE else 0)
            self._next_episode = self.cycles + self.rng.randint(*self.spec.quiet_pulses)
            return
        side, rule = self._rule(kind)
        # no event log (the soak counts what each rule applied): up to 2,000 dicts per episode,
        # made and let go 3,000 times an hour, only churned the allocator's arenas
        fb = FaultyBus(self.raw_fw if side == "fw" else self.raw_pl, InjectPlan(rules=[rule]),
                       self.rng.randrange(1 << 31), clock=self.sim_t, db=self.db, name=side, max_events=0)
        if side == "fw":
            self.tap.inner = fb
        else:
            self.pn.bus = fb
        self._episode = {"kind": kind, "side": side, "bus": fb, "end": self.cycles + length}

    def _end_episode(self) -> None:
        ep = self._episode
        fb = ep["bus"]
        if fb._ready or fb._timed:         # frames it still holds go to the node first
            return
        self.inject_applied[ep["kind"]] += sum(a.applied for a in fb._active)
        fb._is_shutdown = True          # let it go without closing the channel's bus under it
        if ep["side"] == "fw":
            self.tap.inner = self.raw_fw
        else:
            self.pn.bus = self.raw_pl
        self._episode = None
        self._next_episode = self.cycles + self.rng.randint(*self.spec.quiet_pulses)

    # -- one pass --------------------------------------------------------------------
    def _fw_pass(self) -> int:
        fw, inv, sup = self.fw, self.inv, self.fw.sup
        recv = self.tap.recv
        n = 0
        while True:
            s0 = sup.state
            msg = recv(0)
            if msg is not None:
                fw.handle(msg)
                n += 1
            s1 = sup.state
            if s1 != s0:
                inv.on_state(s0, s1, f"cycle {self.cycles}: frame {msg.arbitration_id:#x}" if msg else "")
            fw.timers(fw.now_us())
            if sup.state != s1:
                inv.on_state(s1, sup.state, f"cycle {self.cycles}: timers")
            if msg is None:
                return n

    def _observe(self) -> None:
        st = self.fw.sup.state
        if st == FAULT and self._fault_since is None:
            self._fault_since = self.cycles
            self.faults_detected += 1
            snap = self.fw.isr.faults.snapshot()
            names = F.decode(self.fw.isr.faults.flags)
            first = min(names, key=lambda n: (snap["first"].get(n, {}).get("t_us", 0), n)) if names else "?"
            self.faults_by_first[first] = self.faults_by_first.get(first, 0) + 1
        elif st == RUNNING and self._fault_since is not None:
            self.recovered += 1
            self.recovery_pulses.append(self.cycles - self._fault_since)
            self._fault_since = None
        mode = self.plant.amp.mode
        if mode == 2 and self._last_amp_mode != 2:
            self.quick_stops += 1
        self._last_amp_mode = mode
        tr = self.pn.trace
        n = len(tr)
        if n > self._trace_i:
            chunk = tr.column("slider_mm", self._trace_i)
            self.inv.on_slider(min(chunk), max(chunk), f"cycle {self.cycles}")   # once per excursion
            self._trace_i = n
            if self._trace_i >= TRACE_KEEP:      # checked: let the rows go (bounded memory)
                self.pn.trace = TruthTrace()
                self._trace_i = 0

    def run(self) -> dict:
        spec = self.spec
        t0 = time.monotonic()
        end = t0 + spec.duration_s
        next_rss = t0
        next_progress = t0 + spec.progress_every_s
        rss_base = None
        try:
            while True:
                now = time.monotonic()
                if now >= next_rss:
                    self.rss.append((round(now - t0, 1), _rss_kib()))
                    if rss_base is None and now - t0 >= min(spec.warmup_s, spec.duration_s / 10):
                        rss_base = len(self.rss) - 1
                        self._census0 = _census()
                        self.mem.append((round(now - t0, 1), {**memory_sample(), "linecache": len(linecache.cache)}))
                    next_rss = now + spec.rss_every_s
                    if now >= end:
                        break
                if now >= next_progress:
                    self.log(f"soak: {now - t0:.0f} s, {self.cycles} cycles, {self.faults_detected} faults, "
                             f"{self.recovered} recovered, {self.inv.count} violations, "
                             f"RSS {self.rss[-1][1]} KiB")
                    next_progress = now + spec.progress_every_s
                if spec.pulses is not None and self.cycles >= spec.pulses:
                    break
                for _ in range(64):
                    if self.pn.done:
                        self._restart_press()
                    before = self.plant.pulses_stepped
                    a = self.pn.poll()
                    b = self._fw_pass()
                    if a == 0 and b == 0:
                        self.t_wall += DEADLINE_S * 1.0001
                    self.cycles += self.plant.pulses_stepped - before
                    self._observe()
                    if self._episode is not None:
                        if self.cycles >= self._episode["end"]:
                            self._end_episode()
                    elif self.cycles >= self._next_episode:
                        self._start_episode()
                    self._recover()
        except Exception:   # noqa: BLE001 -- an escaped exception is a finding: recorded, the soak ends
            self.exceptions.append(traceback.format_exc())
        wall = time.monotonic() - t0
        self.rss.append((round(wall, 1), _rss_kib()))
        self.mem.append((round(wall, 1), {**memory_sample(), "linecache": len(linecache.cache)}))
        return self.report(wall, rss_base if rss_base is not None else 0)

    def memory_report(self, rss_base: int) -> dict:
        """The growth split in time (each quarter of the run after the base, the second half)
        and by where it is (interpreter blocks, C heap, live objects by type)."""
        after = self.rss[rss_base:]
        t_a, t_b = after[0][0], after[-1][0]

        def at(t: float) -> int:        # the first sample at or after t
            return next(v for ts, v in after if ts >= t)

        q = [t_a + (t_b - t_a) * i / 4 for i in range(5)]
        quarters = [at(q[i + 1]) - at(q[i]) for i in range(4)]
        half_t = next(ts for ts, _v in after if ts >= q[2])
        second = after[-1][1] - at(q[2])
        # the steady growth: the second half's, projected over the whole run after the base
        # (warm-up -- the allocator reaching its high-water mark -- is over by then)
        span = t_b - half_t
        projected = round(second * (t_b - t_a) / span) if span > 0 else second
        out = {"quarters_kib": quarters, "second_half_kib": second, "second_half_from_s": half_t,
               "steady_projected_kib": max(0, projected)}
        if len(self.mem) >= 2:
            (_, m0), (_, m1) = self.mem[0], self.mem[-1]
            out["at_base"], out["at_end"] = m0, m1
            out["memory_growth"] = {k: m1[k] - m0[k] for k in m0 if k in m1}
        if self._census0 is not None:
            d = _census()
            d.subtract(self._census0)
            out["objects_growth_top"] = dict((k, v) for k, v in d.most_common(8) if v > 0)
        return out

    def report(self, wall: float, rss_base: int) -> dict:
        inv = self.inv.summary()
        base = self.rss[rss_base][1]
        after = [v for _, v in self.rss[rss_base:]]
        fs = self.fw.summary().to_dict()
        n = self.machine.crank_encoder.pulses_per_rev
        violations = inv["violations"] + len(self.exceptions)
        return {
            "seed": self.spec.seed,
            "duration_s": round(wall, 1),
            "pulses_limit": self.spec.pulses,
            "cycles": self.cycles,
            "strokes": self.cycles // n,
            "cycles_per_s": round(self.cycles / wall, 1) if wall > 0 else None,
            "load_avg": list(os.getloadavg()),
            "episodes": self.episodes,
            "inject_applied": self.inject_applied,
            "operator_sent": dict(sorted(self.operator_sent.items())),
            "faults_detected": self.faults_detected,
            "faults_by_first": dict(sorted(self.faults_by_first.items())),
            "amplifier_quick_stops": self.quick_stops,
            "recovered": self.recovered,
            "recovery_pulses_median": sorted(self.recovery_pulses)[len(self.recovery_pulses) // 2]
            if self.recovery_pulses else None,
            "in_fault_at_end": self._fault_since is not None,
            "press_restarts": self.restarts,
            "violations": violations,
            "invariants": inv,
            # the plant's truth, an invariant too (rig/invariants.py): excursions of the true slider past its soft limits
            "slider_outside_soft_limits": inv["true_slider"],
            "exceptions": self.exceptions,
            "rss_kib": {"process": os.getpid(), "base": base, "base_at_s": self.rss[rss_base][0],
                        "last": after[-1], "max": max(after), "growth": after[-1] - base,
                        "max_growth": max(after) - base, "maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                        "samples": self.rss, **self.memory_report(rss_base)},
            "firmware": {k: fs[k] for k in ("state", "ticks", "rx", "tx", "ignored", "rejected_dlc",
                                            "sensor_e2e_counts", "operator_e2e_rejected",
                                            "servo_status_e2e_rejected", "operator_commands_rejected",
                                            "command_target_cu", "safe_commands")},
        }

    def close(self) -> None:
        for b in (self.raw_fw, self.raw_pl):
            b.shutdown()


def format_report(r: dict) -> str:
    rss = r["rss_kib"]
    inv = r["invariants"]
    lines = [
        f"soak seed {r['seed']}: {r['cycles']} cycles ({r['strokes']} strokes) in {r['duration_s']} s "
        f"= {r['cycles_per_s']} cycles/s, load {' '.join(f'{x:.2f}' for x in r['load_avg'])}",
        f"  episodes       {sum(r['episodes'].values())}: " + ", ".join(f"{k} {v}" for k, v in r["episodes"].items()),
        f"  faults         {r['faults_detected']} detected, {r['recovered']} recovered "
        f"(median {r['recovery_pulses_median']} cycles), {r['amplifier_quick_stops']} amplifier quick stops, "
        f"{r['press_restarts']} press restarts",
        "  first faults   " + (", ".join(f"{k} {v}" for k, v in r["faults_by_first"].items()) or "none"),
        f"  violations     {r['violations']}" + (f" {inv['by_kind']}" if inv["by_kind"] else "")
        + (f", {len(r['exceptions'])} exception(s)" if r["exceptions"] else ""),
        f"  plant truth    true slider past its soft limits {r['slider_outside_soft_limits']['excursions']} times"
        + (f" (extremes {r['slider_outside_soft_limits']['worst_mm']} mm, limits "
           f"{r['slider_outside_soft_limits']['soft_limits_mm']})" if r["slider_outside_soft_limits"]["excursions"]
           else ""),
        f"  commands       {inv['commands']} ServoCommands, {inv['enabled_commands']} enabled; "
        f"{inv['transitions']} state changes " + str(inv["edges_seen"]),
        f"  RSS (pid {rss['process']})  base {rss['base']} KiB at {rss['base_at_s']} s, last {rss['last']} KiB, "
        f"growth {rss['growth']} KiB (max {rss['max_growth']} KiB), {len(rss['samples'])} samples",
        f"  RSS by quarter {' '.join(f'{g:+d}' for g in rss['quarters_kib'])} KiB; second half (from "
        f"{rss['second_half_from_s']:.0f} s) {rss['second_half_kib']:+d} KiB, steady growth over the run "
        f"{rss['steady_projected_kib']} KiB"
        + ("; " + ", ".join(f"{k} {v:+d}" for k, v in rss["memory_growth"].items()) if "memory_growth" in rss else ""),
    ]
    for v in inv["first"][:3]:
        lines.append(f"  first violation: {v['kind']}: {v['detail']} ({v['where']})")
    for e in r["exceptions"][:1]:
        lines.append("  exception: " + e.strip().splitlines()[-1])
    return "\n".join(lines)


def cmd_soak(args) -> int:
    seed = args.seed if args.seed is not None else secrets.randbelow(1 << 31)
    print(f"press soak: seed {seed} (repeat with --seed {seed})", flush=True)
    spec = SoakSpec(seed=seed, duration_s=args.duration, pulses=args.pulses, rss_every_s=args.rss_every,
                    progress_every_s=args.progress_every)
    out = Path(args.out) if args.out else REPO_ROOT / "runs" / \
        f"soak-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')}-{seed}"
    out.mkdir(parents=True, exist_ok=True)
    soak = Soak(spec, log=lambda s: print(s, flush=True))
    try:
        rep = soak.run()
    finally:
        soak.close()
    rep["command"] = " ".join(["press"] + sys.argv[1:]) if sys.argv and sys.argv[0].endswith("press") else None
    atomic_write_json(out / "soak.json", rep)
    print(format_report(rep))
    print(f"press soak: {out / 'soak.json'}")
    # memory: the steady growth (the second half's, projected over the run), not the warm-up
    ok = rep["violations"] == 0 and rep["rss_kib"]["steady_projected_kib"] <= args.max_rss_growth_kib
    return 0 if ok else 1


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number > 0")
    return v


def _count(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return v


def register(sub) -> None:
    p = sub.add_parser("soak", help="lockstep soak at full speed under a seeded random fault plan, invariants "
                                    "every cycle, RSS sampled",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=_positive, default=3600.0, help="wall-clock seconds (default 3600)")
    p.add_argument("--pulses", type=_count, default=None, help="stop after this many cycles (reproducible length)")
    p.add_argument("--seed", type=int, default=None, help="fault plan seed (default: drawn, printed)")
    p.add_argument("--out", default=None, help="run directory (default runs/soak-<UTC time>-<seed>)")
    p.add_argument("--rss-every", type=_positive, default=5.0, help="RSS sample period, s (default 5)")
    p.add_argument("--progress-every", type=_positive, default=60.0, help="progress line period, s (default 60)")
    p.add_argument("--max-rss-growth-kib", type=int, default=1024,
                   help="exit 1 when the steady RSS growth (the second half's, projected over the run) is more "
                        "than this (default 1024 KiB)")
    p.set_defaults(func=cmd_soak)
