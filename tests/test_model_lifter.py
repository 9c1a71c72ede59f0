"""The depth lifter: its geometry, its per-cell depth targets, and that the occupancy loss reaches the
images from the first step."""

from __future__ import annotations

import math

import pytest
import torch

from datatools.grid import DEFAULT_GRID
from datatools.synth.cameras import CameraSpec
from model.config import LifterConfig, build_config
from model.data.synthetic import make_synthetic_batch
from model.losses.depth_loss import CellTargets, cell_targets, depth_losses
from model.nn.encoder import project_points
from model.nn.gaussianad import build_model, compute_losses
from model.nn.lifter import DepthLifter, _cell_rays, cell_centres, depth_bin_edges

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


def _projection(yaw_deg: float = 30.0, focal: float = 100.0, hw: tuple[int, int] = (64, 96)) -> torch.Tensor:
    """``(1, 1, 4, 4)`` pixel-from-ego of a camera 1.5 m up looking along ``yaw`` (nuScenes camera axes)."""
    spec = CameraSpec("CAM_TEST", yaw_deg, (1.0, 0.2, 1.5), focal, (hw[1] / 2, hw[0] / 2), 0)
    ego_from_cam = torch.tensor(spec.ego_from_cam(), dtype=torch.float32)
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = focal
    k[0, 2], k[1, 2] = hw[1] / 2, hw[0] / 2
    return (k @ torch.linalg.inv(ego_from_cam))[None, None]


def test_lifted_points_project_back_to_their_cells_at_their_depth():
    img_from_ego = _projection()
    h, w, stride = 4, 6, (16.0, 16.0)
    depth = torch.linspace(2.0, 40.0, h * w)[None, None]
    rays = _cell_rays(img_from_ego, (h, w), stride)
    means, per_pixel = rays.points(depth), rays.per_pixel
    uv, z = project_points(means.reshape(1, -1, 3), img_from_ego)
    assert torch.allclose(uv[0, 0], cell_centres(h, w, stride), atol=1e-3)
    assert torch.allclose(z[0, 0], depth[0, 0], atol=1e-4)
    assert per_pixel.item() == pytest.approx(1 / 100.0, rel=1e-5)        # 1 / focal


def test_depth_bins_are_linear_increasing_over_the_range():
    cfg = LifterConfig(enabled=True, depth_min=1.0, depth_max=61.0, depth_bins=10)
    e = depth_bin_edges(cfg)
    assert e[0].item() == pytest.approx(1.0) and e[-1].item() == pytest.approx(61.0)
    widths = e[1:] - e[:-1]
    assert bool((widths[1:] > widths[:-1]).all())                         # finer near the camera


def test_a_cell_whose_surface_is_outside_the_grid_draws_nothing():
    torch.manual_seed(0)
    cfg = LifterConfig(enabled=True, depth_min=1.0, depth_max=200.0, depth_bins=8)
    lifter = DepthLifter(16, cfg, DEFAULT_GRID, 0.25, 2.0)
    with torch.no_grad():
        last = lifter.head[-1]
        last.weight.zero_()
        last.bias.zero_()
        last.bias[cfg.depth_bins - 1] = 50.0                               # every cell at ~170 m
    gs, out = lifter(torch.randn(1, 16, 4, 6), _projection(), (64, 96))
    assert bool((out.depth > 100).all())
    assert torch.count_nonzero(gs.opacities) == 0
    lo, hi = torch.tensor(DEFAULT_GRID.range_min), torch.tensor(DEFAULT_GRID.range_max)
    assert bool(((gs.means > lo) & (gs.means < hi)).all())                 # kept voxelizable


def test_cell_targets_take_each_cells_nearest_point():
    edges = torch.tensor([1.0, 5.0, 10.0, 20.0])
    # u, v, depth; two points in cell (cam 0, row 0, col 1), the nearer a car (4), the farther manmade
    points = torch.tensor([[20.0, 3.0, 12.0], [21.0, 4.0, 6.0], [3.0, 3.0, 30.0], [3.0, 20.0, 2.0],
                           [9.0, 9.0, 3.0]])
    camera = torch.tensor([0, 0, 0, 1, -1])
    sem = torch.tensor([15, 4, 11, 255, 4])
    t = cell_targets(points, camera, sem, (2, 3), (16.0, 16.0), 2, edges)
    # cells ((camera * h + row) * w + col): cam0 (0,0) -> 0, cam0 (0,1) -> 1, cam1 (1,0) -> 9; padding dropped
    assert t.cell.tolist() == [0, 1, 9]
    assert t.depth_bin.tolist() == [-1, 1, 0]                              # 30 m is beyond the last edge
    assert t.semantics.tolist() == [10, 3, -1]                             # 255: no class target
    logits = torch.zeros(2, 3, 2, 3, requires_grad=True)
    sem_logits = torch.zeros(2, 16, 2, 3, requires_grad=True)
    d, s = depth_losses(logits, sem_logits, t)
    assert d.item() == pytest.approx(math.log(3)) and s.item() == pytest.approx(math.log(16))
    (d + s).backward()
    assert logits.grad[0, :, 0, 1].abs().sum() > 0 and logits.grad[0, :, 0, 0].abs().sum() == 0


@pytest.mark.parametrize("lifter", [False, True])
def test_the_occupancy_loss_reaches_the_images_and_the_cross_attention_at_the_first_step(lifter):
    torch.manual_seed(0)
    off = {} if lifter else {"loss.depth_weight": 0.0, "loss.depth_semantic_weight": 0.0}   # they need a lifter
    cfg = build_config("tiny", {"model.lifter.enabled": lifter, **off})
    model = build_model(cfg).train()
    batch = make_synthetic_batch(cfg, batch_size=1, seed=0)
    losses = compute_losses(model(batch), batch, cfg)
    (losses.occupancy.weighted + losses.occupancy_lovasz.weighted).backward()

    def grad(module: torch.nn.Module) -> float:
        return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)

    assert grad(model.backbone) > 0 and grad(model.fpn) > 0
    assert grad(model.blocks[0].cross_attention) > 0
    if lifter:
        assert grad(model.lifter) > 0


def test_every_block_is_supervised_with_the_auxiliary_occupancy_loss():
    torch.manual_seed(0)
    cfg = build_config("tiny", {"model.lifter.enabled": True, "loss.occ_aux_weight": 1.0})
    model = build_model(cfg).train()
    batch = make_synthetic_batch(cfg, batch_size=1, seed=0)
    out = model(batch)
    assert len(out.intermediate) == cfg.model.encoder.num_blocks               # the lifted start + all but the last
    losses = compute_losses(out, batch, cfg)
    assert losses.occupancy_aux.samples == 1 and float(losses.occupancy_aux.value) > 0
    model.eval()
    with torch.no_grad():
        assert model(batch).intermediate == ()                                  # nothing kept outside training


def test_the_ground_prior_puts_a_fresh_lifters_ground_cells_on_the_ground():
    torch.manual_seed(0)
    cfg = LifterConfig(enabled=True, depth_min=1.0, depth_max=60.0, depth_bins=48, ground_prior_width=0.1)
    lifter = DepthLifter(16, cfg, DEFAULT_GRID, 0.25, 2.0)
    with torch.no_grad():
        lifter.head[-1].weight.zero_()
        lifter.head[-1].bias.zero_()                                         # the prior alone decides
    proj = _projection(yaw_deg=0.0, focal=80.0, hw=(64, 96))
    gs, out = lifter(torch.randn(1, 16, 8, 12), proj, (64, 96))
    means = gs.means.reshape(8, 12, 3)
    below = means[5:]                                                          # rows well below the horizon (v = 32)
    assert torch.allclose(below[..., 2], torch.zeros_like(below[..., 2]), atol=0.25)   # on z = 0 within a bin
    above = out.depth[0, 0, :3]                                                # rows above the horizon: far (sky)
    assert bool((above > 50).all())


@pytest.mark.parametrize("column_context", [0, 9])
def test_the_column_context_lets_a_cell_see_where_its_column_meets_the_ground(column_context):
    torch.manual_seed(0)
    cfg = LifterConfig(enabled=True, depth_bins=8, column_context=column_context)
    lifter = DepthLifter(16, cfg, DEFAULT_GRID, 0.25, 2.0).eval()
    img_from_ego = _projection(hw=(192, 192))
    feat = torch.randn(1, 16, 24, 24)
    changed = feat.clone()
    changed[0, :, 23, 3] += 1.0                                          # the bottom cell of column 3
    with torch.no_grad():
        a = lifter(feat, img_from_ego, (192, 192))[1].depth_logits[0, 0]   # (D, h, w)
        b = lifter(changed, img_from_ego, (192, 192))[1].depth_logits[0, 0]
    moved = (a - b).abs().amax(0)                                        # (h, w)
    # GroupNorm's statistics carry a small change to every cell; what reaches a cell directly is
    # many times that. Row 19 is 4 cells up: the same column against the median of the others.
    others = torch.cat([moved[19, :3], moved[19, 4:]]).median()
    if column_context:
        assert moved[19, 3] > 5 * others
    else:
        assert moved[19, 3] < 2 * others                                 # a 3x3 head does not reach it


def test_an_even_column_context_is_refused():
    with pytest.raises(ValueError, match="column_context"):
        build_config("tiny", {"model.lifter.column_context": "4"})


def test_class_balanced_depth_losses_weigh_every_class_the_same():
    torch.manual_seed(0)
    depth_logits, semantic_logits = torch.randn(1, 8, 2, 5), torch.randn(1, 16, 2, 5)
    # nine road cells (channel 10) and one car cell (channel 3), each with a depth bin
    targets = CellTargets(torch.arange(10), torch.arange(10) % 8, torch.tensor([10] * 9 + [3]))
    plain_d, plain_s = depth_losses(depth_logits, semantic_logits, targets)
    bal_d, bal_s = depth_losses(depth_logits, semantic_logits, targets, class_balanced=True)
    dl = depth_logits.permute(0, 2, 3, 1).reshape(10, 8)
    ce = torch.nn.functional.cross_entropy(dl, targets.depth_bin, reduction="none")
    assert plain_d.item() == pytest.approx(ce.mean().item(), rel=1e-5)
    assert bal_d.item() == pytest.approx(0.5 * (ce[:9].mean() + ce[9]).item(), rel=1e-5)
    sl = semantic_logits.permute(0, 2, 3, 1).reshape(10, 16)
    cs = torch.nn.functional.cross_entropy(sl, targets.semantics, reduction="none")
    assert plain_s.item() == pytest.approx(cs.mean().item(), rel=1e-5)
    assert bal_s.item() == pytest.approx(0.5 * (cs[:9].mean() + cs[9]).item(), rel=1e-5)
