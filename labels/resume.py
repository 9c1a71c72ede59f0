"""What makes a finished scene of a label store reusable, and who may write the store.

A scene is reused only when its record's build key matches (:func:`labels.scene_task.build_key`),
and that key includes :func:`source_key`: a fingerprint of the label code (every source file of
``labels/`` and of ``datatools/`` outside the synthetic world and the viewers) and of the
dataroot's tables (every ``<version>/*.json``). So labels built by earlier code, or from another
dataset or another revision of the same one, are rebuilt rather than silently reused.

:func:`store_lock` keeps a second ``build-occ`` off a store that is being written (otherwise each
run removes the other's temporary files): an exclusive, non-blocking ``flock`` on
``<out>/.build-occ.lock``, released when the run ends, also when it is killed.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
from pathlib import Path
from typing import Iterator

from datatools.errors import DataError

__all__ = ["code_fingerprint", "tables_fingerprint", "source_key", "store_lock", "LOCK_NAME"]

LOCK_NAME = ".build-occ.lock"
_REPO = Path(__file__).resolve().parents[1]
_CODE_DIRS = ("labels", "datatools")
_NOT_LABEL_CODE = ("datatools/synth", "datatools/viz")


def _digest(paths: list[Path], root: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def code_fingerprint() -> str:
    """16 hex digits over the label code's source files (names and bytes, in sorted order)."""
    files = sorted(p for d in _CODE_DIRS for p in (_REPO / d).rglob("*.py")
                   if not any(p.relative_to(_REPO).as_posix().startswith(x) for x in _NOT_LABEL_CODE))
    return _digest(files, _REPO)


def tables_fingerprint(dataroot: Path | str, version: str) -> str:
    """16 hex digits over the dataroot's table files ``<version>/*.json`` (names and bytes)."""
    folder = Path(dataroot) / version
    return _digest(sorted(folder.glob("*.json")), folder)


def source_key(dataroot: Path | str, version: str) -> str:
    """``code:<fingerprint>+tables:<fingerprint>``, the part of the build key that names its inputs."""
    return f"code:{code_fingerprint()}+tables:{tables_fingerprint(dataroot, version)}"


@contextlib.contextmanager
def store_lock(out: Path | str) -> Iterator[Path]:
    """Hold the exclusive write lock of the label store ``out`` (created) for the ``with`` block.

    Raises:
        DataError: another run holds it.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    with open(path, "a") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataError("another build-occ run is writing this label store (it holds the lock); wait for it "
                            "to finish or use another --out", path, kind="store_locked") from None
        try:
            yield path
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
