"""Typed records that the nuScenes source returns (no untyped dicts cross module boundaries).

All transforms are ``(4, 4)`` float64 ``target_from_source`` (see :mod:`datatools.geometry`);
timestamps are integer microseconds as in nuScenes; paths are absolute.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from datatools.boxes import Boxes3D
from datatools.geometry import invert_transform

__all__ = ["CAMERA_CHANNELS", "REQUIRED_TABLES", "CameraRecord", "LidarSweep", "Keyframe", "SceneRecord", "Annotations"]

CAMERA_CHANNELS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT",
)
"""The six nuScenes cameras, in the devkit's clockwise order starting at the front."""

REQUIRED_TABLES: tuple[str, ...] = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                                    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")
"""The 13 tables of a version folder the devkit loads (each may be ``[]``)."""


@dataclass(frozen=True)
class CameraRecord:
    """One camera image of a keyframe.

    Attributes:
        channel: e.g. ``CAM_FRONT``.
        token: the camera ``sample_data`` token.
        image_path: absolute path of the JPEG.
        width, height: image size in pixels, from the ``sample_data`` record.
        intrinsic: ``(3, 3)`` float64 pinhole matrix, pixels.
        ego_from_cam: ``(4, 4)`` camera -> ego (the ego at the camera's own timestamp).
        global_from_ego: ``(4, 4)`` ego pose at the camera's timestamp.
        timestamp: microseconds.
    """

    channel: str
    token: str
    image_path: Path
    width: int
    height: int
    intrinsic: np.ndarray
    ego_from_cam: np.ndarray
    global_from_ego: np.ndarray
    timestamp: int

    @property
    def global_from_cam(self) -> np.ndarray:
        return self.global_from_ego @ self.ego_from_cam


@dataclass(frozen=True)
class LidarSweep:
    """One LIDAR_TOP scan (a keyframe's or a 20 Hz sweep's).

    Attributes:
        token: the LiDAR ``sample_data`` token.
        timestamp: microseconds.
        path: absolute path of the ``.pcd.bin``.
        is_key_frame: True for the keyframe scan.
        sample_token: the sample the devkit links it to (for a non-key sweep, the *next* keyframe).
        ego_from_lidar: ``(4, 4)`` sensor calibration.
        global_from_ego: ``(4, 4)`` ego pose at this scan's timestamp.
    """

    token: str
    timestamp: int
    path: Path
    is_key_frame: bool
    sample_token: str
    ego_from_lidar: np.ndarray
    global_from_ego: np.ndarray

    @property
    def global_from_lidar(self) -> np.ndarray:
        return self.global_from_ego @ self.ego_from_lidar

    @property
    def lidar_from_global(self) -> np.ndarray:
        return invert_transform(self.global_from_lidar)

    @property
    def ego_from_global(self) -> np.ndarray:
        return invert_transform(self.global_from_ego)


@dataclass(frozen=True)
class Keyframe:
    """One annotated sample (2 Hz keyframe).

    The keyframe's *ego frame* (the ego pose at its LiDAR timestamp) is the canonical label frame.

    Attributes:
        token: sample token.
        scene_name, scene_token: the scene it belongs to.
        index: position within the scene, 0-based.
        timestamp: microseconds (the sample's timestamp).
        prev, next: neighbouring sample tokens, ``""`` at the ends.
        lidar: the keyframe's LIDAR_TOP scan.
        cameras: channel -> :class:`CameraRecord`, for the cameras the dataroot has (may be empty).
        lidarseg_path: absolute path of the lidarseg ``.bin``, or None when the sample has none.
        location: map location (e.g. ``singapore-onenorth``).
    """

    token: str
    scene_name: str
    scene_token: str
    index: int
    timestamp: int
    prev: str
    next: str
    lidar: LidarSweep
    cameras: dict = field(default_factory=dict)
    lidarseg_path: Optional[Path] = None
    location: str = ""

    @property
    def global_from_ego(self) -> np.ndarray:
        return self.lidar.global_from_ego

    @property
    def ego_from_global(self) -> np.ndarray:
        return self.lidar.ego_from_global

    @property
    def ego_from_lidar(self) -> np.ndarray:
        return self.lidar.ego_from_lidar


@dataclass(frozen=True)
class SceneRecord:
    """A scene: its samples in time order.

    Attributes:
        token, name, description: from the ``scene`` table.
        location: map location of its log.
        log_token: the log it was recorded in.
        sample_tokens: every keyframe token, first to last.
    """

    token: str
    name: str
    description: str
    location: str
    log_token: str
    sample_tokens: tuple

    def __len__(self) -> int:
        return len(self.sample_tokens)


@dataclass(frozen=True)
class Annotations:
    """The boxes of one scan, in one frame, with their nuScenes attributes.

    Attributes:
        boxes: geometry (``label`` = occupancy id, ``instance`` = instance token).
        category: ``(N,)`` object array of nuScenes category names.
        detection_label: ``(N,)`` int64 index into ``DETECTION_CLASSES``, -1 for other categories.
        num_lidar_pts: ``(N,)`` int64 from the annotation (-1 for boxes interpolated at a sweep).
        visibility: ``(N,)`` int64 visibility level 1..4 (0 unknown).
        token: ``(N,)`` object array of ``sample_annotation`` tokens (for an interpolated box: the
            annotation of the next keyframe the devkit interpolated towards).
        frame: the frame of ``boxes``: ``"global"``, ``"ego"`` (the scan's ego) or ``"custom"``.
    """

    boxes: Boxes3D
    category: np.ndarray
    detection_label: np.ndarray
    num_lidar_pts: np.ndarray
    visibility: np.ndarray
    token: np.ndarray
    frame: str = "global"

    def __len__(self) -> int:
        return len(self.boxes)

    def __getitem__(self, idx: np.ndarray | slice) -> Annotations:
        return Annotations(self.boxes[idx], self.category[idx], self.detection_label[idx],
                           self.num_lidar_pts[idx], self.visibility[idx], self.token[idx], self.frame)

    def transformed(self, target_from_current: np.ndarray, frame: str = "custom") -> Annotations:
        return Annotations(self.boxes.transformed(target_from_current), self.category, self.detection_label,
                           self.num_lidar_pts, self.visibility, self.token, frame)
