"""TFRecord framing, read by hand (no TensorFlow), with both CRCs verified.

A TFRecord file is a sequence of records, each framed as::

    uint64 length            (little endian)
    uint32 masked_crc32c(length bytes)
    byte   payload[length]
    uint32 masked_crc32c(payload)

``masked_crc32c(b) = ((c >> 15) | (c << 17)) + 0xA282EAD8  (mod 2**32)`` with ``c = crc32c(b)``
(CRC-32C, the Castagnoli polynomial). The CRC is computed in numpy: the data is cut into equal
chunks whose CRCs advance in lockstep (one vectorised table lookup per byte column), then the chunk
CRCs are combined with a precomputed "append L zero bytes" operator, so a 1 MB payload takes a few
milliseconds rather than a Python loop per byte.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from stopnet.errors import DataFormatError

_POLY = 0x82F63B78  # CRC-32C (Castagnoli), reflected
_MASK_DELTA = 0xA282EAD8


def _byte_table() -> np.ndarray:
    """uint32 [256]: the CRC register update for one input byte (reflected, table-driven)."""
    crc = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        crc = np.where(crc & 1, (crc >> 1) ^ np.uint32(_POLY), crc >> 1).astype(np.uint32)
    return crc


_TABLE = _byte_table()
_TABLE_LIST = _TABLE.tolist()


def _advance(crc: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Feed byte columns [L, N] into N registers [N] (raw CRC, no init / final xor)."""
    for col in columns:
        crc = _TABLE[(crc ^ col) & 0xFF] ^ (crc >> 8)
    return crc


def _zeros_operator(length: int) -> list[list[int]]:
    """Four 256-entry tables giving the register after appending ``length`` zero bytes.

    The raw CRC is linear over GF(2), so shifting a register by L zero bytes is the XOR of the
    shifts of its four bytes: ``shift(x) = T0[x & 255] ^ T1[(x >> 8) & 255] ^ ...``.
    """
    basis = (np.arange(256, dtype=np.uint32)[None, :] << (8 * np.arange(4, dtype=np.uint32))[:, None]).ravel()
    shifted = _advance(basis, np.zeros((length, basis.size), np.uint32))
    return shifted.reshape(4, 256).tolist()


def _raw_crc(data: np.ndarray) -> int:
    """Raw CRC-32C register (init 0, no final xor) of uint8 data [n]."""
    n = data.size
    if n < 64:
        crc = 0
        for b in data.tolist():
            crc = _TABLE_LIST[(crc ^ b) & 0xFF] ^ (crc >> 8)
        return crc
    chunk = max(16, int(math.isqrt(n)))
    num = -(-n // chunk)
    # Leading zero bytes leave a raw (init 0) CRC unchanged, so pad at the front.
    padded = np.zeros(num * chunk, np.uint32)
    padded[num * chunk - n :] = data
    crcs = _advance(np.zeros(num, np.uint32), padded.reshape(num, chunk).T).tolist()
    t0, t1, t2, t3 = _zeros_operator(chunk)
    total = 0
    for c in crcs:
        total = t0[total & 0xFF] ^ t1[(total >> 8) & 0xFF] ^ t2[(total >> 16) & 0xFF] ^ t3[total >> 24] ^ c
    return total


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """Standard CRC-32C of ``data`` (init 0xFFFFFFFF, final xor 0xFFFFFFFF); crc32c(b"123456789") == 0xE3069283."""
    arr = np.frombuffer(bytes(data), np.uint8).copy()
    if arr.size >= 4:
        # An initial register of 0xFFFFFFFF is the same as inverting the first four bytes.
        arr[:4] ^= 0xFF
        return _raw_crc(arr) ^ 0xFFFFFFFF
    crc = 0xFFFFFFFF
    for b in arr.tolist():
        crc = _TABLE_LIST[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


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
