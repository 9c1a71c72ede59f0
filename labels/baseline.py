"""The single-frame baseline of the quality benchmark: one keyframe's own scan, no aggregation and no
densification. Its points are voxelized as they are and labelled by the same nearest-point rule
(their own lidarseg, or box classes). It shows what multi-frame aggregation and meshing add.
"""

from __future__ import annotations

import numpy as np

from datatools.boxes import points_in_boxes
from datatools.classes import lidarseg_to_occ
from datatools.geometry import transform_points
from datatools.nuscenes_source import NuScenesSource
from datatools.records import Keyframe
from datatools.supervision import OCC_UNKNOWN
from labels.aggregate import enlarged_boxes
from labels.config import OccConfig
from labels.semantics import StaticLabels, nearest_labels, semantics_grid
from labels.voxelize import occupied_voxels

__all__ = ["single_frame_labels"]


def single_frame_labels(src: NuScenesSource, keyframe: Keyframe, config: OccConfig) -> np.ndarray:
    """Semantic occupancy of ``keyframe`` from its own LiDAR scan only.

    Returns:
        ``config.grid.shape`` uint8 in the keyframe's ego frame (17 empty; ids as the real labels).
    Raises:
        DataError: the scan cannot be read.
    """
    raw = src.load_points(keyframe.lidar, "lidar")
    keep = np.any(np.abs(raw[:, :3]) > np.asarray(config.ego_half_extent), axis=1)
    pts = transform_points(keyframe.ego_from_lidar, raw[keep, :3])
    seg = src.lidarseg(keyframe, len(raw))
    classes = lidarseg_to_occ(seg)[keep] if seg is not None else np.full(len(pts), OCC_UNKNOWN, np.uint8)
    ann = src.annotations(keyframe.lidar, keyframe.ego_from_global)
    if len(ann):
        center, size = enlarged_boxes(ann.boxes, config)
        owner = points_in_boxes(pts, center, size, ann.boxes.yaw)
        inside = owner >= 0
        classes = classes.copy()
        classes[inside] = ann.boxes.label[owner[inside]].astype(np.uint8)
    from scipy.spatial import cKDTree

    static = StaticLabels(pts.astype(np.float32), classes, cKDTree(pts) if len(pts) else None)
    voxels = occupied_voxels(pts, config.grid)
    labels = nearest_labels(config.grid.index_to_center(voxels), np.eye(4), static, np.zeros((0, 3)),
                            np.zeros(0, np.uint8), config.semantic_max_distance)
    return semantics_grid(voxels, labels, config.grid)
