"""benchmarks/random_feed.py: the seeded random frame feed into the firmware node (a short one)."""

from benchmarks.random_feed import feed, main


def test_short_feed_reaches_every_state_and_sends_nothing_outside():
    r = feed(1, 15000)
    assert r["frames"] == 15000 and r["resealed"] > 0 and r["random"] > 5000
    assert r["arms"] > 10 and {"INIT", "ARMED", "FAULT"} <= set(r["states"])
    assert r["enabled"] > 3000
    assert r["enabled_outside"] == 0
    lo, hi = r["soft_limits"]
    assert lo <= r["target_min"] <= r["target_max"] <= hi
    assert r["servo_position_protected"]


def test_without_honest_positions_the_random_ones_never_arm_it():
    """Only random ServoPositions: one inside the soft limits is rare, two
    agreeing in a row (a disabled servo's confirmation) rarer still."""
    r = feed(3, 6000, position_every=0)
    assert r["arms"] == 0 and r["enabled"] == 0 and r["enabled_outside"] == 0
    assert r["arm_refused"]["servo_position"] > 0


def test_bad_arguments_exit_2(capsys):
    assert main(["--frames", "0"]) == 2
    assert "--frames: 0" in capsys.readouterr().err
    assert main(["--position-every", "-1", "--frames", "1"]) == 2
