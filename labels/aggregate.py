"""Multi-sweep aggregation of one scene (steps 1-2 of SurroundOcc's generator, docs/labels.md "How labels are made").

Every LiDAR scan of the scene, keyframes and 20 Hz sweeps alike, is read once:

1. points inside a cube of ``ego_half_extent`` around the sensor (LiDAR frame) are dropped: they are
   the ego vehicle's own returns;
2. points inside the enlarged boxes of that scan (devkit interpolation at sweeps) are cut out and
   accumulated per instance token in the box's own frame (origin = box centre, x = heading);
3. everything else is static and accumulated in the *scene frame* (the ego frame of the scene's
   first keyframe, so that float32 keeps millimetres);
4. keyframe scans with lidarseg also give the *labelled static points* (their lidarseg classes);
   keyframe scans without lidarseg give static points of class 255 (occupied, unknown).

Each point keeps the position of the sensor that saw it, so normals can later be oriented towards
the sensor that actually observed the surface.

Bad input never raises out of :func:`aggregate_scene`: an unreadable scan is skipped and named, a
missing lidarseg degrades that keyframe's labelled points to "unknown", and boxes with no points or
with a category outside the class table are named once per instance (see :class:`~labels.problems.Problem`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.boxes import Boxes3D, points_in_boxes
from datatools.classes import NUSCENES_LIDARSEG_NAMES, lidarseg_to_occ
from datatools.errors import DataError
from datatools.geometry import transform_points
from datatools.nuscenes_source import NuScenesSource
from datatools.records import Annotations, Keyframe, LidarSweep, SceneRecord
from datatools.supervision import OCC_UNKNOWN
from labels.config import OccConfig
from labels.densify import voxel_downsample
from labels.heights import GroundCells, SceneHeights, ground_cells, recover_heights
from labels.problems import Problem
from labels.visibility import AggregatedRays

__all__ = ["ObjectCloud", "KeyframeBoxes", "SceneAggregate", "aggregate_scene", "enlarged_boxes",
           "box_pose", "keyframe_boxes", "static_rays"]

_KNOWN_CATEGORIES = frozenset(NUSCENES_LIDARSEG_NAMES)


@dataclass(frozen=True)
class ObjectCloud:
    """All points of one tracked object, accumulated over the scene's scans in its box frame.

    Attributes:
        instance: instance token.
        category: nuScenes category name.
        label: occupancy id of the category (0 when the category is unknown).
        points: ``(M, 3)`` float32, box frame (origin at the box centre, +x along the heading), metres.
        origins: ``(M, 3)`` float32, position of the sensor that saw each point, same frame.
    """

    instance: str
    category: str
    label: int
    points: np.ndarray
    origins: np.ndarray


@dataclass(frozen=True)
class KeyframeBoxes:
    """A keyframe and its annotated boxes in the global frame.

    Attributes:
        keyframe: the record (poses, LiDAR scan, lidarseg path).
        boxes: global-frame boxes (``label`` = occupancy id, ``instance`` = instance token).
        category: ``(N,)`` object array of category names.
    """

    keyframe: Keyframe
    boxes: Boxes3D
    category: np.ndarray


@dataclass(frozen=True)
class SceneAggregate:
    """Everything the meshing and labelling stages need from one scene's raw data.

    Attributes:
        scene: the scene record.
        scene_from_global: ``(4, 4)`` the scene frame (ego frame of the first keyframe).
        static_points: ``(N, 3)`` float32 scene frame: every static point of every usable scan.
        static_scan: ``(N,)`` int32: index into ``scan_origins`` of the scan each static point came from.
        scan_origins: ``(S, 3)`` float32 scene frame: sensor position of every usable scan.
        labelled_points: ``(L, 3)`` float32 scene frame: static points of keyframe scans.
        labelled_classes: ``(L,)`` uint8 occupancy id per labelled point (255 where lidarseg is missing).
        labelled_keyframe: ``(L,)`` int32 index (in ``keyframes``) of the keyframe scan of each
            labelled point.
        objects: instance token -> :class:`ObjectCloud` (instances with at least one point).
        keyframes: every keyframe of the scene with its boxes, in time order.
        num_scans: scans read successfully (of ``num_scans_total``).
        num_scans_total: scans of the scene (keyframes and sweeps).
        has_lidarseg: True when at least one keyframe of the scene has usable lidarseg.
        problems: what went wrong, each naming file and sample.
        heights: the height correction of every scan's ego pose (default mode; identity in
            ``faithful``), already applied to everything above: ``keyframes`` carry corrected poses
            and boxes, the points are placed with corrected poses.
    """

    scene: SceneRecord
    scene_from_global: np.ndarray
    static_points: np.ndarray
    static_scan: np.ndarray
    scan_origins: np.ndarray
    labelled_points: np.ndarray
    labelled_classes: np.ndarray
    labelled_keyframe: np.ndarray
    objects: dict
    keyframes: tuple
    num_scans: int
    num_scans_total: int
    has_lidarseg: bool
    problems: tuple
    heights: SceneHeights


def enlarged_boxes(boxes: Boxes3D, config: OccConfig) -> tuple[np.ndarray, np.ndarray]:
    """SurroundOcc's cut-out boxes: sizes times ``box_scale``, bottom lowered by ``box_lower``.

    Args:
        boxes: ``N`` boxes in any frame.
        config: the scale and lowering.
    Returns:
        ``(center (N, 3), size (N, 3))`` float64 in the boxes' frame; yaw is unchanged.
    """
    size = boxes.size * config.box_scale
    center = boxes.center.copy()
    # bottom goes from c - h/2 to c - h/2 - lower, height becomes scale * h
    center[:, 2] += (config.box_scale - 1.0) * boxes.size[:, 2] / 2.0 - config.box_lower
    return center, size


def box_pose(center: np.ndarray, yaw: float) -> np.ndarray:
    """``(4, 4)`` ``frame_from_box`` of a box with ``center (3,)`` and ``yaw`` in some frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = center
    return t


def _to_box_frame(points: np.ndarray, center: np.ndarray, yaw: float) -> np.ndarray:
    """``(M, 3)`` points of a frame -> the frame of a box (centre, yaw) of that frame, float64."""
    d = points - center
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def keyframe_boxes(src: NuScenesSource, keyframe: Keyframe) -> KeyframeBoxes:
    """The keyframe's annotated boxes in the global frame."""
    ann = src.annotations(keyframe.lidar, "global")
    return KeyframeBoxes(keyframe, ann.boxes, ann.category)


def _shifted(boxes: Boxes3D, dt_s: float) -> Boxes3D:
    """Boxes moved along their velocity by ``dt_s`` seconds (unknown velocity: not moved)."""
    vel = np.nan_to_num(boxes.velocity, nan=0.0)
    center = boxes.center.copy()
    center[:, :2] += vel * dt_s
    return Boxes3D(center, boxes.size, boxes.yaw, boxes.velocity, boxes.label, boxes.instance)


def _concat_boxes(parts: list[Boxes3D]) -> Boxes3D:
    parts = [p for p in parts if len(p)]
    if not parts:
        return Boxes3D.empty()
    return Boxes3D(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("center", "size", "yaw", "velocity", "label", "instance")))


def _sweep_boxes(src: NuScenesSource, sweep: LidarSweep, prev_kf: KeyframeBoxes | None,
                 next_kf: KeyframeBoxes | None, config: OccConfig) -> Boxes3D:
    """Global boxes at a non-key sweep: the devkit's interpolation, with unmatched instances fixed.

    The devkit returns, for an instance absent from the previous keyframe, the next keyframe's box
    unchanged, and nothing for an instance absent from the next keyframe. With
    ``extrapolate_unmatched_boxes`` the first are moved back along their velocity and the second are
    added, moved forward from the previous keyframe, so that their points leave the static map.
    """
    ann: Annotations = src.annotations(sweep, "global")
    boxes = ann.boxes
    if not config.extrapolate_unmatched_boxes or prev_kf is None or next_kf is None:
        return boxes
    prev_ids = set(prev_kf.boxes.instance.tolist())
    next_ids = set(next_kf.boxes.instance.tolist())
    appearing = np.array([i not in prev_ids for i in boxes.instance], bool)
    dt_next = (sweep.timestamp - next_kf.keyframe.lidar.timestamp) * 1e-6
    dt_prev = (sweep.timestamp - prev_kf.keyframe.lidar.timestamp) * 1e-6
    kept = boxes[~appearing]
    moved_back = _shifted(boxes[appearing], dt_next)
    leaving = np.array([i not in next_ids for i in prev_kf.boxes.instance], bool)
    moved_on = _shifted(prev_kf.boxes[leaving], dt_prev)
    return _concat_boxes([kept, moved_back, moved_on])


def aggregate_scene(src: NuScenesSource, scene: SceneRecord, config: OccConfig) -> SceneAggregate:
    """Read every scan of ``scene`` and split its points into static map and per-object clouds.

    Args:
        src: the dataset.
        scene: the scene to aggregate.
        config: ego cube, box enlargement, extrapolation switch.
    Returns:
        The scene's :class:`SceneAggregate`; problems are collected, not raised.
    Raises:
        DataError: only when the scene's records themselves cannot be read (no keyframes).
    """
    problems: list[Problem] = []
    keyframes = src.keyframes(scene)
    if not keyframes:
        raise DataError("scene has no samples", None, scene.name, kind="empty_scene")
    kf_boxes = [keyframe_boxes(src, kf) for kf in keyframes]
    by_token = {kb.keyframe.lidar.token: i for i, kb in enumerate(kf_boxes)}
    sweeps = src.sweeps(scene)
    scene_from_global = keyframes[0].ego_from_global
    half = np.asarray(config.ego_half_extent)

    categories: dict[str, str] = {}
    for kb in kf_boxes:
        for inst, cat in zip(kb.boxes.instance, kb.category):
            categories.setdefault(inst, cat)

    static_parts: list[np.ndarray] = []
    scan_parts: list[np.ndarray] = []
    scan_origins: list[np.ndarray] = []
    labelled_parts: list[np.ndarray] = []
    labelled_sweep: list[int] = []  # sweep index of each labelled part
    origin_sweep: list[int] = []  # sweep index of each usable scan
    cells: list[GroundCells | None] = []
    class_parts: list[np.ndarray] = []
    kf_parts: list[np.ndarray] = []
    obj_points: dict[str, list[np.ndarray]] = {}
    obj_origins: dict[str, list[np.ndarray]] = {}
    has_lidarseg = any(kb.keyframe.lidarseg_path is not None for kb in kf_boxes)
    num_scans = 0
    prev_kf: KeyframeBoxes | None = None
    last_kf = kf_boxes[-1]
    for j, sweep in enumerate(sweeps):
        kf_index = by_token.get(sweep.token)
        if kf_index is not None:
            current = kf_boxes[kf_index]
            boxes = current.boxes
        elif sweep.timestamp > last_kf.keyframe.lidar.timestamp:  # after the scene's last keyframe
            boxes = _shifted(last_kf.boxes, (sweep.timestamp - last_kf.keyframe.lidar.timestamp) * 1e-6)
        else:
            nxt = next((kb for kb in kf_boxes if kb.keyframe.token == sweep.sample_token), None)
            boxes = _sweep_boxes(src, sweep, prev_kf, nxt, config)
        sample = kf_boxes[kf_index].keyframe.token if kf_index is not None else sweep.sample_token
        try:
            raw = src.load_points(sweep, "lidar")
        except DataError as err:
            problems.append(Problem.from_error(err, "skipped_sweep", sample))
            cells.append(None)
            if kf_index is not None:
                prev_kf = kf_boxes[kf_index]
            continue
        num_scans += 1
        keep = np.any(np.abs(raw[:, :3]) > half, axis=1)
        pts = transform_points(sweep.global_from_lidar, raw[keep, :3])
        sensor = sweep.global_from_lidar[:3, 3]
        if len(boxes):
            center, size = enlarged_boxes(boxes, config)
            owner = points_in_boxes(pts, center, size, boxes.yaw)
        else:
            owner = np.full(len(pts), -1, np.int64)
        static = owner < 0
        cells.append(ground_cells(pts[static], sweep.global_from_ego, config.heights))
        static_scene = transform_points(scene_from_global, pts[static]).astype(np.float32)
        static_parts.append(static_scene)
        scan_parts.append(np.full(len(static_scene), len(scan_origins), np.int32))
        scan_origins.append(transform_points(scene_from_global, sensor[None])[0].astype(np.float32))
        origin_sweep.append(j)
        if (~static).any():
            idx = np.flatnonzero(~static)
            order = idx[np.argsort(owner[idx], kind="stable")]
            bounds = np.flatnonzero(np.diff(owner[order])) + 1
            for group in np.split(order, bounds):
                b = int(owner[group[0]])
                inst = str(boxes.instance[b])
                local = _to_box_frame(pts[group], boxes.center[b], float(boxes.yaw[b])).astype(np.float32)
                eye = _to_box_frame(sensor[None], boxes.center[b], float(boxes.yaw[b])).astype(np.float32)
                obj_points.setdefault(inst, []).append(local)
                obj_origins.setdefault(inst, []).append(np.broadcast_to(eye, local.shape))
        if kf_index is not None:
            kf = kf_boxes[kf_index].keyframe
            classes = _keyframe_classes(src, kf, len(raw), has_lidarseg, problems)
            if classes is not None:
                labelled_parts.append(static_scene)
                labelled_sweep.append(j)
                class_parts.append(classes[keep][static])
                kf_parts.append(np.full(len(static_scene), kf_index, np.int32))
            prev_kf = kf_boxes[kf_index]

    poses = np.array([sw.global_from_ego for sw in sweeps]).reshape(-1, 4, 4)
    times = np.array([sw.timestamp for sw in sweeps], np.int64)
    if config.mode == "default" and config.heights.recover:
        heights = recover_heights(poses, times, cells, config.heights)
    else:
        heights = SceneHeights.identity(times)
    # A global height step is a shift along the global z axis, expressed in the scene frame. The
    # first scan is the first keyframe, whose correction is 0: the scene frame does not move.
    up = scene_from_global[:3, 2].astype(np.float32)
    for parts, index in ((static_parts, origin_sweep), (labelled_parts, labelled_sweep)):
        for i, j in enumerate(index):
            if heights.dz[j] != 0.0:
                parts[i] = parts[i] + np.float32(heights.dz[j]) * up
    scan_origins = [o + np.float32(heights.dz[j]) * up for o, j in zip(scan_origins, origin_sweep)]
    kf_boxes = [KeyframeBoxes(heights.keyframe(kb.keyframe), heights.boxes(kb.boxes, kb.keyframe.lidar.timestamp),
                              kb.category) for kb in kf_boxes]

    objects = {}
    for inst in sorted(obj_points):
        cat = categories.get(inst, "")
        label = _instance_label(inst, cat, kf_boxes)
        objects[inst] = ObjectCloud(inst, cat, label, np.concatenate(obj_points[inst]),
                                    np.ascontiguousarray(np.concatenate(obj_origins[inst])))
    problems.extend(_box_problems(kf_boxes, objects, categories))
    if len(keyframes) == 1 and num_scans <= 1:
        problems.append(Problem("single_keyframe_scene", "scene has one keyframe and no sweeps: labels come "
                                "from that one scan, without temporal aggregation", None, keyframes[0].token,
                                "noted"))

    def cat(parts: list[np.ndarray], shape: tuple, dtype) -> np.ndarray:
        return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(shape, dtype)

    return SceneAggregate(
        scene=scene, scene_from_global=scene_from_global,
        static_points=cat(static_parts, (0, 3), np.float32),
        static_scan=cat(scan_parts, (0,), np.int32),
        scan_origins=np.asarray(scan_origins, np.float32).reshape(-1, 3),
        labelled_points=cat(labelled_parts, (0, 3), np.float32),
        labelled_classes=cat(class_parts, (0,), np.uint8),
        labelled_keyframe=cat(kf_parts, (0,), np.int32),
        objects=objects, keyframes=tuple(kf_boxes), num_scans=num_scans, num_scans_total=len(sweeps),
        has_lidarseg=has_lidarseg, problems=tuple(problems), heights=heights)


def _keyframe_classes(src: NuScenesSource, kf: Keyframe, num_points: int, scene_has_lidarseg: bool,
                      problems: list[Problem]) -> np.ndarray | None:
    """Occupancy class of every point of a keyframe scan: lidarseg mapped, or 255 when it is missing.

    A keyframe without lidarseg in a scene where others have it is a problem (named, degraded); a
    scene without any lidarseg is the documented no-lidarseg case and not a problem.
    """
    if kf.lidarseg_path is None:
        if scene_has_lidarseg:
            problems.append(Problem("missing_lidarseg", "keyframe has no lidarseg record while other keyframes "
                                    "of its scene have one: its static points label its own voxels as "
                                    "occupied, class unknown (255)", None, kf.token, "degraded"))
        return np.full(num_points, OCC_UNKNOWN, np.uint8)
    try:
        seg = src.lidarseg(kf, num_points)
    except DataError as err:
        problems.append(Problem(err.kind, err.message + ": its static points label its own voxels as "
                                "occupied, class unknown (255)", err.path, kf.token, "degraded"))
        return np.full(num_points, OCC_UNKNOWN, np.uint8)
    return lidarseg_to_occ(seg)


def _instance_label(inst: str, category: str, kf_boxes: list[KeyframeBoxes]) -> int:
    for kb in kf_boxes:
        hit = np.flatnonzero(kb.boxes.instance == inst)
        if len(hit):
            return int(kb.boxes.label[hit[0]])
    return 0


def _box_problems(kf_boxes: list[KeyframeBoxes], objects: dict, categories: dict[str, str]) -> list[Problem]:
    """One problem per instance: no points in any scan, or a category outside the class table."""
    out: list[Problem] = []
    seen: set[str] = set()
    for kb in kf_boxes:
        for inst in kb.boxes.instance:
            if inst in seen:
                continue
            seen.add(inst)
            cat = categories.get(inst, "")
            if cat not in _KNOWN_CATEGORIES:
                out.append(Problem("unknown_category", f"box of instance {inst} has category {cat!r}, which is "
                                   "not in the class table: its points are cut out of the static map and its "
                                   "voxels are ignore (0)", None, kb.keyframe.token, "degraded"))
            if inst not in objects:
                out.append(Problem("empty_box", f"box of instance {inst} ({cat}) holds no LiDAR point in any scan "
                                   "of the scene: it adds no occupancy", None, kb.keyframe.token, "noted"))
    return out


def static_rays(aggregate: SceneAggregate, cell: float) -> AggregatedRays:
    """The scene's static returns averaged on ``cell`` metre cells, each with the origin of the scan
    of its cell's first point, for the aggregated ``mask_lidar``."""
    points, scan = voxel_downsample(aggregate.static_points, cell, aggregate.static_scan)
    return AggregatedRays(points, aggregate.scan_origins[scan], aggregate.scene_from_global)
