"""The C controller (firmware/c/, the contract is fw_isr.h) behind the Python Isr's interface.

``make_controller(image, params, ports, ring_records=None)`` is
firmware.isr.make_controller for the C port: the same arguments, an object
with the same attributes and methods (``on_sensor_frame``, ``safe_command``,
``on_servo_position``, ``set_mode``, ``build_shadow``/``stage``, ``sup``,
``faults``, ``pid``, ``ring``, ...), so FirmwareNode swaps implementations by
one argument (``impl="c"``).  All controller state lives in one C struct
(``struct fw_isr``, a ctypes buffer owned here); the attributes are views
onto its fields, found by name through the library's own layout tables
(``fw_layout``), never a copied layout.

What crosses into C, and why this way:

* the table image as its raw bytes (``TableImage.to_bytes()``, or the file's
  bytes): the C side verifies it itself (CRC-32, magic, version, size, Q
  formats, index offset, soft limits: ``fw_image_check``), as firmware
  verifying its flash would, and reads r, u_c and g in place;
* the controller parameters as a plain ``struct fw_params`` filled from the
  same ``ControllerParams`` the Python firmware uses (C cannot read YAML; the
  conversion to integers is config.py's, done once);
* the E2E data ids and max alive-counter jump from the ``Ports`` built from
  the DBC (bus.e2e), the frame lengths from the code cantools generates
  from the same DBC at build time.

The library is built on first use by ``make -C firmware/c`` (``host`` or the
sanitizer build ``asan``, selected by ``FW_C_VARIANT`` or ``variant=``)
into build/c/.  ``snapshot(isr)`` lists every state field of either
implementation under one naming, for the bit-exact comparisons.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import threading
from pathlib import Path

from . import faults as F
from . import telemetry as T
from .params import MODES, ControllerParams

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "firmware" / "c"
#: the controller's C sources: this repository's port, or a firmware
#: engineer's own implementation of fw_isr.h (``FW_C_IMPL=DIR``, every *.c
#: in DIR; the runner and the board files stay firmware/c's), built apart
IMPL = Path(os.environ.get("FW_C_IMPL") or SRC).resolve()
BUILD = ROOT / "build" / ("c" if IMPL == SRC else "c-impl/" + "_".join(IMPL.parts[1:]))
LIBS = {"host": BUILD / "host" / "libfw.so", "asan": BUILD / "asan" / "libfw.so"}
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
MODE_PIECEWISE = MODES["piecewise"]

_lock = threading.Lock()
_loaded: dict[str, "Lib"] = {}


class BuildError(RuntimeError):
    pass


class ImplError(BuildError):
    """FW_C_IMPL names no directory of C sources (bad input, not a failed build)."""


def build(variant: str = "host") -> Path:
    """Build the library variant (make is incremental) and return its path."""
    if variant not in LIBS:
        raise ValueError(f"unknown C build variant {variant!r} (allowed: {', '.join(LIBS)})")
    make(variant)
    return LIBS[variant]


def make(target: str) -> None:
    """``make -C firmware/c TARGET`` for IMPL into BUILD (incremental)."""
    if not IMPL.is_dir() or not any(IMPL.glob("*.c")):
        raise ImplError(f"FW_C_IMPL={IMPL}: not a directory with C sources (allowed: a directory of *.c "
                         "implementing firmware/c/fw_isr.h)")
    py = os.environ.get("FW_C_PYTHON", sys.executable)
    r = subprocess.run(["make", "-s", "-C", str(SRC), target, f"PYTHON={py}", f"BUILD={BUILD}", f"IMPL={IMPL}"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise BuildError(f"make -C {SRC} {target} IMPL={IMPL} failed:\n{r.stdout}{r.stderr}")


class _Field(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char_p), ("offset", ctypes.c_int32), ("size", ctypes.c_int32)]


class Lib:
    """The loaded library: functions with their C types, and the layouts."""

    def __init__(self, path: Path) -> None:
        self.path = path
        d = ctypes.CDLL(str(path))
        self.dll = d
        i32, u8p, vp = ctypes.c_int32, ctypes.c_char_p, ctypes.c_void_p
        sig = {
            "fw_layout": ([ctypes.c_char_p], ctypes.POINTER(_Field)),
            "fw_sizeof": ([ctypes.c_char_p], i32),
            "fw_api_version": ([], i32),
            "fw_image_check": ([u8p, i32], i32),
            "fw_init": ([vp, vp, i32, vp, vp, i32], i32),
            "fw_on_sensor_frame": ([vp, u8p, i32, i32], vp),
            "fw_safe_command": ([vp, i32, i32], vp),
            "fw_command": ([vp, i32, i32, i32, i32, i32], i32),
            "fw_on_servo_position": ([vp, i32, i32], i32),
            "fw_set_mode": ([vp, i32], None),
            "fw_stage": ([vp, vp], i32),
            "fw_retract_step": ([vp, i32, i32], i32),
            "fw_sup_latch": ([vp, i32, i32, i32], None),
            "fw_sup_can_arm": ([vp, i32], i32),
            "fw_sup_arm_blocker": ([vp, i32], i32),
            "fw_sup_on_servo_position": ([vp, i32], None),
            "fw_sup_withdraw_servo_position": ([vp], None),
            "fw_sup_on_servo_heartbeat": ([vp, i32, i32], None),
            "fw_sup_on_servo_status": ([vp, i32, i32, i32, i32, i32, i32], None),
            "fw_sup_on_operator": ([vp, i32, i32, i32], i32),
            "fw_sup_go_running": ([vp], None),
            "fw_sup_sensor_timeout_us": ([vp], i32),
            "fw_sup_poll": ([vp, i32], None),
            "fw_pid_init": ([vp, i32, i32, i32], None),
            "fw_pid_start": ([vp, i32], None),
            "fw_pid_fade": ([vp], i32),
            "fw_pid_step": ([vp, i32, i32, i32, i32, i32, i32], i32),
            "fw_e2e_rx_init": ([vp, i32, i32, i32], None),
            "fw_e2e_check": ([vp, u8p, i32], i32),
            "fw_e2e_tx_init": ([vp, i32, i32], None),
            "fw_e2e_protect": ([vp, vp, i32], i32),
            "fw_e2e_crc": ([i32, u8p, i32], ctypes.c_uint8),
            "fw_vec_fixed": ([i32, ctypes.c_int64, ctypes.c_int64, i32], ctypes.c_int64),
        }
        for name, (args, res) in sig.items():
            fn = getattr(d, name)
            fn.argtypes = args
            fn.restype = res
            setattr(self, name[3:], fn)
        self.layouts: dict[str, dict[str, tuple[int, int]]] = {}
        self.sizes: dict[str, int] = {}
        for which in ("gains", "params", "faults", "sup", "pid", "rx", "txp", "ring", "isr", "bank"):
            self.sizes[which] = self.sizeof(which.encode())
            tab = self.layout(which.encode())
            rows = {}
            if tab:
                j = 0
                while tab[j].name is not None:
                    rows[tab[j].name.decode()] = (tab[j].offset, tab[j].size)
                    j += 1
            self.layouts[which] = rows

    def off(self, which: str, field: str) -> int:
        return self.layouts[which][field][0]


def lib(variant: str | None = None) -> Lib:
    """The library (built and loaded once per process and variant)."""
    variant = variant or os.environ.get("FW_C_VARIANT", "host")
    with _lock:
        if variant not in _loaded:
            path = LIBS[variant]
            if os.environ.get("FW_C_NO_BUILD") != "1" or not path.exists():
                path = build(variant)
            _loaded[variant] = Lib(path)
        return _loaded[variant]


# -- views onto C structs ------------------------------------------------------

class _View:
    """Attribute access to the int32 fields of a C struct at ``_base``."""

    _struct = ""
    _bools: frozenset = frozenset()

    def __init__(self, L: Lib, base: int) -> None:
        object.__setattr__(self, "_L", L)
        object.__setattr__(self, "_base", base)

    def _addr(self, name: str) -> int:
        return self._base + self._L.off(self._struct, name)


def _scalar(struct: str, name: str, *, unsigned: bool = False, boolean: bool = False, none_if: int | None = None,
            wide: bool = False):
    ct = ctypes.c_int64 if wide else (ctypes.c_uint32 if unsigned else ctypes.c_int32)

    def get(self):
        v = ct.from_address(self._base + self._L.off(struct, name)).value
        if boolean:
            return bool(v)
        if none_if is not None and v == none_if:
            return None
        return v

    def set_(self, v):
        if v is None and none_if is not None:
            v = none_if
        ct.from_address(self._base + self._L.off(struct, name)).value = int(v)

    return property(get, set_)


def _array(struct: str, name: str):
    def get(self):
        off, size = self._L.layouts[struct][name]
        return list((ctypes.c_int32 * (size // 4)).from_address(self._base + off))

    return property(get)


SUP_BOOLS = ("image_ok", "auto_pending", "start_pending", "hb_seen", "servo_ready", "servo_alarm",
             "servo_enabled_seen",
             "sensor_seen", "pos_seen")
SUP_INTS = ("state", "mode_request", "hb_last_us", "hb_nmt", "hb_timeout_us", "pos_last_us", "pos_max_age_us",
            "servo_fault_code",
            "timeout_pulses", "timeout_max_us", "sensor_last_us", "period_us", "last_k", "rejected", "transitions")
PID_INTS = ("u_limit", "du_limit", "fade_limit", "e1", "de1", "u", "p", "i", "d", "du", "flags")
ISR_BOOLS = ("image_ok", "have_prev", "up_valid", "loop_was_on", "ferr_on", "servo_actual_valid",
             "pos_candidate_valid", "follow")
ISR_INTS = ("n", "smin", "smax", "rate", "shift", "jump", "ferr_limit", "ferr_time_us", "stop_decel", "stop_ceil",
            "stop_margin", "e2e_max", "armed_hold",
            "quick_stop", "retract", "retract_cu", "mode", "seq", "k_prev", "y_prev", "ky_prev", "up_prev",
            "ext_sat", "ferr_t0", "servo_actual", "last_e", "last_arrival", "cmd_enabled", "pos_window", "pos_still",
            "pos_candidate", "bleed", "filt", "off", "param_swaps", "resync_k", "resync_y", "resync_n",
            "crank_resyncs", "catch_accel", "catch_speed", "catch_off", "catch_v")
ISR_INT64S = ("cf1", "cf2")
ISR_UINTS = ("e2e_mask", "e2e_hist")


class CFaults(_View):
    """FaultRegistry view (flags, first_k, first_us, count)."""

    _struct = "faults"
    flags = _scalar("faults", "flags", unsigned=True)
    first_k = _array("faults", "first_k")
    first_us = _array("faults", "first_us")
    count = _array("faults", "count")

    def active(self, bit: int) -> bool:
        return bool(self.flags & (1 << bit))

    def names(self) -> list[str]:
        return F.decode(self.flags)

    def snapshot(self) -> dict:
        return F.FaultRegistry.snapshot(self)


class CSup(_View):
    """Supervisor view: the same attributes and methods, run in C."""

    _struct = "sup"
    arm_refused = _array("sup", "arm_refused")

    def __init__(self, L: Lib, base: int, isr_base: int, faults: CFaults) -> None:
        super().__init__(L, base)
        object.__setattr__(self, "_isr", isr_base)
        object.__setattr__(self, "faults", faults)

    def latch(self, bit: int, k: int, now_us: int) -> None:
        self._L.sup_latch(self._isr, bit, k, now_us)

    def can_arm(self, now_us: int) -> bool:
        return bool(self._L.sup_can_arm(self._isr, now_us))

    def arm_blocker(self, now_us: int) -> int:
        return self._L.sup_arm_blocker(self._isr, now_us)

    def on_servo_position(self, now_us: int) -> None:
        self._L.sup_on_servo_position(self._isr, now_us)

    def withdraw_servo_position(self) -> None:
        self._L.sup_withdraw_servo_position(self._isr)

    def on_servo_heartbeat(self, nmt: int, now_us: int) -> None:
        self._L.sup_on_servo_heartbeat(self._isr, nmt, now_us)

    def on_servo_status(self, ready: int, fault: int, fault_code: int, now_us: int, enabled: int = 1,
                        quick_stop: int = 0) -> None:
        self._L.sup_on_servo_status(self._isr, ready, fault, fault_code, now_us, enabled, quick_stop)

    def on_operator(self, cmd: int, mode: int, now_us: int) -> bool:
        return bool(self._L.sup_on_operator(self._isr, cmd, mode, now_us))

    def go_running(self) -> None:
        self._L.sup_go_running(self._isr)

    def sensor_timeout_us(self) -> int:
        return self._L.sup_sensor_timeout_us(self._isr)

    def poll(self, now_us: int) -> None:
        self._L.sup_poll(self._isr, now_us)


for _n in SUP_BOOLS:
    setattr(CSup, _n, _scalar("sup", _n, boolean=True))
for _n in SUP_INTS:
    setattr(CSup, _n, _scalar("sup", _n))


class CPid(_View):
    _struct = "pid"


for _n in PID_INTS:
    setattr(CPid, _n, _scalar("pid", _n))


class CChecker(_View):
    """LeanChecker view; ``check`` runs the C check (counts as the ISR's)."""

    _struct = "rx"
    data_id = _scalar("rx", "data_id")
    length = _scalar("rx", "length")
    max_delta = _scalar("rx", "max_delta")
    last = _scalar("rx", "last", none_if=-1)
    no_new = _scalar("rx", "no_new")
    lost = _scalar("rx", "lost")
    counts = _array("rx", "counts")

    def check(self, frame) -> int:
        if frame is None:
            return self._L.e2e_check(self._base, None, 0)
        b = bytes(frame)
        return self._L.e2e_check(self._base, b, len(b))


class CRing(T.Ring):
    """telemetry.Ring whose head and written counters are the C ring's."""

    def __init__(self, L: Lib, isr_base: int, capacity: int) -> None:
        self._L = L
        self._rb = isr_base + L.off("isr", "ring")
        self.capacity = capacity
        self.buf = bytearray(capacity * T.SIZE)
        self._cbuf = (ctypes.c_char * len(self.buf)).from_buffer(self.buf)
        self.drained_mark = 0
        self.total = 0
        self.dropped = 0

    def _f(self, name: str):
        return ctypes.c_int32.from_address(self._rb + self._L.off("ring", name))

    head = property(lambda self: self._f("head").value, lambda self, v: setattr(self._f("head"), "value", v))
    written = property(lambda self: self._f("written").value,
                       lambda self, v: setattr(self._f("written"), "value", v))


class CShadow:
    """What ``build_shadow`` returns: the parameters to stage (the C side
    builds the bank in ``stage``, still outside the interrupt)."""

    __slots__ = ("params",)

    def __init__(self, params: ControllerParams) -> None:
        self.params = params


def params_struct(L: Lib, params: ControllerParams, sensor_id: int, command_id: int) -> ctypes.Array:
    """struct fw_params from ControllerParams (plain copy of its ints)."""
    buf = ctypes.create_string_buffer(L.sizes["params"])
    base = ctypes.addressof(buf)
    lay = L.layouts["params"]
    g_lay = L.layouts["gains"]
    gsize = L.sizes["gains"]

    def put(off: int, v: int) -> None:
        v = int(v)
        if not INT32_MIN <= v <= INT32_MAX:
            raise ValueError(f"parameter value {v} does not fit int32")
        ctypes.c_int32.from_address(base + off).value = v

    def put_gains(off: int, g) -> None:
        for f in ("from_count", "kp", "ki", "kd", "eps"):
            put(off + g_lay[f][0], getattr(g, f))

    segs = params.segments
    if len(segs) > lay["segments"][1] // gsize:
        raise ValueError(f"{len(segs)} gain segments; the C controller holds {lay['segments'][1] // gsize}")
    vals = {
        "mode": params.mode, "auto_start": params.auto_start, "armed_hold": params.armed_hold,
        "safe_quick_stop": params.safe_quick_stop, "safe_retract": params.safe_retract,
        "output_shift": params.output_shift, "pid_always": params.pid_always, "n_segments": len(segs),
        "u_limit": params.u_limit, "du_limit": params.du_limit, "slider_rate_cu": params.slider_rate_cu,
        "timeout_pulses": params.timeout_pulses, "timeout_max_us": params.timeout_max_us,
        "e2e_window": params.e2e_window, "e2e_max_errors": params.e2e_max_errors,
        "e2e_max_delta": params.e2e_max_delta, "jump_counts": params.jump_counts, "ferr_limit": params.ferr_limit,
        "ferr_time_us": params.ferr_time_us, "servo_hb_timeout_us": params.servo_hb_timeout_us,
        "servo_pos_window_cu": params.servo_pos_window_cu, "servo_pos_max_age_us": params.servo_pos_max_age_us,
        "servo_pos_still_cu": params.servo_pos_still_cu,
        "engage_bleed": params.engage_bleed, "fade_limit": params.fade_limit, "corr_filter": params.corr_filter,
        "ff_lead": params.ff_lead, "stop_decel": params.stop_decel, "stop_margin_cu": params.stop_margin_cu,
        "catch_accel": params.catch_accel, "catch_speed": params.catch_speed,
        "sensor_data_id": sensor_id, "command_data_id": command_id,
    }
    missing = set(lay) - set(vals) - {"fixed", "segments"}
    if missing:
        raise ValueError(f"struct fw_params fields without a value: {sorted(missing)}")
    for k, v in vals.items():
        put(lay[k][0], v)
    put_gains(lay["fixed"][0], params.fixed)
    for j, s in enumerate(segs):
        put_gains(lay["segments"][0] + j * gsize, s)
    return buf


class CIsr:
    """The C controller with firmware.isr.Isr's interface (see the module
    docstring).  Attribute reads and writes go to the C struct."""

    INT64_CONSTANTS = ()

    def __init__(self, image, params: ControllerParams, ports, *, ring_records: int | None = None,
                 variant: str | None = None) -> None:
        L = lib(variant)
        object.__setattr__(self, "_L", L)
        chk = ports.check.__self__
        prot = ports.protect.__self__
        self.ports = ports
        self.unpack, self.pack, self.protect = ports.unpack, ports.pack, ports.protect
        self.ok, self.some_lost = ports.ok, ports.some_lost
        self._sensor_id, self._command_id = chk.data_id, prot.data_id
        if image is None:
            blob = b""
        elif isinstance(image, (bytes, bytearray, memoryview)):
            blob = bytes(image)
        else:
            blob = image.to_bytes()
        self._image = ctypes.create_string_buffer(blob, max(1, len(blob)))
        self._mem = ctypes.create_string_buffer(L.sizes["isr"])
        base = ctypes.addressof(self._mem)
        self._base = base
        cap = ring_records or params.ring_records
        self.ring = CRing(L, base, cap)
        self._params = [params, None]
        self._shadow = None
        p = params_struct(L, params, self._sensor_id, self._command_id)
        res = L.init(base, self._image if blob else None, len(blob), p, ctypes.addressof(self.ring._cbuf), cap)
        if res < 0:
            raise ValueError("the C controller cannot hold these parameters")
        self.image_result = res
        self.faults = CFaults(L, base + L.off("isr", "faults"))
        self.sup = CSup(L, base + L.off("isr", "sup"), base, self.faults)
        self.pid = CPid(L, base + L.off("isr", "pid"))
        self.checker = CChecker(L, base + L.off("isr", "rx"))
        self.check = self.checker.check
        self._tx = (ctypes.c_uint8 * 8).from_address(base + L.off("isr", "tx"))
        self._txp_counter = ctypes.c_int32.from_address(base + L.off("isr", "txp") + L.off("txp", "counter"))
        self.tx = bytearray(8)
        self._on = L.on_sensor_frame
        if chk.length != self.checker.length:
            raise ValueError(f"SensorFrame: {chk.length} bytes in the DBC, {self.checker.length} in the "
                             "generated C code")
        if prot.length != len(self.tx):
            raise ValueError(f"ServoCommand: {prot.length} bytes in the DBC, 8 in the generated C code")
        if chk.max_delta != self.checker.max_delta:
            raise ValueError("E2E max_delta_counter of the ports differs from the parameters'")

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)

    # the parameter sets of the two banks
    @property
    def params(self) -> ControllerParams:
        return self._params[self._bank]

    @property
    def _bank(self) -> int:
        return ctypes.c_int32.from_address(self._base + self._L.off("isr", "bank")).value

    @property
    def shadow(self):
        pend = ctypes.c_int32.from_address(self._base + self._L.off("isr", "shadow_pending")).value
        return self._shadow if pend else None

    @property
    def gains(self) -> tuple:
        """(kp, ki, kd, eps) per segment of the current mode (isr.py gains)."""
        return self.gains_of(self.mode)

    def gains_of(self, mode: int, bank: int | None = None) -> tuple:
        L = self._L
        b = self._bank if bank is None else bank
        params = self._params[b]
        nseg = len(params.segments) if mode == MODE_PIECEWISE else 1
        base = self._base + L.off("isr", "banks") + b * L.sizes["bank"]
        gs, g_lay = L.sizes["gains"], L.layouts["gains"]
        out = []
        for j in range(nseg):
            a = base + (mode * 32 + j) * gs
            out.append(tuple(ctypes.c_int32.from_address(a + g_lay[f][0]).value for f in ("kp", "ki", "kd", "eps")))
        return tuple(out)

    def window_segments(self) -> bytes:
        """Per crank count (< min(n, 16384)): 0 outside the window, else 1 +
        segment (the 4th field of isr.py's flash records)."""
        L = self._L
        n = min(self.n, 16384)
        a = self._base + L.off("isr", "banks") + self._bank * L.sizes["bank"] + 5 * 32 * L.sizes["gains"]
        return bytes((ctypes.c_uint8 * n).from_address(a))

    # -- outside the interrupt ------------------------------------------------
    def set_mode(self, mode: int) -> None:
        self._L.set_mode(self._base, mode)

    def build_shadow(self, params: ControllerParams) -> CShadow:
        return CShadow(params)

    def stage(self, shadow: CShadow) -> None:
        p = params_struct(self._L, shadow.params, self._sensor_id, self._command_id)
        if self._L.stage(self._base, p) != 0:
            raise ValueError("the C controller cannot hold these parameters")
        self._params[1 - self._bank] = shadow.params
        self._shadow = shadow

    def retract_step(self, up: int, steps: int) -> int:
        return self._L.retract_step(self._base, up, steps)

    def safe_command(self, steps: int, now_us: int):
        self._L.safe_command(self._base, steps, now_us)
        self.tx[:] = bytes(self._tx)
        return self.tx

    def command(self, enable: int, qs: int, k: int, target: int, now_us: int) -> int:
        sent = self._L.command(self._base, enable, qs, k, target, now_us)
        self.tx[:] = bytes(self._tx)
        return sent

    def on_servo_position(self, actual_cu: int, now_us: int) -> int:
        return self._L.on_servo_position(self._base, actual_cu, now_us)

    # -- the interrupt -----------------------------------------------------------
    def on_sensor_frame(self, data, now_us: int):
        """As Isr.on_sensor_frame; a payload of the wrong length raises
        ValueError after the E2E check counted it, as bus.codec's unpack does."""
        if not INT32_MIN <= now_us <= INT32_MAX:
            raise ValueError(f"now_us {now_us} is not a wrapped int32 time stamp")
        b = bytes(data)
        if self._on(self._base, b, len(b), now_us) is None:
            raise ValueError(f"SensorFrame: expected {self.checker.length} data bytes, got {len(b)}")
        self.tx[:] = bytes(self._tx)
        return self.tx


for _n in ISR_BOOLS:
    setattr(CIsr, _n, _scalar("isr", _n, boolean=True))
for _n in ISR_INTS:
    setattr(CIsr, _n, _scalar("isr", _n))
for _n in ISR_UINTS:
    setattr(CIsr, _n, _scalar("isr", _n, unsigned=True))
for _n in ISR_INT64S:
    setattr(CIsr, _n, _scalar("isr", _n, wide=True))


def make_controller(image, params: ControllerParams, ports, *, ring_records: int | None = None,
                    variant: str | None = None) -> CIsr:
    """firmware.isr.make_controller for the C controller."""
    return CIsr(image, params, ports, ring_records=ring_records, variant=variant)


def image_check(blob: bytes, variant: str | None = None) -> int:
    """fw_image_check of a blob: 0 accepted, else the failed check's code."""
    b = bytes(blob)
    return lib(variant).image_check(b, len(b))


# -- state, either implementation -----------------------------------------------

def snapshot(isr, *, tables: bool = True) -> dict:
    """Every state field of a Python Isr or a CIsr, as plain ints and lists
    under the Python names (booleans as 0/1, None as -1); ``tables`` adds
    the per-crank-count window/segment table and the gains (what a
    parameter swap changes)."""
    def iv(v):
        if v is None:
            return -1
        return int(v)

    out = {}
    for n in ISR_BOOLS + ISR_INTS + ISR_UINTS + ISR_INT64S:
        out[f"isr.{n}"] = iv(getattr(isr, n))
    sup = isr.sup
    for n in SUP_BOOLS + SUP_INTS:
        out[f"sup.{n}"] = iv(getattr(sup, n))
    out["sup.arm_refused"] = list(sup.arm_refused)
    for n in PID_INTS:
        out[f"pid.{n}"] = iv(getattr(isr.pid, n))
    f = isr.faults
    out["faults.flags"] = f.flags
    out["faults.first_k"] = list(f.first_k)
    out["faults.first_us"] = list(f.first_us)
    out["faults.count"] = list(f.count)
    chk = isr.check.__self__
    out["e2e.last"] = iv(chk.last)
    out["e2e.no_new"] = chk.no_new
    out["e2e.lost"] = chk.lost
    out["e2e.counts"] = list(chk.counts)
    c = isinstance(isr, CIsr)
    out["e2e.tx_counter"] = isr._txp_counter.value if c else isr.protect.__self__.counter
    out["shadow"] = 0 if isr.shadow is None else 1
    if tables:
        if c:
            out["tab.w"] = isr.window_segments() if isr.image_ok else b""
        else:
            out["tab.w"] = bytes(t[3] for t in isr.tab[:16384]) if isr.image_ok else b""
        out["gains"] = [tuple(g) for g in isr.gains]
    out["ring.head"] = isr.ring.head
    out["ring.written"] = isr.ring.written
    return out
