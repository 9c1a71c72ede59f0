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

    folder: Path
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
        folder: the shard folder (or its ``manifest.json``).
        workers: processes checking shards in parallel.
        images: decode every JPEG (the slow part, about 45 ms per six-camera sample and core).
        progress: show a progress bar.
    Returns:
        The report (problems name shard and sample); it does not raise for bad shards.
    Raises:
        DataError: no readable manifest.
    """
    folder = Path(folder)
    if folder.name == MANIFEST_JSON:
        folder = folder.parent
    manifest = ShardManifest.load(folder)
    problems = list(_check_manifest(folder, manifest))
    if manifest.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
        problems.append(VerifyProblem(MANIFEST_JSON, None, f"schema version {manifest.schema_version} is not one "
                                                           "this code reads"))
        return VerifyReport(folder, 0, 0, tuple(problems))
    shards = manifest.shards
    jobs = [(folder / sh.name, sh, manifest.grid, images) for sh in shards]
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
    return VerifyReport(folder, len(jobs), samples, tuple(problems))


def _verify_job(job: tuple) -> tuple[int, list[VerifyProblem]]:
    return verify_shard(*job)


def verify_shard(path: Path, entry: ShardEntry, grid: Optional[GridSpec],
                 images: bool = True) -> tuple[int, list[VerifyProblem]]:
    """Check one shard file against its manifest entry.

    Returns:
        ``(samples read, problems)``.
    """
    name = entry.name
    problems: list[VerifyProblem] = []
    if not path.is_file():
        return 0, [VerifyProblem(name, None, "shard file is missing")]
    size = path.stat().st_size
    if size != entry.bytes:
        problems.append(VerifyProblem(name, None, f"shard has {size} bytes, the manifest says {entry.bytes} "
                                                  "(truncated or rewritten)"))
    digest = _sha256(path)
    if digest != entry.sha256:
        problems.append(VerifyProblem(name, None, f"SHA-256 {digest[:16]}... differs from the manifest's "
                                                  f"{entry.sha256[:16]}..."))
    expected = list(entry.samples)
    seen = 0
    try:
        for offset, raw in _raw_samples(path):
            key = raw["__key__"]
            want = expected[seen] if seen < len(expected) else None
            seen += 1
            if want is None:
                problems.append(VerifyProblem(name, key, "sample is not in the manifest"))
                continue
            if key != want.token:
                problems.append(VerifyProblem(name, key, f"found at position {seen - 1}, where the manifest has "
                                                         f"{want.token}"))
                continue
            if offset != want.offset:
                problems.append(VerifyProblem(name, key, f"starts at byte {offset}, manifest says {want.offset}"))
            try:
                sample = decode_sample(raw, grid)
                if images:
                    decode_images(sample)
            except DataError as exc:
                problems.append(VerifyProblem(name, key, exc.message))
                continue
            m = sample.meta
            if m.shard_position != seen - 1 or m.shard_last != (seen == len(expected)):
                problems.append(VerifyProblem(name, key, f"meta.json says position {m.shard_position} "
                                                         f"(last={m.shard_last}); it is {seen - 1} of {len(expected)}"))
            if sample.supervision.as_tuple() != want.supervision:
                problems.append(VerifyProblem(name, key, "supervision flags differ from the manifest"))
            if m.cameras != want.cameras or m.scene != want.scene or m.timestamp != want.timestamp:
                problems.append(VerifyProblem(name, key, "cameras, scene or timestamp differ from the manifest"))
    except (tarfile.TarError, OSError, EOFError) as exc:
        at = expected[seen].token if seen < len(expected) else None
        problems.append(VerifyProblem(name, at, f"tar cannot be read past sample {seen}: {exc}"))
    if seen < len(expected):
        missing = expected[seen].token
        problems.append(VerifyProblem(name, missing, f"shard holds {seen} samples, the manifest {len(expected)}; "
                                                     "this is the first one missing"))
    return seen, problems


def _raw_samples(path: Path):
    """``(offset of first header, raw webdataset-style dict)`` per sample, grouping members as webdataset does."""
    current: Optional[dict] = None
    offset = 0
    with tarfile.open(path, "r:") as tar:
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
                current = {"__key__": key, "__url__": str(path)}
                offset = info.offset
            if member in current:
                raise tarfile.ReadError(f"member {info.name} appears twice")
            current[member] = data
    if current is not None:
        yield offset, current


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def _check_manifest(folder: Path, manifest: ShardManifest) -> list[VerifyProblem]:
    problems = []
    doc = json.loads((folder / MANIFEST_JSON).read_text())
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
    for path in sorted(folder.glob("*.tar")):
        if path.name not in listed:
            problems.append(VerifyProblem(path.name, None, "shard file is not in the manifest"))
    problems.extend(_check_parquet(folder, manifest, recorded_flags))
    return problems


def _check_parquet(folder: Path, manifest: ShardManifest, recorded_flags: list[str]) -> list[VerifyProblem]:
    path = folder / MANIFEST_PARQUET
    if not path.is_file():
        return [VerifyProblem(MANIFEST_PARQUET, None, "missing")]
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path).to_pydict()
    except Exception as exc:  # pyarrow raises several unrelated types for a damaged file
        return [VerifyProblem(MANIFEST_PARQUET, None, f"cannot be read: {exc}")]
    unrecorded = {f"supervision_{f}" for f in SUPERVISION_FLAGS if f not in recorded_flags}
    expected = {k: v for k, v in manifest.parquet_table().to_pydict().items() if k not in unrecorded}
    if table != expected:
        return [VerifyProblem(MANIFEST_PARQUET, None, "disagrees with manifest.json")]
    return []
