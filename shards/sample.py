"""The typed, numpy-side form of one shard sample (what :func:`shards.reader.decode_sample` returns).

Each label group is its own frozen dataclass whose field names are the array names of its
``.npz`` member (see :mod:`shards.schema`), and is None on a sample that lacks the member; the
label groups are the label store's own (:mod:`datatools.label_groups`), re-exported here. Arrays
keep the dtypes they are stored with and are read-only views of the inflated bytes (the trainer's
collate casts, and so copies, them for the model; copy before writing into one).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import Optional, Union

import numpy as np

from datatools.label_groups import Agents, CameraDepth, EgoMotion, FutureOccupancy, MapElements, Occupancy
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS

__all__ = ["SampleMeta", "SupervisionFlags", "Calibration", "Occupancy", "FutureOccupancy", "EgoMotion", "Agents",
           "MapElements", "CameraDepth", "ShardSample", "GROUP_TYPES"]


@dataclass(frozen=True)
class SampleMeta:
    """Identifiers and position of a sample (from ``meta.json``) and the shard it came from.

    Attributes:
        token: sample token (= webdataset key). scene, scene_token, location: its scene.
        sample_index: position in the scene (0-based); scene_num_samples: keyframes in the scene.
        timestamp: microseconds. prev, next: neighbouring tokens ('' at the scene's ends).
        cameras: channels whose JPEG is present, camera order.
        shard_position: position in the shard; shard_last: the shard's last sample.
        url: the shard it was read from ('' when unknown).
        schema_version: the layout it was written with.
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
    cameras: tuple[str, ...]
    shard_position: int
    shard_last: bool
    url: str
    schema_version: int

    @property
    def is_first(self) -> bool:
        """First keyframe of its scene: a temporal model resets its state here."""
        return self.sample_index == 0 or not self.prev


@dataclass(frozen=True)
class SupervisionFlags:
    """Which labels a sample has: one bool per name of ``datatools.supervision.SUPERVISION_FLAGS``."""

    occupancy: bool
    occupancy_semantics: bool
    mask_lidar: bool
    mask_camera: bool
    flow: bool
    future_occupancy: bool
    detection: bool
    motion: bool
    planning: bool
    map: bool
    camera_depth: bool

    @classmethod
    def from_tuple(cls, values: tuple[bool, ...]) -> SupervisionFlags:
        return cls(*(bool(v) for v in values))

    def as_tuple(self) -> tuple[bool, ...]:
        """Values in SUPERVISION_FLAGS order."""
        return tuple(getattr(self, f) for f in SUPERVISION_FLAGS)


@dataclass(frozen=True)
class Calibration:
    """``calib.npz``: per camera (axis 0, CAMERA_CHANNELS order) and per sample poses; see the schema."""

    intrinsics: np.ndarray
    image_size: np.ndarray
    camera_present: np.ndarray
    ego_from_cam: np.ndarray
    sensor_ego_from_cam: np.ndarray
    cam_global_from_ego: np.ndarray
    cam_timestamp: np.ndarray
    ego_from_lidar: np.ndarray
    global_from_ego: np.ndarray
    prev_ego_from_ego: np.ndarray


GROUP_TYPES: dict[str, type] = {"calib.npz": Calibration, **{
    cls.GROUP.member: cls for cls in (Occupancy, FutureOccupancy, EgoMotion, Agents, MapElements, CameraDepth)}}
"""The dataclass of each ``.npz`` member (field names = array names)."""


LabelGroupArrays = Union[Occupancy, FutureOccupancy, EgoMotion, Agents, MapElements, CameraDepth]
"""One label group's arrays (a :mod:`datatools.label_groups` dataclass)."""


@dataclass(frozen=True)
class ShardSample:
    """One decoded sample.

    Attributes:
        meta: identifiers and shard position.
        supervision: which labels exist (the trainer applies exactly these losses).
        calib: calibration and poses.
        jpeg: the six original JPEGs in CAMERA_CHANNELS order, None for an absent camera.
        occupancy, future, ego, agents, map, depth: label groups, None when the sample has none.
        images: ``(C, H, W, 3)`` uint8 RGB after :func:`shards.reader.decode_images` (zeros for an
            absent camera), else None; ``calib.intrinsics`` / ``image_size`` then describe these pixels.
    """

    meta: SampleMeta
    supervision: SupervisionFlags
    calib: Calibration
    jpeg: tuple[Optional[bytes], ...]
    occupancy: Optional[Occupancy] = None
    future: Optional[FutureOccupancy] = None
    ego: Optional[EgoMotion] = None
    agents: Optional[Agents] = None
    map: Optional[MapElements] = None
    depth: Optional[CameraDepth] = None
    images: Optional[np.ndarray] = None

    @classmethod
    def from_groups(cls, meta: SampleMeta, supervision: SupervisionFlags, calib: Calibration,
                    jpeg: tuple[Optional[bytes], ...], groups: Iterable[LabelGroupArrays]) -> ShardSample:
        """A sample with these label groups, each in the field of its class (at most one per class)."""
        by_field: dict[str, LabelGroupArrays] = {}
        for group in groups:
            name = _GROUP_FIELDS[type(group)]
            if name in by_field:
                raise ValueError(f"two {type(group).__name__} groups for one sample")
            by_field[name] = group
        return cls(meta, supervision, calib, jpeg, **by_field)

    def label_groups(self) -> tuple[LabelGroupArrays, ...]:
        """The label groups the sample has, in shard member order (each names its ``GROUP``)."""
        present = (getattr(self, name) for name in _GROUP_FIELDS.values())
        return tuple(g for g in present if g is not None)

    def jpeg_of(self, channel: str) -> Optional[bytes]:
        """The JPEG of one channel (e.g. ``CAM_FRONT``), or None."""
        return self.jpeg[CAMERA_CHANNELS.index(channel)]


def group_field_names(cls: type) -> tuple[str, ...]:
    """Field names of a group dataclass (used to check them against the schema)."""
    return tuple(f.name for f in fields(cls))


_GROUP_FIELDS: dict[type, str] = {Occupancy: "occupancy", FutureOccupancy: "future", EgoMotion: "ego",
                                  Agents: "agents", MapElements: "map", CameraDepth: "depth"}
"""The ShardSample field of each label group class, in shard member order."""
