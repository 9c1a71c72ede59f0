"""``gaussianad-data shard --out URL``: shards written to an fsspec location (a bucket, ``file://``, ...).

The split is sharded into a local staging folder (under ``$TMPDIR``) by :func:`shards.build.write_shards`,
exactly as on disk, then copied up shard by shard, the Parquet manifest next and ``manifest.json``
last, so a reader that finds the manifest finds every shard it lists. Each file appears under its
final name only when complete: object stores make an upload visible only once it is whole, and
elsewhere (``file://``, ``sftp://``, ...) a file goes up under a hidden temporary name and is then
moved into place. A manifest already at the URL is extended (several splits can share one folder),
and a shard whose bytes are already there (same name, size and SHA-256 in that manifest) is not
sent again. Credentials are the protocol's own (environment, config files); none are stored.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path

from datatools.errors import DataError
from shards.manifest import MANIFEST_JSON, MANIFEST_PARQUET, ShardManifest
from shards.remote import fsspec_filesystem, redact

__all__ = ["publish_shards", "OBJECT_STORES"]

OBJECT_STORES = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "oss", "r2"})
"""Protocols whose uploads become visible only when whole (no temporary name needed)."""


def publish_shards(config):
    """Shard ``config`` (a :class:`shards.build.ShardConfig` whose ``out`` is a URL) into that URL.

    Returns:
        The :class:`shards.build.ShardSummary` of the staged write (its ``out`` is the URL).
    Raises:
        DataError: as :func:`shards.build.write_shards`, fsspec or the protocol's package missing, or
            an upload that fails (naming the file).
    """
    from shards.build import write_shards

    url = str(config.out).rstrip("/")
    fs, root = fsspec_filesystem(url)
    stage = Path(tempfile.mkdtemp(prefix="gaussianad-shards-"))
    try:
        before = _remote_manifest(fs, root)
        if before is not None:
            fs.get_file(f"{root}/{MANIFEST_JSON}", str(stage / MANIFEST_JSON))
        try:
            summary = write_shards(dataclasses.replace(config, out=stage))
        except DataError as exc:
            if exc.path is None or not exc.path.startswith(str(stage)):
                raise
            raise DataError(exc.message, redact(url) + exc.path[len(str(stage)):], exc.sample, exc.kind) from None
        after = ShardManifest.load(stage)
        kept = {sh.name: sh.sha256 for sh in before.shards} if before is not None else {}
        fs.makedirs(root, exist_ok=True)
        sent = 0
        shards = after.split(summary.split).shards
        for sh in shards:
            target = f"{root}/{sh.name}"
            if kept.get(sh.name) == sh.sha256 and _size(fs, target) == sh.bytes:
                continue
            _upload(fs, stage / sh.name, target, url)
            sent += 1
        _upload(fs, stage / MANIFEST_PARQUET, f"{root}/{MANIFEST_PARQUET}", url)
        _upload(fs, stage / MANIFEST_JSON, f"{root}/{MANIFEST_JSON}", url)
        _remove_unlisted(fs, root, after, summary.split)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return dataclasses.replace(summary, out=redact(url), shards_written=sent, shards_reused=len(shards) - sent)


def _remote_manifest(fs, root: str):
    path = f"{root}/{MANIFEST_JSON}"
    if not fs.isfile(path):
        return None
    with fs.open(path, "rb") as f:
        return ShardManifest._parse(f.read(), path)


def _size(fs, path: str) -> int:
    try:
        return int(fs.size(path))
    except (FileNotFoundError, OSError):
        return -1


def _upload(fs, local: Path, target: str, url: str) -> None:
    """``local`` to ``target``, visible under its name only once complete."""
    protocol = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    try:
        if protocol in OBJECT_STORES:
            fs.put_file(str(local), target)
            return
        folder, name = target.rsplit("/", 1)
        tmp = f"{folder}/.{name}.tmp"
        fs.put_file(str(local), tmp)
        fs.mv(tmp, target)
    except OSError as exc:
        raise DataError(f"upload failed: {type(exc).__name__}: {exc}", f"{redact(url)}/{local.name}",
                        kind="bad_output") from exc


def _remove_unlisted(fs, root: str, manifest: ShardManifest, split: str) -> None:
    """Delete shards of ``split`` that an earlier, larger plan left at the URL (after the manifest)."""
    listed = {sh.name for sh in manifest.split(split).shards}
    for path in fs.glob(f"{root}/{split}-[0-9][0-9][0-9][0-9][0-9][0-9].tar"):
        if path.rsplit("/", 1)[-1] not in listed:
            fs.rm(path)
