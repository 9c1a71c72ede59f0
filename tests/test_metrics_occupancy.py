"""Occupancy mIoU / IoU and 4D forecasting metrics on hand-built grids with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.classes import OCC_EMPTY
from model.eval.metrics.forecasting import ForecastAccumulator
from model.eval.metrics.occupancy import OccupancyAccumulator, occupancy_metrics

EMPTY, CAR, ROAD = OCC_EMPTY, 4, 11


def _scene() -> np.ndarray:
    """A 40 x 20 x 4 grid: road on the floor, a 10-voxel-long car block, empty elsewhere."""
    g = np.full((40, 20, 4), EMPTY, np.int64)
    g[:, :, 0] = ROAD
    g[10:20, 0:10, 1:3] = CAR
    return g


def test_identical_occupancy_gives_one():
    res = occupancy_metrics(_scene(), _scene())
    assert res.miou == 1.0 and res.iou == 1.0
    assert res.per_class["car"] == 1.0 and res.per_class["driveable_surface"] == 1.0
    assert np.isnan(res.per_class["bus"])  # absent from both: no IoU, left out of the mean


def test_shifted_block_gives_the_known_iou():
    gt = np.full((40, 20, 4), EMPTY, np.int64)
    gt[10:20, 0:10, 0:2] = CAR
    pred = np.roll(gt, 5, axis=0)  # overlap 5 of 10 voxels along x: IoU = 5 / 15
    res = occupancy_metrics(pred, gt)
    assert res.per_class["car"] == pytest.approx(1 / 3)
    assert res.iou == pytest.approx(1 / 3)
    assert res.miou == pytest.approx(1 / 3)


def test_wrong_class_keeps_geometry_and_loses_semantics():
    gt = _scene()
    pred = gt.copy()
    pred[pred == CAR] = 3  # bus instead of car
    res = occupancy_metrics(pred, gt)
    assert res.iou == 1.0
    assert res.per_class["car"] == 0.0 and res.per_class["bus"] == 0.0
    assert res.miou == pytest.approx(1 / 3)  # road 1, car 0, bus 0


def test_noise_is_ignored_and_unknown_class_counts_for_geometry_only():
    gt = _scene()
    pred = gt.copy()
    pred[0:5] = CAR  # wrong where the GT says noise: ignored
    gt[0:5] = 0
    gt[30:35, :, 0] = 255  # occupied, class unknown; the prediction says road there
    res = occupancy_metrics(pred, gt)
    assert res.miou == 1.0 and res.iou == 1.0
    pred[30:35, :, 0] = EMPTY  # now geometry misses them, semantics still does not see them
    res = occupancy_metrics(pred, gt)
    assert res.miou == 1.0 and res.iou < 1.0


def test_mask_restricts_the_evaluation():
    gt = _scene()
    pred = gt.copy()
    pred[:, 10:] = EMPTY  # wrong on the right half
    mask = np.zeros(gt.shape, bool)
    mask[:, :10] = True
    assert occupancy_metrics(pred, gt, mask).miou == 1.0
    assert occupancy_metrics(pred, gt).miou < 1.0


def test_counts_are_summed_over_samples_before_the_ratio():
    acc = OccupancyAccumulator()
    big = _scene()
    acc.add(big, big)  # 100 car voxels right
    small_gt = np.full((4, 4, 2), EMPTY, np.int64)
    small_gt[0, 0, 0] = CAR
    acc.add(np.full_like(small_gt, EMPTY), small_gt)  # 1 car voxel missed
    assert acc.result().per_class["car"] == pytest.approx(200 / 201)


def test_forecasting_reads_steps_two_four_six_and_averages_them():
    gt = np.full((6, 40, 20, 4), EMPTY, np.int64)
    gt[:, 10:20, 0:10, 0:2] = CAR
    pred = gt.copy()
    pred[3] = np.roll(gt[3], 5, axis=0)  # 2 s: IoU 1/3
    pred[5] = EMPTY  # 3 s: nothing predicted, IoU 0
    pred[0] = EMPTY  # 0.5 s is not a reported horizon
    acc = ForecastAccumulator()
    acc.add(pred, gt, np.ones(6, bool))
    res = acc.result()
    assert res.miou == pytest.approx({"1s": 1.0, "2s": 1 / 3, "3s": 0.0, "mean": 4 / 9})
    assert res.iou == pytest.approx({"1s": 1.0, "2s": 1 / 3, "3s": 0.0, "mean": 4 / 9})


def test_forecasting_skips_invalid_future_steps():
    gt = np.full((6, 8, 8, 2), EMPTY, np.int64)
    gt[:, 2:4, 2:4, 0] = CAR
    acc = ForecastAccumulator()
    acc.add(gt.copy(), gt, np.array([True, True, True, True, False, False]))
    res = acc.result()
    assert res.num_samples == {"1s": 1, "2s": 1, "3s": 0}
    assert res.miou["1s"] == 1.0 and np.isnan(res.miou["3s"])
