"""The ``build-occ`` driver: choose scenes, skip finished ones, run the rest, write the manifest.

One task per scene (:mod:`labels.scene_task`), run in this process (``workers=1``), a local process
pool or Ray (:mod:`labels.executors`). A scene counts as finished when its ``scene.json`` exists
with the same build key (configuration fingerprint, exports, keyframe limit) and its label files
are there; everything else is (re)built. The manifest lists every finished scene of the store with
that build key, whichever run built it, so a dataset built in parts has one whole manifest. Labels
do not depend on the number of workers or on the executor, and a run killed at any point and
started again writes the same label files as an uninterrupted one.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from datatools.atomic_io import TMP_MARKER
from datatools.errors import DataError
from datatools.nuscenes_source import NuScenesSource
from labels.config import OccConfig
from labels.executors import EXECUTORS, run_inline, run_process_pool, run_ray
from labels.export_surroundocc import EXPORT_NAME
from labels.manifest import code_version, manifest_dict, read_scene_record, write_manifest
from labels.resume import source_key, store_lock
from labels.scene_task import EXPORTS, SceneResult, SceneTask, build_key, register_source

__all__ = ["BuildSummary", "build_occ", "default_workers"]


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class BuildSummary:
    """What a ``build-occ`` run did.

    Attributes:
        out: the label store root.
        manifest: path of ``manifest.json``.
        scenes: one result per selected scene, in dataset order.
        seconds: wall clock of the whole run.
        workers: worker count used.
        executor: ``process`` or ``ray``.
        strict: whether any problem makes the run fail.
    """

    out: Path
    manifest: Path
    scenes: tuple
    seconds: float
    workers: int
    executor: str
    strict: bool

    @property
    def problems(self) -> list:
        return [p for r in self.scenes for p in r.problems]

    @property
    def num_samples(self) -> int:
        return sum(1 for r in self.scenes for s in r.samples if s.path)

    @property
    def failed(self) -> list:
        return [r for r in self.scenes if r.status == "failed"]

    @property
    def ok(self) -> bool:
        """False when a scene failed, or, with ``strict``, when there was any problem."""
        return not self.failed and not (self.strict and self.problems)

    def __str__(self) -> str:
        built = [r for r in self.scenes if r.status == "done"]
        reused = [r for r in self.scenes if r.status == "reused"]
        kf_built = sum(r.num_keyframes for r in built)
        lines = [f"build-occ: {len(self.scenes)} scenes ({len(built)} built, {len(reused)} already finished, "
                 f"{len(self.failed)} failed), {self.num_samples} samples with labels, in {self.seconds:.1f} s "
                 f"with {self.workers} {self.executor} worker(s)"]
        if kf_built:
            busy = sum(r.timing.total for r in built)
            lines.append(f"  {busy / kf_built:.2f} s per keyframe per worker over the {kf_built} keyframes built")
        probs = self.problems
        if probs:
            kinds: dict[str, int] = {}
            for p in probs:
                kinds[p.kind] = kinds.get(p.kind, 0) + 1
            lines.append(f"  {len(probs)} problem(s): " + ", ".join(f"{k} x{n}" for k, n in sorted(kinds.items())))
            for p in probs[:20]:
                lines.append(f"    {p}")
            if len(probs) > 20:
                lines.append(f"    ... {len(probs) - 20} more in {self.manifest}")
        lines.append(f"  manifest: {self.manifest}")
        if not self.ok:
            lines.append("  FAILED" + (" (--strict: problems count as failures)" if self.strict and not self.failed
                                       else ""))
        return "\n".join(lines)


def _select(src: NuScenesSource, split: Optional[str], scenes: Optional[list[str]]) -> list:
    records = src.scenes(split)
    if scenes:
        known = {r.name: r for r in records}
        missing = [s for s in scenes if s not in known]
        if missing:
            where = f" of split {split!r}" if split else ""
            raise DataError(f"unknown scene(s){where}: {', '.join(missing)}", src.dataroot / src.version / "scene.json",
                            kind="unknown_scene")
        wanted = set(scenes)
        records = [r for r in records if r.name in wanted]
    return records


def _finished(out: Path, scene: str, key: str) -> Optional[SceneResult]:
    rec = read_scene_record(out, scene)
    if rec is None or rec.build_key != key or rec.status != "done":
        return None
    for s in rec.samples:
        if s.path and not (out / s.path).is_file():
            return None
        if any(not (out / p).is_file() for p in s.exports.values()):
            return None
    return rec.reused()


def _clean_root(out: Path) -> None:
    for folder in (out, out / EXPORT_NAME / "samples"):
        if folder.is_dir():
            for p in folder.glob(f".*{TMP_MARKER}*"):
                p.unlink(missing_ok=True)


def build_occ(config: OccConfig, dataroot: Path | str, version: str, out: Path | str, *,
              split: Optional[str] = None, scenes: Optional[list[str]] = None, workers: Optional[int] = None,
              executor: str = "process", ray_address: Optional[str] = None, strict: bool = False,
              exports: tuple = (), keyframe_limit: Optional[int] = None, extras: bool = True,
              progress: bool = True) -> BuildSummary:
    """Build semantic occupancy labels for a dataset into a label store.

    Args:
        config: the generator's parameters (recorded in the manifest).
        dataroot, version: the nuScenes-format dataset.
        out: the label store root (created).
        split: restrict to a devkit split or a key of ``<version>/splits.json``.
        scenes: restrict to these scene names (within ``split`` if given).
        workers: parallel scene tasks (default: all cores); 1 runs in this process.
        executor: ``process`` (local pool) or ``ray``.
        ray_address: Ray cluster to join (default: start a local one).
        strict: any problem makes :attr:`BuildSummary.ok` False (the CLI exits non-zero).
        exports: extra formats, e.g. ``("surroundocc",)``.
        keyframe_limit: only the first N keyframes of each scene (quick looks, benchmarks).
        extras: also build the label groups beside occupancy (masks, flow, future, trajectories,
            agents, map; :mod:`labels.extras`).
        progress: show a progress bar over keyframes.
    Returns:
        The :class:`BuildSummary`; ``out/manifest.json`` is written.
    Raises:
        DataError: the dataset cannot be opened, a requested scene or split does not exist, or
            another run is writing the store (:func:`labels.resume.store_lock`).
        ValueError: unknown executor or export.
    """
    t_start = time.perf_counter()
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    exports = tuple(sorted(set(exports)))
    unknown = [e for e in exports if e not in EXPORTS]
    if unknown:
        raise ValueError(f"unknown export(s) {unknown}; known: {EXPORTS}")
    if keyframe_limit is not None and keyframe_limit < 1:
        raise ValueError(f"keyframe_limit must be >= 1, got {keyframe_limit}")
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    src = NuScenesSource(dataroot, version)
    register_source(src)
    records = _select(src, split, scenes)
    with store_lock(out):
        return _build_locked(config, src, version, out, records, split, scenes, workers, executor, ray_address,
                             strict, exports, keyframe_limit, extras, progress, t_start)


def _build_locked(config: OccConfig, src: NuScenesSource, version: str, out: Path, records: list,
                  split: Optional[str], scenes: Optional[list[str]], workers: int, executor: str,
                  ray_address: Optional[str], strict: bool, exports: tuple, keyframe_limit: Optional[int],
                  extras: bool, progress: bool, t_start: float) -> BuildSummary:
    """:func:`build_occ` once the store's lock is held."""
    _clean_root(out)
    source = source_key(src.dataroot, version)
    key = build_key(config, exports, keyframe_limit, extras, source)

    results: dict[str, SceneResult] = {}
    tasks: list[SceneTask] = []
    for rec in records:
        done = _finished(out, rec.name, key)
        if done is not None:
            results[rec.name] = done
        else:
            tasks.append(SceneTask(str(src.dataroot), version, rec.name, str(out), config, exports, keyframe_limit,
                                   extras, source))
    n_kf = {rec.name: min(len(rec), keyframe_limit or len(rec)) for rec in records}
    bar = tqdm(total=sum(n_kf[t.scene] for t in tasks), unit="keyframe", desc="build-occ",
               disable=not progress or not tasks, dynamic_ncols=True)
    counted: dict[str, int] = {}

    def tick(scene: str) -> None:
        bar.update(1)
        counted[scene] = counted.get(scene, 0) + 1

    def on_result(result: SceneResult) -> None:
        results[result.scene] = result
        bar.update(max(0, n_kf.get(result.scene, 0) - counted.get(result.scene, 0)))
        counted[result.scene] = n_kf.get(result.scene, 0)

    try:
        if executor == "ray":
            run_ray(tasks, on_result, workers, ray_address)
        elif workers == 1 or len(tasks) <= 1:
            for task in tasks:
                run_inline([task], on_result, lambda scene=task.scene: tick(scene))
        else:
            run_process_pool(tasks, workers, on_result)
    finally:
        bar.close()

    ordered = [results[rec.name] for rec in records if rec.name in results]
    # The manifest lists every finished scene of the store with this build key, also those an earlier
    # run built for another selection, so that building a dataset in parts leaves one whole manifest.
    selected = {rec.name for rec in records}
    listed = []
    for name in src.scene_names():
        if name in selected:
            if name in results:
                listed.append(results[name])
        else:
            earlier = _finished(out, name, key)
            if earlier is not None:
                listed.append(earlier)
    manifest = manifest_dict(config, listed, version=version, split=split, scenes_requested=scenes,
                             exports=exports, keyframe_limit=keyframe_limit, build_key=key, code=code_version(),
                             extras=extras)
    path = write_manifest(out, manifest)
    return BuildSummary(out, path, tuple(ordered), time.perf_counter() - t_start, workers, executor, strict)
