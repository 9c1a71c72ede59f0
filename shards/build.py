"""``gaussianad-data shard``: plan a split, write its shards (in parallel, resumably), write the manifest.

Resume: after each shard, ``S/.progress-<split>.json`` records it (name, fingerprint of its inputs,
SHA-256, samples) atomically. A rerun plans again, keeps every shard whose fingerprint and file
checksum match the record, and writes only the rest, so a killed run resumes where it stopped and
ends with the same bytes as an uninterrupted one. Several splits can share one folder
(``S/train-*.tar``, ``S/val-*.tar``); the manifest lists each.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

from tqdm import tqdm

from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID
from datatools.nuscenes_source import NuScenesSource
from datatools.supervision import SUPERVISION_FLAGS
from shards.label_store import open_label_store
from shards.manifest import (
    MANIFEST_JSON,
    MANIFEST_PARQUET,
    LabelInfo,
    Problem,
    ShardManifest,
    SourceInfo,
    SplitEntry,
    problem_to_dict,
    shard_entry_from_dict,
    shard_entry_to_dict,
    write_json_atomic,
)
from shards.plan import ShardLimits, ShardPlan, plan_shards
from shards.remote import is_url
from shards.schema import SCHEMA_VERSION
from shards.writer import ShardResult, write_shard

__all__ = ["ShardConfig", "ShardSummary", "write_shards"]


@dataclass(frozen=True)
class ShardConfig:
    """Options of ``gaussianad-data shard``.

    Attributes:
        dataroot, version: the nuScenes-format source.
        labels: the label store folder, or None for shards of images and calibration only.
        out: the shard folder ``S``, or the URL of an fsspec location that can be written (a bucket,
            ``file://``: :mod:`shards.publish`).
        split: split name (devkit or the dataroot's ``splits.json``); None = every scene, named ``all``.
        limits: when to close a shard.
        workers: processes writing shards in parallel (each writes whole shards).
        strict: stop at the first bad input instead of skipping / noting it.
        overwrite: replace shards of a different origin (or of this split) already in ``out``.
        fsync: flush each shard to disk before making it visible.
        progress: show progress bars.
    """

    dataroot: Path
    version: str
    labels: Optional[Path]
    out: Union[Path, str]
    split: Optional[str] = None
    limits: ShardLimits = ShardLimits()
    workers: int = 1
    strict: bool = False
    overwrite: bool = False
    fsync: bool = True
    progress: bool = True


@dataclass(frozen=True)
class ShardSummary:
    """What a run did.

    Attributes:
        out: the shard folder. split: the split written.
        shards_written, shards_reused: shards written now / kept from an earlier run.
        num_samples, num_bytes: in the split's shards.
        supervision_counts: samples per flag, SUPERVISION_FLAGS order.
        problems: every sample skipped or noted.
        seconds: wall time of the whole run; write_seconds: of the shard writing alone.
    """

    out: Union[Path, str]
    split: str
    shards_written: int
    shards_reused: int
    num_samples: int
    num_bytes: int
    supervision_counts: tuple[int, ...]
    problems: tuple[Problem, ...]
    seconds: float
    write_seconds: float

    def describe(self) -> str:
        """A few human-readable lines for the command line."""
        lines = [f"{self.split}: {self.shards_written + self.shards_reused} shards "
                 f"({self.shards_written} written, {self.shards_reused} kept), {self.num_samples} samples, "
                 f"{self.num_bytes / 1e6:.1f} MB in {self.seconds:.1f} s -> {self.out}"]
        lines.append("supervision: " + ", ".join(f"{f} {n}" for f, n in zip(SUPERVISION_FLAGS, self.supervision_counts)))
        skipped = [p for p in self.problems if p.action == "skipped"]
        lines.append(f"problems: {len(skipped)} samples skipped, {len(self.problems) - len(skipped)} noted")
        lines += ["  " + p.describe() for p in self.problems[:20]]
        if len(self.problems) > 20:
            lines.append(f"  ... and {len(self.problems) - 20} more (see {MANIFEST_JSON})")
        return "\n".join(lines)


def write_shards(config: ShardConfig) -> ShardSummary:
    """Shard one split of a dataroot and its label store into ``config.out``.

    Returns:
        A summary; the manifest is in ``config.out`` (written last, when it is a URL).
    Raises:
        DataError: bad dataroot, label store or split; ``out`` holding shards of another origin
            (without ``overwrite``); with ``strict``, the first bad input.
    """
    if is_url(config.out):
        from shards.publish import publish_shards

        return publish_shards(config)
    t0 = time.perf_counter()
    out = Path(config.out).resolve()
    if out.exists() and not out.is_dir():
        raise DataError("output path exists and is not a folder", out, kind="bad_output")
    out.mkdir(parents=True, exist_ok=True)
    source = NuScenesSource(config.dataroot, config.version)
    labels = open_label_store(config.labels) if config.labels is not None else None
    grid = labels.grid if labels is not None else DEFAULT_GRID
    manifest = ShardManifest(
        SCHEMA_VERSION, grid, SourceInfo(str(source.dataroot), source.version),
        None if labels is None else LabelInfo(str(labels.root), labels.code_version, labels.parameters))
    plan = plan_shards(source, config.split, labels, grid, config.limits, config.strict, config.progress)
    manifest = _merge_existing(out, manifest, plan.split, config.overwrite)

    for stale in out.glob(f".{plan.split}-*.tar.tmp"):
        stale.unlink()
    progress_path = out / f".progress-{plan.split}.json"
    done = _reusable(out, plan.shards, _read_progress(progress_path))
    wanted = {p.name for p in plan.shards}
    for path in out.iterdir():
        if re.fullmatch(rf"{re.escape(plan.split)}-\d{{6}}\.tar", path.name) and path.name not in wanted:
            path.unlink()  # left by an earlier, larger plan of this split

    todo = [p for p in plan.shards if p.name not in done]
    t1 = time.perf_counter()
    bar = tqdm(total=sum(len(p.samples) for p in todo), desc=f"shard {plan.split}", unit="sample",
               disable=not config.progress)

    def record(result: ShardResult) -> None:
        done[result.entry.name] = result
        _write_progress(progress_path, done)

    if config.workers <= 1 or len(todo) <= 1:
        for p in todo:
            record(write_shard(p, out, grid, config.strict, config.fsync, on_sample=lambda: bar.update(1)))
    else:
        _write_parallel(todo, out, grid, config, bar, record)
    bar.close()
    t2 = time.perf_counter()

    results = [done[p.name] for p in plan.shards]
    problems = tuple(Problem.from_error(e, "skipped") for e in plan.problems)
    problems += tuple(pr for r in results for pr in r.problems)
    entry = SplitEntry(plan.split, plan.num_scenes, tuple(r.entry for r in results), problems)
    manifest = manifest.with_split(entry)
    manifest.write(out)
    return ShardSummary(out, plan.split, len(todo), len(plan.shards) - len(todo), entry.num_samples,
                        sum(r.entry.bytes for r in results), entry.supervision_counts, problems,
                        time.perf_counter() - t0, t2 - t1)


def _write_parallel(todo: list[ShardPlan], out: Path, grid, config: ShardConfig, bar: tqdm, record) -> None:
    with ProcessPoolExecutor(max_workers=min(config.workers, len(todo))) as pool:
        futures: dict[Future, ShardPlan] = {
            pool.submit(write_shard, p, out, grid, config.strict, config.fsync): p for p in todo}
        pending = set(futures)
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_EXCEPTION)
                for fut in finished:
                    result = fut.result()  # re-raises a worker's DataError (strict) here
                    record(result)
                    bar.update(len(futures[fut].samples))
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _merge_existing(out: Path, manifest: ShardManifest, split: str, overwrite: bool) -> ShardManifest:
    """The manifest to extend: the folder's own when it has the same origin, else a fresh one."""
    path = out / MANIFEST_JSON
    if not path.is_file():
        return manifest
    try:
        existing = ShardManifest.load(path)
    except DataError:
        if not overwrite:
            raise
        existing = None
    if existing is not None and existing.same_origin(manifest):
        return existing
    if not overwrite:
        raise DataError("the output folder holds shards of another dataroot, label store, grid or schema; "
                        "use another folder or --overwrite", path, kind="bad_output")
    # Overwrite: forget every split of the other origin, with its files and progress records.
    if existing is not None:
        for sh in existing.shards:
            (out / sh.name).unlink(missing_ok=True)
    for p in out.glob(".progress-*.json"):
        p.unlink()
    for name in (MANIFEST_JSON, MANIFEST_PARQUET):
        (out / name).unlink(missing_ok=True)
    return manifest


def _read_progress(path: Path) -> dict[str, ShardResult]:
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
        return {name: ShardResult(shard_entry_from_dict(d["entry"]), str(d["fingerprint"]),
                                  tuple(Problem(**p) for p in d["problems"]))
                for name, d in doc["shards"].items()}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        return {}  # an unreadable record only costs rewriting the shards


def _write_progress(path: Path, done: dict[str, ShardResult]) -> None:
    doc = {"shards": {name: {"fingerprint": r.fingerprint, "entry": shard_entry_to_dict(r.entry),
                             "problems": [problem_to_dict(p) for p in r.problems]} for name, r in sorted(done.items())}}
    write_json_atomic(path, doc)


def _reusable(out: Path, plans: tuple[ShardPlan, ...], recorded: dict[str, ShardResult]) -> dict[str, ShardResult]:
    keep = {}
    for p in plans:
        r = recorded.get(p.name)
        path = out / p.name
        if r is None or r.fingerprint != p.fingerprint or not path.is_file() or path.stat().st_size != r.entry.bytes:
            continue
        if _file_sha256(path) == r.entry.sha256:
            keep[p.name] = r
    return keep


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()

