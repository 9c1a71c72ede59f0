"""Camera depth labels: the keyframe's LIDAR_TOP returns projected into each camera image.

The projection is the devkit's (``NuScenesExplorer.map_pointcloud_to_image``): LiDAR -> ego at the
LiDAR's timestamp -> global -> ego at the camera's timestamp -> camera, then the pinhole. A point is
kept when its camera-frame depth is at least :data:`MIN_DEPTH` and it lands inside the image,
``-0.5 <= u < W - 0.5`` and ``-0.5 <= v < H - 0.5`` (pixel centres at integers, the convention of the
training batch's ``img_from_ego``; the devkit keeps a one-pixel margin instead, ``1 < u < W - 1``).
Only the keyframe's own scan is used (not the aggregated sweeps): each point is a real return seen
at the keyframe time, with its lidarseg class where the sample has lidarseg.

The result is the :class:`datatools.label_groups.CameraDepth` group (``depth.npz``).
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from datatools.classes import lidarseg_to_occ
from datatools.geometry import invert_transform, project_pinhole, transform_points
from datatools.label_groups import CameraDepth
from datatools.records import CAMERA_CHANNELS, CameraRecord, LidarSweep
from datatools.supervision import OCC_UNKNOWN

__all__ = ["MIN_DEPTH", "cam_from_lidar", "project_into_image", "point_semantics", "camera_depth"]

MIN_DEPTH = 1.0
"""Points nearer than this to the camera plane (metres) are dropped (the devkit's ``min_dist``)."""


def cam_from_lidar(lidar: LidarSweep, camera: CameraRecord) -> np.ndarray:
    """``(4, 4)`` float64 LiDAR -> camera through the global frame, each sensor with the ego pose of
    its own timestamp (the devkit's chain, so the ego motion between the two captures is undone)."""
    return invert_transform(camera.global_from_cam) @ lidar.global_from_lidar


def project_into_image(points_lidar: np.ndarray, cam_from_lidar_: np.ndarray, intrinsic: np.ndarray,
                       width: int, height: int, min_depth: float = MIN_DEPTH) -> tuple[np.ndarray, np.ndarray]:
    """The points that land in one camera image, and where.

    Args:
        points_lidar: ``(N, 3+)`` metres, LiDAR frame.
        cam_from_lidar_: ``(4, 4)`` LiDAR -> camera (:func:`cam_from_lidar`).
        intrinsic: ``(3, 3)`` pinhole matrix of the image, pixels.
        width, height: image size, pixels.
        min_depth: smallest camera-frame depth kept, metres.
    Returns:
        ``index`` ``(M,)`` int64 of the kept points (ascending) and ``uvd`` ``(M, 3)`` float64
        ``[u, v, depth]``: column and row in pixels (centres at integers), depth in metres.
    """
    uv, depth = project_pinhole(transform_points(cam_from_lidar_, np.asarray(points_lidar)[:, :3]), intrinsic)
    with np.errstate(invalid="ignore"):
        keep = ((depth >= min_depth) & (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5))
    index = np.flatnonzero(keep)
    return index, np.column_stack([uv[index], depth[index]])


def point_semantics(lidarseg: Optional[np.ndarray], num_points: int) -> np.ndarray:
    """Occupancy id per point ``(N,)`` uint8: the lidarseg index through SurroundOcc's table
    (:func:`datatools.classes.lidarseg_to_occ`, 0 for noise / ignore classes), or 255 (occupied,
    class unknown) everywhere when the sample has no lidarseg (``lidarseg`` None)."""
    if lidarseg is None:
        return np.full(num_points, OCC_UNKNOWN, np.uint8)
    return lidarseg_to_occ(lidarseg)


def camera_depth(points_lidar: np.ndarray, semantics: np.ndarray, lidar: LidarSweep,
                 cameras: Mapping[str, CameraRecord], min_depth: float = MIN_DEPTH) -> CameraDepth:
    """The camera depth group of one keyframe.

    Args:
        points_lidar: ``(N, 3+)`` the keyframe scan, metres, LiDAR frame.
        semantics: ``(N,)`` uint8 occupancy id per point (:func:`point_semantics`).
        lidar: the scan's record (calibration and ego pose at its timestamp).
        cameras: channel -> camera record, for the cameras to project into (others get no points
            and ``image_hw`` (0, 0)).
        min_depth: smallest depth kept, metres.
    Returns:
        :class:`CameraDepth`: ``points`` ``(M, 3)`` float32 ``[u, v, depth]`` in original-image pixels
        and metres, ``camera`` ``(M,)`` uint8 index into ``CAMERA_CHANNELS``, ``semantics`` ``(M,)``
        uint8, ``image_hw`` ``(C, 2)`` int32; points sorted by camera, then depth (then scan order),
        so the bytes are a function of the inputs.
    """
    semantics = np.asarray(semantics, np.uint8)
    if len(semantics) != len(points_lidar):
        raise ValueError(f"{len(semantics)} classes for {len(points_lidar)} points")
    image_hw = np.zeros((len(CAMERA_CHANNELS), 2), np.int32)
    uvd, cam, sem, order = [], [], [], []
    for k, channel in enumerate(CAMERA_CHANNELS):
        rec = cameras.get(channel)
        if rec is None:
            continue
        image_hw[k] = (rec.height, rec.width)
        index, pts = project_into_image(points_lidar, cam_from_lidar(lidar, rec), rec.intrinsic, rec.width,
                                        rec.height, min_depth)
        uvd.append(pts)
        cam.append(np.full(len(index), k, np.uint8))
        sem.append(semantics[index])
        order.append(index)
    if not uvd:
        return CameraDepth(np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), np.zeros(0, np.uint8), image_hw)
    uvd_all, cam_all, sem_all, idx_all = (np.concatenate(a) for a in (uvd, cam, sem, order))
    points = uvd_all.astype(np.float32)
    sort = np.lexsort((idx_all, points[:, 2], cam_all))
    return CameraDepth(points[sort], cam_all[sort], sem_all[sort], image_hw)
