"""Prediction versus truth pictures, for evaluation (``gaussianad-eval --render N``) and TensorBoard.

Three pictures and one composite, each an ``(H, W, 3)`` uint8 RGB array (TensorBoard:
``writer.add_image(tag, img, step, dataformats="HWC")``; files: :func:`write_png`):

- :func:`render_occupancy_comparison`: truth | prediction | per-column error map (BEV);
- :func:`render_boxes_comparison`: true and predicted boxes over one BEV;
- :func:`render_plan_comparison`: planned versus true ego trajectory, with per-waypoint L2;
- :func:`render_prediction`: all of those that a :class:`PredictionPair` has, in one picture.

The error map follows the metric convention (docs/design.md): truth 0 (noise) is ignored, a predicted 0
counts as empty, truth 255 (occupied, class unknown) counts for geometry only, and voxels outside
the optional mask are ignored. Captions with the metric numbers come from the caller, which has
them from :mod:`model.eval.metrics`; nothing here recomputes a metric.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from datatools.boxes import Boxes3D
from datatools.classes import OCC_EMPTY, OCC_NOISE
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.supervision import OCC_UNKNOWN
from datatools.viz.bev import draw_boxes, draw_ego, grid_plot, occupancy_plot
from datatools.viz.bev_view import BevView
from datatools.viz.legend import hstack, legend_panel, put_text, titled, vstack
from datatools.viz.palette import EMPTY_COLOR, FUTURE_COLOR, PLAN_COLOR, occupancy_legend_entries
from datatools.viz.sample import EgoMotion

__all__ = [
    "ERROR_COLORS", "occupancy_errors", "render_occupancy_comparison", "render_boxes_comparison",
    "render_plan_comparison", "render_future_comparison", "PredictionPair", "render_prediction",
]

ERROR_COLORS: dict[str, tuple[int, int, int]] = {
    "correct": (40, 170, 70),
    "wrong class": (240, 200, 0),
    "false occupied": (230, 40, 40),
    "missed": (50, 120, 255),
}
"""Colour per error kind in the occupancy error map."""

_TRUE_BOX = (60, 255, 120)
_PRED_BOX = (255, 80, 200)


def occupancy_errors(pred: np.ndarray, truth: np.ndarray, mask: Optional[np.ndarray] = None) -> dict[str, np.ndarray]:
    """Per-column counts of each error kind.

    Args:
        pred, truth: ``(X, Y, Z)`` uint8 occupancy ids.
        mask: ``(X, Y, Z)`` 0/1, voxels to judge (None: all).
    Returns:
        ``{kind: (X, Y) int64 voxel count}`` for the kinds of :data:`ERROR_COLORS`.
    """
    judged = truth != OCC_NOISE
    if mask is not None:
        judged &= np.asarray(mask, bool)
    t_occ = truth != OCC_EMPTY
    p_occ = (pred != OCC_EMPTY) & (pred != OCC_NOISE)
    known = (truth != OCC_UNKNOWN)
    both = judged & t_occ & p_occ
    return {
        "correct": (both & ((pred == truth) | ~known)).sum(axis=2),
        "wrong class": (both & known & (pred != truth)).sum(axis=2),
        "false occupied": (judged & ~t_occ & p_occ).sum(axis=2),
        "missed": (judged & t_occ & ~p_occ).sum(axis=2),
    }


def _error_plot(view: BevView, grid: GridSpec, errors: dict[str, np.ndarray]) -> np.ndarray:
    """Each column in the colour of its most frequent error kind (correct only if nothing is wrong)."""
    kinds = list(ERROR_COLORS)
    stack = np.stack([errors[k] for k in kinds], axis=-1)   # (X, Y, 4)
    wrong = stack[..., 1:]
    kind = np.where(wrong.sum(axis=-1) > 0, 1 + np.argmax(wrong, axis=-1), 0)
    colors = np.asarray([ERROR_COLORS[k] for k in kinds], np.uint8)
    rgb = colors[kind]
    rgb[stack.sum(axis=-1) == 0] = EMPTY_COLOR
    return grid_plot(view, grid, rgb, np.asarray(EMPTY_COLOR, np.uint8))


def render_occupancy_comparison(pred: np.ndarray, truth: np.ndarray, grid: GridSpec = DEFAULT_GRID,
                                mask: Optional[np.ndarray] = None, pixels_per_voxel: int = 2,
                                caption: str = "") -> np.ndarray:
    """Truth, prediction and error map side by side, BEV (top-most voxel per column), with legends.

    Args:
        pred, truth: ``(X, Y, Z)`` uint8 occupancy ids on ``grid`` (keyframe ego frame).
        mask: optional ``(X, Y, Z)`` 0/1 evaluation mask (e.g. ``mask_camera``): voxels outside it are
            hidden in all three panels, so the picture shows what the metric scores.
        caption: text under the title, e.g. ``"IoU 41.2  mIoU 20.3"`` from the evaluator.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    pred = np.asarray(pred, np.uint8)
    truth = np.asarray(truth, np.uint8)
    if pred.shape != truth.shape or pred.shape != grid.shape:
        raise ValueError(f"prediction {pred.shape} and truth {truth.shape} must both have the grid's shape {grid.shape}")
    if mask is not None:
        m = np.asarray(mask, bool)
        pred = np.where(m, pred, OCC_EMPTY).astype(np.uint8)
        truth_shown = np.where(m, truth, OCC_EMPTY).astype(np.uint8)
    else:
        truth_shown = truth
    view = BevView.for_grid(grid, pixels_per_voxel, margin=(34, 6, 8, 30))
    panels = []
    for name, sem in (("truth", truth_shown), ("prediction", pred)):
        img = view.canvas()
        view.paste_plot(img, occupancy_plot(view, grid, sem))
        draw_ego(img, view, None)
        view.draw_axes(img, tick=25.0)
        panels.append(titled(img, name, scale=0.5))
    errors = occupancy_errors(pred, truth, mask)
    img = view.canvas()
    view.paste_plot(img, _error_plot(view, grid, errors))
    view.draw_axes(img, tick=25.0)
    panels.append(titled(img, "error (per column, most frequent)", scale=0.5))
    totals = [(f"{k}  {int(errors[k].sum())}", c) for k, c in ERROR_COLORS.items()]
    legends = vstack([legend_panel(occupancy_legend_entries(), title="class"),
                      legend_panel(totals, title="voxels")])
    title = "occupancy: truth vs prediction" + (" (inside mask)" if mask is not None else "")
    out = hstack([*panels, legends])
    return titled(titled(out, caption, scale=0.45), title) if caption else titled(out, title)


def render_boxes_comparison(pred: Boxes3D, truth: Boxes3D, grid: GridSpec = DEFAULT_GRID,
                            scores: Optional[np.ndarray] = None, score_threshold: float = 0.0,
                            semantics: Optional[np.ndarray] = None, view: Optional[BevView] = None,
                            caption: str = "") -> np.ndarray:
    """True boxes (green, filled in class colour) and predicted boxes (magenta outline) over one BEV.

    Args:
        pred, truth: ego-frame boxes (``label`` = occupancy id; truth is filled in that colour).
        scores: ``(N_pred,)`` confidences; boxes under ``score_threshold`` are not drawn.
        semantics: optional ``(X, Y, Z)`` occupancy drawn underneath, for context.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    view = view or BevView.for_grid(grid, 4)
    img = view.canvas()
    if semantics is not None:
        plot = occupancy_plot(view, grid, np.asarray(semantics, np.uint8))
        view.paste_plot(img, (plot.astype(np.float32) * 0.45).astype(np.uint8))   # dimmed: context only
    keep = np.ones(len(pred), bool) if scores is None else np.asarray(scores) >= score_threshold
    if len(truth):
        draw_boxes(img, view, truth, fill_alpha=0.45)
        draw_boxes(img, view, truth, colors=np.tile(_TRUE_BOX, (len(truth), 1)), thickness=1)
    shown = pred[np.flatnonzero(keep)] if len(pred) else pred
    if len(shown):
        draw_boxes(img, view, shown, colors=np.tile(_PRED_BOX, (len(shown), 1)), thickness=2)
        if scores is not None:
            s = np.asarray(scores)[keep]
            for (u, v), sc in zip(view.to_pixel(shown.center[:, :2]), s):
                put_text(img, f"{sc:.2f}", (int(u) + 6, int(v) - 6), _PRED_BOX, scale=0.35)
    draw_ego(img, view, None)
    view.clear_margins(img)
    view.draw_axes(img)
    legend = legend_panel([(f"truth ({len(truth)})", _TRUE_BOX), (f"prediction ({int(keep.sum())}"
                          + (f", score >= {score_threshold:g}" if scores is not None else "") + ")", _PRED_BOX)],
                          title="boxes", marker="line")
    out = hstack([img, legend])
    title = "boxes: truth vs prediction"
    return titled(titled(out, caption, scale=0.45), title) if caption else titled(out, title)


def render_plan_comparison(pred: np.ndarray, truth: np.ndarray, truth_valid: Optional[np.ndarray] = None,
                           command: int = -1, boxes: Optional[Boxes3D] = None,
                           semantics: Optional[np.ndarray] = None, grid: GridSpec = DEFAULT_GRID,
                           view: Optional[BevView] = None, step_seconds: float = 0.5,
                           lidar_origin: Optional[np.ndarray] = None, caption: str = "") -> np.ndarray:
    """Planned versus true ego trajectory, zoomed on the road ahead, with each waypoint's L2 error.

    Args:
        pred: ``(T, 2+)`` planned waypoints ``x, y`` (metres, current ego frame, LiDAR origin).
        truth: ``(T, 2+)`` true waypoints; ``truth_valid`` ``(T,)`` bool (invalid ones are hollow and
            get no error).
        command: the driving command given to the planner (0 right, 1 left, 2 straight).
        boxes, semantics: optional context drawn underneath (current agents, occupancy).
        view: default ``x`` -12..48 m, ``y`` -24..24 m at 10 px/m.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    pred = np.asarray(pred, np.float64).reshape(-1, np.shape(pred)[-1])
    truth = np.asarray(truth, np.float64).reshape(-1, np.shape(truth)[-1])
    valid = np.ones(len(truth), bool) if truth_valid is None else np.asarray(truth_valid, bool)
    view = view or BevView((-12.0, 48.0), (-24.0, 24.0), 10.0)
    img = view.canvas()
    if semantics is not None:
        plot = occupancy_plot(view, grid, np.asarray(semantics, np.uint8))
        view.paste_plot(img, (plot.astype(np.float32) * 0.5).astype(np.uint8))
    if boxes is not None and len(boxes):
        draw_boxes(img, view, boxes, fill_alpha=0.35)
    origin = np.zeros(2) if lidar_origin is None else np.asarray(lidar_origin, np.float64)
    empty = np.zeros((0, 3))
    ego_true = EgoMotion(empty, np.zeros(0, bool), _xyz(truth), valid, command)
    draw_ego(img, view, ego_true, origin)
    path = np.concatenate([origin[None], pred[:, :2]])
    pts = np.round(view.to_pixel(path) * 16).astype(np.int32)
    cv2.polylines(img, [pts], False, (0, 0, 0), 4, cv2.LINE_AA, shift=4)
    cv2.polylines(img, [pts], False, PLAN_COLOR, 2, cv2.LINE_AA, shift=4)
    n = min(len(pred), len(truth))
    l2 = np.full(n, np.nan)
    for k in range(n):
        p = view.to_pixel(pred[k:k + 1, :2])[0]
        cv2.drawMarker(img, tuple(np.round(p).astype(int)), PLAN_COLOR, cv2.MARKER_TILTED_CROSS, 10, 2, cv2.LINE_AA)
        if valid[k]:
            l2[k] = float(np.hypot(*(pred[k, :2] - truth[k, :2])))
            q = view.to_pixel(truth[k:k + 1, :2])[0]
            cv2.line(img, tuple(np.round(p).astype(int)), tuple(np.round(q).astype(int)), (200, 200, 200), 1,
                     cv2.LINE_AA)
            put_text(img, f"{l2[k]:.2f}", (int(p[0]) + 8, int(p[1]) + 4), PLAN_COLOR, scale=0.38)
    view.clear_margins(img)
    view.draw_axes(img)
    rows = [("planned", PLAN_COLOR), ("true (hollow: invalid)", FUTURE_COLOR)]
    rows += [(f"L2 {k * step_seconds + step_seconds:g} s: " + ("-" if np.isnan(e) else f"{e:.2f} m"), PLAN_COLOR)
             for k, e in enumerate(l2)]
    out = hstack([img, legend_panel(rows, title="ego trajectory", marker="line")])
    title = "planning: planned vs true trajectory (L2 per waypoint, metres)"
    return titled(titled(out, caption, scale=0.45), title) if caption else titled(out, title)


def render_future_comparison(pred: np.ndarray, truth: np.ndarray, valid: Optional[np.ndarray] = None,
                             grid: GridSpec = DEFAULT_GRID, step_seconds: float = 0.5, pixels_per_voxel: int = 1,
                             caption: str = "") -> np.ndarray:
    """4D forecasting: true future occupancy (top row) over the predicted one (bottom row), T+1..T+F.

    Args:
        pred, truth: ``(F, X, Y, Z)`` uint8 occupancy ids in the current ego frame.
        valid: ``(F,)`` bool; steps without truth show a grey panel in both rows.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    pred = np.asarray(pred, np.uint8)
    truth = np.asarray(truth, np.uint8)
    if pred.shape != truth.shape or pred.shape[1:] != grid.shape:
        raise ValueError(f"future prediction {pred.shape} and truth {truth.shape} must be (F, {grid.shape})")
    ok = np.ones(len(truth), bool) if valid is None else np.asarray(valid, bool)
    view = BevView.for_grid(grid, pixels_per_voxel, margin=(34, 6, 8, 30))
    rows = []
    for name, seq in (("truth", truth), ("prediction", pred)):
        panels = []
        for k, (sem, good) in enumerate(zip(seq, ok), start=1):
            img = view.canvas()
            if good:
                view.paste_plot(img, occupancy_plot(view, grid, sem))
            else:
                u0, v0 = view.plot_origin
                pw, ph = view.plot_size
                img[v0:v0 + ph, u0:u0 + pw] = (60, 60, 66)
            view.draw_axes(img, tick=50.0)
            panels.append(titled(img, f"{name} T+{k} ({k * step_seconds:g} s)", scale=0.42))
        rows.append(hstack(panels))
    out = vstack(rows)
    title = "future occupancy: truth (top) vs prediction (bottom), current ego frame"
    return titled(titled(out, caption, scale=0.45), title) if caption else titled(out, title)


def _xyz(traj: np.ndarray) -> np.ndarray:
    out = np.zeros((len(traj), 3))
    out[:, :min(3, traj.shape[1])] = traj[:, :3]
    return out


@dataclass(frozen=True)
class PredictionPair:
    """Prediction and truth of one sample, as numpy arrays in the keyframe's ego frame; any part may be None.

    Attributes:
        token: sample token (for the title); grid: the occupancy grid.
        occ_pred, occ_true: ``(X, Y, Z)`` uint8 occupancy ids; ``occ_mask`` optional evaluation mask.
        boxes_pred, boxes_true: :class:`Boxes3D` (``datatools.viz.sample.boxes_from_array`` builds them
            from ``(N, 7)`` arrays); ``box_scores`` ``(N_pred,)``; ``score_threshold`` for drawing.
        plan_pred, plan_true: ``(T, 2+)`` waypoints; ``plan_valid`` ``(T,)``; ``command`` int.
        future_pred, future_true: ``(F, X, Y, Z)`` future occupancy ids; ``future_valid`` ``(F,)``.
        captions: optional text per panel: keys ``occupancy``, ``boxes``, ``plan``, ``future``.
    """

    token: str = ""
    grid: GridSpec = DEFAULT_GRID
    occ_pred: Optional[np.ndarray] = None
    occ_true: Optional[np.ndarray] = None
    occ_mask: Optional[np.ndarray] = None
    boxes_pred: Optional[Boxes3D] = None
    boxes_true: Optional[Boxes3D] = None
    box_scores: Optional[np.ndarray] = None
    score_threshold: float = 0.3
    plan_pred: Optional[np.ndarray] = None
    plan_true: Optional[np.ndarray] = None
    plan_valid: Optional[np.ndarray] = None
    command: int = -1
    future_pred: Optional[np.ndarray] = None
    future_true: Optional[np.ndarray] = None
    future_valid: Optional[np.ndarray] = None
    captions: Optional[dict] = None


def render_prediction(pair: PredictionPair) -> np.ndarray:
    """Every comparison the pair allows, stacked top to bottom, as one ``(H, W, 3)`` uint8 RGB picture.

    Raises:
        ValueError: the pair has no prediction-and-truth couple at all.
    """
    caps = pair.captions or {}
    parts = []
    if pair.occ_pred is not None and pair.occ_true is not None:
        parts.append(render_occupancy_comparison(pair.occ_pred, pair.occ_true, pair.grid, pair.occ_mask,
                                                 caption=caps.get("occupancy", "")))
    lower = []
    if pair.boxes_pred is not None and pair.boxes_true is not None:
        lower.append(render_boxes_comparison(pair.boxes_pred, pair.boxes_true, pair.grid, pair.box_scores,
                                             pair.score_threshold, view=BevView.for_grid(pair.grid, 3),
                                             caption=caps.get("boxes", "")))
    if pair.plan_pred is not None and pair.plan_true is not None:
        lower.append(render_plan_comparison(pair.plan_pred, pair.plan_true, pair.plan_valid, pair.command,
                                            pair.boxes_true, pair.occ_true, pair.grid, caption=caps.get("plan", "")))
    if lower:
        parts.append(hstack(lower))
    if pair.future_pred is not None and pair.future_true is not None:
        parts.append(render_future_comparison(pair.future_pred, pair.future_true, pair.future_valid, pair.grid,
                                              caption=caps.get("future", "")))
    if not parts:
        raise ValueError("PredictionPair has no prediction with its truth (occupancy, boxes or plan)")
    out = vstack(parts, gap=10)
    return titled(out, f"prediction vs truth - {pair.token}") if pair.token else out
