"""One keyframe's semantic occupancy grid from its surface: voxelize, then label (steps 4-5).

The same function serves the native grid (keyframe ego frame) and the SurroundOcc export (the
keyframe's LiDAR frame): only ``grid_from_ego`` changes, so the export is not a second pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from datatools.geometry import invert_transform, transform_points
from datatools.grid import GridSpec
from labels.config import OccConfig
from labels.semantics import (
    StaticLabels,
    nearest_labels_and_distance,
    propagate_labels,
    semantic_reach,
    semantics_grid,
)
from labels.surface import KeyframeSurface
from labels.voxelize import occupied_voxels

__all__ = ["label_keyframe", "KeyframeLabels", "label_keyframe_detail"]


@dataclass(frozen=True)
class KeyframeLabels:
    """One keyframe's labels with how each occupied voxel got its class.

    Attributes:
        semantics: ``grid.shape`` uint8, as :func:`label_keyframe` returns.
        voxels: ``(M, 3)`` int64 occupied voxel indices.
        classes: ``(M,)`` uint8 their classes.
        travel: ``(M,)`` float64 metres a label travelled to the voxel: the distance from the voxel
            centre to the labelled point it took, or, for a voxel labelled along the surface, the
            propagation steps times the voxel size (added to the reach); NaN where none arrived.
        propagated: ``(M,)`` bool: labelled along the surface (beyond every point's reach).
    """

    semantics: np.ndarray
    voxels: np.ndarray
    classes: np.ndarray
    travel: np.ndarray
    propagated: np.ndarray


def label_keyframe(surface: KeyframeSurface, static: StaticLabels, config: OccConfig,
                   grid_from_ego: Optional[np.ndarray] = None, grid: Optional[GridSpec] = None) -> np.ndarray:
    """Semantic occupancy of one keyframe.

    Args:
        surface: the keyframe's surface samples and placed object points (ego frame).
        static: the scene's labelled static points.
        config: grid and semantic reach.
        grid_from_ego: ``(4, 4)`` frame of the grid relative to the keyframe's ego frame (None: the
            ego frame itself, the native labels; ``lidar_from_ego`` for the SurroundOcc export).
        grid: the grid in that frame (None: ``config.grid``; the export passes ``SURROUNDOCC_GRID``).
    Returns:
        ``grid.shape`` uint8: 17 empty, 1..16 classes, 0 ignore (no labelled point in reach and
        none along the surface, or a lidarseg noise point), 255 occupied with unknown class.
    """
    return label_keyframe_detail(surface, static, config, grid_from_ego, grid).semantics


def label_keyframe_detail(surface: KeyframeSurface, static: StaticLabels, config: OccConfig,
                          grid_from_ego: Optional[np.ndarray] = None,
                          grid: Optional[GridSpec] = None) -> KeyframeLabels:
    """:func:`label_keyframe` with the per-voxel detail of :class:`KeyframeLabels`."""
    grid = config.grid if grid is None else grid
    voxels = occupied_voxels(surface.samples, grid, grid_from_ego)
    centres = grid.index_to_center(voxels)
    if grid_from_ego is not None:
        centres = transform_points(invert_transform(grid_from_ego), centres)
    reach = semantic_reach(centres, config.semantic_max_distance, config.semantic_reach_per_metre)
    classes, dist = nearest_labels_and_distance(centres, surface.ego_from_scene, static, surface.object_points,
                                                surface.object_classes, reach, config.semantic_max_distance,
                                                surface.keyframe.keyframe.index)
    missing = ~np.isfinite(dist)
    travel = np.where(missing, np.nan, dist)
    if config.semantic_propagate:
        classes, steps = propagate_labels(voxels, classes, missing, grid.shape)
        done = missing & (steps > 0)
        travel[done] = reach[done] + steps[done] * float(min(grid.voxel_size))
    return KeyframeLabels(semantics_grid(voxels, classes, grid), voxels, classes, travel,
                          missing & np.isfinite(travel))
