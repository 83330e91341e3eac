"""A seeded random frame feed into the firmware node, in process: counts enabled commands outside the soft limits.

The feed (one frame per 300 µs of the node's injected clock, seed printed):

* half the frames are valid SensorFrames (E2E sealed): the crank count
  advancing by 1 (3 % of them after a frame lost on the way: sealed, the
  alive counter moved, not delivered; 0.2 % a glitch of 50 counts, in
  sequence: implausible, and so is every later frame until an EncoderFault
  frame resets the reference), the linear count on the plan
  with a small offset (5 % a jump of -5000, +400 or +100000 counts,
  0.5 % EncoderFault);
* the other half are random: an identifier (half of them one of the DBC
  or a few unknown ones, half any 11-bit one), a DLC 0..8 and random bytes; for an E2E-protected message with its DBC
  length, half of them resealed with a valid CRC and the next alive
  counter (so they pass the E2E check and reach the decoders);
* the background an alive amplifier and an operator send (--position-every
  0: no honest ServoPosition, only the random ones, as in the first feed): an
  AmplifierHeartbeat (Operational) every 100 ms, every 10 ms a ServoPosition
  of a servo standing where it was last commanded (sealed when the DBC
  protects it) and a ServoStatus of a healthy amplifier (no Fault, no
  QuickStopActive, Enabled as last commanded: the random ones bring the
  alarms, which block arming until a healthy one), and every 30 ms valid OperatorCommands: one time in ten
  Reset, Arm, Start in a row, else one drawn from Reset, Arm, Start, Stop, so that arming, RUNNING and the FAULT retract are
  reachable at all (the random frames latch faults in INIT that block
  arming until a Reset).

Every ServoCommand the node sends is decoded; the figure is the number with
Enable = 1 whose TargetPosition lies outside the synthetic image's soft
limits (and how many of them also have QuickStop = 0), beside the number of
enabled commands and the states the controller went through.  Only the
node's public frame interface (``handle``, ``timers``) and the DBC are used,
so the same script measures a tree without the ServoPosition checks.

    python -m benchmarks.random_feed --seed 1 --frames 100000 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import random
import sys

import can

from bus import e2e
from bus.codec import Codec
from bus.dbc import e2e_data_id, load_database
from bus.inproc import CaptureBus
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.supervisor import STATE_NAMES
from firmware.synthetic import synthetic_image

PERIOD_US = 300
HEARTBEAT_EVERY = 333        # frames: 100 ms
POSITION_EVERY = 33          # frames: 10 ms
OPERATOR_EVERY = 100         # frames: 30 ms
OPERATOR_SEQUENCE = 0.1      # of them Reset, Arm, Start in a row
#: OperatorCommand Command values (DBC): Start 1, Stop 2, FaultReset 3, Arm 5
OPERATOR_CHOICES = (3, 3, 5, 5, 5, 1, 1, 2)
UNKNOWN_IDS = (0x000, 0x283, 0x7FF)




def feed(seed: int, frames: int, position_every: int = POSITION_EVERY) -> dict:
    """Run the feed; returns the counts (module docstring).  position_every:
    frames between the honest ServoPositions (0: none, only random ones)."""
    rnd = random.Random(seed)
    db = load_database()
    codec = Codec(db)
    image = synthetic_image()
    smin, smax = image.slider_min_cu, image.slider_max_cu
    sensor, command = codec.packer("SensorFrame"), codec.packer("ServoCommand")
    operator = codec.packer("OperatorCommand")
    position = codec.packer("ServoPosition")
    status = codec.packer("ServoStatus")
    en, qs, tgt = command.index["Enable"], command.index["QuickStop"], command.index["TargetPosition"]
    ids = sorted(m.frame_id for m in db.messages) + list(UNKNOWN_IDS)
    length = {m.frame_id: m.length for m in db.messages}
    prot = {m.frame_id: e2e.protector_for(db, m.name) for m in db.messages if e2e_data_id(m) is not None}
    pos_prot = prot.get(position.frame_id)
    st_prot = prot.get(status.frame_id)
    last_enable = 0
    clock = [0]
    bus = CaptureBus()
    node = FirmwareNode(bus, image, load_params(), db, lockstep=False, measure=False, clock_us=lambda: clock[0])
    counts = {"frames": 0, "sensor": 0, "random": 0, "resealed": 0, "commands": 0, "enabled": 0,
              "enabled_outside": 0, "enabled_outside_no_quickstop": 0, "target_min": None, "target_max": None,
              "arms": 0, "faults_entered": 0}
    states = set()
    prev_state = node.sup.state
    seen = 0
    k = 2000
    last_target = image.uc[k]

    def deliver(fid: int, data: bytes) -> None:
        node.handle(can.Message(arbitration_id=fid, is_extended_id=False, dlc=len(data), data=data), clock[0])
        node.timers(clock[0])

    for i in range(frames):
        clock[0] += PERIOD_US
        if i % HEARTBEAT_EVERY == 0:
            deliver(0x702, bytes([5]))
        if position_every and i % position_every == 0:
            raw = position.pack(*([0, 0] if pos_prot else []), last_target, 0)
            deliver(position.frame_id, pos_prot.seal(raw) if pos_prot else raw)
            raw = status.pack(0, 0, 1, last_enable, 0, 0, 0, 0, 0, 0)
            deliver(status.frame_id, st_prot.seal(raw) if st_prot else raw)
        if i % OPERATOR_EVERY == OPERATOR_EVERY // 2:
            # sometimes the operator's Reset, Arm, Start in a row, else one button
            for cmd in (3, 5, 1) if rnd.random() < OPERATOR_SEQUENCE else (rnd.choice(OPERATOR_CHOICES),):
                deliver(operator.frame_id, prot[operator.frame_id].seal(operator.pack(0, 0, cmd, 0)))
        if rnd.random() < 0.5:
            if rnd.random() < 0.03:        # a frame lost on the way: sealed (the counter moves), not delivered
                k = (k + 1) % image.n
                prot[sensor.frame_id].seal(sensor.pack(0, 0, 0, 0, k, 0, image.ref[k]))
            k = (k + (1 if rnd.random() >= 0.002 else 50)) % image.n    # 0.2 %: a crank-count glitch
            offset = rnd.randint(-8, 8) if rnd.random() > 0.05 else rnd.choice((-5000, 400, 100_000))
            enc_fault = 1 if rnd.random() < 0.005 else 0
            y = max(-(1 << 31), min((1 << 31) - 1, image.ref[k] + offset))
            deliver(sensor.frame_id, prot[sensor.frame_id].seal(sensor.pack(0, 0, 0, enc_fault, k, 0, y)))
            counts["sensor"] += 1
        else:
            fid = rnd.choice(ids) if rnd.random() < 0.5 else rnd.randrange(0x800)
            dlc = rnd.randint(0, 8)
            data = rnd.randbytes(dlc)
            if fid in prot and dlc == length.get(fid) and rnd.random() < 0.5:
                data = prot[fid].seal(data)
                counts["resealed"] += 1
            deliver(fid, data)
            counts["random"] += 1
        counts["frames"] += 1
        st = node.sup.state
        if st != prev_state:
            counts["arms"] += STATE_NAMES[st] == "ARMED" and STATE_NAMES[prev_state] in ("INIT", "FAULT")
            counts["faults_entered"] += STATE_NAMES[st] == "FAULT"
            prev_state = st
        states.add(st)
        for fid, data in bus.sent[seen:]:
            if fid != command.frame_id or len(data) != 8:
                continue
            c = command.unpack(data)
            counts["commands"] += 1
            last_enable = c[en]
            if not c[en]:
                continue
            counts["enabled"] += 1
            last_target = c[tgt]
            t = c[tgt]
            counts["target_min"] = t if counts["target_min"] is None else min(counts["target_min"], t)
            counts["target_max"] = t if counts["target_max"] is None else max(counts["target_max"], t)
            if not smin <= t <= smax:
                counts["enabled_outside"] += 1
                if not c[qs]:
                    counts["enabled_outside_no_quickstop"] += 1
        seen = len(bus.sent)
        if len(bus.sent) > 4096:
            del bus.sent[:]
            seen = 0
    summ = node.summary()
    counts.update(seed=seed, soft_limits=[smin, smax], states=sorted(STATE_NAMES[s] for s in states),
                  faults_latched=dict(summ.faults.get("latch_counts", {})),
                  servo_position_protected=pos_prot is not None,
                  arm_refused=dict(getattr(summ, "arm_refused", {})))
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.random_feed", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, action="append", help="feed seed (repeatable; default 1 and 3)")
    ap.add_argument("--frames", type=int, default=100_000, help="frames per seed (default 100000)")
    ap.add_argument("--position-every", type=int, default=POSITION_EVERY,
                    help=f"frames between the honest ServoPositions, 0: none (default {POSITION_EVERY}: 10 ms)")
    ap.add_argument("--json", help="write the counts of every seed to this file")
    a = ap.parse_args(argv)
    if a.frames < 1:
        print(f"--frames: {a.frames} is not allowed (at least 1)", file=sys.stderr)
        return 2
    if a.position_every < 0:
        print(f"--position-every: {a.position_every} is not allowed (0 or more)", file=sys.stderr)
        return 2
    rows = []
    for seed in a.seed or [1, 3]:
        print(f"seed {seed}, {a.frames} frames, honest ServoPosition every {a.position_every or '-'} frames ...",
              flush=True)
        r = feed(seed, a.frames, a.position_every)
        r["position_every"] = a.position_every
        rows.append(r)
        print(f"  enabled commands {r['enabled']} of {r['commands']}; outside the soft limits "
              f"{r['soft_limits'][0]}..{r['soft_limits'][1]}: {r['enabled_outside']} "
              f"({r['enabled_outside_no_quickstop']} with QuickStop 0); targets {r['target_min']}..{r['target_max']}; "
              f"states {', '.join(r['states'])} ({r['arms']} arms, {r['faults_entered']} faults); ServoPosition E2E protected: {r['servo_position_protected']}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 1 if any(r["enabled_outside"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
