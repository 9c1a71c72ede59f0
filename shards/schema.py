"""The shard sample schema: every tar member of a sample, every array inside it, and its version.

This table is the contract between the data side and the trainer. The writer checks the label
store's arrays against it, ``verify`` checks every shard against it, the reader builds its typed
samples from it, and the schema table in docs/shards.md is rendered from it (a test keeps them equal) (:func:`schema_markdown`).

A sample is a group of tar members ``<sample_token>.<member>``. Member names have no dot before
their extension (webdataset ends the key at the first dot). Array shapes use symbols:

- ``C``: the six cameras, in :data:`datatools.records.CAMERA_CHANNELS` order;
- ``X, Y, Z``: the grid's shape (the manifest's ``grid``, e.g. ``200 x 200 x 16``);
- ``F``: future occupancy steps; ``T``: ego / agent future waypoints; ``P``: ego history steps;
- ``N``: boxes (``agents.npz``) or projected LiDAR points (``depth.npz``); ``M``: map polylines;
  ``K``: points per polyline.

A symbol takes one value within a member; ``C``, ``X``, ``Y``, ``Z`` are fixed by the schema and grid.

Versions: 1 is the layout without ``depth.npz`` and without the ``camera_depth`` flag; 2 adds both
(each spec's ``since``). A reader of version 2 reads version-1 samples, their missing flags False.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from datatools.grid import GridSpec
from datatools.label_groups import (
    Agents,
    CameraDepth,
    EgoMotion,
    FutureOccupancy,
    LabelGroup,
    MapElements,
    Occupancy,
)
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS

__all__ = [
    "SCHEMA_VERSION", "SUPPORTED_SCHEMA_VERSIONS", "ArraySpec", "MemberSpec", "MetaKeySpec", "FlagSpec",
    "MEMBERS", "META_KEYS", "FLAG_REQUIREMENTS", "CAMERA_MEMBERS", "member_spec", "camera_member",
    "check_array", "check_header", "canonical_json", "schema_markdown", "Dim", "flags_of_version",
]

SCHEMA_VERSION = 2
"""Version of the sample layout below. Bump it on any change a reader could notice (and give what
it adds a ``since`` of the new version)."""

SUPPORTED_SCHEMA_VERSIONS: tuple[int, ...] = (1, 2)
"""Versions this code reads; readers refuse every other one."""

Dim = Union[int, str]
"""One axis of a documented shape: a fixed length or a symbol (see the module docstring)."""


@dataclass(frozen=True)
class ArraySpec:
    """One array inside an ``.npz`` member.

    Attributes:
        name: key inside the ``.npz``.
        dtype: numpy dtype name (``uint8``, ``float64``, ...) or ``str`` for a fixed-width unicode array.
        shape: documented shape (ints and symbols).
        frame: frame and units of the values.
        meaning: what the values are.
        required: present whenever the member is; False for arrays a label build may leave out.
    """

    name: str
    dtype: str
    shape: tuple[Dim, ...]
    frame: str
    meaning: str
    required: bool = True


@dataclass(frozen=True)
class MemberSpec:
    """One tar member of a sample.

    Attributes:
        name: member name after the key, e.g. ``occ.npz`` (tar name ``<token>.occ.npz``).
        kind: ``jpeg`` (raw bytes), ``npz`` (arrays) or ``json``.
        always: present in every sample (else only when its source exists).
        source: where it comes from (the dataroot or a label-store file name).
        meaning: what it holds.
        arrays: the arrays of an ``npz`` member, in the order they are stored.
        since: the first schema version with this member.
    """

    name: str
    kind: str
    always: bool
    source: str
    meaning: str
    arrays: tuple[ArraySpec, ...] = ()
    since: int = 1

    @property
    def stem(self) -> str:
        """The field name without extension (``occ`` for ``occ.npz``)."""
        return self.name.split(".", 1)[0]

    def array(self, name: str) -> Optional[ArraySpec]:
        for spec in self.arrays:
            if spec.name == name:
                return spec
        return None


@dataclass(frozen=True)
class MetaKeySpec:
    """One key of ``meta.json``: name, JSON type, meaning."""

    name: str
    type: str
    meaning: str


@dataclass(frozen=True)
class FlagSpec:
    """What a supervision flag needs: ``(member, array)`` pairs that must be present when it is True,
    and the first schema version whose ``meta.json`` records it (older samples lack it: False)."""

    flag: str
    needs: tuple[tuple[str, str], ...]
    meaning: str
    since: int = 1


def camera_member(channel: str) -> str:
    """Member name of a camera channel: ``CAM_FRONT`` -> ``cam_front.jpg``."""
    return f"{channel.lower()}.jpg"


CAMERA_MEMBERS: tuple[str, ...] = tuple(camera_member(c) for c in CAMERA_CHANNELS)
"""The six image members, in camera order."""

_GRID = ("X", "Y", "Z")


def _label_member(group: LabelGroup, meaning: str, docs: dict[str, tuple[str, str]], since: int = 1) -> MemberSpec:
    """The member of a label group: names, dtypes, shapes and file from the label-store contract
    (:mod:`datatools.label_groups`), ``docs`` adds each array's ``(frame, meaning)``; ``since``: the
    first schema version with it."""
    if tuple(docs) != group.names:
        raise ImportError(f"shards.schema documents {tuple(docs)} for {group.member}, the label store has "
                          f"{group.names}")
    return MemberSpec(group.member, "npz", False, group.file, meaning, tuple(
        ArraySpec(a.name, a.dtype, a.shape, *docs[a.name], a.required) for a in group.arrays), since)

_CALIB = MemberSpec("calib.npz", "npz", True, "dataroot tables", "calibration and poses", (
    ArraySpec("intrinsics", "float64", ("C", 3, 3), "pixels, of the stored JPEG",
              "pinhole matrix per camera; zeros for a camera the sample lacks"),
    ArraySpec("image_size", "int64", ("C", 2), "pixels", "[width, height] of each JPEG; 0 when absent"),
    ArraySpec("camera_present", "uint8", ("C",), "0/1", "1 where the camera's JPEG member exists"),
    ArraySpec("ego_from_cam", "float64", ("C", 4, 4), "camera -> keyframe ego, metres",
              "camera pose in the keyframe's ego frame (through the global frame, so the ego motion "
              "between the camera's and the LiDAR's timestamps is compensated); identity when absent"),
    ArraySpec("sensor_ego_from_cam", "float64", ("C", 4, 4), "camera -> ego at the camera time, metres",
              "the calibrated_sensor extrinsics as recorded; identity when absent"),
    ArraySpec("cam_global_from_ego", "float64", ("C", 4, 4), "ego at the camera time -> global, metres",
              "ego pose at each camera's timestamp; identity when absent"),
    ArraySpec("cam_timestamp", "int64", ("C",), "microseconds", "capture time per camera; 0 when absent"),
    ArraySpec("ego_from_lidar", "float64", (4, 4), "LIDAR_TOP -> ego, metres", "LiDAR extrinsics"),
    ArraySpec("global_from_ego", "float64", (4, 4), "ego -> global, metres",
              "ego pose at the keyframe's LiDAR timestamp (the label frame)"),
    ArraySpec("prev_ego_from_ego", "float64", (4, 4), "current ego -> previous keyframe's ego, metres",
              "identity at the first keyframe of a scene"),
))

_OCC = _label_member(Occupancy.GROUP, "current occupancy, keyframe ego frame, grid [x, y, z]", {
    "semantics": ("class id", "0 noise/ignore, 1..16 classes, 17 empty, 255 occupied with unknown class"),
    "mask_lidar": ("0/1", "voxel observed by a LiDAR ray (Occ3D style)"),
    "mask_camera": ("0/1", "voxel visible from some camera"),
    "flow": ("metres per 0.5 s, ego frame", "motion of the object the voxel belongs to; 0 for static voxels"),
})

_FUTURE = _label_member(FutureOccupancy.GROUP, "future occupancy T+1..T+F", {
    "future_tokens": ("sample token", "future keyframe's token, '' when invalid"),
    "future_valid": ("0/1", "1 where the future keyframe exists"),
    "future_ego_from_ego": ("ego_{t+k} -> ego_t, metres", "relative pose of each future keyframe"),
    "future_semantics": ("class id", "future occupancy resampled into the current ego frame (ids as in occ.npz)"),
})

_EGO = _label_member(EgoMotion.GROUP, "ego motion and command", {
    "ego_future": ("[x m, y m, yaw rad], current ego frame", "future waypoints (0.5 s apart) of the LIDAR_TOP origin"),
    "ego_future_valid": ("0/1", "waypoint exists"),
    "ego_history": ("[x m, y m, yaw rad], current ego frame", "past waypoints"),
    "ego_history_valid": ("0/1", "past waypoint exists"),
    "ego_velocity": ("m/s, ego frame", "ego velocity"),
    "ego_acceleration": ("m/s^2, ego frame", "ego acceleration"),
    "command": ("0 right, 1 left, 2 straight", "driving command (±2 m rule at 3 s)"),
})

_AGENTS = _label_member(Agents.GROUP, "3D boxes and their futures, keyframe ego frame", {
    "boxes": ("[x, y, z, l, w, h m, yaw rad], ego frame",
              "box centre, size (length, width, height), heading about +z from +x"),
    "velocity": ("m/s, ego frame", "box velocity (NaN when unknown)"),
    "det_label": ("index into DETECTION_CLASSES", "-1: not a detection class"),
    "occ_label": ("occupancy id", "class of the box in the occupancy table"),
    "instance": ("instance token", "identity across keyframes"),
    "num_lidar_pts": ("count", "LiDAR points in the box"),
    "visibility": ("level 1..4 (0 unknown)", "nuScenes visibility"),
    "future": ("metres, current ego frame", "future box centres (x, y)"),
    "future_valid": ("0/1", "future position exists"),
})

_MAP = _label_member(MapElements.GROUP, "vector map elements, keyframe ego frame", {
    "polylines": ("metres, ego frame", "polyline resampled to K points"),
    "labels": ("index into MAP_CLASSES", "divider, ped_crossing, boundary"),
})

_DEPTH = _label_member(CameraDepth.GROUP, "keyframe LiDAR points projected into the cameras", {
    "points": ("[u px, v px, depth m], original image",
               "column, row (pixel centres at integers) and camera-frame depth (>= 1 m); sorted by camera, "
               "then depth"),
    "camera": ("index into CAMERA_CHANNELS", "the camera the point projects into"),
    "semantics": ("occupancy id", "0 noise/ignore, 1..16 classes (lidarseg), 255 class unknown (no lidarseg)"),
    "image_hw": ("pixels", "(height, width) of each original image; 0 when the camera is absent"),
}, since=2)

_META = MemberSpec("meta.json", "json", True, "dataroot tables", "identifiers, flags and member checksums")

MEMBERS: tuple[MemberSpec, ...] = (
    _META, _CALIB,
    *(MemberSpec(m, "jpeg", False, "dataroot samples/", f"{c} image, the original JPEG bytes")
      for m, c in zip(CAMERA_MEMBERS, CAMERA_CHANNELS)),
    _OCC, _FUTURE, _EGO, _AGENTS, _MAP, _DEPTH,
)
"""Every member a sample can hold, in the order they are written."""

META_KEYS: tuple[MetaKeySpec, ...] = (
    MetaKeySpec("schema_version", "int", "this layout's version (SCHEMA_VERSION)"),
    MetaKeySpec("sample_token", "str", "the nuScenes sample token (= the webdataset key)"),
    MetaKeySpec("scene", "str", "scene name"),
    MetaKeySpec("scene_token", "str", "scene token"),
    MetaKeySpec("location", "str", "map location of the scene's log"),
    MetaKeySpec("sample_index", "int", "0-based position of the keyframe in its scene"),
    MetaKeySpec("scene_num_samples", "int", "keyframes in the scene"),
    MetaKeySpec("timestamp", "int", "keyframe time, microseconds"),
    MetaKeySpec("prev", "str", "previous keyframe's token, '' at the scene start"),
    MetaKeySpec("next", "str", "next keyframe's token, '' at the scene end"),
    MetaKeySpec("cameras", "list[str]", "camera channels whose JPEG member is present, in camera order"),
    MetaKeySpec("supervision", "dict[str, bool]", "one flag per SUPERVISION_FLAGS name: that label exists"),
    MetaKeySpec("shard_position", "int", "0-based position of the sample in its shard"),
    MetaKeySpec("shard_last", "bool", "true for the shard's last sample (a shard that ends without one "
                                      "was truncated)"),
    MetaKeySpec("members", "dict[str, {bytes, crc32}]", "every other member of the sample with its "
                                                        "size and CRC-32 (8 hex digits)"),
    MetaKeySpec("meta_crc32", "str", "CRC-32 of this JSON written canonically without this key"),
)
"""Keys of ``meta.json``, all always present."""

FLAG_REQUIREMENTS: tuple[FlagSpec, ...] = (
    FlagSpec("occupancy", (("occ.npz", "semantics"),), "occupancy grid (geometry at least)"),
    FlagSpec("occupancy_semantics", (("occ.npz", "semantics"),),
             "every occupied voxel has a class (no 255)"),
    FlagSpec("mask_lidar", (("occ.npz", "mask_lidar"),), "LiDAR visibility mask"),
    FlagSpec("mask_camera", (("occ.npz", "mask_camera"),), "camera visibility mask"),
    FlagSpec("flow", (("occ.npz", "flow"),), "occupancy flow"),
    FlagSpec("future_occupancy", (("future.npz", "future_semantics"),), "at least one valid future step"),
    FlagSpec("detection", (("agents.npz", "boxes"),), "3D boxes"),
    FlagSpec("motion", (("agents.npz", "future"),), "agent future trajectories"),
    FlagSpec("planning", (("ego.npz", "ego_future"),), "at least one valid ego future waypoint"),
    FlagSpec("map", (("map.npz", "polylines"),), "vector map elements"),
    FlagSpec("camera_depth", (("depth.npz", "points"),), "LiDAR depth and class at camera pixels", since=2),
)
"""For each supervision flag (in SUPERVISION_FLAGS order), the arrays it needs."""

if tuple(f.flag for f in FLAG_REQUIREMENTS) != SUPERVISION_FLAGS:
    raise ImportError("shards.schema.FLAG_REQUIREMENTS does not follow datatools.supervision.SUPERVISION_FLAGS")

_BY_NAME = {m.name: m for m in MEMBERS}
for _m in MEMBERS:  # a flag's members exist in every version that records the flag
    if _m.since > SCHEMA_VERSION:
        raise ImportError(f"shards.schema: member {_m.name} is newer than SCHEMA_VERSION {SCHEMA_VERSION}")
if [f.since for f in FLAG_REQUIREMENTS] != sorted(f.since for f in FLAG_REQUIREMENTS):
    raise ImportError("shards.schema: flags must be appended in version order (a version's flags are a prefix)")
for _f in FLAG_REQUIREMENTS:
    if any(_BY_NAME[m].since > _f.since for m, _ in _f.needs) or _f.since > SCHEMA_VERSION:
        raise ImportError(f"shards.schema: flag {_f.flag} is older than a member it needs, or newer than the schema")


def flags_of_version(version: int) -> tuple[str, ...]:
    """The supervision flags a sample of schema ``version`` records (a prefix of SUPERVISION_FLAGS)."""
    return tuple(f.flag for f in FLAG_REQUIREMENTS if f.since <= version)


def member_spec(name: str) -> Optional[MemberSpec]:
    """The spec of a member name (``occ.npz``), or None when the schema has no such member."""
    return _BY_NAME.get(name)


def check_array(spec: ArraySpec, array: np.ndarray, dims: dict[str, int],
                grid: Optional[GridSpec]) -> Optional[str]:
    """Check one array against its spec.

    Args:
        spec: the documented array.
        array: the value (only ``dtype`` and ``shape`` are looked at).
        dims: symbol -> length bound so far in this sample; updated with new symbols.
        grid: binds ``X, Y, Z``; None leaves them free (bound by the first array, like other symbols).
    Returns:
        None when it conforms, else a sentence saying what is wrong.
    """
    return check_header(spec, np.dtype(array.dtype), tuple(array.shape), dims, grid)


def check_header(spec: ArraySpec, dtype: np.dtype, shape: tuple[int, ...], dims: dict[str, int],
                 grid: Optional[GridSpec]) -> Optional[str]:
    """Like :func:`check_array` but from a dtype and shape (an ``.npy`` header), without the data."""
    if spec.dtype == "str":
        if dtype.kind != "U":
            return f"{spec.name}: dtype {dtype} is not a unicode string array"
    elif dtype != np.dtype(spec.dtype):
        return f"{spec.name}: dtype {dtype}, expected {spec.dtype}"
    if len(shape) != len(spec.shape):
        return f"{spec.name}: shape {shape}, expected {_shape_text(spec.shape)}"
    fixed = {"C": len(CAMERA_CHANNELS)}
    if grid is not None:
        fixed.update(zip(_GRID, _grid_shape(grid)))
    for axis, (want, got) in enumerate(zip(spec.shape, shape)):
        if isinstance(want, int):
            expected = want
        elif want in fixed:
            expected = fixed[want]
        else:
            expected = dims.setdefault(want, got)
        if got != expected:
            return (f"{spec.name}: shape {shape}, expected {_shape_text(spec.shape)} "
                    f"(axis {axis} should be {expected})")
    return None


@functools.lru_cache(maxsize=16)
def _grid_shape(grid: GridSpec) -> tuple[int, int, int]:
    return grid.shape  # computed with numpy on every access; checked once per array in the writer's loop


def canonical_json(doc: dict) -> bytes:
    """JSON with sorted keys, no spaces, ASCII only: how ``meta.json`` is written and ``meta_crc32`` taken."""
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode("ascii")


def _shape_text(shape: tuple[Dim, ...]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def schema_markdown() -> str:
    """The schema as Markdown tables (members, arrays, ``meta.json`` keys, flags), for docs/shards.md."""
    lines = [f"Schema version {SCHEMA_VERSION}. Tar member names are `<sample_token>.<member>`.", "",
             "| member | dtype | shape | frame / units | meaning |", "|---|---|---|---|---|"]
    for m in MEMBERS:
        when = "always" if m.always else f"when present ({m.source})"
        when += f"; since schema {m.since}" if m.since > 1 else ""
        lines.append(f"| **`{m.name}`** | {m.kind} | | | {m.meaning}; {when} |")
        for a in m.arrays:
            opt = "" if a.required else " (optional)"
            lines.append(f"| `{m.stem}`/`{a.name}`{opt} | {a.dtype} | `{_shape_text(a.shape)}` | {a.frame} | "
                         f"{a.meaning} |")
    lines += ["", "`meta.json` keys:", "", "| key | type | meaning |", "|---|---|---|"]
    lines += [f"| `{k.name}` | {k.type} | {k.meaning} |" for k in META_KEYS]
    lines += ["", "Supervision flags (`meta.json` `supervision`) and the arrays each needs:", "",
              "| flag | needs | meaning |", "|---|---|---|"]
    lines += [f"| `{f.flag}` | {', '.join(f'`{m}`/`{a}`' for m, a in f.needs)} | {f.meaning}"
              f"{f'; since schema {f.since}' if f.since > 1 else ''} |" for f in FLAG_REQUIREMENTS]
    return "\n".join(lines) + "\n"
