"""Semantics (step 5 of SurroundOcc's generator): each occupied voxel takes the class of its nearest
labelled point, through KD-trees instead of a brute-force GPU search, within a reach that grows with
range for the static map (:func:`semantic_reach`: ``semantic_max_distance`` near the ego, plus
``semantic_reach_per_metre`` per metre of range, since the gaps between LiDAR rings grow with it;
object points, dense in their boxes, keep ``semantic_max_distance``); the occupied voxels beyond
every labelled point's reach then take their class along the surface (:func:`propagate_labels`:
the majority class of their labelled 26-neighbours, repeated until nothing changes), so the
aggregated surface between far rings carries the class of the surface it continues. Only occupied
voxels not connected to any labelled one stay 0 (ignore).

Labelled points are

- the static points of keyframe scans, with their lidarseg class, in the scene frame, one tree per
  scene; the static points of a keyframe whose lidarseg is missing (in a scene where others have
  it) are class 255, occupied-unknown, and label that keyframe only (one tree of its own), so the
  missing file does not spread 255 into its neighbours' labels;
- the objects' accumulated points placed at a keyframe's boxes, with their box's class, one small
  tree per keyframe.

A voxel takes the nearer of the two candidates (the object point on a tie).

**No-lidarseg rule.** When no keyframe of a scene has lidarseg, every static point of every scan
(averaged on ``static_downsample`` cells) is a labelled point of class 255: static structure is
occupied with unknown class, objects take their box class, and voxels farther than the cap from both
are 0. The sample's ``occupancy_semantics`` flag is then False ("partial").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from datatools.classes import OCC_EMPTY, OCC_NOISE
from datatools.geometry import transform_points
from datatools.grid import GridSpec
from datatools.supervision import OCC_UNKNOWN
from labels.aggregate import SceneAggregate
from labels.config import OccConfig
from labels.densify import voxel_downsample

__all__ = ["StaticLabels", "static_labels", "nearest_labels", "nearest_labels_and_distance", "semantic_reach",
           "propagate_labels", "semantics_grid"]

_NO_LIDARSEG_CELL = 0.1  # metres: averaging cell of the unknown-class static cloud when none is configured


@dataclass(frozen=True)
class StaticLabels:
    """Labelled static points of a scene and their KD-tree.

    Attributes:
        points: ``(L, 3)`` float32 scene frame.
        classes: ``(L,)`` uint8 occupancy id (255 unknown).
        tree: ``cKDTree`` over ``points`` (None when there are none).
        own_unknown: keyframe index -> ``cKDTree`` over the scene-frame static points of that
            keyframe's scan when its lidarseg is missing (class 255, used for that keyframe only).
    """

    points: np.ndarray
    classes: np.ndarray
    tree: object
    own_unknown: dict = field(default_factory=dict)


def static_labels(aggregate: SceneAggregate, config: OccConfig) -> StaticLabels:
    """The scene's labelled static points (see the module docstring for the no-lidarseg rule)."""
    own: dict = {}
    if aggregate.has_lidarseg:
        pts, cls = aggregate.labelled_points, aggregate.labelled_classes
        unknown = cls == OCC_UNKNOWN
        for k in np.unique(aggregate.labelled_keyframe[unknown]):
            sel = unknown & (aggregate.labelled_keyframe == k)
            own[int(k)] = cKDTree(np.asarray(pts[sel], np.float64))
        pts, cls = pts[~unknown], cls[~unknown]
    else:
        (pts,) = voxel_downsample(aggregate.static_points, config.static_downsample or _NO_LIDARSEG_CELL)
        cls = np.full(len(pts), OCC_UNKNOWN, np.uint8)
    tree = cKDTree(np.asarray(pts, np.float64), balanced_tree=False, compact_nodes=False) if len(pts) else None
    return StaticLabels(np.asarray(pts, np.float32), np.asarray(cls, np.uint8), tree, own)


def _query(tree, classes: np.ndarray, queries: np.ndarray, cap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if tree is None or len(queries) == 0:
        return np.full(len(queries), np.inf), np.zeros(len(queries), np.uint8)
    dist, idx = tree.query(queries, k=1, distance_upper_bound=float(cap.max()), workers=1)
    dist[dist > cap] = np.inf
    hit = np.isfinite(dist)
    out = np.zeros(len(queries), np.uint8)
    out[hit] = classes[idx[hit]]
    return dist, out


def nearest_labels(centres_ego: np.ndarray, ego_from_scene: np.ndarray, static: StaticLabels,
                   object_points: np.ndarray, object_classes: np.ndarray,
                   max_distance: float | np.ndarray) -> np.ndarray:
    """Class of the nearest labelled point of each query, 0 beyond ``max_distance``.

    Args:
        centres_ego: ``(M, 3)`` voxel centres (or any queries), keyframe ego frame, metres.
        ego_from_scene: ``(4, 4)`` keyframe ego from scene frame.
        static: the scene's labelled static points.
        object_points: ``(P, 3)`` placed object points, ego frame.
        object_classes: ``(P,)`` uint8.
        max_distance: the cap, metres: one for all queries or ``(M,)`` one each.
    Returns:
        ``(M,)`` uint8 occupancy ids (0 where nothing labelled lies within the cap).
    """
    return nearest_labels_and_distance(centres_ego, ego_from_scene, static, object_points, object_classes,
                                       max_distance)[0]


def nearest_labels_and_distance(centres_ego: np.ndarray, ego_from_scene: np.ndarray, static: StaticLabels,
                                object_points: np.ndarray, object_classes: np.ndarray,
                                max_distance: float | np.ndarray, object_max_distance: float | None = None,
                                keyframe: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_labels` and ``(M,)`` float64 the distance to the point taken (inf: none in reach).

    ``object_max_distance`` (None: ``max_distance``) caps the object points separately: they are
    dense in their boxes, so the reach that grows with range for the static map's far rings would
    only let objects' classes spill onto their surroundings. ``keyframe`` (its index in the scene)
    adds that keyframe's own unknown-class points (:attr:`StaticLabels.own_unknown`)."""
    centres_ego = np.asarray(centres_ego, np.float64)
    cap = np.broadcast_to(np.asarray(max_distance, np.float64), (len(centres_ego),))
    obj_cap = cap if object_max_distance is None else np.full(len(centres_ego), float(object_max_distance))
    scene_from_ego = np.linalg.inv(ego_from_scene)
    d_static, c_static = _query(static.tree, static.classes, transform_points(scene_from_ego, centres_ego),
                                cap)
    own = static.own_unknown.get(keyframe) if keyframe is not None else None
    if own is not None:
        d_own, c_own = _query(own, np.full(own.n, OCC_UNKNOWN, np.uint8),
                              transform_points(scene_from_ego, centres_ego), cap)
        nearer = d_own < d_static
        d_static = np.where(nearer, d_own, d_static)
        c_static = np.where(nearer, c_own, c_static).astype(np.uint8)
    obj_tree = cKDTree(np.asarray(object_points, np.float64)) if len(object_points) else None
    d_obj, c_obj = _query(obj_tree, np.asarray(object_classes, np.uint8), centres_ego, obj_cap)
    take_obj = d_obj <= d_static
    out = np.where(take_obj, c_obj, c_static).astype(np.uint8)
    dist = np.minimum(d_obj, d_static)
    out[~np.isfinite(dist)] = OCC_NOISE
    return out, dist


def semantic_reach(centres_ego: np.ndarray, base: float, per_metre: float) -> np.ndarray:
    """``(M,)`` float64 reach of the nearest-labelled-point rule at each voxel centre ``(M, 3)`` (ego
    frame): ``base + per_metre * r`` metres, ``r`` the horizontal range from the ego origin."""
    c = np.asarray(centres_ego, np.float64)
    return base + per_metre * np.hypot(c[:, 0], c[:, 1])


_NEIGHBOURS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                        if (i, j, k) != (0, 0, 0)], np.int64)


def propagate_labels(voxels: np.ndarray, classes: np.ndarray, missing: np.ndarray, shape: tuple,
                     max_steps: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Carry classes along the occupied surface into the voxels that have none.

    Each step, every still-missing voxel with labelled 26-neighbours takes their majority class (the
    smallest id on a tie); steps repeat until no voxel changes (or ``max_steps``).

    Args:
        voxels: ``(M, 3)`` int64 occupied voxel indices.
        classes: ``(M,)`` uint8 their classes.
        missing: ``(M,)`` bool: voxels without a class yet (their ``classes`` entry is ignored).
        shape: the grid shape.
        max_steps: bound on the steps.
    Returns:
        ``(classes (M,) uint8, steps (M,) int32)``: the classes, and for each voxel the step at which
        it got its class (0: it had one; -1: still none, its class is 0).
    """
    out = np.asarray(classes, np.uint8).copy()
    steps = np.where(missing, -1, 0).astype(np.int32)
    if not missing.any() or missing.all():
        out[missing] = OCC_NOISE
        return out, steps
    lookup = np.full(shape, -1, np.int16)  # class of each occupied voxel, -1 missing or empty
    v = np.asarray(voxels, np.int64)
    lookup[v[~missing, 0], v[~missing, 1], v[~missing, 2]] = out[~missing]
    todo = np.flatnonzero(missing)
    hi = np.asarray(shape) - 1
    for step in range(1, max_steps + 1):
        nb = np.clip(v[todo][:, None, :] + _NEIGHBOURS[None], 0, hi)  # (U, 26, 3); clipped ones repeat a voxel
        lab = lookup[nb[..., 0], nb[..., 1], nb[..., 2]].astype(np.int64)  # (U, 26)
        row, col = np.nonzero(lab >= 0)
        if len(row) == 0:
            break
        votes = np.zeros((len(todo), 256), np.int32)
        np.add.at(votes, (row, lab[row, col]), 1)
        got = votes.max(axis=1) > 0
        winner = votes.argmax(axis=1)
        idx = todo[got]
        out[idx] = winner[got].astype(np.uint8)
        steps[idx] = step
        lookup[v[idx, 0], v[idx, 1], v[idx, 2]] = winner[got]
        todo = todo[~got]
        if len(todo) == 0:
            break
    out[steps < 0] = OCC_NOISE
    return out, steps


def semantics_grid(voxels: np.ndarray, classes: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Occ3D-like grid: ``grid.shape`` uint8, 17 (empty) everywhere but at ``voxels (M, 3)`` which
    get ``classes (M,)`` (0 ignore, 1..16, 255 occupied-unknown)."""
    out = np.full(grid.shape, OCC_EMPTY, np.uint8)
    if len(voxels):
        out[voxels[:, 0], voxels[:, 1], voxels[:, 2]] = classes
    return out
