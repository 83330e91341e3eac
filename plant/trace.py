"""The plant's truth trace: one row per crank pulse, written on every exit path.

``TruthTrace.record(plant, command, flags)`` appends the state at the
current pulse; ``write(path)`` saves ``trace.npz`` (numpy arrays, one per
column below, plus ``columns`` and a ``meta`` JSON string).  Columns:

    pulse          global crank pulse index (pulses after TDC of revolution 0)
    k              CrankCount sent (0..N-1)
    t_s            simulated time of the pulse
    punch_y_mm     true punch height (y up, crank-axis frame, relative to the die)
    punch_rigid_mm the rigid linkage's punch height (without frame deflection)
    slider_mm      slider s (positive down its guide)
    screw_mm       the screw side of the nut, x r (s - screw_mm is the backlash play)
    crank_rpm      crank speed (flywheel = crank_rpm * gear_ratio)
    servo_rpm      servo motor speed
    servo_torque_nm   motor torque (after the current loop)
    forming_force_n   punch force from the blank (upward on the punch)
    linear_count   LinearCount sent
    target_cu      TargetPosition of the command that answered this pulse
                   (the last one taken if none arrived)
    command        0 none arrived (missed deadline), 1 taken, 2 taken late
                   (real-time: answering an earlier pulse), 3 rejected
    amp_mode       amplifier state 0 disabled, 1 enabled, 2 quick stop
    amp_fault      amplifier fault code (ServoStatus.FaultCode)
    clutch         clutch-brake 0 engaged, 1 responding, 2 braking, 3 stopped
                   (plant/clutch_brake.py; once stopped, rows follow in time
                   steps with the same pulse)

Rows are appended to two interleaved ``array`` buffers, one of the integer
columns and one of the float ones (two ``extend`` calls per pulse, no numpy
in the hot path), and split into the columns once at the end
(``arrays``, with each column's own type); ``column(name, start)`` reads one
column while the run goes on.
"""

from __future__ import annotations

import json
from array import array
from pathlib import Path

import numpy as np

COLUMNS = (
    ("pulse", "q"), ("k", "l"), ("t_s", "d"), ("punch_y_mm", "d"), ("punch_rigid_mm", "d"),
    ("slider_mm", "d"), ("screw_mm", "d"), ("crank_rpm", "d"), ("servo_rpm", "d"), ("servo_torque_nm", "d"),
    ("forming_force_n", "d"), ("linear_count", "l"), ("target_cu", "q"), ("command", "b"), ("amp_mode", "b"),
    ("amp_fault", "b"), ("clutch", "b"),
)
NAMES = tuple(n for n, _ in COLUMNS)
CMD_NONE, CMD_TAKEN, CMD_LATE, CMD_REJECTED = 0, 1, 2, 3


INT_NAMES = tuple(n for n, c in COLUMNS if c != "d")
FLOAT_NAMES = tuple(n for n, c in COLUMNS if c == "d")
_TYPE = dict(COLUMNS)
_WHERE = {n: (False, INT_NAMES.index(n)) for n in INT_NAMES} | {n: (True, FLOAT_NAMES.index(n)) for n in FLOAT_NAMES}
_NI, _NF = len(INT_NAMES), len(FLOAT_NAMES)
_RPM = 9.549296585513721            # 60 / 2 pi


class TruthTrace:
    def __init__(self) -> None:
        self._i = array("q")            # rows of INT_NAMES
        self._f = array("d")            # rows of FLOAT_NAMES
        self._ext_i, self._ext_f = self._i.extend, self._f.extend

    def __len__(self) -> int:
        return len(self._i) // _NI

    def record(self, plant, target_cu: int, command: int) -> None:
        """Append the plant's state at its current pulse."""
        rd = plant.reading
        amp = plant.amp
        # INT_NAMES: pulse, k, linear_count, target_cu, command, amp_mode, amp_fault, clutch
        self._ext_i((plant.pulse, rd.crank_count, rd.linear_count, target_cu, command, amp.mode, amp.fault,
                     plant.clutch.state))
        # FLOAT_NAMES: t_s, punch_y_mm, punch_rigid_mm, slider_mm, screw_mm, crank_rpm, servo_rpm,
        # servo_torque_nm, forming_force_n
        self._ext_f((plant.t, plant.punch_y, plant.y_rigid, plant.slider_mm, plant.x_rad * plant.r_mm,
                     plant.crank.omega * _RPM, plant.servo_speed_rad_s * _RPM, plant.servo_torque_nm,
                     plant.forming_force_n))

    def column(self, name: str, start: int = 0) -> array:
        """One column from row ``start`` on, as recorded so far (an ``array``
        slice of the buffer: cheap while the run goes on)."""
        is_f, j = _WHERE[name]
        if is_f:
            return self._f[start * _NF + j::_NF]
        return self._i[start * _NI + j::_NI]

    def arrays(self) -> dict[str, np.ndarray]:
        """Every column as a numpy array of its own type."""
        ri = np.frombuffer(self._i, dtype=np.int64).reshape(-1, _NI) if len(self._i) else np.zeros((0, _NI), np.int64)
        rf = np.frombuffer(self._f, dtype=np.float64).reshape(-1, _NF) if len(self._f) else np.zeros((0, _NF))
        return {n: (rf if _WHERE[n][0] else ri)[:, _WHERE[n][1]].astype(_TYPE[n]) for n in NAMES}

    def write(self, path: str | Path, meta: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, columns=np.array(NAMES), meta=np.array(json.dumps(meta or {})), **self.arrays())
        tmp.replace(path)
        return path


def load_trace(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """(columns, meta) of a trace written by ``TruthTrace.write``."""
    with np.load(path) as z:
        cols = {n: z[n] for n in z["columns"]}
        meta = json.loads(str(z["meta"]))
    return cols, meta
