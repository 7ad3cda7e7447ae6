"""The page's data as one gzip-compressed binary: a JSON header, then typed arrays.

Layout (little-endian): ``uint32 header length``, the header as UTF-8 JSON, padding to a
multiple of 4, then the arrays, each 4-byte aligned so the page wraps them as typed arrays
without copying. The header names each array by ``{offset, length, type}`` (offset from the
start of the array block, length in elements). The whole is gzip-compressed and base64-encoded
into the HTML; the browser's ``DecompressionStream`` inflates it, so the page needs no
decompressor of its own and a 10,000-building city stays a few megabytes.
"""

from __future__ import annotations

import base64
import gzip
import struct
from typing import Any

import numpy as np
import orjson

TYPES: dict[np.dtype[Any], str] = {np.dtype(np.float32): "f32", np.dtype(np.uint16): "u16",
                                    np.dtype(np.uint32): "u32", np.dtype(np.uint8): "u8"}
GZIP_LEVEL = 6  # level 9 takes twice as long for ~2 % less


class ArrayBlock:
    """Typed arrays appended one after another, 4-byte aligned, with their references."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0

    def add(self, array: np.ndarray) -> dict[str, Any]:
        """Append ``array`` (float32 / uint16 / uint32 / uint8) and return its reference."""
        arr = np.ascontiguousarray(array).ravel()
        kind = TYPES[arr.dtype]
        data = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        ref = {"offset": self._size, "length": int(arr.size), "type": kind}
        self._append(data)
        return ref

    def add_bytes(self, data: bytes) -> dict[str, Any]:
        """Append raw bytes (an image file) and return its reference."""
        ref = {"offset": self._size, "length": len(data), "type": "u8"}
        self._append(data)
        return ref

    def _append(self, data: bytes) -> None:
        pad = -len(data) % 4
        self._parts.append(data + b"\0" * pad)
        self._size += len(data) + pad

    def tobytes(self) -> bytes:
        return b"".join(self._parts)


def pack(header: dict[str, Any], block: ArrayBlock) -> bytes:
    """Header and arrays as the uncompressed binary described above."""
    text = orjson.dumps(header, option=orjson.OPT_SERIALIZE_NUMPY)
    text += b" " * (-(len(text) + 4) % 4)
    return struct.pack("<I", len(text)) + text + block.tobytes()


def encode(raw: bytes) -> str:
    """gzip then base64: the text that goes into the page."""
    return base64.b64encode(gzip.compress(raw, GZIP_LEVEL, mtime=0)).decode("ascii")


def decode(text: str) -> tuple[dict[str, Any], bytes]:
    """The header and the array block of :func:`encode` ``(pack(...))`` (tests, tools)."""
    raw = gzip.decompress(base64.b64decode(text))
    (n,) = struct.unpack_from("<I", raw)
    return orjson.loads(raw[4:4 + n]), raw[4 + n:]


def array(block: bytes, ref: dict[str, Any]) -> np.ndarray:
    """One array of a decoded block by its reference."""
    dtype = next(k for k, v in TYPES.items() if v == ref["type"]).newbyteorder("<")
    return np.frombuffer(block, dtype=dtype, count=ref["length"], offset=ref["offset"])


__all__ = ["ArrayBlock", "array", "decode", "encode", "pack"]
