"""The exported C-port vectors (press firmware-vectors) against independent
references: exact rationals for the fixed-point ops, the positional PID
(eq. 12) in floats for the unsaturated PID cases."""

import csv
from fractions import Fraction

from firmware.vectors import export

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


def clamp(x):
    return max(INT32_MIN, min(INT32_MAX, x))


def rhaz(fr):
    a = abs(fr)
    n = int(a) + (1 if a - int(a) >= Fraction(1, 2) else 0)
    return n if fr >= 0 else -n


def wrap(x):
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x >= 1 << 31 else x


REF = {
    "sat32": lambda a, b, s: clamp(a),
    "wrap32": lambda a, b, s: wrap(a),
    "neg_sat": lambda a, b, s: clamp(-a),
    "abs_sat": lambda a, b, s: clamp(abs(a)),
    "add_sat": lambda a, b, s: clamp(a + b),
    "sub_sat": lambda a, b, s: clamp(a - b),
    "add_wrap": lambda a, b, s: wrap(a + b),
    "sub_wrap": lambda a, b, s: wrap(a - b),
    "mul_q": lambda a, b, s: clamp(rhaz(Fraction(a * b, 1 << s))),
    "corr": lambda a, b, s: clamp(rhaz(Fraction(a * b, 1 << s))),
    "shl_sat": lambda a, b, s: clamp(a << s),
    "shr_sat": lambda a, b, s: clamp(rhaz(Fraction(a, 1 << s))),
}


def test_export_matches_references(tmp_path):
    fixed, pid = export(tmp_path, seed=3, count=200)
    rows = list(csv.DictReader(open(fixed)))
    assert len(rows) > 2000 and {r["op"] for r in rows} == set(REF)
    for r in rows:
        a, b, s, want = int(r["a"]), int(r["b"]), int(r["s"]), int(r["expected"])
        assert REF[r["op"]](a, b, s) == want, r
        assert INT32_MIN <= want <= INT32_MAX

    steps = list(csv.DictReader(open(pid)))
    by_case = {}
    for r in steps:
        by_case.setdefault(r["case"], []).append({k: (v if k == "case" else int(v)) for k, v in r.items()})
    assert set(by_case) == {"paper_seg0", "paper_seg1", "saturating", "separation", "edges"}
    # unsaturated paper cases: u(k) = Kp (e(k)-e0) + Ki sum_{|e|<=eps} e + Kd (e(k)-e(k-1))
    for name in ("paper_seg0", "paper_seg1"):
        seq = by_case[name]
        kp, ki, kd = (seq[0][x] / 65536 for x in ("kp", "ki", "kd"))
        e0, prev, acc = seq[0]["e"], seq[0]["e"], 0.0
        for r in seq:
            if r["flags"] & 0b11100:           # rate/output limits bind: stop comparing
                break
            e = r["e"]
            acc += e if abs(e) <= r["eps"] else 0
            assert r["u"] == round((kp * (e - e0) + ki * acc + kd * (e - prev)) * 65536), r
            prev = e
    assert all(INT32_MIN <= r[x] <= INT32_MAX for rs in by_case.values() for r in rs
               for x in ("p", "i", "d", "du", "u"))


def test_export_is_deterministic(tmp_path):
    a = [p.read_bytes() for p in export(tmp_path / "a", seed=9, count=50)]
    b = [p.read_bytes() for p in export(tmp_path / "b", seed=9, count=50)]
    assert a == b


def test_press_commands(tmp_path, capsys):
    from rig.cli import main
    assert main(["firmware-vectors", "--out", str(tmp_path), "--count", "20"]) == 0
    assert (tmp_path / "fixed_ops.csv").is_file() and (tmp_path / "pid_steps.csv").is_file()
    assert main(["firmware-golden"]) == 0
    assert "matches" in capsys.readouterr().out
