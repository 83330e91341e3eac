"""The fuzz targets: one ``Target`` per parser or node, each a function of one byte string.

Every target reads its input through ``Reader`` (a byte string as a stream
of bounded integers: the fuzzer's mutations map onto frame identifiers,
DLCs, signal values, operations), runs it, and raises ``Finding`` when a
check fails; any other exception escaping is a finding too (the engine
records the input as a crash).  Checked on every input:

* no exception escapes the code under test (a parser's own documented
  error -- ``ConfigError``, ``ImageError``, ``ProtocolError`` -- is the
  expected answer to bad input, and must be one line);
* firmware: no enabled ServoCommand outside the soft limits or in INIT, no
  state change off the supervisor's diagram (``rig.invariants``);
* plant: the amplifier takes no target outside its stroke limits and its
  state moves only along its diagram (DISABLED->ENABLED->QUICK_STOP->
  DISABLED, ENABLED->DISABLED); the physics stays finite;
* hub: the same byte stream split anywhere gives the same frames and the
  same verdict as whole, and every frame delivered parses back to what
  was sent; the per-client buffer stays bounded;
* the YAML loaders (machine, profile, controller, injection plan,
  scenario, sweep): only a one-line ``ConfigError`` naming the file;
* press_ipc: every datagram is either a valid python-can Message (its own
  ``check=True`` validation) or counted (HELLO, invalid);
* memory: the engine samples RSS (fuzz/engine.py).

Nodes are built once per process and reset between inputs with
``fuzz.snapshot.Snapshot``.
"""

from __future__ import annotations

import collections
import copy
import logging
import dataclasses
import math
import re
import shutil
import struct
import tempfile
import zlib
from pathlib import Path

import can
import yaml

from bus import e2e
from bus.dbc import e2e_data_id, load_database
from bus.hub import Hub, _Client
from bus.inject.plan import load_plan, plan_from_data
from bus.ipc import PressIpcBus
from bus.socketcand_protocol import parse_frame, split_messages
from bus.wiring import Wiring
from core.config import CONFIG_DIR, DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine, load_profile
from core.schema import ConfigError, overlay
from firmware import faults as F
from firmware.config import DEFAULT_CONTROLLER, build_params, load_controller, load_params
from firmware.isr import make_controller
from firmware.node import FirmwareNode
from firmware.ports import sensor_ports
from firmware.supervisor import STATE_NAMES
from firmware.synthetic import synthetic_image
from firmware.table_image import ImageError, TableImage
from plant.amplifier import DISABLED, ENABLED, QUICK_STOP
from plant.node import LOCKSTEP as PL_LOCK, PlantNode
from plant.press import PressPlant
from rig.bench import setup
from rig.invariants import Invariants
from rig.scenario import load_scenario
from rig.sweep.spec import load_sweep

from .names import TARGETS as NAMES
from .snapshot import Snapshot


class Finding(AssertionError):
    """A check failed on this input."""


class Reader:
    """A byte string read as bounded integers; past its end every read gives the low bound."""

    __slots__ = ("d", "i")

    def __init__(self, data: bytes) -> None:
        self.d = data
        self.i = 0

    def left(self) -> int:
        return len(self.d) - self.i

    def int(self, lo: int, hi: int) -> int:
        span = hi - lo + 1
        if span <= 1:
            return lo
        n = (span - 1).bit_length() + 7 >> 3
        chunk = self.d[self.i:self.i + n]
        self.i += n
        if not chunk:
            return lo
        return lo + int.from_bytes(chunk, "little") % span

    def bool(self) -> bool:
        return bool(self.int(0, 1))

    def bytes(self, n: int) -> bytes:
        b = self.d[self.i:self.i + n]
        self.i += n
        return b + bytes(n - len(b))

    def pick(self, seq):
        return seq[self.int(0, len(seq) - 1)]


INTERESTING32 = (0, 1, -1, 2, 127, 128, 255, 256, 32767, -32768, 65535, 65536, (1 << 31) - 1, -(1 << 31),
                 (1 << 30), -(1 << 30), 1_000_000, -1_000_000)


def _raw_range(sig) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


class Messages:
    """Random and valid payloads for the DBC's messages, sealed when they carry E2E."""

    def __init__(self, db) -> None:
        self.db = db
        self.w = Wiring(db)
        self.names = [m.name for m in db.messages]
        self.ids = [m.frame_id for m in db.messages]
        self.prot: dict[str, e2e.Protector] = {}
        self.ranges: dict[str, list[tuple[int, int]]] = {}
        for m in db.messages:
            if e2e_data_id(m) is not None:
                self.prot[m.name] = self.w.protector(m.name)
            by = {s.name: _raw_range(s) for s in m.signals}
            self.ranges[m.name] = [by[s] for s in self.w.packer(m.name).signals]

    def packer(self, name):
        return self.w.packer(name)

    def raw_signals(self, name: str, r: Reader, **fixed) -> list[int]:
        p = self.packer(name)
        out = []
        for sig, (lo, hi) in zip(p.signals, self.ranges[name]):
            if sig in fixed:
                out.append(fixed[sig])
            elif r.int(0, 7) == 0:
                out.append(max(lo, min(hi, r.pick(INTERESTING32))))
            else:
                out.append(r.int(lo, hi))
        return out

    def payload(self, name: str, r: Reader, seal: int = 1, **fixed) -> bytes:
        """seal: 0 as packed (CRC/counter as drawn), 1 sealed, 2 sealed then one bit flipped."""
        data = self.packer(name).pack(*self.raw_signals(name, r, **fixed))
        pr = self.prot.get(name)
        if pr is not None and seal:
            data = pr.seal(data)
            if seal == 2 and data:
                b = bytearray(data)
                i = r.int(0, len(b) * 8 - 1)
                b[i >> 3] ^= 1 << (i & 7)
                data = bytes(b)
        return data

    def frame(self, fid: int, data: bytes, ext: bool = False, rtr: bool = False, err: bool = False) -> can.Message:
        return can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err,
                           data=b"" if rtr else data, dlc=len(data), check=False)


class _TapBus:
    """A node's bus: sends are checked (firmware commands) and dropped; nothing to receive."""

    def __init__(self, on_send=None) -> None:
        self.on_send = on_send
        self.sent = 0

    def send(self, msg, timeout=None) -> None:
        self.sent += 1
        if self.on_send is not None:
            self.on_send(msg)

    def recv(self, timeout=None):
        return None

    def shutdown(self) -> None:
        pass


class Target:
    name = "?"
    #: a fresh build of the target compares the outputs of this many inputs (run twice) before fuzzing
    self_check = 0

    def __call__(self, data: bytes) -> None:
        raise NotImplementedError

    def digest(self) -> object:
        """What the last input did (for the reset self-check)."""
        return None

    def stats(self) -> dict:
        return {}


# -- the firmware node ---------------------------------------------------------

class _FwWorld:
    """A firmware node, its invariants, and the harness's own E2E senders (all snapshotted)."""

    def __init__(self, image, params, db, realtime: bool) -> None:
        self.t_us = 0
        self.realtime = realtime
        self.inv = Invariants(db, image)
        self.msgs = Messages(db)
        self.cmd_id = self.inv.cmd_id
        self.bus = _TapBus(self._on_send)
        self.node = FirmwareNode(self.bus, image, params, db, lockstep=not realtime, measure=False,
                                 clock_us=self.clock, perf_ns=_zero, wall_s=_zero_f)
        self.k = 0
        self.last_sensor = b""
        self.out: list[bytes] = []          # commands of this input (self-check digest), bounded

    def clock(self) -> int:
        return ((self.t_us + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)

    def _on_send(self, msg) -> None:
        if msg.arbitration_id == self.cmd_id:
            self.inv.on_command(msg.data, self.node.sup.state, "fuzz")
            if len(self.out) < 64:
                self.out.append(bytes(msg.data))


def _zero() -> int:
    return 0


def _zero_f() -> float:
    return 0.0


class FirmwareTarget(Target):
    """The firmware node's frame handling (firmware/node.py and below), lockstep and real time.

    Input: byte 0 picks the node (lockstep / real time), then operations until
    the input ends (at most ``MAX_OPS``): sensor frames on the plan (a chosen
    crank-count step, a linear-count offset, sealed, resealed after a bit
    flip, with a flipped bit, repeated), every other DBC message with drawn
    signals (sealed, unsealed, bit-flipped), the supervisor's inputs
    (heartbeat NMT states, every operator command raw 0..15), random
    identifiers / DLCs / payloads / extended, remote and error frames,
    foreign ServoCommands, time passing (real time: timeouts, the FAULT
    safe command), and macros (arm and start; a run of ticks on the plan)
    so sequences reach every supervisor state."""

    name = "firmware"
    self_check = 200
    MAX_OPS = 256

    def __init__(self) -> None:
        _plan, image, machine, _mech = setup()
        db = load_database()
        self.image = image
        # a catch-up fast enough (256 cu/tick^2) to end within the macros' runs of ticks on the plan
        params = dataclasses.replace(load_params(), auto_start=False, catch_accel=1 << 16)
        self.worlds = [_FwWorld(image, params, db, realtime=False), _FwWorld(image, params, db, realtime=True)]
        self.snaps = [Snapshot(w) for w in self.worlds]
        m = self.worlds[0].msgs
        self.msgs = m
        self.sensor = m.packer("SensorFrame")
        self.ids = {n: m.packer(n).frame_id for n in m.names}
        self.n = image.n
        self.states_reached = collections.Counter()
        self.edges = collections.Counter()
        self.faults_seen = collections.Counter()
        self.inputs = 0
        self.frames = 0
        self._digest = None

    # the operations -------------------------------------------------------------
    def _sensor(self, w: _FwWorld, r: Reader) -> bytes:
        step = r.int(0, 7)
        if step <= 4:
            w.k = (w.k + 1) % self.n
        elif step == 5:
            w.k = (w.k + r.int(0, 20)) % self.n
        elif step == 6:
            w.k = r.int(0, (1 << 14) - 1)          # the signal's whole range, past n too
        off = r.int(-4, 4) if r.int(0, 3) else r.int(-(1 << 21), (1 << 21) - 1)
        y = max(-(1 << 21), min((1 << 21) - 1, self.image.ref[w.k % self.n] + off))
        enc = 1 if r.int(0, 31) == 0 else 0
        idx = 1 if r.int(0, 31) == 0 else 0
        raw = self.sensor.pack(0, 0, idx, enc, w.k, r.int(0, 4095) if r.int(0, 15) == 0 else 0, y)
        pr = w.msgs.prot["SensorFrame"]
        how = r.int(0, 15)
        if how == 0:
            data = raw                                  # never sealed
        elif how == 1 and w.last_sensor:
            data = w.last_sensor                        # repeated (same counter)
        else:
            if how == 2:
                pr.seal(raw)                            # a counter skipped
            data = pr.seal(raw)
            if how == 3:
                b = bytearray(data)
                i = r.int(0, 63)
                b[i >> 3] ^= 1 << (i & 7)
                data = bytes(b)                         # CRC now wrong
            elif how == 4:
                b = bytearray(r.bytes(8))
                data = pr.seal(bytes(b))                # random payload, valid CRC
        w.last_sensor = data
        return data

    def _frame(self, w: _FwWorld, r: Reader) -> can.Message | None:
        m = self.msgs
        op = r.int(0, 15)
        fid = self.ids
        if op <= 5:
            return m.frame(fid["SensorFrame"], self._sensor(w, r))
        if op == 6:
            name = r.pick(("ServoStatus", "ServoPosition", "AmplifierHeartbeat", "OperatorCommand",
                           "ControllerParameter", "PlantHeartbeat"))
            return m.frame(fid[name], w.msgs.payload(name, r, seal=r.pick((1, 1, 1, 0, 2))))
        if op == 7:      # ServoPosition near what the controller commands, or anywhere
            k = w.k % self.n
            pos = r.pick((self.image.uc[k], self.image.uc[k] + r.int(-2000, 2000), self.image.slider_min_cu - 1,
                          self.image.slider_max_cu + 1, r.int(-(1 << 31), (1 << 31) - 1), r.pick(INTERESTING32)))
            return m.frame(fid["ServoPosition"], w.msgs.payload("ServoPosition", r, seal=1, ActualPosition=pos))
        if op == 8:
            return m.frame(fid["AmplifierHeartbeat"], bytes([r.pick((0, 4, 5, 127, r.int(0, 255)))]))
        if op == 9:      # every operator command raw value, sealed
            p = m.packer("OperatorCommand")
            data = p.pack(0, 0, r.int(0, 5) if r.int(0, 3) else r.int(0, 15), r.int(0, 15))
            return m.frame(fid["OperatorCommand"], w.msgs.prot["OperatorCommand"].seal(data))
        if op == 10:     # any identifier, DLC and payload
            f = r.int(0, 0x7FF) if r.int(0, 1) else r.pick(m.ids)
            return m.frame(f, r.bytes(r.int(0, 8)), ext=r.int(0, 15) == 0, rtr=r.int(0, 15) == 0,
                           err=r.int(0, 31) == 0)
        if op == 11:     # a known identifier with another length
            f = r.pick(m.ids)
            return m.frame(f, r.bytes(r.int(0, 8)))
        if op == 12:     # a foreign ServoCommand
            return m.frame(fid["ServoCommand"], w.msgs.payload("ServoCommand", r, seal=r.pick((0, 1, 2))))
        return None

    def _step(self, w: _FwWorld, fn) -> None:
        sup = w.node.sup
        s0 = sup.state
        fn()
        s1 = sup.state
        if s1 != s0:
            w.inv.on_state(s0, s1, "frame")
            self.states_reached[STATE_NAMES[s1]] += 1

    def _handle(self, w: _FwWorld, msg: can.Message) -> None:
        # _step twice, inline (the harness's cost on every frame)
        node = w.node
        sup = node.sup
        self.frames += 1
        s0 = sup.state
        node.handle(msg)
        s1 = sup.state
        if s1 != s0:
            w.inv.on_state(s0, s1, "frame")
            self.states_reached[STATE_NAMES[s1]] += 1
        node.timers(node.now_us())
        s2 = sup.state
        if s2 != s1:
            w.inv.on_state(s1, s2, "frame")
            self.states_reached[STATE_NAMES[s2]] += 1

    def _operator(self, w: _FwWorld, cmd: int) -> None:
        p = self.msgs.packer("OperatorCommand")
        self._handle(w, self.msgs.frame(self.ids["OperatorCommand"], w.msgs.prot["OperatorCommand"].seal(
            p.pack(0, 0, cmd, 0))))

    def __call__(self, data: bytes) -> None:
        r = Reader(data)
        wi = r.int(0, 1)
        w = self.worlds[wi]
        self.snaps[wi].restore()
        self.inputs += 1
        node = w.node
        w.out = []
        for _ in range(self.MAX_OPS):
            if r.left() <= 0:
                break
            op = r.int(0, 19)
            if op <= 12:
                msg = self._frame(w, r)
                if msg is not None:
                    self._handle(w, msg)
            elif op == 13 and w.realtime:       # time passes
                w.t_us += r.pick((r.int(0, 1000), r.int(0, 100_000), r.int(0, 3_000_000)))
                self._step(w, lambda: node.timers(node.now_us()))
            elif op == 14:                      # arm and start (a healthy servo at the plan, reported twice)
                self._handle(w, self.msgs.frame(self.ids["AmplifierHeartbeat"], bytes([5])))
                self._handle(w, self.msgs.frame(self.ids["ServoStatus"], w.msgs.payload(
                    "ServoStatus", r, seal=1, Ready=1, Enabled=0, QuickStopActive=0, Fault=0, FaultCode=0)))
                for _ in range(2):
                    self._handle(w, self.msgs.frame(self.ids["ServoPosition"], w.msgs.payload(
                        "ServoPosition", r, seal=1, ActualPosition=self.image.uc[w.k % self.n], PositionError=0)))
                self._operator(w, 5)
                self._operator(w, 1)
            elif op == 15:                      # a run of ticks on the plan
                for _ in range(r.int(1, 48)):
                    w.k = (w.k + 1) % self.n
                    raw = self.sensor.pack(0, 0, 0, 0, w.k, 0, self.image.ref[w.k] + r.int(-2, 2))
                    if w.realtime:
                        w.t_us += 300
                    self._handle(w, self.msgs.frame(self.ids["SensorFrame"], w.msgs.prot["SensorFrame"].seal(raw)))
            elif op == 16:                      # the servo reports where the plan is (a bumpless start)
                pos = self.image.uc[(w.k + 1) % self.n]
                self._handle(w, self.msgs.frame(self.ids["ServoPosition"], w.msgs.payload(
                    "ServoPosition", r, seal=1, ActualPosition=pos)))
            elif op == 17:                      # fault reset
                self._operator(w, 3)
            else:
                msg = self._frame(w, r)
                if msg is not None:
                    self._handle(w, msg)
        self.states_reached["any:" + STATE_NAMES[node.sup.state]] += 1
        for f in range(16):
            if node.isr.faults.flags >> f & 1:
                self.faults_seen[f] += 1
        for k, v in w.inv.edges_seen.items():
            self.edges[k] += v
        self._digest = (wi, tuple(w.out), node.sup.state, node.isr.faults.flags, node._ticks)
        if w.inv.count:
            v = w.inv.kept[0]
            raise Finding(f"{v.kind} ({'real time' if w.realtime else 'lockstep'} node); {v.detail}")

    def digest(self):
        return self._digest

    def stats(self) -> dict:
        return {"frames": self.frames, "states_reached": dict(sorted(self.states_reached.items())),
                "edges": dict(sorted(self.edges.items())),
                "faults_latched": {F.NAMES[i] if i < len(F.NAMES) else str(i): v
                                   for i, v in sorted(self.faults_seen.items())}}


# -- the plant node and the amplifier -------------------------------------------

_AMP_EDGES = {(DISABLED, ENABLED), (ENABLED, DISABLED), (ENABLED, QUICK_STOP), (QUICK_STOP, DISABLED),
              (DISABLED, QUICK_STOP)}


class _PlantWorld:
    def __init__(self, db, machine, plan) -> None:
        self.t = 0.0
        self.msgs = Messages(db)
        n = machine.crank_encoder.pulses_per_rev
        start_pulse = (5000 + machine.crank_encoder.index_offset_pulses) % n
        self.plant = PressPlant.from_machine(machine, start_pulse=start_pulse, seed=1,
                                             slider_mm=float(f"{float(plan.s_pulse[start_pulse]):.6f}"))
        self.bus = _TapBus()
        self.pn = PlantNode(self.bus, self.plant, db, mode=PL_LOCK, deadline_s=0.05, clock=self.clock)
        self.pn.start()

    def clock(self) -> float:
        return self.t


class PlantTarget(Target):
    """The plant node's command handling (plant/node.py) and the amplifier (plant/amplifier.py).

    Operations: ServoCommands answering the pulse just published (or not),
    Enable/QuickStop in every combination, targets on the plan, near it, at
    and past the stroke limits, int32 extremes; sealed, unsealed, bit-flipped,
    repeated, counter-skipped; ControllerStatus (CrankStopRequest), random
    frames, the lockstep deadline passing."""

    name = "plant"
    self_check = 50
    MAX_OPS = 48

    def __init__(self) -> None:
        plan, image, machine, _mech = setup()
        db = load_database()
        self.image, self.plan = image, plan
        self.w = _PlantWorld(db, machine, plan)
        self.snap = Snapshot(self.w)
        m = self.w.msgs
        self.cmd = m.packer("ServoCommand")
        self.ids = {n: m.packer(n).frame_id for n in m.names}
        amp = self.w.plant.amp
        self.lo, self.hi = amp.p.min_cu, amp.p.max_cu
        self.modes = collections.Counter()
        self.edges = collections.Counter()
        self.inputs = 0
        self.steps = 0
        self._digest = None

    def __call__(self, data: bytes) -> None:
        self.snap.restore()
        r = Reader(data)
        w = self.w
        pn, plant, m = w.pn, w.plant, w.msgs
        amp = plant.amp
        self.inputs += 1
        last = b""
        trail = []
        for _ in range(self.MAX_OPS):
            if r.left() <= 0 or pn.done:
                break
            op = r.int(0, 9)
            mode0 = amp.mode
            if op <= 5:
                k = plant.reading.crank_count
                echo = k if r.int(0, 7) else r.int(0, (1 << 14) - 1)
                cur = plant.last_target_cu if plant.last_target_cu is not None else self.image.uc[k % self.image.n]
                tgt = r.pick((cur, cur + r.int(-500, 500), cur + r.int(-50_000, 50_000), self.lo, self.hi,
                              self.lo - 1, self.hi + 1, r.int(-(1 << 31), (1 << 31) - 1)))
                en, qs = r.pick(((1, 0), (1, 0), (1, 0), (0, 0), (1, 1), (0, 1)))
                raw = self.cmd.pack(0, 0, en, qs, echo, tgt)
                pr = m.prot["ServoCommand"]
                how = r.int(0, 9)
                if how == 0:
                    data_ = raw
                elif how == 1 and last:
                    data_ = last
                else:
                    if how == 2:
                        pr.seal(raw)
                    data_ = pr.seal(raw)
                    if how == 3:
                        b = bytearray(data_)
                        i = r.int(0, 63)
                        b[i >> 3] ^= 1 << (i & 7)
                        data_ = bytes(b)
                last = data_
                msg = m.frame(self.ids["ServoCommand"], data_)
            elif op == 6:
                msg = m.frame(self.ids["ControllerStatus"], m.payload("ControllerStatus", r, seal=r.pick((1, 1, 2, 0))))
            elif op == 7:
                f = r.int(0, 0x7FF) if r.int(0, 1) else r.pick(m.ids)
                msg = m.frame(f, r.bytes(r.int(0, 8)), ext=r.int(0, 15) == 0, rtr=r.int(0, 15) == 0)
            else:
                msg = None
                w.t += 0.0505                   # the lockstep deadline passes
            if msg is not None:
                pn.handle(msg)
            pn.poll()
            self.steps += 1
            if amp.mode != mode0:
                self.edges[(mode0, amp.mode)] += 1
                if (mode0, amp.mode) not in _AMP_EDGES:
                    raise Finding(f"amplifier mode change off its diagram; {mode0} -> {amp.mode}")
            self.modes[amp.mode] += 1
            if amp.target_min_cu is not None and not (self.lo <= amp.target_min_cu and amp.target_max_cu <= self.hi):
                raise Finding(f"the amplifier took a target outside its stroke limits; {self.lo}..{self.hi}: "
                              f"{amp.target_min_cu}..{amp.target_max_cu}")
            if not (math.isfinite(plant.slider_mm) and math.isfinite(plant.punch_y)):
                raise Finding(f"physics not finite; slider {plant.slider_mm}, punch {plant.punch_y}")
            trail.append((amp.mode, plant.last_target_cu, plant.pulses_stepped))
        self._digest = (tuple(trail), round(plant.slider_mm, 9))

    def digest(self):
        return self._digest

    def stats(self) -> dict:
        names = {DISABLED: "DISABLED", ENABLED: "ENABLED", QUICK_STOP: "QUICK_STOP"}
        return {"steps": self.steps, "amp_modes": {names[k]: v for k, v in sorted(self.modes.items())},
                "amp_edges": {f"{names[a]}->{names[b]}": v for (a, b), v in sorted(self.edges.items())}}


# -- the hub's protocol parser ----------------------------------------------------

class _FakeSock:
    """A client socket for the hub: recv returns the chunks given, send collects."""

    def __init__(self) -> None:
        self.chunks: collections.deque = collections.deque()
        self.sent: list[bytes] = []

    def recv(self, n: int) -> bytes:
        return self.chunks.popleft() if self.chunks else b""

    def send(self, b) -> int:
        self.sent.append(bytes(b))
        return len(b)

    def close(self) -> None:
        pass

    def fileno(self) -> int:
        return -1


_TOKENS = (b"< open can0 >", b"< rawmode >", b"< echo >", b"< send 010 8 11 22 33 44 55 66 77 88 >",
           b"< send 1FFFFFFF 0 >", b"< send 7FF 2 A b >", b"< send 800 0 >", b"<", b">", b" ", b"\n", b"send",
           b"< send 020 9 >", b"< frame 010 1.0 00 >", b"<<", b"< open >", b"< send 01 1 ZZ >", b"< send 000 F >")


class HubTarget(Target):
    """bus/hub.py's per-client reader (``Hub._read``: buffering, ``split_messages``,
    ``parse_send``, the open/rawmode/echo state machine) on a byte stream cut
    into chunks anywhere.  The stream is built of protocol tokens and random
    bytes; it is fed once whole and once in the drawn chunks (each through a
    fresh hub), and both runs must agree: same frames delivered to a second
    client on the channel, same drop verdict.  Every delivered ``< frame >``
    line must parse back (``parse_frame``) to the identifier and data sent."""

    name = "hub"

    def __init__(self) -> None:
        logging.getLogger("bus.hub").setLevel(logging.CRITICAL)
        self.inputs = 0
        self.dropped = 0
        self.frames = 0

    def _feed(self, stream: bytes, cuts: list[int]):
        hub = Hub(port=0, settle_s=0.0)
        rx_sock = _FakeSock()
        rx = _Client(rx_sock, 1, "rx")
        hub._clients[1] = rx
        sock = _FakeSock()
        c = _Client(sock, 2, "fuzz")
        hub._clients[2] = c
        # the receiver: opened and in raw mode on can0, through the same code
        rx_sock.chunks.append(b"< open can0 >< rawmode >")
        hub._read(rx)
        prev = 0
        for cut in cuts + [len(stream)]:
            if c.closed:
                break
            chunk = stream[prev:cut]
            prev = cut
            if not chunk:
                continue
            sock.chunks.append(chunk)
            hub._read(c)
            if len(c.inbuf) > hub.max_line + 65536:
                raise Finding(f"client buffer unbounded; {len(c.inbuf)} bytes (max_line {hub.max_line})")
        for cl in (rx,):
            hub._flush(cl)
        lines = b"".join(rx_sock.sent)
        bodies, _pos, _err = split_messages(lines, False)
        frames = []
        for body in bodies:
            parts = body.split()
            if parts and parts[0] == b"frame":
                _t, fid, ext, data = parse_frame(parts)
                frames.append((fid, ext, bytes(data)))
        return frames, c.closed, c.reason

    def __call__(self, data: bytes) -> None:
        r = Reader(data)
        self.inputs += 1
        parts = []
        for _ in range(64):
            if r.left() <= 0:
                break
            if r.int(0, 2):
                parts.append(r.pick(_TOKENS))
            else:
                parts.append(r.bytes(r.int(1, 24)))
        stream = b"".join(parts)
        if r.int(0, 3) == 0:
            stream = b"< open can0 >< rawmode >" + stream
        cuts = sorted({r.int(0, len(stream)) for _ in range(r.int(0, 12))})
        whole = self._feed(stream, [])
        split = self._feed(stream, cuts)
        if whole[:2] != split[:2]:
            raise Finding(f"a split changes the outcome; at {cuts}: whole {whole[0][:4]} closed={whole[1]} "
                          f"({whole[2]}), split {split[0][:4]} closed={split[1]} ({split[2]})")
        self.frames += len(whole[0])
        self.dropped += whole[1]

    def stats(self) -> dict:
        return {"frames_delivered": self.frames, "clients_dropped": self.dropped}


# -- press_ipc's receive path ------------------------------------------------------

class IpcTarget(Target):
    """bus/ipc.py's receive path: datagrams written straight onto a real
    connection between two ``PressIpcBus`` nodes, read by ``recv(0)``
    (``_recv_internal`` and ``_take``).  A datagram is either drawn field by
    field (header version/kind/sequence, can_id with its flag bits, len,
    flags, data; classic or FD size) or random bytes (1..128).  Every Message
    returned must pass python-can's own ``check=True`` validation, and every
    datagram must be accounted for (a frame, a HELLO or ``rx_invalid``)."""

    name = "ipc"

    def __init__(self) -> None:
        self.dir = tempfile.mkdtemp(prefix="fuzz-ipc-")
        self.a = PressIpcBus(channel="fuzz", ipc_dir=self.dir)
        self.b = PressIpcBus(channel="fuzz", ipc_dir=self.dir)
        self.a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b""))
        got = None
        for _ in range(100):
            got = self.b.recv(0.05)
            if got is not None:
                break
        if got is None or not self.a._peers:
            raise RuntimeError("press_ipc: the two fuzz nodes did not connect")
        self.sock = self.a._peers[0].sock
        self.inputs = 0
        self.datagrams = 0
        self.messages = 0

    def close(self) -> None:
        self.a.shutdown()
        self.b.shutdown()
        shutil.rmtree(self.dir, ignore_errors=True)

    def __del__(self) -> None:
        self.close()

    def _datagram(self, r: Reader) -> bytes:
        if r.int(0, 3) == 0:
            return r.bytes(r.int(1, 128))
        kind = r.pick((0, 0, 1, 2, r.int(0, 65535)))
        ver = 1 if r.int(0, 7) else r.int(0, 65535)
        seq = r.int(0, 0xFFFFFFFF)
        can_id = r.int(0, 0x7FF) | r.pick((0, 0, 0x80000000, 0x40000000, 0x20000000, r.int(0, 7) << 29))
        if can_id & 0x80000000:
            can_id |= r.int(0, 0x1FFFFFFF)
        n = r.int(0, 15) if r.int(0, 3) else r.int(0, 255)
        flags = r.int(0, 255)
        size = r.pick((24, 80, 24, r.int(16, 128)))
        body = struct.pack("<HHIIBBBB", ver, kind, seq, can_id, n, flags, 0, 0) + r.bytes(max(0, size - 16))
        return body[:size]

    def __call__(self, data: bytes) -> None:
        r = Reader(data)
        self.inputs += 1
        b = self.b
        for _ in range(32):
            if r.left() <= 0:
                break
            d = self._datagram(r)
            before = (b._rx, b._rx_invalid)
            self.sock.send(d)
            self.datagrams += 1
            msg = b.recv(0)
            if msg is None and len(d) >= 8 and struct.unpack_from("<H", d, 2)[0] == 2:
                continue                            # a HELLO: renames the peer
            if msg is not None:
                self.messages += 1
                try:
                    can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                                is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=msg.data, is_fd=msg.is_fd,
                                bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator,
                                check=True)
                except (ValueError, TypeError) as exc:
                    raise Finding(f"invalid Message from a datagram: {exc}; datagram {d.hex()}, {msg!r}") from None
            elif (b._rx, b._rx_invalid) == before:
                raise Finding(f"datagram neither delivered nor counted; {d.hex()}")
            if not b._by_fd:
                raise Finding(f"a datagram closed the connection; {d.hex()}")

    def stats(self) -> dict:
        return {"datagrams": self.datagrams, "messages": self.messages, "rx_invalid": self.b._rx_invalid}


# -- the table-image loader ----------------------------------------------------------

class ImageTarget(Target):
    """firmware/table_image.py ``TableImage.from_bytes`` on a valid image
    (a 64-entry synthetic one, so the CRC and the tables are cheap) mutated:
    header fields set to drawn or boundary values, bytes flipped, the blob
    cut or extended, then (mostly) the CRC made valid again so the checks
    behind it are reached.  Only ``ImageError`` may come out, one line; an
    image that loads must build a controller (firmware/isr.py) without an
    exception, with soft limits min < max."""

    name = "image"

    def __init__(self) -> None:
        self.base = synthetic_image(n=64, index_offset=3).to_bytes()
        db = load_database()
        self.params = load_params()
        self.ports = sensor_ports(db, Wiring(db).codec)
        self.inputs = self.loaded = self.rejected = 0
        self.reasons = collections.Counter()

    def __call__(self, data: bytes) -> None:
        r = Reader(data)
        self.inputs += 1
        b = bytearray(self.base)
        for _ in range(r.int(1, 8)):
            op = r.int(0, 5)
            if op <= 1:                             # a header field (4-byte aligned) to a drawn value
                off = r.int(0, 31) * 4
                v = r.pick(INTERESTING32) & 0xFFFFFFFF if r.bool() else r.int(0, 0xFFFFFFFF)
                if off + 4 <= len(b):
                    b[off:off + 4] = v.to_bytes(4, "little")
            elif op == 2 and b:
                i = r.int(0, len(b) - 1)
                b[i] = r.int(0, 255)
            elif op == 3:
                del b[r.int(0, len(b)):]
            elif op == 4:
                b += r.bytes(r.int(1, 64))
            elif op == 5 and len(b) > 128:
                i = r.int(128, len(b) - 1)
                b[i] ^= 1 << r.int(0, 7)
        if r.int(0, 7) and len(b) >= 4:
            b[-4:] = struct.pack("<I", zlib.crc32(bytes(b[:-4])))
        try:
            img = TableImage.from_bytes(bytes(b), source="fuzz.img")
        except ImageError as exc:
            self.rejected += 1
            msg = str(exc)
            if "\n" in msg or not msg:
                raise Finding(f"ImageError not one line; {msg!r}") from None
            self.reasons[msg.split(":")[1].strip().split(" ")[0] if ":" in msg else msg] += 1
            return
        self.loaded += 1
        if not img.slider_min_cu < img.slider_max_cu:
            raise Finding(f"loaded with empty soft limits; {img.slider_min_cu}..{img.slider_max_cu}")
        make_controller(img, self.params, self.ports)

    def stats(self) -> dict:
        return {"loaded": self.loaded, "rejected": self.rejected,
                "rejections": dict(self.reasons.most_common(12))}


# -- the YAML loaders ------------------------------------------------------------------

_VALUES = (None, True, False, 0, -1, 1, 2**31, -2**63, 2**64, 1e308, -1e308, float("nan"), float("inf"),
           -float("inf"), 0.5, -0.0, "", "x", "random", "1e3", "0x10", "\u00e9", [], {}, [1, 2], {"a": 1},
           [None], "ServoCommand", "SensorFrame", "drop", 1e-300)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _copy(v):
    """A deep copy of parsed YAML (dicts, lists, scalars; anything else by ``copy.deepcopy``)."""
    t = type(v)
    if t is dict:
        return {k: _copy(x) for k, x in v.items()}
    if t is list:
        return [_copy(x) for x in v]
    if t in (str, int, float, bool) or v is None:
        return v
    return copy.deepcopy(v)


def _box(v) -> bool:
    """A value with key paths below it (a non-empty mapping or list)."""
    return isinstance(v, (dict, list)) and bool(v)


def _mutate_tree(base, r: Reader, base_paths: list | None = None, relist: bool = False):
    """A deep copy of ``base`` with 1..6 drawn mutations at drawn key paths.

    The key paths are listed again only after a mutation that changed the
    tree's shape (``base_paths``: those of ``base``, listed once by the
    caller); ``relist`` lists them before every mutation (the reference)."""
    data = _copy(base)
    paths = base_paths if base_paths is not None else list(_paths(data))
    for _ in range(r.int(1, 6)):
        if paths is None or relist:
            paths = list(_paths(data))
        path = r.pick(paths)
        op = r.int(0, 5)
        if not path:
            if op == 0:
                data = _copy(r.pick(_VALUES))
                paths = None
            continue
        parent = data
        for p in path[:-1]:
            parent = parent[p]
        key = path[-1]
        if op <= 1:
            new = _copy(r.pick(_VALUES))
            if _box(parent[key]) or _box(new):
                paths = None
            parent[key] = new
        elif op == 2:
            del parent[key]
            paths = None
        elif op == 3 and isinstance(parent, dict):
            parent[r.pick(("extra", "x_unknown", 1, None, True))] = _copy(r.pick(_VALUES))
            paths = None
        elif op == 4:
            v = parent[key]
            if isinstance(v, bool):
                parent[key] = not v
            elif isinstance(v, int):
                parent[key] = r.pick((v + 1, v - 1, -v, v * 1000, v // 2, str(v), float(v)))
            elif isinstance(v, float):
                parent[key] = r.pick((v * 10, -v, v / 1e6, int(v) if math.isfinite(v) else v, str(v), v + 1e-9))
            elif isinstance(v, list):
                parent[key] = v * r.int(0, 3) if r.bool() else v[:r.int(0, len(v))]
                paths = None
            elif isinstance(v, str):
                parent[key] = r.pick((v.upper(), v + "x", v[:1], " " + v, v * 3))
        elif op == 5 and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(parent[key]))
            paths = None
    return data


def _mutate_text(text: bytes, r: Reader) -> bytes:
    b = bytearray(text)
    for _ in range(r.int(1, 6)):
        op = r.int(0, 4)
        i = r.int(0, len(b))
        if op == 0 and b:
            del b[i:i + r.int(1, 40)]
        elif op == 1:
            b[i:i] = r.pick((b":", b"- ", b"\n", b"  ", b"{", b"[", b"'", b'"', b"&a", b"*a", b"!!python/object ",
                              b"\t", b"#", b"---\n", b"? ", b"%YAML 1.1\n", b"\xff", b"1e999", b"<<: *a\n"))
        elif op == 2 and b:
            b[min(i, len(b) - 1)] = r.int(0, 255)
        elif op == 3:
            b[i:i] = r.bytes(r.int(1, 16))
        elif op == 4 and b:
            j = r.int(0, len(b))
            b[i:i] = b[min(i, j):max(i, j)][:200]
    return bytes(b)


class YamlTarget(Target):
    """A YAML loader on the shipped file, mutated: 3 of 4 inputs as a parsed
    tree (values replaced by every YAML type and boundary value, keys
    deleted, unknown keys added, lists cut and grown) given to the loader
    as ``data``; 1 of 4 as text (bytes deleted, inserted, YAML syntax
    spliced in) loaded as a file.  The loader must return or raise
    ``ConfigError`` whose message is one line that names the file; anything
    else escaping is a finding.

    A text input is not written to disk: ``core.schema.overlay`` serves its
    bytes to the loader's own ``read_text`` under a file name beside the
    shipped one (``fuzz-<name>``: relative paths resolve as they would), so
    it goes through the same decoding, parsing and validation as a file."""

    def __init__(self, name: str, path: Path, load_data, load_file, text_only: bool = False) -> None:
        self.name = name
        self.path = Path(path)
        self.text = self.path.read_bytes()
        self.base = yaml.safe_load(self.text)
        self.base_paths = list(_paths(self.base))
        self.load_data, self.load_file = load_data, load_file
        self.text_only = text_only
        self.file = self.path.with_name(f"fuzz-{name}{self.path.suffix}")
        if self.file.exists():
            raise RuntimeError(f"{self.file}: the fuzzer's file name is taken")
        self.inputs = self.accepted = self.rejected = 0
        self.by_mode = collections.Counter()

    def _dump(self, tree) -> bytes:
        # the harness's own YAML writer: libyaml's (the loaders parse with PyYAML's pure-Python reader)
        return yaml.dump(tree, Dumper=_Dumper, sort_keys=False, allow_unicode=True).encode()

    def __call__(self, data: bytes) -> None:
        r = Reader(data)
        self.inputs += 1
        text_mode = self.text_only or r.int(0, 3) == 0
        try:
            if text_mode:
                if self.text_only and r.bool():
                    raw = self._dump(_mutate_tree(self.base, r, self.base_paths))
                    mode = "tree-as-text"
                else:
                    raw = _mutate_text(self.text, r)
                    mode = "text"
                where = str(self.file)
                with overlay(self.file, raw) as f:
                    self.load_file(f)
            else:
                mode = "tree"
                where = str(self.path)
                self.load_data(self.path, _mutate_tree(self.base, r, self.base_paths))
            self.accepted += 1
        except ConfigError as exc:
            self.rejected += 1
            msg = str(exc)
            if not msg or "\n" in msg:
                raise Finding(f"ConfigError is not one line; {msg!r}") from None
            if where not in msg:
                raise Finding(f"ConfigError does not name the file; {where}: {msg!r}") from None
        self.by_mode[mode] += 1

    def stats(self) -> dict:
        return {"accepted": self.accepted, "rejected": self.rejected, "by_mode": dict(self.by_mode)}


_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def _controller_data(path, data):
    build_params(load_controller(path, data=data), source=str(path))


def _controller_file(path):
    build_params(load_controller(path), source=str(path))


def _plan_data(path, data):
    plan_from_data(data, str(path), _DB())


def _plan_file(path):
    load_plan(path, _DB())


_db_cache: list = []


def _DB():
    if not _db_cache:
        _db_cache.append(load_database())
    return _db_cache[0]


class FileTarget(YamlTarget):
    """A loader that reads its file itself (line numbers, relative paths):
    the shipped file mutated as a tree (dumped back to YAML) or as text,
    served as ``config/<its folder>/fuzz-<name>.yaml`` so its relative paths
    (profile, machine, injection plans) resolve."""

    def __init__(self, name: str, src: Path, load_file, text: bytes | None = None) -> None:
        super().__init__(name, src, None, load_file, text_only=True)
        if text is not None:            # a cheaper start than the shipped file (sweep: fewer cases)
            self.text = text
            self.base = yaml.safe_load(text)
            self.base_paths = list(_paths(self.base))


#: the sweep target's start: config/sweeps/tolerance.yaml with 4 samples, not 500 (every case of a sweep goes
#: through the same expansion and validation; 500 would make one input cost seconds), and load_sweep's bound
#: on the cases lowered to match (a sweep mutated to more cases is rejected by the same check as 100,000 is)
SWEEP_SAMPLES = 4
SWEEP_MAX_CASES = 64


def _sweep_start() -> bytes:
    text = (CONFIG_DIR / "sweeps" / "tolerance.yaml").read_bytes()
    out, n = re.subn(rb"(?m)^samples: \d+$", b"samples: %d" % SWEEP_SAMPLES, text)
    if n != 1:
        raise RuntimeError("config/sweeps/tolerance.yaml: no 'samples: N' line for the fuzzer's start")
    return out


_PLAN = CONFIG_DIR / "scenarios" / "inject" / "spoofed_command.yaml"

#: name -> factory; `python -m fuzz list`
TARGETS = {
    "firmware": FirmwareTarget,
    "plant": PlantTarget,
    "hub": HubTarget,
    "ipc": IpcTarget,
    "image": ImageTarget,
    "machine": lambda: YamlTarget("machine", DEFAULT_MACHINE, lambda p, d: load_machine(p, data=d), load_machine),
    "profile": lambda: YamlTarget("profile", DEFAULT_PROFILE, lambda p, d: load_profile(p, data=d), load_profile),
    "controller": lambda: YamlTarget("controller", DEFAULT_CONTROLLER, _controller_data, _controller_file),
    "inject_plan": lambda: YamlTarget("inject_plan", _PLAN, _plan_data, _plan_file),
    "scenario": lambda: FileTarget("scenario", CONFIG_DIR / "scenarios" / "sheet_forging_readiness.yaml",
                                   load_scenario),
    "sweep": lambda: FileTarget("sweep", CONFIG_DIR / "sweeps" / "tolerance.yaml",
                                lambda f: load_sweep(f, max_cases=SWEEP_MAX_CASES), text=_sweep_start()),
}


assert tuple(TARGETS) == NAMES, "fuzz/names.py lists the targets in TARGETS' order"


def make(name: str) -> Target:
    if name not in TARGETS:
        raise KeyError(f"{name!r}: no such fuzz target (allowed: {', '.join(TARGETS)})")
    return TARGETS[name]()
