"""Geometry round trips and agreement with the devkit's own geometry utilities."""

from __future__ import annotations

import numpy as np
import pytest
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from datatools.boxes import Boxes3D, box_corners, from_nuscenes_size, points_in_boxes, points_in_boxes_mask
from datatools.classes import (
    LIDARSEG_TO_OCC,
    NUSCENES_LIDARSEG_NAMES,
    OCC_CLASSES,
    category_to_detection,
    category_to_occ,
    lidarseg_to_occ,
)
from datatools.geometry import (
    invert_transform,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    quaternion_to_yaw,
    transform_points,
    wrap_angle,
    yaw_to_quaternion,
)
from datatools.grid import DEFAULT_GRID, OCC3D_GRID, GridSpec


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def test_quaternion_matrix_round_trip_matches_pyquaternion():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quaternion_to_matrix(q), Quaternion(q).rotation_matrix, atol=1e-12)
        q2 = matrix_to_quaternion(quaternion_to_matrix(q))
        assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9


def test_yaw_quaternion_and_wrap():
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert quaternion_to_yaw(yaw_to_quaternion(yaw)) == pytest.approx(yaw, abs=1e-12)
        assert quaternion_to_yaw(yaw_to_quaternion(yaw)) == pytest.approx(Quaternion(yaw_to_quaternion(yaw)).yaw_pitch_roll[0])
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)


def test_transform_inverse_and_chain():
    rng = np.random.default_rng(1)
    a = make_transform(_random_rotation(rng), rng.normal(size=3) * 10)
    b = make_transform(_random_rotation(rng), rng.normal(size=3) * 10)
    p = rng.normal(size=(100, 3)) * 20
    np.testing.assert_allclose(transform_points(invert_transform(a), transform_points(a, p)), p, atol=1e-9)
    np.testing.assert_allclose(transform_points(a @ b, p), transform_points(a, transform_points(b, p)), atol=1e-9)
    extra = np.concatenate([p, np.arange(100)[:, None]], axis=1)
    out = transform_points(a, extra)
    np.testing.assert_array_equal(out[:, 3], np.arange(100))


def test_box_corners_match_devkit():
    rng = np.random.default_rng(2)
    for _ in range(20):
        center = rng.normal(size=3) * 10
        lwh = rng.uniform(0.5, 5, size=3)
        yaw = rng.uniform(-np.pi, np.pi)
        box = Box(center, lwh[[1, 0, 2]], Quaternion(axis=[0, 0, 1], angle=yaw))
        ours = box_corners(center[None], lwh[None], np.array([yaw]))[0]
        theirs = box.corners().T  # devkit: (3, 8); same set of corners
        d = np.linalg.norm(ours[:, None] - theirs[None], axis=-1)
        assert d.min(axis=1).max() < 1e-9 and d.min(axis=0).max() < 1e-9
        # Our documented order: corner 0 is front-left-bottom.
        heading = np.array([np.cos(yaw), np.sin(yaw)])
        left = np.array([-np.sin(yaw), np.cos(yaw)])
        rel = ours[0] - center
        assert rel[:2] @ heading == pytest.approx(lwh[0] / 2) and rel[:2] @ left == pytest.approx(lwh[1] / 2)
        assert rel[2] == pytest.approx(-lwh[2] / 2)


def test_points_in_boxes_agrees_with_devkit():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-12, 12, size=(20000, 3))
    pts[:, 2] *= 0.3
    centers = rng.uniform(-8, 8, size=(6, 3))
    centers[:, 2] = 0
    sizes = rng.uniform(1, 6, size=(6, 3))
    yaws = rng.uniform(-np.pi, np.pi, size=6)
    mask = points_in_boxes_mask(pts, centers, sizes, yaws)
    for b in range(6):
        box = Box(centers[b], sizes[b, [1, 0, 2]], Quaternion(axis=[0, 0, 1], angle=yaws[b]))
        np.testing.assert_array_equal(mask[:, b], points_in_box(box, pts.T))
    assert mask.sum() > 100  # the test exercises real hits
    idx = points_in_boxes(pts, centers, sizes, yaws)
    hit = mask.any(axis=1)
    assert np.array_equal(idx >= 0, hit)
    assert np.all(mask[np.flatnonzero(hit), idx[hit]])


def test_boxes_transform_round_trip():
    rng = np.random.default_rng(4)
    boxes = Boxes3D(rng.normal(size=(5, 3)), rng.uniform(1, 3, (5, 3)), rng.uniform(-3, 3, 5),
                    rng.normal(size=(5, 2)), np.arange(5), np.array(list("abcde"), dtype=object))
    t = make_transform(quaternion_to_matrix(yaw_to_quaternion(0.7)), [3.0, -2.0, 0.0])
    back = boxes.transformed(t).transformed(invert_transform(t))
    np.testing.assert_allclose(back.center, boxes.center, atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back.yaw - boxes.yaw), 0, atol=1e-9)
    np.testing.assert_allclose(back.velocity, boxes.velocity, atol=1e-9)
    np.testing.assert_allclose(boxes.transformed(t).corners(), transform_points(t, boxes.corners().reshape(-1, 3)).reshape(5, 8, 3), atol=1e-9)
    assert np.allclose(from_nuscenes_size(np.array([1.0, 4.0, 1.5])), [4.0, 1.0, 1.5])


def test_grid_index_round_trip_and_bounds():
    g = DEFAULT_GRID
    assert g.shape == (200, 200, 16) and OCC3D_GRID.shape == (200, 200, 16)
    idx = np.array([[0, 0, 0], [199, 199, 15], [100, 37, 9]])
    np.testing.assert_array_equal(g.points_to_index(g.index_to_center(idx)), idx)
    # voxel i covers [min + i v, min + (i + 1) v)
    assert g.points_to_index(np.array([[-50.0, -50.0, -3.25]])).tolist() == [[0, 0, 0]]
    assert g.points_to_index(np.array([[-49.5000001, 0, 0]]))[0, 0] == 0
    assert not g.contains(np.array([[50.0, 0.0, 0.0]]))[0]
    assert g.voxel_centers().shape == (200, 200, 16, 3)
    assert GridSpec.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError):
        GridSpec((0, 0, 0), (1, 1, 1), (0.3, 0.3, 0.3))


def test_class_tables():
    assert len(OCC_CLASSES) == 18 and len(NUSCENES_LIDARSEG_NAMES) == 32
    assert lidarseg_to_occ(np.array([9, 14, 15, 16, 17, 18, 21, 2, 3, 4, 6, 12, 22, 23, 24, 25, 26, 27, 28, 30])).tolist() == \
        [1, 2, 3, 3, 4, 5, 6, 7, 7, 7, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16]
    for i in (0, 1, 5, 7, 8, 10, 11, 13, 19, 20, 29, 31):
        assert LIDARSEG_TO_OCC[i] == 0
    assert category_to_occ("vehicle.car") == 4 and category_to_occ("human.pedestrian.adult") == 7
    assert category_to_occ("no.such.category") == 0
    assert category_to_detection("vehicle.bus.rigid") == 3 and category_to_detection("animal") == -1
    with pytest.raises(ValueError):
        lidarseg_to_occ(np.array([40]))
