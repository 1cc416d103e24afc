"""Reading MATLAB level-5 MAT-files: the numeric arrays, cells and structs that LASA's ``.mat`` files hold.

The format (MathWorks, *MAT-File Format*, level 5): a 128-byte header, then data elements. Each element is an
8-byte tag (type, byte count) and its data padded to 8 bytes. A *small* element packs type and count into the
first 4 bytes and its data into the next 4. ``miCOMPRESSED`` wraps one element in zlib. An ``miMATRIX``
element holds array flags (the class), dimensions, a name, then by class:
- numeric: the real part, in any numeric type, stored column-major (the imaginary part, if any, is refused);
- cell: one ``miMATRIX`` per element;
- struct: the field-name length, the names, then one ``miMATRIX`` per element and field.

Numeric arrays come back as float64 arrays of their MATLAB shape, cells as object arrays, structs as object
arrays of dicts. Anything else (sparse, char, objects, complex numbers, big-endian files) raises
:class:`MatFileError`. ``learn fit lasa:<Shape>`` reads its data with this module instead of ``scipy.io``,
whose import took 0.13 s of the command; ``tests/test_matfile.py`` reads every LASA file with both.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

HEADER = 128
MI_MATRIX, MI_COMPRESSED = 14, 15
_NUMERIC = {1: "<i1", 2: "<u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 9: "<f8", 12: "<i8", 13: "<u8"}
MX_CELL, MX_STRUCT = 1, 2
MX_NUMERIC = set(range(6, 16))       # double, single, int8 … uint64
MAX_INFLATED = 64 << 20              # bytes one compressed element may inflate to


class MatFileError(ValueError):
    """A file this reader cannot take: the message says why."""


def load(path: str | Path) -> dict[str, Any]:
    """The variables of the MAT-file at ``path`` by name."""
    data = Path(path).read_bytes()
    if len(data) < HEADER or not data.startswith(b"MATLAB 5.0 MAT-file"):
        raise MatFileError("not a MATLAB 5.0 MAT-file")
    if data[126:128] != b"IM":
        raise MatFileError("a big-endian MAT-file (not read here)")
    out: dict[str, Any] = {}
    pos = HEADER
    while pos < len(data):
        kind, body, pos = _element(data, pos)
        if kind == MI_COMPRESSED:
            inflater = zlib.decompressobj()
            try:
                body = inflater.decompress(body, MAX_INFLATED)
            except zlib.error as e:
                raise MatFileError(f"a compressed element is corrupt ({e})") from None
            if inflater.unconsumed_tail:
                raise MatFileError(f"a compressed element inflates past {MAX_INFLATED >> 20} MiB")
            kind, body, _ = _element(body, 0)
        if kind == MI_MATRIX:
            name, value = _matrix(body)
            out[name] = value
    return out


def _element(buf: bytes, pos: int) -> tuple[int, bytes, int]:
    """(type, data, position after the element) of the element at ``pos``."""
    try:
        kind, count = struct.unpack_from("<II", buf, pos)
    except struct.error:
        raise MatFileError("truncated (an element's tag)") from None
    if kind >> 16:                                    # small element: data in the tag's second half
        return kind & 0xFFFF, buf[pos + 4:pos + 4 + (kind >> 16)], pos + 8
    start, end = pos + 8, pos + 8 + count
    if end > len(buf):
        raise MatFileError("truncated (an element runs past the end)")
    padded = end if kind == MI_COMPRESSED else start + (count + 7) // 8 * 8
    return kind, buf[start:end], padded


def _numbers(kind: int, body: bytes) -> np.ndarray:
    if kind not in _NUMERIC:
        raise MatFileError(f"data of type {kind} where numbers were expected")
    dtype = np.dtype(_NUMERIC[kind])
    if len(body) % dtype.itemsize:
        raise MatFileError(f"{len(body)} bytes of {dtype.itemsize}-byte numbers")
    return np.frombuffer(body, dtype=dtype)


def _matrix(body: bytes) -> tuple[str, Any]:
    """(name, value) of an ``miMATRIX`` element's data (an empty element: an empty array)."""
    if not body:
        return "", np.empty((0, 0))
    kind, flags, pos = _element(body, 0)
    flag_words = _numbers(kind, flags)
    if not flag_words.size:
        raise MatFileError("an array without its flags")
    flag_word = int(flag_words[0])                         # class in the low byte, 0x0800: complex
    mx_class = flag_word & 0xFF
    kind, dims, pos = _element(body, pos)
    shape = tuple(int(d) for d in _numbers(kind, dims))
    kind, name, pos = _element(body, pos)
    name_text = name.decode("ascii", "replace")
    count = int(np.prod(shape))
    if mx_class in (MX_CELL, MX_STRUCT) and count * 8 > len(body):   # every element takes 8 bytes or more
        raise MatFileError(f"{name_text}: {count} elements in {len(body)} bytes")
    if mx_class in MX_NUMERIC:
        if flag_word & 0x0800:
            raise MatFileError(f"{name_text}: complex numbers (not read here)")
        kind, real, _ = _element(body, pos)
        values = _numbers(kind, real).astype(np.float64)
        if values.size != count:
            raise MatFileError(f"{name_text}: {values.size} numbers for a {shape} array")
        return name_text, values.reshape(shape, order="F")
    if mx_class == MX_CELL:
        cells = np.empty(count, dtype=object)
        for i in range(count):
            kind, cell, pos = _element(body, pos)
            cells[i] = _matrix(cell)[1] if kind == MI_MATRIX else None
        return name_text, cells.reshape(shape, order="F")
    if mx_class == MX_STRUCT:
        kind, length, pos = _element(body, pos)
        width = int(_numbers(kind, length)[0])
        kind, names, pos = _element(body, pos)
        if width <= 0 or len(names) % width:
            raise MatFileError(f"{name_text}: malformed struct field names")
        fields = [names[i:i + width].split(b"\0", 1)[0].decode("ascii", "replace")
                  for i in range(0, len(names), width)]
        items = np.empty(count, dtype=object)
        for i in range(count):
            item = {}
            for field in fields:
                kind, value, pos = _element(body, pos)
                item[field] = _matrix(value)[1] if kind == MI_MATRIX else None
            items[i] = item
        return name_text, items.reshape(shape, order="F")
    raise MatFileError(f"{name_text}: MATLAB class {mx_class} (not read here)")


__all__ = ["MatFileError", "load"]
