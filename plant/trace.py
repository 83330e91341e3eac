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

Rows are appended to ``array`` columns (cheap per pulse, no numpy in the
hot path) and converted once at the end.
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


class TruthTrace:
    def __init__(self) -> None:
        self.cols = {n: array(code) for n, code in COLUMNS}
        a = self.cols
        self._appends = tuple(a[n].append for n in NAMES)

    def __len__(self) -> int:
        return len(self.cols["pulse"])

    def record(self, plant, target_cu: int, command: int) -> None:
        """Append the plant's state at its current pulse."""
        (ap_pulse, ap_k, ap_t, ap_y, ap_yr, ap_s, ap_x, ap_crank, ap_srpm, ap_tq, ap_f, ap_lin, ap_tgt, ap_cmd,
         ap_mode, ap_fault, ap_clutch) = self._appends
        rd = plant.reading
        ap_pulse(plant.pulse)
        ap_k(rd.crank_count)
        ap_t(plant.t)
        ap_y(plant.punch_y)
        ap_yr(plant.y_rigid)
        ap_s(plant.slider_mm)
        ap_x(plant.x_rad * plant.r_mm)
        ap_crank(plant.crank.omega * 9.549296585513721)       # 60 / 2 pi
        ap_srpm(plant.servo_speed_rad_s * 9.549296585513721)
        ap_tq(plant.servo_torque_nm)
        ap_f(plant.forming_force_n)
        ap_lin(rd.linear_count)
        ap_tgt(target_cu)
        ap_cmd(command)
        ap_mode(plant.amp.mode)
        ap_fault(plant.amp.fault)
        ap_clutch(plant.clutch.state)

    def arrays(self) -> dict[str, np.ndarray]:
        return {n: np.frombuffer(self.cols[n], dtype=self.cols[n].typecode).copy() if len(self.cols[n])
                else np.zeros(0, dtype=self.cols[n].typecode) for n in NAMES}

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
