"""The unit of work of ``build-occ``: one scene, start to finish, in one process.

:func:`run_scene_task` aggregates the scene, builds every keyframe's surface and semantic
occupancy, calls the extra label groups (:class:`labels.extras.SceneExtras`), writes each sample's
files atomically, and finally writes ``<out>/<scene>/scene.json``, whose presence (with a matching
build key) marks the scene finished for a re-run. It never raises for bad input: problems are
returned in the :class:`SceneResult`. The process pool and Ray run this same function.

Degradation rules (what happens to a sample; the problem is always named):

- unreadable scan (missing, truncated, NaN): left out of the aggregation (``skipped_sweep``); the
  scene's keyframes are built from the other scans, including a keyframe whose own scan it is;
- missing lidarseg of a keyframe: its static points label its own voxels "occupied, unknown" (255);
  the other keyframes are labelled as if that scan had no labelled points;
- a sample whose surface holds no point at all is skipped (no files, flags False);
- a scene whose records cannot be read, or any unexpected error, skips the scene.
"""

from __future__ import annotations

import hashlib
import json
import resource
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional

import numpy as np

from datatools.atomic_io import (
    remove_stale_temporaries,
    write_json_atomic,
    write_npy_atomic,
    write_npz_atomic,
)
from datatools.classes import OCC_EMPTY
from datatools.errors import DataError
from datatools.geometry import invert_transform
from datatools.grid import SURROUNDOCC_GRID
from datatools.label_groups import Occupancy
from datatools.nuscenes_source import NuScenesSource
from datatools.records import Keyframe
from datatools.supervision import OCC_UNKNOWN, SUPERVISION_FLAGS
from labels.aggregate import KeyframeBoxes, SceneAggregate, aggregate_scene, static_rays
from labels.config import OccConfig
from labels.export_occ3d import EXPORT_NAME as OCC3D
from labels.export_occ3d import occ3d_arrays, occ3d_path
from labels.export_surroundocc import EXPORT_NAME as SURROUNDOCC
from labels.export_surroundocc import surroundocc_array, surroundocc_path
from labels.extras import (
    EXTRA_FILES,
    EXTRA_FLAGS,
    OCCUPANCY_FLAGS,
    KeyframeExtras,
    SceneExtras,
    extras_config,
)
from labels.occupancy import label_keyframe
from labels.problems import Problem
from labels.semantics import StaticLabels, static_labels
from labels.surface import KeyframeSurface, surfaces

__all__ = ["SceneTask", "SampleResult", "SceneTiming", "SceneResult", "run_scene_task", "build_key",
           "failed_result", "register_source", "SCENE_RECORD", "LABELS_FILE", "EXPORTS"]

SCENE_RECORD = "scene.json"
LABELS_FILE = Occupancy.GROUP.file
EXPORTS: tuple[str, ...] = (SURROUNDOCC, OCC3D)

_SOURCES: dict = {}


def _source(dataroot: str, version: str) -> NuScenesSource:
    """One source per process and dataset (a forked worker inherits its parent's)."""
    key = (str(Path(dataroot).resolve()), version)
    if key not in _SOURCES:
        _SOURCES[key] = NuScenesSource(dataroot, version)
    return _SOURCES[key]


def register_source(src: NuScenesSource) -> None:
    """Make an already opened source the one this process's tasks use (saves re-reading tables)."""
    _SOURCES[(str(Path(src.dataroot).resolve()), src.version)] = src


@dataclass(frozen=True)
class SceneTask:
    """One scene to build.

    Attributes:
        dataroot, version: the dataset.
        scene: scene name.
        out: the label store root.
        config: the occupancy configuration.
        exports: extra formats to write (subset of :data:`EXPORTS`).
        keyframe_limit: build only the first N keyframes (aggregation still reads every scan).
        extras: also build the extra label groups (:mod:`labels.extras`); off, only ``semantics``
            is written and their flags are False with a reason.
        source_key: the fingerprint of the code and of the dataroot's tables
            (:func:`labels.resume.source_key`), part of the build key.
    """

    dataroot: str
    version: str
    scene: str
    out: str
    config: OccConfig
    exports: tuple = ()
    keyframe_limit: Optional[int] = None
    extras: bool = True
    source_key: str = ""


def build_key(config: OccConfig, exports: tuple, keyframe_limit: Optional[int], extras: bool = True,
              source: str = "") -> str:
    """What a finished scene must match to be reused: the occupancy configuration's fingerprint, the
    extra groups' configuration (or their absence), the exports, the keyframe limit and ``source``
    (the code and dataroot fingerprint of :func:`labels.resume.source_key`)."""
    if extras:
        blob = json.dumps(extras_config(config).to_dict(), sort_keys=True, separators=(",", ":"))
        groups = hashlib.sha256(blob.encode()).hexdigest()[:16]
    else:
        groups = "no-extras"
    limit = keyframe_limit if keyframe_limit else "all"
    return f"{config.fingerprint()}|{groups}|{','.join(sorted(exports))}|{limit}|{source}"


@dataclass(frozen=True)
class SampleResult:
    """What was built for one keyframe.

    Attributes:
        token: sample token.
        index: position in the scene.
        timestamp: microseconds.
        path: ``labels.npz`` relative to the store root ("" when skipped).
        flags: every name of ``SUPERVISION_FLAGS`` -> present.
        reasons: flag -> why it is False.
        occupied_voxels: voxels that are neither empty (17) nor outside the grid.
        exports: export name -> file relative to the store root.
        pose_height: metres added to the recorded ego pose's z at this keyframe by the height
            recovery (:mod:`labels.heights`; 0 in faithful mode); every label of the sample is in
            the frame of the corrected pose.
    """

    token: str
    index: int
    timestamp: int
    path: str
    flags: dict
    reasons: dict
    occupied_voxels: int
    exports: dict = field(default_factory=dict)
    pose_height: float = 0.0

    def to_dict(self) -> dict:
        return {"token": self.token, "index": self.index, "timestamp": self.timestamp, "path": self.path,
                "flags": {f: bool(self.flags[f]) for f in SUPERVISION_FLAGS},
                "reasons": dict(sorted(self.reasons.items())), "occupied_voxels": self.occupied_voxels,
                "exports": dict(sorted(self.exports.items())), "pose_height": round(self.pose_height, 4)}

    @classmethod
    def from_dict(cls, d: dict) -> SampleResult:
        return cls(d["token"], d["index"], d["timestamp"], d["path"], dict(d["flags"]), dict(d["reasons"]),
                   d["occupied_voxels"], dict(d.get("exports", {})), float(d.get("pose_height", 0.0)))


@dataclass(frozen=True)
class SceneTiming:
    """Seconds spent per stage of one scene (wall clock and CPU time of the worker process).

    Attributes:
        aggregate: reading scans and splitting static / objects.
        surface: normals, Poisson, placement (default mode: includes the once-per-scene meshing).
        label: voxelization and semantics (native grid and exports).
        extras: the extra label groups.
        write: writing files.
        total: the whole task.
        cpu: stage name -> CPU seconds of the worker process in that stage (``time.process_time``;
            on a shared machine the steadier number).
        groups: extra label group (:class:`labels.extras.ExtrasTiming`'s names) -> ``[wall, cpu]``
            seconds summed over the scene's keyframes (part of ``extras``).
    """

    aggregate: float = 0.0
    surface: float = 0.0
    label: float = 0.0
    extras: float = 0.0
    write: float = 0.0
    total: float = 0.0
    cpu: dict = field(default_factory=dict)
    groups: dict = field(default_factory=dict)

    STAGES = ("aggregate", "surface", "label", "extras", "write", "total")

    def to_dict(self) -> dict:
        d = {k: round(getattr(self, k), 3) for k in self.STAGES}
        d["cpu"] = {k: round(float(v), 3) for k, v in self.cpu.items()}
        d["groups"] = {k: [round(float(w), 4), round(float(c), 4)] for k, (w, c) in self.groups.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SceneTiming:
        return cls(**{k: float(d[k]) for k in cls.STAGES if k in d},
                   cpu={k: float(v) for k, v in d.get("cpu", {}).items()},
                   groups={k: [float(w), float(c)] for k, (w, c) in d.get("groups", {}).items()})


@dataclass(frozen=True)
class SceneResult:
    """Outcome of one scene.

    Attributes:
        scene: scene name.
        token: scene token ("" when the scene could not be read).
        status: ``done`` (scene record written), ``failed`` (skipped; retried on the next run) or
            ``reused`` (finished by an earlier run).
        samples: one :class:`SampleResult` per built or skipped keyframe, in time order.
        problems: everything that went wrong, each naming file and sample.
        timing: per-stage seconds.
        num_scans: scans aggregated, of ``num_scans_total``.
        peak_rss_mib: the worker process's peak resident memory so far.
        build_key: see :func:`build_key`.
    """

    scene: str
    token: str
    status: str
    samples: tuple
    problems: tuple
    timing: SceneTiming
    num_scans: int = 0
    num_scans_total: int = 0
    peak_rss_mib: float = 0.0
    build_key: str = ""

    @property
    def num_keyframes(self) -> int:
        return len(self.samples)

    def to_dict(self) -> dict:
        return {"scene": self.scene, "token": self.token, "status": self.status,
                "samples": [s.to_dict() for s in self.samples], "problems": [p.to_dict() for p in self.problems],
                "timing": self.timing.to_dict(), "num_scans": self.num_scans,
                "num_scans_total": self.num_scans_total, "peak_rss_mib": round(self.peak_rss_mib, 1),
                "build_key": self.build_key}

    @classmethod
    def from_dict(cls, d: dict) -> SceneResult:
        return cls(d["scene"], d["token"], d["status"], tuple(SampleResult.from_dict(s) for s in d["samples"]),
                   tuple(Problem.from_dict(p) for p in d["problems"]), SceneTiming.from_dict(d["timing"]),
                   d.get("num_scans", 0), d.get("num_scans_total", 0), d.get("peak_rss_mib", 0.0),
                   d.get("build_key", ""))

    def reused(self) -> SceneResult:
        """The same result marked as taken over from an earlier run."""
        return SceneResult(self.scene, self.token, "reused", self.samples, self.problems, self.timing,
                           self.num_scans, self.num_scans_total, self.peak_rss_mib, self.build_key)


def _peak_rss_mib() -> float:
    """The process's peak resident memory so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def _occupancy_flags(semantics: np.ndarray, has_lidarseg: bool) -> tuple[dict, dict]:
    unknown = int((semantics == OCC_UNKNOWN).sum())
    flags = {"occupancy": True, "occupancy_semantics": unknown == 0}
    reasons = {}
    if unknown:
        why = "the scene has no lidarseg" if not has_lidarseg else "lidarseg is missing for part of the scene"
        reasons["occupancy_semantics"] = (f"partial: {unknown} occupied voxels have unknown class (255) because "
                                          f"{why}; objects carry their box class")
    return flags, reasons


def _skipped_sample(kb: KeyframeBoxes, why: str) -> SampleResult:
    """The record of a keyframe without labels: every flag off, ``why`` as each reason."""
    flags = {f: False for f in SUPERVISION_FLAGS}
    reasons = {f: why for f in SUPERVISION_FLAGS}
    kf = kb.keyframe
    return SampleResult(kf.token, kf.index, kf.timestamp, "", flags, reasons, 0)


def run_scene_task(task: SceneTask, on_keyframe: Optional[Callable[[], None]] = None) -> SceneResult:
    """Build, write and record one scene (see the module docstring for the degradation rules).

    Args:
        task: what to build and where.
        on_keyframe: called after each keyframe (progress reporting when run in-process).
    Returns:
        The :class:`SceneResult`; never raises for bad input or internal errors of this scene.
    """
    t_start = time.perf_counter()
    key = build_key(task.config, task.exports, task.keyframe_limit, task.extras, task.source_key)
    scene_dir = Path(task.out) / task.scene
    remove_stale_temporaries(scene_dir)
    remove_stale_temporaries(occ3d_path(task.out, task.scene, "-").parent.parent)  # its Occ3D export
    try:
        return _run(task, key, scene_dir, t_start, on_keyframe)
    except DataError as err:
        problem = Problem.from_error(err, "skipped_scene", err.sample or task.scene)
    except Exception as exc:  # a bug must not take the other scenes down; it is reported in full
        tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
        where = traceback.extract_tb(exc.__traceback__)[-1]
        problem = Problem("internal_error", f"{tb} (at {Path(where.filename).name}:{where.lineno})", None,
                          task.scene, "skipped_scene")
    return failed_result(task, problem, time.perf_counter() - t_start)


def failed_result(task: SceneTask, problem: Problem, seconds: float = 0.0) -> SceneResult:
    """The result of a scene that could not be built (nothing recorded: a re-run retries it)."""
    return SceneResult(task.scene, "", "failed", (), (problem,), SceneTiming(total=seconds),
                       peak_rss_mib=_peak_rss_mib(), build_key=build_key(task.config, task.exports,
                                                                         task.keyframe_limit, task.extras,
                                                                         task.source_key))


def _run(task: SceneTask, key: str, scene_dir: Path, t_start: float,
         on_keyframe: Optional[Callable[[], None]]) -> SceneResult:
    """Build one scene's labels, write every sample's files and the scene record.

    Args:
        task: what to build and where.
        key: the scene's :func:`build_key`, recorded in ``scene.json``.
        scene_dir: ``<out>/<scene>``, where the sample folders and the record go.
        t_start: ``time.perf_counter()`` when the task started (the timing's total counts from it).
        on_keyframe: called after each keyframe with occupancy.
    Returns:
        The recorded :class:`SceneResult` (status ``done``).
    Raises:
        DataError: the scene's records cannot be read (:func:`run_scene_task` turns it into a
            failed scene, as it does any other exception).
    """
    config = task.config
    src = _source(task.dataroot, task.version)
    scene = src.scene(task.scene)
    clock = _StageClock()
    with clock.stage("aggregate"):
        agg = aggregate_scene(src, scene, config)
        static = static_labels(agg, config)
    problems = list(agg.problems)

    # occupancy of every keyframe first: future occupancy needs the grids of the keyframes that follow
    labelled, samples = _label_keyframes(task, agg, static, clock, problems, on_keyframe)
    with clock.stage("extras"):
        scene_extras = _scene_extras(task, src, agg, labelled)
    if scene_extras is not None:
        problems.extend(scene_extras.problems)
    for lab in labelled:
        with clock.stage("extras"):
            extras = (scene_extras.keyframe(lab.keyframe.index) if scene_extras is not None
                      else _extras_not_built())
        if scene_extras is not None:
            clock.add_groups(extras)
        problems.extend(extras.problems)
        with clock.stage("write"):
            flags, reasons = _sample_flags(lab, extras, agg.has_lidarseg)
            export_paths = _write_sample(task, scene_dir, lab, extras)
        samples.append(_sample_result(task, agg, lab, flags, reasons, export_paths))

    samples.sort(key=lambda s: s.index)
    timing = clock.timing(time.perf_counter() - t_start)
    result = SceneResult(task.scene, scene.token, "done", tuple(samples), tuple(problems), timing,
                         agg.num_scans, agg.num_scans_total, _peak_rss_mib(), key)
    write_json_atomic(scene_dir / SCENE_RECORD, result.to_dict())
    return result


class _StageClock:
    """Wall-clock and CPU seconds per stage of one scene, summed over every timed block of a stage,
    and the extra label groups' own seconds (from each keyframe's :class:`labels.extras.KeyframeExtras`)."""

    STAGES = ("aggregate", "surface", "label", "extras", "write")

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(self.STAGES, 0.0)
        self.cpu = dict.fromkeys(self.STAGES, 0.0)
        self.groups: dict[str, list[float]] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Add the time spent in the ``with`` block to stage ``name``."""
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0
            self.cpu[name] += time.process_time() - c0

    def timed(self, items: Iterable, name: str) -> Iterator:
        """Yield from ``items``, adding the time each item takes to produce to stage ``name`` (neither
        the consumer's work between items nor the final, exhausted step is counted)."""
        it = iter(items)
        while True:
            t0, c0 = time.perf_counter(), time.process_time()
            item = next(it, _END)
            if item is _END:
                return
            self.seconds[name] += time.perf_counter() - t0
            self.cpu[name] += time.process_time() - c0
            yield item

    def add_groups(self, extras: KeyframeExtras) -> None:
        """Add one keyframe's per-group seconds (wall and CPU) of the extra label groups."""
        for name, wall in extras.timing.to_dict().items():
            acc = self.groups.setdefault(name, [0.0, 0.0])
            acc[0] += wall
            acc[1] += getattr(extras.cpu_timing, name)

    def timing(self, total: float) -> SceneTiming:
        """The stages so far, with ``total`` seconds for the whole task."""
        return SceneTiming(**self.seconds, total=total, cpu=dict(self.cpu), groups=dict(self.groups))


_END = object()  # marks an exhausted iterator in _StageClock.timed


@dataclass(frozen=True)
class _Labelled:
    """The occupancy of one keyframe, waiting for its extra label groups and its files.

    Attributes:
        keyframe: the keyframe (pose height-corrected, as the aggregate's keyframes are).
        semantics: ``config.grid.shape`` uint8 class per voxel, keyframe ego frame (17 empty,
            1..16 classes, 0 ignore, 255 occupied with unknown class).
        exports: export name -> array to write; ``surroundocc``: ``(N, 4)`` int64 rows
            ``[ix, iy, iz, label]`` on ``SURROUNDOCC_GRID`` in the keyframe's LiDAR frame.
    """

    keyframe: Keyframe
    semantics: np.ndarray
    exports: dict


def _label_keyframes(task: SceneTask, agg: SceneAggregate, static: StaticLabels, clock: _StageClock,
                     problems: list[Problem], on_keyframe: Optional[Callable[[], None]]
                     ) -> tuple[list[_Labelled], list[SampleResult]]:
    """Surface and semantic occupancy of the task's keyframes (the first ``keyframe_limit``).

    Args:
        task: the scene task (configuration, exports, keyframe limit).
        agg: the scene's aggregate.
        static: its labelled static points.
        clock: gets the ``surface`` and ``label`` seconds.
        problems: a keyframe without any point in range is appended here (``no_points``).
        on_keyframe: called after each keyframe with occupancy.
    Returns:
        The keyframes with occupancy, in time order, and a skipped :class:`SampleResult` for each
        keyframe without any point in range.
    """
    todo = agg.keyframes if not task.keyframe_limit else agg.keyframes[: task.keyframe_limit]
    labelled: list[_Labelled] = []
    skipped: list[SampleResult] = []
    for surface in clock.timed(surfaces(agg, task.config, todo), "surface"):
        kb = surface.keyframe
        if len(surface.samples) == 0:
            problems.append(Problem("no_points", "no LiDAR point of the scene falls in this keyframe's range: "
                                    "no labels", None, kb.keyframe.token, "skipped_sample"))
            skipped.append(_skipped_sample(kb, "skipped: no LiDAR point in range"))
            continue
        with clock.stage("label"):
            labelled.append(_label(task, surface, static))
        if on_keyframe is not None:
            on_keyframe()
    return labelled, skipped


def _label(task: SceneTask, surface: KeyframeSurface, static: StaticLabels) -> _Labelled:
    """One keyframe's semantic occupancy on the native grid (ego frame) and, when asked for, on the
    SurroundOcc export's grid (LiDAR frame)."""
    kf = surface.keyframe.keyframe
    semantics = label_keyframe(surface, static, task.config)
    exported = {}
    if SURROUNDOCC in task.exports:
        lidar_from_ego = invert_transform(kf.ego_from_lidar)
        exported[SURROUNDOCC] = surroundocc_array(label_keyframe(surface, static, task.config, lidar_from_ego,
                                                                 SURROUNDOCC_GRID))
    return _Labelled(kf, semantics, exported)


def _scene_extras(task: SceneTask, src: NuScenesSource, agg: SceneAggregate,
                  labelled: list[_Labelled]) -> Optional[SceneExtras]:
    """The extra label groups of the scene (visibility, flow, future, trajectory, agents, map;
    :mod:`labels.extras`) over every keyframe of the scene, with the grids of those labelled (None
    for the others); None when the task builds no extras."""
    if not task.extras:
        return None
    grids = {lab.keyframe.token: lab.semantics for lab in labelled}
    scene_kfs = [kb.keyframe for kb in agg.keyframes]
    ex_config = extras_config(task.config)
    rays = static_rays(agg, ex_config.visibility.aggregate_cell)
    return SceneExtras(src, scene_kfs, [grids.get(k.token) for k in scene_kfs], task.config.grid, ex_config,
                       agg.heights, rays)


def _sample_flags(lab: _Labelled, extras: KeyframeExtras, has_lidarseg: bool) -> tuple[dict, dict]:
    """Every supervision flag of a sample (occupancy's own, the others from the extras) and the
    reason of each False one.

    Raises:
        RuntimeError: a flag of ``SUPERVISION_FLAGS`` was left undecided.
    """
    flags, reasons = _occupancy_flags(lab.semantics, has_lidarseg)
    flags.update({f: bool(v) for f, v in extras.flags.items() if f not in OCCUPANCY_FLAGS})
    reasons.update({f: r for f, r in extras.reasons.items() if f not in OCCUPANCY_FLAGS and not flags.get(f)})
    missing = [f for f in SUPERVISION_FLAGS if f not in flags]
    if missing:
        raise RuntimeError(f"supervision flags not set for sample {lab.keyframe.token}: {missing}")
    return flags, reasons


def _write_sample(task: SceneTask, scene_dir: Path, lab: _Labelled, extras: KeyframeExtras) -> dict:
    """Write one sample's files: ``<scene>/<token>/labels.npz`` (``semantics``, then the extras' label
    arrays), one ``<stem>.npz`` per extra file group built (removing those of groups not built), and
    the exports.

    Returns:
        Export name -> file relative to the store root.
    """
    kf = lab.keyframe
    sample_dir = scene_dir / kf.token
    occupancy = Occupancy(semantics=lab.semantics, **extras.label_arrays)
    write_npz_atomic(sample_dir / LABELS_FILE, occupancy.arrays())
    for stem, arrays in extras.files.items():
        write_npz_atomic(sample_dir / f"{stem}.npz", arrays)
    for stem in EXTRA_FILES:  # a group not built this time leaves no file from an earlier run
        if stem not in extras.files:
            (sample_dir / f"{stem}.npz").unlink(missing_ok=True)
    return _write_exports(task, lab, extras)


def _sample_result(task: SceneTask, agg: SceneAggregate, lab: _Labelled, flags: dict, reasons: dict,
                   export_paths: dict) -> SampleResult:
    """The record of a written sample: its files, flags, occupied-voxel count and the height added to
    its pose (metres)."""
    kf = lab.keyframe
    occupied = int((lab.semantics != OCC_EMPTY).sum())
    path = f"{task.scene}/{kf.token}/{LABELS_FILE}"
    return SampleResult(kf.token, kf.index, kf.timestamp, path, flags, reasons, occupied, export_paths,
                        agg.heights.at(kf.lidar.timestamp))


def _write_surroundocc(task: SceneTask, lab: _Labelled, extras: KeyframeExtras) -> Path:
    """SurroundOcc's ``(N, 4)`` ``.npy``, named after the keyframe's LiDAR file (:mod:`labels.export_surroundocc`)."""
    path = surroundocc_path(task.out, lab.keyframe.lidar.path)
    write_npy_atomic(path, lab.exports[SURROUNDOCC])
    return path


def _write_occ3d(task: SceneTask, lab: _Labelled, extras: KeyframeExtras) -> Path:
    """Occ3D's ``gts/<scene>/<token>/labels.npz`` from the native grid and its masks (:mod:`labels.export_occ3d`)."""
    path = occ3d_path(task.out, task.scene, lab.keyframe.token)
    masks = extras.label_arrays
    write_npz_atomic(path, occ3d_arrays(lab.semantics, masks.get("mask_lidar"), masks.get("mask_camera")))
    return path


_EXPORT_WRITERS: dict[str, Callable[[SceneTask, _Labelled, KeyframeExtras], Path]] = {
    SURROUNDOCC: _write_surroundocc, OCC3D: _write_occ3d}
"""The writer of each export of :data:`EXPORTS`: it writes one keyframe's file and returns its path."""


def _write_exports(task: SceneTask, lab: _Labelled, extras: KeyframeExtras) -> dict:
    """Write a keyframe's file of every export the task asks for; returns export name -> path relative
    to the store root."""
    return {name: _EXPORT_WRITERS[name](task, lab, extras).relative_to(task.out).as_posix() for name in task.exports}


def _extras_not_built() -> KeyframeExtras:
    """What a keyframe's extra label groups are when the build ran with ``extras=False``."""
    return KeyframeExtras(flags={f: False for f in EXTRA_FLAGS},
                          reasons={f: "not built: build-occ ran without the extra label groups" for f in EXTRA_FLAGS})
