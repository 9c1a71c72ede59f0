"""3D detection mAP and NDS through the nuScenes devkit's detection evaluation.

The matching, AP and TP-error computations are the devkit's own (``nuscenes.eval.detection.algo``:
``accumulate``, ``calc_ap``, ``calc_tp``, and ``DetectionMetrics`` for mAP / NDS) under the
``detection_cvpr_2019`` configuration. What this module adds is the part the devkit ties to its
official splits: ``DetectionEval`` insists on a split name that matches the dataroot's version, so
for a custom dataroot (the synthetic world, a subset) the GT is built here from the devkit's own
loader for a list of sample tokens (``load_gt_of_sample_tokens``), with the devkit's distance,
point-count and bike-rack filters, and the evaluation loop of ``DetectionEval.evaluate`` is run on it.

Predictions come in the keyframe's ego frame (as the model outputs them) and are moved to the
global frame with the keyframe's LiDAR ego pose. The model predicts no attribute, so each box gets
the attribute its class and speed imply (moving above 0.2 m/s), the usual practice for camera
detectors evaluated on nuScenes.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from datatools.classes import DETECTION_CLASSES
from datatools.geometry import matrix_to_yaw, transform_from_pose, yaw_to_quaternion

__all__ = ["DetectionPrediction", "DetectionResult", "default_attribute", "evaluate_eval_boxes",
           "prediction_eval_boxes", "evaluate_detection_with_dataroot", "evaluate_detection_from_arrays"]

_MOVING_SPEED = 0.2  # m/s


@dataclass(frozen=True)
class DetectionPrediction:
    """Detections of one keyframe, ego frame.

    Attributes:
        boxes: ``(N, 7)`` float ``[x, y, z, l, w, h, yaw]`` metres / radians.
        velocity: ``(N, 2)`` float m/s in the ego frame.
        labels: ``(N,)`` int index into ``DETECTION_CLASSES``.
        scores: ``(N,)`` float in ``[0, 1]``.
    """

    boxes: np.ndarray
    velocity: np.ndarray
    labels: np.ndarray
    scores: np.ndarray


@dataclass(frozen=True)
class DetectionResult:
    """Detection metrics (the devkit's definitions).

    Attributes:
        map: mean AP over the 10 classes and 4 centre-distance thresholds.
        nds: nuScenes detection score.
        class_ap: per class, mean over thresholds.
        tp_errors: mean TP errors over the 10 classes (``trans_err``, ``scale_err``, ``orient_err``,
            ``vel_err``, ``attr_err``; the devkit counts a class without matches as error 1).
        class_tp_errors: the same per class (NaN where undefined: cone heading, barrier velocity...).
        gt_source: ``"dataroot"`` (devkit GT with all its filters) or ``"arrays"`` (GT from labels, no bike-rack filter).
        num_samples: keyframes evaluated.
    """

    map: float
    nds: float
    class_ap: dict[str, float]
    tp_errors: dict[str, float]
    class_tp_errors: dict[str, dict[str, float]]
    gt_source: str
    num_samples: int

    def to_dict(self) -> dict:
        return {"mAP": self.map, "NDS": self.nds, "class_ap": self.class_ap, "tp_errors": self.tp_errors,
                "class_tp_errors": self.class_tp_errors, "gt_source": self.gt_source, "num_samples": self.num_samples}


def default_attribute(detection_name: str, speed: float) -> str:
    """The nuScenes attribute implied by a class and its speed (m/s); ``""`` for barriers and cones."""
    moving = speed > _MOVING_SPEED
    if detection_name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
        return "vehicle.moving" if moving else "vehicle.parked"
    if detection_name in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if detection_name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""


def _config():
    from nuscenes.eval.common.config import config_factory

    return config_factory("detection_cvpr_2019")


def _detection_box(token: str, box: np.ndarray, velocity: np.ndarray, label: int, score: float,
                   global_from_ego: np.ndarray, num_pts: int = -1):
    """One ego-frame box ``[x, y, z, l, w, h, yaw]`` as a devkit ``DetectionBox`` in the target frame."""
    from nuscenes.eval.detection.data_classes import DetectionBox

    x, y, z, length, width, height, yaw = (float(v) for v in box)
    r = global_from_ego[:3, :3]
    center = r @ np.array([x, y, z]) + global_from_ego[:3, 3]
    vel = r @ np.array([float(velocity[0]), float(velocity[1]), 0.0])
    name = DETECTION_CLASSES[label]
    return DetectionBox(
        sample_token=token, translation=tuple(center.tolist()), size=(width, length, height),
        # Headings compose about +z only, as exactly the inverse of the labels' global -> ego step
        # (Boxes3D.transformed adds the heading of ego_from_global), so the ego poses' slight roll
        # and pitch neither tilt the boxes nor bias the orientation error.
        rotation=tuple(yaw_to_quaternion(yaw - matrix_to_yaw(r.T)).tolist()),
        velocity=(float(vel[0]), float(vel[1])), ego_translation=(x, y, z), num_pts=num_pts,
        detection_name=name, detection_score=score,
        attribute_name=default_attribute(name, float(np.hypot(velocity[0], velocity[1]))))


def prediction_eval_boxes(preds: Mapping[str, DetectionPrediction], global_from_ego: Mapping[str, np.ndarray],
                          max_boxes: int = 500):
    """Predictions as the devkit's ``EvalBoxes`` of ``DetectionBox`` in the frame of ``global_from_ego``.

    Args:
        preds: sample token -> ego-frame detections.
        global_from_ego: sample token -> ``(4, 4)`` transform into the evaluation frame (the
            identity keeps the ego frame).
        max_boxes: the devkit's per-sample limit; the highest scores are kept.
    Returns:
        ``nuscenes.eval.common.data_classes.EvalBoxes``; ``ego_translation`` is the ego-frame centre.
    """
    from nuscenes.eval.common.data_classes import EvalBoxes

    out = EvalBoxes()
    for token, p in preds.items():
        t = np.asarray(global_from_ego[token], np.float64)
        keep = np.argsort(-np.asarray(p.scores, np.float64), kind="stable")[:max_boxes]
        out.add_boxes(token, [_detection_box(token, p.boxes[i], p.velocity[i], int(p.labels[i]),
                                             float(p.scores[i]), t) for i in keep if p.labels[i] >= 0])
    return out


def evaluate_eval_boxes(gt, pred, gt_source: str) -> DetectionResult:
    """The devkit's evaluation loop (as ``DetectionEval.evaluate``) on already filtered boxes.

    Args:
        gt, pred: ``EvalBoxes`` over the same sample tokens (samples missing from ``pred`` get no
            predictions).
        gt_source: recorded in the result.
    """
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionMetricDataList, DetectionMetrics

    cfg = _config()
    full_pred = EvalBoxes()
    for token in gt.sample_tokens:
        full_pred.add_boxes(token, pred[token] if token in pred.sample_tokens else [])
    mdl = DetectionMetricDataList()
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            mdl.set(name, th, accumulate(gt, full_pred, name, cfg.dist_fcn_callable, th))
    metrics = DetectionMetrics(cfg)
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            metrics.add_label_ap(name, th, calc_ap(mdl[(name, th)], cfg.min_recall, cfg.min_precision))
        for metric in TP_METRICS:
            # The devkit leaves out errors that are undefined for a class (cones have no heading,
            # barriers and cones no velocity or attribute).
            undefined = ((name == "traffic_cone" and metric in ("attr_err", "vel_err", "orient_err"))
                         or (name == "barrier" and metric in ("attr_err", "vel_err")))
            tp = np.nan if undefined else calc_tp(mdl[(name, cfg.dist_th_tp)], cfg.min_recall, metric)
            metrics.add_label_tp(name, metric, tp)
    return DetectionResult(map=float(metrics.mean_ap), nds=float(metrics.nd_score),
                           class_ap={k: float(v) for k, v in metrics.mean_dist_aps.items()},
                           tp_errors={k: float(v) for k, v in metrics.tp_errors.items()},
                           class_tp_errors={n: {m: float(metrics.get_label_tp(n, m)) for m in TP_METRICS}
                                            for n in cfg.class_names},
                           gt_source=gt_source, num_samples=len(gt.sample_tokens))


def evaluate_detection_with_dataroot(preds: Mapping[str, DetectionPrediction], dataroot: Path | str,
                                     version: str, nusc=None) -> DetectionResult:
    """mAP / NDS of ego-frame predictions against the devkit's GT of the same keyframes.

    Args:
        preds: sample token -> detections (every evaluated keyframe, possibly with no boxes).
        dataroot, version: the nuScenes-format dataroot the keyframes come from.
        nusc: an already loaded ``NuScenes`` of that dataroot (optional, saves loading it again).
    """
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens
    from nuscenes.eval.detection.data_classes import DetectionBox

    if nusc is None:
        from nuscenes.nuscenes import NuScenes

        with contextlib.redirect_stdout(io.StringIO()):
            nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    tokens = list(preds)
    global_from_ego = {}
    for token in tokens:
        sd = nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        global_from_ego[token] = transform_from_pose(pose["rotation"], pose["translation"])
    cfg = _config()
    with contextlib.redirect_stdout(io.StringIO()):
        gt = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=False)
        gt = add_center_dist(nusc, gt)
        gt = filter_eval_boxes(nusc, gt, cfg.class_range, verbose=False)
        pred = add_center_dist(nusc, prediction_eval_boxes(preds, global_from_ego, cfg.max_boxes_per_sample))
        pred = filter_eval_boxes(nusc, pred, cfg.class_range, verbose=False)
    return evaluate_eval_boxes(gt, pred, "dataroot")


def evaluate_detection_from_arrays(preds: Mapping[str, DetectionPrediction],
                                   gt: Mapping[str, DetectionPrediction],
                                   num_points: Optional[Mapping[str, np.ndarray]] = None) -> DetectionResult:
    """mAP / NDS against GT given as arrays in the ego frame (e.g. from shards), no dataroot needed.

    The devkit's algorithm runs in the ego frame (every quantity it measures is invariant to a rigid
    motion); its distance filter uses the ego-frame centre, its point filter ``num_points`` (GT
    boxes with 0 points are dropped), and its bike-rack filter, which needs the racks' boxes, is
    not applied. GT attributes are unknown, so they follow the same speed rule as predictions.

    Args:
        preds: sample token -> detections.
        gt: sample token -> GT boxes (``scores`` ignored); labels ``-1`` are skipped.
        num_points: sample token -> ``(N,)`` LiDAR points per GT box (optional).
    """
    from nuscenes.eval.common.data_classes import EvalBoxes

    cfg = _config()
    eye = np.eye(4)
    gt_boxes = EvalBoxes()
    for token, g in gt.items():
        pts = np.full(len(g.labels), -1) if num_points is None else np.asarray(num_points[token])
        gt_boxes.add_boxes(token, [_detection_box(token, g.boxes[i], g.velocity[i], int(g.labels[i]), -1.0, eye,
                                                  int(pts[i]))
                                   for i in range(len(g.labels)) if g.labels[i] >= 0])
    pred_boxes = prediction_eval_boxes({t: preds[t] for t in gt if t in preds}, dict.fromkeys(gt, eye),
                                       cfg.max_boxes_per_sample)
    for boxes in (gt_boxes, pred_boxes):
        for token in boxes.sample_tokens:
            boxes.boxes[token] = [b for b in boxes[token] if b.ego_dist < cfg.class_range[b.detection_name]
                                  and b.num_pts != 0]
    return evaluate_eval_boxes(gt_boxes, pred_boxes, "arrays")
