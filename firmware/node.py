"""The controller's CAN node (`press firmware`): the ISR on a python-can bus.

Per received frame (``handle(msg, now_us)``):

* SensorFrame 0x010 -> the "interrupt": ``Isr.on_sensor_frame`` and at once
  the ServoCommand 0x020 answering it (every frame is answered; the command
  echoes its CrankCount).  In real-time mode the node measures the ISR's
  execution time and the latency from the frame's arrival at the node to
  the command's send, stamps both into the tick's telemetry record, and
  counts a late tick when the latency exceeds ``deadline_pulses`` measured
  crank-pulse periods.  The arrival is the transport's receive stamp
  (``msg.timestamp``: the kernel's on SocketCAN, the hub's, or the end of the
  frame on the hub's emulated wire), so time the frame waited in a socket
  while the node was stalled counts as latency; a stamp that is not a
  recent wall-clock time (a replayed log) falls back to the moment the node
  picked the frame up.  Per tick the node keeps the receive stamp, the
  pick-up and send times (wall clock, s) and the ISR time in
  ``timing.npz`` (``rx_s``, ``pick_s``, ``tx_s``, ``isr_ns``) for
  ``press timing``.
* ServoStatus 0x182 (E2E checked), ServoPosition 0x282 (E2E checked, then
  ``Isr.on_servo_position``'s plausibility check: soft limits, agreement
  with the commanded target; every rejection counted by reason, and the
  largest deviation from the commanded target, in the summary's
  ``servo_position``), AmplifierHeartbeat 0x702, OperatorCommand
  0x030 (E2E checked) -> the supervisor / ISR.
* ControllerParameter 0x040 (E2E checked) -> firmware/param_store.py: validated
  and staged at once, answered by ControllerParameterAck 0x041 (Accepted or
  the rejection); when the ISR has swapped the change in (loop open), a
  second ack says Applied.
* a ServoCommand 0x020 that this node did not send -> CommandSpoof fault.

A frame of a known message whose length is not the DBC's is rejected and
counted (``rejected_dlc`` per message) before any decoding; unknown,
extended, remote and error frames are counted as ``ignored``.  Neither ever
raises.

Timers (``timers(now_us)``, driven by the time passed in): ControllerStatus
0x181 every ``status_period_ms`` (and at once when its CrankStopRequest
rises: FAULT with a fault of ``supervisor.crank_stop_faults``, the press is
to stop its crank with the clutch-brake), ControllerTiming 0x281 every
``timing_period_ms``, ControllerHeartbeat 0x701 every
``heartbeat_period_ms``; the supervisor's timeouts and auto start.  In FAULT
with ``safe_state: retract``, when no sensor frame has been answered for two
nominal pulse periods (the frames stopped: the crank encoder is lost), the
timer sends ``Isr.safe_command`` ServoCommands, one per call, so the slider
still reaches its die-safe position and the amplifier's own command watchdog
does not freeze it where it was (``safe_commands`` in the summary).  In
lockstep time stands still without sensor frames, so there it never fires.

Time: in real-time mode ``now_us`` is the node's monotonic clock (wrapped
int32 µs since start).  In lockstep mode it is the number of sensor frames
received times the nominal crank-pulse period of the image (300 µs at
20 r/min): the timers and timeouts advance with the crank, not the wall
clock, and execution times are not written into telemetry or frames
(unless ``measure`` is set), so a lockstep run is bit-for-bit reproducible.

Clocks are arguments (bus/node_runner.py): ``clock_us`` (the real-time
``now_us``, monotonic wrapped int32 µs), ``perf_ns`` (ISR and latency
measurement) and ``wall_s`` (the wall clock the receive stamps are on).

``poll(now_us=None)`` handles every frame already queued (non-blocking
``recv(0)``) and runs the timers: one process can drive this node and the
plant on a python-can ``virtual`` bus in one thread.  ``run()`` blocks
(``bus.node_runner.run_node``: SIGINT/SIGTERM, extra signal hooks such as
SIGUSR2 for an injector's trigger) and always ends in ``close()``, which
drains the telemetry (streamed to ``telemetry.bin`` while running) into
``telemetry.npz`` and writes ``summary.json`` (``FirmwareSummary``,
firmware/summary.py; atomically).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Callable, Mapping

import can
import numpy as np

from bus import e2e
from bus.node_runner import NodeBase, TimingLog, atomic_savez, atomic_write_json, monotonic_us, run_node
from bus.waiting import AdaptivePoll, readable_waiter
from bus.wiring import Wiring
from core.pacing import calibrate
from core.units import pulse_period_us

from . import faults as F
from . import telemetry as T
from .params import MODE_NAMES, ControllerParams
from .fixed import sat16, satu, wrap32
from . import param_store as PR
from .c_isr import make_controller as c_make_controller
from .isr import POS_DISAGREE, POS_RANGE, POS_UNCONFIRMED, Isr, make_controller
from .ports import sensor_ports
from .summary import CommandTarget, FirmwareSummary, InterArrival, ServoPositionInfo, TelemetryInfo, TimeStats
from .supervisor import ARM_BLOCKERS, ARMED, FAULT, RUNNING, STATE_NAMES

NMT_BOOTUP, NMT_OPERATIONAL, NMT_PREOP = 0, 5, 127
DRAIN_EVERY = 4096          # records between telemetry drains to disk
STAMP_HORIZON_S = 10.0      # a receive stamp older than this (or in the future) is not an arrival time
TIMING_LIMIT = 4_000_000    # ticks kept in timing.npz (32 bytes each)
IMPLS = ("python", "c")     # ISR implementations: firmware/isr.py, firmware/c (firmware/c_isr.py)


def nominal_period_us(image) -> int:
    """Crank-pulse period at the image's planned speed, µs (integer)."""
    if image is None or image.crank_speed_mrpm <= 0:
        return 300
    return pulse_period_us(image.crank_speed_mrpm, image.n)


class _Stats:
    """Streaming timing statistics (outside the ISR)."""

    __slots__ = ("last", "worst", "n")

    def __init__(self) -> None:
        self.last = 0
        self.worst = 0
        self.n = 0

    def add(self, v: int) -> None:
        self.last = v
        self.n += 1
        if v > self.worst:
            self.worst = v


class FirmwareNode(NodeBase):
    """The controller node around an Isr (see the module docstring)."""

    def __init__(self, bus: can.BusABC, image, params: ControllerParams, db, *, lockstep: bool = False,
                 measure: bool | None = None, out_dir: str | Path | None = None,
                 image_error: str | None = None, meta: dict | None = None,
                 clock_us: Callable[[], int] | None = None, perf_ns: Callable[[], int] = time.perf_counter_ns,
                 wall_s: Callable[[], float] = time.time, spin: bool = False, impl: str = "python",
                 lockstep_poll_s: float = 0.0) -> None:
        super().__init__(bus, meta)
        self.spin = spin and not lockstep
        # lockstep: poll the bus this long before blocking, backing off where
        # it does not pay (bus/waiting.py AdaptivePoll; 0: block at once)
        self.lockstep_poll_ns = int(round(lockstep_poll_s * 1e9)) if lockstep else 0
        self.poller = AdaptivePoll(self.lockstep_poll_ns)
        self.db = db
        w = self.wiring = Wiring(db)
        self.codec = w.codec
        self.params = params
        self.image = image
        self.image_error = image_error
        self.lockstep = lockstep
        self.measure = (not lockstep) if measure is None else measure
        # impl "c": the C port of the ISR (firmware/c_isr.py), same interface
        if impl not in IMPLS:
            raise ValueError(f"unknown firmware implementation {impl!r} (allowed: {', '.join(IMPLS)})")
        self.impl = impl
        make = c_make_controller if impl == "c" else make_controller
        self.isr: Isr = make(image, params, sensor_ports(db, self.codec, max_delta_counter=params.e2e_max_delta))
        self.sup = self.isr.sup
        self.period_us = nominal_period_us(image)
        self._sensor_id = w.frame_id("SensorFrame")
        self._cmd_id = w.frame_id("ServoCommand")
        self._status = w.packer("ControllerStatus")
        self._timing = w.packer("ControllerTiming")
        self._hb = w.packer("ControllerHeartbeat")
        self._servo_status = w.packer("ServoStatus")
        self._servo_pos = w.packer("ServoPosition")
        self._amp_hb = w.packer("AmplifierHeartbeat")
        self._operator = w.packer("OperatorCommand")
        self._plant_hb_id = w.frame_id("PlantHeartbeat")
        self._status_prot = w.protector("ControllerStatus")
        self._servo_check = w.checker("ServoStatus")
        self._pos_check = w.checker("ServoPosition")
        self._pos_actual = self._servo_pos.index["ActualPosition"]
        self._op_check = w.checker("OperatorCommand")
        self._param = w.packer("ControllerParameter")
        self._param_ack = w.packer("ControllerParameterAck")
        self._param_check = w.checker("ControllerParameter")
        self._param_ack_prot = w.protector("ControllerParameterAck")
        self.parameters = PR.ParameterStore(params, self.isr.n)
        self._swaps_seen = 0
        self.param_rejected_e2e = 0
        self._dispatch = {
            self._sensor_id: self._on_sensor,
            self._servo_status.frame_id: self._on_servo_status,
            self._servo_pos.frame_id: self._on_servo_position,
            self._amp_hb.frame_id: self._on_amp_heartbeat,
            self._operator.frame_id: self._on_operator,
            self._param.frame_id: self._on_parameter,
            self._cmd_id: self._on_foreign_command,
            self._plant_hb_id: self._on_plant_heartbeat,
        }
        self._cmd_msg = can.Message(arbitration_id=self._cmd_id, is_extended_id=False, dlc=8, data=bytes(8))
        self._last_cmd = b""
        # DBC length of every message handled (a ServoCommand of any length
        # from elsewhere is still a spoof: not checked here)
        c = self.codec
        self._lengths = {fid: (c.packer_for_id(fid).name, c.packer_for_id(fid).length)
                         for fid in self._dispatch if fid != self._cmd_id}
        self.rejected_dlc: dict[str, int] = {}
        self._last_cmd_us = 0
        self.safe_commands = 0
        self.target_min_cu: int | None = None   # TargetPosition extremes sent
        self.target_max_cu: int | None = None
        # clocks and timers (µs, wrapped int32)
        self._perf_ns = perf_ns
        self._wall_s = wall_s
        self.clock_us = clock_us if clock_us is not None else monotonic_us(perf_ns=perf_ns)
        self._ticks = 0
        self._next_status = 0
        self._stop_sent = 0
        self._next_timing = 0
        self._next_hb = 0
        self._hb_sent = 0
        # statistics
        self.isr_ns = _Stats()
        self.latency_ns = _Stats()
        self.deadline_misses = 0
        self.stamp_fallbacks = 0    # ticks whose latency was measured from the pick-up (no usable stamp)
        # per tick: receive stamp, pick-up and send (wall s), ISR time (ns)
        self.timing = TimingLog(TIMING_LIMIT, rx_s="d", pick_s="d", tx_s="d", isr_ns="q") if self.measure else None
        self._timed = self.measure or self.spin     # the tick reads the clock (measurement, the spin's pick-up)
        self._last_pick_ns = 0
        self._flags_seen = 0
        self.fault_ticks: dict[str, int] = {}   # fault -> SensorFrames handled when it was first seen latched
        self.operator_rejected_e2e = 0
        self.servo_status_rejected_e2e = 0
        self.servo_position_rejected = {"e2e": 0, "range": 0, "disagree": 0}
        self.servo_position_unconfirmed = 0     # plausible, not confirmed (disabled: moved from the previous one)
        self.servo_position_max_dev_cu = 0      # largest |ActualPosition - commanded target| seen while enabled
        self.plant_nmt: int | None = None
        self.servo_fault_codes: set[int] = set()
        # telemetry on disk
        self.out_dir = Path(out_dir) if out_dir else None
        self._bin = None
        if self.out_dir:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self._bin = open(self.out_dir / "telemetry.bin", "wb")

    # -- time ---------------------------------------------------------------------
    def now_us(self) -> int:
        """The node's current time (see the module docstring)."""
        if self.lockstep:
            return wrap32(self._ticks * self.period_us)
        return self.clock_us()

    # -- receiving --------------------------------------------------------------
    def handle(self, msg: can.Message, now_us: int | None = None) -> None:
        """Dispatch one received frame."""
        fn = self._dispatch.get(msg.arbitration_id)
        if fn is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.ignored += 1
            return
        want = self._lengths.get(msg.arbitration_id)
        if want is not None and len(msg.data) != want[1]:
            self._count(self.rejected_dlc, want[0])
            return
        fn(msg, now_us)

    def rx_counts(self) -> dict[str, int]:
        """Frames received by message name (the SensorFrames: the ticks)."""
        out = {"SensorFrame": self._ticks} if self._ticks else {}
        out.update(self.rx)
        return out

    def tx_counts(self) -> dict[str, int]:
        """Frames sent by message name (the ServoCommands: one per tick, plus the safe state's)."""
        out = dict(self.tx)
        if self._ticks:
            out["ServoCommand"] = out.get("ServoCommand", 0) + self._ticks
        return out

    def _on_sensor(self, msg: can.Message, now_us: int | None) -> None:
        # the critical path: receive -> ISR -> send, one copy of the payload
        # (handle() checked the length; the counts are the tick counter);
        # the clock is read only when something uses it (measure, spin)
        timed = self._timed
        if timed:
            perf_ns = self._perf_ns
            t_arr = perf_ns()
        self._ticks += 1
        if now_us is None:
            now_us = wrap32(self._ticks * self.period_us) if self.lockstep else self.clock_us()
        isr = self.isr
        if timed:
            t0 = perf_ns()
            out = isr.on_sensor_frame(msg.data, now_us)
            t1 = perf_ns()
        else:
            out = isr.on_sensor_frame(msg.data, now_us)
        m = self._cmd_msg
        m.data = last = bytes(out)
        self.bus.send(m)
        if timed:
            t2 = perf_ns()
            self._last_pick_ns = t_arr
        # off the critical path: bookkeeping and measurement
        self._last_cmd = last
        self._last_cmd_us = now_us
        up = isr.up_prev
        lo = self.target_min_cu
        if lo is None or up < lo:
            self.target_min_cu = up
            if lo is None:
                self.target_max_cu = up
        elif up > self.target_max_cu:
            self.target_max_cu = up
        if isr.faults.flags != self._flags_seen:
            self._note_faults()
        if self.measure:
            t_tx = self._wall_s()
            isr_ns = t1 - t0
            rx = msg.timestamp
            if 0.0 <= t_tx - rx < STAMP_HORIZON_S:
                lat = int((t_tx - rx) * 1e9)
            else:
                lat = t2 - t_arr
                self.stamp_fallbacks += 1
            self.timing.append(rx, t_tx - (t2 - t_arr) * 1e-9, t_tx, isr_ns)
            self.isr_ns.add(isr_ns)
            self.latency_ns.add(lat)
            period = self.sup.period_us or self.period_us
            if lat > self.params.deadline_pulses * period * 1000:
                self.deadline_misses += 1
            ring = isr.ring
            T.TIMING.pack_into(ring.buf, ring.last_offset() + T.OFF_ISR_NS, min(isr_ns, 2**31 - 1),
                               min(lat, 2**31 - 1))
        if self._bin is not None and isr.ring.pending() >= DRAIN_EVERY:
            self._bin.write(isr.ring.drain())

    def _on_servo_status(self, msg, now_us):
        now_us = self.now_us() if now_us is None else now_us
        self._count(self.rx, "ServoStatus")
        if self._servo_check.check(msg.data) > e2e.OK_SOME_LOST:
            self.servo_status_rejected_e2e += 1
            return
        v = self._servo_status.unpack(msg.data)
        ix = self._servo_status.index
        fault = v[ix["Fault"]]
        if fault:
            self.servo_fault_codes.add(v[ix["FaultCode"]])
        self.sup.on_servo_status(v[ix["Ready"]], fault, v[ix["FaultCode"]], now_us, v[ix["Enabled"]],
                                 v[ix["QuickStopActive"]])

    def _on_servo_position(self, msg, now_us):
        now_us = self.now_us() if now_us is None else now_us
        self._count(self.rx, "ServoPosition")
        if self._pos_check.check(msg.data) > e2e.OK_SOME_LOST:
            self.servo_position_rejected["e2e"] += 1
            return
        isr = self.isr
        actual = self._servo_pos.unpack(msg.data)[self._pos_actual]
        if isr.cmd_enabled and abs(actual - isr.up_prev) > self.servo_position_max_dev_cu:
            self.servo_position_max_dev_cu = abs(actual - isr.up_prev)
        res = isr.on_servo_position(actual, now_us)
        if res == POS_RANGE:
            self.servo_position_rejected["range"] += 1
        elif res == POS_DISAGREE:
            self.servo_position_rejected["disagree"] += 1
        elif res == POS_UNCONFIRMED:
            self.servo_position_unconfirmed += 1

    def _on_amp_heartbeat(self, msg, now_us):
        now_us = self.now_us() if now_us is None else now_us
        self._count(self.rx, "AmplifierHeartbeat")
        (nmt,) = self._amp_hb.unpack(msg.data)
        self.sup.on_servo_heartbeat(nmt, now_us)

    def _on_plant_heartbeat(self, msg, now_us):
        self._count(self.rx, "PlantHeartbeat")
        self.plant_nmt = msg.data[0] & 0x7F if msg.data else None

    def _on_operator(self, msg, now_us):
        now_us = self.now_us() if now_us is None else now_us
        self._count(self.rx, "OperatorCommand")
        if self._op_check.check(msg.data) > e2e.OK_SOME_LOST:
            self.operator_rejected_e2e += 1
            return
        v = self._operator.unpack(msg.data)
        ix = self._operator.index
        self.sup.on_operator(v[ix["Command"]], v[ix["Mode"]], now_us)

    def _on_parameter(self, msg, now_us):
        self._count(self.rx, "ControllerParameter")
        if self._param_check.check(msg.data) > e2e.OK_SOME_LOST:
            self.param_rejected_e2e += 1
            return
        self._sync_parameters()
        v = self._param.unpack(msg.data)
        ix = self._param.index
        req = PR.Request(gain_set=v[ix["GainSet"]], segment=v[ix["Segment"]], parameter=v[ix["Parameter"]],
                         value=v[ix["ParamValue"]], tag=v[ix["ParamTag"]])
        res = self.parameters.request(req)
        if res == PR.ACCEPTED:
            self.isr.stage(self.isr.build_shadow(self.parameters.take_staged()))
        self._send_param_ack(req, res)

    def _sync_parameters(self) -> None:
        """Acknowledge (Applied) the changes the ISR has swapped in."""
        if self.isr.param_swaps != self._swaps_seen:
            self._swaps_seen = self.isr.param_swaps
            for req in self.parameters.swapped():
                self._send_param_ack(req, PR.APPLIED)
            self.params = dataclasses.replace(self.params, fixed=self.parameters.current.fixed,
                                              segments=self.parameters.current.segments)

    def _send_param_ack(self, req, result: int) -> None:
        st = self.parameters
        raw = self._param_ack.pack(0, 0, result, req.parameter & 0xF, req.gain_set & 1, req.segment & 0x1F,
                                   req.tag & 0xFF, satu(st.rejected, 65535), st.applied & 0xFF)
        self._send(self._param_ack, self._param_ack_prot.seal(raw))

    def _on_foreign_command(self, msg, now_us):
        # Our own frame echoed back (receive_own_messages) is not a spoof.  Not
        # by is_rx: python-can's socketcan marks every frame made on this host
        # is_rx=False (MSG_DONTROUTE), so on vcan0 a spoof would pass as ours.
        if bytes(msg.data) == self._last_cmd:
            return
        now_us = self.now_us() if now_us is None else now_us
        self._count(self.rx, "ServoCommand(foreign)")
        self.sup.latch(F.COMMAND_SPOOF, self.sup.last_k, now_us)

    # -- timers -----------------------------------------------------------------
    def _note_target(self, t: int) -> None:
        if self.target_min_cu is None or t < self.target_min_cu:
            self.target_min_cu = t
        if self.target_max_cu is None or t > self.target_max_cu:
            self.target_max_cu = t

    def _safe_command(self, now_us: int) -> None:
        """FAULT without sensor frames (see the module docstring)."""
        isr = self.isr
        if not (isr.retract and self.sup.state == FAULT and isr.up_valid):
            return
        el = wrap32(now_us - self._last_cmd_us)
        if el < 2 * self.period_us:
            return
        out = isr.safe_command(min(el // self.period_us, 1000), now_us)
        m = self._cmd_msg
        m.data = bytearray(out)
        m.timestamp = 0.0
        self.bus.send(m)
        self._last_cmd = bytes(out)
        self._last_cmd_us = now_us
        self._note_target(isr.up_prev)
        self.safe_commands += 1
        self._count(self.tx, "ServoCommand")

    def _note_faults(self) -> None:
        """The tick count at which each fault was first seen latched (after a
        tick or a timer run): the rig tells a fault of the run from one
        latched after the plant's last cycle (rig/run.py)."""
        flags = self.isr.faults.flags
        new = flags & ~self._flags_seen
        self._flags_seen = flags
        for f in F.FAULTS:
            if new & (1 << f.bit):
                self.fault_ticks.setdefault(f.name, self._ticks)

    def timers(self, now_us: int) -> None:
        """Supervisor timeouts and the cyclic frames due at now_us."""
        sup, isr = self.sup, self.isr
        sup.poll(now_us)
        if isr.faults.flags != self._flags_seen:
            self._note_faults()
        fault = sup.state == FAULT
        if fault:
            self._safe_command(now_us)
        if isr.param_swaps != self._swaps_seen:
            self._sync_parameters()
        p = self.params
        stop = 1 if fault and isr.faults.flags & p.crank_stop_mask else 0     # crank_stop_request
        if stop and not self._stop_sent:
            # the request goes out at once, not at the next status period
            self._next_status = now_us
        self._stop_sent = stop
        # due: wrap32(now_us - at) >= 0, inline (every tick in lockstep)
        if (now_us - self._next_status) & 0xFFFFFFFF <= 0x7FFFFFFF:
            self._send_status()
            self._next_status = self._advance(self._next_status, p.status_period_us, now_us)
        if (now_us - self._next_timing) & 0xFFFFFFFF <= 0x7FFFFFFF:
            self._send_timing()
            self._next_timing = self._advance(self._next_timing, p.timing_period_us, now_us)
        if (now_us - self._next_hb) & 0xFFFFFFFF <= 0x7FFFFFFF:
            self._send_heartbeat()
            self._next_hb = self._advance(self._next_hb, p.heartbeat_period_us, now_us)

    @staticmethod
    def _advance(at: int, period: int, now: int) -> int:
        nxt = wrap32(at + period)
        if wrap32(now - nxt) >= 0:          # fell behind by a period or more: skip ahead
            nxt = wrap32(now + period)
        return nxt

    @property
    def crank_stop_request(self) -> int:
        """1 in FAULT with a fault of ``supervisor.crank_stop_faults`` latched:
        the slider may not obey its retract, so the press must stop the crank
        (ControllerStatus CrankStopRequest, to the clutch-brake's relay)."""
        return 1 if self.sup.state == FAULT and self.isr.faults.flags & self.params.crank_stop_mask else 0

    def status_payload(self) -> bytes:
        sup, flags = self.sup, self.isr.faults.flags
        bits = [(flags >> i) & 1 for i in range(F.N_FAULTS)]
        raw = self._status.pack(0, 0, sup.state, *bits, self.crank_stop_request, 0, sat16(self.isr.last_e),
                                self.isr.mode, satu(self.deadline_misses, 4095))
        return self._status_prot.seal(raw)

    def _send_status(self) -> None:
        self._send(self._status, self.status_payload())

    def _send_timing(self) -> None:
        def tenth_us(ns: int) -> int:
            return satu((ns + 50) // 100, 65535)
        a, b = self.isr_ns, self.latency_ns
        self._send(self._timing, self._timing.pack(tenth_us(a.last), tenth_us(a.worst),
                                                   tenth_us(b.last), tenth_us(b.worst)))

    def _send_heartbeat(self) -> None:
        st = self.sup.state
        nmt = NMT_BOOTUP if self._hb_sent == 0 else (NMT_OPERATIONAL if st in (ARMED, RUNNING) else NMT_PREOP)
        self._hb_sent += 1
        self._send(self._hb, self._hb.pack(nmt))

    # -- driving ----------------------------------------------------------------
    def poll(self, now_us: int | None = None) -> int:
        """Handle every frame already received (non-blocking), then the
        timers.  Returns the number of frames handled."""
        n = 0
        recv = self.bus.recv
        while True:
            msg = recv(0)
            if msg is None:
                break
            self.handle(msg, now_us)
            n += 1
        self.timers(self.now_us() if now_us is None else now_us)
        return n

    def run(self, duration_s: float | None = None, max_ticks: int | None = None,
            hooks: Mapping[int, Callable[[str], None]] | None = None) -> int:
        """Blocking loop until SIGINT/SIGTERM, ``duration_s`` or ``max_ticks``
        sensor frames; always closes.  ``hooks``: more signals to handle
        (signum -> fn(signal name)).  Returns the process exit status (0, or
        1 when the controller ended in FAULT)."""
        run_node(self, lambda: self._loop(duration_s, max_ticks), hooks)
        return 1 if self.sup.state == FAULT else 0

    def _loop(self, duration_s: float | None, max_ticks: int | None) -> None:
        perf_ns = self._perf_ns
        end = None if duration_s is None else perf_ns() + int(duration_s * 1e9)
        self.timers(self.now_us())
        if self.spin:
            self._loop_spin(end, max_ticks)
            return
        lockstep = self.lockstep
        # Lockstep time advances with the sensor frames only, so the timers
        # have nothing to do between frames: block on the bus instead of
        # waking at 1 kHz (which on a slow or emulated CPU starves the
        # peer starting beside it).
        wait = 0.05 if lockstep else 0.001
        recv, bus = self.poller.recv, self.bus
        stop = lambda: self.stop_requested      # noqa: E731
        while not self.stop_requested:
            msg = recv(bus, wait, stop)
            if msg is not None:
                self.handle(msg)
                # A stop request ends the drain at once: a controller being
                # shut down handles no more frames, and its timers do not
                # latch the silence that follows (the rig stops it first).
                while not self.stop_requested:
                    if lockstep:
                        # Timers after every frame, so what a frame sees
                        # never depends on how the transport batched the
                        # frames before it (bit-for-bit lockstep).
                        self.timers(self.now_us())
                    msg = self.bus.recv(0)
                    if msg is None:
                        break
                    self.handle(msg)
            if self.stop_requested:
                break
            self.timers(self.now_us())
            if end is not None and perf_ns() >= end:
                self.meta.setdefault("stopped_by", "duration")
                break
            if max_ticks is not None and self._ticks >= max_ticks:
                self.meta.setdefault("stopped_by", "max_ticks")
                break

    def _loop_spin(self, end_ns: int | None, max_ticks: int | None) -> None:
        """Real time with ``spin``: the next SensorFrame is expected one
        (measured) period after the last one was picked up; the node sleeps
        in the bus until the host's wake-up margin before that (core/pacing
        ``calibrate``, the 0.9 quantile), then polls the bus without blocking,
        yielding the CPU between polls, until the frame is there or half a
        period past the expected time (then it blocks again).  So the frame
        is picked up within a poll of its arrival instead of one wake-up
        latency after it, for the CPU of the spin (``spin_stats``)."""
        perf_ns = self._perf_ns
        cal = calibrate(clock=lambda: perf_ns() * 1e-9)
        margin = int(cal["margin_us"] * 1000)
        recv, handle = self.bus.recv, self.handle
        readable = readable_waiter(self.bus)     # microseconds (recv's timeout may be whole ms)
        yield_ = os.sched_yield
        st = {"calibration": cal, "polls": 0, "spin_wins": 0, "spin_misses": 0, "spin_s": 0.0}
        self.meta["spin"] = st
        polls = wins = misses = 0
        spin_ns = 0
        cpu0 = time.thread_time()
        w0 = perf_ns()
        try:
            while not self.stop_requested:
                now = perf_ns()
                msg = None
                if self._last_pick_ns:
                    period = (self.sup.period_us or self.period_us) * 1000
                    expect = self._last_pick_ns + period
                    if expect - margin <= now < expect + period // 2:
                        s0 = now
                        while True:
                            msg = recv(0)
                            polls += 1
                            if msg is not None:
                                # the frame first, the spin's bookkeeping after it
                                handle(msg)
                                wins += 1
                                now = perf_ns()
                                break
                            now = perf_ns()
                            if now >= expect + period // 2:
                                misses += 1
                                break
                            if expect - now > 20_000:
                                yield_()
                        spin_ns += now - s0
                    elif now < expect - margin:
                        dt = min(expect - margin - now, 1_000_000) * 1e-9
                        if readable is None:
                            msg = recv(timeout=dt)
                        elif readable(dt):
                            msg = recv(0)
                        if msg is not None:
                            handle(msg)
                    else:
                        msg = recv(timeout=0.001)
                        if msg is not None:
                            handle(msg)
                else:
                    msg = recv(timeout=0.001)
                    if msg is not None:
                        handle(msg)
                if msg is not None:
                    while not self.stop_requested:     # as in _loop: a stop ends the drain
                        msg = recv(0)
                        if msg is None:
                            break
                        handle(msg)
                if self.stop_requested:
                    break
                self.timers(self.now_us())
                now = perf_ns()
                if end_ns is not None and now >= end_ns:
                    self.meta.setdefault("stopped_by", "duration")
                    break
                if max_ticks is not None and self._ticks >= max_ticks:
                    self.meta.setdefault("stopped_by", "max_ticks")
                    break
        finally:
            wall = (perf_ns() - w0) * 1e-9
            st.update(polls=polls, spin_wins=wins, spin_misses=misses, spin_s=round(spin_ns * 1e-9, 4),
                      cpu_s=round(time.thread_time() - cpu0, 4), wall_s=round(wall, 4))
            st["cpu_share"] = round(st["cpu_s"] / wall, 4) if wall > 0 else None

    # -- the end ----------------------------------------------------------------
    def summary(self) -> FirmwareSummary:
        recs = self._telemetry_array() if self.out_dir else self.isr.ring.records()
        isr_ns = recs["isr_ns"][recs["isr_ns"] > 0] if len(recs) else np.zeros(0)
        lat = recs["latency_ns"][recs["latency_ns"] > 0] if len(recs) else np.zeros(0)

        def stats(a) -> TimeStats | None:
            if len(a) == 0:
                return None
            return TimeStats(median_us=float(np.median(a)) / 1000, p99_us=float(np.percentile(a, 99)) / 1000,
                             max_us=float(a.max()) / 1000, n=int(len(a)))

        inter = None
        if len(recs) > 1:   # inter-arrival of the sensor frames (wrapped µs stamps)
            dt = ((np.diff(recs["t_us"].astype(np.int64)) + (1 << 31)) % (1 << 32)) - (1 << 31)
            inter = InterArrival(median_us=float(np.median(dt)), p99_us=float(np.percentile(dt, 99)),
                                 max_us=float(dt.max()), min_us=float(dt.min()))
        isr = self.isr
        return FirmwareSummary(
            state=STATE_NAMES[self.sup.state],
            impl=self.impl,
            inter_arrival=inter,
            mode=MODE_NAMES[isr.mode],
            faults={**isr.faults.snapshot(), "first_tick": dict(self.fault_ticks)},
            servo_fault_codes=sorted(self.servo_fault_codes),
            ticks=self._ticks,
            lockstep=self.lockstep,
            isr_time=stats(isr_ns),
            latency=stats(lat),
            deadline_misses=self.deadline_misses,
            latency_stamp_fallbacks=self.stamp_fallbacks,
            deadline_pulses=self.params.deadline_pulses,
            measured_period_us=self.sup.period_us,
            nominal_period_us=self.period_us,
            rx=self.rx_counts(), tx=self.tx_counts(), ignored=self.ignored, rejected_dlc=self.rejected_dlc,
            safe_commands=self.safe_commands,
            command_target_cu=CommandTarget(min=self.target_min_cu, max=self.target_max_cu,
                                            soft_limits=[isr.smin, isr.smax] if self.image is not None else None,
                                            retract=isr.retract_cu if isr.retract else None),
            operator_commands_rejected=self.sup.rejected,
            arm_refused={n: c for n, c in zip(ARM_BLOCKERS[1:], self.sup.arm_refused[1:])},
            arm_blocker=ARM_BLOCKERS[self.sup.arm_blocker(self.now_us())],
            operator_e2e_rejected=self.operator_rejected_e2e,
            servo_status_e2e_rejected=self.servo_status_rejected_e2e,
            servo_position=ServoPositionInfo(rejected=dict(self.servo_position_rejected),
                                             unconfirmed=self.servo_position_unconfirmed,
                                             max_deviation_cu=self.servo_position_max_dev_cu,
                                             window_cu=self.params.servo_pos_window_cu),
            parameters={**self.parameters.summary(), "e2e_rejected": self.param_rejected_e2e},
            sensor_e2e_counts=dict(zip([s.name for s in e2e.E2EStatus], self._sensor_counts())),
            telemetry=TelemetryInfo(records=int(len(recs)), dropped=isr.ring.dropped, fields=list(T.NAMES)),
            image_error=self.image_error,
            meta={**self.meta, **({"lockstep_poll": self.poller.stats()} if self.lockstep_poll_ns else {})},
        )

    def _sensor_counts(self) -> list[int]:
        chk = getattr(self.isr.check, "__self__", None)
        return list(chk.counts) if chk is not None and hasattr(chk, "counts") else []

    def _telemetry_array(self) -> np.ndarray:
        if self._bin is not None and not self._bin.closed:
            self._bin.write(self.isr.ring.drain())
            self._bin.flush()
        raw = (self.out_dir / "telemetry.bin").read_bytes()
        return T.to_array(raw[: len(raw) - len(raw) % T.SIZE])

    def close(self) -> FirmwareSummary | None:
        """Write telemetry, timing and summary (idempotent: None after the first)."""
        if self.closed:
            return None
        self.closed = True
        if self.out_dir is None:
            return self.summary()
        recs = self._telemetry_array()
        self._bin.close()
        atomic_savez(self.out_dir / "telemetry.npz", records=recs, fields=np.array(T.NAMES))
        if self.timing is not None:
            self.timing.save(self.out_dir / "timing.npz", stamp_fallbacks=np.array(self.stamp_fallbacks))
        summ = self.summary()
        atomic_write_json(self.out_dir / "summary.json", summ.to_dict())
        return summ
