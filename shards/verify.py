"""``gaussianad-data verify S``: re-read every shard and check it against the manifest and the schema.

Per shard: the file exists with the recorded size and SHA-256; the tar parses; every sample
decodes through the reader's own :func:`~shards.reader.decode_sample` (schema version, members,
CRC-32s, array dtypes and shapes against the manifest's grid, flags backed by data) and its JPEGs
decode with OpenCV at full size; samples come in the recorded order, at the recorded byte offsets
and sizes, with the recorded flags and cameras. Per folder: the Parquet file agrees with the JSON,
the recorded counts add up, and no shard file is there that the manifest does not list.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.supervision import SUPERVISION_FLAGS
from shards.manifest import MANIFEST_JSON, MANIFEST_PARQUET, ShardEntry, ShardManifest
from shards.reader import decode_images, decode_sample
from shards.remote import (
    RetryPolicy,
    fsspec_filesystem,
    is_http,
    is_url,
    join,
    manifest_location,
    open_location,
    parent,
    read_bytes,
    redact,
    retrying,
)
from shards.schema import SUPPORTED_SCHEMA_VERSIONS

__all__ = ["VerifyProblem", "VerifyReport", "verify_shards", "verify_shard"]


@dataclass(frozen=True)
class VerifyProblem:
    """One thing wrong: the shard (file name, or the manifest), the sample token if known, what."""

    shard: str
    sample: Optional[str]
    message: str

    def describe(self) -> str:
        return f"{self.shard}" + (f" sample {self.sample}" if self.sample else "") + f": {self.message}"


@dataclass(frozen=True)
class VerifyReport:
    """Result of :func:`verify_shards`; ``ok`` when no problem was found."""

    folder: str
    shards_checked: int
    samples_checked: int
    problems: tuple[VerifyProblem, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    def describe(self) -> str:
        head = (f"{'OK' if self.ok else 'FAILED'}: {self.shards_checked} shards, {self.samples_checked} samples "
                f"checked in {self.folder}, {len(self.problems)} problems")
        return "\n".join([head] + ["  " + p.describe() for p in self.problems])


def verify_shards(folder: Path | str, workers: int = 1, images: bool = True, progress: bool = True) -> VerifyReport:
    """Check every shard a manifest lists, and the manifest itself.

    Args:
        folder: the shard folder (or its ``manifest.json``), a path or a URL (see :mod:`shards.remote`).
        workers: processes checking shards in parallel.
        images: decode every JPEG (the slow part, about 45 ms per six-camera sample and core).
        progress: show a progress bar.
    Returns:
        The report (problems name shard and sample); it does not raise for bad shards.
    Raises:
        DataError: no readable manifest.
    """
    found = manifest_location(folder, MANIFEST_JSON)
    folder = parent(found)
    manifest = ShardManifest.load(found)
    problems = list(_check_manifest(folder, manifest))
    if manifest.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
        problems.append(VerifyProblem(MANIFEST_JSON, None, f"schema version {manifest.schema_version} is not one "
                                                           "this code reads"))
        return VerifyReport(redact(folder), 0, 0, tuple(problems))
    shards = manifest.shards
    jobs = [(join(folder, sh.name), sh, manifest.grid, images) for sh in shards]
    bar = tqdm(total=len(jobs), desc="verify", unit="shard", disable=not progress)
    samples = 0
    if workers <= 1 or len(jobs) <= 1:
        results = []
        for job in jobs:
            results.append(verify_shard(*job))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            results = []
            for r in pool.map(_verify_job, jobs):
                results.append(r)
                bar.update(1)
    bar.close()
    for n, found in results:
        samples += n
        problems.extend(found)
    return VerifyReport(redact(folder), len(jobs), samples, tuple(problems))


def _verify_job(job: tuple) -> tuple[int, list[VerifyProblem]]:
    return verify_shard(*job)


def verify_shard(path: Path | str, entry: ShardEntry, grid: Optional[GridSpec],
                 images: bool = True) -> tuple[int, list[VerifyProblem]]:
    """Check one shard file (a path or a URL) against its manifest entry, in one pass over its bytes.

    A remote shard whose connection drops is read again from its start, as
    :class:`~shards.remote.RetryPolicy` allows.

    Returns:
        ``(samples read, problems)``.
    """
    policy = RetryPolicy.from_env()
    try:
        return retrying(path, lambda: _verify_once(path, entry, grid, images, policy.timeout_s), policy)
    except DataError as exc:
        if exc.kind == "missing_shards":
            return 0, [VerifyProblem(entry.name, None, "shard file is missing")]
        return 0, [VerifyProblem(entry.name, None, exc.message)]


def _verify_once(path: Path | str, entry: ShardEntry, grid: Optional[GridSpec], images: bool,
                 timeout_s: float) -> tuple[int, list[VerifyProblem]]:
    """One read of the shard; a transport fault propagates (to be retried), anything else is a problem."""
    name = entry.name
    problems: list[VerifyProblem] = []
    expected = list(entry.samples)
    seen = 0
    with open_location(path, timeout_s) as f:
        stream = _Hashing(f)
        try:
            for offset, raw in _raw_samples(stream, redact(path)):
                key = raw["__key__"]
                want = expected[seen] if seen < len(expected) else None
                seen += 1
                if want is None:
                    problems.append(VerifyProblem(name, key, "sample is not in the manifest"))
                    continue
                if key != want.token:
                    problems.append(VerifyProblem(name, key, f"found at position {seen - 1}, where the manifest "
                                                             f"has {want.token}"))
                    continue
                if offset != want.offset:
                    problems.append(VerifyProblem(name, key, f"starts at byte {offset}, manifest says {want.offset}"))
                problems.extend(_check_sample(name, raw, want, seen - 1, len(expected), grid, images))
        except (tarfile.TarError, EOFError) as exc:
            at = expected[seen].token if seen < len(expected) else None
            problems.append(VerifyProblem(name, at, f"tar cannot be read past sample {seen}: {exc}"))
        stream.drain()
    if stream.size != entry.bytes:
        problems.insert(0, VerifyProblem(name, None, f"shard has {stream.size} bytes, the manifest says "
                                                     f"{entry.bytes} (truncated or rewritten)"))
    digest = stream.hexdigest()
    if digest != entry.sha256:
        problems.insert(1 if stream.size != entry.bytes else 0,
                        VerifyProblem(name, None, f"SHA-256 {digest[:16]}... differs from the manifest's "
                                                  f"{entry.sha256[:16]}..."))
    if seen < len(expected):
        missing = expected[seen].token
        problems.append(VerifyProblem(name, missing, f"shard holds {seen} samples, the manifest {len(expected)}; "
                                                     "this is the first one missing"))
    return seen, problems


def _check_sample(name: str, raw: dict, want, position: int, count: int, grid: Optional[GridSpec],
                  images: bool) -> list[VerifyProblem]:
    """One sample against the reader's checks and its manifest entry."""
    key = raw["__key__"]
    try:
        sample = decode_sample(raw, grid)
        if images:
            decode_images(sample)
    except DataError as exc:
        return [VerifyProblem(name, key, exc.message)]
    problems = []
    m = sample.meta
    if m.shard_position != position or m.shard_last != (position == count - 1):
        problems.append(VerifyProblem(name, key, f"meta.json says position {m.shard_position} "
                                                 f"(last={m.shard_last}); it is {position} of {count}"))
    if sample.supervision.as_tuple() != want.supervision:
        problems.append(VerifyProblem(name, key, "supervision flags differ from the manifest"))
    if m.cameras != want.cameras or m.scene != want.scene or m.timestamp != want.timestamp:
        problems.append(VerifyProblem(name, key, "cameras, scene or timestamp differ from the manifest"))
    return problems


class _Hashing(io.RawIOBase):
    """A read-through stream that counts and hashes (SHA-256) every byte read."""

    def __init__(self, f) -> None:
        super().__init__()
        self._f = f
        self._h = hashlib.sha256()
        self.size = 0

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        data = self._f.read(len(buffer))
        n = len(data)
        buffer[:n] = data
        self._h.update(data)
        self.size += n
        return n

    def drain(self) -> None:
        """Read (and hash) what the tar reader left: the end-of-archive blocks and any trailing bytes."""
        while self.readinto(bytearray(1 << 22)):
            pass

    def hexdigest(self) -> str:
        return self._h.hexdigest()


def _raw_samples(stream, url: str):
    """``(offset of first header, raw webdataset-style dict)`` per sample of a tar read as a stream,
    grouping members as webdataset does."""
    current: Optional[dict] = None
    offset = 0
    with tarfile.open(fileobj=stream, mode="r|") as tar:
        for info in tar:
            if not info.isfile():
                continue
            key, _, member = info.name.partition(".")
            f = tar.extractfile(info)
            data = f.read() if f is not None else b""
            if len(data) != info.size:
                raise tarfile.ReadError(f"member {info.name} is truncated")
            if current is None or current["__key__"] != key:
                if current is not None:
                    yield offset, current
                current = {"__key__": key, "__url__": url}
                offset = info.offset
            if member in current:
                raise tarfile.ReadError(f"member {info.name} appears twice")
            current[member] = data
    if current is not None:
        yield offset, current


def _check_manifest(folder: str, manifest: ShardManifest) -> list[VerifyProblem]:
    problems = []
    doc = json.loads(read_bytes(join(folder, MANIFEST_JSON)))
    recorded_flags = list(doc["supervision_flags"])  # an older manifest records a prefix of SUPERVISION_FLAGS
    for split in manifest.splits:
        recorded = doc["splits"][split.name]
        if recorded.get("num_samples") != split.num_samples:
            problems.append(VerifyProblem(MANIFEST_JSON, None, f"split {split.name} records "
                                          f"{recorded.get('num_samples')} samples, its shards list {split.num_samples}"))
        if recorded.get("supervision_counts") != dict(zip(recorded_flags, split.supervision_counts)):
            problems.append(VerifyProblem(MANIFEST_JSON, None, f"split {split.name}: supervision counts disagree "
                                                               "with its samples"))
        for sh, rec in zip(split.shards, recorded["shards"]):
            if rec.get("num_samples") != len(sh.samples) or \
                    rec.get("supervision_counts") != dict(zip(recorded_flags, sh.supervision_counts)):
                problems.append(VerifyProblem(sh.name, None, "recorded counts disagree with its samples"))
    listed = {sh.name for sh in manifest.shards}
    for name in _tar_names(folder):
        if name not in listed:
            problems.append(VerifyProblem(name, None, "shard file is not in the manifest"))
    problems.extend(_check_parquet(folder, manifest, recorded_flags))
    return problems


def _tar_names(folder: str) -> list[str]:
    """The ``.tar`` files in ``folder``: on disk, or through fsspec; an HTTP folder cannot be listed (none)."""
    if not is_url(folder):
        return sorted(p.name for p in Path(folder).glob("*.tar"))
    if is_http(folder):
        return []
    fs, path = fsspec_filesystem(folder)
    return sorted(p.rsplit("/", 1)[-1] for p in fs.glob(path.rstrip("/") + "/*.tar"))


def _check_parquet(folder: str, manifest: ShardManifest, recorded_flags: list[str]) -> list[VerifyProblem]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        data = read_bytes(join(folder, MANIFEST_PARQUET))
    except DataError as exc:
        return [VerifyProblem(MANIFEST_PARQUET, None, "missing" if exc.kind == "missing_shards" else exc.message)]
    try:
        table = pq.read_table(pa.BufferReader(data)).to_pydict()
    except Exception as exc:  # pyarrow raises several unrelated types for a damaged file
        return [VerifyProblem(MANIFEST_PARQUET, None, f"cannot be read: {exc}")]
    unrecorded = {f"supervision_{f}" for f in SUPERVISION_FLAGS if f not in recorded_flags}
    expected = {k: v for k, v in manifest.parquet_table().to_pydict().items() if k not in unrecorded}
    if table != expected:
        return [VerifyProblem(MANIFEST_PARQUET, None, "disagrees with manifest.json")]
    return []
