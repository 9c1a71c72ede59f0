"""GaussianAD: the full model.

Pipeline of :meth:`GaussianAD.forward` (paper Sec. 3.2 / 3.3)::

    images ─ResNet─FPN─▶ multi-level features
    learnable uniform Gaussians ─[EncoderBlock × num_blocks, TemporalFusion after one]─▶ r^T
    r^T ─splat─▶ occupancy                      r^T ─SparseNeck─▶ BEV tokens ─▶ agents, map
    agents × map ─▶ motion                      (r^T, motion, map, command) ─▶ ego token, plan w⁰
    (r^T, ego token, w⁰) ─flow─▶ r^{T+1..T+F} (current frame)                   (Eq. 6)
    (ego token, r^{T+1..T+F}) ─▶ refined plan w^{T+1..T+F}                      (Eq. 8, Fig. 2)
    r^{T+1..T+F} ─affine(w)─▶ planned future frames (future-scene loss)

``build_model(cfg)`` builds it (and loads backbone weights when ``cfg.model.backbone.pretrained`` names
a file); ``compute_losses(output, batch, cfg)`` gives the objective (re-exported from
:mod:`model.losses.total`).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Optional

import numpy as np
import torch
from torch import Tensor, nn

from datatools.grid import GridSpec
from model.config import GaussianADConfig
from model.data.batch import Batch
from model.losses.total import FutureReference, LossOutput, LossTerm, compute_losses
from model.nn.detection import DetectionHead
from model.nn.embedding import GaussianEmbed
from model.nn.encoder import EncoderBlock
from model.nn.flow import FlowHead, future_representations
from model.nn.fpn import FPN
from model.nn.future import to_planned_frames
from model.nn.gaussians import (
    NUM_SEMANTIC_CLASSES,
    GaussianSet,
    anchors_from_prior,
    cat_gaussians,
    uniform_unit_means,
)
from model.nn.lifter import DepthLifter, LiftOutput
from model.nn.map_head import MapHead
from model.nn.motion import MotionHead
from model.nn.neck import SparseNeck
from model.nn.occupancy import occupancy_classes, occupancy_log_probs
from model.nn.output import DecodedBoxes, DecodedMap, ModelOutput
from model.nn.planning import PlanningHead
from model.nn.pruning import prune_gaussians
from model.nn.resnet import ResNet
from model.nn.splat import splat_gaussians
from model.nn.temporal import TemporalFrame, TemporalFusion, TemporalState, advance_history
from model.nn.weights import WeightsReport, load_backbone_weights

__all__ = ["GaussianAD", "build_model", "compute_losses", "ModelOutput", "LossOutput", "LossTerm",
           "FutureReference", "TemporalState"]

_log = logging.getLogger(__name__)


class GaussianAD(nn.Module):
    """The model; see the module docstring. ``forward(batch, prev_state=None) -> ModelOutput``."""

    def __init__(self, cfg: GaussianADConfig) -> None:
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        d = m.embed_dim
        self.backbone = ResNet(m.backbone)
        self.fpn = FPN(self.backbone.selected_channels, m.fpn.channels, m.fpn.num_levels)
        n = m.num_gaussians
        span = m.scale_max - m.scale_min
        unit_scale = min(max((m.init_scale - m.scale_min) / span, 1e-3), 1 - 1e-3)
        self.anchor_means = nn.Parameter(torch.logit(uniform_unit_means(n)))
        self.anchor_scales = nn.Parameter(torch.full((n, 3), float(torch.logit(torch.tensor(unit_scale)))))
        self.anchor_rotations = nn.Parameter(torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(n, 1))
        self.anchor_opacities = nn.Parameter(torch.full((n,), float(torch.logit(torch.tensor(m.init_opacity)))))
        # Small random logits: a uniform start would give every Gaussian the same (first) class, and
        # the flow, which moves only dynamic-class Gaussians, would get no gradient at all.
        self.anchor_semantics = nn.Parameter(0.1 * torch.randn(n, NUM_SEMANTIC_CLASSES))
        self.anchor_features = nn.Parameter(torch.zeros(n, d))
        self.embed = GaussianEmbed(d, m.grid)
        self.lifter = DepthLifter(d, m.lifter, m.grid, m.scale_min, m.scale_max) if m.lifter.enabled else None
        self.blocks = nn.ModuleList([
            EncoderBlock(d, m.encoder, m.grid, m.num_cameras, m.fpn.num_levels, m.scale_min, m.scale_max)
            for _ in range(m.encoder.num_blocks)])
        self.temporal = TemporalFusion(d, m.grid, m.temporal.voxel_size, m.temporal.history_frames)
        self.temporal_norm = nn.LayerNorm(d)
        h = m.heads
        drop = m.encoder.dropout
        self.neck = SparseNeck(d, m.grid, h.neck_voxel_size)
        self.detection = DetectionHead(d, m.grid, h.num_agent_queries, h.decoder_layers, h.num_heads, drop,
                                       h.det_queries_from_tokens)
        self.map_head = MapHead(d, m.grid, h.num_map_queries, h.map_points, h.map_range, h.decoder_layers,
                                h.num_heads, drop)
        self.motion = MotionHead(d, m.grid, h.num_modes, h.future_steps, h.num_heads, drop)
        self.planning = PlanningHead(d, m.grid, h.future_steps, h.planning_layers, h.num_heads, drop,
                                     h.use_ego_history, h.flow_max_step, h.plan_velocity_base)
        self.flow = FlowHead(d, h.future_steps, h.flow_max_step)

    @torch.no_grad()
    def init_anchors_from_prior(self, labels: np.ndarray, label_grid: GridSpec) -> int:
        """Start the learnable initial Gaussians on a per-voxel label prior (e.g. the training split's
        most frequent class per voxel, :func:`model.eval.metrics.baselines.fit_occupancy_prior`).

        The paper's initialisation is uniform and learnable; this keeps it learnable and gives it
        the input-free prior as its starting point, so training begins where the prior is and the
        encoder learns what the cameras add. The first ``K`` Gaussians (K <= num_gaussians, see
        :func:`model.nn.gaussians.anchors_from_prior`, at most ``model.prior_share`` of them) take the prior's cells: mean, axis-aligned
        scale, opacity ``model.prior_opacity``, semantic logit ``model.prior_logit`` on their class;
        the others keep the uniform initialisation.

        Args:
            labels: ``(X, Y, Z)`` ids on ``label_grid`` (1..16 drawn; 0, 17 and 255 not).
            label_grid: the grid of ``labels``.
        Returns:
            K, the Gaussians placed on the prior.
        """
        m = self.cfg.model
        budget = max(1, int(m.num_gaussians * m.prior_share))
        a = anchors_from_prior(labels, label_grid, budget, m.scale_min, m.scale_max)
        k = len(a.classes)
        if k == 0:
            return 0
        lo, hi = np.asarray(m.grid.range_min), np.asarray(m.grid.range_max)
        unit = np.clip((a.means - lo) / (hi - lo), 1e-3, 1 - 1e-3)
        u_scale = np.clip((a.scales - m.scale_min) / (m.scale_max - m.scale_min), 1e-3, 1 - 1e-3)

        def put(param: nn.Parameter, values: np.ndarray) -> None:
            param[:k] = torch.as_tensor(values, dtype=param.dtype, device=param.device)

        put(self.anchor_means, np.log(unit / (1 - unit)))
        put(self.anchor_scales, np.log(u_scale / (1 - u_scale)))
        put(self.anchor_rotations, np.tile([1.0, 0.0, 0.0, 0.0], (k, 1)))
        put(self.anchor_opacities, np.full(k, np.log(m.prior_opacity / (1 - m.prior_opacity))))
        logits = np.zeros((k, NUM_SEMANTIC_CLASSES))
        logits[np.arange(k), a.classes - 1] = m.prior_logit
        put(self.anchor_semantics, logits)
        return k

    @torch.no_grad()
    def init_plan_from_mean(self, mean_xy: np.ndarray) -> None:
        """Start the planner's output on a mean trajectory (e.g. the training split's mean plan):
        the bias of its last layer gets the mean per-step displacements and the weights of those
        outputs start at zero (as the encoder's refinement layers do), so a fresh planner outputs
        ``mean_xy`` for every input and training learns the differences from it. With
        ``plan_velocity_base`` the displacements are deviations from keeping the current velocity, so
        they start at zero instead: a fresh planner then drives the constant-velocity baseline.

        Args:
            mean_xy: ``(F, 2)`` waypoints ``(x, y)``, metres, ego frame (LiDAR origin positions).
        """
        steps = self.cfg.model.heads.future_steps
        mean_xy = np.asarray(mean_xy, np.float64)
        if mean_xy.shape != (steps, 2):
            raise ValueError(f"mean plan must be ({steps}, 2), got {mean_xy.shape}")
        step_xy = np.diff(mean_xy, axis=0, prepend=np.zeros((1, 2)))
        if self.planning.velocity_base:
            step_xy = np.zeros_like(step_xy)
        last = self.planning.out[-1]
        bias = last.bias.view(steps, 4)
        bias[:, :2] = torch.as_tensor(step_xy, dtype=bias.dtype, device=bias.device)
        last.weight.view(steps, 4, -1)[:, :2] = 0.0

    def initial_gaussians(self, batch_size: int) -> GaussianSet:
        """The learnable uniform initial Gaussians, expanded to ``batch_size``."""
        m = self.cfg.model
        lo = self.anchor_means.new_tensor(m.grid.range_min)
        hi = self.anchor_means.new_tensor(m.grid.range_max)
        means = lo + torch.sigmoid(self.anchor_means) * (hi - lo)
        scales = m.scale_min + (m.scale_max - m.scale_min) * torch.sigmoid(self.anchor_scales)

        def ex(x: Tensor) -> Tensor:
            return x[None].expand(batch_size, *x.shape)

        return GaussianSet(ex(means), ex(scales), ex(self.anchor_rotations), ex(torch.sigmoid(self.anchor_opacities)),
                           ex(self.anchor_semantics), ex(self.anchor_features))

    def encode(self, images: Tensor, img_from_ego: Tensor, history: tuple[TemporalFrame, ...]) -> GaussianSet:
        """Images ``(B, C, 3, H, W)`` + projections ``(B, C, 4, 4)`` -> the scene Gaussians r^T."""
        return self._encode(images, img_from_ego, history, keep_intermediate=False)[0]

    def _encode(self, images: Tensor, img_from_ego: Tensor, history: tuple[TemporalFrame, ...],
                keep_intermediate: bool) -> tuple[GaussianSet, Optional[LiftOutput], tuple[GaussianSet, ...]]:
        """:meth:`encode`, also returning the lifter's output and (``keep_intermediate``) the Gaussians
        before the first block and after every block but the last."""
        b = images.shape[0]
        hw = (int(images.shape[-2]), int(images.shape[-1]))
        feats = self.fpn(self.backbone(images.flatten(0, 1)))
        gs = self.initial_gaussians(b)
        lift = None
        if self.lifter is not None:
            lifted, lift = self.lifter(feats[self.cfg.model.lifter.level], img_from_ego, hw)
            gs = cat_gaussians([gs, lifted])
        stages: list[GaussianSet] = [gs] if keep_intermediate else []
        for i, block in enumerate(self.blocks):
            gs = block(gs, self.embed, feats, img_from_ego, hw)
            if i == self.cfg.model.temporal.after_block:
                fused = self.temporal(gs.features, gs.means, history)
                gs = replace(gs, features=self.temporal_norm(gs.features + fused))
            if keep_intermediate and i < len(self.blocks) - 1:
                stages.append(gs)
        return gs, lift, tuple(stages)

    @torch.no_grad()
    def future_reference(self, images: Tensor, img_from_ego: Tensor, valid: Tensor) -> FutureReference:
        """Encode future observations into the reference Gaussians r̂ of the ``J_re`` term.

        Args:
            images: ``(B, F, C, 3, H, W)`` the future keyframes' images (normalised like the batch's).
            img_from_ego: ``(B, F, C, 4, 4)`` their projections from their own ego frames.
            valid: ``(B, F)`` bool, which future keyframes exist.
        Returns:
            A :class:`FutureReference` (each step in its own ego frame, no history, no gradient).
        """
        steps = images.shape[1]
        sets = tuple(self.encode(images[:, k], img_from_ego[:, k], ()).detach() for k in range(steps))
        return FutureReference(sets, valid.to(torch.bool))

    def forward(self, batch: Batch, prev_state: TemporalState | None = None) -> ModelOutput:
        m = self.cfg.model
        b = batch.batch_size
        history = advance_history(prev_state, batch.prev_ego_from_ego, batch.is_first, b, batch.prev_tokens)
        keep = self.training and self.cfg.loss.occ_aux_weight > 0
        gs, lift, intermediate = self._encode(batch.images, batch.img_from_ego, history, keep)
        state = self._next_state(history, gs, batch.tokens)
        if not self.training and m.prune_ratio > 0:
            gs = prune_gaussians(gs, m.prune_ratio)
        s = m.splat
        field = splat_gaussians(gs, m.grid, s.cutoff_sigma, s.max_radius, s.chunk_pairs)
        occ_lp = occupancy_log_probs(field, s.eps)
        tokens = self.neck(gs)
        det = self.detection(tokens)
        map_out = self.map_head(tokens)
        motion = self.motion(det, map_out)
        plan = self.planning(gs, motion.tokens, map_out.features, batch.command, batch.ego_history,
                             batch.ego_history_mask, batch.ego_from_lidar[:, :2, 3], batch.ego_velocity)
        h = m.heads
        ego, first_plan = (plan.feature, plan.waypoints) if h.flow_from_plan else (None, None)
        flow = self.flow(gs, self.embed(gs), ego, first_plan)
        future_current = future_representations(gs, flow)
        if h.plan_from_future:
            moved = flow.dynamic.to(flow.displacements.dtype)[..., None, None] * flow.displacements
            plan = self.planning.read_future(plan, gs, moved)
        future_planned = to_planned_frames(future_current, plan.waypoints, batch.ego_from_lidar)
        future_occ = None
        if not self.training:
            with torch.no_grad():
                future_occ = torch.stack([
                    occupancy_classes(occupancy_log_probs(
                        splat_gaussians(g, m.grid, s.cutoff_sigma, s.max_radius, s.chunk_pairs), s.eps))
                    for g in future_current], dim=1)
        scores, labels = det.scores_labels()
        mprob = torch.sigmoid(map_out.logits).max(dim=-1)
        return ModelOutput(
            gaussians=gs, occ_log_probs=occ_lp, occupancy=occupancy_classes(occ_lp), detection=det, map=map_out,
            motion=motion, plan=plan, flow=flow,
            boxes=DecodedBoxes(det.boxes(), det.velocity, scores, labels, motion.absolute,
                               torch.softmax(motion.mode_logits, dim=-1)),
            map_elements=DecodedMap(map_out.points, mprob.values, mprob.indices),
            waypoints=plan.waypoints, future_current=future_current, future_planned=future_planned,
            future_occupancy=future_occ, state=state, grid=m.grid, lift=lift, intermediate=intermediate,
        )

    def _next_state(self, history: tuple[TemporalFrame, ...], gs: GaussianSet, tokens: list[str]) -> TemporalState:
        keep = self.cfg.model.temporal.history_frames
        if keep == 0:
            return TemporalState(())
        now = TemporalFrame(gs.means.detach(), gs.features.detach(),
                            torch.ones(gs.batch_size, dtype=torch.bool, device=gs.means.device))
        return TemporalState((tuple(history) + (now,))[-keep:], tuple(tokens))


def build_model(cfg: GaussianADConfig) -> GaussianAD:
    """Build the model; load backbone weights from ``cfg.model.backbone.pretrained`` if set.

    The loading report (missing / unexpected keys) is logged and kept as ``model.backbone_report``.
    """
    model = GaussianAD(cfg)
    model.backbone_report: WeightsReport | None = None
    if cfg.model.backbone.pretrained:
        report = load_backbone_weights(model.backbone, cfg.model.backbone.pretrained)
        model.backbone_report = report
        _log.warning("backbone weights: %s", report.summary())
    return model
