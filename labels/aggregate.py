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

from dataclasses import dataclass, field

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
    """The boxes of every part, in order, as one :class:`Boxes3D`."""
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
    keyframes = src.keyframes(scene)
    if not keyframes:
        raise DataError("scene has no samples", None, scene.name, kind="empty_scene")
    kf_boxes = [keyframe_boxes(src, kf) for kf in keyframes]
    by_token = {kb.keyframe.lidar.token: i for i, kb in enumerate(kf_boxes)}
    sweeps = src.sweeps(scene)
    parts = _SceneParts(keyframes[0].ego_from_global,
                        has_lidarseg=any(kb.keyframe.lidarseg_path is not None for kb in kf_boxes))

    prev_kf: KeyframeBoxes | None = None
    for j, sweep in enumerate(sweeps):
        kf_index = by_token.get(sweep.token)
        boxes = _scan_boxes(src, sweep, kf_index, kf_boxes, prev_kf, config)
        _add_scan(parts, src, j, sweep, boxes, kf_index, kf_boxes, config)
        if kf_index is not None:
            prev_kf = kf_boxes[kf_index]

    heights = _scene_heights(sweeps, parts.cells, config)
    corrected = _apply_heights(parts, kf_boxes, heights)
    categories = _categories(kf_boxes)
    objects = _object_clouds(parts, categories, corrected)
    problems = parts.problems + _box_problems(corrected, objects, categories)
    if len(keyframes) == 1 and parts.num_scans <= 1:
        problems.append(Problem("single_keyframe_scene", "scene has one keyframe and no sweeps: labels come "
                                "from that one scan, without temporal aggregation", None, keyframes[0].token,
                                "noted"))
    return parts.finish(scene, objects, corrected, heights, problems, num_scans_total=len(sweeps))


@dataclass
class _SceneParts:
    """The per-scan pieces of one scene, in scan order, until :meth:`finish` concatenates them.

    Attributes:
        scene_from_global: ``(4, 4)`` float64, the scene frame (ego frame of the first keyframe).
        has_lidarseg: at least one keyframe of the scene has a lidarseg record.
        static: per usable scan, ``(n, 3)`` float32 static points, scene frame, metres.
        static_scan: per usable scan, ``(n,)`` int32 index of that scan in ``origins``.
        origins: per usable scan, ``(3,)`` float32 sensor position, scene frame, metres.
        origin_sweep: per usable scan, its index among the scene's scans.
        cells: per scan (usable or not, ``None`` when unreadable), the ground cells of its static points.
        labelled: per labelled keyframe scan, ``(l, 3)`` float32 static points, scene frame, metres.
        labelled_sweep: per labelled keyframe scan, its index among the scene's scans.
        classes: per labelled keyframe scan, ``(l,)`` uint8 occupancy id of each point.
        labelled_keyframe: per labelled keyframe scan, ``(l,)`` int32 keyframe index.
        obj_points: instance token -> its ``(m, 3)`` float32 box-frame points of every scan.
        obj_origins: instance token -> its ``(m, 3)`` float32 box-frame sensor positions of every scan.
        num_scans: scans read successfully.
        problems: what went wrong while reading, in scan order.
    """

    scene_from_global: np.ndarray
    has_lidarseg: bool
    static: list[np.ndarray] = field(default_factory=list)
    static_scan: list[np.ndarray] = field(default_factory=list)
    origins: list[np.ndarray] = field(default_factory=list)
    origin_sweep: list[int] = field(default_factory=list)
    cells: list[GroundCells | None] = field(default_factory=list)
    labelled: list[np.ndarray] = field(default_factory=list)
    labelled_sweep: list[int] = field(default_factory=list)
    classes: list[np.ndarray] = field(default_factory=list)
    labelled_keyframe: list[np.ndarray] = field(default_factory=list)
    obj_points: dict[str, list[np.ndarray]] = field(default_factory=dict)
    obj_origins: dict[str, list[np.ndarray]] = field(default_factory=dict)
    num_scans: int = 0
    problems: list[Problem] = field(default_factory=list)

    def add_skipped(self, err: DataError, sample: str) -> None:
        """An unreadable scan: named as a problem, no ground cells."""
        self.problems.append(Problem.from_error(err, "skipped_sweep", sample))
        self.cells.append(None)

    def add_static(self, j: int, sweep: LidarSweep, points: np.ndarray, config: OccConfig) -> np.ndarray:
        """Add scan ``j``'s static points (``(n, 3)`` float64, global frame, metres) and its sensor position.

        Returns:
            ``(n, 3)`` float32 the same points in the scene frame.
        """
        self.num_scans += 1
        self.cells.append(ground_cells(points, sweep.global_from_ego, config.heights))
        scene_points = transform_points(self.scene_from_global, points).astype(np.float32)
        sensor = sweep.global_from_lidar[:3, 3]
        self.static.append(scene_points)
        self.static_scan.append(np.full(len(scene_points), len(self.origins), np.int32))
        self.origins.append(transform_points(self.scene_from_global, sensor[None])[0].astype(np.float32))
        self.origin_sweep.append(j)
        return scene_points

    def add_objects(self, points: np.ndarray, owner: np.ndarray, boxes: Boxes3D, sensor: np.ndarray) -> None:
        """Add one scan's box points to their instances' clouds, in each box's frame.

        Args:
            points: ``(n, 3)`` float64 the scan's points, global frame, metres.
            owner: ``(n,)`` int64 index in ``boxes`` of the box holding each point, -1 for none.
            boxes: the scan's global-frame boxes.
            sensor: ``(3,)`` float64 the sensor position, global frame, metres.
        """
        idx = np.flatnonzero(owner >= 0)
        if not len(idx):
            return
        order = idx[np.argsort(owner[idx], kind="stable")]
        bounds = np.flatnonzero(np.diff(owner[order])) + 1
        for group in np.split(order, bounds):
            b = int(owner[group[0]])
            inst = str(boxes.instance[b])
            local = _to_box_frame(points[group], boxes.center[b], float(boxes.yaw[b])).astype(np.float32)
            eye = _to_box_frame(sensor[None], boxes.center[b], float(boxes.yaw[b])).astype(np.float32)
            self.obj_points.setdefault(inst, []).append(local)
            self.obj_origins.setdefault(inst, []).append(np.broadcast_to(eye, local.shape))

    def add_labelled(self, j: int, kf_index: int, points: np.ndarray, classes: np.ndarray) -> None:
        """Add keyframe scan ``j``'s static points (``(l, 3)`` float32, scene frame) with their
        ``(l,)`` uint8 occupancy ids."""
        self.labelled.append(points)
        self.labelled_sweep.append(j)
        self.classes.append(classes)
        self.labelled_keyframe.append(np.full(len(points), kf_index, np.int32))

    def finish(self, scene: SceneRecord, objects: dict, keyframes: list[KeyframeBoxes], heights: SceneHeights,
               problems: list[Problem], num_scans_total: int) -> SceneAggregate:
        """Concatenate the per-scan pieces into the scene's :class:`SceneAggregate`."""
        return SceneAggregate(
            scene=scene, scene_from_global=self.scene_from_global,
            static_points=_concat(self.static, (0, 3), np.float32),
            static_scan=_concat(self.static_scan, (0,), np.int32),
            scan_origins=np.asarray(self.origins, np.float32).reshape(-1, 3),
            labelled_points=_concat(self.labelled, (0, 3), np.float32),
            labelled_classes=_concat(self.classes, (0,), np.uint8),
            labelled_keyframe=_concat(self.labelled_keyframe, (0,), np.int32),
            objects=objects, keyframes=tuple(keyframes), num_scans=self.num_scans,
            num_scans_total=num_scans_total, has_lidarseg=self.has_lidarseg, problems=tuple(problems),
            heights=heights)


def _concat(parts: list[np.ndarray], shape: tuple, dtype: type) -> np.ndarray:
    """``parts`` concatenated along the first axis as ``dtype``, or an empty ``shape`` array when none."""
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(shape, dtype)


def _scan_boxes(src: NuScenesSource, sweep: LidarSweep, kf_index: int | None, kf_boxes: list[KeyframeBoxes],
                prev_kf: KeyframeBoxes | None, config: OccConfig) -> Boxes3D:
    """The global-frame boxes of one scan: annotated at a keyframe, moved on along their velocity
    after the scene's last keyframe, interpolated (:func:`_sweep_boxes`) at the sweeps between."""
    if kf_index is not None:
        return kf_boxes[kf_index].boxes
    last = kf_boxes[-1]
    if sweep.timestamp > last.keyframe.lidar.timestamp:
        return _shifted(last.boxes, (sweep.timestamp - last.keyframe.lidar.timestamp) * 1e-6)
    nxt = next((kb for kb in kf_boxes if kb.keyframe.token == sweep.sample_token), None)
    return _sweep_boxes(src, sweep, prev_kf, nxt, config)


def _add_scan(parts: _SceneParts, src: NuScenesSource, j: int, sweep: LidarSweep, boxes: Boxes3D,
              kf_index: int | None, kf_boxes: list[KeyframeBoxes], config: OccConfig) -> None:
    """Read scan ``j`` of the scene, drop the ego cube, cut out its boxes and add the pieces to ``parts``.

    An unreadable scan is named and skipped; a keyframe scan also gives labelled points.
    """
    keyframe = kf_boxes[kf_index].keyframe if kf_index is not None else None
    try:
        raw = src.load_points(sweep, "lidar")
    except DataError as err:
        parts.add_skipped(err, keyframe.token if keyframe is not None else sweep.sample_token)
        return
    keep = _outside_ego(raw, config)
    points = transform_points(sweep.global_from_lidar, raw[keep, :3])
    owner = _box_owner(points, boxes, config)
    static = owner < 0
    scene_points = parts.add_static(j, sweep, points[static], config)
    parts.add_objects(points, owner, boxes, sweep.global_from_lidar[:3, 3])
    if keyframe is not None:
        classes = _keyframe_classes(src, keyframe, len(raw), parts.has_lidarseg, parts.problems)
        if classes is not None:
            parts.add_labelled(j, kf_index, scene_points, classes[keep][static])


def _outside_ego(raw: np.ndarray, config: OccConfig) -> np.ndarray:
    """``(N,)`` bool: the points of a ``(N, >=3)`` LiDAR-frame scan outside the ego cube
    (``ego_half_extent`` metres around the sensor)."""
    return np.any(np.abs(raw[:, :3]) > np.asarray(config.ego_half_extent), axis=1)


def _box_owner(points: np.ndarray, boxes: Boxes3D, config: OccConfig) -> np.ndarray:
    """``(N,)`` int64 index of the enlarged box holding each of ``(N, 3)`` points, -1 for none.

    Points and boxes share a frame (global here).
    """
    if not len(boxes):
        return np.full(len(points), -1, np.int64)
    center, size = enlarged_boxes(boxes, config)
    return points_in_boxes(points, center, size, boxes.yaw)


def _scene_heights(sweeps: list[LidarSweep], cells: list[GroundCells | None], config: OccConfig) -> SceneHeights:
    """The height correction of every scan: recovered from the ground in the default mode, none in
    ``faithful`` mode or when recovery is switched off."""
    times = np.array([sw.timestamp for sw in sweeps], np.int64)
    if config.mode == "default" and config.heights.recover:
        poses = np.array([sw.global_from_ego for sw in sweeps]).reshape(-1, 4, 4)
        return recover_heights(poses, times, cells, config.heights)
    return SceneHeights.identity(times)


def _apply_heights(parts: _SceneParts, kf_boxes: list[KeyframeBoxes], heights: SceneHeights) -> list[KeyframeBoxes]:
    """Move every scan's static points and sensor position by its height correction (in place) and
    return the keyframes with corrected poses and boxes.

    A global height step is a shift along the global z axis, expressed in the scene frame. The first
    scan is the first keyframe, whose correction is 0: the scene frame does not move.
    """
    up = parts.scene_from_global[:3, 2].astype(np.float32)
    for points, index in ((parts.static, parts.origin_sweep), (parts.labelled, parts.labelled_sweep)):
        for i, j in enumerate(index):
            if heights.dz[j] != 0.0:
                points[i] = points[i] + np.float32(heights.dz[j]) * up
    parts.origins = [o + np.float32(heights.dz[j]) * up for o, j in zip(parts.origins, parts.origin_sweep)]
    return [KeyframeBoxes(heights.keyframe(kb.keyframe), heights.boxes(kb.boxes, kb.keyframe.lidar.timestamp),
                          kb.category) for kb in kf_boxes]


def _categories(kf_boxes: list[KeyframeBoxes]) -> dict[str, str]:
    """Instance token -> category name, from the instance's first keyframe box."""
    categories: dict[str, str] = {}
    for kb in kf_boxes:
        for inst, cat in zip(kb.boxes.instance, kb.category):
            categories.setdefault(inst, cat)
    return categories


def _object_clouds(parts: _SceneParts, categories: dict[str, str],
                   kf_boxes: list[KeyframeBoxes]) -> dict[str, ObjectCloud]:
    """One :class:`ObjectCloud` per instance with points, in sorted instance order."""
    objects = {}
    for inst in sorted(parts.obj_points):
        cat = categories.get(inst, "")
        label = _instance_label(inst, kf_boxes)
        objects[inst] = ObjectCloud(inst, cat, label, np.concatenate(parts.obj_points[inst]),
                                    np.ascontiguousarray(np.concatenate(parts.obj_origins[inst])))
    return objects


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


def _instance_label(inst: str, kf_boxes: list[KeyframeBoxes]) -> int:
    """The occupancy id of an instance's first box in the scene (0 when it has none)."""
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
