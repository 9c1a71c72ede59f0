"""The bird's-eye view: exact metres -> pixel placement, class colours, orientation, picture sizes."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.classes import OCC_COLORS, OCC_EMPTY
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.supervision import OCC_UNKNOWN
from datatools.viz.bev import occupancy_plot, render_bev, top_view
from datatools.viz.bev_view import BevView
from datatools.viz.legend import TITLE_HEIGHT
from datatools.viz.palette import EMPTY_COLOR, MAP_COLORS, UNKNOWN_COLOR, occupancy_rgb
from datatools.viz.sample import EgoMotion, MapLayer, VizSample, boxes_from_array


def _empty() -> np.ndarray:
    return np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)


def test_view_maps_metres_by_the_documented_formula():
    view = BevView()  # default: +-50 m, 8 px/m, margins (48, 30, 12, 44)
    uv = view.to_pixel(np.array([[0.0, 0.0], [50.0, 50.0], [-50.0, -50.0], [10.0, -5.0]]))
    # u = 48 + (50 - y) * 8, v = 30 + (50 - x) * 8
    np.testing.assert_allclose(uv, [[448, 430], [48, 30], [848, 830], [488, 350]])
    np.testing.assert_allclose(view.to_metres(uv), [[0, 0], [50, 50], [-50, -50], [10, -5]])
    assert view.image_size == (860, 874)


def test_known_voxel_appears_in_its_class_colour_at_the_right_pixel():
    sem = _empty()
    ix, iy, iz = 150, 60, 8              # centre x = 25.25 m, y = -19.75 m
    sem[ix, iy, iz] = 4                  # car
    sem[30, 170, 3] = 15                 # a manmade voxel at x = -34.75, y = 35.25
    img = render_bev(VizSample("t", semantics=sem))
    # BEV pixel of the car voxel's centre by the documented map, below the title strip:
    u = 48 + (50 - (-19.75)) * 8
    v = 30 + (50 - 25.25) * 8 + TITLE_HEIGHT
    assert (int(u), int(v)) == (606, 254)
    np.testing.assert_array_equal(img[int(v), int(u)], OCC_COLORS[4])
    # The voxel is 0.5 m = 4 px wide: every pixel of its 4 x 4 block has the colour, the next does not.
    u0, v0 = int(48 + (50 - (-19.5)) * 8), int(30 + (50 - 25.5) * 8) + TITLE_HEIGHT
    np.testing.assert_array_equal(img[v0:v0 + 4, u0:u0 + 4], np.broadcast_to(OCC_COLORS[4], (4, 4, 3)))
    np.testing.assert_array_equal(img[v0 - 1, u0], EMPTY_COLOR)
    np.testing.assert_array_equal(img[v0, u0 + 4], EMPTY_COLOR)
    # +y (left) is left of the image centre, -x (behind) below it.
    u2, v2 = 48 + (50 - 35.25) * 8, 30 + (50 + 34.75) * 8 + TITLE_HEIGHT
    assert u2 < 448 and v2 > 430 + TITLE_HEIGHT
    np.testing.assert_array_equal(img[int(v2), int(u2)], OCC_COLORS[15])


def test_top_view_takes_the_highest_occupied_voxel_and_unknown_is_grey():
    sem = _empty()
    sem[10, 10, 2] = 11
    sem[10, 10, 7] = 4
    sem[20, 20, 5] = 255
    values, z = top_view(sem)
    assert values[10, 10] == 4 and z[10, 10] == 7
    assert values[20, 20] == 255 and values[0, 0] == OCC_EMPTY and z[0, 0] == -1
    np.testing.assert_array_equal(occupancy_rgb(np.array([OCC_UNKNOWN, OCC_EMPTY, 4])), [UNKNOWN_COLOR, EMPTY_COLOR, OCC_COLORS[4]])


def test_other_grid_and_resolution():
    grid = GridSpec((-40, -40, -1), (40, 40, 5.4), (0.4, 0.4, 0.4))
    sem = np.full(grid.shape, OCC_EMPTY, np.uint8)
    sem[0, 0, 0] = 7                     # x, y in [-40, -39.6): the bottom-right corner of the plot
    view = BevView.for_grid(grid, pixels_per_voxel=5)
    plot = occupancy_plot(view, grid, sem)
    assert plot.shape == (1000, 1000, 3)
    np.testing.assert_array_equal(plot[-1, -1], OCC_COLORS[7])
    np.testing.assert_array_equal(plot[-6, -1], EMPTY_COLOR)


def test_boxes_map_and_trajectory_are_drawn_where_they_are():
    boxes = boxes_from_array(np.array([[20.0, 10.0, 0.8, 4.0, 2.0, 1.5, 0.0]]), np.array([10]))
    line = np.stack([np.linspace(-30, 30, 20), np.full(20, -20.0)], axis=1)
    ego = EgoMotion(np.array([[-4.0, 0, 0], [-2.0, 0, 0]]), np.ones(2, bool),
                    np.array([[2.0 * k, 0, 0] for k in range(1, 7)]), np.ones(6, bool), 2)
    img = render_bev(VizSample("t", boxes=boxes, map=MapLayer(line[None], np.array([1])), ego=ego), legend=False)
    view = BevView()

    def px(x, y):
        u, v = view.to_pixel(np.array([[x, y]]))[0]
        return img[int(v) + TITLE_HEIGHT, int(u)]

    # Box footprint: x 18..22, y 9..11; its side edge at y = 11 is drawn in the truck colour.
    np.testing.assert_array_equal(px(20.0, 11.0), OCC_COLORS[10])
    # Map polyline along y = -20 in the ped_crossing colour.
    np.testing.assert_array_equal(px(0.0, -20.0), MAP_COLORS["ped_crossing"])
    # Nothing drawn far from everything.
    np.testing.assert_array_equal(px(-40.0, 40.0), EMPTY_COLOR)


@pytest.mark.parametrize("with_occ", [True, False])
def test_bev_picture_size(with_occ):
    sem = _empty()
    sem[:, :, 3] = 11
    s = VizSample("t", semantics=sem if with_occ else None, points=np.array([[1.0, 2.0, 0.0]]))
    img = render_bev(s, legend=False)
    assert img.shape == (874 + TITLE_HEIGHT, 860, 3) and img.dtype == np.uint8
    assert render_bev(s).shape[1] > 860   # the legend goes on the right
