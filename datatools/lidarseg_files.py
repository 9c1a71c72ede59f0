"""The lidarseg table against its label files, and a view of a dataroot the devkit accepts when
some files are missing.

The devkit (``NuScenes.__init__``) counts the ``.bin`` files of ``<dataroot>/lidarseg/<version>/``
and stops when the count differs from the records of ``<version>/lidarseg.json`` ("there are 9
label files but 10 lidarseg records"): one missing (or one stray) file refuses the whole dataroot.
:func:`lidarseg_file_report` says which files are missing and which are stray;
:func:`devkit_view` builds a folder of symbolic links to the dataroot whose ``lidarseg.json``
lists only the records whose file exists (and whose ``lidarseg/<version>/`` holds only those
files), so the devkit loads it; the samples whose file is missing then build without lidarseg,
each reported.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from datatools.errors import DataError

__all__ = ["LidarsegFiles", "lidarseg_file_report", "devkit_view", "DEVKIT_VIEW_ROOT"]

DEVKIT_VIEW_ROOT = Path(tempfile.gettempdir()) / "gaussianad-devkit-views"
"""Where :func:`devkit_view` keeps its views (one folder per dataroot, version, set of missing files and
``lidarseg.json``)."""


@dataclass(frozen=True)
class LidarsegFiles:
    """The lidarseg records of a version against the files beside them.

    Attributes:
        records: number of records in ``<version>/lidarseg.json`` (0 when there is no table).
        files: number of ``.bin`` files in ``lidarseg/<version>/``.
        missing: ``(sample_data token, file relative to the dataroot)`` of each record whose file is
            absent, in table order.
        stray: ``.bin`` files of the folder that no record names, relative to the dataroot, sorted.
        has_table: whether ``<version>/lidarseg.json`` exists.
    """

    records: int
    files: int
    missing: tuple[tuple[str, str], ...]
    stray: tuple[str, ...]
    has_table: bool

    @property
    def devkit_refuses(self) -> bool:
        """True when ``NuScenes()`` stops on this dataroot (its file count differs from the records)."""
        return self.has_table and self.records != self.files

    def devkit_message(self) -> str:
        """The devkit's own message for this dataroot (empty when it loads)."""
        if not self.devkit_refuses:
            return ""
        return f"Error: there are {self.files} label files but {self.records} lidarseg records."


def _records(dataroot: Path, version: str) -> list[dict]:
    path = dataroot / version / "lidarseg.json"
    try:
        records = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"lidarseg table is unreadable: {exc}", path, kind="bad_table") from None
    if not isinstance(records, list) or any(not isinstance(r, dict) or "filename" not in r for r in records):
        raise DataError("lidarseg table is not a list of records with a filename", path, kind="bad_table")
    return records


def lidarseg_file_report(dataroot: Path | str, version: str) -> LidarsegFiles:
    """Compare ``<version>/lidarseg.json`` with ``lidarseg/<version>/*.bin``.

    Raises:
        DataError: the table exists but is not valid JSON or not a list of records.
    """
    dataroot = Path(dataroot)
    if not (dataroot / version / "lidarseg.json").is_file():
        return LidarsegFiles(0, 0, (), (), False)
    records = _records(dataroot, version)
    folder = dataroot / "lidarseg" / version
    present = {f"lidarseg/{version}/{p.name}" for p in folder.iterdir() if p.name.endswith(".bin")} \
        if folder.is_dir() else set()
    named = {r["filename"] for r in records}
    missing = tuple((str(r.get("sample_data_token", "")), r["filename"]) for r in records
                    if r["filename"] not in present)
    return LidarsegFiles(len(records), len(present), missing, tuple(sorted(present - named)), True)


def devkit_view(dataroot: Path | str, version: str, report: LidarsegFiles) -> Path:
    """A dataroot of symbolic links the devkit loads although lidarseg files are missing or stray.

    Every entry of ``dataroot`` is linked, except ``<version>/`` (a folder linking each table but
    ``lidarseg.json``, which is a copy keeping only the records whose file exists) and
    ``lidarseg/`` (``lidarseg/<version>/`` links only those files). Built once per dataroot,
    version, set of missing files and state of ``lidarseg.json``, atomically (concurrent workers
    share it).

    Returns:
        The view's root, to pass to ``NuScenes(dataroot=...)``; file paths of the project keep the
        real dataroot.
    """
    dataroot = Path(dataroot).resolve()
    table = (dataroot / version / "lidarseg.json").stat()
    key = json.dumps([str(dataroot), version, report.missing, report.stray, table.st_size, table.st_mtime_ns])
    view = DEVKIT_VIEW_ROOT / hashlib.sha256(key.encode()).hexdigest()[:16]
    if (view / version / "lidarseg.json").is_file():
        return view
    DEVKIT_VIEW_ROOT.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".view-", dir=DEVKIT_VIEW_ROOT))
    try:
        for entry in dataroot.iterdir():
            if entry.name not in (version, "lidarseg"):
                os.symlink(entry, tmp / entry.name)
        (tmp / version).mkdir()
        for table in (dataroot / version).iterdir():
            if table.name != "lidarseg.json":
                os.symlink(table, tmp / version / table.name)
        missing = {f for _, f in report.missing}
        kept = [r for r in _records(dataroot, version) if r["filename"] not in missing]
        (tmp / "lidarseg" / version).mkdir(parents=True)
        for rec in kept:
            os.symlink(dataroot / rec["filename"], tmp / rec["filename"])
        (tmp / version / "lidarseg.json").write_text(json.dumps(kept))
        try:
            os.rename(tmp, view)
        except OSError:  # another process made it first
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return view
