"""Bad configuration files and bad table images: refused at load, the controller never enables."""

from __future__ import annotations

from typing import Callable
import dataclasses

from ..bench import BenchSpec, run_bench
from .common import Result, START_K
from ..badconfig import run_campaign



def bad_configuration(seed: int) -> Result:
    rep = run_campaign(seed=seed, per_file=30)
    checks = {"invalid_rejected_with_file_key_range": rep["invalid_ok"] == rep["invalid"],
              "valid_accepted": rep["valid_ok"] == rep["valid"]}
    return Result(name="bad configuration files", injected=f"{rep['invalid']} invalid machine/profile/controller "
                  f"files (generated), {rep['valid']} valid variants", mode="-", outcome="rejected at load",
                  invariant=None, checks=checks, details=rep,
                  notes=f"{rep['invalid_ok']}/{rep['invalid']} rejected naming file, key and allowed range; "
                        f"{rep['valid_ok']}/{rep['valid']} valid accepted; e.g. {rep['example']}")


def bad_image(kind: str) -> Callable[[int], Result]:
    """The controller's flash corrupted (a flipped byte) or planned for
    another machine (the index offset of a different encoder mounting, CRC
    valid): refused, the controller stays in INIT and never enables."""
    def edit(img) -> bytes:
        if kind == "corrupted":
            blob = bytearray(img.to_bytes())
            blob[len(blob) // 3] ^= 0x10
            return bytes(blob)
        return dataclasses.replace(img, index_offset_pulses=(img.index_offset_pulses + 500) % img.n).to_bytes()

    def fn(seed: int) -> Result:
        o = run_bench(BenchSpec(name=f"image-{kind}", start_k=START_K, seed=seed, pulses=1000, image_edit=edit,
                                settle_pulses=None))
        never_enabled = bool(len(o.trace["amp_mode"]) and (o.trace["amp_mode"] == 0).all())
        checks = {"refused": "bad_image" in o.faults and o.state == "INIT", "never_enabled": never_enabled,
                  "invariant": o.ok}
        return Result(name=f"{kind} table image", injected="one byte flipped" if kind == "corrupted" else
                      "image of another machine (index offset +500, CRC valid)", mode="lockstep",
                      outcome="refused: stays INIT (bad_image), amplifier never enabled" if checks["refused"] else
                      f"accepted ({o.state})", invariant=o.ok, checks=checks,
                      notes=str(o.firmware.faults.get("active")), details={"state": o.state})
    return fn
