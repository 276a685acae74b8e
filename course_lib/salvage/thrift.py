"""Thrift's compact protocol: the encoding of parquet footers and page headers.

Just enough of it to read the page headers a footer-less parquet file still holds and to write
the footer back (``pyarrow`` exposes neither).
"""

from __future__ import annotations

import struct



STOP, TRUE, FALSE, BYTE, I16, I32, I64, DOUBLE, BINARY, LIST, SET, MAP, STRUCT = range(13)


class ThriftError(ValueError):
    """Bytes that are not (or no longer) a thrift struct: cut off, or garbage."""


class ThriftReader:
    """Decode compact-protocol structs into ``{field_id: (type, value)}`` dictionaries.

    Generic on purpose: the footer can be re-encoded byte for byte by :class:`ThriftWriter`
    without a copy of parquet's schema definitions. Garbage (the bytes after a cut) raises
    :class:`ThriftError`, never anything else.
    """

    MAX_DEPTH = 32  # parquet nests four levels; garbage could nest until the stack overflows

    def __init__(self, data: bytes, pos: int = 0):
        self.data, self.pos, self.depth = data, pos, 0

    def take(self, size: int) -> bytes:
        if size < 0 or self.pos + size > len(self.data):
            raise ThriftError("thrift data ends early")
        self.pos += size
        return bytes(self.data[self.pos - size : self.pos])

    def byte(self) -> int:
        return self.take(1)[0]

    def varint(self) -> int:
        shift = result = 0
        while True:
            byte = self.byte()
            result |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return result

    def zigzag(self) -> int:
        n = self.varint()
        return (n >> 1) ^ -(n & 1)

    def value(self, ctype: int):
        if ctype in (TRUE, FALSE):  # a boolean inside a list is a byte of its own
            return self.byte() == TRUE
        if ctype == BYTE:
            return self.byte()
        if ctype in (I16, I32, I64):
            return self.zigzag()
        if ctype == DOUBLE:
            return struct.unpack("<d", self.take(8))[0]
        if ctype == BINARY:
            return self.take(self.varint())
        if ctype in (LIST, SET):
            header = self.byte()
            size, item_type = header >> 4, header & 0x0F
            size = self.varint() if size == 15 else size
            return item_type, [self.value(item_type) for _ in range(size)]
        if ctype == STRUCT:
            return self.struct()
        raise ThriftError(f"unsupported thrift type {ctype}")

    def struct(self) -> dict[int, tuple[int, object]]:
        self.depth += 1
        if self.depth > self.MAX_DEPTH:
            raise ThriftError("thrift structs nested too deep")
        fields, last = {}, 0
        while (header := self.byte()) != STOP:
            ctype, delta = header & 0x0F, header >> 4
            field_id = last + delta if delta else self.zigzag()
            fields[field_id] = (ctype, ctype == TRUE) if ctype in (TRUE, FALSE) else (ctype, self.value(ctype))
            last = field_id
        self.depth -= 1
        return fields


class ThriftWriter:
    """Encode what :class:`ThriftReader` decodes (the inverse, for writing a rebuilt footer)."""

    def __init__(self):
        self.out = bytearray()

    def varint(self, n: int) -> None:
        while n > 0x7F:
            self.out.append(n & 0x7F | 0x80)
            n >>= 7
        self.out.append(n)

    def value(self, ctype: int, value) -> None:
        if ctype in (TRUE, FALSE):
            self.out.append(TRUE if value else FALSE)
        elif ctype == BYTE:
            self.out.append(value & 0xFF)
        elif ctype in (I16, I32, I64):
            self.varint((value << 1) ^ (value >> 63))
        elif ctype == DOUBLE:
            self.out += struct.pack("<d", value)
        elif ctype == BINARY:
            self.varint(len(value))
            self.out += value
        elif ctype in (LIST, SET):
            item_type, items = value
            self.out.append(min(len(items), 15) << 4 | item_type)
            if len(items) >= 15:
                self.varint(len(items))
            for item in items:
                self.value(item_type, item)
        elif ctype == STRUCT:
            self.struct(value)
        else:
            raise ValueError(f"unsupported thrift type {ctype}")

    def struct(self, fields: dict[int, tuple[int, object]]) -> None:
        last = 0
        for field_id in sorted(fields):
            ctype, value = fields[field_id]
            wire_type = (TRUE if value else FALSE) if ctype in (TRUE, FALSE) else ctype
            if 0 < field_id - last <= 15:
                self.out.append((field_id - last) << 4 | wire_type)
            else:
                self.out.append(wire_type)
                self.value(I16, field_id)
            if ctype not in (TRUE, FALSE):
                self.value(ctype, value)
            last = field_id
        self.out.append(STOP)


