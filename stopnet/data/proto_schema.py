"""Protobuf message classes built at run time from the ``.proto`` files shipped in ``protos/``.

stopnet needs no protoc: this module reads the proto2 subset those files use (``syntax``,
``package``, ``import``, ``message``, nested ``enum``/``message``, ``oneof``, ``reserved``,
``optional``/``repeated``/``required`` fields with ``[packed = ...]``, comments) into
``FileDescriptorProto`` objects, adds them to a private ``DescriptorPool`` (so they cannot clash
with an installed ``waymo_open_dataset`` package that defines the same full names) and returns
the message classes. The ``.proto`` files are the single source of truth, and the result works
with any protobuf runtime >= 4.25, since no generated code (with its gencode version check) is
involved.
"""

from __future__ import annotations

import functools
import re
from importlib import resources

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

FDP = descriptor_pb2.FieldDescriptorProto

_SCALARS = {
    "double": FDP.TYPE_DOUBLE,
    "float": FDP.TYPE_FLOAT,
    "int32": FDP.TYPE_INT32,
    "int64": FDP.TYPE_INT64,
    "uint32": FDP.TYPE_UINT32,
    "uint64": FDP.TYPE_UINT64,
    "sint32": FDP.TYPE_SINT32,
    "sint64": FDP.TYPE_SINT64,
    "fixed32": FDP.TYPE_FIXED32,
    "fixed64": FDP.TYPE_FIXED64,
    "sfixed32": FDP.TYPE_SFIXED32,
    "sfixed64": FDP.TYPE_SFIXED64,
    "bool": FDP.TYPE_BOOL,
    "string": FDP.TYPE_STRING,
    "bytes": FDP.TYPE_BYTES,
}
_LABELS = {"optional": FDP.LABEL_OPTIONAL, "repeated": FDP.LABEL_REPEATED, "required": FDP.LABEL_REQUIRED}
_TOKEN = re.compile(r'\s+|//[^\n]*|/\*.*?\*/|(?P<tok>"[^"]*"|-?\d+|[A-Za-z_][\w.]*|[{}=;\[\],])', re.S)


class ProtoSyntaxError(Exception):
    """A shipped .proto file uses syntax outside the supported subset (a bug in the package)."""


class _Tokens:
    def __init__(self, text: str, name: str) -> None:
        self.name = name
        self.toks: list[str] = []
        pos = 0
        while pos < len(text):
            m = _TOKEN.match(text, pos)
            if m is None:
                raise ProtoSyntaxError(f"{name}: cannot tokenise near {text[pos : pos + 30]!r}")
            if m.group("tok") is not None:
                self.toks.append(m.group("tok"))
            pos = m.end()
        self.i = 0

    def peek(self) -> str | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def next(self) -> str:
        if self.i >= len(self.toks):
            raise ProtoSyntaxError(f"{self.name}: unexpected end of file")
        self.i += 1
        return self.toks[self.i - 1]

    def expect(self, tok: str) -> None:
        got = self.next()
        if got != tok:
            raise ProtoSyntaxError(f"{self.name}: expected {tok!r}, got {got!r} (token {self.i})")

    def skip_statement(self) -> None:
        while self.next() != ";":
            pass


def _parse_enum(t: _Tokens, enum: descriptor_pb2.EnumDescriptorProto) -> None:
    enum.name = t.next()
    t.expect("{")
    while (tok := t.next()) != "}":
        if tok in ("option", "reserved"):
            t.skip_statement()
            continue
        t.expect("=")
        enum.value.add(name=tok, number=int(t.next()))
        t.expect(";")


def _parse_field(t: _Tokens, label: str, type_name: str, msg: descriptor_pb2.DescriptorProto) -> FDP:
    field = msg.field.add(name=t.next(), label=_LABELS[label])
    t.expect("=")
    field.number = int(t.next())
    if type_name in _SCALARS:
        field.type = _SCALARS[type_name]
    else:
        field.type_name = type_name  # resolved once every name is known
    if t.peek() == "[":
        t.next()
        while True:
            key = t.next()
            t.expect("=")
            value = t.next()
            if key != "packed":
                raise ProtoSyntaxError(f"{t.name}: unsupported field option {key!r} on {field.name}")
            field.options.packed = value == "true"
            if t.next() == "]":
                break
    t.expect(";")
    return field


def _parse_message(t: _Tokens, msg: descriptor_pb2.DescriptorProto) -> None:
    msg.name = t.next()
    t.expect("{")
    while (tok := t.next()) != "}":
        if tok == "message":
            _parse_message(t, msg.nested_type.add())
        elif tok == "enum":
            _parse_enum(t, msg.enum_type.add())
        elif tok == "reserved":
            nums = []
            while (v := t.next()) != ";":
                if v != ",":
                    nums.append(int(v))
            for n in nums:
                msg.reserved_range.add(start=n, end=n + 1)
        elif tok == "option":
            t.skip_statement()
        elif tok == "oneof":
            index = len(msg.oneof_decl)
            msg.oneof_decl.add(name=t.next())
            t.expect("{")
            while (type_name := t.next()) != "}":
                _parse_field(t, "optional", type_name, msg).oneof_index = index
        elif tok in _LABELS:
            _parse_field(t, tok, t.next(), msg)
        else:
            raise ProtoSyntaxError(f"{t.name}: fields need a label (proto2), got {tok!r} in message {msg.name}")


def parse_proto(text: str, name: str) -> descriptor_pb2.FileDescriptorProto:
    """Parse one proto2 file of the supported subset; type references stay unresolved."""
    t = _Tokens(text, name)
    fdp = descriptor_pb2.FileDescriptorProto(name=name)
    while (tok := t.peek()) is not None:
        t.next()
        if tok == "syntax":
            t.expect("=")
            fdp.syntax = t.next().strip('"')
            if fdp.syntax != "proto2":
                raise ProtoSyntaxError(f"{name}: only proto2 is supported, got {fdp.syntax!r}")
            t.expect(";")
        elif tok == "package":
            fdp.package = t.next()
            t.expect(";")
        elif tok == "import":
            fdp.dependency.append(t.next().strip('"'))
            t.expect(";")
        elif tok == "option":
            t.skip_statement()
        elif tok == "message":
            _parse_message(t, fdp.message_type.add())
        elif tok == "enum":
            _parse_enum(t, fdp.enum_type.add())
        else:
            raise ProtoSyntaxError(f"{name}: unexpected top-level token {tok!r}")
    return fdp


def _declared(fdp: descriptor_pb2.FileDescriptorProto) -> dict[str, int]:
    """Full name (leading dot) -> TYPE_MESSAGE / TYPE_ENUM for everything a file declares."""
    out: dict[str, int] = {}

    def walk(prefix: str, msgs, enums) -> None:
        for e in enums:
            out[f"{prefix}.{e.name}"] = FDP.TYPE_ENUM
        for m in msgs:
            out[f"{prefix}.{m.name}"] = FDP.TYPE_MESSAGE
            walk(f"{prefix}.{m.name}", m.nested_type, m.enum_type)

    walk(f".{fdp.package}" if fdp.package else "", fdp.message_type, fdp.enum_type)
    return out


def _resolve(fdp: descriptor_pb2.FileDescriptorProto, known: dict[str, int]) -> None:
    """Turn relative type names into full names, searching scopes innermost first (protobuf rules)."""

    def walk(scope: str, msgs) -> None:
        for m in msgs:
            inner = f"{scope}.{m.name}"
            for f in m.field:
                if f.type_name and not f.type_name.startswith("."):
                    parts = inner.split(".")
                    for k in range(len(parts), 0, -1):
                        cand = ".".join(parts[:k] + [f.type_name])
                        if cand in known:
                            f.type_name, f.type = cand, known[cand]
                            break
                    else:
                        raise ProtoSyntaxError(f"{fdp.name}: unknown type {f.type_name!r} of {m.name}.{f.name}")
            walk(inner, m.nested_type)

    walk(f".{fdp.package}" if fdp.package else "", fdp.message_type)


PROTO_FILES = ("map.proto", "scenario.proto", "views.proto", "example.proto")


@functools.lru_cache(maxsize=1)
def messages() -> dict[str, type]:
    """Message classes of every file in ``protos/`` (``PROTO_FILES``), by short name.

    Returns:
        {"Scenario": cls, "Track": cls, "MapFeature": cls, "ScenarioView": cls, "Example": cls, ...}
        for every top-level message (short names are unique across the files).
    """
    root = resources.files("stopnet.data") / "protos"
    files = [parse_proto((root / n).read_text(encoding="utf-8"), n) for n in PROTO_FILES]
    known: dict[str, int] = {}
    for fdp in files:
        known.update(_declared(fdp))
    pool = descriptor_pool.DescriptorPool()
    classes: dict[str, type] = {}
    for fdp in files:
        _resolve(fdp, known)
        pool.Add(fdp)
        for m in fdp.message_type:
            if m.name in classes:
                raise ProtoSyntaxError(f"{fdp.name}: message name {m.name!r} is declared twice in {PROTO_FILES}")
            classes[m.name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{fdp.package}.{m.name}"))
    return classes
