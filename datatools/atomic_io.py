"""Atomic, byte-deterministic file writing (label store, synthetic truth).

Every file is written to a hidden temporary name in its target folder and renamed into place
(``os.replace`` is atomic on POSIX), so a killed run leaves either the old file, the new one, or a
stray temporary that :func:`remove_stale_temporaries` cleans up. ``np.savez_compressed`` stamps
each member with the current time; :func:`npz_bytes` writes the same zip layout (one ``<name>.npy``
member per array, deflated) with a fixed timestamp, by :mod:`datatools.npz` (the shards' writer), so
equal arrays give equal bytes and ``np.load(..., allow_pickle=False)`` reads them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from datatools.npz import arrays_to_npz, encode_array

__all__ = ["write_bytes_atomic", "npz_bytes", "npy_bytes", "write_npz_atomic", "write_npy_atomic",
           "write_json_atomic", "json_bytes", "remove_stale_temporaries", "TMP_MARKER"]

TMP_MARKER = ".tmp-"
"""Temporary files are named ``.<final name>.tmp-<pid>`` beside their target."""


def write_bytes_atomic(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename; creates parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}{TMP_MARKER}{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def npy_bytes(array: np.ndarray) -> bytes:
    """The ``.npy`` encoding of ``array`` (no pickle: object arrays are refused)."""
    return encode_array("array", array).data


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A deterministic compressed ``.npz`` of ``arrays`` (members in the given order)."""
    return arrays_to_npz(list(arrays.items()), compress=True)


def json_bytes(obj: object) -> bytes:
    """Stable JSON encoding (sorted keys, two-space indent, trailing newline)."""
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()


def write_npz_atomic(path: Path | str, arrays: dict[str, np.ndarray]) -> None:
    """Atomically write a deterministic ``.npz`` (see :func:`npz_bytes`)."""
    write_bytes_atomic(path, npz_bytes(arrays))


def write_npy_atomic(path: Path | str, array: np.ndarray) -> None:
    """Atomically write one array as ``.npy``."""
    write_bytes_atomic(path, npy_bytes(array))


def write_json_atomic(path: Path | str, obj: object) -> None:
    """Atomically write ``obj`` as stable JSON (see :func:`json_bytes`)."""
    write_bytes_atomic(path, json_bytes(obj))


def remove_stale_temporaries(folder: Path | str) -> int:
    """Delete temporaries left by a killed writer anywhere under ``folder``; returns how many."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    n = 0
    for p in folder.rglob(f".*{TMP_MARKER}*"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n
