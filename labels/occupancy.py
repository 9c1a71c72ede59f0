"""One keyframe's semantic occupancy grid from its surface: voxelize, then label (steps 4-5).

The same function serves the native grid (keyframe ego frame) and the SurroundOcc export (the
keyframe's LiDAR frame): only ``grid_from_ego`` changes, so the export is not a second pipeline.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from datatools.geometry import invert_transform, transform_points
from labels.config import OccConfig
from labels.semantics import StaticLabels, nearest_labels, semantics_grid
from labels.surface import KeyframeSurface
from labels.voxelize import occupied_voxels

__all__ = ["label_keyframe"]


def label_keyframe(surface: KeyframeSurface, static: StaticLabels, config: OccConfig,
                   grid_from_ego: Optional[np.ndarray] = None) -> np.ndarray:
    """Semantic occupancy of one keyframe.

    Args:
        surface: the keyframe's surface samples and placed object points (ego frame).
        static: the scene's labelled static points.
        config: grid and semantic distance cap.
        grid_from_ego: ``(4, 4)`` frame of the grid relative to the keyframe's ego frame (None: the
            ego frame itself, the native labels; ``lidar_from_ego`` for the SurroundOcc export).
    Returns:
        ``config.grid.shape`` uint8: 17 empty, 1..16 classes, 0 ignore (nothing labelled within
        ``semantic_max_distance``), 255 occupied with unknown class.
    """
    grid = config.grid
    voxels = occupied_voxels(surface.samples, grid, grid_from_ego)
    centres = grid.index_to_center(voxels)
    if grid_from_ego is not None:
        centres = transform_points(invert_transform(grid_from_ego), centres)
    classes = nearest_labels(centres, surface.ego_from_scene, static, surface.object_points,
                             surface.object_classes, config.semantic_max_distance)
    return semantics_grid(voxels, classes, grid)
