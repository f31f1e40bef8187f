"""TFRecord framing, read by hand (no TensorFlow), with both CRCs verified.

A TFRecord file is a sequence of records, each framed as::

    uint64 length            (little endian)
    uint32 masked_crc32c(length bytes)
    byte   payload[length]
    uint32 masked_crc32c(payload)

``masked_crc32c(b) = ((c >> 15) | (c << 17)) + 0xA282EAD8  (mod 2**32)`` with ``c = crc32c(b)``
(CRC-32C, the Castagnoli polynomial). The CRC itself comes from ``google-crc32c`` (Google's C
library, hardware-accelerated where the CPU has the instruction).

Why the rest is hand-written: the reference reader is TensorFlow's, a dependency of several hundred
MB for what is a 12-byte header and a 4-byte footer per record; and this project needs what a
generic reader does not promise: every truncation and CRC mismatch raised as a DataFormatError
naming the file and the byte offset (the corrupt-file tests in tests/data check it), read lazily
record by record. The framing is the ~40 lines below; everything past it (the Scenario protos) is
protobuf's.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

import google_crc32c

from stopnet.errors import DataFormatError

_MASK_DELTA = 0xA282EAD8


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """Standard CRC-32C of ``data`` (init 0xFFFFFFFF, final xor 0xFFFFFFFF); crc32c(b"123456789") == 0xE3069283."""
    return int(google_crc32c.value(data))


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """The TFRecord CRC: crc32c rotated right by 15 bits plus 0xA282EAD8 (mod 2**32)."""
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(payload: bytes) -> bytes:
    """Frame one payload as a TFRecord (used by tests and tools that write TFRecords)."""
    header = struct.pack("<Q", len(payload))
    return header + struct.pack("<I", masked_crc32c(header)) + payload + struct.pack("<I", masked_crc32c(payload))


def read_records(path: str | Path) -> Iterator[bytes]:
    """Yield each record's payload from a TFRecord file, checking both CRCs.

    Raises:
        DataFormatError: naming the file and byte offset of a truncated record or a CRC mismatch.
    """
    path = Path(path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed in the finally below; this is a generator
    except OSError as e:
        raise DataFormatError(f"{path}: cannot open TFRecord file ({e.strerror})") from e
    try:
        size = path.stat().st_size
        offset = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                raise DataFormatError(
                    f"{path}: truncated TFRecord header at byte offset {offset} ({len(header)} of 12 bytes)"
                )
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if masked_crc32c(header[:8]) != length_crc:
                raise DataFormatError(f"{path}: corrupt TFRecord at byte offset {offset}: length CRC mismatch")
            if offset + 12 + length + 4 > size:
                raise DataFormatError(
                    f"{path}: truncated TFRecord at byte offset {offset}: record of {length} bytes "
                    f"needs {12 + length + 4} bytes, {size - offset} left in the file"
                )
            payload = f.read(length)
            footer = f.read(4)
            if len(payload) != length or len(footer) != 4:
                raise DataFormatError(f"{path}: truncated TFRecord payload at byte offset {offset + 12}")
            if masked_crc32c(payload) != struct.unpack("<I", footer)[0]:
                raise DataFormatError(
                    f"{path}: corrupt TFRecord at byte offset {offset}: payload CRC mismatch "
                    f"(record of {length} bytes at offset {offset + 12})"
                )
            yield payload
            offset += 12 + length + 4
    finally:
        f.close()


def looks_like_tfrecord(head: bytes) -> bool:
    """True when the first 12 bytes of a file are a TFRecord header with a valid length CRC."""
    if len(head) < 12:
        return False
    return masked_crc32c(head[:8]) == struct.unpack("<I", head[8:12])[0]
