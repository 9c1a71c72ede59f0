"""Future-scene labels: poses, validity, and resampling future occupancy into the current frame."""

from __future__ import annotations

import numpy as np
from _extras_world import arc_path, keyframes_on_path
from scipy.ndimage import binary_dilation

from datatools.classes import OCC_EMPTY
from datatools.geometry import invert_transform, make_transform, yaw_to_matrix
from datatools.grid import GridSpec
from labels.future import future_labels, resample_semantics

GRID = GridSpec((-20.0, -20.0, -2.0), (20.0, 20.0, 4.0), (0.5, 0.5, 0.5))


def _static_world(global_pts: np.ndarray) -> np.ndarray:
    """Class of a static town at global points ``(N, 3)``: ground layer, two buildings, a pole row."""
    x, y, z = global_pts[:, 0], global_pts[:, 1], global_pts[:, 2]
    cls = np.full(len(global_pts), OCC_EMPTY, np.uint8)
    ground = (z >= -0.5) & (z < 0.0)
    cls[ground] = np.where(np.abs(y - 205.0) < 6.0, 11, 13)[ground]
    building = ((x > 105) & (x < 118) & (y > 213) & (y < 222) & (z < 3.5)) | (
        (x > 95) & (x < 99) & (y > 188) & (y < 196) & (z < 3.0))
    cls[building & (z >= 0.0)] = 15
    # 0.8 m square poles: wide enough to hold a voxel centre of the 0.5 m grid at any heading
    poles = (np.abs(((x - 90) % 7.0) - 3.5) < 0.4) & (np.abs(y - 198.0) < 0.4) & (z >= 0) & (z < 3.0)
    cls[poles] = 16
    return cls


def _labels_of(kf) -> np.ndarray:
    centres = GRID.voxel_centers().reshape(-1, 3)
    g = centres @ kf.global_from_ego[:3, :3].T + kf.global_from_ego[:3, 3]
    return _static_world(g).reshape(GRID.shape)


def test_warping_a_static_future_back_reproduces_the_current_label_within_one_voxel():
    xy, yaw = arc_path(8, speed=6.0, radius=25.0, x0=(100.0, 203.0), yaw0=0.1)
    kfs = keyframes_on_path(xy, yaw)
    sems = [_labels_of(k) for k in kfs]
    fut = future_labels(kfs, 0, sems, GRID)
    assert fut.valid.tolist() == [1] * 6
    assert fut.tokens.tolist() == [k.token for k in kfs[1:7]]
    ball = np.ones((3, 3, 3), bool)
    cur_occ = (sems[0] != OCC_EMPTY)
    for k in range(6):
        np.testing.assert_allclose(fut.ego_from_future[k], kfs[0].ego_from_global @ kfs[k + 1].global_from_ego)
        warped = fut.semantics[k]
        known = warped != 0
        assert known.mean() > 0.5  # the ego moved up to 15 m and turned: most of the grid overlaps
        w_occ = known & (warped != OCC_EMPTY)
        # every occupied warped voxel has an occupied current voxel within one voxel, and back
        assert np.all(binary_dilation(cur_occ, ball)[w_occ])
        inner = cur_occ & ~binary_dilation(~known, ball)
        assert np.all(binary_dilation(w_occ, ball)[inner])
        # and the classes agree where both are occupied
        both = w_occ & cur_occ
        assert (warped[both] == sems[0][both]).mean() > 0.97
    # a moved frame really is different: comparing unwarped grids fails
    assert not np.all(binary_dilation(cur_occ, ball)[sems[4] != OCC_EMPTY])


def test_steps_past_the_end_or_without_occupancy_are_invalid_with_a_reason():
    xy, yaw = arc_path(5, speed=5.0, radius=None)
    kfs = keyframes_on_path(xy, yaw)
    sems = [_labels_of(k) for k in kfs]
    sems[3] = None
    fut = future_labels(kfs, 1, sems, GRID)
    assert fut.valid.tolist() == [1, 0, 1, 0, 0, 0]
    assert fut.tokens.tolist() == [kfs[2].token, "", kfs[4].token, "", "", ""]
    assert "no occupancy" in fut.reasons[1] and fut.reasons[3] == "past the end of the scene"
    for k in (1, 3, 4, 5):
        np.testing.assert_array_equal(fut.ego_from_future[k], np.eye(4))
        assert not fut.semantics[k].any()  # all 0 = ignore, not "empty"
    arrays = fut.arrays()
    assert arrays["future_tokens"].dtype.kind == "U" and arrays["future_semantics"].dtype == np.uint8
    last = future_labels(kfs, 4, sems, GRID)
    assert not last.valid.any()


def test_resampling_is_exact_for_whole_voxel_shifts_and_ignores_what_falls_outside():
    rng = np.random.default_rng(0)
    sem = rng.integers(1, 18, GRID.shape).astype(np.uint8)
    np.testing.assert_array_equal(resample_semantics(sem, np.eye(4), GRID), sem)
    # future frame = current frame moved 2 m (4 voxels) along x: current point p is future p - 2
    shift = make_transform(np.eye(3), [-2.0, 0.0, 0.0])
    out = resample_semantics(sem, shift, GRID)
    np.testing.assert_array_equal(out[4:], sem[:-4])
    assert not out[:4].any()
    # a quarter turn about a voxel corner maps voxels onto voxels
    turn = make_transform(yaw_to_matrix(np.pi / 2), [0.0, 0.0, 0.0])
    out = resample_semantics(sem, invert_transform(turn), GRID)
    np.testing.assert_array_equal(out, np.rot90(sem, k=1, axes=(0, 1)))


def test_a_one_voxel_pole_survives_resampling_into_a_rotated_frame():
    sem = np.full(GRID.shape, OCC_EMPTY, np.uint8)
    sem[:, :, 3] = 11
    poles = [(47, 52), (60, 33), (20, 70), (55, 55)]
    for i, j in poles:
        sem[i, j, 4:10] = 16  # one voxel wide, 3 m tall
    for yaw in np.linspace(0.1, 1.4, 8):
        future_from_current = invert_transform(make_transform(yaw_to_matrix(yaw), [1.3, -0.7, 0.0]))
        out = resample_semantics(sem, future_from_current, GRID)
        assert (out == 16).sum() >= 6 * len(poles), yaw  # no pole lost to aliasing
        assert ((out == 11).sum(axis=2) <= 2).all()  # the road stays a thin layer
