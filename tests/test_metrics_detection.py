"""Detection mAP / NDS through the devkit's algorithm, on hand-built boxes and on real nuScenes GT."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from datatools.classes import DETECTION_CLASSES
from datatools.geometry import invert_transform, quaternion_to_yaw, transform_from_pose
from model.eval.metrics.detection import (
    DetectionPrediction,
    evaluate_detection_from_arrays,
    evaluate_detection_with_dataroot,
)


def _gt_every_class() -> dict[str, DetectionPrediction]:
    """Two keyframes, one box of each of the 10 classes on a ring 15 m around the ego."""
    out = {}
    for s in range(2):
        n = len(DETECTION_CLASSES)
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.1 * s
        boxes = np.stack([15 * np.cos(ang), 15 * np.sin(ang), np.zeros(n), np.full(n, 4.0), np.full(n, 2.0),
                          np.full(n, 1.5), ang], axis=1)
        vel = np.stack([np.full(n, 1.0), np.zeros(n)], axis=1)
        out[f"tok{s}"] = DetectionPrediction(boxes, vel, np.arange(n), np.ones(n))
    return out


def test_perfect_predictions_score_one():
    gt = _gt_every_class()
    res = evaluate_detection_from_arrays(gt, gt)
    assert res.map == pytest.approx(1.0)
    assert res.nds == pytest.approx(1.0)
    assert res.tp_errors["trans_err"] == pytest.approx(0.0, abs=1e-9)


def test_a_shift_of_one_and_a_half_metres_fails_the_two_tight_thresholds():
    gt = _gt_every_class()
    shifted = {t: DetectionPrediction(g.boxes + np.array([1.5, 0, 0, 0, 0, 0, 0]), g.velocity, g.labels, g.scores)
               for t, g in gt.items()}
    res = evaluate_detection_from_arrays(shifted, gt)
    # Matched at 2 m and 4 m, missed at 0.5 m and 1 m: AP 0.5 per class.
    assert res.map == pytest.approx(0.5)
    assert res.tp_errors["trans_err"] == pytest.approx(1.5)
    # NDS = (5 mAP + sum of TP scores) / 10, translation score max(0, 1 - 1.5) = 0, the others 1.
    assert res.nds == pytest.approx((5 * 0.5 + 0 + 4) / 10)


def test_missing_classes_count_as_zero_ap_and_far_boxes_are_filtered():
    gt = _gt_every_class()
    only_cars = {t: DetectionPrediction(g.boxes[:1], g.velocity[:1], g.labels[:1], g.scores[:1]) for t, g in gt.items()}
    far = {t: DetectionPrediction(g.boxes[:1] * np.array([10, 10, 1, 1, 1, 1, 1]), g.velocity[:1], g.labels[:1],
                                  g.scores[:1]) for t, g in gt.items()}
    assert evaluate_detection_from_arrays(only_cars, only_cars).map == pytest.approx(0.1)
    assert evaluate_detection_from_arrays(far, far).map == 0.0  # beyond the car's 50 m range


@pytest.mark.slow
def test_real_nuscenes_gt_round_trips_through_the_ego_frame(realdata_dir):
    """Predictions equal to the real GT, handed over in the ego frame, give AP 1 for every class present."""
    from nuscenes.nuscenes import NuScenes

    root = realdata_dir / "nuscenes-sequence"
    with contextlib.redirect_stdout(io.StringIO()):
        nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    from nuscenes.eval.detection.utils import category_to_detection_name

    preds, present = {}, set()
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        ego_from_global = invert_transform(transform_from_pose(pose["rotation"], pose["translation"]))
        boxes, vels, labels = [], [], []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue  # the devkit drops GT without points; predicting them would be false positives
            center = ego_from_global[:3, :3] @ np.array(ann["translation"]) + ego_from_global[:3, 3]
            yaw = quaternion_to_yaw(ann["rotation"]) + np.arctan2(ego_from_global[1, 0], ego_from_global[0, 0])
            v = np.nan_to_num(nusc.box_velocity(ann_token))
            v = ego_from_global[:3, :3] @ v
            w, length, h = ann["size"]
            boxes.append([*center, length, w, h, yaw])
            vels.append(v[:2])
            labels.append(DETECTION_CLASSES.index(name))
            if np.hypot(*center[:2]) < 30:
                present.add(name)
        preds[sample["token"]] = DetectionPrediction(np.array(boxes), np.array(vels), np.array(labels),
                                                     np.ones(len(labels)))
    res = evaluate_detection_with_dataroot(preds, root, "v1.0-mini", nusc=nusc)
    assert res.gt_source == "dataroot" and res.num_samples == len(nusc.sample)
    for name in present:
        assert res.class_ap[name] == pytest.approx(1.0), name
    assert res.map == pytest.approx(len([c for c in DETECTION_CLASSES if res.class_ap[c] > 0]) / 10)
    assert res.map >= len(present) / 10
    for name in present:
        errors = res.class_tp_errors[name]
        assert errors["trans_err"] == pytest.approx(0.0, abs=1e-6) and errors["scale_err"] == pytest.approx(0.0, abs=1e-6)
        if name != "traffic_cone":
            assert errors["orient_err"] == pytest.approx(0.0, abs=1e-6)
