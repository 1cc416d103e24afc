"""The model file: one file, JSON header + raw little-endian arrays. Loading executes no code.

Layout (all integers little-endian)::

    b"LFDMODEL"                  8-byte magic
    u32 format version
    u64 header length H
    H bytes of UTF-8 JSON        {"meta": {...}, "arrays": {name: {"dtype", "shape", "offset", "nbytes"}},
                                  "sha256": hex digest of everything after the header}
    array bytes                  concatenated, offsets relative to the end of the header

The digest makes a tampered or truncated file fail loudly instead of loading wrong weights.
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = b"LFDMODEL"
FORMAT_VERSION = 1
_DTYPES = {"float32": np.float32, "float64": np.float64, "int64": np.int64}
_MAX_HEADER = 16 * 1024 * 1024


class ModelFileError(ValueError):
    """The file is not a valid model file; the message names the file and the problem."""


def save(path: str | Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write ``meta`` (JSON-serialisable) and named arrays atomically to ``path``."""
    path = Path(path)
    index, blobs, offset = {}, [], 0
    for name, a in arrays.items():
        a = np.asarray(a)
        a = a if a.flags.c_contiguous else a.copy()   # not ascontiguousarray: it turns 0-d into (1,)
        if a.dtype.name not in _DTYPES:
            raise TypeError(f"array {name!r}: dtype {a.dtype} not storable")
        b = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        index[name] = {"dtype": a.dtype.name, "shape": list(a.shape), "offset": offset, "nbytes": len(b)}
        blobs.append(b)
        offset += len(b)
    body = b"".join(blobs)
    header = json.dumps({"meta": meta, "arrays": index, "sha256": hashlib.sha256(body).hexdigest()},
                        allow_nan=False).encode()
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + struct.pack("<IQ", FORMAT_VERSION, len(header)) + header + body)
    tmp.replace(path)


def load(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a model file; raise :class:`ModelFileError` for anything that is not exactly one."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ModelFileError(f"{path}: cannot read ({e.strerror or e})") from None
    if len(raw) < 20 or raw[:8] != MAGIC:
        raise ModelFileError(f"{path}: not a model file (bad magic)")
    version, hlen = struct.unpack("<IQ", raw[8:20])
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{path}: format version {version}, this software reads {FORMAT_VERSION}")
    if hlen > _MAX_HEADER or 20 + hlen > len(raw):
        raise ModelFileError(f"{path}: truncated or corrupt header")
    try:
        header = json.loads(raw[20:20 + hlen])
        meta, index, digest = header["meta"], header["arrays"], header["sha256"]
    except (ValueError, KeyError, TypeError):
        raise ModelFileError(f"{path}: corrupt header") from None
    body = raw[20 + hlen:]
    if hashlib.sha256(body).hexdigest() != digest:
        raise ModelFileError(f"{path}: checksum mismatch (file modified or truncated)")
    arrays = {}
    try:
        for name, e in index.items():
            dtype = np.dtype(_DTYPES[e["dtype"]]).newbyteorder("<")
            n = int(np.prod(e["shape"], dtype=np.int64)) * dtype.itemsize
            if n != e["nbytes"] or e["offset"] + n > len(body):
                raise ValueError
            arrays[name] = np.frombuffer(body, dtype, count=n // dtype.itemsize,
                                         offset=e["offset"]).reshape(e["shape"]).astype(dtype.newbyteorder("="))
    except (KeyError, ValueError, TypeError):
        raise ModelFileError(f"{path}: corrupt array index") from None
    return meta, arrays
