"""Vector-map average precision at Chamfer-distance thresholds (MapTR's protocol).

Per class (divider, ped_crossing, boundary) and threshold tau in {0.5, 1.0, 1.5} m:

1. Every predicted and GT polyline is resampled to 100 points evenly spaced along its arc length,
   so the distance does not depend on how many vertices a line was drawn with.
2. Chamfer distance between a prediction P and a GT G: the mean over P's points of the distance to
   the nearest point of G, and the same from G to P, averaged.
3. Predictions of all samples, sorted by descending score, are matched greedily: a prediction is a
   true positive when its nearest GT (in Chamfer distance, same sample, same class) lies within tau
   and that GT is not taken yet; otherwise it is a false positive.
4. AP is the area under the precision-recall curve after making precision monotone (the "area"
   mode of VOC-style AP that MapTR uses).

mAP is the mean over classes of the per-class AP averaged over the three thresholds. Coordinates
are metres in the keyframe's ego frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.distance import cdist

from datatools.classes import MAP_CLASSES

__all__ = ["CHAMFER_THRESHOLDS", "NUM_EVAL_POINTS", "resample_polyline", "chamfer_distance",
           "average_precision", "MapAPResult", "MapAPAccumulator"]

CHAMFER_THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 1.5)
"""Chamfer thresholds in metres."""
NUM_EVAL_POINTS = 100
"""Points per polyline after resampling."""


def resample_polyline(points: np.ndarray, num: int = NUM_EVAL_POINTS) -> np.ndarray:
    """Resample a polyline to ``num`` points evenly spaced along its arc length.

    Args:
        points: ``(P, 2)`` vertices, metres.
        num: points wanted.
    Returns:
        ``(num, 2)`` float64; a degenerate (zero-length) line repeats its first vertex.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0:
        return np.repeat(pts[:1], num, axis=0)
    t = np.linspace(0.0, arc[-1], num)
    return np.stack([np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])], axis=1)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric Chamfer distance between two sets of resampled polylines.

    Args:
        a: ``(A, N, 2)`` metres.
        b: ``(B, M, 2)`` metres.
    Returns:
        ``(A, B)`` float64 metres: the mean of the two directed mean-nearest-point distances.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    out = np.empty((len(a), len(b)))
    flat_b = b.reshape(-1, 2)
    for i in range(len(a)):
        # One prediction at a time keeps memory at N x (B * M) for any number of lines.
        d = cdist(a[i], flat_b).reshape(a.shape[1], len(b), b.shape[1]).transpose(1, 0, 2)  # (B, N, M)
        out[i] = 0.5 * (d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1))
    return out


def average_precision(tp: np.ndarray, num_gt: int) -> float:
    """Area-mode AP of predictions already sorted by descending score.

    Args:
        tp: ``(P,)`` bool true-positive flags in score order.
        num_gt: number of GT instances.
    Returns:
        AP in ``[0, 1]``; 0 when there are predictions but no GT or no predictions at all, NaN when
        there is neither GT nor prediction.
    """
    tp = np.asarray(tp, bool)
    if num_gt == 0:
        return float("nan") if len(tp) == 0 else 0.0
    if len(tp) == 0:
        return 0.0
    ctp = np.cumsum(tp)
    recall = ctp / num_gt
    precision = ctp / np.arange(1, len(tp) + 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


@dataclass(frozen=True)
class MapAPResult:
    """Map AP. ``ap[class][threshold]`` with threshold keys ``"0.5"``, ``"1.0"``, ``"1.5"``.

    Attributes:
        ap: per class and threshold.
        class_ap: per class, mean over thresholds.
        map: mean of ``class_ap`` over classes with GT (NaN when none has).
        num_gt: GT instances per class.
    """

    ap: dict[str, dict[str, float]]
    class_ap: dict[str, float]
    map: float
    num_gt: dict[str, int]

    def to_dict(self) -> dict:
        return {"ap": self.ap, "class_ap": self.class_ap, "mAP": self.map, "num_gt": self.num_gt}


@dataclass
class MapAPAccumulator:
    """Collects per-sample matches; :meth:`result` computes AP over all samples."""

    # Per class and threshold: list of (score, is_tp) of every prediction seen.
    _scored: dict = field(default_factory=lambda: {c: {t: [] for t in CHAMFER_THRESHOLDS}
                                                   for c in range(len(MAP_CLASSES))})
    _num_gt: dict = field(default_factory=lambda: dict.fromkeys(range(len(MAP_CLASSES)), 0))

    def add(self, pred_lines: np.ndarray, pred_labels: np.ndarray, pred_scores: np.ndarray,
            gt_lines: np.ndarray, gt_labels: np.ndarray) -> None:
        """Add one sample.

        Args:
            pred_lines: ``(P, K, 2)`` predicted polylines, metres, ego frame.
            pred_labels: ``(P,)`` int index into ``MAP_CLASSES``.
            pred_scores: ``(P,)`` float confidence.
            gt_lines: ``(G, K', 2)`` GT polylines.
            gt_labels: ``(G,)`` int index into ``MAP_CLASSES`` (negative entries are padding).
        """
        pred_labels = np.asarray(pred_labels).reshape(-1)
        pred_scores = np.asarray(pred_scores, np.float64).reshape(-1)
        gt_labels = np.asarray(gt_labels).reshape(-1)
        for c in range(len(MAP_CLASSES)):
            p_sel = np.flatnonzero(pred_labels == c)
            g_sel = np.flatnonzero(gt_labels == c)
            self._num_gt[c] += len(g_sel)
            if len(p_sel) == 0:
                continue
            p = np.stack([resample_polyline(pred_lines[i]) for i in p_sel])
            g = (np.stack([resample_polyline(gt_lines[i]) for i in g_sel]) if len(g_sel)
                 else np.zeros((0, NUM_EVAL_POINTS, 2)))
            dist = chamfer_distance(p, g)
            order = np.argsort(-pred_scores[p_sel], kind="stable")
            for thr in CHAMFER_THRESHOLDS:
                taken = np.zeros(len(g_sel), bool)
                for i in order:
                    hit = False
                    if len(g_sel):
                        j = int(np.argmin(dist[i]))
                        if dist[i, j] <= thr and not taken[j]:
                            taken[j] = True
                            hit = True
                    self._scored[c][thr].append((float(pred_scores[p_sel[i]]), hit))

    def result(self) -> MapAPResult:
        """AP over every sample added so far."""
        ap: dict[str, dict[str, float]] = {}
        class_ap: dict[str, float] = {}
        for c, name in enumerate(MAP_CLASSES):
            ap[name] = {}
            for thr in CHAMFER_THRESHOLDS:
                scored = self._scored[c][thr]
                order = sorted(range(len(scored)), key=lambda i: -scored[i][0])
                tp = np.array([scored[i][1] for i in order], bool)
                ap[name][str(thr)] = average_precision(tp, self._num_gt[c])
            class_ap[name] = float(np.mean(list(ap[name].values())))
        with_gt = [class_ap[n] for c, n in enumerate(MAP_CLASSES) if self._num_gt[c] > 0]
        return MapAPResult(ap=ap, class_ap=class_ap, map=float(np.mean(with_gt)) if with_gt else float("nan"),
                           num_gt={n: self._num_gt[c] for c, n in enumerate(MAP_CLASSES)})
