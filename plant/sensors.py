"""The controller's sensors at their hardware resolutions.

Crank encoder (paper §4.3): exactly ``pulses_per_rev`` pulses per revolution
on the crankshaft.  The plant keeps the crank angle on this integer grid
(pulse p after TDC is the angle 2 pi p / N, plant/press.py), so the count per
revolution is exact by construction over any number of revolutions.  The
index pulse sits ``index_offset_pulses`` after TDC; the count sent to the
controller is

    CrankCount k = (p - index_offset) mod N

RevCounter counts index pulses passed since the start (the start pulse counts
if it is the index), modulo 4096; IndexSeen is 1 once one has been passed.
The count is referenced from the first frame (the rig starts the crank on a
known pulse, as a referenced or absolute encoder would).

Linear encoder on the punch guide (paper §4.4): 0.02 mm per count, count 0 at
``zero_position_mm``, counting up with y (up).  Quantisation rule: round to
nearest, half up, relative to the zero:

    LinearCount = floor((y - zero) / res + 1/2)

i.e. count n reads every y in [zero + (n - 1/2) res, zero + (n + 1/2) res);
a punch exactly on a count's nominal position (the dwell at -784.0 mm is
count -3927) reads that count with half a count of margin either side.
Optional read-head noise: seeded Gaussian (``noise_rms_mm``) added to y before
quantisation, drawn in blocks from numpy's PCG64 generator so the stream
depends only on the seed and the number of readings.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from core.units import count_from_mm

REV_COUNTER_MODULO = 4096
_NOISE_BLOCK = 4096


class SensorReading(NamedTuple):
    """What SensorFrame 0x010 carries (raw values)."""

    crank_count: int
    rev_counter: int
    index_seen: int
    encoder_fault: int
    linear_count: int


class CrankEncoder:
    def __init__(self, pulses_per_rev: int, index_offset: int, start_pulse: int):
        self.n = pulses_per_rev
        self.offset = index_offset
        self.start = start_pulse
        # floor((p0 - 1 - offset) / N): the index pulses before the start
        self.index_pulses_before = (start_pulse - 1 - index_offset) // pulses_per_rev

    def count(self, p: int) -> int:
        return (p - self.offset) % self.n

    def revs(self, p: int) -> int:
        """Index pulses passed from the start pulse up to pulse p (inclusive)."""
        return (p - self.offset) // self.n - self.index_pulses_before


class LinearEncoder:
    def __init__(self, mm_per_count: float, zero_mm: float, noise_rms_mm: float = 0.0, seed: int = 0):
        self.res = mm_per_count
        self.zero = zero_mm
        self.noise_rms = noise_rms_mm
        self.seed = seed
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._block: list[float] = []
        self._i = 0

    def _noise(self) -> float:
        if self._i >= len(self._block):
            self._block = (self._rng.standard_normal(_NOISE_BLOCK) * self.noise_rms).tolist()
            self._i = 0
        v = self._block[self._i]
        self._i += 1
        return v

    def count(self, y_mm: float) -> int:
        if self.noise_rms > 0.0:
            y_mm += self._noise()
        return count_from_mm(y_mm, self.zero, self.res)
