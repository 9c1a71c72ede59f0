"""What the pictures of one sample are made from: a typed bundle of optional layers, all in the
keyframe's ego frame (x forward, y left, z up, metres).

Any layer may be missing (a label store without images, a dataroot without labels, a shard without
future occupancy); :mod:`datatools.viz.show` draws what is there and says what is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from datatools.boxes import Boxes3D
from datatools.grid import DEFAULT_GRID, GridSpec

__all__ = ["CameraView", "EgoMotion", "MapLayer", "VizSample", "boxes_from_array", "boxes_from_detections"]


@dataclass(frozen=True)
class CameraView:
    """One camera image with the calibration that maps the keyframe's ego frame into it.

    Attributes:
        channel: e.g. ``CAM_FRONT``.
        image: ``(H, W, 3)`` uint8 RGB.
        intrinsic: ``(3, 3)`` float64 pinhole matrix for ``image``'s resolution, pixels.
        cam_from_ego: ``(4, 4)`` float64, keyframe ego frame -> camera frame (x right, y down,
            z forward). For nuScenes this is ``inv(global_from_cam) @ global_from_ego_keyframe``:
            the camera's own ego pose differs from the keyframe's by up to a few centimetres.
    """

    channel: str
    image: np.ndarray
    intrinsic: np.ndarray
    cam_from_ego: np.ndarray


@dataclass(frozen=True)
class EgoMotion:
    """The ego's past and future and its driving command, current ego frame.

    Attributes:
        history: ``(H, 3)`` float ``[x, y, yaw]``, oldest first; ``history_valid`` ``(H,)`` bool.
        future: ``(F, 3)`` float ``[x, y, yaw]`` at 0.5 s steps; ``future_valid`` ``(F,)`` bool.
        command: 0 right, 1 left, 2 straight (VAD order), or -1 unknown.
    """

    history: np.ndarray
    history_valid: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    command: int = -1


@dataclass(frozen=True)
class MapLayer:
    """Vector map: ``polylines`` ``(M, P, 2)`` float ego-frame metres; ``labels`` ``(M,)`` int index into
    :data:`datatools.classes.MAP_CLASSES`."""

    polylines: np.ndarray
    labels: np.ndarray


@dataclass(frozen=True)
class VizSample:
    """Every layer of one sample that a picture can show.

    Attributes:
        token: sample token; ``scene``: scene name (for titles).
        grid: the occupancy grid the voxel layers use.
        semantics: ``(X, Y, Z)`` uint8 occupancy ids (17 empty, 255 occupied-unknown), or None.
        mask_lidar, mask_camera: ``(X, Y, Z)`` 0/1 visibility masks, or None.
        flow: ``(X, Y, Z, 3)`` float metres per 0.5 s, ego frame, or None.
        future_semantics: ``(F, X, Y, Z)`` uint8 future occupancy resampled into the current ego
            frame, or None; ``future_valid`` ``(F,)`` bool.
        boxes: 3D boxes in the ego frame (``label`` = occupancy id), or None.
        box_futures: ``(N, T, 2)`` absolute future xy of each box, or None; ``box_futures_valid`` ``(N, T)``.
        map: vector map, or None.
        ego: ego motion and command, or None.
        points: ``(N, 3+)`` LiDAR points in the ego frame, or None.
        cameras: the camera images with calibration (may be empty).
        lidar_origin: ``(2,)`` ego-frame ``x, y`` of the LIDAR_TOP origin, where the ego waypoints
            start (they track the LiDAR); ``(0, 0)`` when the calibration is unknown.
    """

    token: str
    scene: str = ""
    grid: GridSpec = DEFAULT_GRID
    semantics: Optional[np.ndarray] = None
    mask_lidar: Optional[np.ndarray] = None
    mask_camera: Optional[np.ndarray] = None
    flow: Optional[np.ndarray] = None
    future_semantics: Optional[np.ndarray] = None
    future_valid: Optional[np.ndarray] = None
    boxes: Optional[Boxes3D] = None
    box_futures: Optional[np.ndarray] = None
    box_futures_valid: Optional[np.ndarray] = None
    map: Optional[MapLayer] = None
    ego: Optional[EgoMotion] = None
    points: Optional[np.ndarray] = None
    cameras: tuple[CameraView, ...] = ()
    lidar_origin: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        for name in ("semantics", "mask_lidar", "mask_camera"):
            arr = getattr(self, name)
            if arr is not None and tuple(arr.shape) != self.grid.shape:
                raise ValueError(f"VizSample.{name} has shape {arr.shape}, the grid is {self.grid.shape}")
        if self.flow is not None and tuple(self.flow.shape) != (*self.grid.shape, 3):
            raise ValueError(f"VizSample.flow has shape {self.flow.shape}, expected {(*self.grid.shape, 3)}")
        if self.future_semantics is not None and tuple(self.future_semantics.shape[1:]) != self.grid.shape:
            raise ValueError(f"VizSample.future_semantics has shape {self.future_semantics.shape}, "
                             f"expected (F, {', '.join(map(str, self.grid.shape))})")


def boxes_from_array(boxes: np.ndarray, labels: np.ndarray | None = None) -> Boxes3D:
    """``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (the label store's and the model's layout) -> :class:`Boxes3D`.

    Args:
        boxes: ``(N, 7)`` float, metres and radians, ego frame.
        labels: ``(N,)`` int occupancy ids used for colour (default 0).
    Returns:
        Boxes with NaN velocities and empty instance tokens.
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    n = len(b)
    lab = np.zeros(n, np.int64) if labels is None else np.asarray(labels, np.int64).reshape(n)
    return Boxes3D(b[:, :3].copy(), b[:, 3:6].copy(), b[:, 6].copy(), np.full((n, 2), np.nan), lab,
                   np.array([""] * n, dtype=object))


def boxes_from_detections(boxes: np.ndarray, det_labels: np.ndarray) -> Boxes3D:
    """Like :func:`boxes_from_array` for a detector's output: ``det_labels`` index
    :data:`datatools.classes.DETECTION_CLASSES` and are turned into occupancy ids for colour."""
    from datatools.viz.palette import detection_to_occ

    return boxes_from_array(boxes, detection_to_occ(det_labels))
