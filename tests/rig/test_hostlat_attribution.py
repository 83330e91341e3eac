"""Host-latency attribution on synthetic probe timelines (rig/hostlat.py)."""

from __future__ import annotations

import numpy as np

from rig.hostlat import Timeline, attribute, attribution, parse_verbose, stall_summary, stall_windows

I_US = 200


def _timeline(n: int, stalls: dict[int, int], start: float = 100.0, threads: int = 1) -> Timeline:
    """n samples per thread of 20 µs latency, sample c of thread 0 replaced by stalls[c] µs."""
    th, ct, la = [], [], []
    for t in range(threads):
        for c in range(n):
            th.append(t)
            ct.append(c)
            la.append(stalls.get(c, 20) if t == 0 else 20)
    return Timeline.from_samples(th, ct, la, start, I_US, cpus=list(range(threads)))


def test_sample_due_times_follow_the_second_aligned_schedule():
    """One interval apart; after a latency longer than an interval the passed intervals are skipped."""
    tl = _timeline(5, {})
    assert np.allclose(tl.due_s, 100.0 + np.arange(1, 6) * 200e-6)


def test_parse_verbose_skips_headers():
    text = "Using 2 cpus.\n# /dev/cpu_dma_latency set to 0us\n       0:       0:     150\n       1:       7:" \
           "      61\nT: 0 ( 123) P: 0 I:200 C: 9 Min: 5 Act: 6 Avg: 7 Max: 8\n"
    th, ct, la = parse_verbose(text)
    assert th.tolist() == [0, 1] and ct.tolist() == [0, 7] and la.tolist() == [150, 61]


def test_windows_merge_overlapping_stalls_only():
    # thread 0: 1 ms stall at sample 10 (due 2.2 ms), 300 µs at sample 100; thread 1: 500 µs at sample 12
    th = [0] * 200 + [1] * 200
    ct = list(range(200)) * 2
    la = [20] * 400
    la[10], la[100], la[200 + 12] = 1000, 300, 500
    tl = Timeline.from_samples(th, ct, la, 100.0, I_US)
    assert np.isclose(tl.due_s[212], 100.0 + 13 * 200e-6)   # inside thread 0's stall: merged
    w = stall_windows(tl, threshold_us=150)
    assert len(w) == 2
    assert np.allclose(w[0], [100.0 + 11 * 200e-6, 100.0 + 11 * 200e-6 + 1e-3])
    assert np.isclose(w[1, 1] - w[1, 0], 300e-6)


def test_below_threshold_is_no_stall():
    assert len(stall_windows(_timeline(100, {50: 149}), threshold_us=150)) == 0


def test_a_miss_inside_a_stall_is_the_host_a_miss_elsewhere_ours():
    tl = _timeline(1000, {100: 3000})           # stall from 100.0202 s for 3 ms
    due = 100.0 + np.array([0.0190, 0.0210, 0.0230, 0.1000])
    r = attribution(due, due + 300e-6, tl, threshold_us=150)
    assert r["per_miss_host"].tolist() == [False, True, True, False]
    assert r["host_stall"] == 2 and r["ours"] == 2 and r["misses"] == 4


def test_attribute_edges_touching_counts():
    w = np.array([[1.0, 2.0], [3.0, 3.5]])
    host = attribute([0.5, 2.0, 2.1, 3.5, 3.6], [1.0, 2.5, 2.9, 4.0, 4.0], w)
    assert host.tolist() == [True, True, False, True, False]


def test_stall_on_any_thread_counts_and_summary_names_it():
    tl = _timeline(500, {200: 5000}, threads=2)
    s = stall_summary(tl, 150, t_ref=100.0)
    assert s["windows"] == 1 and s["longest"][0]["ms"] == 5.0
    assert np.isclose(s["longest"][0]["at_s"], 201 * 200e-6)


def test_without_a_probe_every_miss_is_ours():
    r = attribution([1.0, 2.0], [1.1, 2.1], None, 150)
    assert r["ours"] == 2 and r["host_stall"] is None


def test_intervals_past_at_a_late_wake_are_skipped():
    from rig.hostlat import due_offsets_us

    # due 200 (late 450 -> wakes 650: 400 and 600 passed, next due 800), 800 (late 0), 1000
    assert due_offsets_us(np.array([450, 0, 10]), 200).tolist() == [200, 800, 1000]
    # -u truncates to whole us: a printed 200 woke a fraction past the next
    # due time (400), which cyclictest skipped too (now > next in ns)
    assert due_offsets_us(np.array([200, 5]), 200).tolist() == [200, 600]
    assert due_offsets_us(np.array([199, 5]), 200).tolist() == [200, 400]
