"""Ego waypoints, history, velocity / acceleration, the driving command, and agent futures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _extras_world import EGO_FROM_LIDAR, arc_path, keyframes_on_path

from datatools.geometry import transform_points
from labels.agents import agent_labels
from labels.trajectory import (
    COMMAND_LEFT,
    COMMAND_RIGHT,
    COMMAND_STRAIGHT,
    driving_command,
    ego_motion_from_can_bus,
    ego_motion_from_poses,
    ego_trajectory,
)


def _trajectory(kfs, index, can_bus_dir=None):
    times = np.array([k.lidar.timestamp for k in kfs])
    poses = np.array([k.global_from_ego for k in kfs])
    return ego_trajectory(kfs, index, times, poses, can_bus_dir)


def test_straight_drive_waypoints_history_velocity_and_command():
    kfs = keyframes_on_path(*arc_path(12, speed=8.0, radius=None))
    tr = _trajectory(kfs, 4)
    lx = EGO_FROM_LIDAR[0, 3]
    np.testing.assert_allclose(tr.future[:, 0], lx + 4.0 * np.arange(1, 7), atol=1e-9)
    np.testing.assert_allclose(tr.future[:, 1:], 0.0, atol=1e-9)
    np.testing.assert_allclose(tr.history[:, 0], lx - 4.0 * np.arange(4, 0, -1), atol=1e-9)  # oldest first
    assert tr.future_valid.tolist() == [1] * 6 and tr.history_valid.tolist() == [1] * 4
    np.testing.assert_allclose(tr.motion.velocity, [8.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(tr.motion.acceleration, 0.0, atol=1e-6)
    assert tr.command == COMMAND_STRAIGHT
    first = _trajectory(kfs, 0)
    assert first.history_valid.tolist() == [0, 0, 0, 0] and not first.history.any()
    arrays = first.arrays()
    assert arrays["ego_future"].dtype == np.float32 and arrays["command"].dtype == np.int64
    assert arrays["command"].shape == ()


@pytest.mark.parametrize("radius, command", [(20.0, COMMAND_LEFT), (-20.0, COMMAND_RIGHT), (400.0, COMMAND_STRAIGHT)])
def test_turns_give_the_command_and_waypoints_track_the_lidar(radius, command):
    kfs = keyframes_on_path(*arc_path(10, speed=7.0, radius=radius))
    tr = _trajectory(kfs, 1)
    assert tr.command == command
    for k in range(6):
        g_lidar = kfs[1 + k + 1].global_from_ego @ EGO_FROM_LIDAR
        expected = transform_points(kfs[1].ego_from_global, g_lidar[None, :3, 3])[0]
        np.testing.assert_allclose(tr.future[k, :2], expected[:2], atol=1e-9)
        dyaw = 7.0 * 0.5 * (k + 1) / radius
        assert tr.future[k, 2] == pytest.approx(dyaw, abs=1e-9)
    # centripetal acceleration v^2 / R towards the inside of the turn, speed along x
    assert tr.motion.velocity[0] == pytest.approx(7.0, rel=0.02)
    assert tr.motion.acceleration[1] == pytest.approx(49.0 / radius, rel=0.05)


def test_command_threshold_and_last_valid_waypoint():
    fut = np.zeros((6, 3))
    valid = np.ones(6, np.uint8)
    fut[5, 1] = 1.99
    assert driving_command(fut, valid) == COMMAND_STRAIGHT
    fut[5, 1] = 2.0
    assert driving_command(fut, valid) == COMMAND_LEFT
    fut[5, 1] = -2.0
    assert driving_command(fut, valid) == COMMAND_RIGHT
    # 3 s endpoint invalid: the last valid one decides
    fut[:, 1] = [0.5, 1.0, 2.5, 0.0, 0.0, 0.0]
    assert driving_command(fut, np.array([1, 1, 1, 0, 0, 0])) == COMMAND_LEFT
    assert driving_command(fut, np.zeros(6)) == COMMAND_STRAIGHT
    # measured from the LiDAR's own lateral position
    fut[:, 1] = 2.5
    assert driving_command(fut, valid, lidar_y_now=1.0) == COMMAND_STRAIGHT


def test_end_of_scene_waypoints_are_invalid():
    kfs = keyframes_on_path(*arc_path(6, speed=7.0, radius=15.0))
    tr = _trajectory(kfs, 3)
    assert tr.future_valid.tolist() == [1, 1, 0, 0, 0, 0]
    assert not tr.future[2:].any()
    assert tr.command == driving_command(tr.future, tr.future_valid, EGO_FROM_LIDAR[1, 3])
    last = _trajectory(kfs, 5)
    assert not last.future_valid.any() and last.command == COMMAND_STRAIGHT


def test_velocity_from_poses_needs_enough_poses():
    one = ego_motion_from_poses(np.array([0]), np.eye(4)[None], 0, np.eye(4))
    assert one.source == "none" and np.isnan(one.velocity).all()
    p = np.tile(np.eye(4), (2, 1, 1))
    p[1, 0, 3] = 1.0
    two = ego_motion_from_poses(np.array([0, 500_000]), p, 0, np.eye(4))
    np.testing.assert_allclose(two.velocity, [2.0, 0, 0])
    assert np.isnan(two.acceleration).all()
    # accelerating at 2 m/s^2 from 3 m/s, 20 Hz poses
    t = np.arange(-20, 21) * 50_000
    s = t / 1e6
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, 0, 3] = 3.0 * s + s ** 2
    m = ego_motion_from_poses(t, poses, 0, np.eye(4))
    np.testing.assert_allclose(m.velocity, [3.0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(m.acceleration, [2.0, 0, 0], atol=1e-9)


def test_can_bus_is_used_when_the_dataroot_has_it(tmp_path):
    kfs = keyframes_on_path(*arc_path(8, speed=7.0, radius=None))
    t0 = kfs[2].lidar.timestamp
    msgs = [{"utime": t0 + dt, "vel": [6.5 + dt * 1e-6, 0.1, 0.0], "accel": [0.3, -0.2, 9.8],
             "pos": [0, 0, 0], "orientation": [1, 0, 0, 0], "rotation_rate": [0, 0, 0]} for dt in (-40_000, -20_000, 10_000)]
    (tmp_path / "scene-test_pose.json").write_text(json.dumps(msgs))
    tr = _trajectory(kfs, 2, tmp_path)
    assert tr.motion.source == "can_bus"
    np.testing.assert_allclose(tr.motion.velocity, [6.51, 0.1, 0.0])
    np.testing.assert_allclose(tr.motion.acceleration, [0.3, -0.2, 9.8])
    # a keyframe far from every message falls back to the poses
    far = _trajectory(kfs, 6, tmp_path)
    assert far.motion.source == "poses" and far.motion.velocity[0] == pytest.approx(7.0)
    assert ego_motion_from_can_bus(tmp_path, "scene-none", t0) is None


def test_real_sequence_trajectory_and_agent_futures(realdata_dir):
    from datatools.nuscenes_source import NuScenesSource

    src = NuScenesSource(realdata_dir / "nuscenes-sequence", "v1.0-mini")
    scene = src.scenes()[0]
    kfs = src.keyframes(scene)
    scans = src.sweeps(scene)
    tr = ego_trajectory(kfs, 2, np.array([s.timestamp for s in scans]), np.array([s.global_from_ego for s in scans]))
    assert tr.future_valid.tolist() == [1] * 6 and tr.history_valid.tolist() == [0, 0, 1, 1]
    step = np.linalg.norm(kfs[3].global_from_ego[:2, 3] - kfs[2].global_from_ego[:2, 3])
    dt = (kfs[3].lidar.timestamp - kfs[2].lidar.timestamp) / 1e6
    assert np.linalg.norm(tr.motion.velocity[:2]) == pytest.approx(step / dt, rel=0.1)
    assert tr.future[0, 0] == pytest.approx(kfs[2].ego_from_lidar[0, 3] + step, abs=0.3)

    anns = [src.annotations(k.lidar, "global") for k in kfs]
    ag = agent_labels(anns, 2, kfs[2].ego_from_global)
    now = src.annotations(kfs[2].lidar, "ego")
    assert len(ag) == len(now) > 10
    np.testing.assert_allclose(ag.boxes[:, :3], now.boxes.center, atol=1e-4)
    np.testing.assert_allclose(ag.boxes[:, 3:6], now.boxes.size, atol=1e-4)
    for k in range(1, 7):
        later = src.annotations(kfs[2 + k].lidar, kfs[2].ego_from_global)
        where = {t: i for i, t in enumerate(later.boxes.instance)}
        for i, tok in enumerate(ag.instance):
            if tok in where:
                assert ag.future_valid[i, k - 1] == 1
                np.testing.assert_allclose(ag.future[i, k - 1], later.boxes.center[where[tok], :2], atol=1e-4)
            else:
                assert ag.future_valid[i, k - 1] == 0 and not ag.future[i, k - 1].any()
    assert ag.future_valid.sum() > 4 * len(ag)  # most instances are tracked through the sequence
    assert ag.instance.dtype.kind == "U" and ag.det_label.dtype == np.int64 and ag.occ_label.dtype == np.uint8
    end = agent_labels(anns, len(kfs) - 1, kfs[-1].ego_from_global)
    assert not end.future_valid.any()
