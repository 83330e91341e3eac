"""core/schema.py's sources: ``overlay`` (a file's bytes from memory) and the parse memo of ``read_marked``."""

from __future__ import annotations

import pytest

from core.config import DEFAULT_MACHINE, load_machine
from core.schema import ConfigError, overlay, read_marked


def test_an_overlaid_file_loads_like_the_file_on_disk(tmp_path):
    fake = tmp_path / "press.yaml"          # not on disk
    with overlay(fake, DEFAULT_MACHINE.read_bytes()) as f:
        assert f == fake and not fake.exists()
        got = load_machine(f)
    assert got == load_machine(DEFAULT_MACHINE)
    with pytest.raises(ConfigError, match="file not found"):
        load_machine(fake)                  # the overlay ends with the block


@pytest.mark.parametrize("raw, shown", [
    (b"a: 1\n\xff\n", "not UTF-8 text: byte 0xff at offset 5"),
    (b"a: [1\n", "not valid YAML"),
])
def test_an_overlaid_file_fails_like_the_file_on_disk(tmp_path, raw, shown):
    disk = tmp_path / "bad.yaml"
    disk.write_bytes(raw)
    with pytest.raises(ConfigError) as on_disk:
        read_marked(disk)
    with overlay(tmp_path / "bad.yaml.mem", raw) as f, pytest.raises(ConfigError) as in_memory:
        read_marked(f)
    assert shown in str(on_disk.value)
    assert str(in_memory.value) == str(on_disk.value).replace(str(disk), str(f))


def test_a_text_parsed_again_is_a_fresh_copy_and_a_changed_file_is_read_again(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("a:\n  b: [1, 2]\nc: 3\n")
    one = read_marked(f)
    one.data["a"]["b"].append(99)           # a caller changing what it got
    two = read_marked(f)
    assert two.data == {"a": {"b": [1, 2]}, "c": 3}
    assert two.line_of("c") == 3 and two.line_of("a.b") == 2
    f.write_text("a:\n  b: [1, 2]\nc: 4\n")
    assert read_marked(f).data["c"] == 4
