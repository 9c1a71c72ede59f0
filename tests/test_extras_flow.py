"""Occupancy flow from box motion: rigid motion including rotation, time scaling, fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.boxes import Boxes3D
from datatools.classes import OCC_EMPTY
from datatools.geometry import yaw_to_matrix
from datatools.grid import GridSpec
from labels.flow import MOTION_FROM_NEXT, MOTION_FROM_VELOCITY, MOTION_UNKNOWN, box_motion, occupancy_flow

GRID = GridSpec((-10.0, -10.0, -2.0), (10.0, 10.0, 4.0), (0.5, 0.5, 0.5))


def _boxes(center, size, yaw, velocity=None, instance=None, label=4) -> Boxes3D:
    center = np.atleast_2d(np.asarray(center, float))
    n = len(center)
    vel = np.full((n, 2), np.nan) if velocity is None else np.atleast_2d(np.asarray(velocity, float))
    inst = np.array(instance if instance is not None else [f"inst{i}" for i in range(n)], dtype=object)
    return Boxes3D(center, np.atleast_2d(np.asarray(size, float)), np.atleast_1d(np.asarray(yaw, float)), vel,
                   np.full(n, label, np.int64), inst)


def _world(boxes: Boxes3D) -> np.ndarray:
    """A road (class 11) layer plus every voxel whose centre is inside a box (class 4)."""
    sem = np.full(GRID.shape, OCC_EMPTY, np.uint8)
    sem[:, :, 3] = 11  # z in [-0.5, 0)
    centres = GRID.voxel_centers().reshape(-1, 3)
    for b in range(len(boxes)):
        d = centres - boxes.center[b]
        r = yaw_to_matrix(boxes.yaw[b])
        local = d @ r
        inside = np.all(np.abs(local) <= boxes.size[b] / 2, axis=1)
        sem.reshape(-1)[inside] = 4
    return sem


def test_flow_is_the_rigid_box_motion_including_rotation():
    now = _boxes([2.0, 1.0, 0.8], [4.4, 2.0, 1.5], 0.3)
    nxt = _boxes([4.0, 1.5, 0.8], [4.4, 2.0, 1.5], 0.5)  # 2 m forward, 0.5 m left, turning 0.2 rad
    motion = box_motion(now, nxt, 0.5)
    assert motion.source.tolist() == [MOTION_FROM_NEXT]
    sem = _world(now)
    flow, owner = occupancy_flow(sem, GRID, now, motion)
    assert flow.dtype == np.float16 and flow.shape == (*GRID.shape, 3)
    car = sem == 4
    assert np.all(owner[car] == 0)
    idx = np.argwhere(car)
    x = GRID.index_to_center(idx)
    rel = yaw_to_matrix(0.5) @ yaw_to_matrix(0.3).T
    expected = (x - now.center[0]) @ rel.T + nxt.center[0] - x
    got = flow[car].astype(np.float64)
    np.testing.assert_allclose(got, expected, atol=4e-3)
    # the corners of a turning car move differently from its centre
    assert np.ptp(got[:, 1]) > 0.3
    # the road under the car and everything else stays still
    assert np.all(flow[~car] == 0)


def test_flow_is_scaled_to_half_a_second_and_falls_back_to_the_velocity():
    boxes = _boxes([[0.0, 0.0, 0.8], [5.0, 5.0, 0.8], [-5.0, -5.0, 0.8]], [[2.0, 1.0, 1.0]] * 3, [0.0, 0.0, 0.0],
                   velocity=[[np.nan, np.nan], [3.0, -1.0], [np.nan, np.nan]], instance=["a", "b", "c"])
    nxt = _boxes([[2.0, 0.0, 0.8]], [[2.0, 1.0, 1.0]], [0.0], instance=["a"])  # 2 m in 0.4 s
    motion = box_motion(boxes, nxt, 0.4)
    assert motion.source.tolist() == [MOTION_FROM_NEXT, MOTION_FROM_VELOCITY, MOTION_UNKNOWN]
    sem = _world(boxes)
    flow, owner = occupancy_flow(sem, GRID, boxes, motion)
    f = flow.astype(np.float64)
    np.testing.assert_allclose(f[owner == 0], [[2.5, 0.0, 0.0]] * int((owner == 0).sum()), atol=2e-3)
    np.testing.assert_allclose(f[owner == 1], [[1.5, -0.5, 0.0]] * int((owner == 1).sum()), atol=2e-3)
    assert np.all(np.isnan(f[owner == 2]))  # unknown motion is "do not supervise", not zero
    assert (owner == 2).sum() > 0


def test_voxels_just_outside_a_box_face_still_belong_to_it_but_static_classes_never_do():
    box = _boxes([0.0, 0.0, 0.75], [2.0, 2.0, 1.5], 0.0, velocity=[[2.0, 0.0]])
    sem = np.full(GRID.shape, OCC_EMPTY, np.uint8)
    near = GRID.points_to_index(np.array([[1.2, 0.1, 0.7]]))[0]  # centre 0.25 m outside the front face
    far = GRID.points_to_index(np.array([[1.7, 0.1, 0.7]]))[0]
    wall = GRID.points_to_index(np.array([[0.2, 0.2, 0.7]]))[0]
    sem[tuple(near)] = 255  # occupied, class unknown
    sem[tuple(far)] = 4
    sem[tuple(wall)] = 15  # manmade inside the box (e.g. a mislabelled voxel): not moved
    flow, _ = occupancy_flow(sem, GRID, box, box_motion(box, None, None))
    assert flow[tuple(near)].astype(float) == pytest.approx([1.0, 0.0, 0.0], abs=1e-3)
    assert np.all(flow[tuple(far)] == 0) and np.all(flow[tuple(wall)] == 0)


def test_flow_of_the_real_sequence_follows_the_annotated_boxes(realdata_dir):
    from datatools.nuscenes_source import NuScenesSource

    src = NuScenesSource(realdata_dir / "nuscenes-sequence", "v1.0-mini")
    kfs = src.keyframes(src.scenes()[0])
    kf, nx = kfs[0], kfs[1]
    now = src.annotations(kf.lidar, kf.ego_from_global).boxes
    nxt = src.annotations(nx.lidar, kf.ego_from_global).boxes
    dt = (nx.lidar.timestamp - kf.lidar.timestamp) / 1e6
    motion = box_motion(now, nxt, dt)
    grid = GridSpec()
    sem = np.full(grid.shape, OCC_EMPTY, np.uint8)
    inside = grid.contains(now.center)
    idx = grid.points_to_index(now.center[inside])
    sem[idx[:, 0], idx[:, 1], idx[:, 2]] = 4  # one voxel at each box centre
    flow, owner = occupancy_flow(sem, grid, now, motion)
    where = {t: i for i, t in enumerate(nxt.instance)}
    checked = 0
    for b in np.flatnonzero(inside):
        if now.instance[b] not in where or owner[tuple(grid.points_to_index(now.center[b:b + 1])[0])] != b:
            continue
        v = grid.points_to_index(now.center[b:b + 1])[0]
        x = grid.index_to_center(v[None])[0]
        j = where[now.instance[b]]
        dyaw = nxt.yaw[j] - now.yaw[b]
        expected = (yaw_to_matrix(dyaw * 0.5 / dt) @ (x - now.center[b]) + now.center[b]
                    + (nxt.center[j] - now.center[b]) * 0.5 / dt - x)
        np.testing.assert_allclose(flow[tuple(v)].astype(float), expected, atol=5e-3)
        checked += 1
    assert checked > 20
    speeds = np.linalg.norm(flow.astype(np.float32).reshape(-1, 3), axis=1)
    assert np.nanmax(speeds) > 2.0  # the sequence has cars moving at > 4 m/s
