"""Building a :class:`~datatools.viz.sample.VizSample` from what a user has on disk.

- a nuScenes-format dataroot alone (LiDAR points, boxes, the six images): :func:`from_dataroot`;
- the label-store files of one sample (occupancy, masks, flow, future, ego motion, boxes, map),
  by their published layout: :func:`sample_from_label_arrays` / :func:`load_label_folder`;
- both: :func:`with_sensors` adds a dataroot's images and points to a label sample.

Shards carry the same arrays under member names (``occ.npz`` for ``labels.npz`` ...); the CLI maps
them and calls :func:`sample_from_label_arrays` too, so there is one conversion for every source.
"""

from __future__ import annotations

import dataclasses
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from datatools import label_groups
from datatools.boxes import Boxes3D
from datatools.errors import DataError
from datatools.geometry import invert_transform
from datatools.grid import GridSpec
from datatools.nuscenes_source import NuScenesSource
from datatools.records import Keyframe
from datatools.viz.sample import CameraView, EgoMotion, MapLayer, VizSample

__all__ = [
    "LABEL_FILE_NAMES", "decode_image_rgb", "read_image_rgb", "cameras_from_keyframe", "from_dataroot",
    "load_npz", "sample_from_label_arrays", "load_label_folder", "with_sensors",
]

LABEL_FILE_NAMES: tuple[str, ...] = label_groups.LABEL_FILE_NAMES
"""The per-sample files of a label store (each optional)."""

_OCC, _FUTURE, _EGO, _AGENTS, _MAP = (cls.GROUP.file for cls in (
    label_groups.Occupancy, label_groups.FutureOccupancy, label_groups.EgoMotion, label_groups.Agents,
    label_groups.MapElements))


def decode_image_rgb(data: bytes, source: Path | str, sample: Optional[str] = None) -> np.ndarray:
    """Decode JPEG/PNG bytes to ``(H, W, 3)`` uint8 RGB; DataError naming ``source`` when corrupt."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise DataError("image cannot be decoded (corrupt or not an image)", source, sample, kind="corrupt_image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image_rgb(path: Path | str, sample: Optional[str] = None) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB; DataError when missing or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise DataError("camera image is missing", path, sample, kind="missing_file")
    return decode_image_rgb(path.read_bytes(), path, sample)


def cameras_from_keyframe(keyframe: Keyframe) -> tuple[CameraView, ...]:
    """The keyframe's camera images with ``cam_from_ego`` into the keyframe's (LiDAR-time) ego frame.

    Each camera has its own ego pose (its own timestamp); going through the global frame makes the
    overlay exact instead of off by the ego's motion between the two timestamps.
    """
    out = []
    for channel, cam in keyframe.cameras.items():
        image = read_image_rgb(cam.image_path, keyframe.token)
        cam_from_ego = invert_transform(cam.global_from_cam) @ keyframe.global_from_ego
        out.append(CameraView(channel, image, cam.intrinsic.copy(), cam_from_ego))
    return tuple(out)


def from_dataroot(source: NuScenesSource, sample_token: str, grid: Optional[GridSpec] = None,
                  images: bool = True, points: bool = True, boxes: bool = True) -> VizSample:
    """A sample straight from a dataroot, no labels needed: LiDAR points, boxes, images.

    Args:
        source: the opened dataroot.
        sample_token: the keyframe.
        grid: the grid for framing (default: the project's default grid).
    Returns:
        A :class:`VizSample` in the keyframe's ego frame.
    Raises:
        DataError: unknown token, missing or corrupt point file or image.
    """
    kf = source.keyframe(sample_token)
    kwargs = {} if grid is None else {"grid": grid}
    return VizSample(
        token=kf.token, scene=kf.scene_name,
        boxes=source.annotations(kf.lidar, "ego").boxes if boxes else None,
        points=source.load_points(kf.lidar, "ego")[:, :3] if points else None,
        cameras=cameras_from_keyframe(kf) if images else (),
        lidar_origin=kf.ego_from_lidar[:2, 3].copy(),
        **kwargs,
    )


def load_npz(path: Path | str, sample: Optional[str] = None) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` (never unpickling); DataError naming the file when it is unreadable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DataError("label file is missing", path, sample, kind="missing_file") from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DataError(f"label file cannot be read: {exc}", path, sample, kind="bad_labels") from None


def _get(arrays: Mapping[str, np.ndarray], key: str, where: str, sample: str) -> np.ndarray:
    if key not in arrays:
        raise DataError(f"{where} has no array {key!r} (has: {', '.join(sorted(arrays))})", where, sample,
                        kind="bad_labels")
    return np.asarray(arrays[key])


def sample_from_label_arrays(token: str, scene: str, grid: GridSpec,
                             arrays: Mapping[str, Mapping[str, np.ndarray]],
                             lidar_origin: Optional[np.ndarray] = None) -> VizSample:
    """Convert the label-store arrays of one sample into a :class:`VizSample`.

    Args:
        token, scene: identifiers (for titles and errors).
        grid: the grid of the occupancy arrays.
        arrays: label-store file name (:data:`LABEL_FILE_NAMES`) -> its arrays; any file may be absent,
            and within ``labels.npz`` the masks and flow may be absent.
        lidar_origin: ``(2,)`` LiDAR xy in the ego frame, when the calibration is known.
    Raises:
        DataError: an expected array is missing or has the wrong shape.
    """
    fields: dict = {}
    try:
        if _OCC in arrays:
            a = arrays[_OCC]
            fields["semantics"] = _get(a, "semantics", _OCC, token).astype(np.uint8)
            for k in ("mask_lidar", "mask_camera"):
                if k in a:
                    fields[k] = np.asarray(a[k]).astype(np.uint8)
            if "flow" in a:
                fields["flow"] = np.asarray(a["flow"]).astype(np.float32)
        if _FUTURE in arrays:
            a = arrays[_FUTURE]
            fields["future_semantics"] = _get(a, "future_semantics", _FUTURE, token).astype(np.uint8)
            fields["future_valid"] = _get(a, "future_valid", _FUTURE, token).astype(bool)
        if _EGO in arrays:
            a = arrays[_EGO]
            fields["ego"] = EgoMotion(
                _get(a, "ego_history", _EGO, token).astype(np.float64),
                _get(a, "ego_history_valid", _EGO, token).astype(bool),
                _get(a, "ego_future", _EGO, token).astype(np.float64),
                _get(a, "ego_future_valid", _EGO, token).astype(bool),
                int(_get(a, "command", _EGO, token)) if "command" in a else -1)
        if _AGENTS in arrays:
            a = arrays[_AGENTS]
            b = _get(a, "boxes", _AGENTS, token).astype(np.float64).reshape(-1, 7)
            n = len(b)
            vel = np.asarray(a["velocity"], np.float64).reshape(n, 2) if "velocity" in a else np.full((n, 2), np.nan)
            label = np.asarray(a["occ_label"], np.int64).reshape(n) if "occ_label" in a else np.zeros(n, np.int64)
            inst = np.asarray(a["instance"]).astype(object).reshape(n) if "instance" in a else np.array([""] * n, object)
            fields["boxes"] = Boxes3D(b[:, :3], b[:, 3:6], b[:, 6], vel, label, inst)
            if "future" in a:
                fields["box_futures"] = np.asarray(a["future"], np.float64).reshape(n, -1, 2)
                fields["box_futures_valid"] = (np.asarray(a["future_valid"], bool).reshape(n, -1)
                                               if "future_valid" in a else None)
        if _MAP in arrays:
            a = arrays[_MAP]
            fields["map"] = MapLayer(_get(a, "polylines", _MAP, token).astype(np.float64),
                                     _get(a, "labels", _MAP, token).astype(np.int64))
        if lidar_origin is not None:
            fields["lidar_origin"] = np.asarray(lidar_origin, np.float64).reshape(2)
        return VizSample(token=token, scene=scene, grid=grid, **fields)
    except ValueError as exc:
        raise DataError(f"label arrays do not fit the grid {grid.shape}: {exc}", None, token, kind="bad_labels") from None


def load_label_folder(folder: Path | str, token: str, scene: str, grid: GridSpec) -> VizSample:
    """Read every label file present in a label store's ``<scene>/<token>/`` folder.

    Raises:
        DataError: the folder is missing or holds none of :data:`LABEL_FILE_NAMES`, or a file is bad.
    """
    folder = Path(folder)
    present = {name: folder / name for name in LABEL_FILE_NAMES if (folder / name).is_file()}
    if not present:
        raise DataError(f"no label files ({', '.join(LABEL_FILE_NAMES)}) for this sample", folder, token,
                        kind="missing_labels")
    arrays = {name: load_npz(path, token) for name, path in present.items()}
    return sample_from_label_arrays(token, scene, grid, arrays)


def with_sensors(sample: VizSample, sensors: VizSample) -> VizSample:
    """``sample`` plus the images, points and LiDAR origin of ``sensors`` (the same keyframe from a
    dataroot); boxes from ``sensors`` only where ``sample`` has none."""
    if sensors.token != sample.token:
        raise ValueError(f"different samples: {sample.token} and {sensors.token}")
    return dataclasses.replace(sample, cameras=sensors.cameras, points=sensors.points,
                               lidar_origin=sensors.lidar_origin,
                               boxes=sample.boxes if sample.boxes is not None else sensors.boxes)
