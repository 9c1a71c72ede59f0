"""The full model on ``tiny``: shapes, finite gradients for every parameter, eval outputs, temporal
state and pruning."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from datatools.classes import OCC_EMPTY
from model.config import build_config, tiny_config
from model.data.synthetic import make_synthetic_batch
from model.nn.gaussianad import FutureReference, build_model, compute_losses
from model.nn.occupancy import NUM_OCC_CHANNELS
from model.nn.pruning import semantic_confidence

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


@pytest.fixture(scope="module")
def tiny_step():
    """One training forward/backward of the unmodified ``tiny`` preset on a 0.5 m label grid."""
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, future_repr_weight=0.5))   # every term on
    model = build_model(cfg).train()
    batch = make_synthetic_batch(cfg, batch_size=1, seed=0)
    out = model(batch)
    ref = FutureReference(tuple(g.detach() for g in out.future_planned), torch.ones(1, 6, dtype=torch.bool))
    losses = compute_losses(out, batch, cfg, future_reference=ref)
    losses.total.backward()
    return cfg, model, batch, out, losses


def test_every_parameter_gets_a_finite_gradient(tiny_step):
    cfg, model, _, _, losses = tiny_step
    assert all(t.samples == 1 for _, t in losses.terms() if t.weight)   # every term switched on (flow: weight 0)
    assert torch.isfinite(losses.total)
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    bad = [n for n, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert not bad, bad
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    # Hidden layers behind zero-initialised output layers legitimately start with zero gradient.
    assert sum(bool(g.abs().sum() > 0) for g in grads) >= 0.8 * len(grads)
    for name in ("anchor_means", "anchor_opacities", "planning.ego_query", "flow.out.weight", "flow.plan_cond.weight",
                 "planning.future_out.2.weight",
                 "temporal.conv.weight", "blocks.0.self_encoding.convs.0.weight", "neck.net.0.weight",
                 "backbone.conv1.weight"):
        assert dict(model.named_parameters())[name].grad.abs().sum() > 0, name


def test_output_shapes(tiny_step):
    cfg, _, _, out, _ = tiny_step
    h = cfg.model.heads
    x, y, z = cfg.model.grid.shape
    assert out.occ_log_probs.shape == (1, x, y, z, NUM_OCC_CHANNELS) and out.occupancy.shape == (1, x, y, z)
    assert int(out.occupancy.min()) >= 1 and int(out.occupancy.max()) <= OCC_EMPTY
    assert out.waypoints.shape == (1, h.future_steps, 3)
    assert out.boxes.boxes.shape == (1, h.num_agent_queries, 7)
    assert out.boxes.futures.shape == (1, h.num_agent_queries, h.num_modes, h.future_steps, 2)
    torch.testing.assert_close(out.boxes.future_probs.sum(-1), torch.ones(1, h.num_agent_queries))
    assert out.map_elements.polylines.shape == (1, h.num_map_queries, h.map_points, 2)
    assert out.flow.displacements.shape == (1, out.gaussians.num, h.future_steps, 3)
    assert out.gaussians.num >= cfg.model.num_gaussians            # the learnable ones, plus the lifted ones if any
    assert len(out.future_current) == len(out.future_planned) == h.future_steps
    assert out.future_occupancy is None            # training mode does not splat the forecasts
    assert len(out.state.frames) == cfg.model.temporal.history_frames


def test_flow_moves_only_dynamic_gaussians(tiny_step):
    _, _, _, out, _ = tiny_step
    dyn = out.flow.dynamic
    assert dyn.any() and (~dyn).any()                        # the random anchor classes give both kinds
    now = out.gaussians.means.detach()
    for k, fut in enumerate(out.future_current):
        moved = fut.means.detach() - now
        # dynamic Gaussians move by the head's cumulative displacement (small but non-zero at init:
        # the output layer starts at std 1e-3), the others not at all
        torch.testing.assert_close(moved[dyn], out.flow.displacements[:, :, k].detach()[dyn])
        assert (moved[dyn].norm(dim=-1) > 0).all(), k
        assert not moved[~dyn].any(), k
    steps = out.flow.displacements.detach().diff(dim=2)[dyn]        # the per-step increments
    assert (steps.norm(dim=-1) > 0).float().mean() > 0.99


@pytest.fixture(scope="module")
def small():
    cfg = build_config("tiny", {"model.num_gaussians": "1024", "model.label_grid.voxel_size": "1,1,1",
                                "model.grid.voxel_size": "2,2,2", "model.image_size": "64,96",
                                "model.prune_ratio": "0.25"})
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    batch = make_synthetic_batch(cfg, batch_size=2, seed=1)
    return cfg, model, batch


def test_eval_outputs_and_pruning(small):
    cfg, model, batch = small
    with torch.no_grad():
        out = model(batch)
    x, y, z = cfg.model.grid.shape
    assert out.future_occupancy.shape == (2, 6, x, y, z)
    lifted = 6 * (64 // 8) * (96 // 8)                           # one per stride-8 cell of each camera
    total = 1024 + lifted
    assert out.gaussians.num == total - int(0.25 * total)
    assert out.state.frames[0].means.shape[1] == total          # the temporal state keeps every Gaussian
    full = model.initial_gaussians(2)
    assert full.num == 1024                                      # the learnable ones
    conf = semantic_confidence(out.gaussians)
    assert torch.isfinite(conf).all()


def test_a_perturbed_flow_head_moves_dynamic_gaussians_by_its_bounded_steps(small):
    import copy

    cfg, model, batch = small
    moved_model = copy.deepcopy(model)
    head = moved_model.flow
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.copy_(torch.tensor([float(torch.atanh(torch.tensor(0.5))), 0.0, 0.0]))
        base = model(batch)
        out = moved_model(batch)
    step = 0.5 * cfg.model.heads.flow_max_step                     # max_step * tanh(atanh(0.5)) per step
    dyn = out.flow.dynamic
    assert dyn.any() and (~dyn).any()
    for k, fut in enumerate(out.future_current):
        moved = fut.means - out.gaussians.means
        want = torch.tensor([step * (k + 1), 0.0, 0.0]).expand_as(moved[dyn])
        torch.testing.assert_close(moved[dyn], want)
        assert not moved[~dyn].any()
    torch.testing.assert_close(out.occ_log_probs, base.occ_log_probs)       # the present is not moved


def test_occupancy_depends_on_the_images(small):
    import copy

    cfg, model, batch = small
    # A fresh model's refinement layers start at zero, so its Gaussians are the anchors whatever the
    # cameras see; with them perturbed (as training does) the occupancy must follow the images.
    seeing = copy.deepcopy(model)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for block in seeing.blocks:
            last = block.refine.mlp[-1]
            last.weight.copy_(0.05 * torch.randn(last.weight.shape, generator=gen))
    other = dataclasses.replace(batch, images=torch.flip(batch.images, dims=[-1]))
    with torch.no_grad():
        first, again, changed = seeing(batch), seeing(batch), seeing(other)
    torch.testing.assert_close(again.occ_log_probs, first.occ_log_probs)       # deterministic in eval
    assert float((changed.occ_log_probs - first.occ_log_probs).abs().max()) > 1e-2
    assert not torch.equal(changed.gaussians.means, first.gaussians.means)


def test_temporal_state_and_scene_reset(small):
    cfg, model, batch = small
    with torch.no_grad():
        first = model(batch)
        fresh = model(batch, prev_state=None)
        reset = model(batch, prev_state=first.state)             # is_first is True for both samples
        cont = model(dataclasses.replace(batch, is_first=torch.tensor([False, True]),
                                         prev_tokens=[batch.tokens[0], ""]), prev_state=first.state)
    # Features carry the history (a fresh model's refinement does not yet turn them into geometry).
    torch.testing.assert_close(reset.detection.logits, fresh.detection.logits)
    torch.testing.assert_close(reset.waypoints, fresh.waypoints)
    assert not torch.allclose(cont.detection.logits[0], fresh.detection.logits[0])
    torch.testing.assert_close(cont.detection.logits[1], fresh.detection.logits[1])
    with pytest.raises(ValueError, match="batch size|samples"):
        model(make_synthetic_batch(cfg, batch_size=1, seed=2), prev_state=first.state)


def test_neck_tokens_sit_on_their_bev_columns():
    from datatools.grid import DEFAULT_GRID, GridSpec
    from model.nn.gaussians import GaussianSet
    from model.nn.neck import SparseNeck

    grid = GridSpec(DEFAULT_GRID.range_min, DEFAULT_GRID.range_max, (1.0, 1.0, 1.0))
    neck = SparseNeck(8, grid, 1.0)
    means = torch.tensor([[[10.3, -20.6, 0.2], [-33.0, 7.9, -3.0], [40.1, 40.2, 2.5]]])
    n = means.shape[1]
    gs = GaussianSet(means, torch.ones(1, n, 3), torch.tensor([1.0, 0, 0, 0]).repeat(1, n, 1), torch.ones(1, n),
                     torch.zeros(1, n, 16), torch.randn(1, n, 8))
    tokens = neck(gs)
    pos = tokens.positions[0][tokens.mask[0]]
    dist = (pos[:, None, :2] - means[0, None, :, :2]).norm(dim=-1)              # (tokens, Gaussians)
    # Each Gaussian has a token on its own 4 m column (the strided convs also dilate around it, as
    # regular sparse convolutions do) and no token lies beyond that dilation.
    assert float(dist.min(dim=0).values.max()) <= 2.0 * 2 ** 0.5
    assert float(dist.min(dim=1).values.max()) <= 8.0


def test_history_continues_only_into_the_keyframe_that_follows_it():
    from model.nn.temporal import TemporalFrame, TemporalState, advance_history

    frame = TemporalFrame(torch.zeros(2, 5, 3), torch.zeros(2, 5, 4), torch.ones(2, dtype=torch.bool))
    eye, going_on = torch.eye(4).repeat(2, 1, 1), torch.zeros(2, dtype=torch.bool)
    state = TemporalState((frame,), ("tok-a", "tok-b"))
    # Row 1's previous keyframe is not the one its state came from (a keyframe skipped while sharding).
    moved, = advance_history(state, eye, going_on, 2, ["tok-a", "tok-skipped"])
    assert moved.valid.tolist() == [True, False]
    moved, = advance_history(state, eye, torch.tensor([True, False]), 2, ["tok-a", "tok-b"])
    assert moved.valid.tolist() == [False, True]
    restored = TemporalState((frame,))                     # from a checkpoint: no tokens, is_first decides
    moved, = advance_history(restored, eye, going_on, 2, ["tok-a", "tok-skipped"])
    assert moved.valid.tolist() == [True, True]
