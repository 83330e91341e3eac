"""The C controller (firmware/c/) against the Python firmware, bit for bit.

The shared library is built once per session (``make -C firmware/c``; no
gcc is a failure, not a skip).  Checked: the exported fixed-point and PID
vectors (``press firmware-vectors``), the golden trace, full-state lockstep
(every output and every state field after every event: firmware/sil.py) on
the golden scenario and on hypothesis-generated event sequences (every E2E
status, every supervisor state, saturations, time wraps, parameter swaps),
and bad input (wrong length, bad CRC, wrong counter, corrupt images).  The
sanitizer build (-fsanitize=address,undefined) reruns the sequences in a
child process.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.dbc import load_database
from firmware import c_isr, golden, sil
from firmware.sil import ACTIONS, SensorNode, events_for
from firmware import isr as pyisr
from firmware.config import build_params, load_controller
from firmware.fixed import INT32_MAX
from firmware import supervisor as S
from firmware.supervisor import ARMED, FAULT, INIT, RUNNING
from firmware.synthetic import synthetic_image
from firmware.table_image import ImageError, TableImage
from firmware.vectors import export

ROOT = Path(__file__).resolve().parents[2]
# the library is built by make and the sanitizer run is a child process: not
# the fast tier (make sil runs this file, make test-all too)
pytestmark = pytest.mark.slow
ASAN_CHILD = os.environ.get("FW_C_VARIANT") == "asan"


@pytest.fixture(scope="session")
def clib():
    """Build (once) and load the library; a missing compiler fails here."""
    variant = os.environ.get("FW_C_VARIANT", "host")
    if os.environ.get("FW_C_NO_BUILD") != "1":     # the sanitizer child: built by its parent
        c_isr.build(variant)
    return c_isr.lib(variant)


DB = load_database()
IMAGE = synthetic_image()
GOLDEN_PARAMS = build_params(load_controller(golden.CONTROLLER), source=str(golden.CONTROLLER))


# -- vectors ---------------------------------------------------------------------

OPS = {"sat32": 0, "wrap32": 1, "add_sat": 2, "sub_sat": 3, "add_wrap": 4, "sub_wrap": 5, "neg_sat": 6,
       "abs_sat": 7, "shr_sat": 8, "shl_sat": 9, "mul_q": 10, "corr": 11}


def test_fixed_point_vectors(clib, tmp_path):
    export(tmp_path, seed=7, count=400)
    n = 0
    with open(tmp_path / "fixed_ops.csv") as f:
        for row in csv.DictReader(f):
            got = clib.vec_fixed(OPS[row["op"]], int(row["a"]), int(row["b"]), int(row["s"]))
            assert got == int(row["expected"]), row
            n += 1
    assert n > 4000


def test_pid_vectors(clib, tmp_path):
    export(tmp_path, seed=3, count=50)
    pid = ctypes_pid(clib)
    case = None
    rows = 0
    with open(tmp_path / "pid_steps.csv") as f:
        for row in csv.DictReader(f):
            r = {k: (v if k == "case" else int(v)) for k, v in row.items()}
            if r["case"] != case:
                case = r["case"]
                clib.pid_init(pid.base, r["u_limit"], r["du_limit"], 0)
                clib.pid_start(pid.base, r["e"])
            u = clib.pid_step(pid.base, r["e"], r["kp"], r["ki"], r["kd"], r["eps"], r["ext_sat"])
            assert u == r["u"]
            assert (pid.p, pid.i, pid.d, pid.du, pid.u, pid.flags) == \
                (r["p"], r["i"], r["d"], r["du"], r["u"], r["flags"]), row
            rows += 1
    assert rows > 300


def ctypes_pid(clib):
    import ctypes
    mem = ctypes.create_string_buffer(clib.sizes["pid"])
    view = c_isr.CPid(clib, ctypes.addressof(mem))
    object.__setattr__(view, "mem", mem)
    object.__setattr__(view, "base", ctypes.addressof(mem))
    return view


# -- the golden trace and full-state lockstep ---------------------------------------

def test_golden_trace_through_c(clib, monkeypatch):
    monkeypatch.setattr(golden, "make_controller", c_isr.make_controller)
    assert golden.compare() == []


def test_golden_scenario_full_state(clib):
    image, params, ring, events = sil.golden_events()
    assert len(events) > 5000
    assert sil.lockstep(pyisr.make_controller, c_isr.make_controller, image, params, events,
                        ring_records=ring) is None


# what the snapshot leaves out of the Python classes' slots, and why
NOT_STATE = {
    # Isr: the image's tables and the gain tables (compared as tab.w / gains), the bus
    # ports and collaborators (their state: the sup., faults., pid., e2e. and ring. keys)
    "params", "ref", "uc", "gain", "win", "seg", "tab", "tables", "gains", "half", "ports", "check", "unpack",
    "pack", "protect", "ok", "some_lost", "tx", "sup", "faults", "pid", "ring", "rec", "shadow",
}


@pytest.mark.parametrize("cls", [pyisr.Isr, S.Supervisor])
def test_snapshot_covers_every_state_slot(clib, cls):
    """A state field added to the Python firmware without its C port fails here."""
    prefix = "isr." if cls is pyisr.Isr else "sup."
    isr = pyisr.make_controller(IMAGE, GOLDEN_PARAMS, sil.ports(DB, GOLDEN_PARAMS), ring_records=8)
    keys = c_isr.snapshot(isr)
    missing = [n for n in cls.__slots__ if n not in NOT_STATE and prefix + n not in keys]
    assert not missing, f"{cls.__name__} slots not compared with the C controller: {missing}"


def test_lockstep_detects_a_difference(clib):
    """The comparison can fail: a C controller with another slider rate
    differs in its state at once and in its commands at a rate-limited tick."""
    image, params, ring, events = sil.golden_events()

    def other(image, params, ports, ring_records=None):
        return c_isr.make_controller(image, dataclasses.replace(params, slider_rate_cu=params.slider_rate_cu - 1),
                                     ports, ring_records=ring_records)

    res = sil.lockstep(pyisr.make_controller, other, image, params, events[:400], ring_records=ring)
    assert res is not None and "isr.rate: 1600 != 1599" in res[2]
    a = pyisr.make_controller(image, params, sil.ports(DB, params), ring_records=ring)
    b = other(image, params, sil.ports(DB, params), ring_records=ring)
    assert any(sil.apply(a, ev) != sil.apply(b, ev) for ev in events[:400])


# -- generated sequences ---------------------------------------------------------------

def narrow(image):
    lo, hi = min(image.uc), max(image.uc)
    span = hi - lo
    return dataclasses.replace(image, slider_min_cu=lo + span // 3, slider_max_cu=hi - span // 3)


def params_variant(v: int):
    p = GOLDEN_PARAMS
    return dataclasses.replace(
        p, mode=v % 5, armed_hold=bool(v & 8), safe_quick_stop=(v >> 4) % 3 == 1, safe_retract=(v >> 4) % 3 == 2,
        auto_start=bool(v & 64), pid_always=bool(v & 128),
        u_limit=[p.u_limit, 3 << 16, INT32_MAX][(v >> 8) % 3], du_limit=[p.du_limit, 1 << 14, 1 << 30][(v >> 10) % 3],
        slider_rate_cu=[p.slider_rate_cu, 7, 1 << 24][(v >> 12) % 3],
        jump_counts=[p.jump_counts, 1, 100000][(v >> 14) % 3], ferr_limit=[p.ferr_limit, 2, 32767][(v >> 16) % 3],
        ferr_time_us=[p.ferr_time_us, 0][(v >> 18) % 2], e2e_max_errors=[p.e2e_max_errors, 0, 30][(v >> 19) % 3],
        e2e_window=[31, 5][(v >> 21) % 2] if [p.e2e_max_errors, 0, 30][(v >> 19) % 3] < 5 else 31,
        timeout_max_us=[p.timeout_max_us, 1000][(v >> 22) % 2], e2e_max_delta=1 + (v >> 23) % 14,
        servo_pos_window_cu=[p.servo_pos_window_cu, 1, 1 << 24][(v >> 27) % 3],
        servo_pos_max_age_us=[p.servo_pos_max_age_us, 1000, 10_000_000][(v >> 29) % 3],
        servo_pos_still_cu=[p.servo_pos_still_cu, 0, 1 << 24][(v >> 25) % 3],
        # the smoothing (engagement bleed, fade rate, correction filter, amplifier-lag lead): off, shipped, extreme
        engage_bleed=[0, 9830, 1 << 24][(v >> 2) % 3], fade_limit=[0, 9437, 1][(v >> 5) % 3],
        corr_filter=[0, 11880, 65536][(v >> 9) % 3], ff_lead=[0, 1559757, -(1 << 22)][(v >> 13) % 3],
        # the approach to the soft limits: off, shipped (20 r/min), extreme
        stop_decel=[0, 235930, 1 << 24][(v >> 7) % 3], stop_margin_cu=[0, 38100, 1 << 20][(v >> 11) % 3],
        # the catch-up (acceleration, speed, Q8 per tick): off, shipped at 20 r/min, extreme
        catch_accel=[0, 300, (1 << 22) - 1, 1][(v >> 24) % 4], catch_speed=[99840, 1, (1 << 30) - 1][(v >> 26) % 3])


IMAGES = {"synthetic": IMAGE, "narrow": narrow(IMAGE), "none": None}
K0 = (IMAGE.window_start_k - 30, 6280, 9990, 17)


@settings(max_examples=int(os.environ.get("FW_C_EXAMPLES", "60")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(actions=st.lists(st.tuples(st.sampled_from(ACTIONS), st.integers(0, 2**31 - 1)), min_size=1, max_size=300),
       pv=st.integers(0, 2**31 - 1), img=st.sampled_from(sorted(IMAGES)), k0=st.sampled_from(K0),
       t0=st.sampled_from((0, INT32_MAX - 3000, -(1 << 31) + 5)))
def test_generated_sequences_bit_exact(clib, actions, pv, img, k0, t0):
    image = IMAGES[img]
    params = params_variant(pv)
    events = events_for(actions, image, params, k0, t0)
    res = sil.lockstep(pyisr.make_controller, c_isr.make_controller, image, params, events)
    assert res is None, res


def test_sequences_reach_every_status_and_state(clib):
    """The generator above is not idle: one long sequence visits every
    supervisor state and every E2E status, saturates the PID and the soft
    limits, and both implementations agree throughout."""
    acts = sil.random_actions(5, 6000)
    params = sil.sequence_params(GOLDEN_PARAMS)
    states, statuses, flags, positions, refused = set(), set(), 0, set(), set()
    span = max(IMAGE.uc) - min(IMAGE.uc)
    uc0 = IMAGE.uc[IMAGE.window_start_k]
    around = dataclasses.replace(IMAGE, slider_min_cu=uc0 - span // 64, slider_max_cu=uc0 + span // 64)
    # soft limits around the start: it arms, then the plan leaves them (there
    # without the approach limit, which keeps the targets from the clamp)
    for image, prm in ((IMAGE, params), (around, dataclasses.replace(params, stop_decel=0))):
        events = events_for(acts, image, prm, IMAGE.window_start_k, INT32_MAX - 30_000)
        isr = c_isr.make_controller(image, prm, sil.ports(DB, prm), ring_records=64)
        for ev in events:
            out = sil.apply(isr, ev)
            states.add(isr.sup.state)
            if ev[0] == "sensor" and out[0] == 1:
                statuses.add(out[2][16])
                flags |= out[2][13]
            elif ev[0] == "missed":
                statuses.add(out[0])
            elif ev[0] == "servo_position":
                positions.add(out[0])
        refused |= {j for j, c in enumerate(isr.sup.arm_refused) if c}
        assert sil.lockstep(pyisr.make_controller, c_isr.make_controller, image, prm, events) is None
    assert states == {INIT, ARMED, RUNNING, FAULT}
    assert statuses == set(range(6))
    assert flags & (1 << 3) or flags & (1 << 4)              # PID output saturated
    assert flags & (1 << 7) or flags & (1 << 8)              # soft limit clamp
    assert positions == {pyisr.POS_OK, pyisr.POS_RANGE, pyisr.POS_DISAGREE, pyisr.POS_UNCONFIRMED}
    assert refused >= {S.ARM_FAULTS, S.ARM_SERVO_POSITION, S.ARM_SERVO_ALARM}    # arming refused, by reason


def test_crank_count_glitch_and_resync_at_the_wrap_bit_exact(clib):
    """The crank-count tracker (Isr.crank_resync) in both: one glitch whose
    expected count is 0 (the reference wraps from n-1), a real count shift
    whose chain of agreeing frames crosses the wrap, a chain broken by a
    glitch -- each frame after a glitch used, the shift taken once."""
    n = IMAGE.n
    params = sil.sequence_params(GOLDEN_PARAMS)
    acts = ([("good", 1)] * 3 + [("k_glitch", 500)] + [("good", 1)] * 20           # glitch where 0 is due
            + [("good", 1)] * (n - 34) + [("k_jump", 0)] + [("good", 1)] * 6 + [("k_glitch", 77)]
            + [("good", 1)] * 30)                                                     # shift by 2 near n-1, broken
    events = events_for(acts, IMAGE, params, n - 3, 0)
    assert sil.lockstep(pyisr.make_controller, c_isr.make_controller, IMAGE, params, events) is None
    isr = pyisr.make_controller(IMAGE, params, sil.ports(DB, params), ring_records=8)
    used = []
    for ev in events:
        out = sil.apply(isr, ev)
        if ev[0] == "sensor":
            used.append((out[2][2], bool(out[2][13] & (1 << 9))))
    assert used[:5] == [(n - 3, True), (n - 2, True), (n - 1, True), (501, False), (1, True)]
    assert isr.crank_resyncs == 1 and isr.resync_n == 0
    assert all(u for _, u in used[-20:])


# -- bad input ----------------------------------------------------------------------------

def test_wrong_length_frame_raises_in_both(clib):
    for make in (pyisr.make_controller, c_isr.make_controller):
        isr = make(IMAGE, GOLDEN_PARAMS, sil.ports(DB, GOLDEN_PARAMS), ring_records=8)
        good = SensorNode(IMAGE, 100, 0, 0).frame()
        for bad in (good[:7], good + b"\0", b""):
            with pytest.raises(ValueError):
                isr.on_sensor_frame(bad, 0)
        assert isr.check.__self__.counts[5] == 3
        assert isr.ring.written == 0 and isr.seq == 0


@pytest.mark.parametrize("action", ["bad_crc", "counter15", "wrong_seq", "repeat", "wrong_len"])
def test_bad_frames_behave_alike(clib, action):
    acts = [("good", 0)] * 5 + [(action, v) for v in range(1, 40, 3)] + [("good", 0)] * 5
    events = events_for(acts, IMAGE, GOLDEN_PARAMS, IMAGE.window_start_k - 10, 0)
    assert sil.lockstep(pyisr.make_controller, c_isr.make_controller, IMAGE, GOLDEN_PARAMS, events) is None


def _refresh_crc(blob: bytes) -> bytes:
    return blob[:-4] + struct.pack("<I", zlib.crc32(blob[:-4]))


def corrupt_images():
    good = IMAGE.to_bytes()
    hdr = bytearray(good)
    yield "ok", good
    yield "short", good[:100]
    yield "truncated", good[:-8]
    yield "crc", good[:200] + bytes([good[200] ^ 1]) + good[201:]
    for name, off, val in (("magic", 0, b"HPTX"), ("version", 4, b"\x02\x00"), ("header", 6, b"\x80\x01"),
                           ("n", 8, struct.pack("<I", IMAGE.n + 1)), ("q", 58, b"\x0f"),
                           ("index", 12, struct.pack("<I", IMAGE.n)),
                           ("limits", 32, struct.pack("<ii", 5, 5))):
        b = bytearray(hdr)
        b[off:off + len(val)] = val
        yield name, _refresh_crc(bytes(b))


CORRUPT = dict(corrupt_images())


@pytest.mark.parametrize("name", list(CORRUPT))
def test_corrupt_image_same_verdict_and_state(clib, name):
    blob = CORRUPT[name]
    try:
        TableImage.from_bytes(blob)
        py_ok = True
    except ImageError:
        py_ok = False
    assert (c_isr.image_check(blob) == 0) == py_ok
    assert py_ok == (name == "ok")
    py_image = TableImage.from_bytes(blob) if py_ok else None
    events = events_for([("good", 0)] * 20 + [("operator", 3), ("good", 0)], py_image, GOLDEN_PARAMS, 100, 0)

    def c_make(image, params, ports, ring_records=None):
        return c_isr.make_controller(blob, params, ports, ring_records=ring_records)

    assert sil.lockstep(pyisr.make_controller, c_make, py_image, GOLDEN_PARAMS, events) is None


# -- the sanitizer build ---------------------------------------------------------------------

def _runtime(name: str) -> str:
    return subprocess.run(["gcc", f"-print-file-name={name}"], capture_output=True, text=True, check=True).stdout.strip()


@pytest.mark.skipif(ASAN_CHILD, reason="this is the sanitizer child run")
def test_sanitizer_build_runs_the_sequences(clib):
    c_isr.build("asan")
    # make and gcc are not run under the preloaded sanitizer runtime (slow): the
    # child uses the library built here
    env = dict(os.environ, FW_C_VARIANT="asan", FW_C_EXAMPLES="25", FW_C_NO_BUILD="1",
               LD_PRELOAD=f"{_runtime('libasan.so')} {_runtime('libubsan.so')}",
               ASAN_OPTIONS="detect_leaks=0:abort_on_error=1", UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", __file__,
                        "-k", "generated or bad or corrupt or golden_scenario or reach or asan_loaded"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert " passed" in r.stdout and "asan_loaded" not in r.stdout.split("passed")[-1]


@pytest.mark.skipif(not ASAN_CHILD, reason="runs in the sanitizer child only")
def test_asan_loaded(clib):
    assert clib.path == c_isr.LIBS["asan"]
