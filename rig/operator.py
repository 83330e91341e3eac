"""The rig's operator station: one bus client that commands the controller and watches the press.

What a real operator panel or test sequencer does on the press's CAN bus,
with the DBC (config/press.dbc) as the only contract, so the same station
works against the emulated nodes and against real hardware:

* sends OperatorCommand 0x030 (Arm, Start, Stop, FaultReset, SetMode) and
  ControllerParameter 0x040, E2E-protected with ``bus.e2e.Protector`` and
  the DBC's E2EDataID, never faster than the message's GenMsgDelayTime;
* watches ControllerStatus 0x181 (state, sticky faults, mode, deadline
  misses; E2E checked), ControllerParameterAck 0x041, ServoStatus 0x182,
  ServoPosition 0x282 (counted: the controller arms only on a servo
  position confirmed by the next one),
  the heartbeats 0x701-0x703 and every SensorFrame 0x010 (crank count,
  revolution counter): cycle boundaries are the index pulses the sensor
  reports (RevCounter steps);
* records the whole bus into ``bus.log`` (bus.recorder.BusLog, candump
  format), its own frames included, and optionally forwards everything to
  a mirror bus (bus.mirror).  With a second connection for sending
  (``tx_bus``: on a socketcand hub or daemon, which delivers a client's
  frames to every other client) its own frames come back through the
  recording connection in the order every other node received them -- what
  ``press replay`` needs to replay a rehearsal bit for bit; the sending
  connection's own reception is drained and dropped.  With one connection
  (a real adapter a second program may not open) its frames are logged
  when sent.

Command codes, controller states and modes come from the DBC's value
tables and the heartbeat ids from its ``<Node>Heartbeat`` messages
(bus/wiring.py): ``command("fault_reset")``, ``command("set_mode",
mode=station.modes["open_loop"])``, ``station.states[raw]`` ->
``"FAULT"``, ``station.hb["plant"]`` -> 0x703.

``position()`` is the number of frames recorded so far: a step's span in
the log, for the evaluation afterwards (rig/rehearsal/).  ``wait_for(pred,
timeout)`` blocks until ``pred(station)`` holds (re-checked on every
relevant frame) or the wall-clock timeout passes.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

import can

from bus import e2e
from bus.dbc import min_interval_ms
from bus.recorder import BusLog
from bus.wiring import Wiring


class OperatorStation:
    def __init__(self, bus: can.BusABC, db, log_path: Path | None, *, mirror=None,
                 tx_bus: can.BusABC | None = None) -> None:
        self.bus = bus
        self.tx_bus = tx_bus
        self.db = db
        w = self.wiring = Wiring(db)
        self.codec = w.codec
        self._op = w.packer("OperatorCommand")
        self._param = w.packer("ControllerParameter")
        self._status = w.packer("ControllerStatus")
        self._servo = w.packer("ServoStatus")
        self._servo_pos_id = w.frame_id("ServoPosition")
        self._sensor = w.packer("SensorFrame")
        self._ack = w.packer("ControllerParameterAck")
        self._op_prot = w.protector("OperatorCommand")
        self._param_prot = w.protector("ControllerParameter")
        self._status_check = w.checker("ControllerStatus", max_delta_counter=14)
        self._ack_check = w.checker("ControllerParameterAck", max_delta_counter=14)
        self.commands = w.values("OperatorCommand", "Command")     # "fault_reset" -> 3
        self.modes = w.values("OperatorCommand", "Mode")           # "open_loop" -> 0
        self.states = w.names("ControllerStatus", "State")         # 3 -> "FAULT"
        self.state_codes = {v: k for k, v in self.states.items()}  # "FAULT" -> 3
        self.hb = w.heartbeats()                                    # "plant" -> 0x703
        self._hb_ids = frozenset(self.hb.values())
        self._ids = (self._sensor.frame_id, self._status.frame_id, self._ack.frame_id, self._servo.frame_id)
        self._min_gap = {p.frame_id: (min_interval_ms(db.get_message_by_name(p.name)) or 0) / 1000
                         for p in (self._op, self._param)}
        self._last_sent: dict[int, float] = {}
        self._fault_sig = [s for s in self._status.signals if s.startswith("Fault") and s != "FaultReserved"]
        self.log = BusLog(log_path) if log_path else None
        self.mirror = mirror
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self.channel = None
        # what the station knows (updated by the notifier thread)
        self.frames = 0
        self.state: int | None = None
        self.fault_flags = 0
        self.mode: int | None = None
        self.deadline_misses = 0
        self.status_frames = 0
        self.status_e2e_errors = 0
        self.servo: dict | None = None
        self.servo_positions = 0                     # ServoPosition frames seen (the controller arms on them)
        self.heartbeats: dict[int, int] = {}       # id -> last NMT state
        self.heartbeat_first: dict[int, float] = {}
        self.k: int | None = None
        self.rev: int | None = None
        self.revolutions = 0                         # index pulses seen since the station started
        self.sensor_frames = 0
        self.last_sensor_t: float | None = None     # monotonic time of the last SensorFrame
        self.acks: list[dict] = []
        self._tag = 0
        listeners = [self._on_frame]
        if self.log is not None:
            listeners.insert(0, self.log)
        if mirror is not None:
            listeners.append(mirror)
        self._notifier = can.Notifier(bus, listeners, timeout=0.05)
        self._drain_stop = threading.Event()
        self._drain = None
        if tx_bus is not None:
            self._drain = threading.Thread(target=self._drain_tx, name="operator-tx-drain", daemon=True)
            self._drain.start()

    def _drain_tx(self) -> None:
        while not self._drain_stop.is_set():
            try:
                self.tx_bus.recv(0.1)
            except Exception:       # the connection went away; sending will say so
                return

    # -- receiving --------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        if self.channel is None and msg.channel is not None:
            self.channel = msg.channel
        aid = msg.arbitration_id
        data = msg.data
        notify = False
        sensor_id, status_id, ack_id, servo_id = self._ids
        if aid == sensor_id and len(data) == 8:
            v = self._sensor.unpack(data)
            k, rev = v[4], v[5]
            if self.rev is not None and rev != self.rev:
                self.revolutions += (rev - self.rev) % 4096
                notify = True
            self.k, self.rev = k, rev
            self.sensor_frames += 1
            self.last_sensor_t = time.monotonic()
            if self._watch_count is not None and k >= self._watch_count:
                notify = True
        elif aid == status_id and len(data) == 8:
            if self._status_check.check(data) > e2e.OK_SOME_LOST:
                self.status_e2e_errors += 1
            else:
                v = self._status.unpack(data)
                ix = self._status.index
                self.state = v[ix["State"]]
                self.fault_flags = sum(v[ix[name]] << i for i, name in enumerate(self._fault_sig))
                self.mode = v[ix["Mode"]]
                self.deadline_misses = v[ix["DeadlineMisses"]]
                self.status_frames += 1
                notify = True
        elif aid == ack_id and len(data) == 8:
            if self._ack_check.check(data) <= e2e.OK_SOME_LOST:
                self.acks.append(dict(zip(self._ack.signals, self._ack.unpack(data))))
                notify = True
        elif aid == servo_id and len(data) == 8:
            v = self._servo.unpack(data)
            self.servo = dict(zip(self._servo.signals, v))
        elif aid == self._servo_pos_id:
            self.servo_positions += 1
            notify = self.servo_positions <= 2
        elif aid in self._hb_ids and len(data) >= 1:
            self.heartbeats[aid] = data[0] & 0x7F
            if aid not in self.heartbeat_first:
                self.heartbeat_first[aid] = time.monotonic()
                notify = True
        self.frames += 1
        if notify:
            with self._cond:
                self._cond.notify_all()

    _watch_count: int | None = None

    def wait_for(self, pred: Callable[["OperatorStation"], bool], timeout_s: float,
                 alive: Callable[[], str | None] | None = None) -> bool:
        """Block until ``pred(self)`` or the timeout (wall clock).  ``alive()``
        returning a message aborts the wait (a node died): raises RuntimeError."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while not pred(self):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
                if alive is not None:
                    why = alive()
                    if why:
                        raise RuntimeError(why)
        return True

    def wait_count(self, k: int, timeout_s: float, alive=None) -> bool:
        """Wait for the next sensor frame at crank count >= k after the
        current revolution's (if already past k: in the next revolution)."""
        start_rev = self.revolutions
        past = self.k is not None and self.k >= k
        self._watch_count = k
        try:
            return self.wait_for(lambda s: s.k is not None and s.k >= k and (not past or s.revolutions > start_rev),
                                 timeout_s, alive)
        finally:
            self._watch_count = None

    # -- sending ----------------------------------------------------------------
    def _send(self, fid: int, data: bytes) -> None:
        gap = self._min_gap.get(fid, 0.0)
        with self._send_lock:
            last = self._last_sent.get(fid)
            if last is not None and gap > 0:
                wait = last + gap - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            msg = can.Message(arbitration_id=fid, is_extended_id=False, data=data, timestamp=time.time(),
                              channel=self.channel, is_rx=False)
            if self.tx_bus is not None:
                self.tx_bus.send(msg)                 # comes back on self.bus, in bus order
            else:
                self.bus.send(msg)
                if self.log is not None:
                    self.log.on_message_received(msg)     # own frames do not come back from the bus
                if self.mirror is not None:
                    self.mirror.on_message_received(msg)
                self.frames += 1
            self._last_sent[fid] = time.monotonic()

    def command(self, name: str, mode: int = 0) -> None:
        """OperatorCommand by its DBC value-table spelling (arm, start, stop,
        fault_reset, set_mode with ``mode`` raw, see ``self.modes``)."""
        self._send(self._op.frame_id, self._op_prot.seal(self._op.pack(0, 0, self.commands[name], mode)))

    def parameter(self, gain_set: int, segment: int, parameter: int, raw: int) -> int:
        """ControllerParameter; returns the tag the acknowledgements will carry."""
        self._tag = (self._tag + 1) & 0xFF
        tag = self._tag
        self._send(self._param.frame_id, self._param_prot.seal(
            self._param.pack(0, 0, parameter, segment, gain_set, tag, raw)))
        return tag

    def acks_for(self, tag: int) -> list[dict]:
        return [a for a in self.acks if a["AckTag"] == tag]

    # -- state --------------------------------------------------------------------
    def position(self) -> int:
        """Frames recorded so far (the index of the next frame in bus.log)."""
        return self.log.frames if self.log is not None else self.frames

    def state_name(self) -> str:
        return "unknown" if self.state is None else self.states.get(self.state, str(self.state))

    def close(self) -> None:
        try:
            self._notifier.stop(timeout=1.0)
            self._drain_stop.set()
            if self._drain is not None:
                self._drain.join(1.0)
        finally:
            if self.log is not None:
                self.log.close()
            if self.mirror is not None:
                self.mirror.stop()
            self.bus.shutdown()
            if self.tx_bus is not None:
                self.tx_bus.shutdown()
