"""Deterministic ``.npz`` bytes: written from arrays, or re-packed from an existing ``.npz`` file.
The one ``.npz`` writer: the label store (:mod:`datatools.atomic_io`) and the shards both use it.

``np.savez`` stamps every zip entry with the current time, so the same arrays give different bytes
a second apart. Here every entry carries a fixed date (1980-01-01), entries are in the caller's
order, and nothing else varies. Re-packing copies the already-compressed streams of a label file
unchanged (no inflate / deflate: that is what makes sharding about as fast as copying files) and
only rewrites the zip headers around them. The result is an ordinary zip that ``np.load`` reads
with ``allow_pickle=False``.
"""

from __future__ import annotations

import ast
import functools
import io
import struct
import zipfile
import zlib
from dataclasses import dataclass
from typing import Collection, Optional, Sequence

import numpy as np

__all__ = ["NpzEntry", "encode_array", "npz_bytes", "arrays_to_npz", "read_npz_entries", "npz_headers", "npz_arrays"]

# DOS date of 1980-01-01 00:00:00 (the zip epoch), used for every entry.
_DOS_DATE = (0 << 9) | (1 << 5) | 1
_DOS_TIME = 0
_LOCAL = struct.Struct("<4sHHHHHIIIHH")
_CENTRAL = struct.Struct("<4sBBHHHHHIIIHHHHHII")
_END = struct.Struct("<4sHHHHIIH")
_LIMIT = 0xFFFFFFFF
_HEADER_PEEK = 512  # .npy headers are padded to a multiple of 64 bytes, usually 128 in all


@dataclass(frozen=True)
class NpzEntry:
    """One array of an ``.npz``, already encoded.

    Attributes:
        name: key (without the ``.npy`` suffix stored in the zip).
        method: ``zipfile.ZIP_STORED`` or ``zipfile.ZIP_DEFLATED``.
        crc32: CRC-32 of the uncompressed ``.npy`` bytes.
        size: uncompressed size.
        data: the stored (possibly deflated) bytes.
        dtype, shape: from the ``.npy`` header.
        header_bytes: length of the ``.npy`` header (the array data starts there).
        fortran: the array is stored in Fortran order.
    """

    name: str
    method: int
    crc32: int
    size: int
    data: bytes
    dtype: np.dtype
    shape: tuple[int, ...]
    header_bytes: int = 0
    fortran: bool = False


def encode_array(name: str, array: np.ndarray, compress: bool = False) -> NpzEntry:
    """Encode one array as an ``.npy`` entry (C order, never pickled).

    Raises:
        ValueError: an object array (it would need pickle).
    """
    # np.ascontiguousarray would turn a 0-d array into shape (1,): copy only when needed instead.
    array = np.asarray(array)
    if not array.flags.c_contiguous:
        array = array.copy(order="C")
    if array.dtype.hasobject:
        raise ValueError(f"array {name!r} has dtype object, which would need pickle")
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=False)
    raw = buf.getvalue()
    if compress:
        c = zlib.compressobj(6, zlib.DEFLATED, -15)
        data = c.compress(raw) + c.flush()
        method = zipfile.ZIP_DEFLATED
    else:
        data, method = raw, zipfile.ZIP_STORED
    header = raw.index(b"\n") + 1  # write_array ends its header with a newline
    return NpzEntry(name, method, zlib.crc32(raw), len(raw), data, array.dtype, tuple(array.shape), header)


def npz_bytes(entries: Sequence[NpzEntry]) -> bytes:
    """Assemble entries into ``.npz`` bytes, in the given order, with fixed dates."""
    out = bytearray()
    central = bytearray()
    for e in entries:
        name = (e.name + ".npy").encode("ascii")
        if len(e.data) >= _LIMIT or e.size >= _LIMIT or len(out) >= _LIMIT:
            raise ValueError(f"array {e.name!r} is too large for a non-zip64 archive")
        version = 20 if e.method == zipfile.ZIP_DEFLATED else 10
        offset = len(out)
        out += _LOCAL.pack(b"PK\x03\x04", version, 0, e.method, _DOS_TIME, _DOS_DATE, e.crc32, len(e.data),
                           e.size, len(name), 0)
        out += name
        out += e.data
        central += _CENTRAL.pack(b"PK\x01\x02", 20, 0, version, 0, e.method, _DOS_TIME, _DOS_DATE, e.crc32,
                                 len(e.data), e.size, len(name), 0, 0, 0, 0, 0o100644 << 16, offset)
        central += name
    start = len(out)
    out += central
    out += _END.pack(b"PK\x05\x06", 0, 0, len(entries), len(entries), len(central), start, 0)
    return bytes(out)


def arrays_to_npz(arrays: Sequence[tuple[str, np.ndarray]], compress: bool = False) -> bytes:
    """``(name, array)`` pairs -> deterministic ``.npz`` bytes (see :func:`encode_array`)."""
    return npz_bytes([encode_array(n, a, compress) for n, a in arrays])


def read_npz_entries(data: bytes) -> list[NpzEntry]:
    """Split ``.npz`` bytes into entries without decompressing the arrays.

    Only each ``.npy`` header is inflated (a few hundred bytes) to learn dtype and shape.

    Raises:
        ValueError: not a zip, an entry that is not ``<name>.npy``, an encrypted or unknown
            compression method, or an object (pickled) array.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"not a valid npz/zip file: {exc}") from None
    entries = []
    for info in infos:
        if not info.filename.endswith(".npy"):
            raise ValueError(f"entry {info.filename!r} is not an .npy array")
        if info.flag_bits & 0x1:
            raise ValueError(f"entry {info.filename!r} is encrypted")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ValueError(f"entry {info.filename!r} uses unsupported compression {info.compress_type}")
        start = info.header_offset
        head = data[start:start + _LOCAL.size]
        if len(head) < _LOCAL.size or head[:4] != b"PK\x03\x04":
            raise ValueError(f"entry {info.filename!r}: bad local header")
        name_len, extra_len = struct.unpack("<HH", head[26:30])
        begin = start + _LOCAL.size + name_len + extra_len
        stored = data[begin:begin + info.compress_size]
        if len(stored) != info.compress_size:
            raise ValueError(f"entry {info.filename!r} is truncated")
        try:
            dtype, shape, header, fortran = _npy_header(stored, info.compress_type)
        except (ValueError, zlib.error) as exc:
            raise ValueError(f"entry {info.filename!r} has no readable .npy header: {exc}") from None
        if dtype.hasobject:
            raise ValueError(f"entry {info.filename!r} is an object array (pickle)")
        entries.append(NpzEntry(info.filename[:-4], info.compress_type, info.CRC, info.file_size, stored,
                                dtype, tuple(shape), header, fortran))
    return entries


def _npy_header(stored: bytes, method: int) -> tuple[np.dtype, tuple[int, ...], int, bool]:
    """dtype, shape, header length and Fortran order from the start of a stored ``.npy`` entry,
    inflating only what the header needs."""
    peek = _HEADER_PEEK
    while True:
        if method == zipfile.ZIP_DEFLATED:
            head = zlib.decompressobj(-15).decompress(stored, peek)
        else:
            head = stored[:peek]
        if head[:6] != b"\x93NUMPY" or len(head) < 12:
            raise ValueError("no .npy magic")
        major = head[6]
        if major == 1:
            (length,), start = struct.unpack("<H", head[8:10]), 10
        elif major in (2, 3):
            (length,), start = struct.unpack("<I", head[8:12]), 12
        else:
            raise ValueError(f"unknown .npy version {major}")
        if start + length <= len(head) or len(head) < peek:
            break
        peek = start + length  # a long header (structured dtype): read exactly as much as it needs
    text = head[start:start + length]
    if len(text) != length:
        raise ValueError("header runs past the end of the entry")
    dtype, shape, fortran = _parse_header(text.decode("latin1" if major < 3 else "utf8"))
    return dtype, shape, start + length, fortran


@functools.lru_cache(maxsize=4096)
def _parse_header(text: str) -> tuple[np.dtype, tuple[int, ...], bool]:
    # Headers repeat across samples (same dtype and shape); numpy's own parser runs ast.literal_eval
    # each time, which is most of the cost of re-packing a label file.
    d = ast.literal_eval(text)
    if not isinstance(d, dict) or not {"descr", "fortran_order", "shape"} <= set(d):
        raise ValueError(f"malformed .npy header {text!r}")
    shape = tuple(int(v) for v in d["shape"])
    return np.lib.format.descr_to_dtype(d["descr"]), shape, bool(d["fortran_order"])


def npz_arrays(data: bytes, names: Optional[Collection[str]] = None) -> dict[str, np.ndarray]:
    """The arrays of ``.npz`` bytes, each inflated in one call.

    Unlike ``np.load`` this does not CRC the inflated data (about 0.5 ms per MB): callers check the
    whole member's bytes first (the reader compares them with the CRC-32 in ``meta.json``).
    The arrays are read-only views of the inflated bytes. ``names``: inflate only these entries
    (None: all).

    Raises:
        ValueError: not a valid ``.npz`` of plain arrays, or an entry that inflates to the wrong size.
    """
    out = {}
    for e in read_npz_entries(data):
        if names is not None and e.name not in names:
            continue
        try:
            raw = zlib.decompress(e.data, -15, e.size) if e.method == zipfile.ZIP_DEFLATED else e.data
        except zlib.error as exc:
            raise ValueError(f"entry {e.name!r} does not inflate: {exc}") from None
        count = int(np.prod(e.shape, dtype=np.int64))
        if len(raw) != e.size or e.header_bytes + count * e.dtype.itemsize != e.size:
            raise ValueError(f"entry {e.name!r} holds {len(raw)} bytes, its header needs "
                             f"{e.header_bytes + count * e.dtype.itemsize}")
        arr = np.frombuffer(raw, e.dtype, count=count, offset=e.header_bytes)
        out[e.name] = arr.reshape(e.shape, order="F" if e.fortran else "C")
    return out


def npz_headers(data: bytes) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """Name -> (dtype, shape) of every array in ``.npz`` bytes (see :func:`read_npz_entries`)."""
    return {e.name: (e.dtype, e.shape) for e in read_npz_entries(data)}
