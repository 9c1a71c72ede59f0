"""The ``build-occ`` driver: choose scenes, skip finished ones, run the rest, write the manifest.

One task per scene (:mod:`labels.scene_task`), run in this process (``workers=1``), a local process
pool or Ray (:mod:`labels.executors`); which scenes, how they run and what is written are one
:class:`BuildOptions`, checked when made. A scene counts as finished when its ``scene.json`` exists
with the same build key (configuration fingerprint, exports, keyframe limit) and its label files
are there; everything else is (re)built. The manifest lists every finished scene of the store with
that build key, whichever run built it, so a dataset built in parts has one whole manifest. Labels
do not depend on the number of workers or on the executor, and a run killed at any point and
started again writes the same label files as an uninterrupted one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from datatools.atomic_io import TMP_MARKER
from datatools.errors import DataError
from datatools.nuscenes_source import NuScenesSource
from datatools.workers import default_workers
from labels.config import OccConfig
from labels.executors import EXECUTORS, run_inline, run_process_pool, run_ray
from labels.export_occ3d import EXPORT_NAME as OCC3D
from labels.export_occ3d import grid_problem
from labels.export_surroundocc import EXPORT_NAME
from labels.manifest import code_version, manifest_dict, read_scene_record, write_manifest
from labels.resume import source_key, store_lock
from labels.scene_task import EXPORTS, SceneResult, SceneTask, build_key, register_source

__all__ = ["BuildOptionError", "BuildOptions", "BuildSummary", "build_occ", "default_workers"]


class BuildOptionError(ValueError):
    """A :class:`BuildOptions` field with a value it cannot take.

    Attributes:
        field: the field's name, e.g. ``"workers"`` (the command line maps it to its flag).
        reason: what is wrong, without the field's name, e.g. ``"must be >= 1, got 0"``.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field} {reason}")
        self.field = field
        self.reason = reason


def _positive(field: str, value: Optional[int]) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise BuildOptionError(field, f"must be an integer >= 1, got {value!r}")
    if value < 1:
        raise BuildOptionError(field, f"must be >= 1, got {value}")


def _names(field: str, value: Sequence[str]) -> tuple[str, ...]:
    if isinstance(value, str):  # one name given bare would otherwise read as its letters
        raise BuildOptionError(field, f"must be a sequence of names, not the string {value!r}")
    names = tuple(value)
    bad = [n for n in names if not isinstance(n, str) or not n]
    if bad:
        raise BuildOptionError(field, f"must hold non-empty strings, got {bad!r}")
    return names


@dataclass(frozen=True)
class BuildOptions:
    """The choices of one ``build-occ`` run besides the generator's :class:`~labels.config.OccConfig`.

    Every field is checked, and normalised, once, here; a bad value raises
    :class:`BuildOptionError` (a ``ValueError``) naming the field.

    Attributes:
        split: restrict to a devkit split or a key of ``<version>/splits.json``; None: every scene.
        scenes: restrict to these scene names (within ``split`` if given), kept as a tuple in the
            order given (recorded so in the manifest); None: no restriction.
        workers: parallel scene tasks, >= 1; None: all cores (:func:`default_workers`). 1 runs in the
            calling process.
        executor: one of :data:`labels.executors.EXECUTORS`: ``process`` (local pool) or ``ray``.
        ray_address: the Ray cluster to join (only with ``executor="ray"``); None: start a local one.
        exports: extra formats from :data:`labels.scene_task.EXPORTS`, e.g. ``("surroundocc",)``;
            stored sorted and without duplicates (it is part of the build key). ``occ3d`` needs
            ``extras`` (its masks) and labels on Occ3D's grid (checked by :func:`build_occ`).
        keyframe_limit: only the first N >= 1 keyframes of each scene (quick looks, benchmarks);
            None: every keyframe.
        extras: also build the label groups beside occupancy (masks, flow, future, trajectories,
            agents, map; :mod:`labels.extras`).
        strict: any problem makes :attr:`BuildSummary.ok` False (the command line exits non-zero).
    """

    split: Optional[str] = None
    scenes: Optional[tuple[str, ...]] = None
    workers: Optional[int] = None
    executor: str = "process"
    ray_address: Optional[str] = None
    exports: tuple[str, ...] = ()
    keyframe_limit: Optional[int] = None
    extras: bool = True
    strict: bool = False

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise BuildOptionError("executor", f"must be one of {EXECUTORS}, got {self.executor!r}")
        if self.ray_address and self.executor != "ray":
            raise BuildOptionError("ray_address", f"needs executor 'ray', got executor {self.executor!r}")
        _positive("workers", self.workers)
        _positive("keyframe_limit", self.keyframe_limit)
        exports = tuple(sorted(set(_names("exports", self.exports))))
        unknown = [e for e in exports if e not in EXPORTS]
        if unknown:
            raise BuildOptionError("exports", f"has unknown export(s) {unknown}; known: {EXPORTS}")
        if OCC3D in exports and not self.extras:
            raise BuildOptionError("exports", "occ3d writes the visibility masks beside the classes: it needs the "
                                   "label groups beside occupancy (drop --no-extras)")
        object.__setattr__(self, "exports", exports)
        if self.scenes is not None:
            object.__setattr__(self, "scenes", _names("scenes", self.scenes))

    @property
    def worker_count(self) -> int:
        """:attr:`workers`, with None resolved to all cores."""
        return default_workers() if self.workers is None else self.workers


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


def _select(src: NuScenesSource, split: Optional[str], scenes: Optional[Sequence[str]]) -> list:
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


def build_occ(config: OccConfig, dataroot: Path | str, version: str, out: Path | str,
              options: BuildOptions = BuildOptions(), *, progress: bool = True) -> BuildSummary:
    """Build semantic occupancy labels for a dataset into a label store.

    Args:
        config: the generator's parameters (recorded in the manifest).
        dataroot, version: the nuScenes-format dataset.
        out: the label store root (created).
        options: which scenes, how to run them and what to write (:class:`BuildOptions`, checked when
            made); the default builds every scene on all cores with the label groups beside occupancy.
        progress: show a progress bar over keyframes.
    Returns:
        The :class:`BuildSummary`; ``out/manifest.json`` is written.
    Raises:
        DataError: the dataset cannot be opened, a requested scene or split does not exist, or
            another run is writing the store (:func:`labels.resume.store_lock`).
        BuildOptionError: an export the configuration cannot give (``occ3d`` off Occ3D's grid).
        TypeError: ``options`` is not a :class:`BuildOptions`.
    """
    t_start = time.perf_counter()
    if not isinstance(options, BuildOptions):
        raise TypeError(f"options must be a BuildOptions, got {type(options).__name__}")
    problem = grid_problem(config.grid) if OCC3D in options.exports else None
    if problem:
        raise BuildOptionError("exports", problem)
    out = Path(out)
    src = NuScenesSource(dataroot, version)
    register_source(src)
    records = _select(src, options.split, options.scenes)
    with store_lock(out):
        return _build_locked(config, src, version, out, records, options, progress=progress, t_start=t_start)


def _build_locked(config: OccConfig, src: NuScenesSource, version: str, out: Path, records: list,
                  options: BuildOptions, *, progress: bool, t_start: float) -> BuildSummary:
    """:func:`build_occ` once the store's lock is held: reuse the finished scenes, run the others,
    write the manifest."""
    _clean_root(out)
    exports, keyframe_limit, extras = options.exports, options.keyframe_limit, options.extras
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
    keyframes = {rec.name: min(len(rec), keyframe_limit or len(rec)) for rec in records}

    def keep(result: SceneResult) -> None:
        results[result.scene] = result

    _run_tasks(tasks, options, keyframes, progress, keep)

    listed = _manifest_scenes(src, out, key, {rec.name for rec in records}, results)
    scenes_requested = None if options.scenes is None else list(options.scenes)
    manifest = manifest_dict(config, listed, version=version, split=options.split,
                             scenes_requested=scenes_requested, exports=exports,
                             keyframe_limit=keyframe_limit, build_key=key, code=code_version(), extras=extras)
    path = write_manifest(out, manifest)
    ordered = tuple(results[rec.name] for rec in records if rec.name in results)
    return BuildSummary(out, path, ordered, time.perf_counter() - t_start, options.worker_count, options.executor,
                        options.strict)


def _run_tasks(tasks: list[SceneTask], options: BuildOptions, keyframes: dict[str, int], progress: bool,
               on_result: Callable[[SceneResult], None]) -> None:
    """Run the scene tasks on the chosen executor, with one progress bar over their keyframes
    (``keyframes``: scene -> keyframes it builds). In this process the bar moves per keyframe,
    elsewhere per finished scene."""
    workers = options.worker_count
    bar = tqdm(total=sum(keyframes[t.scene] for t in tasks), unit="keyframe", desc="build-occ",
               disable=not progress or not tasks, dynamic_ncols=True)
    counted: dict[str, int] = {}

    def tick(scene: str) -> None:
        bar.update(1)
        counted[scene] = counted.get(scene, 0) + 1

    def finished(result: SceneResult) -> None:
        on_result(result)
        bar.update(max(0, keyframes.get(result.scene, 0) - counted.get(result.scene, 0)))
        counted[result.scene] = keyframes.get(result.scene, 0)

    try:
        if options.executor == "ray":
            run_ray(tasks, finished, workers, options.ray_address)
        elif workers == 1 or len(tasks) <= 1:
            for task in tasks:
                run_inline([task], finished, lambda scene=task.scene: tick(scene))
        else:
            run_process_pool(tasks, workers, finished)
    finally:
        bar.close()


def _manifest_scenes(src: NuScenesSource, out: Path, key: str, selected: set[str],
                     results: dict[str, SceneResult]) -> list[SceneResult]:
    """The scenes the manifest lists, in dataset order: this run's finished ones and every other
    finished scene of the store with the same build key, so that building a dataset in parts
    leaves one whole manifest."""
    listed = []
    for name in src.scene_names():
        if name in selected:
            if name in results:
                listed.append(results[name])
        else:
            earlier = _finished(out, name, key)
            if earlier is not None:
                listed.append(earlier)
    return listed
