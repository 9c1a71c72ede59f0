"""Prediction-versus-truth pictures: error kinds by the metric convention, sizes, placements."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.classes import OCC_EMPTY
from datatools.grid import DEFAULT_GRID
from datatools.viz.compare import (
    ERROR_COLORS,
    PredictionPair,
    occupancy_errors,
    render_boxes_comparison,
    render_occupancy_comparison,
    render_plan_comparison,
    render_prediction,
)
from datatools.viz.sample import boxes_from_array


def _empty() -> np.ndarray:
    return np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)


def test_error_kinds_follow_the_metric_convention():
    truth, pred = _empty(), _empty()
    truth[0, 0, 0] = pred[0, 0, 0] = 4            # correct
    truth[1, 0, 0], pred[1, 0, 0] = 4, 10         # wrong class
    pred[2, 0, 0] = 7                             # false occupied
    truth[3, 0, 0] = 11                           # missed
    truth[4, 0, 0], pred[4, 0, 0] = 255, 13       # unknown class in truth: geometry only -> correct
    truth[5, 0, 0], pred[5, 0, 0] = 0, 4          # truth noise: ignored
    truth[6, 0, 0], pred[6, 0, 0] = 4, 0          # predicted noise counts as empty -> missed
    e = occupancy_errors(pred, truth)
    assert {k: int(v.sum()) for k, v in e.items()} == {"correct": 2, "wrong class": 1, "false occupied": 1,
                                                         "missed": 2}
    mask = np.zeros(DEFAULT_GRID.shape, np.uint8)
    mask[:2] = 1
    e = occupancy_errors(pred, truth, mask)
    assert {k: int(v.sum()) for k, v in e.items()} == {"correct": 1, "wrong class": 1, "false occupied": 0,
                                                         "missed": 0}


def test_occupancy_comparison_error_panel_colour():
    truth, pred = _empty(), _empty()
    truth[:, :, 2] = 11
    pred[:, :, 2] = 11
    pred[150:160, 100:110, 5] = 4                 # a false car ahead
    img = render_occupancy_comparison(pred, truth, DEFAULT_GRID, caption="IoU 99")
    panel_w = 34 + 400 + 8
    # error panel is the third; its plot starts 34 px in; title strips: 3 (title, caption, panel name)
    x, y = 27.5, 2.5                              # inside the false car
    u = 2 * (panel_w + 6) + 34 + int((50 - y) * 4)
    v = 3 * 26 + 6 + int((50 - x) * 4)
    np.testing.assert_array_equal(img[v, u], ERROR_COLORS["false occupied"])
    u_ok = 2 * (panel_w + 6) + 34 + int((50 + 30) * 4)
    np.testing.assert_array_equal(img[v, u_ok], ERROR_COLORS["correct"])
    with pytest.raises(ValueError):
        render_occupancy_comparison(pred[:10], truth, DEFAULT_GRID)


def test_boxes_and_plan_pictures():
    truth = boxes_from_array(np.array([[10.0, 0.0, 0.8, 4.0, 2.0, 1.5, 0.0]]), np.array([4]))
    pred = boxes_from_array(np.array([[10.5, 0.2, 0.8, 4.0, 2.0, 1.5, 0.05], [30, 5, 1, 4, 2, 1.5, 0]]),
                            np.array([4, 4]))
    img = render_boxes_comparison(pred, truth, DEFAULT_GRID, scores=np.array([0.9, 0.1]), score_threshold=0.5)
    assert img.ndim == 3 and img.shape[0] == 26 + 874
    # The low-score box at (30, 5) is not drawn: its edge pixel stays empty.
    u, v = 48 + int((50 - 6.0) * 8), 26 + 30 + int((50 - 30) * 8)
    assert tuple(img[v, u]) != (255, 80, 200)
    true_plan = np.array([[2.0 * k, 0.0, 0.0] for k in range(1, 7)])
    plan = render_plan_comparison(true_plan[:, :2] + 0.5, true_plan, np.ones(6, bool), command=2)
    assert plan.shape[0] == 26 + 30 + 600 + 44


def test_composite_has_what_the_pair_has():
    truth = _empty()
    truth[:, :, 2] = 11
    full = render_prediction(PredictionPair(
        "tok", occ_pred=truth, occ_true=truth,
        boxes_pred=boxes_from_array(np.zeros((0, 7))), boxes_true=boxes_from_array(np.zeros((0, 7))),
        plan_pred=np.zeros((6, 2)), plan_true=np.zeros((6, 3)), plan_valid=np.ones(6, bool), command=1))
    occ_only = render_prediction(PredictionPair("tok", occ_pred=truth, occ_true=truth))
    assert full.shape[0] > occ_only.shape[0] + 500
    with pytest.raises(ValueError):
        render_prediction(PredictionPair("tok", occ_pred=truth))


def test_future_comparison_and_detection_colours():
    from datatools.classes import OCC_COLORS
    from datatools.viz.compare import render_future_comparison
    from datatools.viz.palette import detection_to_occ
    from datatools.viz.sample import boxes_from_detections

    np.testing.assert_array_equal(detection_to_occ(np.array([0, 8, 9, -1])), [4, 7, 8, 0])  # car, ped, cone
    b = boxes_from_detections(np.zeros((2, 7)), np.array([1, 3]))
    np.testing.assert_array_equal(b.label, [10, 3])                                         # truck, bus
    truth = np.stack([_empty()] * 3)
    truth[:, 100:110, 100:110, 3] = 4
    pred = truth.copy()
    pred[1] = OCC_EMPTY
    img = render_future_comparison(pred, truth, np.array([1, 1, 0], bool))
    panel_w, panel_h = 34 + 200 + 8, 26 + 6 + 200 + 30
    assert img.shape[:2] == (26 + 2 * panel_h + 6, 3 * panel_w + 2 * 6)
    # Step T+2: the car (x, y in 0..5 m) is in the truth row, not in the prediction row.
    u = 1 * (panel_w + 6) + 34 + int((50 - 2.5) * 2)   # 1 px per 0.5 m voxel
    v = 26 + 26 + 6 + int((50 - 2.5) * 2)
    np.testing.assert_array_equal(img[v, u], OCC_COLORS[4])
    assert not (img[v + panel_h + 6, u] == OCC_COLORS[4]).all()
