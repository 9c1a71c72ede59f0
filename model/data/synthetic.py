"""A consistent synthetic training batch (tests, benchmarks, the overfitting check).

Each sample is a simple world seen from an ego car driving along +x: a flat ground at z = 0 (road
``|y| < 7`` m, sidewalk to 10 m, terrain beyond), two building blocks, and a few cars and
pedestrians with constant velocities. Everything is derived from that one world so the fields
agree: occupancy (below-ground voxels are 0 ignore, free space 17), a camera mask (the 80 m square
around the ego), box flow, future occupancy resampled into the current ego frame (as the label store writes it) with its pose, boxes and agent
futures, some of the lane dividers and road boundaries and a pedestrian crossing (closed polygon), ego future
and history (LiDAR-origin waypoints, as the label store writes them), the driving command, six cameras in the nuScenes layout, and camera
depth points (centres of occupied voxels projected by the batch's own ``img_from_ego``, with their
classes). Images are fixed noise (the model can only learn the scene through its parameters, which
is what overfitting needs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from datatools.boxes import points_in_boxes
from datatools.classes import DETECTION_CLASSES, OCC_EMPTY, OCC_NOISE
from datatools.grid import GridSpec
from model.config import GaussianADConfig
from model.data.batch import Batch, Supervision

__all__ = ["make_synthetic_batch", "synthetic_cameras"]

_CAM_YAWS_DEG = (0.0, -55.0, -110.0, 180.0, 110.0, 55.0)   # CAMERA_CHANNELS order
_EGO_FROM_LIDAR = np.array([[1.0, 0.0, 0.0, 0.94], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.84], [0.0, 0.0, 0.0, 1.0]])
"""LiDAR 0.94 m ahead of and 1.84 m above the ego origin (nuScenes' LIDAR_TOP, rounded)."""
_DEPTH_POINTS = 2048
"""Camera depth points per synthetic sample at most (an even subsample of all that project)."""
_BUILDINGS = ((np.array([10.0, 17.0, 0.0]), np.array([20.0, 6.0, 6.0])),
              (np.array([-15.0, -18.0, 0.0]), np.array([16.0, 8.0, 6.0])))


def synthetic_cameras(num_cameras: int, image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Six nuScenes-like cameras: ``(intrinsics (C,3,3), ego_from_cam (C,4,4), img_from_ego (C,4,4))``.

    Camera axes: x right, y down, z forward; 70° horizontal field of view; mounted 1.6 m up.
    """
    h, w = image_hw
    f = 0.5 * w / math.tan(math.radians(35.0))
    k = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    ks, ego_from_cam, img_from_ego = [], [], []
    for yaw_deg in _CAM_YAWS_DEG[:num_cameras]:
        yaw = math.radians(yaw_deg)
        forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        t = np.eye(4)
        t[:3, :3] = np.stack([right, down, forward], axis=1)
        t[:3, 3] = np.array([1.0, 0.0, 1.6]) + 0.5 * forward
        cam_from_ego = np.linalg.inv(t)
        k4 = np.eye(4)
        k4[:3, :3] = k
        ks.append(k)
        ego_from_cam.append(t)
        img_from_ego.append(k4 @ cam_from_ego)
    return np.stack(ks), np.stack(ego_from_cam), np.stack(img_from_ego)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = [x, y]
    return t


def _label_points(p: np.ndarray, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray,
                  classes: np.ndarray, voxel_z: float) -> np.ndarray:
    """Occupancy ids of voxel centres ``p`` ``(P, 3)`` (world = current ego frame, voxels ``voxel_z``
    m tall) for objects at given poses: the ground is the layer whose voxels hold z = 0."""
    lab = np.full(len(p), OCC_EMPTY, np.int64)
    ay = np.abs(p[:, 1])
    half = voxel_z / 2
    ground = (p[:, 2] >= -half) & (p[:, 2] < half)
    lab[ground] = np.where(ay[ground] < 7.0, 11, np.where(ay[ground] < 10.0, 13, 14))
    lab[p[:, 2] < -half] = 0
    for c, s in _BUILDINGS:
        inside = np.all(np.abs(p[:, :2] - c[:2]) <= s[:2] / 2, axis=1) & (p[:, 2] >= 0) & (p[:, 2] < s[2])
        lab[inside] = 15
    if len(centers):
        idx = points_in_boxes(p, centers, sizes, yaws)
        hit = idx >= 0
        lab[hit] = classes[idx[hit]]
    return lab


_MAX_OBJECTS = 6
_MAX_MAP_ELEMENTS = 6


@dataclass(frozen=True)
class _Objects:
    """The sample's cars and pedestrians in the current ego frame (``N`` objects, float64 metres).

    Attributes:
        center, size: ``(N, 3)`` box centre (on the ground plus half the height) and ``(l, w, h)``.
        yaw: ``(N,)`` radians; velocity: ``(N, 2)`` m/s, constant.
        occ_class: ``(N,)`` occupancy ids; det_label: ``(N,)`` indices into ``DETECTION_CLASSES``.
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    occ_class: np.ndarray
    det_label: np.ndarray

    def moved(self, seconds: float) -> np.ndarray:
        """``(N, 3)`` centres after ``seconds`` at their velocities."""
        center = self.center.copy()
        center[:, :2] += self.velocity * seconds
        return center


@dataclass(frozen=True)
class _Sample:
    """One sample's arrays, named and shaped as the :class:`Batch` fields without the batch axis
    (float64 / int64 / bool; the masks are derived from the labels when the batch is stacked)."""

    images: np.ndarray
    prev_ego_from_ego: np.ndarray
    occ_semantics: np.ndarray
    mask_camera: np.ndarray
    flow: np.ndarray
    future_semantics: np.ndarray
    future_ego_from_ego: np.ndarray
    gt_boxes: np.ndarray
    gt_velocity: np.ndarray
    gt_labels: np.ndarray
    gt_future: np.ndarray
    map_polylines: np.ndarray
    map_labels: np.ndarray
    ego_future: np.ndarray
    ego_history: np.ndarray
    ego_velocity: np.ndarray
    command: int


def make_synthetic_batch(cfg: GaussianADConfig, batch_size: int = 1, seed: int = 0,
                         label_grid: GridSpec | None = None) -> Batch:
    """A random but self-consistent :class:`~model.data.batch.Batch` (see the module docstring).

    Args:
        cfg: sizes (image size, cameras, label grid, future steps, map points) come from it.
        batch_size: samples.
        seed: sample ``i`` uses ``seed * 1000 + i``.
        label_grid: overrides ``cfg.model.label_grid``.
    """
    m = cfg.model
    grid = label_grid or m.label_grid
    steps = m.heads.future_steps
    samples = [_sample(np.random.default_rng(seed * 1000 + i), cfg, grid) for i in range(batch_size)]
    ks, ego_from_cam, img_from_ego = synthetic_cameras(m.num_cameras, tuple(m.image_size))

    def stack(name: str, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(np.stack([getattr(s, name) for s in samples]), dtype=dtype)

    def tile(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.repeat(a[None], batch_size, axis=0), dtype=torch.float32)

    b, f32, i64 = batch_size, torch.float32, torch.int64
    labels, map_labels = stack("gt_labels", i64), stack("map_labels", i64)
    depth = [_depth_points(s.occ_semantics, grid, img_from_ego, tuple(m.image_size)) for s in samples]
    pmax = max([1, *(len(d[1]) for d in depth)])
    depth_points = torch.zeros(b, pmax, 3)
    depth_camera = torch.full((b, pmax), -1, dtype=i64)
    depth_semantics = torch.zeros(b, pmax, dtype=i64)
    for i, (uvd, cam, sem) in enumerate(depth):
        depth_points[i, :len(cam)] = torch.as_tensor(uvd, dtype=f32)
        depth_camera[i, :len(cam)] = torch.as_tensor(cam)
        depth_semantics[i, :len(cam)] = torch.as_tensor(sem)
    return Batch(
        images=stack("images", f32), img_from_ego=tile(img_from_ego), intrinsics=tile(ks),
        ego_from_cam=tile(ego_from_cam), ego_from_lidar=tile(_EGO_FROM_LIDAR),
        prev_ego_from_ego=stack("prev_ego_from_ego", f32), is_first=torch.ones(b, dtype=torch.bool),
        occ_semantics=stack("occ_semantics", i64), mask_camera=stack("mask_camera", torch.bool),
        flow=stack("flow", f32), future_semantics=stack("future_semantics", i64),
        future_valid=torch.ones(b, steps, dtype=torch.bool), future_ego_from_ego=stack("future_ego_from_ego", f32),
        gt_boxes=stack("gt_boxes", f32), gt_velocity=stack("gt_velocity", f32), gt_labels=labels,
        gt_box_mask=labels >= 0, gt_future=stack("gt_future", f32),
        gt_future_mask=(labels >= 0)[:, :, None].expand(-1, -1, steps).clone(),
        map_polylines=stack("map_polylines", f32), map_labels=map_labels, map_mask=map_labels >= 0,
        ego_future=stack("ego_future", f32), ego_future_mask=torch.ones(b, steps, dtype=torch.bool),
        ego_history=stack("ego_history", f32), ego_history_mask=torch.ones(b, 4, dtype=torch.bool),
        ego_velocity=stack("ego_velocity", f32), command=torch.as_tensor([s.command for s in samples], dtype=i64),
        depth_points=depth_points, depth_camera=depth_camera, depth_semantics=depth_semantics,
        supervision=Supervision.all_true(b),
        tokens=[f"synthetic{seed:04d}{i:03d}" for i in range(b)], prev_tokens=[""] * b,
        scenes=[f"synthetic-scene-{seed:04d}-{i:03d}" for i in range(b)],
    )


def _depth_points(semantics: np.ndarray, grid: GridSpec, img_from_ego: np.ndarray,
                  image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera depth points of one sample: the centres of its occupied voxels (classes 1..16)
    projected into every camera by ``img_from_ego`` ``(C, 4, 4)``, kept at depth >= 1 m inside the
    ``image_hw`` image; at most :data:`_DEPTH_POINTS`, an even subsample, sorted by camera.

    Returns:
        ``uvd`` ``(P, 3)`` float64 ``[u px, v px, depth m]``, ``camera`` ``(P,)`` int64 and
        ``semantics`` ``(P,)`` int64 occupancy ids.
    """
    flat = semantics.reshape(-1)
    occupied = np.flatnonzero((flat != OCC_EMPTY) & (flat != OCC_NOISE))
    centres = grid.voxel_centers().reshape(-1, 3)[occupied]
    h, w = image_hw
    uvd, cams, sems = [], [], []
    for k, proj in enumerate(img_from_ego):
        p = centres @ proj[:3, :3].T + proj[:3, 3]
        d = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = p[:, 0] / d, p[:, 1] / d
        keep = (d >= 1.0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        uvd.append(np.column_stack([u[keep], v[keep], d[keep]]))
        cams.append(np.full(int(keep.sum()), k, np.int64))
        sems.append(flat[occupied[keep]].astype(np.int64))
    uvd_all, cam_all, sem_all = np.concatenate(uvd), np.concatenate(cams), np.concatenate(sems)
    take = np.unique(np.linspace(0, len(cam_all) - 1, min(len(cam_all), _DEPTH_POINTS)).astype(np.int64))
    return uvd_all[take], cam_all[take], sem_all[take]


def _sample(rng: np.random.Generator, cfg: GaussianADConfig, grid: GridSpec) -> _Sample:
    """One sample of the world (the draws from ``rng`` in a fixed order: ego, objects, map, images)."""
    m = cfg.model
    steps = m.heads.future_steps
    centres = grid.voxel_centers().reshape(-1, 3)
    voxel_z = float(grid.voxel_size[2])
    v_ego = float(rng.uniform(3.0, 7.0))
    omega = float(rng.uniform(-0.12, 0.12))
    obj = _objects(rng)
    n = len(obj.yaw)
    flow = np.zeros((len(centres), 3))
    idx = points_in_boxes(centres, obj.center, obj.size, obj.yaw)
    flow[idx >= 0, :2] = obj.velocity[idx[idx >= 0]]
    poses, ego_future = _ego_future(v_ego, omega, steps)
    # Future labels in the current ego frame, as the label store writes them.
    future = [_label_points(centres, obj.moved(0.5 * k), obj.size, obj.yaw, obj.occ_class, voxel_z)
              for k in range(1, steps + 1)]
    lateral = ego_future[-1][1]
    boxes = np.zeros((_MAX_OBJECTS, 7))
    boxes[:n] = np.concatenate([obj.center, obj.size, obj.yaw[:, None]], axis=1)
    velocity = np.zeros((_MAX_OBJECTS, 2))
    velocity[:n] = obj.velocity
    labels = np.full(_MAX_OBJECTS, -1)
    labels[:n] = obj.det_label
    agent_future = np.zeros((_MAX_OBJECTS, steps, 2))
    agent_future[:n] = obj.center[:, None, :2] + obj.velocity[:, None] * 0.5 * np.arange(1, steps + 1)[None, :, None]
    polylines, map_labels = _map_elements(rng, m.heads.map_points)
    images = rng.normal(0.0, 1.0, (m.num_cameras, 3, *m.image_size))
    prev = np.eye(4)
    prev[0, 3] = v_ego * 0.5            # a current-frame point is this much further ahead of the previous ego
    cam_mask = (np.abs(centres[:, 0]) < 40.0) & (np.abs(centres[:, 1]) < 40.0)
    return _Sample(
        images=images, prev_ego_from_ego=prev,
        occ_semantics=_label_points(centres, obj.center, obj.size, obj.yaw, obj.occ_class, voxel_z).reshape(grid.shape),
        mask_camera=cam_mask.reshape(grid.shape), flow=flow.reshape(*grid.shape, 3),
        future_semantics=np.stack(future).reshape(steps, *grid.shape), future_ego_from_ego=np.stack(poses),
        gt_boxes=boxes, gt_velocity=velocity, gt_labels=labels, gt_future=agent_future,
        map_polylines=polylines, map_labels=map_labels, ego_future=np.array(ego_future),
        # oldest first, the last 0.5 s ago (the label store's order)
        ego_history=np.array([[_EGO_FROM_LIDAR[0, 3] - v_ego * 0.5 * k, _EGO_FROM_LIDAR[1, 3], 0.0]
                              for k in range(4, 0, -1)]),
        ego_velocity=np.array([v_ego, 0.0]), command=1 if lateral > 2.0 else (0 if lateral < -2.0 else 2))


def _objects(rng: np.random.Generator) -> _Objects:
    """Two to six cars (on the road, along it) and pedestrians, at least 6 m from the ego and each other."""
    car, ped = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("pedestrian")
    n_obj = int(rng.integers(2, _MAX_OBJECTS + 1))
    kinds = rng.random(n_obj) < 0.6
    centers, sizes, yaws, vels, classes, det_labels = [], [], [], [], [], []
    for is_car in kinds:
        for _ in range(50):
            xy = rng.uniform([-30, -6], [30, 6]) if is_car else rng.uniform([-25, -10], [25, 10])
            if np.abs(xy).max() > 6 and all(np.linalg.norm(xy - c[:2]) > 6 for c in centers):
                break
        size = np.array([4.5, 1.9, 1.6]) if is_car else np.array([0.7, 0.7, 1.8])
        yaw = float(rng.choice([0.0, math.pi])) + float(rng.normal(0, 0.1)) if is_car else float(rng.uniform(-3, 3))
        speed = float(rng.uniform(0, 8)) if is_car else float(rng.uniform(0, 1.5))
        centers.append(np.array([xy[0], xy[1], size[2] / 2]))
        sizes.append(size)
        yaws.append(yaw)
        vels.append(speed * np.array([math.cos(yaw), math.sin(yaw)]))
        classes.append(4 if is_car else 7)
        det_labels.append(car if is_car else ped)
    return _Objects(np.array(centers), np.array(sizes), np.array(yaws), np.array(vels), np.array(classes),
                    np.array(det_labels))


def _ego_future(v_ego: float, omega: float, steps: int) -> tuple[list[np.ndarray], list[list[float]]]:
    """The ego driving at ``v_ego`` m/s and turning at ``omega`` rad/s for ``steps`` keyframes of
    0.5 s: per step ``ego_t <- ego_t+k`` ``(4, 4)`` and the LiDAR-origin waypoint ``[x, y, yaw]``."""
    poses, waypoints = [], []
    x = y = yaw = 0.0
    for _ in range(steps):
        yaw_mid = yaw + 0.25 * omega
        x, y = x + v_ego * 0.5 * math.cos(yaw_mid), y + v_ego * 0.5 * math.sin(yaw_mid)
        yaw = yaw + 0.5 * omega
        pose = _pose(x, y, yaw)
        lidar = pose @ _EGO_FROM_LIDAR[:, 3]                        # waypoints track the LiDAR origin
        poses.append(pose)
        waypoints.append([lidar[0], lidar[1], yaw])
    return poses, waypoints


def _map_elements(rng: np.random.Generator, npts: int) -> tuple[np.ndarray, np.ndarray]:
    """A varying subset of the centre divider, lane dividers and road boundaries along x, and one
    pedestrian crossing (a closed polygon): ``(M, npts, 2)`` points and ``(M,)`` labels (-1: none)."""
    polys = np.zeros((_MAX_MAP_ELEMENTS, npts, 2))
    labels = np.full(_MAX_MAP_ELEMENTS, -1)
    xs = np.linspace(-30.0, 30.0, npts)
    n_lines = int(rng.integers(3, 6))
    for j, (yy, lab) in enumerate(((0.0, 0), (7.0, 2), (-7.0, 2), (3.5, 0), (-3.5, 0))[:n_lines]):
        polys[j] = np.stack([xs, np.full(npts, yy)], axis=1)
        labels[j] = lab
    x0 = float(rng.uniform(-20.0, 16.0))
    perimeter = np.array([[x0, -7], [x0 + 4, -7], [x0 + 4, 7], [x0, 7], [x0, -7]], dtype=np.float64)
    seg = np.linspace(0, 4, npts)
    a = np.floor(np.minimum(seg, 3.999)).astype(int)
    polys[5] = perimeter[a] + (seg - a)[:, None] * (perimeter[a + 1] - perimeter[a])
    labels[5] = 1
    return polys, labels
