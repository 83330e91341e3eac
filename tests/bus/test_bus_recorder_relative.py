"""press record / press run --relative-timestamps: the log's timestamps count from its first frame."""

from __future__ import annotations

import can
import pytest

from bus.recorder import BusLog


@pytest.mark.parametrize("suffix", [".log", ".asc", ".csv"])
def test_relative_timestamps_start_at_zero_and_keep_the_spacing(tmp_path, suffix):
    path = tmp_path / f"bus{suffix}"
    msgs = [can.Message(timestamp=1_700_000_000.25 + 0.0003 * i, arbitration_id=0x10, data=bytes([i]),
                        is_extended_id=False) for i in range(5)]
    with BusLog(path, relative=True) as log:
        for m in msgs:
            log.on_message_received(m)
    assert msgs[0].timestamp == 1_700_000_000.25          # the caller's frames are not touched
    got = [m.timestamp for m in can.LogReader(str(path))]
    assert got[0] == pytest.approx(0.0, abs=1e-6)
    assert [b - a for a, b in zip(got, got[1:])] == pytest.approx([0.0003] * 4, abs=2e-6)
