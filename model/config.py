"""Model and loss configuration: frozen dataclasses, two presets, and validated dotted overrides.

Presets are built by explicit functions, :func:`tiny_config` (CPU tests and the demo) and
:func:`paper_config` (the published GaussianAD set-up). :func:`build_config` takes a preset name and
overrides such as ``{"model.num_gaussians": "2048", "loss.occ_weight": 2}``; an unknown key or a
value of the wrong type is rejected with an error that lists the keys that do exist.

Units: metres, seconds, radians. Frames: the current keyframe's ego frame unless stated otherwise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Union

from datatools.classes import SEMANTIC_CLASSES
from datatools.config_io import apply_overrides, from_dict, to_dict
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.horizons import FUTURE_STEPS
from datatools.label_groups import MAP_POINTS

DCN_IMPLS: tuple[str, ...] = ("auto", "torchvision", "torch")
"""Valid ``model.backbone.dcn_impl`` values (see :mod:`model.nn.deform_conv`)."""

__all__ = [
    "BackboneConfig", "FPNConfig", "EncoderConfig", "TemporalConfig", "LifterConfig", "SplatConfig", "HeadsConfig",
    "ModelConfig", "LossConfig", "GaussianADConfig", "tiny_config", "paper_config", "build_config",
    "preset_names", "override_config", "config_to_dict", "config_from_dict", "OverrideValue", "DCN_IMPLS",
]

OverrideValue = Union[str, int, float, bool, tuple, list]


@dataclass(frozen=True)
class BackboneConfig:
    """ResNet image backbone.

    Attributes:
        depth: 18, 34, 50 or 101.
        width: channels of the stem and of stage 1 (64 in torchvision; smaller only for ``tiny``,
            which then cannot load published weights).
        dcn_stages: per stage 1..4, whether the 3x3 conv of each bottleneck is a modulated
            deformable convolution (DCNv2, plain PyTorch; bottleneck ResNets only).
        out_indices: stages (0-based) whose outputs feed the FPN.
        frozen_stages: -1 trains everything; 0 freezes the stem; k freezes the stem and stages 1..k.
        norm_eval: keep BatchNorm in eval mode while training (frozen statistics, as mmdet does).
        with_cp: gradient checkpointing per residual block (less memory, ~30 % more time).
        caffe_style: mmdet's ``style='caffe'`` (stride in the bottleneck's 1x1 conv) with BGR 0..255
            mean-subtracted input, as FCOS3D's ResNet-101-DCN weights expect; False for torchvision
            weights.
        pretrained: path of a torchvision- or mmdet-style checkpoint to load ("" loads nothing).
        dcn_impl: deformable convolution kernels: ``auto`` (torchvision's when it works beside the
            installed torch, else plain PyTorch), ``torchvision`` or ``torch`` (see model.nn.deform_conv).
    """

    depth: int = 101
    width: int = 64
    dcn_stages: tuple[bool, bool, bool, bool] = (False, False, True, True)
    out_indices: tuple[int, ...] = (1, 2, 3)
    frozen_stages: int = 1
    norm_eval: bool = True
    with_cp: bool = False
    caffe_style: bool = False
    pretrained: str = ""
    dcn_impl: str = "auto"


@dataclass(frozen=True)
class FPNConfig:
    """Feature pyramid: ``num_levels`` outputs of ``channels`` each (extra levels by strided conv)."""

    channels: int = 128
    num_levels: int = 4


@dataclass(frozen=True)
class EncoderConfig:
    """Gaussian encoder blocks (self-encoding, image cross-attention, refinement).

    Attributes:
        num_blocks: encoder blocks.
        num_groups: attention groups of the deformable cross-attention (channels split evenly).
        num_learnable_points: key points per Gaussian predicted from its feature (besides the 7 fixed).
        fixed_point_scale: the 6 fixed key points sit at ``±fixed_point_scale · σ`` on the local axes.
        learnable_point_range: learned key points lie within ``±range · σ`` of the mean.
        self_voxel_size: voxel edge (m) for the sparse-convolution self-encoding.
        self_conv_layers: submanifold 3x3x3 convolutions per self-encoding.
        max_mean_delta: bound (m) on the mean update of one refinement.
        ffn_ratio: hidden width of the FFN as a multiple of the embedding width.
        dropout: dropout in attention outputs and FFN.
    """

    num_blocks: int = 4
    num_groups: int = 4
    num_learnable_points: int = 6
    fixed_point_scale: float = 1.0
    learnable_point_range: float = 3.0
    self_voxel_size: float = 0.5
    self_conv_layers: int = 2
    max_mean_delta: float = 2.0
    ffn_ratio: int = 4
    dropout: float = 0.1


@dataclass(frozen=True)
class TemporalConfig:
    """4D sparse-convolution fusion of the previous frames' Gaussians.

    Attributes:
        history_frames: previous keyframes kept in the temporal state (0 disables the history,
            the fusion still runs on the current frame alone so every parameter is always used).
        after_block: index of the encoder block after which the fusion runs.
        voxel_size: voxel edge (m) of the (t, x, y, z) sparse grid.
    """

    history_frames: int = 4
    after_block: int = 0
    voxel_size: float = 0.5


@dataclass(frozen=True)
class SplatConfig:
    """Gaussian-to-voxel splatting (see :mod:`model.nn.splat`).

    Attributes:
        cutoff_sigma: a Gaussian reaches voxel centres within Mahalanobis distance ``k``.
        max_radius: cap (voxels) on the half-width of the box of voxels a Gaussian is tested against.
        chunk_pairs: (Gaussian, voxel) pairs processed at once; bounds the splatting memory.
        eps: density floor of the empty-class rule (see :mod:`model.nn.occupancy`).
    """

    cutoff_sigma: float = 3.0
    max_radius: int = 4
    chunk_pairs: int = 250_000
    eps: float = 1e-4


@dataclass(frozen=True)
class LifterConfig:
    """Gaussians lifted from the images by a per-pixel depth distribution (:mod:`model.nn.lifter`).

    Attributes:
        enabled: add one Gaussian per feature cell of every camera (on top of the ``num_gaussians``
            learnable ones), placed at the cell's predicted depth with the cell's predicted class.
        level: the FPN level the depth head reads and the Gaussians are lifted from (0: the finest).
        depth_min / depth_max: metres, the range of the depth bins (linear-increasing).
        depth_bins: number of depth bins.
        init_opacity: opacity of a lifted Gaussian before training (its residual starts at 0).
        ground_prior_width: > 0 adds to the depth logits a prior centred (in log depth, this
            standard deviation) where each cell's ray meets the ego frame's ground plane; 0 = none.
        column_context: > 0 adds to the depth head a vertical convolution over this many cells of
            the cell's image column (odd), so a facade's, a tree's or a car's cell sees the cells
            below it, down to where the object stands on the ground, whose depth the ray gives;
            0 = none (the head sees a 3x3 neighbourhood of cells).
    """

    enabled: bool = False
    level: int = 0
    depth_min: float = 1.0
    depth_max: float = 60.0
    depth_bins: int = 48
    init_opacity: float = 0.5
    ground_prior_width: float = 0.0
    column_context: int = 0


@dataclass(frozen=True)
class HeadsConfig:
    """Sparse neck, perception, motion, flow and planning heads.

    Attributes:
        neck_voxel_size: voxel edge (m) the Gaussians are voxelized at for the sparse 3D CNN.
        num_agent_queries / num_map_queries: query counts.
        decoder_layers: query-decoder layers for agents and map elements.
        num_heads: attention heads of all query decoders.
        map_points: points per map polyline (the labels' ``datatools.label_groups.MAP_POINTS``).
        map_range: ``(xmin, ymin, xmax, ymax)`` of the vector-map patch, ego frame.
        num_modes: motion modes per agent.
        future_steps: future keyframes (6 = 3 s at 2 Hz) of motion, flow and planning.
        dt: seconds between keyframes.
        planning_layers: decoder layers of the ego query.
        use_ego_history: feed the ego's past waypoints to the planner (off in the paper's setting).
        flow_max_step: bound (m) on one step of a Gaussian's predicted displacement.
        flow_from_plan: condition each step of the Gaussian flow on the ego token and the planner's
            first-pass waypoint of that step (the paper's Eq. 6, ``r^{T+k} = f_r(r^T, w^{T+k})``);
            False predicts the flow from the Gaussians alone.
        plan_from_future: the planner reads the flowed Gaussians ``r^{T+1..T+F}`` and refines its
            waypoints from them (the paper's Eq. 8 / Fig. 2); False keeps the first-pass plan.
        det_queries_from_tokens: the agent queries start at the highest-scoring BEV tokens of a
            per-token class head (two-stage, :mod:`model.nn.detection`; needs ``loss.det_token_weight``).
        plan_velocity_base: the planner predicts its deviation from the constant-velocity
            extrapolation of the ego history (needs ``use_ego_history``; not in the paper).
    """

    neck_voxel_size: float = 0.5
    num_agent_queries: int = 300
    num_map_queries: int = 100
    decoder_layers: int = 3
    num_heads: int = 8
    map_points: int = MAP_POINTS
    map_range: tuple[float, float, float, float] = (-30.0, -15.0, 30.0, 15.0)
    num_modes: int = 6
    future_steps: int = FUTURE_STEPS
    dt: float = 0.5
    planning_layers: int = 3
    use_ego_history: bool = False
    flow_max_step: float = 10.0
    flow_from_plan: bool = True
    plan_from_future: bool = True
    plan_velocity_base: bool = False
    det_queries_from_tokens: bool = False


@dataclass(frozen=True)
class ModelConfig:
    """The whole model.

    Attributes:
        image_size: ``(H, W)`` pixels of the input images the model is built for (any size that is a
            multiple of 32 runs; this one is used by benchmarks and synthetic batches).
        num_cameras: cameras per sample (6, order ``datatools.records.CAMERA_CHANNELS``).
        grid: the grid occupancy is predicted on (same range as ``label_grid``; its voxel must be an
            integer multiple of the label voxel, labels are pooled to it, see :mod:`model.losses.label_pool`).
        label_grid: the grid of the label store (the batch's occupancy arrays).
        num_gaussians: learnable (anchor) Gaussians per sample; the lifter, when enabled, adds
            ``num_cameras * h * w`` more (one per feature cell of its FPN level).
        embed_dim: feature width of Gaussians, FPN and queries.
        scale_min / scale_max: bounds (m) of a Gaussian's standard deviations.
        init_scale: initial standard deviation (m).
        init_opacity: initial opacity.
        prune_ratio: fraction of Gaussians removed at inference, lowest semantic confidence first.
        init_from_labels: a fresh training run starts the learnable initial Gaussians on the
            training split's per-voxel label prior (:meth:`model.nn.gaussianad.GaussianAD.init_anchors_from_prior`)
            instead of the paper's uniform start, and the planner on the split's mean trajectory
            (:meth:`~model.nn.gaussianad.GaussianAD.init_plan_from_mean`); off in ``paper``, on in ``tiny``.
        prior_opacity / prior_logit: opacity and class logit of the Gaussians placed on the prior.
        prior_share: at most this share of ``num_gaussians`` is placed on the prior; the others keep
            the uniform start, free to draw what the prior cannot know (a building, a parked car).
    """

    image_size: tuple[int, int] = (896, 1600)
    num_cameras: int = 6
    grid: GridSpec = DEFAULT_GRID
    label_grid: GridSpec = DEFAULT_GRID
    num_gaussians: int = 25600
    embed_dim: int = 128
    scale_min: float = 0.08
    scale_max: float = 0.64
    init_scale: float = 0.5
    init_opacity: float = 0.1
    prune_ratio: float = 0.0
    init_from_labels: bool = False
    prior_opacity: float = 0.9
    prior_logit: float = 5.0
    prior_share: float = 1.0
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    fpn: FPNConfig = field(default_factory=FPNConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    lifter: LifterConfig = field(default_factory=LifterConfig)
    splat: SplatConfig = field(default_factory=SplatConfig)
    heads: HeadsConfig = field(default_factory=HeadsConfig)


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and options. A weight of 0 switches its term off (it is then not computed).

    Attributes:
        occ_weight / occ_lovasz_weight: occupancy cross-entropy and Lovász-softmax.
        occ_aux_weight: the same cross-entropy (and Lovász when ``occ_lovasz_weight`` is set) on the
            Gaussians after every encoder block but the last, and on the lifted start
            (GaussianFormer's ``apply_loss_type='all'``): every block learns to draw the scene.
        depth_weight: cross-entropy of the lifter's depth bins against the nearest LiDAR point of
            each feature cell (the ``camera_depth`` label group; :mod:`model.losses.depth_loss`).
        depth_semantic_weight: cross-entropy of the lifter's per-cell classes against that point's
            lidarseg class.
        depth_class_balanced: both camera-depth terms averaged within each class of the cells'
            nearest points first, then over the classes (the road's many cells and a car's few weigh
            the same); else one mean over the cells.
        occ_class_weights: cross-entropy weights of the 17 predicted classes in the order
            ``1..16, empty`` (current and future occupancy); empty tuple: derived from the training
            shards' label counts when ``occ_class_weights_from_labels`` is set, else all 1.
        occ_class_weights_from_labels: the trainer fills empty ``occ_class_weights`` with
            ``model.losses.occupancy_loss.class_weights_from_counts`` of the voxel counts of the shards it
            trains on, and records them in the run's configuration (:mod:`model.losses.class_weights`).
        use_camera_mask: restrict occupancy losses to ``mask_camera`` where the sample has one.
        det_cls_weight / det_box_weight: detection focal and L1 terms.
        det_velocity_weight: weight of the velocity components inside the box L1.
        det_token_weight: focal loss of the BEV tokens' class heatmap (the token nearest each box
            centre is positive for its class) when ``heads.det_queries_from_tokens`` is on.
        map_cls_weight / map_pts_weight: vector-map focal and point terms.
        motion_weight / motion_cls_weight: winner-takes-all regression and mode classification.
        plan_weight: trajectory L1 (GenAD's planning regression); plan_yaw_weight scales its yaw part.
        future_occ_weight / future_lovasz_weight: the future-scene objective against future labels.
        future_repr_weight: against the representation from future observations (the paper's
            ``J_re``). 0 by default: the shards do not carry the future keyframes' images, so the
            trainer has no reference to compare with; a caller that encodes future observations
            (``GaussianAD.future_reference``) and passes them to ``compute_losses`` sets it.
        future_loss_steps: future steps (1-based) the future-scene terms supervise; all six by
            default, ``tiny`` takes the 1 s / 2 s / 3 s horizons (2, 4, 6) to halve the splatting.
        flow_weight: optional direct supervision of Gaussian flow by the label's voxel flow (not in
            the paper; 0 by default).
        focal_alpha / focal_gamma: focal-loss parameters of detection and map classification.
        future_labels_in_future_frame: False (default, what ``build-occ`` writes): future labels are
            resampled into the current ego frame, and the predicted Gaussians are compared after
            ``T_true @ T_plan^-1`` (identity for a perfect plan, so planning errors cost future
            loss); True: labels in each future keyframe's own frame, compared in the planned frame.
    """

    occ_weight: float = 1.0
    occ_lovasz_weight: float = 1.0
    occ_aux_weight: float = 0.0
    depth_weight: float = 0.0
    depth_semantic_weight: float = 0.0
    depth_class_balanced: bool = False
    occ_class_weights: tuple[float, ...] = ()
    occ_class_weights_from_labels: bool = True
    use_camera_mask: bool = True
    det_cls_weight: float = 2.0
    det_box_weight: float = 0.25
    det_velocity_weight: float = 0.2
    det_token_weight: float = 0.0
    map_cls_weight: float = 2.0
    map_pts_weight: float = 5.0
    motion_weight: float = 0.2
    motion_cls_weight: float = 0.2
    plan_weight: float = 1.0
    plan_yaw_weight: float = 0.5
    future_occ_weight: float = 0.5
    future_lovasz_weight: float = 0.5
    future_repr_weight: float = 0.0
    future_loss_steps: tuple[int, ...] = tuple(range(1, FUTURE_STEPS + 1))
    flow_weight: float = 0.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    future_labels_in_future_frame: bool = False


@dataclass(frozen=True)
class GaussianADConfig:
    """A preset name plus the model and loss configuration (the trainer adds its own beside it)."""

    name: str
    model: ModelConfig
    loss: LossConfig


def paper_config() -> GaussianADConfig:
    """The paper's set-up: ResNet-101-DCN (caffe style, as FCOS3D's weights), FPN 4 x 128, 25,600
    Gaussians, 4 blocks, 1600x896 input, the 200x200x16 grid at 0.5 m, 4 frames of history."""
    model = ModelConfig(backbone=BackboneConfig(caffe_style=True))
    return _validated(GaussianADConfig(name="paper", model=model, loss=LossConfig()))


def tiny_config() -> GaussianADConfig:
    """A CPU-sized model for tests and the demo.

    1,536 learnable Gaussians on the training labels' prior plus 1,440 lifted from the images
    (:mod:`model.nn.lifter`), 2 blocks, a narrow ResNet-18 (no DCN) with a 3-level FPN, 96x160 images,
    occupancy on a 1 m x 1 m x 0.5 m grid (100x100x16) pooled 2x2x1 from the 0.5 m label grid (the
    road is one 0.5 m layer: a 1 m layer would draw it twice as thick), one history frame,
    future-scene loss at the 1 s / 2 s / 3 s steps (cross-entropy only). Beyond the paper: the
    learnable Gaussians and the planner start from the training labels' priors (``init_from_labels``),
    the lifted Gaussians draw what the prior cannot know (their depth and class learn from LiDAR,
    ``camera_depth``), every encoder block is supervised, the agent queries start at the BEV tokens
    (``det_queries_from_tokens``), and the planner reads the ego history (``use_ego_history``), which
    a single frame cannot show.
    Its trainer defaults are :func:`model.train.train_config.preset_train_config`'s.
    """
    grid = GridSpec(DEFAULT_GRID.range_min, DEFAULT_GRID.range_max, (1.0, 1.0, 0.5))
    model = ModelConfig(
        image_size=(96, 160), grid=grid, num_gaussians=1536, embed_dim=64,
        scale_min=0.25, scale_max=2.0, init_scale=0.8, init_opacity=0.1, init_from_labels=True, prior_share=1.0,
        lifter=LifterConfig(enabled=True, level=0, ground_prior_width=0.5),
        backbone=BackboneConfig(depth=18, width=32, dcn_stages=(False, False, False, False),
                                out_indices=(1, 2, 3), frozen_stages=-1, norm_eval=False),
        fpn=FPNConfig(channels=64, num_levels=3),
        encoder=EncoderConfig(num_blocks=2, num_groups=4, num_learnable_points=2, self_voxel_size=1.0,
                              self_conv_layers=1, max_mean_delta=3.0, ffn_ratio=2, dropout=0.0),
        temporal=TemporalConfig(history_frames=1, after_block=0, voxel_size=2.0),
        splat=SplatConfig(cutoff_sigma=3.0, max_radius=3, chunk_pairs=250_000),
        heads=HeadsConfig(neck_voxel_size=1.0, num_agent_queries=32, num_map_queries=16, decoder_layers=1,
                          num_heads=4, num_modes=3, planning_layers=1, use_ego_history=True,
                          plan_velocity_base=True, det_queries_from_tokens=True),
    )
    # Occupancy losses over every voxel, as the headline metric counts them: trained only inside
    # mask_camera, the refinement drifts unsupervised outside it, where the prior start is all there is
    # to know (IoU over all voxels fell from 39.0 % to 31.5 % in 50 steps while inside the mask it rose).
    # Unweighted cross-entropy: the class weights counted from the training labels (the default, on in
    # `paper`) drew rare classes over the empty space of a short CPU run and held IoU at half the
    # input-free prior (bench/learning.py, world seed 3, 200 steps: IoU 19.9 % weighted, 41.2 %
    # unweighted, prior 40.2 %).
    # No Lovász term on the future steps: its sort over every voxel of three more grids made a CPU step
    # 1.5x slower for the same held-out numbers (bench/learning.py, world seed 1, 300 steps: IoU 40.6 %
    # without, 40.4 % with; forecast IoU 42.4 % and 42.2 %; plan L2 1.77 and 1.79 m).
    # The cameras decide what the prior cannot know: 1,440 Gaussians lifted from the images (one per
    # stride-8 cell of each camera) at a depth learnt from the keyframe's LiDAR and started on the
    # ground plane, every block supervised, and agent queries seeded at the BEV tokens that look like
    # objects; the 1,536 learnable Gaussians all start on the prior (the lifted ones are the free
    # ones now). On world seed 1 at 300 steps this took the cameras' share (the model against itself
    # with another scene's images) from +0.1 IoU / +1.2 mIoU points to +1.4 / +2.3, and at 600 steps
    # on the untuned seeds 3 and 4 to +7.2 / +5.9 and +5.0 / +6.9 (docs/benchmarks.md).
    loss = LossConfig(future_loss_steps=(2, 4, 6), use_camera_mask=False, occ_class_weights_from_labels=False,
                      future_lovasz_weight=0.0, occ_aux_weight=1.0, depth_weight=1.0, depth_semantic_weight=1.0,
                      det_token_weight=1.0)
    return _validated(GaussianADConfig(name="tiny", model=model, loss=loss))


_PRESETS: dict[str, Callable[[], GaussianADConfig]] = {"tiny": tiny_config, "paper": paper_config}


def preset_names() -> tuple[str, ...]:
    """Names :func:`build_config` accepts."""
    return tuple(_PRESETS)


def build_config(name: str, overrides: Mapping[str, OverrideValue] | None = None) -> GaussianADConfig:
    """A preset with dotted-key overrides applied and validated.

    Args:
        name: ``"tiny"`` or ``"paper"``.
        overrides: e.g. ``{"model.num_gaussians": "2048", "model.grid.voxel_size": "1,1,1",
            "loss.occ_weight": 2}``. Strings are parsed to the field's type, other values must
            already have it (the rules are :mod:`datatools.config_io`'s).
    Raises:
        ValueError: unknown preset, unknown key (the message lists the valid ones), bad value, or a
            combination that cannot work (e.g. a prediction grid that does not tile the label grid).
    """
    if name not in _PRESETS:
        raise ValueError(f"unknown config preset {name!r}; choose one of {', '.join(_PRESETS)}")
    return override_config(_PRESETS[name](), overrides)


def override_config(cfg: GaussianADConfig, overrides: Mapping[str, OverrideValue] | None) -> GaussianADConfig:
    """``cfg`` with dotted-key overrides applied and validated (:func:`build_config`'s rules; the
    preset ``name`` stays). A group may be given as a mapping of its fields (``{"loss": {...}}``).

    Raises:
        ValueError: unknown key (the message lists the valid ones), bad value, or a combination that
            cannot work.
    """
    # All fields of one dataclass are applied together: one at a time, a grid's new range with its old
    # voxel (or the other corner) may not be a whole number of voxels although the finished grid is.
    return _validated(apply_overrides(cfg, overrides, fixed=("name",)))


def _validated(cfg: GaussianADConfig) -> GaussianADConfig:
    m = cfg.model
    problems: list[str] = []
    if m.backbone.depth not in (18, 34, 50, 101):
        problems.append(f"model.backbone.depth must be 18, 34, 50 or 101, got {m.backbone.depth}")
    if m.backbone.dcn_impl not in DCN_IMPLS:
        problems.append(f"model.backbone.dcn_impl must be one of {', '.join(DCN_IMPLS)}, got {m.backbone.dcn_impl!r}")
    if m.backbone.depth in (18, 34) and any(m.backbone.dcn_stages):
        problems.append("model.backbone.dcn_stages needs a bottleneck ResNet (depth 50 or 101)")
    if not m.backbone.out_indices or any(i not in (0, 1, 2, 3) for i in m.backbone.out_indices):
        problems.append(f"model.backbone.out_indices must be stages 0..3, got {m.backbone.out_indices}")
    if m.fpn.num_levels < len(m.backbone.out_indices):
        problems.append("model.fpn.num_levels must be at least len(model.backbone.out_indices)")
    if m.fpn.channels != m.embed_dim:
        problems.append(f"model.fpn.channels ({m.fpn.channels}) must equal model.embed_dim ({m.embed_dim})")
    if m.embed_dim % m.encoder.num_groups or m.embed_dim % m.heads.num_heads:
        problems.append("model.embed_dim must be divisible by encoder.num_groups and heads.num_heads")
    if m.num_gaussians < 1:
        problems.append("model.num_gaussians must be positive")
    if not 0 < m.scale_min <= m.init_scale <= m.scale_max:
        problems.append("model needs 0 < scale_min <= init_scale <= scale_max")
    if not 0 < m.prior_share <= 1:
        problems.append(f"model.prior_share must lie in (0, 1], got {m.prior_share}")
    if not 0 < m.init_opacity < 1 or not 0 < m.prior_opacity < 1:
        problems.append("model.init_opacity and model.prior_opacity must lie in (0, 1)")
    if not 0 <= m.prune_ratio < 1:
        problems.append("model.prune_ratio must lie in [0, 1)")
    if m.grid.range_min != m.label_grid.range_min or m.grid.range_max != m.label_grid.range_max:
        problems.append("model.grid and model.label_grid must cover the same range")
    else:
        for a in range(3):
            ratio = m.grid.voxel_size[a] / m.label_grid.voxel_size[a]
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                problems.append(f"model.grid voxel {m.grid.voxel_size} must be an integer multiple of the "
                                f"label voxel {m.label_grid.voxel_size}")
                break
    if m.encoder.num_blocks < 1 or not 0 <= m.temporal.after_block < m.encoder.num_blocks:
        problems.append("model.temporal.after_block must index an encoder block")
    lf = m.lifter
    if lf.enabled and not 0 <= lf.level < m.fpn.num_levels:
        problems.append(f"model.lifter.level must index an FPN level (0..{m.fpn.num_levels - 1}), got {lf.level}")
    if not 0 < lf.depth_min < lf.depth_max or lf.depth_bins < 2:
        problems.append("model.lifter needs 0 < depth_min < depth_max and depth_bins >= 2")
    if lf.ground_prior_width < 0:
        problems.append("model.lifter.ground_prior_width must be >= 0")
    if lf.column_context < 0 or (lf.column_context > 0 and lf.column_context % 2 == 0):
        problems.append(f"model.lifter.column_context must be 0 or an odd number of cells, not {lf.column_context}")
    if not 0 < lf.init_opacity < 1:
        problems.append("model.lifter.init_opacity must lie in (0, 1)")
    if (cfg.loss.depth_weight or cfg.loss.depth_semantic_weight) and not lf.enabled:
        problems.append("loss.depth_weight and loss.depth_semantic_weight need model.lifter.enabled")
    if m.temporal.history_frames < 0:
        problems.append("model.temporal.history_frames must be >= 0")
    if m.splat.cutoff_sigma <= 0 or m.splat.max_radius < 0 or m.splat.chunk_pairs < 1:
        problems.append("model.splat needs cutoff_sigma > 0, max_radius >= 0, chunk_pairs >= 1")
    h = m.heads
    if h.map_range[0] >= h.map_range[2] or h.map_range[1] >= h.map_range[3]:
        problems.append(f"model.heads.map_range must be (xmin, ymin, xmax, ymax), got {h.map_range}")
    if min(h.num_agent_queries, h.num_map_queries, h.num_modes, h.future_steps, h.map_points) < 1:
        problems.append("model.heads query, mode, step and point counts must be positive")
    if h.det_queries_from_tokens != (cfg.loss.det_token_weight > 0):
        problems.append("model.heads.det_queries_from_tokens and loss.det_token_weight > 0 go together "
                        "(the token class head is trained only by that term)")
    if h.plan_velocity_base and not h.use_ego_history:
        problems.append("model.heads.plan_velocity_base needs model.heads.use_ego_history")
    if any(k < 1 or k > h.future_steps for k in cfg.loss.future_loss_steps):
        problems.append(f"loss.future_loss_steps must lie in 1..{h.future_steps}, got {cfg.loss.future_loss_steps}")
    weights = cfg.loss.occ_class_weights
    channels = len(SEMANTIC_CLASSES) + 1           # the semantic classes, then empty (model.nn.occupancy)
    if weights and len(weights) != channels:
        problems.append(f"loss.occ_class_weights needs {channels} values (classes 1..16, empty), "
                        f"got {len(weights)}")
    for f in dataclasses.fields(cfg.loss):
        v = getattr(cfg.loss, f.name)
        if f.name.endswith("_weight") and isinstance(v, float) and v < 0:
            problems.append(f"loss.{f.name} must be >= 0")
    if problems:
        raise ValueError(f"invalid {cfg.name!r} config: " + "; ".join(problems))
    return cfg


def config_to_dict(cfg: Any) -> Any:
    """A config (or any part of it) -> plain JSON-able dict (checkpoints record it)."""
    return to_dict(cfg)


def config_from_dict(data: Mapping[str, Any]) -> GaussianADConfig:
    """Inverse of :func:`config_to_dict`; unknown keys raise ValueError."""
    return _validated(from_dict(GaussianADConfig, data))
