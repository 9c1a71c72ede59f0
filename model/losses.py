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
detection_cls / _box   focal / L1 after Hungarian matching                     ``detection`` (box: >0 boxes)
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
(:mod:`model.label_pool`). Future labels have no visibility mask.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from datatools.errors import DataError
from model.batch import Batch
from model.config import GaussianADConfig
from model.detection_loss import BoxMatch, detection_loss_sample, match_boxes
from model.flow_loss import flow_loss_sample
from model.future import planned_in_true_current
from model.gaussians import GaussianSet
from model.label_pool import pool_factor, pool_labels
from model.map_loss import map_loss_sample
from model.motion_loss import motion_loss_sample
from model.occupancy import occupancy_log_probs
from model.occupancy_loss import occupancy_loss
from model.output import ModelOutput
from model.planning_loss import planning_loss_sample
from model.splat import splat_gaussians

__all__ = ["LossTerm", "LossOutput", "FutureReference", "compute_losses"]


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
class LossOutput:
    """All terms and their weighted sum ``total`` (always differentiable, possibly 0)."""

    total: Tensor
    occupancy: LossTerm
    occupancy_lovasz: LossTerm
    detection_cls: LossTerm
    detection_box: LossTerm
    map_cls: LossTerm
    map_points: LossTerm
    motion: LossTerm
    motion_cls: LossTerm
    planning: LossTerm
    future_occupancy: LossTerm
    future_lovasz: LossTerm
    future_representation: LossTerm
    flow: LossTerm

    def terms(self) -> tuple[tuple[str, LossTerm], ...]:
        """``(name, term)`` for every term, in declaration order (for logging)."""
        return tuple((f.name, getattr(self, f.name)) for f in fields(self) if f.name != "total")


@dataclass(frozen=True)
class FutureReference:
    """Gaussians computed from future observations (the paper's r̂), for ``J_re``.

    Attributes:
        gaussians: one set per future step, each in that step's own (true) ego frame.
        valid: ``(B, F)`` bool, the reference exists for that sample and step.
    """

    gaussians: tuple[GaussianSet, ...]
    valid: Tensor


class _Acc:
    """Collects per-sample values of one term."""

    def __init__(self) -> None:
        self.values: list[Tensor] = []

    def add(self, v: Tensor) -> None:
        self.values.append(v)

    def term(self, weight: float, like: Tensor) -> LossTerm:
        if not self.values:
            return LossTerm(like.new_zeros(()), weight, 0)
        return LossTerm(torch.stack(self.values).mean(), weight, len(self.values))


def compute_losses(output: ModelOutput, batch: Batch, cfg: GaussianADConfig,
                   future_reference: FutureReference | None = None) -> LossOutput:
    """All loss terms of one forward pass.

    Args:
        output: the model's :class:`ModelOutput` for ``batch``.
        batch: the training batch (labels on the label grid ``cfg.model.label_grid``).
        cfg: the configuration (weights in ``cfg.loss``).
        future_reference: optional Gaussians from future observations.
    Raises:
        DataError: the batch's label grid does not match the configuration.
    """
    lc, mc = cfg.loss, cfg.model
    sup = batch.supervision
    like = output.waypoints
    b = batch.batch_size
    if batch.grid_shape != mc.label_grid.shape:
        raise DataError(f"batch label grid {batch.grid_shape} differs from the configured label grid "
                        f"{mc.label_grid.shape}", sample=",".join(batch.tokens), kind="bad_batch")
    factor = pool_factor(batch.grid_shape, mc.grid.shape)
    class_w = like.new_tensor(lc.occ_class_weights) if lc.occ_class_weights else None
    accs = {f.name: _Acc() for f in fields(LossOutput) if f.name != "total"}

    # Current occupancy.
    if (lc.occ_weight or lc.occ_lovasz_weight) and bool(sup.occupancy.any()):
        use_cam = sup.mask_camera & lc.use_camera_mask
        valid = torch.where(use_cam[:, None, None, None], batch.mask_camera, torch.ones_like(batch.mask_camera))
        labels, pvalid = pool_labels(batch.occ_semantics, valid, factor)
        sel = torch.nonzero(sup.occupancy, as_tuple=False)[:, 0]
        occ = occupancy_loss(output.occ_log_probs[sel], labels[sel], pvalid[sel], class_w, bool(lc.occ_lovasz_weight))
        for i in range(sel.numel()):
            if bool(occ.has[i]):
                accs["occupancy"].add(occ.ce[i])
                accs["occupancy_lovasz"].add(occ.lovasz[i])

    # Detection and motion share the Hungarian assignment.
    need_det = bool(lc.det_cls_weight or lc.det_box_weight) and bool(sup.detection.any())
    need_motion = bool(lc.motion_weight or lc.motion_cls_weight) and bool(sup.motion.any())
    if need_det or need_motion:
        valid_boxes = batch.gt_box_mask & (batch.gt_labels >= 0)
        for i in range(b):
            want_det, want_motion = need_det and bool(sup.detection[i]), need_motion and bool(sup.motion[i])
            if not (want_det or want_motion):
                continue
            match: BoxMatch = match_boxes(output.detection, i, batch.gt_boxes[i], batch.gt_velocity[i],
                                          batch.gt_labels[i], valid_boxes[i], lc.det_cls_weight or 1.0,
                                          lc.det_box_weight or 1.0, lc.focal_alpha, lc.focal_gamma)
            if want_det:
                cls, box = detection_loss_sample(output.detection, i, match, batch.gt_boxes[i], batch.gt_velocity[i],
                                                 batch.gt_labels[i], lc.det_velocity_weight, lc.focal_alpha,
                                                 lc.focal_gamma)
                accs["detection_cls"].add(cls)
                if match.num_targets:
                    accs["detection_box"].add(box)
            if want_motion:
                mot = motion_loss_sample(output.motion, i, match, batch.gt_boxes[i], batch.gt_future[i],
                                         batch.gt_future_mask[i])
                if mot is not None:
                    accs["motion"].add(mot[0])
                    accs["motion_cls"].add(mot[1])

    # Vector map.
    if (lc.map_cls_weight or lc.map_pts_weight) and bool(sup.map.any()):
        for i in torch.nonzero(sup.map, as_tuple=False)[:, 0].tolist():
            cls, pts, n = map_loss_sample(output.map, i, batch.map_polylines[i], batch.map_labels[i], batch.map_mask[i],
                                          mc.heads.map_range, lc.map_cls_weight or 1.0, lc.map_pts_weight or 1.0,
                                          lc.focal_alpha, lc.focal_gamma)
            accs["map_cls"].add(cls)
            if n:
                accs["map_points"].add(pts)

    # Planning.
    if lc.plan_weight and bool(sup.planning.any()):
        for i in range(b):
            if bool(sup.planning[i]) and bool(batch.ego_future_mask[i].any()):
                accs["planning"].add(planning_loss_sample(output.waypoints[i], batch.ego_future[i],
                                                          batch.ego_future_mask[i], lc.plan_yaw_weight))

    # Future scene against future labels.
    # Our label store holds future occupancy in the current ego frame; the planned Gaussians are
    # brought back through the true future pose so the plan still shapes the loss.
    # A step counts only where both the future labels and the ego's true pose exist: a masked
    # waypoint is padding, and comparing through it would train the plan on zeros.
    future_sets = (output.future_planned if lc.future_labels_in_future_frame
                   else planned_in_true_current(output.future_planned, batch.ego_future, batch.ego_from_lidar))
    if (lc.future_occ_weight or lc.future_lovasz_weight) and bool(sup.future_occupancy.any()):
        steps = min(len(future_sets), batch.future_semantics.shape[1])
        per_sample: list[list[tuple[Tensor, Tensor]]] = [[] for _ in range(b)]
        for k in range(steps):
            if k + 1 not in lc.future_loss_steps:
                continue
            want = sup.future_occupancy & batch.future_valid[:, k] & batch.ego_future_mask[:, k]
            if not bool(want.any()):
                continue
            sel = torch.nonzero(want, as_tuple=False)[:, 0]
            lp = _splat_log_probs(_take(future_sets[k], sel), cfg)
            labels, pvalid = pool_labels(batch.future_semantics[sel, k],
                                         torch.ones_like(batch.future_semantics[sel, k], dtype=torch.bool), factor)
            occ = occupancy_loss(lp, labels, pvalid, class_w, bool(lc.future_lovasz_weight))
            for j, i in enumerate(sel.tolist()):
                if bool(occ.has[j]):
                    per_sample[i].append((occ.ce[j], occ.lovasz[j]))
        for items in per_sample:
            if items:
                accs["future_occupancy"].add(torch.stack([c for c, _ in items]).mean())
                accs["future_lovasz"].add(torch.stack([v for _, v in items]).mean())

    # Future scene against the representation from future observations.
    if lc.future_repr_weight and future_reference is not None and bool(future_reference.valid.any()):
        per_sample_re: list[list[Tensor]] = [[] for _ in range(b)]
        for k in range(min(len(future_sets), len(future_reference.gaussians))):
            if k + 1 not in lc.future_loss_steps:
                continue
            sel = torch.nonzero(future_reference.valid[:, k], as_tuple=False)[:, 0]
            if sel.numel() == 0:
                continue
            lp = _splat_log_probs(_take(output.future_planned[k], sel), cfg)
            with torch.no_grad():
                target = _splat_log_probs(_take(future_reference.gaussians[k].detach(), sel), cfg).exp()
            ce = -(target * lp).sum(-1).flatten(1).mean(1)
            for j, i in enumerate(sel.tolist()):
                per_sample_re[i].append(ce[j])
        for items in per_sample_re:
            if items:
                accs["future_representation"].add(torch.stack(items).mean())

    # Optional direct flow supervision.
    if lc.flow_weight and bool(sup.flow.any()):
        for i in torch.nonzero(sup.flow, as_tuple=False)[:, 0].tolist():
            v = flow_loss_sample(output.gaussians.means[i], output.flow.displacements[i], batch.occ_semantics[i],
                                 batch.flow[i], mc.label_grid, mc.heads.dt)
            if v is not None:
                accs["flow"].add(v)

    weights = {
        "occupancy": lc.occ_weight, "occupancy_lovasz": lc.occ_lovasz_weight, "detection_cls": lc.det_cls_weight,
        "detection_box": lc.det_box_weight, "map_cls": lc.map_cls_weight, "map_points": lc.map_pts_weight,
        "motion": lc.motion_weight, "motion_cls": lc.motion_cls_weight, "planning": lc.plan_weight,
        "future_occupancy": lc.future_occ_weight, "future_lovasz": lc.future_lovasz_weight,
        "future_representation": lc.future_repr_weight, "flow": lc.flow_weight,
    }
    terms = {name: acc.term(weights[name], like) for name, acc in accs.items()}
    # The zero-times-output anchor keeps ``total`` differentiable when every term is absent.
    total = 0.0 * output.waypoints.sum()
    for t in terms.values():
        if t.samples:
            total = total + t.weighted
    return LossOutput(total=total, **terms)


def _take(gs: GaussianSet, sel: Tensor) -> GaussianSet:
    return GaussianSet(gs.means[sel], gs.scales[sel], gs.rotations[sel], gs.opacities[sel], gs.semantics[sel],
                       gs.features[sel])


def _splat_log_probs(gs: GaussianSet, cfg: GaussianADConfig) -> Tensor:
    s = cfg.model.splat
    field = splat_gaussians(gs, cfg.model.grid, s.cutoff_sigma, s.max_radius, s.chunk_pairs)
    return occupancy_log_probs(field, s.eps)
