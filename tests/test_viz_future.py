"""Future sequence, visibility and flow pictures: layout, invalid steps, colours where the data is."""

from __future__ import annotations

import numpy as np

from datatools.classes import OCC_COLORS, OCC_EMPTY
from datatools.grid import DEFAULT_GRID
from datatools.viz.bev_view import BevView
from datatools.viz.future import (
    STATIC_COLOR,
    flow_colors,
    render_flow,
    render_future_sequence,
    render_visibility,
)
from datatools.viz.legend import TITLE_HEIGHT

_COMPACT = BevView.for_grid(DEFAULT_GRID, 2, margin=(34, 6, 8, 30))   # the small panels: 442 x 436


def _empty() -> np.ndarray:
    return np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)


def test_future_sequence_panels_in_rows_with_invalid_steps_grey():
    cur = _empty()
    cur[120:124, 100:104, 4] = 4
    fut = np.repeat(cur[None], 6, axis=0)
    for k in range(6):   # the car drives 2 m forward per step
        fut[k] = _empty()
        fut[k, 120 + 4 * (k + 1):124 + 4 * (k + 1), 100:104, 4] = 4
    valid = np.array([1, 1, 1, 1, 0, 0], bool)
    img = render_future_sequence(cur, fut, valid, DEFAULT_GRID, columns=4)
    pw, ph = _COMPACT.image_size
    panel_h, gap = ph + TITLE_HEIGHT, 6
    assert img.shape[0] == TITLE_HEIGHT + 2 * panel_h + gap
    assert img.shape[1] > 4 * pw + 3 * gap   # plus the legend

    def pixel(panel, x, y):
        r, c = divmod(panel, 4)
        u, v = _COMPACT.to_pixel(np.array([[x, y]]))[0]
        return img[TITLE_HEIGHT + r * (panel_h + gap) + TITLE_HEIGHT + int(v), c * (pw + gap) + int(u)]

    np.testing.assert_array_equal(pixel(0, 11.0, 1.0), OCC_COLORS[4])         # T: car at x 10..12
    np.testing.assert_array_equal(pixel(2, 15.0, 1.0), OCC_COLORS[4])         # T+2: x 14..16
    assert not (pixel(2, 11.0, 1.0) == OCC_COLORS[4]).all()                    # ... and no longer at 10..12
    np.testing.assert_array_equal(pixel(5, -30.0, 30.0), [60, 60, 66])         # T+5 invalid: grey panel


def test_visibility_coverage_brightness():
    sem = _empty()
    sem[:, :, 2] = 11
    lidar = np.zeros(DEFAULT_GRID.shape, np.uint8)
    lidar[100:, :, :] = 1                      # the front half fully observed
    cam = np.zeros_like(lidar)
    cam[:, :, :8] = 1                          # the lower half of every column
    img = render_visibility(sem, lidar, cam, DEFAULT_GRID)
    pw, _ = _COMPACT.image_size
    base = 2 * TITLE_HEIGHT

    def pixel(panel, x, y):
        u, v = _COMPACT.to_pixel(np.array([[x, y]]))[0]
        return img[base + int(v), panel * (pw + 6) + int(u)].astype(int)

    front, back = pixel(1, 20.0, 0.0), pixel(1, -20.0, 0.0)
    assert front.sum() > 3 * back.sum()        # observed front bright, unobserved back dark
    half = pixel(2, 0.0, 0.0)
    assert back.sum() < half.sum() < front.sum() + 1
    np.testing.assert_array_equal(pixel(3, 5.0, 5.0), OCC_COLORS[11])   # the road voxels are inside mask_camera


def test_flow_colour_wheel_and_picture():
    np.testing.assert_array_equal(flow_colors(np.array([[1.0, 0.0]]), 1.0), [[255, 0, 0]])   # +x: red
    np.testing.assert_array_equal(flow_colors(np.array([[0.0, 0.0]]), 1.0), [[0, 0, 0]])
    left = flow_colors(np.array([[0.0, 1.0]]), 1.0)[0]       # +y: hue 90 degrees
    assert left[1] == 255 and left[2] == 0
    sem = _empty()
    sem[:, :, 2] = 11
    sem[140:150, 100:104, 3:6] = 4
    flow = np.zeros((*DEFAULT_GRID.shape, 3), np.float16)
    flow[140:150, 100:104, 3:6, 0] = 2.0        # 2 m per 0.5 s forward: 4 m/s
    img = render_flow(sem, flow, DEFAULT_GRID, arrow_every=1000)
    view = BevView.for_grid(DEFAULT_GRID, 4)
    u, v = view.to_pixel(np.array([[22.0, 0.5]]))[0]
    np.testing.assert_array_equal(img[TITLE_HEIGHT + int(v), int(u)], [255, 0, 0])
    u, v = view.to_pixel(np.array([[-20.0, 20.0]]))[0]          # static road: dark grey
    np.testing.assert_array_equal(img[TITLE_HEIGHT + int(v), int(u)], STATIC_COLOR)
