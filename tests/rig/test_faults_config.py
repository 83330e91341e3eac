"""Bad configuration (hypothesis-generated, rig/badconfig.py): every invalid
machine, profile and controller file is rejected with one message naming the
file, the key path and what is allowed; valid variants are accepted.  A
corrupted or mismatched table image is refused (the controller then stays in
INIT: tests/rig/test_faults_scenarios.py, scenarios image-*)."""

import itertools
import random

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from firmware.table_image import ImageError, TableImage
from rig.badconfig import KINDS, check_invalid, check_valid
from tests.helpers import examples

_n = itertools.count()
SETTINGS = settings(max_examples=examples(90), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@SETTINGS
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_invalid_files_are_rejected_naming_file_key_and_range(tmp_path, kind, seed):
    ok, msg = check_invalid(kind, random.Random(seed), tmp_path, f"{kind}-{next(_n)}.yaml")
    assert ok, msg


@settings(max_examples=examples(30), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_valid_variants_are_accepted(tmp_path, kind, seed):
    ok, msg = check_valid(kind, random.Random(seed), tmp_path, f"{kind}-ok-{next(_n)}.yaml")
    assert ok, msg


@pytest.fixture(scope="module")
def blob():
    from rig.bench import setup
    return setup()[1].to_bytes()


@settings(max_examples=examples(100), deadline=None)
@given(data=st.data())
def test_any_corruption_of_the_image_is_refused(blob, data):
    b = bytearray(blob)
    how = data.draw(st.sampled_from(["flip", "truncate", "extend"]))
    if how == "flip":
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] ^= 1 << data.draw(st.integers(0, 7))
    elif how == "truncate":
        b = b[:data.draw(st.integers(0, len(b) - 1))]
    else:
        b += bytes(data.draw(st.integers(1, 64)))
    with pytest.raises(ImageError):
        TableImage.from_bytes(bytes(b))


def test_inconsistent_header_is_refused_even_with_a_valid_crc(blob):
    import dataclasses
    import struct
    import zlib
    img = TableImage.from_bytes(blob)

    def resealed(b: bytearray) -> bytes:
        return bytes(b[:-4]) + struct.pack("<I", zlib.crc32(bytes(b[:-4])))

    for offset, value, what in ((4, 2, "format version"), (8, img.n - 1, "needs"), (0, 0x41414141, "bad magic")):
        b = bytearray(blob)
        struct.pack_into("<I" if offset != 4 else "<H", b, offset, value)
        with pytest.raises(ImageError, match=what):
            TableImage.from_bytes(resealed(b))
    with pytest.raises(ImageError, match="soft limits"):
        TableImage.from_bytes(dataclasses.replace(img, slider_min_cu=img.slider_max_cu).to_bytes())
