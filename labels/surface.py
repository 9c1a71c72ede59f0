"""Per-keyframe surface samples (steps 3-4 of SurroundOcc's generator), in two modes.

``faithful`` is SurroundOcc's loop: for every keyframe the whole static map and every object's
accumulated cloud (placed at its box there) are merged, cropped, given normals oriented towards the
keyframe's LiDAR, meshed by Poisson at ``poisson_depth`` and trimmed. Its cost is one Poisson
reconstruction of millions of points per keyframe.

``default`` does the expensive work once per scene, because the static map and every object's
box-frame cloud are the same for all keyframes of a scene:

- the static map is averaged on ``static_downsample`` cells, given normals oriented towards the
  sensor that saw each point, and meshed once, with the octree depth chosen so the finest cell is at
  most ``static_cell`` over the scene's whole extent;
- each object is averaged, oriented and meshed once in its own box frame (``object_cell``), or
  kept as points when it has too few;
- per keyframe, the static vertices are moved into its ego frame and each object's vertices are
  placed at its box there, cropped to the enlarged box as SurroundOcc crops object points.

Both return a :class:`KeyframeSurface`: surface samples (vertices, plus the points themselves when
``include_points``) and the labelled object points, in the keyframe's ego frame. Voxelization and
semantics are shared, so the two modes differ only in how the surface is obtained.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from datatools.geometry import invert_transform, transform_points
from labels.aggregate import KeyframeBoxes, ObjectCloud, SceneAggregate, box_pose
from labels.config import OccConfig
from labels.densify import (
    MIN_POISSON_POINTS,
    density_trim,
    depth_for_cell,
    estimate_normals,
    poisson_mesh,
    poisson_vertices,
    poisson_vertices_many,
    voxel_downsample,
)

__all__ = ["KeyframeSurface", "PlacedObjects", "place_objects", "crop_box", "surfaces", "SceneMeshes",
           "mesh_scene"]


@dataclass(frozen=True)
class KeyframeSurface:
    """Surface samples of one keyframe.

    Attributes:
        keyframe: the keyframe and its global boxes.
        ego_from_scene: ``(4, 4)`` keyframe ego frame from the scene frame.
        samples: ``(V, 3)`` float64 ego frame: surface samples inside the crop region; every voxel
            holding one is occupied.
        object_points: ``(P, 3)`` float32 ego frame: accumulated object points placed at this
            keyframe's boxes (labelled by their box class).
        object_classes: ``(P,)`` uint8 occupancy id of each object point.
    """

    keyframe: KeyframeBoxes
    ego_from_scene: np.ndarray
    samples: np.ndarray
    object_points: np.ndarray
    object_classes: np.ndarray


@dataclass(frozen=True)
class PlacedObjects:
    """Object clouds placed at one keyframe's boxes, ego frame.

    Attributes:
        points: ``(P, 3)`` float64 labelled object points.
        classes: ``(P,)`` uint8 box class per point.
        samples: ``(Q, 3)`` float64 surface samples (default mode: mesh vertices and points; empty
            when no sample clouds were given).
    """

    points: np.ndarray
    classes: np.ndarray
    samples: np.ndarray


def crop_box(config: OccConfig) -> tuple[np.ndarray, np.ndarray]:
    """The crop region in the ego frame: the grid range grown by ``crop_margin``; ``(lo (3,), hi (3,))``."""
    lo = np.asarray(config.grid.range_min) - config.crop_margin
    hi = np.asarray(config.grid.range_max) + config.crop_margin
    return lo, hi


def _inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    keep = (points[:, 0] >= lo[0]) & (points[:, 0] < hi[0])
    for a in (1, 2):
        keep &= (points[:, a] >= lo[a]) & (points[:, a] < hi[a])
    return keep


def _moved(target_from_source: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float32 points through a rigid transform, in float32 (scene-frame coordinates stay
    within a few hundred metres, where float32 keeps a tenth of a millimetre); ``(N, 3)`` float32."""
    r = target_from_source[:3, :3].astype(np.float32)
    t = target_from_source[:3, 3].astype(np.float32)
    return np.asarray(points, np.float32) @ r.T + t


def _in_enlarged_box(local: np.ndarray, size: np.ndarray, config: OccConfig) -> np.ndarray:
    """Box-frame points inside the enlarged box of a box of ``size (3,)`` (l, w, h)."""
    dz = (config.box_scale - 1.0) * size[2] / 2.0 - config.box_lower
    half = size * config.box_scale / 2.0
    d = np.abs(local - np.array([0.0, 0.0, dz]))
    return np.all(d <= half + 1e-9, axis=1)


def place_objects(aggregate: SceneAggregate, kb: KeyframeBoxes, config: OccConfig,
                  labelled: dict | None = None, samples: dict | None = None) -> PlacedObjects:
    """Place every annotated object's clouds at its box of one keyframe.

    Following SurroundOcc, a placed point cloud is cropped to the enlarged box when it has at least
    ``min_points_to_crop_object`` points; surface samples (mesh vertices) are always cropped to it.

    Args:
        aggregate: the scene's clouds.
        kb: the keyframe and its global boxes.
        config: box enlargement and crop threshold.
        labelled: instance -> ``(P_i, 3)`` box-frame labelled points (default: every accumulated point).
        samples: instance -> ``(Q_i, 3)`` box-frame surface samples, or None.
    Returns:
        :class:`PlacedObjects` in the keyframe's ego frame.
    """
    ego_from_global = kb.keyframe.ego_from_global
    pts, cls, smp = [], [], []
    for b, inst in enumerate(kb.boxes.instance):
        obj: ObjectCloud | None = aggregate.objects.get(inst)
        if obj is None:
            continue
        ego_from_box = ego_from_global @ box_pose(kb.boxes.center[b], float(kb.boxes.yaw[b]))
        local = np.asarray(labelled[inst] if labelled is not None else obj.points, np.float64)
        if len(local) >= config.min_points_to_crop_object:
            local = local[_in_enlarged_box(local, kb.boxes.size[b], config)]
        pts.append(transform_points(ego_from_box, local))
        cls.append(np.full(len(local), obj.label, np.uint8))
        if samples is not None and inst in samples:
            v = samples[inst]
            v = v[_in_enlarged_box(v, kb.boxes.size[b], config)]
            smp.append(transform_points(ego_from_box, v))

    def cat(parts: list[np.ndarray], shape: tuple, dtype) -> np.ndarray:
        return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(shape, dtype)

    return PlacedObjects(cat(pts, (0, 3), np.float64), cat(cls, (0,), np.uint8), cat(smp, (0, 3), np.float64))


@dataclass(frozen=True)
class SceneMeshes:
    """The default mode's once-per-scene work.

    Attributes:
        static_vertices: ``(V, 3)`` float32 scene frame: the static mesh's vertices (untrimmed).
        static_densities: ``(V,)`` float32 their Poisson densities (trimmed per keyframe).
        static_points: ``(S, 3)`` float32 scene frame: the downsampled static points when
            ``include_points`` (else empty).
        static_depth: the octree depth used for the static mesh.
        object_samples: instance -> ``(Q, 3)`` float64 box-frame mesh vertices (and downsampled
            points when ``include_points``; only points for objects too small to mesh).
        object_labelled: instance -> ``(P, 3)`` float64 box-frame downsampled points (labelled).
    """

    static_vertices: np.ndarray
    static_densities: np.ndarray
    static_points: np.ndarray
    static_depth: int
    object_samples: dict
    object_labelled: dict


def mesh_scene(aggregate: SceneAggregate, config: OccConfig) -> SceneMeshes:
    """Mesh the static map once and every object once in its own frame (default mode)."""
    pts, scan = voxel_downsample(aggregate.static_points, config.static_downsample, aggregate.static_scan)
    if len(pts) >= MIN_POISSON_POINTS:
        normals = estimate_normals(pts, aggregate.scan_origins[scan], config.normals_knn)
        depth = depth_for_cell(pts, config.static_cell, config.max_static_depth)
        vertices, densities = poisson_mesh(pts, normals, depth, config.poisson_threads)
    else:
        depth, vertices, densities = 0, pts, np.full(len(pts), np.inf)
    points = pts if config.include_points and depth else np.zeros((0, 3), np.float32)
    insts = list(aggregate.objects)
    labelled, clouds, meshed = {}, [], []
    for inst in insts:
        obj = aggregate.objects[inst]
        opts, oorig = voxel_downsample(obj.points, config.object_downsample, obj.origins)
        labelled[inst] = opts.astype(np.float64)
        if len(opts) >= max(config.min_object_points_to_mesh, MIN_POISSON_POINTS):
            clouds.append((opts, estimate_normals(opts, oorig, config.normals_knn)))
            meshed.append(inst)
    vertices_of = dict(zip(meshed, poisson_vertices_many(clouds, config.object_cell, config.density_quantile,
                                                         config.poisson_threads)))
    samples = {}
    for inst in insts:
        parts = [vertices_of[inst]] if inst in vertices_of else []
        if config.include_points or inst not in vertices_of:
            parts.append(labelled[inst])
        samples[inst] = np.concatenate(parts)
    return SceneMeshes(vertices.astype(np.float32), densities.astype(np.float32), points.astype(np.float32), depth,
                       samples, labelled)


def _default_surface(aggregate: SceneAggregate, meshes: SceneMeshes, kb: KeyframeBoxes,
                     config: OccConfig) -> KeyframeSurface:
    ego_from_scene = kb.keyframe.ego_from_global @ invert_transform(aggregate.scene_from_global)
    lo, hi = crop_box(config)
    placed = place_objects(aggregate, kb, config, meshes.object_labelled, meshes.object_samples)
    vertices = _moved(ego_from_scene, meshes.static_vertices)
    inside = _inside(vertices, lo, hi)
    vertices, densities = vertices[inside], meshes.static_densities[inside]
    # SurroundOcc trims the lowest-density vertices of each keyframe's own mesh; the same quantile
    # over the shared mesh's vertices inside this keyframe's crop keeps that meaning.
    vertices = vertices[density_trim(densities, config.density_quantile)]
    points = _moved(ego_from_scene, meshes.static_points)
    samples = np.concatenate([vertices, points[_inside(points, lo, hi)], placed.samples.astype(np.float32)])
    samples = samples[_inside(samples, lo, hi)]
    keep = _inside(placed.points, lo, hi)
    return KeyframeSurface(kb, ego_from_scene, samples, placed.points[keep].astype(np.float32),
                           placed.classes[keep])


def _faithful_surface(aggregate: SceneAggregate, kb: KeyframeBoxes, config: OccConfig) -> KeyframeSurface:
    ego_from_scene = kb.keyframe.ego_from_global @ invert_transform(aggregate.scene_from_global)
    lo, hi = crop_box(config)
    placed = place_objects(aggregate, kb, config)
    merged = np.concatenate([transform_points(ego_from_scene, aggregate.static_points), placed.points])
    merged = merged[_inside(merged, lo, hi)]
    # SurroundOcc orients every normal towards the keyframe's LiDAR (its cloud is in that frame)
    sensor = kb.keyframe.ego_from_lidar[:3, 3]
    normals = estimate_normals(merged, sensor, config.normals_knn)
    vertices = poisson_vertices(merged, normals, config.poisson_depth, config.density_quantile,
                                config.poisson_threads)
    vertices = vertices[_inside(vertices, lo, hi)]
    keep = _inside(placed.points, lo, hi)
    return KeyframeSurface(kb, ego_from_scene, vertices, placed.points[keep].astype(np.float32),
                           placed.classes[keep])


def surfaces(aggregate: SceneAggregate, config: OccConfig,
             keyframes: tuple | None = None) -> Iterator[KeyframeSurface]:
    """Surface samples of each keyframe of the scene, in time order, in ``config.mode``.

    Args:
        aggregate: the scene's clouds.
        config: mode and parameters.
        keyframes: a subset of ``aggregate.keyframes`` (default: all).
    Yields:
        One :class:`KeyframeSurface` per keyframe. The default mode meshes the scene before the
        first one.
    """
    todo = aggregate.keyframes if keyframes is None else keyframes
    if config.mode == "faithful":
        for kb in todo:
            yield _faithful_surface(aggregate, kb, config)
        return
    meshes = mesh_scene(aggregate, config)
    for kb in todo:
        yield _default_surface(aggregate, meshes, kb, config)
