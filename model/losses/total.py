"""The total objective ``J = J_perc + J_pred + J_plan``, gated per sample by supervision flags.

Every term is a mean over the samples that contribute to it (per-sample normalisation), so removing a
sample's supervision removes exactly its share, and a batch in which no sample has a label gives that
term the value 0 (no NaN) and ``samples = 0``. A term whose weight is 0 is not computed.

Terms and their gates (flag names from ``datatools.supervision.SUPERVISION_FLAGS``):

=====================  ======================================================  ========================
term                   what                                                    contributes when
=====================  ======================================================  ========================
occupancy              weighted CE on the current occupancy                    ``occupancy``
occupancy_lovasz       Lovász-softmax on it                                    ``occupancy``
occupancy_aux          both on the lifted start and every block but the last   ``occupancy``
depth / _semantics     the lifter's depth bins / classes against LiDAR points  ``camera_depth`` (a lifter)
detection_cls / _box   focal / L1 after Hungarian matching                     ``detection`` (box: >0 boxes)
detection_tokens       focal on the BEV tokens' class heatmap (two-stage)      ``detection``
map_cls / map_points   focal / permutation-invariant L1                        ``map``
motion / motion_cls    winner-takes-all L1 / mode CE                           ``motion`` and a matched
                                                                               box with a future
planning               waypoint L1 (+ yaw)                                     ``planning`` and a valid step
future_occupancy       CE of the splatted future Gaussians (planned frames)    ``future_occupancy`` and a
future_lovasz          Lovász of the same                                      valid step (``future_valid``
                                                                               and ``ego_future_mask``)
future_representation  CE to the field of Gaussians from future observations  a :class:`FutureReference`
flow                   optional flow L1 (weight 0 by default)                  ``flow``
=====================  ======================================================  ========================

Occupancy losses use ``mask_camera`` as the valid mask when ``loss.use_camera_mask`` is set and the
sample's ``mask_camera`` flag is True; labels are pooled to the prediction grid first
(:mod:`model.losses.label_pool`). Future labels have no visibility mask.
"""

from __future__ import annotations

from dataclasses import dataclass, make_dataclass
from functools import cached_property
from typing import Any, Callable

import torch
from torch import Tensor

from datatools.errors import DataError
from model.config import GaussianADConfig
from model.data.batch import Batch
from model.losses.depth_loss import cell_targets, depth_losses
from model.losses.detection_loss import (
    BoxMatch,
    detection_loss_sample,
    match_boxes,
    token_heatmap_loss_sample,
)
from model.losses.flow_loss import flow_loss_sample
from model.losses.label_pool import pool_factor, pool_labels
from model.losses.map_loss import map_loss_sample
from model.losses.motion_loss import motion_loss_sample
from model.losses.occupancy_loss import occupancy_loss
from model.losses.planning_loss import planning_loss_sample
from model.nn.future import planned_in_true_current
from model.nn.gaussians import GaussianSet
from model.nn.lifter import depth_bin_edges
from model.nn.occupancy import occupancy_log_probs
from model.nn.output import ModelOutput
from model.nn.splat import splat_gaussians

__all__ = ["LossTerm", "LossOutput", "FutureReference", "TermSpec", "LOSS_TERMS", "compute_losses"]


@dataclass(frozen=True)
class LossTerm:
    """One term of the objective.

    Attributes:
        value: scalar tensor, unweighted mean over the contributing samples (0 when none).
        weight: its weight in the total.
        samples: number of contributing samples.
    """

    value: Tensor
    weight: float
    samples: int

    @property
    def weighted(self) -> Tensor:
        return self.value * self.weight


@dataclass(frozen=True)
class FutureReference:
    """Gaussians computed from future observations (the paper's r̂), for ``J_re``.

    Attributes:
        gaussians: one set per future step, each in that step's own (true) ego frame.
        valid: ``(B, F)`` bool, the reference exists for that sample and step.
    """

    gaussians: tuple[GaussianSet, ...]
    valid: Tensor


@dataclass(frozen=True)
class _Inputs:
    """What every group of terms reads: the forward pass, the batch, the configuration."""

    output: ModelOutput
    batch: Batch
    cfg: GaussianADConfig
    future_reference: FutureReference | None
    pool: tuple[int, int, int]
    class_weights: Tensor | None

    @cached_property
    def occupancy_targets(self) -> tuple[Tensor, Tensor, Tensor]:
        """The samples with occupancy ``(S,)`` and their labels and valid voxels on the prediction grid,
        inside ``mask_camera`` where asked; pooled once, read by the current and the auxiliary terms."""
        lc, batch, sup = self.cfg.loss, self.batch, self.batch.supervision
        use_cam = sup.mask_camera & lc.use_camera_mask
        valid = torch.where(use_cam[:, None, None, None], batch.mask_camera, torch.ones_like(batch.mask_camera))
        labels, pvalid = pool_labels(batch.occ_semantics, valid, self.pool)
        sel = torch.nonzero(sup.occupancy, as_tuple=False)[:, 0]
        return sel, labels[sel], pvalid[sel]


_Values = dict[str, list[Tensor]]
"""Per-sample values of the terms a group computes, by term name."""


def _current_occupancy(x: _Inputs, active: frozenset[str]) -> _Values:
    """Cross-entropy and Lovász on the current occupancy, inside ``mask_camera`` where asked."""
    lc = x.cfg.loss
    values: _Values = {"occupancy": [], "occupancy_lovasz": []}
    sel, labels, pvalid = x.occupancy_targets
    occ = occupancy_loss(x.output.occ_log_probs[sel], labels, pvalid, x.class_weights, bool(lc.occ_lovasz_weight))
    for i in range(sel.numel()):
        if bool(occ.has[i]):
            values["occupancy"].append(occ.ce[i])
            values["occupancy_lovasz"].append(occ.lovasz[i])
    return values


def _auxiliary_occupancy(x: _Inputs, active: frozenset[str]) -> _Values:
    """The current occupancy loss (cross-entropy, plus Lovász when it is on) on every intermediate
    Gaussian set (the lifted start, each block but the last): per sample, the mean over the sets."""
    lc = x.cfg.loss
    values: _Values = {"occupancy_aux": []}
    if not x.output.intermediate:
        return values
    sel, labels, pvalid = x.occupancy_targets
    per_sample: list[list[Tensor]] = [[] for _ in range(sel.numel())]
    for stage in x.output.intermediate:
        occ = occupancy_loss(_splat_log_probs(_take(stage, sel), x.cfg), labels, pvalid, x.class_weights,
                             bool(lc.occ_lovasz_weight))
        for j in range(sel.numel()):
            if bool(occ.has[j]):
                per_sample[j].append(occ.ce[j] + (occ.lovasz[j] if lc.occ_lovasz_weight else 0.0))
    values["occupancy_aux"] = [torch.stack(v).mean() for v in per_sample if v]
    return values


def _camera_depth(x: _Inputs, active: frozenset[str]) -> _Values:
    """The lifter's per-cell depth bins and classes against each cell's nearest LiDAR point."""
    batch, lift = x.batch, x.output.lift
    values: _Values = {"depth": [], "depth_semantics": []}
    if lift is None:
        return values
    cams, _, h, w = lift.depth_logits.shape[1:]
    edges = depth_bin_edges(x.cfg.model.lifter, lift.depth_logits.device)
    for i in torch.nonzero(batch.supervision.camera_depth, as_tuple=False)[:, 0].tolist():
        targets = cell_targets(batch.depth_points[i], batch.depth_camera[i], batch.depth_semantics[i], (h, w),
                               lift.stride, cams, edges)
        depth, sem = depth_losses(lift.depth_logits[i], lift.semantic_logits[i], targets,
                                  x.cfg.loss.depth_class_balanced)
        if depth is not None:
            values["depth"].append(depth)
        if sem is not None:
            values["depth_semantics"].append(sem)
    return values


def _detection_and_motion(x: _Inputs, active: frozenset[str]) -> _Values:
    """Detection focal / box L1 and motion WTA / mode CE; both share one Hungarian assignment."""
    lc, batch, sup, out = x.cfg.loss, x.batch, x.batch.supervision, x.output
    values: _Values = {"detection_cls": [], "detection_box": [], "detection_tokens": [], "motion": [],
                       "motion_cls": []}
    need_det = bool(active & {"detection_cls", "detection_box", "detection_tokens"})
    need_motion = bool(active & {"motion", "motion_cls"})
    valid_boxes = batch.gt_box_mask & (batch.gt_labels >= 0)
    for i in range(batch.batch_size):
        want_det, want_motion = need_det and bool(sup.detection[i]), need_motion and bool(sup.motion[i])
        if not (want_det or want_motion):
            continue
        match: BoxMatch = match_boxes(out.detection, i, batch.gt_boxes[i], batch.gt_velocity[i],
                                      batch.gt_labels[i], valid_boxes[i], lc.det_cls_weight or 1.0,
                                      lc.det_box_weight or 1.0, lc.focal_alpha, lc.focal_gamma)
        if want_det:
            cls, box = detection_loss_sample(out.detection, i, match, batch.gt_boxes[i], batch.gt_velocity[i],
                                             batch.gt_labels[i], lc.det_velocity_weight, lc.focal_alpha,
                                             lc.focal_gamma)
            values["detection_cls"].append(cls)
            if match.num_targets:
                values["detection_box"].append(box)
            if "detection_tokens" in active:
                reach = 4.0 * x.cfg.model.heads.neck_voxel_size      # the neck's token spacing (stride 4)
                values["detection_tokens"].append(token_heatmap_loss_sample(
                    out.detection, i, batch.gt_boxes[i], batch.gt_labels[i], valid_boxes[i], reach,
                    lc.focal_alpha, lc.focal_gamma))
        if want_motion:
            mot = motion_loss_sample(out.motion, i, match, batch.gt_boxes[i], batch.gt_future[i],
                                     batch.gt_future_mask[i])
            if mot is not None:
                values["motion"].append(mot[0])
                values["motion_cls"].append(mot[1])
    return values


def _vector_map(x: _Inputs, active: frozenset[str]) -> _Values:
    """Map element focal and permutation-invariant point L1."""
    lc, batch = x.cfg.loss, x.batch
    values: _Values = {"map_cls": [], "map_points": []}
    for i in torch.nonzero(batch.supervision.map, as_tuple=False)[:, 0].tolist():
        cls, pts, n = map_loss_sample(x.output.map, i, batch.map_polylines[i], batch.map_labels[i],
                                      batch.map_mask[i], x.cfg.model.heads.map_range, lc.map_cls_weight or 1.0,
                                      lc.map_pts_weight or 1.0, lc.focal_alpha, lc.focal_gamma)
        values["map_cls"].append(cls)
        if n:
            values["map_points"].append(pts)
    return values


def _planning(x: _Inputs, active: frozenset[str]) -> _Values:
    """Waypoint L1 (+ yaw) over the samples with at least one valid future step."""
    batch = x.batch
    values: _Values = {"planning": []}
    for i in range(batch.batch_size):
        if bool(batch.supervision.planning[i]) and bool(batch.ego_future_mask[i].any()):
            values["planning"].append(planning_loss_sample(x.output.waypoints[i], batch.ego_future[i],
                                                           batch.ego_future_mask[i], x.cfg.loss.plan_yaw_weight))
    return values


def _future_occupancy(x: _Inputs, active: frozenset[str]) -> _Values:
    """The future scene against future labels: per sample, the mean over its supervised steps.

    Our label store holds future occupancy in the current ego frame; the planned Gaussians are
    brought back through the true future pose so the plan still shapes the loss. A step counts only
    where both the future labels and the ego's true pose exist: a masked waypoint is padding, and
    comparing through it would train the plan on zeros.
    """
    lc, batch, b = x.cfg.loss, x.batch, x.batch.batch_size
    future_sets = (x.output.future_planned if lc.future_labels_in_future_frame
                   else planned_in_true_current(x.output.future_planned, batch.ego_future, batch.ego_from_lidar))
    steps = min(len(future_sets), batch.future_semantics.shape[1])
    per_sample: list[list[tuple[Tensor, Tensor]]] = [[] for _ in range(b)]
    for k in range(steps):
        if k + 1 not in lc.future_loss_steps:
            continue
        want = batch.supervision.future_occupancy & batch.future_valid[:, k] & batch.ego_future_mask[:, k]
        if not bool(want.any()):
            continue
        sel = torch.nonzero(want, as_tuple=False)[:, 0]
        lp = _splat_log_probs(_take(future_sets[k], sel), x.cfg)
        labels, pvalid = pool_labels(batch.future_semantics[sel, k],
                                     torch.ones_like(batch.future_semantics[sel, k], dtype=torch.bool), x.pool)
        occ = occupancy_loss(lp, labels, pvalid, x.class_weights, bool(lc.future_lovasz_weight))
        for j, i in enumerate(sel.tolist()):
            if bool(occ.has[j]):
                per_sample[i].append((occ.ce[j], occ.lovasz[j]))
    values: _Values = {"future_occupancy": [], "future_lovasz": []}
    for items in per_sample:
        if items:
            values["future_occupancy"].append(torch.stack([c for c, _ in items]).mean())
            values["future_lovasz"].append(torch.stack([v for _, v in items]).mean())
    return values


def _future_representation(x: _Inputs, active: frozenset[str]) -> _Values:
    """The future scene against the representation from future observations (``J_re``)."""
    ref, planned = x.future_reference, x.output.future_planned
    values: _Values = {"future_representation": []}
    if ref is None or not bool(ref.valid.any()):
        return values
    per_sample: list[list[Tensor]] = [[] for _ in range(x.batch.batch_size)]
    for k in range(min(len(planned), len(ref.gaussians))):
        if k + 1 not in x.cfg.loss.future_loss_steps:
            continue
        sel = torch.nonzero(ref.valid[:, k], as_tuple=False)[:, 0]
        if sel.numel() == 0:
            continue
        lp = _splat_log_probs(_take(planned[k], sel), x.cfg)
        with torch.no_grad():
            target = _splat_log_probs(_take(ref.gaussians[k].detach(), sel), x.cfg).exp()
        ce = -(target * lp).sum(-1).flatten(1).mean(1)
        for j, i in enumerate(sel.tolist()):
            per_sample[i].append(ce[j])
    for items in per_sample:
        if items:
            values["future_representation"].append(torch.stack(items).mean())
    return values


def _flow(x: _Inputs, active: frozenset[str]) -> _Values:
    """Optional direct supervision of the Gaussian flow by the label's voxel flow."""
    mc, batch, out = x.cfg.model, x.batch, x.output
    values: _Values = {"flow": []}
    for i in torch.nonzero(batch.supervision.flow, as_tuple=False)[:, 0].tolist():
        v = flow_loss_sample(out.gaussians.means[i], out.flow.displacements[i], batch.occ_semantics[i],
                             batch.flow[i], mc.label_grid, mc.heads.dt)
        if v is not None:
            values["flow"].append(v)
    return values


@dataclass(frozen=True)
class TermSpec:
    """One row of :data:`LOSS_TERMS`.

    Attributes:
        name: the term's name (a :class:`LossOutput` field, ``loss/<name>`` in the training log).
        weight: the :class:`model.config.LossConfig` field holding its weight.
        flag: the supervision flag that gates it (``datatools.supervision.SUPERVISION_FLAGS``); None:
            no flag, the group decides (``future_representation`` needs a :class:`FutureReference`).
        group: the function computing it; terms that share work share their group (detection and
            motion share the Hungarian matching), which runs once when any of its terms is active.
    """

    name: str
    weight: str
    flag: str | None
    group: Callable[[_Inputs, frozenset[str]], _Values]


LOSS_TERMS: tuple[TermSpec, ...] = (
    TermSpec("occupancy", "occ_weight", "occupancy", _current_occupancy),
    TermSpec("occupancy_lovasz", "occ_lovasz_weight", "occupancy", _current_occupancy),
    TermSpec("occupancy_aux", "occ_aux_weight", "occupancy", _auxiliary_occupancy),
    TermSpec("depth", "depth_weight", "camera_depth", _camera_depth),
    TermSpec("depth_semantics", "depth_semantic_weight", "camera_depth", _camera_depth),
    TermSpec("detection_cls", "det_cls_weight", "detection", _detection_and_motion),
    TermSpec("detection_box", "det_box_weight", "detection", _detection_and_motion),
    TermSpec("detection_tokens", "det_token_weight", "detection", _detection_and_motion),
    TermSpec("map_cls", "map_cls_weight", "map", _vector_map),
    TermSpec("map_points", "map_pts_weight", "map", _vector_map),
    TermSpec("motion", "motion_weight", "motion", _detection_and_motion),
    TermSpec("motion_cls", "motion_cls_weight", "motion", _detection_and_motion),
    TermSpec("planning", "plan_weight", "planning", _planning),
    TermSpec("future_occupancy", "future_occ_weight", "future_occupancy", _future_occupancy),
    TermSpec("future_lovasz", "future_lovasz_weight", "future_occupancy", _future_occupancy),
    TermSpec("future_representation", "future_repr_weight", None, _future_representation),
    TermSpec("flow", "flow_weight", "flow", _flow),
)
"""Every term of the objective, in the order of :class:`LossOutput`, of its ``total`` and of the log."""

_GROUPS: dict[Callable[[_Inputs, frozenset[str]], _Values], frozenset[str]] = {
    group: frozenset(t.name for t in LOSS_TERMS if t.group is group) for group in dict.fromkeys(t.group for t in LOSS_TERMS)}
"""Each group of terms (in table order) and the names of the terms it computes."""


def _terms(self: Any) -> tuple[tuple[str, LossTerm], ...]:
    """``(name, term)`` for every term, in :data:`LOSS_TERMS` order (for logging)."""
    return tuple((t.name, getattr(self, t.name)) for t in LOSS_TERMS)


LossOutput = make_dataclass(
    "LossOutput", [("total", Tensor)] + [(t.name, LossTerm) for t in LOSS_TERMS], frozen=True,
    namespace={"terms": _terms,
               "__doc__": "All terms (one field per :data:`LOSS_TERMS` row, in its order) and their weighted "
                          "sum ``total`` (always differentiable, possibly 0)."})
LossOutput.__module__ = __name__


def compute_losses(output: ModelOutput, batch: Batch, cfg: GaussianADConfig,
                   future_reference: FutureReference | None = None) -> LossOutput:
    """All loss terms of one forward pass.

    A term is active when its weight is not 0 and its flag (if any) holds for some sample; each
    group of :data:`LOSS_TERMS` with an active term runs once, in table order.

    Args:
        output: the model's :class:`ModelOutput` for ``batch``.
        batch: the training batch (labels on the label grid ``cfg.model.label_grid``).
        cfg: the configuration (weights in ``cfg.loss``).
        future_reference: optional Gaussians from future observations.
    Raises:
        DataError: the batch's label grid does not match the configuration.
    """
    lc, mc = cfg.loss, cfg.model
    like = output.waypoints
    if batch.grid_shape != mc.label_grid.shape:
        raise DataError(f"batch label grid {batch.grid_shape} differs from the configured label grid "
                        f"{mc.label_grid.shape}", sample=",".join(batch.tokens), kind="bad_batch")
    inputs = _Inputs(output, batch, cfg, future_reference, pool_factor(batch.grid_shape, mc.grid.shape),
                     like.new_tensor(lc.occ_class_weights) if lc.occ_class_weights else None)
    active = frozenset(t.name for t in LOSS_TERMS if getattr(lc, t.weight)
                       and (t.flag is None or bool(getattr(batch.supervision, t.flag).any())))
    values: _Values = {}
    for group, names in _GROUPS.items():
        if active & names:
            values.update(group(inputs, active))
    terms = {t.name: _term(values.get(t.name, []), getattr(lc, t.weight), like) for t in LOSS_TERMS}
    # The zero-times-output anchor keeps ``total`` differentiable when every term is absent.
    total = 0.0 * output.waypoints.sum()
    for term in terms.values():
        if term.samples:
            total = total + term.weighted
    return LossOutput(total=total, **terms)


def _term(values: list[Tensor], weight: float, like: Tensor) -> LossTerm:
    """The mean over the contributing samples (0 with ``samples = 0`` when none)."""
    if not values:
        return LossTerm(like.new_zeros(()), weight, 0)
    return LossTerm(torch.stack(values).mean(), weight, len(values))


def _take(gs: GaussianSet, sel: Tensor) -> GaussianSet:
    return GaussianSet(gs.means[sel], gs.scales[sel], gs.rotations[sel], gs.opacities[sel], gs.semantics[sel],
                       gs.features[sel])


def _splat_log_probs(gs: GaussianSet, cfg: GaussianADConfig) -> Tensor:
    s = cfg.model.splat
    field = splat_gaussians(gs, cfg.model.grid, s.cutoff_sigma, s.max_radius, s.chunk_pairs)
    return occupancy_log_probs(field, s.eps)
