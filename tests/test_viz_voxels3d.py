"""The oblique 3D render: face culling, Lambert colours at projected positions, painter's occlusion."""

from __future__ import annotations

import time

import numpy as np

from datatools.classes import OCC_COLORS, OCC_EMPTY
from datatools.grid import DEFAULT_GRID
from datatools.viz.legend import TITLE_HEIGHT
from datatools.viz.voxels3d import OrthoCamera, face_shade, fit_grid, render_voxels_3d, visible_faces

_LIGHT = (-0.35, 0.45, 0.82)
_AMBIENT = 0.45


def _empty() -> np.ndarray:
    return np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)


def test_only_faces_towards_the_camera_and_next_to_empty_space():
    cam = OrthoCamera(-150.0, 40.0)          # from behind-right, above: sees +z, -x and -y faces
    occ = np.zeros(DEFAULT_GRID.shape, bool)
    occ[50, 50, 5] = True
    faces = visible_faces(occ, cam)
    assert sum(len(i) for _, i in faces) == 3
    occ[50, 50, 6] = True                    # stacked: the lower top face is now hidden
    assert sum(len(i) for _, i in visible_faces(occ, cam)) == 5
    occ[:, :, 0] = True                      # a full floor: one top face per column (+ edge faces)
    n = sum(len(i) for _, i in visible_faces(occ, cam))
    assert 200 * 200 <= n <= 200 * 200 + 2 * 200 + 5


def _top_centre_pixel(ix, iy, iz, width=1100, height=700):
    fit = fit_grid(DEFAULT_GRID, OrthoCamera(), width, height)
    centre = DEFAULT_GRID.index_to_center(np.array([[ix, iy, iz]]))[0] + [0, 0, 0.25]
    u, v = fit.to_pixel(centre[None])[0]
    return int(round(v)), int(round(u))


def test_top_faces_have_their_shaded_class_colour_at_the_projected_pixel():
    sem = _empty()
    sem[100:106, 60:66, 4] = 4               # a 3 m x 3 m car-coloured slab, well right of the ego
    img = render_voxels_3d(sem, DEFAULT_GRID, edges=False)
    assert img.shape == (700, 1100, 3)
    v, u = _top_centre_pixel(103, 63, 4)
    expected = (OCC_COLORS[4] * face_shade(np.array([0, 0, 1]), _LIGHT, _AMBIENT)).astype(np.uint8)
    np.testing.assert_allclose(img[v, u].astype(int), expected.astype(int), atol=2)
    # 255 (occupied, class unknown) is drawn grey
    sem[100:106, 60:66, 4] = 255
    img = render_voxels_3d(sem, DEFAULT_GRID, edges=False)
    assert abs(int(img[v, u, 0]) - int(img[v, u, 1])) <= 1 and abs(int(img[v, u, 1]) - int(img[v, u, 2])) <= 1


def test_a_wall_nearer_the_camera_hides_what_is_behind_it():
    sem = _empty()
    sem[120:124, 98:102, 0] = 4              # car-coloured slab on the floor
    img = render_voxels_3d(sem, DEFAULT_GRID, edges=False)
    v, u = _top_centre_pixel(121, 99, 0)
    car = (OCC_COLORS[4] * face_shade(np.array([0, 0, 1]), _LIGHT, _AMBIENT)).astype(int)
    np.testing.assert_allclose(img[v, u].astype(int), car, atol=2)
    # A manmade wall, 8 m high, 1.5-3 m closer to the camera (which looks from -x, -y, above).
    sem[114:117, 80:120, :] = 15
    img = render_voxels_3d(sem, DEFAULT_GRID, edges=False)
    wall = [(OCC_COLORS[15] * face_shade(np.array(n), _LIGHT, _AMBIENT)).astype(int)
            for n in ([0, 0, 1], [-1, 0, 0], [0, -1, 0])]
    assert min(np.abs(img[v, u].astype(int) - w).max() for w in wall) <= 2


def test_title_and_hide():
    sem = _empty()
    sem[:, :, 3] = 11
    sem[90:100, 90:100, 4:8] = 10
    img = render_voxels_3d(sem, DEFAULT_GRID, width=600, height=400, title="x", hide=(11,))
    assert img.shape == (400 + TITLE_HEIGHT, 600, 3)
    v, u = _top_centre_pixel(20, 20, 3, 600, 400)          # a road voxel far from the truck
    assert (img[v + TITLE_HEIGHT, u] == img[TITLE_HEIGHT + 2, 2]).all()   # hidden: background


def test_a_full_scene_renders_in_seconds_on_a_cpu():
    sem = _empty()
    sem[:, :, 3] = 11
    rng = np.random.default_rng(0)
    for _ in range(80):
        x, y = rng.integers(0, 190, 2)
        sem[x:x + 8, y:y + 4, 4:7] = 4
    sem[:, 170:, 4:14] = 15
    t = time.perf_counter()
    render_voxels_3d(sem, DEFAULT_GRID)
    assert time.perf_counter() - t < 10.0    # about 0.3 s on one core
