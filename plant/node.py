"""The plant's CAN node (`press plant`): the simulated press and its servo amplifier on a bus.

Two CAN nodes live in this process (config/press.dbc): the Plant (node 3:
SensorFrame 0x010, PlantHeartbeat 0x703; consumes ControllerStatus 0x181
for its CrankStopRequest, the controller's input to the clutch-brake's
safety relay, plant/clutch_brake.py) and the Amplifier (node 2:
consumes ServoCommand 0x020; sends ServoStatus 0x182 and ServoPosition 0x282,
both E2E protected, every 10 ms, AmplifierHeartbeat 0x702 every 100 ms).  The physics is
``plant.press.PressPlant``; this module only moves frames and keeps time.

Per received frame (``handle(msg, now)``): a ServoCommand is E2E checked
(bus.e2e ``Checker``: CRC, alive counter); any status worse than
OK_SOME_LOST rejects it (counted by status), and so does a target outside
the amplifier's software stroke limits (``Amplifier.accepts``, counted as
``rejected_range``; a refused command does not advance the alive-counter
sequence, so the real controller's next one is still in order).  A command
repeating the counter of the last one taken with other data (REPEATED from a
second sender: a true duplicate has the same bytes) or out of sequence
(WRONG_SEQUENCE) is a conflict; more than ``command_conflict_max`` of the last
``command_conflict_window`` commands in conflict stop the amplifier (quick
stop, FaultCode CommandRejected; ``conflicts`` in the summary).  Then:

* lockstep (default): the command must answer the sensor frame just
  published (CrankCountEcho = its CrankCount); one that does not is stale
  and rejected.  The answer advances the plant exactly one crank pulse
  (``PressPlant.step_pulse``) and the next SensorFrame goes out.  If no
  answer arrives within ``deadline_s`` of wall time (``poll``), the pulse is
  a missed deadline: the plant advances with the last command (as a real
  amplifier keeps its last target), and the count goes into the summary.
* real time: the plant is paced by the wall clock at the simulated crank
  speed (pulse k goes out when the wall clock reaches its simulated time);
  a command is handed to the amplifier at the simulated time it arrived,
  whatever pulse it answers; one answering an earlier pulse than the last
  published is late (counted, still used); a pulse that got no command at
  all before the next is counted as missed (``missed_while_catching_up``: those
  whose successor the press, itself behind, sent less than half a period
  later).  The first pulse goes out once the bus has delivered a first frame
  to the node (the controller is there and the path back is open; at most
  ``START_WAIT_S``).  Per published pulse the node
  keeps (``timing.npz``, for ``press timing``) its CrankCount, when it was
  due and when it went out, when the first command answering it was
  handled (``self.clock()`` seconds) and that command's transport receive
  stamp (wall clock), plus ``wall_minus_clock`` to put both on one clock.

Timers run on simulated time in both modes (in lockstep therefore every
frame, timer and trace row is a function of the seed and the commands only:
bit for bit reproducible).  The amplifier's own command watchdog is part of
the physics (plant/amplifier.py: quick stop after ``command_timeout_ms``).

``clock`` (an argument, monotonic seconds) is the node's wall clock; the
simulated time is the plant's own.  ``poll(now)`` is non-blocking (one
process can drive this node and the firmware node on a python-can
``virtual`` bus in one thread); ``run()`` blocks (``bus.node_runner.run_node``:
SIGINT/SIGTERM, SIGUSR1 to finish, extra hooks such as SIGUSR2 for an
injector's trigger) and always ends in ``close()``: NMT Stopped heartbeats of
both nodes, then ``trace.npz`` (plant/trace.py) and ``summary.json``
(``PlantSummary``, plant/summary.py; atomically) in ``out_dir``.  With
``linger``, the end of the cycles is marked by an empty file
``CYCLES_DONE`` in ``out_dir`` (the rig waits for it, then stops the
controller first).  ``close``
also runs from ``__exit__`` and is idempotent, so every exit path leaves the
trace behind.
"""

from __future__ import annotations

import math
from array import array
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable, Mapping

import can
import numpy as np

from bus import e2e
from bus.node_runner import NodeBase, TimingLog, atomic_write_json, run_node
from bus.waiting import AdaptivePoll, ReaderBackpressure, readable_waiter
from bus.wiring import Wiring
from core.pacing import Pacer
from core.units import sat, wrap32

from .amplifier import ENABLED, FAULT_COMMAND_REJECTED, QUICK_STOP
from .press import PressPlant
from .summary import AmplifierState, CommandCounts, CrankStats, PlantSummary, ServoPeaks
from .trace import CMD_LATE, CMD_NONE, CMD_TAKEN, TruthTrace

#: the empty file in ``out_dir`` that marks the end of the cycles of a lingering real-time run
CYCLES_DONE = "cycles_done"

NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL = 0, 4, 5
STATUS_PERIOD_S = 0.010         # ServoStatus / ServoPosition (GenMsgCycleTime 10 ms)
HEARTBEAT_PERIOD_S = 0.100      # AmplifierHeartbeat / PlantHeartbeat (100 ms)
DEFAULT_DEADLINE_S = 0.2        # lockstep: wall time to wait for the answer to a pulse
LOCKSTEP, REALTIME = "lockstep", "realtime"
TIMING_LIMIT = 4_000_000        # pulses kept in timing.npz (40 bytes each)
START_WAIT_S = 2.0              # real time: wait this long at most for a first frame before pulse 0
MIN_BUDGET_S = 20e-6            # real time: the least time kept before a due time to compute the pulse
BUDGET_WINDOW = 128             # real time: compute times the cut-off is taken from
ANSWER_SPIN_MAX_S = 300e-6      # real time: poll for the answer at most this long after publishing
_RPM = 60.0 / (2.0 * math.pi)
_WRONG_SEQUENCE, _REPEATED = int(e2e.WRONG_SEQUENCE), int(e2e.REPEATED)


class PlantNode(NodeBase):
    """The Plant and Amplifier nodes around a PressPlant (see the module docstring)."""

    def __init__(self, bus: can.BusABC, plant: PressPlant, db, *, mode: str = LOCKSTEP,
                 cycles: float | None = None, deadline_s: float = DEFAULT_DEADLINE_S,
                 out_dir: str | Path | None = None, meta: dict | None = None,
                 clock: Callable[[], float] = time.monotonic, wall_s: Callable[[], float] = time.time,
                 pacer: Pacer | None = None, answer_poll_max_s: float = ANSWER_SPIN_MAX_S,
                 lockstep_poll_s: float = 0.0) -> None:
        if mode not in (LOCKSTEP, REALTIME):
            raise ValueError(f"mode {mode!r} (allowed: {LOCKSTEP}, {REALTIME})")
        super().__init__(bus, meta)
        self.plant, self.db, self.mode = plant, db, mode
        self.lockstep = mode == LOCKSTEP
        self._backpressure = ReaderBackpressure(bus) if self.lockstep else None
        self.deadline_s = deadline_s
        self.max_pulses = None if cycles is None else int(round(cycles * plant.N))
        self.out_dir = Path(out_dir) if out_dir else None
        if self.out_dir is not None:
            (self.out_dir / CYCLES_DONE).unlink(missing_ok=True)     # a restarted press: not done yet
        self.clock = clock
        w = self.wiring = Wiring(db)
        self.codec = w.codec
        self._sensor = w.packer("SensorFrame")
        self._cmd = w.packer("ServoCommand")
        self._status = w.packer("ServoStatus")
        self._pos = w.packer("ServoPosition")
        self._plant_hb = w.packer("PlantHeartbeat")
        self._amp_hb = w.packer("AmplifierHeartbeat")
        self._sensor_prot = w.protector("SensorFrame")
        self._status_prot = w.protector("ServoStatus")
        self._pos_prot = w.protector("ServoPosition")
        # no state machine: the node keeps its own conflict window (command_conflict_*)
        self._cmd_check = e2e.lean_checker_for(db, "ServoCommand")
        self._ctl_status = w.packer("ControllerStatus")
        self._ctl_check = w.checker("ControllerStatus")
        self._ctl_stop = self._ctl_status.index["CrankStopRequest"]
        self.controller_status_rejected = 0
        self._sensor_msg = can.Message(arbitration_id=self._sensor.frame_id, is_extended_id=False, dlc=8,
                                       data=bytearray(8))
        self._ok = int(e2e.E2EStatus.OK_SOME_LOST)
        self.trace = TruthTrace()
        # per published pulse (real time): k, due, sent, command handled (clock s), command stamp (wall s),
        # ready (clock s: when its physics was done and its frame packed)
        self.timing = TimingLog(TIMING_LIMIT, k="l", due_s="d", sent_s="d", cmd_s="d", cmd_stamp_s="d",
                                ready_s="d")
        self._tm_k = self.timing.column("k")
        self._tm_cmd = self.timing.column("cmd_s")
        self._tm_stamp = self.timing.column("cmd_stamp_s")
        self._wall_minus_clock = wall_s() - clock()
        # state of the exchange
        self.started = False
        self.done = False
        self.finish_requested = False   # SIGUSR1 (run): end the cycles now
        self._answered = False          # the published pulse got its command
        self._published_k = -1          # CrankCount of the pulse last published
        # real time: the next pulse computed ahead of its due time
        self.pacer = pacer
        self._ready = False             # its frame is packed, waiting for its due time
        self._ready_data = bytearray(8)
        self._ready_at = math.nan       # when it became ready (clock s)
        self._budget_s = 50e-6          # time kept before a due time to compute the pulse (adapted)
        self._prep_s = array("d")       # the last BUDGET_WINDOW compute times (ring)
        self._prep_i = 0
        self._send_s = 10e-6            # moving average of a SensorFrame's send call
        self._send_lead_s = 0.0         # the send starts this much before the due time
        self._answer_s = 50e-6          # moving average: publish -> its answer handled
        self.answer_poll_max_s = answer_poll_max_s   # poll for the answer at most this long (0: sleep)
        # lockstep: poll the bus this long before blocking, backing off where
        # it does not pay (bus/waiting.py AdaptivePoll; 0: block at once)
        self.lockstep_poll_ns = int(round(lockstep_poll_s * 1e9)) if self.lockstep else 0
        self.poller = AdaptivePoll(self.lockstep_poll_ns)
        self.after_cutoff = 0           # commands for a pulse that came after its physics was computed
        self.epilogue = False           # real time, linger: publishing on after the cycles, nothing recorded
        self.epilogue_pulses = 0
        self._readable = None           # bus/waiting.py, set by the real-time loop
        self._final: PlantSummary | None = None  # the summary at the end of the cycles (linger)
        self._row_cmd = CMD_NONE
        self._wait_since = 0.0
        self._t0_wall: float | None = None
        self._next_status = 0.0
        self._next_hb = 0.0
        self._hb_sent = 0
        # counters
        self.taken = 0
        self.late = 0
        self.missed = 0
        self.missed_catch_up = 0        # of those: pulses the press itself sent late (real time)
        self.stale = 0
        self.rejected_range = 0         # targets outside the amplifier's stroke limits
        self.conflicts = 0              # commands in conflict (a second sender, out of sequence)
        self._conflict_hist = 0         # bit i: the command i receptions ago was a conflict
        self._conflict_mask = (1 << plant.amp.p.conflict_window) - 1
        self._last_taken = b""          # bytes of the last command that passed E2E
        self.rejected = {s.name: 0 for s in e2e.E2EStatus if s > e2e.E2EStatus.OK_SOME_LOST}
        self.wall_start = None
        self.wall_end = None
        # flywheel statistics over the run
        self.idle_rpm = plant.crank_speed_rpm
        self.min_crank_rpm = self.max_crank_rpm = self.idle_rpm
        self.peak_torque = 0.0
        self.peak_speed = 0.0
        self.peak_force = 0.0
        # after the clutch-brake stopped the crank: time steps of the nominal pulse period
        self._stand_dt = plant.dtheta / (plant.params.idle_rpm * 2.0 * math.pi / 60.0)
        self._stand_end = math.inf

    # -- counters ---------------------------------------------------------------
    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values()) + self.stale + self.rejected_range

    # -- sending ----------------------------------------------------------------
    def _frame(self) -> bytearray:
        rd = self.plant.reading
        raw = self._sensor.pack(0, 0, rd.index_seen, rd.encoder_fault, rd.crank_count, rd.rev_counter,
                                rd.linear_count)
        return self._sensor_prot.protect(bytearray(raw))

    def _publish(self, data: bytearray | None = None) -> None:
        m = self._sensor_msg
        m.data = self._frame() if data is None else data
        self.bus.send(m)
        self._answered = False
        self._row_cmd = CMD_NONE
        self._wait_since = self.clock()
        self._published_k = k = self.plant.reading.crank_count
        if self.epilogue:
            self.epilogue_pulses += 1
        elif not self.lockstep:
            self.timing.append(k, self._t0_wall + self.plant.t, self._wait_since, math.nan, math.nan,
                               self._ready_at if data is not None else self._wait_since)
        tx = self.tx                    # NodeBase._count, inline: every pulse
        tx["SensorFrame"] = tx.get("SensorFrame", 0) + 1

    def _send_status(self) -> None:
        p, a = self.plant, self.plant.amp
        rated = a.p.rated_torque
        raw = self._status.pack(
            0, 0, 1 if a.fault == 0 else 0, 1 if a.mode == ENABLED else 0, 1 if a.mode == QUICK_STOP else 0,
            1 if a.fault else 0, a.fault,
            sat(round(p.servo_speed_rad_s * _RPM * 10.0), -32768, 32767),
            sat(round(p.servo_torque_nm / rated * 1000.0), -32768, 32767),
            sat(self.rejected_total, 0, 255),
        )
        self._send(self._status, self._status_prot.seal(raw))
        raw = self._pos.pack(0, 0, wrap32(p.servo_position_cu), sat(p.position_error_cu, -32768, 32767))
        self._send(self._pos, self._pos_prot.seal(raw))

    def _send_heartbeats(self, nmt: int | None = None) -> None:
        if nmt is None:
            nmt = NMT_BOOTUP if self._hb_sent == 0 else NMT_OPERATIONAL
        self._hb_sent += 1
        self._send(self._amp_hb, self._amp_hb.pack(nmt))
        self._send(self._plant_hb, self._plant_hb.pack(nmt))

    def _timers(self) -> None:
        t = self.plant.t
        if t >= self._next_status:
            self._send_status()
            self._next_status += STATUS_PERIOD_S
            if self._next_status <= t:
                self._next_status = t + STATUS_PERIOD_S
        if t >= self._next_hb:
            self._send_heartbeats()
            self._next_hb += HEARTBEAT_PERIOD_S
            if self._next_hb <= t:
                self._next_hb = t + HEARTBEAT_PERIOD_S

    # -- the pulse ----------------------------------------------------------------
    def start(self) -> None:
        """Boot-up heartbeats, the first status and the first sensor frame."""
        if self.started:
            return
        self.started = True
        self.wall_start = self.clock()
        self._t0_wall = self.wall_start
        self._timers()
        self._publish()

    def _finish_pulse(self) -> None:
        """Record the pulse just answered (or missed) and the flywheel statistics."""
        p = self.plant
        if self.epilogue:
            return
        self.trace.record(p, p.last_target_cu if p.last_target_cu is not None else 0, self._row_cmd)
        if self._row_cmd == CMD_NONE:
            self.missed += 1
            # real time: the press itself is behind and sends this pulse's
            # successor less than half a period after it (catching up), so no
            # controller could have answered in time
            if not self.lockstep and self.clock() - self._wait_since < 0.5 * p.dtheta / p.crank.omega:
                self.missed_catch_up += 1

    def _pulse_stats(self, p: PressPlant) -> None:
        """The flywheel's, the servo's and the forming force's extremes at the
        pulse just computed (lockstep and real time alike)."""
        rpm = p.crank.omega * _RPM
        if not p.clutch.coupled:
            pass                    # the flywheel runs on uncoupled: not its speed
        elif rpm < self.min_crank_rpm:
            self.min_crank_rpm = rpm
        elif rpm > self.max_crank_rpm:
            self.max_crank_rpm = rpm
        self._servo_peaks(p)
        if p.forming_force_n > self.peak_force:
            self.peak_force = p.forming_force_n

    def _after_advance(self) -> None:
        """Lockstep, after a step: statistics, then the timers' frames and the
        next SensorFrame (none after the last pulse).  Real time publishes on
        its own clock (``_rt_prepare`` / ``_rt_send``)."""
        p = self.plant
        self._pulse_stats(p)
        if self.max_pulses is not None and p.pulses_stepped >= self.max_pulses:
            self.done = True
            return
        self._timers()
        self._publish()

    def _lockstep_step(self, target: int | None, enable, quick_stop) -> None:
        self._finish_pulse()
        if self.plant.step_pulse(target, enable, quick_stop) is None:
            self._crank_stood()
            return
        self._backpressure.hold()       # a slow reader (the rig's recorder) slows the run, loses nothing
        self._after_advance()

    # -- the crank stopped by the clutch-brake ----------------------------------
    def _crank_stood(self) -> None:
        """The clutch-brake stopped the crank: no more edges, so no more
        SensorFrames.  The servo, the slider and the punch run on in time
        steps of the nominal pulse period (trace rows with the same pulse,
        CMD_NONE, not counted as missed), the status and heartbeat timers
        too, for ``clutch_brake.record_after_stop_ms``; then the run is done.
        Lockstep runs that time at once (no controller answers anything
        now); real time paces it (``_pace``)."""
        p = self.plant
        self.meta.setdefault("stopped_by", "crank stopped (clutch-brake: " + p.clutch.reason + ")")
        self._stand_end = p.clutch.stopped_at_s + p.clutch.p.record_after_stop_s
        self._stand_row()
        if self.lockstep:
            while not self.done:
                self._stand_step()

    def resume(self) -> None:
        """Lockstep, after the clutch-brake stopped the crank and the stand
        time ran (``done``): the operator's run command.  The clutch
        re-engages (``PressPlant.reengage``), the press steps to the next
        pulse edge and publishes its SensorFrame, and the cycles go on.  The
        amplifier, the sensor node and their E2E counters run on: nothing
        boots (a new PlantNode would, and its boot-up heartbeat and its
        first counter would read as a servo restart and a lost frame).
        Frames already received are handled first, as while the crank stood
        (their E2E checked; a CrankStopRequest on a standing crank, a
        command for no pulse: not acted on)."""
        p = self.plant
        if not self.lockstep:
            raise RuntimeError("resume() in real time (allowed: lockstep)")
        if not p.crank_stopped:
            raise RuntimeError("resume() while the crank turns (allowed: after the clutch-brake stopped it)")
        recv = self.bus.recv            # what came while the crank stood: checked, not acted on
        while (msg := recv(0)) is not None:
            self.handle(msg)
        p.reengage()
        self.meta["reengaged"] = self.meta.get("reengaged", 0) + 1
        if str(self.meta.get("stopped_by", "")).startswith("crank stopped"):
            del self.meta["stopped_by"]     # the next stop, or the end of the cycles, says it again
        self.done = False
        self._stand_end = math.inf
        if p.advance() is None:         # stopped again within one pulse (not with a lock-up at speed)
            self._crank_stood()
            return
        self._after_advance()

    def _stand_step(self) -> None:
        p = self.plant
        dt = min(self._stand_dt, self._stand_end - p.t)
        if dt > 1e-12:
            p.stand(dt)
            self._stand_row()
        self._timers()
        if p.t >= self._stand_end - 1e-12:
            self.done = True

    def _stand_row(self) -> None:
        p = self.plant
        if self.epilogue:
            return
        self.trace.record(p, p.last_target_cu if p.last_target_cu is not None else 0, CMD_NONE)
        self._servo_peaks(p)

    def _servo_peaks(self, p: PressPlant) -> None:
        tq = abs(p.servo_torque_nm)
        if tq > self.peak_torque:
            self.peak_torque = tq
        sp = abs(p.servo_speed_rad_s)
        if sp > self.peak_speed:
            self.peak_speed = sp

    # -- receiving --------------------------------------------------------------
    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Dispatch one received frame (``now``: wall time, real-time mode)."""
        if msg.arbitration_id != self._cmd.frame_id or msg.is_extended_id or msg.is_remote_frame \
                or msg.is_error_frame:
            if msg.arbitration_id == self._ctl_status.frame_id and not (msg.is_extended_id or msg.is_remote_frame
                                                                        or msg.is_error_frame):
                self._on_controller_status(msg)
                return
            self.ignored += 1
            return
        # No is_rx test: this node never sends a ServoCommand, and python-can's
        # socketcan marks every frame made on this host is_rx=False (the
        # kernel's MSG_DONTROUTE), i.e. every frame on vcan0.
        self._on_command(msg, now)

    def _on_controller_status(self, msg: can.Message) -> None:
        """ControllerStatus (0x181): its CrankStopRequest goes to the
        clutch-brake's safety relay.  Only a frame of the DBC's length that
        passes its E2E check counts (a corrupted one is counted and dropped;
        the relay is a stop input: nothing here can release it)."""
        self._count(self.rx, "ControllerStatus")
        data = msg.data
        if len(data) != self._ctl_status.length or self._ctl_check.check(data) > self._ok:
            self.controller_status_rejected += 1
            return
        if self._ctl_status.unpack(data)[self._ctl_stop] and self.started and not self.done:
            p = self.plant
            p.clutch.request(p.t, p.pulse, p.crank_speed_rpm, "controller CrankStopRequest")

    def _on_command(self, msg: can.Message, now: float | None) -> None:
        rx = self.rx                    # NodeBase._count, inline: every pulse
        rx["ServoCommand"] = rx.get("ServoCommand", 0) + 1
        data = msg.data
        chk = self._cmd_check
        last, no_new = chk.last, chk.no_new
        status = chk.check(data)
        conflict = status == _WRONG_SEQUENCE or (status == _REPEATED and bytes(data) != self._last_taken)
        h = ((self._conflict_hist << 1) | conflict) & self._conflict_mask
        self._conflict_hist = h
        if conflict:
            self.conflicts += 1
            amp = self.plant.amp
            if h.bit_count() > amp.p.conflict_max and amp.fault == 0:
                amp.command_fault(FAULT_COMMAND_REJECTED, self.plant.servo_speed_rad_s)
        if status > self._ok:
            self.rejected[e2e.E2EStatus(status).name] += 1
            return
        _, _, enable, quick_stop, echo, target = self._cmd.unpack(data)
        if not self.plant.amp.accepts(target):
            self.rejected_range += 1
            chk.restore(last, no_new)               # refused: the sequence stays where it was
            return
        self._last_taken = bytes(data)
        if not self.started or (self.done and not self.epilogue):
            return
        k = self._published_k
        if self.lockstep:
            if echo != k or self._answered:
                self.stale += 1
                return
            self._answered = True
            self._row_cmd = CMD_TAKEN
            self.taken += 1
            self._lockstep_step(target, enable, quick_stop)
            return
        # real time: hand it to the amplifier at the simulated time it arrived
        # (not before the pulse computed last: once the next pulse is ready,
        # from its time on)
        now = self.clock() if now is None else now
        self.plant.command(target, enable, quick_stop, arrival_s=now - self._t0_wall)
        if self.epilogue:
            # after the cycles the press runs on, taken commands and all (its
            # amplifier's command watchdog must not trip while the rig stops
            # the controller), recorded nowhere
            return
        tk, tc = self._tm_k, self._tm_cmd
        for i in range(len(tk) - 1, max(len(tk) - 16, 0) - 1, -1):   # the pulse it answers (newest first)
            if tk[i] == echo:
                if tc[i] != tc[i]:          # NaN: the first command for that pulse
                    tc[i] = now
                    self._tm_stamp[i] = msg.timestamp
                break
        self.taken += 1
        if echo != k:
            self.late += 1
            if self._row_cmd == CMD_NONE:
                self._row_cmd = CMD_LATE
        else:
            if self._ready and not self._answered:
                self.after_cutoff += 1
            if self._row_cmd == CMD_NONE:
                self._row_cmd = CMD_TAKEN
            if not self._answered:
                self._answer_s += 0.05 * (min(now - self._wait_since, 1e-3) - self._answer_s)
            self._answered = True

    # -- driving ------------------------------------------------------------------
    def poll(self, now: float | None = None) -> int:
        """Handle every frame already received (non-blocking), then the
        deadline (lockstep) or the pacing (real time).  Returns the number of
        frames handled."""
        if not self.started:
            self.start()
        n = 0
        recv = self.bus.recv
        while not self.done:
            msg = recv(0)
            if msg is None:
                break
            self.handle(msg, now)
            n += 1
        if self.done:
            return n
        now = self.clock() if now is None else now
        if self.lockstep:
            if not self._answered and now - self._wait_since > self.deadline_s:
                self._lockstep_step(None, True, False)
        else:
            self._pace(now)
        return n

    def _await_bus(self, limit_s: float = START_WAIT_S) -> None:
        """Real time: before the first pulse, wait (at most ``limit_s``) until the
        bus has delivered a first frame to this node -- the controller is there
        and the path back is open (a hub may hold a new client's frames for a
        settle delay, ``press hub --settle``); pulses paced before that would be
        counted missed for the transport's start-up, not the controller's."""
        end = self.clock() + limit_s
        while not self.stop_requested and self.clock() < end:
            msg = self.bus.recv(timeout=0.01)
            if msg is not None:
                self.meta["start_waited_s"] = round(limit_s - (end - self.clock()), 4)
                return
        self.meta["start_waited_s"] = None

    def _next_pulse_due(self) -> float:
        """Wall time at which the next pulse is due (real time): the pulse
        computed ahead (``_ready``) at its simulated time, else the current
        pulse's simulated time plus the period at the current crank speed."""
        p = self.plant
        if p.crank_stopped:
            return self._t0_wall + p.t + self._stand_dt
        if self._ready:
            return self._t0_wall + p.t
        return self._t0_wall + p.t + p.dtheta / p.crank.omega

    # -- real time: compute ahead, publish on time ------------------------------
    def _rt_prepare(self) -> None:
        """The published pulse is answered (or its cut-off passed): record it,
        compute the next pulse's physics and pack its frame, to be sent at its
        due time (``_rt_send``).  The cut-off before the due time (``_budget_s``)
        is 1.5 times the 0.9 quantile of the last ``BUDGET_WINDOW`` compute
        times plus the send lead, at least ``MIN_BUDGET_S``, at most a third
        of the period (a quantile, not a mean: one host stall inside a
        computation must not move the cut-off for the next hundred pulses)."""
        p = self.plant
        c0 = self.clock()
        self._finish_pulse()
        if p.advance() is None:
            self._crank_stood()
            return
        if not self.epilogue and self.max_pulses is not None and p.pulses_stepped >= self.max_pulses:
            self.done = True            # its frame is still made ready: the epilogue's first
        self._ready_data = self._frame()
        self._ready = True
        self._pulse_stats(p)
        self._ready_at = c1 = self.clock()
        w = self._prep_s
        if len(w) < BUDGET_WINDOW:
            w.append(c1 - c0)
        else:
            w[self._prep_i] = c1 - c0
        self._prep_i = i = (self._prep_i + 1) % BUDGET_WINDOW
        if i % 32 == 0:
            q = sorted(w)[int(0.9 * (len(w) - 1))]
            self._budget_s = min(max(1.5 * q + self._send_lead_s, MIN_BUDGET_S), p.dtheta / p.crank.omega / 3.0)

    def _rt_send(self) -> None:
        """The ready pulse at its due time: the frame first, the status frames
        after it.  The send is called ``_send_lead_s`` before the due time,
        the moving average of how long the send call takes (at most 30 µs),
        so the frame leaves at its due time rather than a send after it."""
        self._ready = False
        c0 = self.clock()
        self._publish(self._ready_data)
        d = self._wait_since - c0
        self._send_s = s = 0.95 * self._send_s + 0.05 * min(d, 200e-6)
        self._send_lead_s = min(s, 30e-6)
        self._timers()

    def _pace(self, now: float) -> None:
        """Non-blocking pacing (``poll``): compute ahead once answered or at
        the cut-off, publish when due, catching up pulse by pulse when behind."""
        p = self.plant
        while not self.done:
            if p.crank_stopped:
                if now < self._next_pulse_due():
                    break
                self._stand_step()
            elif not self._ready:
                if not (self._answered or now >= self._next_pulse_due() - self._budget_s):
                    break
                self._rt_prepare()
            elif now >= self._next_pulse_due():
                self._rt_send()
            else:
                break

    def _drain(self) -> bool:
        recv = self.bus.recv
        while True:
            msg = recv(0)
            if msg is None:
                return self._answered
            self.handle(msg)

    def _rx_wait(self, dt: float) -> bool:
        if self._readable is not None:       # microseconds (recv's timeout may be whole ms)
            if self._readable(min(dt, 0.05)):
                self._drain()
            return self._answered
        msg = self.bus.recv(timeout=min(dt, 0.05))
        if msg is not None:
            self.handle(msg)
            self._drain()
        return self._answered

    def _rx_idle(self, dt: float) -> bool:
        self._rx_wait(dt)
        return self.stop_requested

    def _rx_poll(self) -> bool:
        if self._drain():
            return True
        os.sched_yield()
        return False

    def _run_realtime(self, end: float | None, linger: bool) -> None:
        """The real-time loop (see ``run``): wait for the answer to the
        published pulse until its cut-off (polling the bus while the answer
        is expected, twice its moving average plus 20 µs, at most
        ``answer_poll_max_s``, default ``ANSWER_SPIN_MAX_S``, so that the controller's send wakes no one; then
        sleeping in the bus, polling again in the last stretch), compute the next pulse, wait precisely for its due time,
        send it.  After the cycles, with ``linger``, the summary and trace are
        written (``cycles done``) and the press runs on, publishing, taking
        commands, recording nothing (``epilogue``), until SIGINT/SIGTERM: the
        rig stops the controller first, which so never sees the frames stop."""
        if self.pacer is None:
            self.pacer, self.meta["pacer_calibration"] = Pacer.calibrated(clock=self.clock)
        pacer = self.pacer
        self._readable = readable_waiter(self.bus)
        p = self.plant
        while not self.stop_requested:
            if self.finish_requested and not self.done:
                self.done = True
                self.meta.setdefault("stopped_by", "finish (SIGUSR1)")
            if end is not None and self.clock() >= end:
                self.meta.setdefault("stopped_by", "duration")
                break
            if self.done and not self.epilogue:
                self.meta.setdefault("stopped_by", "cycles")
                if not linger:
                    break
                # a copy of the counters now; the trace and timing arrays are
                # no longer appended to, and are written at close (nothing
                # slow here: the next frame is due within a period)
                self._final = PlantSummary.from_json(self.summary(realtime=False).to_json())
                self._mark_cycles_done()
                self.epilogue = True
                continue
            if p.crank_stopped:
                if self.epilogue and p.t >= self._stand_end - 1e-12:
                    self._rx_idle(0.05)             # the press stands; only the bus is left
                    continue
                pacer.wait_until(self._next_pulse_due(), coarse=self._rx_idle)
                self._stand_step()
            elif not self._ready:
                if not self._answered:
                    # poll while the answer is expected (its send then wakes no
                    # one: ~10 us less controller latency), then wait for it
                    cutoff = self._next_pulse_due() - self._budget_s
                    spin_end = self._wait_since + min(2.0 * self._answer_s + 20e-6, self.answer_poll_max_s)
                    if not (self.answer_poll_max_s and pacer.spin_until(min(spin_end, cutoff), self._rx_poll)):
                        pacer.wait_until(cutoff, coarse=self._rx_wait, spin=self._rx_poll)
                self._drain()
                self._rt_prepare()
            else:
                pacer.wait_until(self._next_pulse_due() - self._send_lead_s, coarse=self._rx_idle)
                self._rt_send()

    def request_stop(self, why: str) -> None:
        """End ``run()`` at its next turn (SIGINT/SIGTERM, or a caller)."""
        self.stop_requested = True
        # lingering after the run was done: that reason stands
        self.meta["terminated_by" if self.done else "stopped_by"] = why

    def request_finish(self, why: str = "") -> None:  # noqa: ARG002
        """End the cycles at the pulse being published (SIGUSR1)."""
        self.finish_requested = True

    def run(self, duration_s: float | None = None, linger: bool = False,
            hooks: Mapping[int, Callable[[str], None]] | None = None) -> int:
        """Blocking loop until SIGINT/SIGTERM, ``duration_s`` (wall) or the
        configured cycles; always closes.  Returns 0, or 1 when the amplifier
        ended in a fault.

        ``linger``: after the last cycle, write the trace and summary, mark
        the end (``CYCLES_DONE`` in ``out_dir``, and ``press plant: cycles
        done`` on stderr) and stay on the bus, silent, until
        SIGINT/SIGTERM; only then announce NMT Stopped.  The rig uses it to
        stop the controller before the press, as an operator would, so the
        controller does not see its amplifier stop under it.

        SIGUSR1 ends the cycles now, at the pulse being published, as if the
        last one were done (``press rehearse`` ends a rehearsal this way: the
        plant runs without ``--cycles`` until the scenario's last step).
        ``hooks``: more signals to handle (signum -> fn(signal name))."""
        run_node(self, lambda: self._loop(duration_s, linger),
                 {signal.SIGUSR1: self.request_finish, **(hooks or {})})
        return 1 if self.plant.amp.fault else 0

    def _loop(self, duration_s: float | None, linger: bool) -> None:
        if not self.lockstep:
            self._await_bus()
            if self.pacer is None:
                self.pacer, self.meta["pacer_calibration"] = Pacer.calibrated(clock=self.clock)
        self.start()
        end = None if duration_s is None else self.wall_start + duration_s
        if not self.lockstep:
            self._run_realtime(end, linger)
            return
        recv, bus = self.poller.recv, self.bus
        stop = lambda: self.stop_requested or self.finish_requested      # noqa: E731
        while not (self.done or self.stop_requested):
            if self.finish_requested:
                self.done = True
                self.meta.setdefault("stopped_by", "finish (SIGUSR1)")
                break
            now = self.clock()
            if end is not None and now >= end:
                self.meta.setdefault("stopped_by", "duration")
                break
            wait = self._wait_since + self.deadline_s - now
            msg = recv(bus, min(max(wait, 0.0), 0.05), stop)
            if msg is not None:
                self.handle(msg)
            self.poll()
        if self.done:
            self.meta.setdefault("stopped_by", "cycles")
            if linger:
                self._write_outputs(self.summary())
                self._mark_cycles_done()
                while not self.stop_requested:
                    self.bus.recv(timeout=0.05)  # drain; the press is stopped

    def _mark_cycles_done(self) -> None:
        """The lingering node's end of the cycles: the ``CYCLES_DONE`` file, and a line for a person."""
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / CYCLES_DONE).touch()
        print("press plant: cycles done", file=sys.stderr, flush=True)

    # -- the end ----------------------------------------------------------------
    def summary(self, realtime: bool = True) -> PlantSummary:
        p = self.plant
        P = p.params
        wall = (self.wall_end or self.clock()) - (self.wall_start or self.clock())
        drop = (self.idle_rpm - self.min_crank_rpm) / self.idle_rpm * 100.0
        rise = (self.max_crank_rpm - self.idle_rpm) / self.idle_rpm * 100.0
        a = p.amp
        if self._backpressure is not None and self._backpressure.waits:
            self.meta["reader_backpressure"] = self._backpressure.stats()
        if self.lockstep_poll_ns:
            self.meta["lockstep_poll"] = self.poller.stats()
        return PlantSummary(
            mode=self.mode,
            seed=P.seed,
            idle_crank_rpm=P.idle_rpm,
            pulses=p.pulses_stepped,
            cycles=p.pulses_stepped / p.N,
            simulated_s=p.t,
            wall_s=wall,
            real_time_factor=(p.t / wall) if wall > 0 else None,
            commands=CommandCounts(taken=self.taken, late=self.late, rejected_e2e=dict(self.rejected),
                                   rejected_stale=self.stale, rejected_range=self.rejected_range,
                                   conflicts=self.conflicts, rejected_total=self.rejected_total),
            missed_deadlines=self.missed,
            missed_while_catching_up=self.missed_catch_up,
            amplifier=AmplifierState(mode=["disabled", "enabled", "quick_stop"][a.mode], fault_code=a.fault,
                                     commands_taken=a.commands_taken, target_min_cu=a.target_min_cu,
                                     target_max_cu=a.target_max_cu, stroke_cu=[a.p.min_cu, a.p.max_cu]),
            crank=CrankStats(idle_rpm=self.idle_rpm, min_rpm=self.min_crank_rpm, max_rpm=self.max_crank_rpm,
                             flywheel_drop_percent=drop, flywheel_rise_percent=rise),
            clutch_brake=p.clutch.summary(p.N),
            servo=ServoPeaks(peak_torque_nm=self.peak_torque,
                             peak_torque_percent_rated=self.peak_torque / P.amplifier.rated_torque * 100.0,
                             peak_speed_rpm=self.peak_speed * _RPM),
            forming={"peak_force_kn": self.peak_force / 1e3},
            rx=self.rx, tx=self.tx, ignored=self.ignored,
            controller_status_rejected=self.controller_status_rejected,
            trace_rows=len(self.trace),
            realtime=None if self.lockstep or not realtime else self._rt_summary(),
            meta=self.meta,
        )

    def _rt_summary(self) -> dict[str, Any]:
        a = self.timing.arrays()
        late = (a["sent_s"] - a["due_s"]) * 1e6
        ahead = (a["due_s"] - a["ready_s"]) * 1e6
        p = self.plant
        period_us = p.dtheta / (p.params.idle_rpm * 2.0 * math.pi / 60.0) * 1e6

        def st(x):
            return None if len(x) == 0 else {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
                                             "max": float(x.max()), "n": int(len(x))}
        wall = (self.wall_end or self.clock()) - (self.wall_start or self.clock())
        return {"publish_late_us": st(late), "ready_ahead_us": st(ahead),
                "published_late_half_period": int((late > 0.5 * period_us).sum()),
                "commands_after_cutoff": self.after_cutoff, "budget_us": round(self._budget_s * 1e6, 1),
                "send_call_us": round(self._send_s * 1e6, 1), "send_lead_us": round(self._send_lead_s * 1e6, 1),
                "answer_us": round(self._answer_s * 1e6, 1),
                "pacer": self.pacer.stats.as_dict(wall) if self.pacer else None}

    def close(self) -> PlantSummary | None:
        """NMT Stopped heartbeats, trace.npz and summary.json (idempotent)."""
        if self.closed:
            return None
        self.closed = True
        self.wall_end = self.clock()
        try:
            if self.started:
                self._send_heartbeats(NMT_STOPPED)
        except Exception as exc:  # the bus may be gone; the trace must still be written
            self.meta["final_heartbeat_error"] = f"{type(exc).__name__}: {exc}"
        if self._final is not None:         # lingered: the cycles' summary, with how it ended
            summary = self._final
            summary.realtime = self._rt_summary()
            summary.meta = self.meta
            summary.epilogue = {"pulses": self.epilogue_pulses, "sensor_frames_total": self.tx.get("SensorFrame"),
                                "wall_s": self.wall_end - self.wall_start - summary.wall_s}
            self._write_outputs(summary)
            return summary
        summary = self.summary()
        self._write_outputs(summary)
        return summary

    def _write_outputs(self, summary: PlantSummary) -> None:
        if self.out_dir:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            d = summary.to_dict()
            self.trace.write(self.out_dir / "trace.npz", meta={k: v for k, v in d.items() if k not in ("rx", "tx")})
            if len(self.timing):
                t = self.timing.arrays()
                self.timing.save(self.out_dir / "timing.npz", publish_late_s=t["sent_s"] - t["due_s"],
                                 wall_minus_clock=np.array(self._wall_minus_clock))
            atomic_write_json(self.out_dir / "summary.json", d, trailing_newline=False)

    def __enter__(self) -> "PlantNode":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None and "stopped_by" not in self.meta:
            self.meta["stopped_by"] = f"exception: {exc[0].__name__}: {exc[1]}"
        self.close()
