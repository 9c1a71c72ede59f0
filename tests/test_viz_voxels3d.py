"""The oblique 3D render: face culling, Lambert colours at projected positions, painter's occlusion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from datatools.classes import OCC_COLORS, OCC_EMPTY, SEMANTIC_CLASSES
from datatools.grid import DEFAULT_GRID
from datatools.viz.image_io import write_png
from datatools.viz.legend import TITLE_HEIGHT
from datatools.viz.palette import BACKGROUND, occupancy_lut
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


def _scene() -> np.ndarray:
    """A road layer, 80 car-coloured blocks and a manmade wall along the far +y edge."""
    sem = _empty()
    sem[:, :, 3] = 11
    rng = np.random.default_rng(0)
    for _ in range(80):
        x, y = rng.integers(0, 190, 2)
        sem[x:x + 8, y:y + 4, 4:7] = 4
    sem[:, 170:, 4:14] = 15
    return sem


def _shaded(cls: int) -> np.ndarray:
    """``(3, 3)`` int: the renderer's colour table (palette LUT) for ``cls`` under the three lit faces."""
    return np.stack([(occupancy_lut()[cls] * face_shade(np.array(n), _LIGHT, _AMBIENT)).astype(np.uint8)
                     for n in ([0, 0, 1], [-1, 0, 0], [0, -1, 0])]).astype(int)


def _matches(img: np.ndarray, colours: np.ndarray, atol: int = 2) -> np.ndarray:
    """``(H, W)`` bool: the pixel is within ``atol`` of one of ``colours`` ``(K, 3)``."""
    d = np.abs(img.astype(int)[:, :, None, :] - np.asarray(colours, int)[None, None]).max(axis=-1)
    return (d <= atol).any(axis=-1)


def test_a_full_scene_written_as_png_shows_its_class_colours(tmp_path):
    sem = _scene()
    img = render_voxels_3d(sem, DEFAULT_GRID, width=900, height=600)
    path = write_png(tmp_path / "scene.png", img)
    assert path.stat().st_size > 10_000                       # a real picture, not an empty file
    back = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert back.shape == (600, 900, 3)                         # the requested size
    np.testing.assert_array_equal(back, img)                   # lossless
    # The wall's top (the highest voxels, nothing in front of them from above) has the shaded
    # manmade colour at its projected centre.
    v, u = _top_centre_pixel(100, 185, 13, 900, 600)
    np.testing.assert_allclose(img[v, u].astype(int), _shaded(15)[0], atol=2)
    # Every drawn class covers a visible part of the picture in one of its shaded colours, and the
    # classes that are not in the grid do not appear at all.
    share = {c: _matches(img, _shaded(c)).mean() for c in (4, 11, 15)}
    assert share[11] > 0.05 and share[15] > 0.05 and share[4] > 0.01, share
    assert not _matches(img, np.concatenate([_shaded(c) for c in (1, 3, 7, 10, 14, 16)])).any()
    assert share[11] + share[15] + share[4] + (img == BACKGROUND).all(axis=-1).mean() > 0.85
    # Different voxels, a different picture: without the cars their colour is gone, the rest stays.
    no_cars = sem.copy()
    no_cars[no_cars == 4] = 11
    no_cars[:, :, 4:7][no_cars[:, :, 4:7] == 11] = OCC_EMPTY
    other = render_voxels_3d(no_cars, DEFAULT_GRID, width=900, height=600)
    assert (other != img).any(axis=-1).mean() > 0.01
    assert not _matches(other, _shaded(4)).any()
    assert _matches(other, _shaded(15)).mean() == pytest.approx(share[15], abs=0.02)


def test_an_empty_grid_renders_as_background_only():
    width, height = 900, 600
    empty = render_voxels_3d(_empty(), DEFAULT_GRID, width=width, height=height)
    assert empty.shape == (height, width, 3)
    floor = _empty()
    floor[:, :, 0] = 11
    full = render_voxels_3d(floor, DEFAULT_GRID, width=width, height=height)
    where = (full != BACKGROUND).any(axis=-1)                  # where the grid's voxels land on screen
    # Only the overlays (ego wireframe at the origin, the axis triad bottom left, the caption line)
    # are drawn on an empty grid: mask them out, and everything the voxels would cover is background.
    fit = fit_grid(DEFAULT_GRID, OrthoCamera(), width, height)
    ego = fit.to_pixel(np.array([[x, y, z] for x in (-0.7, 3.5) for y in (-0.95, 0.95) for z in (0, 1.6)]))
    overlay = np.zeros((height, width), bool)
    lo, hi = np.floor(ego.min(axis=0)).astype(int) - 4, np.ceil(ego.max(axis=0)).astype(int) + 4
    overlay[lo[1]:hi[1], lo[0]:hi[0]] = True
    overlay[height - 170:, :260] = True                        # axis triad and its caption
    overlay[height - 24:, :] = True                            # the "N occupied voxels" line
    assert where[~overlay].mean() > 0.4                        # the floor covers much of the rest
    assert (empty[where & ~overlay] == BACKGROUND).all()
    assert not _matches(empty, np.concatenate([_shaded(c) for c in SEMANTIC_CLASSES]))[~overlay].any()
