"""The camera ablation's pieces on plain inputs: the donor choice, the camera gain and its verdict,
and the table rows (the end-to-end runs on real shards are in test_train_cli.py)."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.classes import OCC_EMPTY
from model.eval.ablation import (
    CAMERA_GAIN_THRESHOLD,
    AblationReport,
    DonorPlan,
    camera_gain,
    choose_donors,
    donor_keyframe,
)
from model.eval.evaluate import EvalReport, format_table
from model.eval.metrics.occupancy import occupancy_metrics
from model.eval.scores import PassMetrics


def test_each_scene_takes_the_next_scene_in_sorted_order_never_its_own():
    plan = choose_donors(["b", "c", "a", "b"])
    assert plan.donors == {"a": "b", "b": "c", "c": "a"} and plan.source == "evaluated split" and not plan.missing
    assert choose_donors(["c", "a", "b"]).donors == plan.donors                  # deterministic, order-free
    assert all(s != d for s, d in choose_donors([f"s{i}" for i in range(7)]).donors.items())
    assert choose_donors(["x", "y"], fallback=["t1"]).donors == {"x": "y", "y": "x"}   # no fallback needed


def test_a_single_scene_takes_its_donor_from_the_training_split():
    plan = choose_donors(["v"], fallback=["t2", "v", "t1"])
    assert plan.donors == {"v": "t1"} and plan.source == "training split"
    assert choose_donors(["t1"], fallback=["t1", "t0"]).donors == {"t1": "t0"}      # never itself
    none = choose_donors(["v"], fallback=["v"])
    assert none.donors == {} and "one scene" in none.missing
    assert choose_donors([]).missing and choose_donors(["v"]).donors == {}


def test_keyframe_k_takes_the_donors_keyframe_k_or_its_last():
    assert [donor_keyframe(k, 3) for k in range(5)] == [0, 1, 2, 2, 2]
    with pytest.raises(ValueError):
        donor_keyframe(0, 0)


def _occupancy(correct: int):
    """A 4 x 4 x 2 ground layer of which the first ``correct`` voxels are predicted."""
    gt = np.full((4, 4, 2), OCC_EMPTY, np.uint8)
    gt[:, :, 0] = 11
    pred = np.full_like(gt, OCC_EMPTY)
    i, j = np.unravel_index(np.arange(correct), (4, 4))
    pred[i, j, 0] = 11
    return occupancy_metrics(pred, gt)


def _metrics(correct: int) -> PassMetrics:
    occ = _occupancy(correct)
    return PassMetrics(None, occ, occ, None, None, None, {"occupancy": 1, "camera_mask": 1})


def _report(model: int, swapped: int, blank: int) -> EvalReport:
    m, s, b = _metrics(model), _metrics(swapped), _metrics(blank)
    ablations = AblationReport(s, b, DonorPlan({"a": "b", "b": "a"}, "evaluated split"), camera_gain(m, s),
                               camera_gain(m, b))
    return EvalReport("ck", 10, 2, None, m.occupancy_all, m.occupancy_camera, None, None, None, m.counts,
                      None, ablations)


def test_camera_gain_is_the_model_minus_the_ablation_and_flags_a_model_blind_to_its_cameras():
    seeing = _report(model=16, swapped=8, blank=4)
    g = seeing.ablations.swapped_gain
    assert g.occupancy_iou == pytest.approx(1.0 - 0.5) and g.camera_miou == pytest.approx(1.0 - 0.5)
    assert g.per_class["driveable_surface"] == pytest.approx(0.5) and g.detection_map is None
    assert seeing.ablations.blank_gain.occupancy_iou == pytest.approx(1.0 - 0.25)
    assert seeing.ablations.not_using_cameras is False
    blind = _report(model=16, swapped=16, blank=4)
    assert blind.ablations.not_using_cameras is True and blind.ablations.swapped_gain.occupancy_iou == 0.0
    assert CAMERA_GAIN_THRESHOLD == pytest.approx(0.005)
    doc = blind.to_dict()["ablations"]
    assert set(doc) >= {"swapped_images", "blank_images", "donors", "camera_gain", "not_using_cameras"}
    assert doc["swapped_images"]["occupancy"]["all"]["iou"] == pytest.approx(1.0)
    assert doc["camera_gain"]["blank_images"]["occupancy"]["all"]["iou"] == pytest.approx(0.75)
    assert doc["not_using_cameras"] is True and doc["donors"]["scenes"] == {"a": "b", "b": "a"}


def test_the_table_shows_the_ablation_rows_and_what_the_cameras_gave():
    lines = format_table(_report(model=16, swapped=8, blank=4)).splitlines()
    occ = next(i for i, x in enumerate(lines) if x.startswith("occupancy (all voxels)"))
    assert lines[occ + 1].strip().startswith("swapped images") and "IoU  50.00 %" in lines[occ + 1]
    assert lines[occ + 2].strip().startswith("blank images") and "IoU  25.00 %" in lines[occ + 2]
    gain = next(i for i, x in enumerate(lines) if x.startswith("what the cameras gave"))
    assert lines[gain + 2].split()[:4] == ["swapped", "images", "+50.00", "+50.00"]
    assert lines[gain + 3].split()[:4] == ["blank", "images", "+75.00", "+75.00"]
    assert "not using its cameras" not in "\n".join(lines)
    blind = format_table(_report(model=16, swapped=16, blank=4))
    assert "swapped images            mIoU 100.00 %   IoU 100.00 %  << not using its cameras" in blind
    assert "<< not using its cameras: swapped images within 0.5 points" in blind
