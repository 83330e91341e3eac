"""bus/node_runner.py: signals, close-always, atomic writes, timing logs, the clock."""

from __future__ import annotations

import json
import os
import signal
import threading

import numpy as np
import pytest

from bus import node_runner as R


class FakeNode:
    def __init__(self):
        self.meta = {}
        self.closed = 0
        self.stops = []

    def request_stop(self, why):
        self.stops.append(why)

    def close(self):
        self.closed += 1


def test_close_runs_after_an_exception_and_the_reason_is_kept():
    node = FakeNode()

    def loop():
        raise RuntimeError("bus gone")

    with pytest.raises(RuntimeError):
        R.run_node(node, loop)
    assert node.closed == 1 and node.meta["stopped_by"] == "exception: RuntimeError: bus gone"


def test_close_runs_after_a_normal_return():
    node = FakeNode()
    R.run_node(node, lambda: None)
    assert node.closed == 1 and "stopped_by" not in node.meta


def test_sigterm_and_extra_hooks_reach_the_node_and_handlers_are_restored():
    node = FakeNode()
    got = []
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)}

    def loop():
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGUSR2)

    R.run_node(node, loop, {signal.SIGUSR2: got.append})
    assert node.stops == ["SIGTERM"] and got == ["SIGUSR2"] and node.closed == 1
    assert {s: signal.getsignal(s) for s in before} == before


def test_outside_the_main_thread_no_handler_is_installed():
    node = FakeNode()
    before = signal.getsignal(signal.SIGTERM)
    seen = []

    def loop():
        seen.append(signal.getsignal(signal.SIGTERM))

    t = threading.Thread(target=R.run_node, args=(node, loop))
    t.start()
    t.join()
    assert seen == [before] and node.closed == 1


def test_atomic_json_replaces_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "summary.json"
    p.write_text("old")
    R.atomic_write_json(p, {"n": np.int64(3), "x": np.float32(0.5), "a": np.arange(2)})
    assert json.loads(p.read_text()) == {"n": 3, "x": 0.5, "a": [0, 1]}
    assert sorted(f.name for f in tmp_path.iterdir()) == ["summary.json"]


def test_a_failed_write_keeps_the_previous_file(tmp_path):
    p = tmp_path / "summary.json"
    R.atomic_write_json(p, {"v": 1})
    circular: dict = {}
    circular["self"] = circular
    with pytest.raises(ValueError):         # fails while encoding, before anything is replaced
        R.atomic_write_json(p, circular)
    assert json.loads(p.read_text()) == {"v": 1}


def test_timing_log_keeps_named_columns_up_to_its_limit(tmp_path):
    log = R.TimingLog(3, k="l", t_s="d")
    for i in range(5):
        log.append(i, i * 0.5)
    assert len(log) == 3 and log.full
    log.column("t_s")[1] = 9.0
    path = log.save(tmp_path / "timing.npz", extra=np.array(7))
    with np.load(path) as z:
        assert list(z["k"]) == [0, 1, 2] and list(z["t_s"]) == [0.0, 9.0, 1.0] and int(z["extra"]) == 7
    assert not (tmp_path / "timing.tmp.npz").exists()
    with pytest.raises(ValueError):
        log2 = R.TimingLog(3, k="l", t_s="d")
        log2.append(1)                      # one value short


def test_monotonic_us_is_wrapped_int32_from_its_start():
    t = [5_000]
    clock = R.monotonic_us(perf_ns=lambda: t[0])
    assert clock() == 0
    t[0] += 1_234_000
    assert clock() == 1234
    t[0] += (1 << 31) * 1000
    assert clock() == R.wrap32(1234 + (1 << 31)) < 0
