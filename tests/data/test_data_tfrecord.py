"""TFRecord framing and CRC-32C: known vectors, round trips, corruption always detected."""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stopnet.data.tfrecord import crc32c, encode_record, masked_crc32c, read_records
from stopnet.errors import DataFormatError


def _reference_crc32c(data: bytes) -> int:
    """Bit-at-a-time CRC-32C, independent of the module's tables."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


@pytest.mark.parametrize(
    "data, expected",
    [
        (b"", 0x00000000),
        (b"123456789", 0xE3069283),
        (bytes(32), 0x8A9136AA),  # RFC 3720 B.4 test vectors
        (b"\xff" * 32, 0x62A8AB43),
        (bytes(range(32)), 0x46DD794E),
        (bytes(range(31, -1, -1)), 0x113FDB5C),
    ],
)
def test_crc32c_known_vectors(data, expected):
    assert crc32c(data) == expected


@settings(max_examples=30, deadline=None)
@given(st.binary(min_size=0, max_size=3000))
def test_crc32c_matches_bitwise_reference(data):
    assert crc32c(data) == _reference_crc32c(data)


def test_crc32c_is_google_crc32c(monkeypatch):
    # The CRC is the google-crc32c package's (C, hardware-accelerated), not a hand-written one.
    import google_crc32c

    calls = []
    real = google_crc32c.value
    monkeypatch.setattr(google_crc32c, "value", lambda data: calls.append(len(data)) or real(data))
    assert crc32c(b"123456789") == 0xE3069283 and calls == [9]


def test_masked_crc_definition():
    c = crc32c(b"abc")
    assert masked_crc32c(b"abc") == ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _write(records: list[bytes], folder: Path) -> Path:
    path = folder / "x.tfrecord"
    path.write_bytes(b"".join(encode_record(r) for r in records))
    return path


def test_round_trip_and_framing(tmp_path):
    records = [b"", b"a", bytes(range(256)) * 7]
    path = _write(records, tmp_path)
    assert list(read_records(path)) == records
    raw = path.read_bytes()
    assert struct.unpack("<Q", raw[:8])[0] == 0 and len(raw) == sum(16 + len(r) for r in records)


def test_real_womd_crcs(shared_data):
    for name in ("motion_data_one_scenario", "womd_scenario_input", "motion_data_one_example"):
        (payload,) = list(read_records(shared_data / "womd_sample" / f"{name}.tfrecord"))
        assert len(payload) > 900_000


def test_truncated_and_flipped_messages(tmp_path):
    path = _write([b"hello world", b"second"], tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[:-3])
    with pytest.raises(DataFormatError, match=r"x\.tfrecord: truncated TFRecord at byte offset 27"):
        list(read_records(path))
    flipped = bytearray(raw)
    flipped[14] ^= 0x10  # inside the first payload
    path.write_bytes(bytes(flipped))
    with pytest.raises(DataFormatError, match="byte offset 0: payload CRC mismatch"):
        list(read_records(path))
    flipped = bytearray(raw)
    flipped[27 + 2] ^= 0x01  # the second record's length
    path.write_bytes(bytes(flipped))
    with pytest.raises(DataFormatError, match="byte offset 27: length CRC mismatch"):
        list(read_records(path))


@settings(max_examples=30, deadline=None)
@given(
    records=st.lists(st.binary(max_size=200), min_size=1, max_size=4),
    data=st.data(),
)
def test_any_truncation_or_bit_flip_is_detected(records, data):
    raw = b"".join(encode_record(r) for r in records)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.tfrecord"
        cut = data.draw(st.integers(1, len(raw) - 1))
        path.write_bytes(raw[:cut])
        boundaries = np.cumsum([16 + len(r) for r in records])
        if cut in boundaries:  # a cut between records is a valid, shorter file
            assert len(list(read_records(path))) == int(np.flatnonzero(boundaries == cut)[0]) + 1
        else:
            with pytest.raises(DataFormatError, match="f.tfrecord"):
                list(read_records(path))
        bit = data.draw(st.integers(0, 8 * len(raw) - 1))
        flipped = bytearray(raw)
        flipped[bit // 8] ^= 1 << (bit % 8)
        path.write_bytes(bytes(flipped))
        with pytest.raises(DataFormatError, match="f.tfrecord"):
            list(read_records(path))
