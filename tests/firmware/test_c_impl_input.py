"""FW_C_IMPL that names no directory of C sources is bad input: refused
before make runs, by name, with what is allowed (press firmware exits 2)."""

from __future__ import annotations

import argparse

import pytest

from firmware import c_isr, cli


@pytest.mark.parametrize("what", ["missing", "empty"])
def test_bad_impl_directory_refused_before_make(tmp_path, monkeypatch, what):
    d = tmp_path / what
    if what == "empty":
        d.mkdir()
        (d / "notes.txt").write_text("no C here")
    monkeypatch.setattr(c_isr, "IMPL", d)
    with pytest.raises(c_isr.ImplError, match=f"FW_C_IMPL={d}: not a directory with C sources"):
        c_isr.make("host")


def test_press_firmware_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(c_isr, "IMPL", tmp_path / "nowhere")
    monkeypatch.setattr(c_isr, "_loaded", {})
    image = tmp_path / "any.img"              # exists (a fresh clone has no planned image)
    image.write_bytes(bytes(64))
    ap = argparse.ArgumentParser()
    cli.register(ap.add_subparsers())
    args = ap.parse_args(["firmware", "--impl", "c", "--lockstep", "-i", "virtual", "-c", "t",
                          "--image", str(image), "--out", str(tmp_path / "fw")])
    assert args.func(args) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--impl c: FW_C_IMPL=" in last and "allowed" in last
    assert not (tmp_path / "fw").exists()          # nothing started
