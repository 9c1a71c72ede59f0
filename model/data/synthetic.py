"""A consistent synthetic training batch (tests, benchmarks, the overfitting check).

Each sample is a simple world seen from an ego car driving along +x: a flat ground at z = 0 (road
``|y| < 7`` m, sidewalk to 10 m, terrain beyond), two building blocks, and a few cars and
pedestrians with constant velocities. Everything is derived from that one world so the fields
agree: occupancy (below-ground voxels are 0 ignore, free space 17), a camera mask (the 80 m square
around the ego), box flow, future occupancy resampled into the current ego frame (as the label store writes it) with its pose, boxes and agent
futures, some of the lane dividers and road boundaries and a pedestrian crossing (closed polygon), ego future
and history (LiDAR-origin waypoints, as the label store writes them), the driving command, six cameras in the nuScenes layout. Images are fixed noise (the
model can only learn the scene through its parameters, which is what overfitting needs).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from datatools.boxes import points_in_boxes
from datatools.classes import DETECTION_CLASSES, OCC_EMPTY
from datatools.grid import GridSpec
from model.config import GaussianADConfig
from model.data.batch import Batch, Supervision

__all__ = ["make_synthetic_batch", "synthetic_cameras"]

_CAM_YAWS_DEG = (0.0, -55.0, -110.0, 180.0, 110.0, 55.0)   # CAMERA_CHANNELS order
_EGO_FROM_LIDAR = np.array([[1.0, 0.0, 0.0, 0.94], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.84], [0.0, 0.0, 0.0, 1.0]])
"""LiDAR 0.94 m ahead of and 1.84 m above the ego origin (nuScenes' LIDAR_TOP, rounded)."""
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
    npts = m.heads.map_points
    h, w = m.image_size
    centres = grid.voxel_centers().reshape(-1, 3)
    voxel_z = float(grid.voxel_size[2])
    cam_mask = (np.abs(centres[:, 0]) < 40.0) & (np.abs(centres[:, 1]) < 40.0)
    ks, ego_from_cam, img_from_ego = synthetic_cameras(m.num_cameras, (h, w))
    car, ped = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("pedestrian")
    out: dict[str, list] = {k: [] for k in (
        "images", "occ", "mask", "flow", "fut", "fut_pose", "boxes", "vel", "labels", "bmask", "bfut", "bfmask",
        "polys", "plabels", "pmask", "ego_future", "ego_history", "ego_velocity", "command", "prev")}
    nmax, mmax = 6, 6
    for i in range(batch_size):
        rng = np.random.default_rng(seed * 1000 + i)
        v_ego = float(rng.uniform(3.0, 7.0))
        omega = float(rng.uniform(-0.12, 0.12))
        n_obj = int(rng.integers(2, nmax + 1))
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
        c_arr, s_arr, y_arr = np.array(centers), np.array(sizes), np.array(yaws)
        v_arr, cls_arr = np.array(vels), np.array(classes)
        occ = _label_points(centres, c_arr, s_arr, y_arr, cls_arr, voxel_z)
        flow = np.zeros((len(centres), 3))
        idx = points_in_boxes(centres, c_arr, s_arr, y_arr)
        flow[idx >= 0, :2] = v_arr[idx[idx >= 0]]
        fut_occ, fut_pose, ego_future = [], [], []
        x = y = yaw_e = 0.0
        for k in range(1, steps + 1):
            yaw_mid = yaw_e + 0.25 * omega
            x, y = x + v_ego * 0.5 * math.cos(yaw_mid), y + v_ego * 0.5 * math.sin(yaw_mid)
            yaw_e = yaw_e + 0.5 * omega
            pose = _pose(x, y, yaw_e)                                   # ego_t <- ego_t+k
            c_k = c_arr.copy()
            c_k[:, :2] += v_arr * 0.5 * k
            # Future labels in the current ego frame, as the label store writes them.
            fut_occ.append(_label_points(centres, c_k, s_arr, y_arr, cls_arr, voxel_z))
            fut_pose.append(pose)
            lidar = pose @ _EGO_FROM_LIDAR[:, 3]                        # waypoints track the LiDAR origin
            ego_future.append([lidar[0], lidar[1], yaw_e])
        lateral = ego_future[-1][1]
        command = 1 if lateral > 2.0 else (0 if lateral < -2.0 else 2)
        # oldest first, the last 0.5 s ago (the label store's order)
        history = [[_EGO_FROM_LIDAR[0, 3] - v_ego * 0.5 * k, _EGO_FROM_LIDAR[1, 3], 0.0] for k in range(4, 0, -1)]
        boxes = np.zeros((nmax, 7))
        boxes[:n_obj] = np.concatenate([c_arr, s_arr, y_arr[:, None]], axis=1)
        vel = np.zeros((nmax, 2))
        vel[:n_obj] = v_arr
        labels = np.full(nmax, -1)
        labels[:n_obj] = det_labels
        bfut = np.zeros((nmax, steps, 2))
        bfut[:n_obj] = c_arr[:, None, :2] + v_arr[:, None] * 0.5 * np.arange(1, steps + 1)[None, :, None]
        polys = np.zeros((mmax, npts, 2))
        plabels = np.full(mmax, -1)
        xs = np.linspace(-30.0, 30.0, npts)
        n_lines = int(rng.integers(3, 6))      # centre divider, lane dividers, boundaries: a varying subset
        for j, (yy, lab) in enumerate(((0.0, 0), (7.0, 2), (-7.0, 2), (3.5, 0), (-3.5, 0))[:n_lines]):
            polys[j] = np.stack([xs, np.full(npts, yy)], axis=1)
            plabels[j] = lab
        x0 = float(rng.uniform(-20.0, 16.0))
        perimeter = np.array([[x0, -7], [x0 + 4, -7], [x0 + 4, 7], [x0, 7], [x0, -7]], dtype=np.float64)
        seg = np.linspace(0, 4, npts)
        a = np.floor(np.minimum(seg, 3.999)).astype(int)
        polys[5] = perimeter[a] + (seg - a)[:, None] * (perimeter[a + 1] - perimeter[a])
        plabels[5] = 1
        img = rng.normal(0.0, 1.0, (m.num_cameras, 3, h, w))
        prev = np.eye(4)
        prev[0, 3] = v_ego * 0.5            # a current-frame point is this much further ahead of the previous ego
        out["images"].append(img)
        out["occ"].append(occ.reshape(grid.shape))
        out["mask"].append(cam_mask.reshape(grid.shape))
        out["flow"].append(flow.reshape(*grid.shape, 3))
        out["fut"].append(np.stack(fut_occ).reshape(steps, *grid.shape))
        out["fut_pose"].append(np.stack(fut_pose))
        out["boxes"].append(boxes)
        out["vel"].append(vel)
        out["labels"].append(labels)
        out["bmask"].append(labels >= 0)
        out["bfut"].append(bfut)
        out["bfmask"].append(np.repeat((labels >= 0)[:, None], steps, axis=1))
        out["polys"].append(polys)
        out["plabels"].append(plabels)
        out["pmask"].append(plabels >= 0)
        out["ego_future"].append(np.array(ego_future))
        out["ego_history"].append(np.array(history))
        out["ego_velocity"].append(np.array([v_ego, 0.0]))
        out["command"].append(command)
        out["prev"].append(prev)

    def f32(name: str) -> torch.Tensor:
        return torch.as_tensor(np.stack(out[name]), dtype=torch.float32)

    def i64(name: str) -> torch.Tensor:
        return torch.as_tensor(np.stack(out[name]), dtype=torch.int64)

    def bl(name: str) -> torch.Tensor:
        return torch.as_tensor(np.stack(out[name]), dtype=torch.bool)

    b = batch_size

    def tile(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.repeat(a[None], b, axis=0), dtype=torch.float32)

    return Batch(
        images=f32("images"), img_from_ego=tile(img_from_ego), intrinsics=tile(ks), ego_from_cam=tile(ego_from_cam),
        ego_from_lidar=tile(_EGO_FROM_LIDAR),
        prev_ego_from_ego=f32("prev"), is_first=torch.ones(b, dtype=torch.bool),
        occ_semantics=i64("occ"), mask_camera=bl("mask"), flow=f32("flow"),
        future_semantics=i64("fut"), future_valid=torch.ones(b, steps, dtype=torch.bool),
        future_ego_from_ego=f32("fut_pose"),
        gt_boxes=f32("boxes"), gt_velocity=f32("vel"), gt_labels=i64("labels"), gt_box_mask=bl("bmask"),
        gt_future=f32("bfut"), gt_future_mask=bl("bfmask"),
        map_polylines=f32("polys"), map_labels=i64("plabels"), map_mask=bl("pmask"),
        ego_future=f32("ego_future"), ego_future_mask=torch.ones(b, steps, dtype=torch.bool),
        ego_history=f32("ego_history"), ego_history_mask=torch.ones(b, 4, dtype=torch.bool),
        ego_velocity=f32("ego_velocity"), command=torch.as_tensor(out["command"], dtype=torch.int64),
        supervision=Supervision.all_true(b),
        tokens=[f"synthetic{seed:04d}{i:03d}" for i in range(b)], prev_tokens=[""] * b,
        scenes=[f"synthetic-scene-{seed:04d}-{i:03d}" for i in range(b)],
    )
