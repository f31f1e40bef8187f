"""Vectorised decoding of many small *flat* protobuf messages at once (numpy, no loop per message).

WOMD stores every track state (``ObjectState``) and map point (``MapPoint``) as its own tiny
message of scalar fields. Reading them one by one through the protobuf API costs a Python loop per
state; here the raw payloads (kept as ``bytes`` by the views in ``protos/views.proto``) are joined
into one buffer and decoded by *layout*: messages with the same byte length and the same tag
bytes at the same offsets have their values at the same offsets, so each layout is one numpy
gather. Real files have a handful of layouts (e.g. a full 59-byte ObjectState and an 11-byte
invalid one), so the Python work is per layout, not per message.

Wire types handled: varint (0), fixed64 (1), length-delimited (2, skipped unless asked for),
fixed32 (5). The last occurrence of a repeated scalar wins, as in protobuf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stopnet.errors import DataFormatError

# Field kinds: the wire type each one must arrive with, and its numpy decoding.
_WIRE = {"f8": 1, "f4": 5, "varint": 0}


@dataclass(frozen=True)
class _Layout:
    """Where each field of one message layout sits (offsets relative to the message start)."""

    exact_off: np.ndarray  # int64 [E] offsets of key / length-prefix bytes that must match
    exact_val: np.ndarray  # uint8 [E]
    cont_off: np.ndarray  # int64 [V] offsets of varint value bytes
    cont_val: np.ndarray  # bool [V] whether each has the continuation bit set
    fields: dict  # field number -> (wire type, value offset, value size), last occurrence


def _varint(buf: bytes, pos: int, what: str) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise DataFormatError(f"{what}: malformed varint at byte {pos}")
        b = buf[pos]
        value |= (b & 0x7F) << shift
        pos += 1
        if b < 0x80:
            return value, pos
        shift += 7


def _layout(msg: bytes, what: str) -> _Layout:
    """Walk one message's fields (a Python loop over its ~10 fields, done once per layout)."""
    exact_off: list[int] = []
    cont_off: list[int] = []
    fields: dict[int, tuple[int, int, int]] = {}
    pos = 0
    while pos < len(msg):
        key, end = _varint(msg, pos, what)
        exact_off.extend(range(pos, end))
        field, wt = key >> 3, key & 7
        if field == 0:
            raise DataFormatError(f"{what}: field number 0 at byte {pos}")
        if wt == 0:
            _, vend = _varint(msg, end, what)
            cont_off.extend(range(end, vend))
            size = vend - end
        elif wt == 1:
            size = 8
        elif wt == 5:
            size = 4
        elif wt == 2:
            length, vstart = _varint(msg, end, what)
            exact_off.extend(range(end, vstart))
            end, size = vstart, length
        else:
            raise DataFormatError(f"{what}: unsupported wire type {wt} for field {field} at byte {pos}")
        if end + size > len(msg):
            raise DataFormatError(
                f"{what}: field {field} at byte {pos} runs past the end of its {len(msg)}-byte message"
            )
        fields[field] = (wt, end, size)
        pos = end + size
    raw = np.frombuffer(msg, np.uint8)
    eo, co = np.asarray(exact_off, np.int64), np.asarray(cont_off, np.int64)
    return _Layout(eo, raw[eo], co, raw[co] >= 0x80, fields)


def decode_flat(payloads: list[bytes], fields: dict[str, tuple[int, str]], what: str) -> dict[str, np.ndarray]:
    """Decode N flat messages into one array per requested field.

    Args:
        payloads: N serialized messages (e.g. every ObjectState of a Scenario, in order).
        fields: name -> (field number, kind) with kind "f8" (double), "f4" (float) or "varint".
        what: the input, for error messages (file name and message type).

    Returns:
        name -> array [N]: float64 for "f8", float32 for "f4", uint64 for "varint"; absent fields
        are 0 (proto2 defaults), and ``"<name>__present"`` bool [N] says which messages set it.

    Raises:
        DataFormatError: a malformed message, or a field arriving with the wrong wire type.
    """
    n = len(payloads)
    lens = np.fromiter(map(len, payloads), np.int64, n)
    starts = np.cumsum(lens) - lens
    blob = np.frombuffer(b"".join(payloads), np.uint8)
    out: dict[str, np.ndarray] = {}
    for name, (_, kind) in fields.items():
        out[name] = np.zeros(n, {"f8": np.float64, "f4": np.float32, "varint": np.uint64}[kind])
        out[f"{name}__present"] = np.zeros(n, bool)
    order = np.argsort(lens, kind="stable")
    bounds = np.flatnonzero(np.diff(lens[order])) + 1
    for group in np.split(order, bounds):
        todo = group
        while todo.size:
            first = int(todo[0])
            lay = _layout(payloads[first], f"{what} #{first}")
            base = starts[todo][:, None]
            ok = (blob[base + lay.exact_off] == lay.exact_val).all(1)
            ok &= ((blob[base + lay.cont_off] >= 0x80) == lay.cont_val).all(1)
            done, todo = todo[ok], todo[~ok]
            _gather(blob, starts[done], lay, fields, done, out, what)
    return out


def _gather(blob, starts, lay: _Layout, fields, rows, out, what) -> None:
    for name, (number, kind) in fields.items():
        if number not in lay.fields:
            continue
        wt, off, size = lay.fields[number]
        if wt != _WIRE[kind]:
            raise DataFormatError(f"{what}: field {number} ({name}) has wire type {wt}, expected {_WIRE[kind]}")
        raw = blob[(starts + off)[:, None] + np.arange(size)]  # uint8 [n, size]
        if kind == "varint":
            shifts = (7 * np.arange(size)).astype(np.uint64)
            value = ((raw.astype(np.uint64) & np.uint64(0x7F)) << shifts).sum(1, dtype=np.uint64)
        else:
            value = np.ascontiguousarray(raw).view("<" + kind).ravel()
        out[name][rows] = value
        out[f"{name}__present"][rows] = True
