"""The label-store contract: one file per label group and keyframe, and the arrays inside it.

A label store holds ``<scene>/<sample_token>/<file>`` for each group below (any may be missing).
Each group is declared once, here, as a frozen dataclass whose fields are the arrays of its file,
in the order they are written, each with its dtype and documented shape (symbols as in
:mod:`shards.schema`: ``X, Y, Z`` the grid, ``F`` future occupancy steps, ``T`` future waypoints,
``P`` history waypoints, ``N`` boxes (or, in ``depth.npz``, projected points), ``M`` polylines, ``K``
points per polyline, ``C`` the cameras of ``datatools.records.CAMERA_CHANNELS``). The label build
writes these classes' :meth:`arrays`, the shard writer packs each file into the shard member the
group names (under the same array names), the shard reader and the picture tools read them back.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from typing import ClassVar, Optional, Union

import numpy as np

from datatools.horizons import FUTURE_STEPS, HISTORY_STEPS

__all__ = ["Dim", "LabelArray", "LabelGroup", "Occupancy", "FutureOccupancy", "EgoMotion", "Agents",
           "MapElements", "CameraDepth", "LABEL_GROUPS", "LABEL_FILE_NAMES", "HORIZONS", "MAP_POINTS", "group_of_file"]

Dim = Union[int, str]
"""One axis of a documented shape: a fixed length or a symbol."""

HORIZONS: dict[str, int] = {"F": FUTURE_STEPS, "T": FUTURE_STEPS, "P": HISTORY_STEPS}
"""The lengths the label build gives the horizon symbols (a reader takes them from the arrays)."""

MAP_POINTS = 20
"""``K``: the points per map polyline the label build resamples to (``labels.vectormap``) and the
model's map head predicts (``model.config.HeadsConfig.map_points``)."""

_GRID = ("X", "Y", "Z")


@dataclass(frozen=True)
class LabelArray:
    """One array of a label file: its name, numpy dtype name (``str``: fixed-width unicode), shape,
    and whether it is present whenever the file is (False: the build may leave it out)."""

    name: str
    dtype: str
    shape: tuple[Dim, ...]
    required: bool = True


@dataclass(frozen=True)
class LabelGroup:
    """One label group: its label-store file, its shard member and its arrays in stored order."""

    file: str
    member: str
    arrays: tuple[LabelArray, ...]

    @property
    def stem(self) -> str:
        """The file name without ``.npz`` (``trajectory`` for ``trajectory.npz``)."""
        return self.file.split(".", 1)[0]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.arrays)

    def array(self, name: str) -> Optional[LabelArray]:
        return next((a for a in self.arrays if a.name == name), None)


def _array(dtype: str, shape: tuple[Dim, ...], required: bool = True):
    """A group field: an array of this dtype and shape (an optional one defaults to None: absent)."""
    meta = {"dtype": dtype, "shape": tuple(shape), "required": required}
    return field(default=MISSING if required else None, metadata=meta)


def _group(file: str, member: str):
    """Give a group dataclass its :class:`LabelGroup` (``GROUP``), read off its fields."""
    def bind(cls: type) -> type:
        cls.GROUP = LabelGroup(file, member, tuple(
            LabelArray(f.name, f.metadata["dtype"], f.metadata["shape"], f.metadata["required"]) for f in fields(cls)))
        return cls
    return bind


class _Arrays:
    GROUP: ClassVar[LabelGroup]

    def arrays(self) -> dict[str, np.ndarray]:
        """The file's arrays by name, in stored order; an absent optional array is left out."""
        values = ((a.name, getattr(self, a.name)) for a in self.GROUP.arrays)
        return {name: value for name, value in values if value is not None}


@_group("labels.npz", "occ.npz")
@dataclass(frozen=True)
class Occupancy(_Arrays):
    """Current occupancy in the keyframe's ego frame, grid ``[x, y, z]``; masks / flow may be absent."""

    semantics: np.ndarray = _array("uint8", _GRID)
    mask_lidar: Optional[np.ndarray] = _array("uint8", _GRID, required=False)
    mask_camera: Optional[np.ndarray] = _array("uint8", _GRID, required=False)
    flow: Optional[np.ndarray] = _array("float16", (*_GRID, 3), required=False)


@_group("future.npz", "future.npz")
@dataclass(frozen=True)
class FutureOccupancy(_Arrays):
    """Future keyframes' occupancy resampled into the current ego frame (``F`` = FUTURE_STEPS)."""

    future_tokens: np.ndarray = _array("str", ("F",))
    future_valid: np.ndarray = _array("uint8", ("F",))
    future_ego_from_ego: np.ndarray = _array("float64", ("F", 4, 4))
    future_semantics: np.ndarray = _array("uint8", ("F", *_GRID))


@_group("trajectory.npz", "ego.npz")
@dataclass(frozen=True)
class EgoMotion(_Arrays):
    """Ego waypoints (current ego frame), velocity, acceleration and driving command
    (``T`` = FUTURE_STEPS, ``P`` = HISTORY_STEPS)."""

    ego_future: np.ndarray = _array("float32", ("T", 3))
    ego_future_valid: np.ndarray = _array("uint8", ("T",))
    ego_history: np.ndarray = _array("float32", ("P", 3))
    ego_history_valid: np.ndarray = _array("uint8", ("P",))
    ego_velocity: np.ndarray = _array("float32", (3,))
    ego_acceleration: np.ndarray = _array("float32", (3,))
    command: np.ndarray = _array("int64", ())


@_group("agents.npz", "agents.npz")
@dataclass(frozen=True)
class Agents(_Arrays):
    """Boxes in the keyframe's ego frame with classes, identities and future centres (``T`` = FUTURE_STEPS)."""

    boxes: np.ndarray = _array("float32", ("N", 7))
    velocity: np.ndarray = _array("float32", ("N", 2))
    det_label: np.ndarray = _array("int64", ("N",))
    occ_label: np.ndarray = _array("uint8", ("N",))
    instance: np.ndarray = _array("str", ("N",))
    num_lidar_pts: np.ndarray = _array("int64", ("N",))
    visibility: np.ndarray = _array("int64", ("N",))
    future: np.ndarray = _array("float32", ("N", "T", 2))
    future_valid: np.ndarray = _array("uint8", ("N", "T"))


@_group("map.npz", "map.npz")
@dataclass(frozen=True)
class MapElements(_Arrays):
    """Vector map polylines in the keyframe's ego frame and their labels (indices into ``datatools.classes.MAP_CLASSES``)."""

    polylines: np.ndarray = _array("float32", ("M", "K", 2))
    labels: np.ndarray = _array("int64", ("M",))


@_group("depth.npz", "depth.npz")
@dataclass(frozen=True)
class CameraDepth(_Arrays):
    """The keyframe's LIDAR_TOP returns projected into each camera image (``N`` points, ``C`` cameras).

    ``points`` are ``[u, v, depth]``: ``u`` the column and ``v`` the row in pixels of the original
    (stored) image, pixel centres at integers (the convention of ``img_from_ego``), ``depth`` the
    camera-frame z in metres (>= 1). ``camera`` indexes ``datatools.records.CAMERA_CHANNELS``,
    ``semantics`` is the point's occupancy id (0 ignore, 1..16, 255 class unknown: no lidarseg),
    ``image_hw`` each camera's original ``(height, width)`` (0, 0 for a camera the sample lacks).
    Points are sorted by camera, then depth."""

    points: np.ndarray = _array("float32", ("N", 3))
    camera: np.ndarray = _array("uint8", ("N",))
    semantics: np.ndarray = _array("uint8", ("N",))
    image_hw: np.ndarray = _array("int32", ("C", 2))


LABEL_GROUPS: tuple[LabelGroup, ...] = tuple(c.GROUP for c in (Occupancy, FutureOccupancy, EgoMotion, Agents,
                                                                 MapElements, CameraDepth))
"""Every label group, in the order the shard members are written."""

LABEL_FILE_NAMES: tuple[str, ...] = tuple(g.file for g in LABEL_GROUPS)
"""The label-store file names of a sample, in group order."""


def group_of_file(file: str) -> Optional[LabelGroup]:
    """The group stored in a label-store file name (``agents.npz``), or None."""
    return next((g for g in LABEL_GROUPS if g.file == file), None)
