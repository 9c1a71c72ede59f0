"""Projection into the cameras: analytic pinhole cases, the devkit's own projection of a real box,
and the drawn corner dot landing on the projected pixel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datatools.classes import OCC_COLORS, OCC_EMPTY
from datatools.geometry import invert_transform, transform_points
from datatools.grid import DEFAULT_GRID
from datatools.nuscenes_source import NuScenesSource
from datatools.viz.cameras import (
    draw_boxes_on_image,
    draw_occupancy_on_image,
    project_points,
    render_camera_mosaic,
    scale_camera,
    surface_voxels,
)
from datatools.viz.inputs import from_dataroot
from datatools.viz.legend import TITLE_HEIGHT
from datatools.viz.sample import CameraView, boxes_from_array

# A camera at the ego origin looking along +x (camera x right = ego -y, y down = ego -z, z forward = ego x).
_CAM_FROM_EGO = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)
_K = np.array([[1000.0, 0, 800.0], [0, 1000.0, 450.0], [0, 0, 1]])


def _front_camera(w: int = 1600, h: int = 900) -> CameraView:
    return CameraView("CAM_FRONT", np.zeros((h, w, 3), np.uint8), _K.copy(), _CAM_FROM_EGO.copy())


def test_pinhole_projection_and_points_behind():
    cam = _front_camera()
    uv, depth = project_points(np.array([[10.0, 1.0, 0.5], [10.0, 0.0, 0.0], [-5.0, 0.0, 0.0]]), cam)
    np.testing.assert_allclose(uv[0], [800 - 100, 450 - 50])   # left and up of the centre
    np.testing.assert_allclose(uv[1], [800, 450])
    np.testing.assert_allclose(depth, [10, 10, -5])
    assert np.isnan(uv[2]).all()                                 # behind the camera: not drawn


def test_scaled_camera_keeps_points_on_the_same_image_content():
    cam = _front_camera()
    small = scale_camera(cam, 0.5)
    assert small.image.shape == (450, 800, 3)
    p = np.array([[12.0, -3.0, 1.0], [30.0, 5.0, -1.0]])
    uv, _ = project_points(p, cam)
    uv2, _ = project_points(p, small)
    # OpenCV resize maps pixel centres: u' + 0.5 = s (u + 0.5).
    np.testing.assert_allclose(uv2 + 0.5, 0.5 * (uv + 0.5), atol=1e-9)


def test_box_edges_crossing_the_image_plane_are_clipped_not_dropped():
    cam = _front_camera()
    img = cam.image.copy()
    # A long box from 2 m behind the camera to 8 m ahead, beside it: only its front part is visible.
    boxes = boxes_from_array(np.array([[3.0, 2.0, 0.0, 10.0, 2.0, 1.5, 0.0]]), np.array([4]))
    assert draw_boxes_on_image(img, cam, boxes) == 1
    drawn = np.argwhere((img == OCC_COLORS[4]).all(axis=2))
    assert len(drawn) > 500
    # The front-left top corner (8, 3, 0.75) m projects to u = 800 - 1000 * 3 / 8, v = 450 - 1000 * 0.75 / 8.
    uv, _ = project_points(np.array([[8.0, 3.0, 0.75]]), cam)
    np.testing.assert_allclose(uv[0], [425.0, 356.25])


@pytest.fixture(scope="module")
def keyframe(realdata_dir: Path):
    src = NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-mini")
    return src, from_dataroot(src, src.scene("scene-0001").sample_tokens[0])


def test_real_box_corners_project_where_the_devkit_says(keyframe):
    from nuscenes.utils.geometry_utils import view_points

    src, viz = keyframe
    kf = src.keyframe(viz.token)
    nusc = src.nusc
    cams = {c.channel: c for c in viz.cameras}
    glob = src.annotations(kf.lidar, "global")
    checked = 0
    for channel in ("CAM_BACK_LEFT", "CAM_FRONT_LEFT", "CAM_BACK"):
        cam = cams[channel]
        _, dev_boxes, k = nusc.get_sample_data(nusc.get("sample", kf.token)["data"][channel])
        for box in dev_boxes:
            dev_uv = view_points(box.corners(), np.asarray(k), normalize=True)[:2].T          # (8, 2)
            b = int(np.flatnonzero(glob.token == box.token)[0])
            # Exact corners: built in the global frame (full 3D rotation), then into the keyframe ego frame.
            corners_ego = transform_points(kf.ego_from_global, glob.boxes.corners()[b])
            uv, depth = project_points(corners_ego, cam)
            assert (depth > 0).all()
            # Same corner set (the devkit orders corners differently): match each to its nearest.
            d = np.linalg.norm(uv[:, None] - dev_uv[None], axis=2)
            assert d.min(axis=1).max() < 1e-6, (channel, box.token)
            checked += 1
    assert checked >= 5


def test_drawn_corner_dot_is_on_the_projected_corner(keyframe):
    _, viz = keyframe
    cam = {c.channel: c for c in viz.cameras}["CAM_BACK_LEFT"]
    img = cam.image.copy()
    shown = draw_boxes_on_image(img, cam, viz.boxes)
    assert shown == 5                    # the devkit's BoxVisibility.ANY count for this camera
    corners = viz.boxes.corners().reshape(-1, 3)
    uv, depth = project_points(corners, cam)
    inside = (depth > 0.1) & (uv[:, 0] >= 2) & (uv[:, 0] < 1598) & (uv[:, 1] >= 2) & (uv[:, 1] < 898)
    assert inside.sum() >= 20
    for u, v in np.round(uv[inside]).astype(int):
        np.testing.assert_array_equal(img[v, u], [255, 255, 255])


def test_occupancy_projects_onto_its_own_pixels():
    cam = _front_camera()
    sem = np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)
    sem[140, 100, 10] = 7                 # centre (20.25, 0.25, 0.25) m: straight ahead
    centres, values = surface_voxels(sem, DEFAULT_GRID)
    assert len(centres) == 1 and values[0] == 7
    img = cam.image.copy()
    assert draw_occupancy_on_image(img, cam, centres, values, 0.5, alpha=1.0) == 1
    uv, _ = project_points(centres, cam)
    u, v = np.round(uv[0]).astype(int)
    np.testing.assert_array_equal(img[v, u], OCC_COLORS[7])
    assert not img[0, 0].any()


def test_mosaic_size_and_order(keyframe):
    _, viz = keyframe
    mosaic = render_camera_mosaic(viz.cameras, boxes=viz.boxes, width=400, title="t")
    # 3 x 400 + 2 gaps of 4; rows of 400 x 225 images.
    assert mosaic.shape == (TITLE_HEIGHT + 2 * 225 + 4, 3 * 400 + 2 * 4, 3)
    plain = render_camera_mosaic(viz.cameras, width=400, title="t")

    def changed(r, c):  # pixels the boxes changed in tile (row, column), captions excluded
        v0, u0 = TITLE_HEIGHT + r * 229 + 24, c * 404
        return int((mosaic[v0:v0 + 180, u0:u0 + 400] != plain[v0:v0 + 180, u0:u0 + 400]).any(axis=2).sum())

    # Layout: front row FRONT_LEFT, FRONT, FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT. The real
    # keyframe has 3, 1, 0 / 5, 1, 1 boxes in view (the devkit's BoxVisibility.ANY counts).
    counts = [[changed(r, c) for c in range(3)] for r in range(2)]
    assert counts[0][2] == 0
    assert min(counts[0][0], counts[0][1], counts[1][0], counts[1][1], counts[1][2]) > 100


def test_surface_voxels_skip_hidden_interior():
    sem = np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)
    sem[10:13, 10:13, 2:5] = 15           # a 3 x 3 x 3 block: 26 surface voxels, 1 hidden
    centres, _ = surface_voxels(sem, DEFAULT_GRID)
    assert len(centres) == 26
    assert not any(np.allclose(c, DEFAULT_GRID.index_to_center(np.array([[11, 11, 3]]))[0]) for c in centres)


def test_cam_from_ego_goes_through_the_global_frame(keyframe):
    src, viz = keyframe
    kf = src.keyframe(viz.token)
    for cam in viz.cameras:
        rec = kf.cameras[cam.channel]
        expected = invert_transform(rec.global_from_cam) @ kf.global_from_ego
        np.testing.assert_allclose(cam.cam_from_ego, expected)
