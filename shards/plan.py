"""The shard plan: which samples go into which shard, decided up front from the inputs alone.

Everything a shard needs is collected here, in the parent process, from the dataroot tables and
the label store's manifest: file paths and sizes, calibration, poses, recorded flags. Scenes are
then assigned to shards in table order, whole and in time order, closing a shard before a scene
would take it past ``maxcount`` samples or (by the known file sizes) ``maxsize`` bytes. Because the
assignment depends on nothing but the inputs, a resumed run plans the same shards and writes the
same bytes; each shard's fingerprint (a hash of all its inputs) tells a resume which shards it can
keep.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm import tqdm

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.nuscenes_source import NuScenesSource
from datatools.records import CAMERA_CHANNELS, Keyframe
from datatools.supervision import SUPERVISION_FLAGS
from shards.label_store import LabelStore
from shards.schema import SCHEMA_VERSION

__all__ = ["CameraInput", "LabelInput", "SampleInput", "ShardPlan", "ShardLimits", "ShardingPlan", "plan_shards",
           "shard_name"]

# Tar header per member plus the JSON and calibration members, which are built at write time
# (a few KB); only used to decide where shards end.
_MEMBER_OVERHEAD = 512
_BUILT_MEMBERS_ESTIMATE = 8 * 1024


@dataclass(frozen=True)
class CameraInput:
    """One camera image to pack.

    Attributes:
        channel: e.g. ``CAM_FRONT``.
        path: the JPEG file.
        size_bytes: its size when planned.
        mtime_ns: its modification time when planned (part of the fingerprint only).
        width, height: from the ``sample_data`` table, pixels.
        intrinsic: ``(3, 3)`` float64.
        ego_from_cam: ``(4, 4)`` float64 camera -> keyframe ego (through the global frame).
        sensor_ego_from_cam: ``(4, 4)`` float64 camera -> ego at the camera's timestamp.
        cam_global_from_ego: ``(4, 4)`` float64 ego pose at the camera's timestamp.
        timestamp: microseconds.
    """

    channel: str
    path: Path
    size_bytes: int
    mtime_ns: int
    width: int
    height: int
    intrinsic: np.ndarray
    ego_from_cam: np.ndarray
    sensor_ego_from_cam: np.ndarray
    cam_global_from_ego: np.ndarray
    timestamp: int


@dataclass(frozen=True)
class LabelInput:
    """One label-store file to pack as ``member`` (e.g. ``occ.npz`` from ``labels.npz``)."""

    member: str
    path: Path
    size_bytes: int
    mtime_ns: int


@dataclass(frozen=True)
class SampleInput:
    """Everything needed to write one sample, with no access to the dataroot tables.

    Attributes:
        token, scene, scene_token, location: identifiers.
        sample_index: position in the scene (0-based); scene_num_samples: keyframes in the scene.
        timestamp: microseconds. prev, next: neighbouring sample tokens ('' at the ends).
        cameras: the cameras the tables list, in camera order.
        ego_from_lidar, global_from_ego, prev_ego_from_ego: ``(4, 4)`` float64.
        labels: the label files that exist, in member order.
        recorded_flags: flags from the label manifest, SUPERVISION_FLAGS order (all False if unlisted).
    """

    token: str
    scene: str
    scene_token: str
    location: str
    sample_index: int
    scene_num_samples: int
    timestamp: int
    prev: str
    next: str
    cameras: tuple[CameraInput, ...]
    ego_from_lidar: np.ndarray
    global_from_ego: np.ndarray
    prev_ego_from_ego: np.ndarray
    labels: tuple[LabelInput, ...]
    recorded_flags: tuple[bool, ...]

    @property
    def estimated_bytes(self) -> int:
        """Bytes this sample will take in a tar, from file sizes (exact for copied files)."""
        files = [c.size_bytes for c in self.cameras] + [lab.size_bytes for lab in self.labels]
        return sum(_MEMBER_OVERHEAD + -(-n // 512) * 512 for n in files) + _BUILT_MEMBERS_ESTIMATE


@dataclass(frozen=True)
class ShardPlan:
    """One shard to write: its name, its scenes, its samples in order, and its input fingerprint."""

    name: str
    scenes: tuple[str, ...]
    samples: tuple[SampleInput, ...]
    fingerprint: str


@dataclass(frozen=True)
class ShardLimits:
    """When to close a shard: before it would exceed ``maxsize`` bytes or ``maxcount`` samples.

    A scene is never split, so a scene larger than a limit gets a shard of its own.
    """

    maxsize: int = 1_000_000_000
    maxcount: int = 100_000

    def __post_init__(self) -> None:
        if self.maxsize <= 0 or self.maxcount <= 0:
            raise ValueError(f"shard limits must be positive, got maxsize={self.maxsize} maxcount={self.maxcount}")


@dataclass(frozen=True)
class ShardingPlan:
    """All shards of one split, plus the samples that could not be planned.

    Attributes:
        split: the split's name (``all`` when none was asked for).
        shards: in order.
        problems: samples skipped while planning (DataError).
        num_scenes: scenes of the split found in the dataroot.
    """

    split: str
    shards: tuple[ShardPlan, ...]
    problems: tuple[DataError, ...]
    num_scenes: int

    @property
    def num_samples(self) -> int:
        return sum(len(s.samples) for s in self.shards)


def shard_name(split: str, index: int) -> str:
    """``<split>-%06d.tar``."""
    return f"{split}-{index:06d}.tar"


def plan_shards(source: NuScenesSource, split: Optional[str], labels: Optional[LabelStore], grid: GridSpec,
                limits: ShardLimits, strict: bool = False, progress: bool = True) -> ShardingPlan:
    """Plan the shards of one split.

    Args:
        source: the dataroot.
        split: devkit or dataroot split name; None for every scene (named ``all``).
        labels: the label store, or None to pack images and calibration only.
        grid: the grid of the label store (part of every fingerprint).
        limits: when to close a shard.
        strict: raise on the first bad sample instead of skipping it.
        progress: show a progress bar.
    Returns:
        The plan; samples with missing images or unreadable tables are left out and listed in
        ``problems``.
    Raises:
        DataError: unknown split, a split with no scene in the dataroot, a token with a dot, or
            (``strict``) any bad sample.
    """
    split_name = split or "all"
    if not split_name.replace("_", "").replace("-", "").isalnum():
        raise DataError(f"split name {split_name!r} cannot name shard files", kind="unknown_split")
    scenes = source.scenes(split)
    if not scenes:
        raise DataError(f"no scene of split {split_name!r} is in the dataroot", source.dataroot / source.version,
                        kind="empty_split")
    problems: list[DataError] = []
    planned: list[tuple[str, list[SampleInput]]] = []
    bar = tqdm(total=sum(len(s) for s in scenes), desc=f"plan {split_name}", unit="sample", disable=not progress)
    for scene in scenes:
        samples: list[SampleInput] = []
        prev_kf: Optional[Keyframe] = None
        for index, token in enumerate(scene.sample_tokens):
            bar.update(1)
            try:
                if "." in token or "/" in token:
                    raise DataError("sample token contains '.' or '/', which webdataset keys cannot hold",
                                    sample=token, kind="bad_token")
                kf = source.keyframe(token, _scene=scene, _index=index)
                samples.append(_sample_input(kf, len(scene), prev_kf, labels))
                prev_kf = kf
            except DataError as exc:
                if strict:
                    raise
                problems.append(exc)
                prev_kf = None
        planned.append((scene.name, samples))
    bar.close()
    shards = _assign(planned, split_name, limits, grid)
    return ShardingPlan(split_name, shards, tuple(problems), len(scenes))


def _sample_input(kf: Keyframe, scene_len: int, prev_kf: Optional[Keyframe],
                  labels: Optional[LabelStore]) -> SampleInput:
    ego_from_global = kf.ego_from_global
    cameras = []
    for channel in CAMERA_CHANNELS:
        cam = kf.cameras.get(channel)
        if cam is None:
            continue
        try:
            st = Path(cam.image_path).stat()
        except OSError:
            raise DataError(f"{channel} image is missing", cam.image_path, kf.token, kind="missing_image") from None
        cameras.append(CameraInput(channel, Path(cam.image_path), st.st_size, st.st_mtime_ns, cam.width, cam.height,
                                   np.asarray(cam.intrinsic, np.float64),
                                   ego_from_global @ cam.global_from_ego @ cam.ego_from_cam,
                                   np.asarray(cam.ego_from_cam, np.float64),
                                   np.asarray(cam.global_from_ego, np.float64), int(cam.timestamp)))
    # The previous keyframe's pose is only known when it was read just before (same scene, not skipped).
    if prev_kf is not None and prev_kf.token == kf.prev:
        prev_ego_from_ego = prev_kf.ego_from_global @ kf.global_from_ego
    else:
        prev_ego_from_ego = np.eye(4)
    files: tuple[LabelInput, ...] = ()
    flags = (False,) * len(SUPERVISION_FLAGS)
    if labels is not None:
        found = []
        for member, path in labels.files(kf.scene_name, kf.token):
            st = path.stat()
            found.append(LabelInput(member, path, st.st_size, st.st_mtime_ns))
        files = tuple(found)
        flags = labels.sample_flags(kf.token) or flags
    return SampleInput(kf.token, kf.scene_name, kf.scene_token, kf.location, kf.index, scene_len, int(kf.timestamp),
                       kf.prev, kf.next, tuple(cameras), np.asarray(kf.ego_from_lidar, np.float64),
                       np.asarray(kf.global_from_ego, np.float64), prev_ego_from_ego, files, flags)


def _assign(planned: list[tuple[str, list[SampleInput]]], split: str, limits: ShardLimits,
            grid: GridSpec) -> tuple[ShardPlan, ...]:
    groups: list[list[tuple[str, list[SampleInput]]]] = []
    current: list[tuple[str, list[SampleInput]]] = []
    count = size = 0
    for scene, samples in planned:
        if not samples:
            continue
        n = len(samples)
        b = sum(s.estimated_bytes for s in samples)
        if current and (count + n > limits.maxcount or size + b > limits.maxsize):
            groups.append(current)
            current, count, size = [], 0, 0
        current.append((scene, samples))
        count += n
        size += b
    if current:
        groups.append(current)
    out = []
    for i, group in enumerate(groups):
        name = shard_name(split, i)
        samples = tuple(s for _, ss in group for s in ss)
        out.append(ShardPlan(name, tuple(scene for scene, _ in group), samples, _fingerprint(name, samples, grid)))
    return tuple(out)


def _fingerprint(name: str, samples: tuple[SampleInput, ...], grid: GridSpec) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"schema_version": SCHEMA_VERSION, "name": name, "grid": grid.to_dict()},
                        sort_keys=True).encode())
    for s in samples:
        h.update(json.dumps(_describe(s), sort_keys=True).encode())
    return h.hexdigest()


def _describe(obj: object) -> object:
    # Every input value that reaches the shard bytes, as JSON (floats by repr: exact).
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (tuple, list)):
        return [_describe(v) for v in obj]
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _describe(getattr(obj, k)) for k in obj.__dataclass_fields__}
    return obj

