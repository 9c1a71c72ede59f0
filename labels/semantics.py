"""Semantics (step 5 of SurroundOcc's generator): each occupied voxel takes the class of its nearest
labelled point, through KD-trees instead of a brute-force GPU search, and only within
``semantic_max_distance`` of the voxel centre; farther voxels are 0 (ignore), not guessed.

Labelled points are

- the static points of keyframe scans, with their lidarseg class (255, occupied-unknown, for a
  keyframe whose lidarseg is missing), in the scene frame, one tree per scene;
- the objects' accumulated points placed at a keyframe's boxes, with their box's class, one small
  tree per keyframe.

A voxel takes the nearer of the two candidates (the object point on a tie).

**No-lidarseg rule.** When no keyframe of a scene has lidarseg, every static point of every scan
(averaged on ``static_downsample`` cells) is a labelled point of class 255: static structure is
occupied with unknown class, objects take their box class, and voxels farther than the cap from both
are 0. The sample's ``occupancy_semantics`` flag is then False ("partial").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from datatools.classes import OCC_EMPTY, OCC_NOISE
from datatools.geometry import transform_points
from datatools.grid import GridSpec
from datatools.supervision import OCC_UNKNOWN
from labels.aggregate import SceneAggregate
from labels.config import OccConfig
from labels.densify import voxel_downsample

__all__ = ["StaticLabels", "static_labels", "nearest_labels", "semantics_grid"]

_NO_LIDARSEG_CELL = 0.1  # metres: averaging cell of the unknown-class static cloud when none is configured


@dataclass(frozen=True)
class StaticLabels:
    """Labelled static points of a scene and their KD-tree.

    Attributes:
        points: ``(L, 3)`` float32 scene frame.
        classes: ``(L,)`` uint8 occupancy id (255 unknown).
        tree: ``cKDTree`` over ``points`` (None when there are none).
    """

    points: np.ndarray
    classes: np.ndarray
    tree: object


def static_labels(aggregate: SceneAggregate, config: OccConfig) -> StaticLabels:
    """The scene's labelled static points (see the module docstring for the no-lidarseg rule)."""
    if aggregate.has_lidarseg:
        pts, cls = aggregate.labelled_points, aggregate.labelled_classes
    else:
        (pts,) = voxel_downsample(aggregate.static_points, config.static_downsample or _NO_LIDARSEG_CELL)
        cls = np.full(len(pts), OCC_UNKNOWN, np.uint8)
    tree = cKDTree(np.asarray(pts, np.float64), balanced_tree=False, compact_nodes=False) if len(pts) else None
    return StaticLabels(np.asarray(pts, np.float32), np.asarray(cls, np.uint8), tree)


def _query(tree, classes: np.ndarray, queries: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
    if tree is None or len(queries) == 0:
        return np.full(len(queries), np.inf), np.zeros(len(queries), np.uint8)
    dist, idx = tree.query(queries, k=1, distance_upper_bound=cap, workers=1)
    hit = np.isfinite(dist)
    out = np.zeros(len(queries), np.uint8)
    out[hit] = classes[idx[hit]]
    return dist, out


def nearest_labels(centres_ego: np.ndarray, ego_from_scene: np.ndarray, static: StaticLabels,
                   object_points: np.ndarray, object_classes: np.ndarray, max_distance: float) -> np.ndarray:
    """Class of the nearest labelled point of each query, 0 beyond ``max_distance``.

    Args:
        centres_ego: ``(M, 3)`` voxel centres (or any queries), keyframe ego frame, metres.
        ego_from_scene: ``(4, 4)`` keyframe ego from scene frame.
        static: the scene's labelled static points.
        object_points: ``(P, 3)`` placed object points, ego frame.
        object_classes: ``(P,)`` uint8.
        max_distance: the cap, metres.
    Returns:
        ``(M,)`` uint8 occupancy ids (0 where nothing labelled lies within the cap).
    """
    centres_ego = np.asarray(centres_ego, np.float64)
    scene_from_ego = np.linalg.inv(ego_from_scene)
    d_static, c_static = _query(static.tree, static.classes, transform_points(scene_from_ego, centres_ego),
                                max_distance)
    obj_tree = cKDTree(np.asarray(object_points, np.float64)) if len(object_points) else None
    d_obj, c_obj = _query(obj_tree, np.asarray(object_classes, np.uint8), centres_ego, max_distance)
    take_obj = d_obj <= d_static
    out = np.where(take_obj, c_obj, c_static).astype(np.uint8)
    out[~np.isfinite(np.minimum(d_obj, d_static))] = OCC_NOISE
    return out


def semantics_grid(voxels: np.ndarray, classes: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Occ3D-like grid: ``grid.shape`` uint8, 17 (empty) everywhere but at ``voxels (M, 3)`` which
    get ``classes (M,)`` (0 ignore, 1..16, 255 occupied-unknown)."""
    out = np.full(grid.shape, OCC_EMPTY, np.uint8)
    if len(voxels):
        out[voxels[:, 0], voxels[:, 1], voxels[:, 2]] = classes
    return out
