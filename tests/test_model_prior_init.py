"""The learnable initial Gaussians can start on a per-voxel label prior: they then draw it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datatools.classes import OCC_EMPTY
from datatools.grid import GridSpec
from model.config import build_config
from model.eval.evaluate import upsample_labels
from model.eval.metrics.occupancy import occupancy_metrics
from model.nn.gaussianad import build_model
from model.nn.gaussians import anchors_from_prior
from model.nn.occupancy import occupancy_classes, occupancy_log_probs
from model.nn.splat import splat_gaussians

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

GRID = GridSpec((-20.0, -20.0, -4.0), (20.0, 20.0, 4.0), (1.0, 1.0, 1.0))


def _prior() -> np.ndarray:
    """A road layer (11), a kerb strip (13) and two cars (4) on GRID."""
    labels = np.full(GRID.shape, OCC_EMPTY, np.uint8)
    labels[:, :, 3] = 11
    labels[:, 30:, 3] = 13
    labels[10:14, 5:7, 4:6] = 4
    labels[25:30, 20:22, 4:6] = 4
    return labels


def test_anchors_cover_the_prior_with_its_classes_and_respect_the_budget():
    labels = _prior()
    a = anchors_from_prior(labels, GRID, 300, 0.25, 2.0)
    assert 0 < len(a.classes) <= 300
    assert set(a.classes.tolist()) == {4, 11, 13}
    assert np.all((a.scales >= 0.25) & (a.scales <= 2.0))
    # Every anchor lies among occupied voxels: its voxel, or a neighbour, is occupied.
    idx = np.floor((a.means - np.asarray(GRID.range_min)) / 1.0).astype(int)
    assert all((labels[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2, max(k - 1, 0):k + 2] != OCC_EMPTY).any()
               for i, j, k in idx)
    # A road anchor is flat, like the road.
    road = a.classes == 11
    assert np.all(a.scales[road, 2] < a.scales[road, 0])
    assert len(anchors_from_prior(np.full(GRID.shape, OCC_EMPTY, np.uint8), GRID, 300, 0.25, 2.0).classes) == 0
    with pytest.raises(ValueError, match="not on the grid"):
        anchors_from_prior(labels[:-1], GRID, 300, 0.25, 2.0)


def test_a_fresh_model_started_on_the_prior_draws_it():
    overrides = {"model.label_grid.range_min": "-20,-20,-4", "model.label_grid.range_max": "20,20,4",
                 "model.label_grid.voxel_size": "1,1,1", "model.grid.range_min": "-20,-20,-4",
                 "model.grid.range_max": "20,20,4", "model.grid.voxel_size": "1,1,1", "model.num_gaussians": "1200"}
    cfg = build_config("tiny", overrides)
    torch.manual_seed(0)
    model = build_model(cfg)
    labels = _prior()

    def drawn() -> np.ndarray:
        g = model.initial_gaussians(1)
        s = cfg.model.splat
        field = splat_gaussians(g, cfg.model.grid, s.cutoff_sigma, s.max_radius, s.chunk_pairs)
        return upsample_labels(occupancy_classes(occupancy_log_probs(field, s.eps))[0].numpy(), GRID.shape)

    with torch.no_grad():
        before = occupancy_metrics(drawn(), labels)
        placed = model.init_anchors_from_prior(labels, cfg.model.label_grid)
        after = occupancy_metrics(drawn(), labels)
    assert 0 < placed <= 1200
    assert before.iou < 0.2                       # the uniform start draws (almost) nothing
    assert after.iou > 0.8 and after.miou > 0.6   # the prior start draws the prior
    assert all(p.requires_grad for p in (model.anchor_means, model.anchor_semantics))  # still learnable


def test_a_fresh_planner_started_on_a_mean_plan_outputs_it():
    from model.data.synthetic import make_synthetic_batch

    # the mean-plan start proper; with the velocity base (tiny's default) see test_model_plan_velocity.py
    cfg = build_config("tiny", {"model.num_gaussians": "256", "model.heads.plan_velocity_base": "false"})
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    mean = np.stack([0.94 + 3.0 * np.arange(1, 7), 0.1 * np.arange(1, 7) ** 2], 1)
    model.init_plan_from_mean(mean)
    batch = make_synthetic_batch(cfg, batch_size=1, seed=0)
    with torch.no_grad():
        plan = model(batch).waypoints[0, :, :2].numpy()
    assert np.abs(plan - mean).max() < 0.02      # the refinement from the flowed Gaussians starts near zero
    with pytest.raises(ValueError, match="mean plan"):
        model.init_plan_from_mean(mean[:5])


@pytest.mark.slow
def test_a_fresh_training_run_starts_on_the_training_splits_priors(tmp_path):
    import train_data

    from model.data.loader import resolve_data_source
    from model.eval.metrics.baselines import fit_training_priors
    from model.train.loop import TrainRun, _init_from_training_labels
    from model.train.train_config import TrainConfig
    from shards.reader import open_shards

    shards = train_data.build_shards(tmp_path / "b", scenes=2, samples=4, flags_of=lambda i: train_data.ALL)
    cfg = build_config("tiny", {**train_data.MICRO_OVERRIDES, "model.heads.plan_velocity_base": "false"})
    assert cfg.model.init_from_labels                  # tiny's default
    run = TrainRun(tmp_path / "run", cfg, TrainConfig(steps=1), resolve_data_source(None, str(shards)))
    torch.manual_seed(0)
    model = build_model(cfg)
    placed = _init_from_training_labels(model, run)
    priors = fit_training_priors(open_shards(shards))
    budget = int(cfg.model.num_gaussians * cfg.model.prior_share)
    assert budget == cfg.model.num_gaussians          # tiny: every learnable Gaussian may go on the prior
    expected = anchors_from_prior(priors.occupancy.labels, cfg.model.label_grid, budget,
                                  cfg.model.scale_min, cfg.model.scale_max)
    assert placed == len(expected.classes) > 0
    assert torch.sigmoid(model.anchor_opacities[:placed]).detach().numpy() == pytest.approx(cfg.model.prior_opacity)
    assert (model.anchor_semantics[:placed].argmax(-1).detach().numpy() + 1).tolist() == expected.classes.tolist()
    first = model.planning.out[-1].bias.view(cfg.model.heads.future_steps, 4)[0, :2].detach().numpy()
    counts = priors.planning.counts
    assert first == pytest.approx((priors.planning.means[:, 0] * counts[:, None]).sum(0) / counts.sum(), abs=1e-5)


def test_prior_share_keeps_the_rest_of_the_gaussians_uniform():
    overrides = {"model.label_grid.range_min": "-20,-20,-4", "model.label_grid.range_max": "20,20,4",
                 "model.label_grid.voxel_size": "1,1,1", "model.grid.range_min": "-20,-20,-4",
                 "model.grid.range_max": "20,20,4", "model.grid.voxel_size": "1,1,1", "model.num_gaussians": "1200",
                 "model.prior_share": "0.25"}
    cfg = build_config("tiny", overrides)
    torch.manual_seed(0)
    model = build_model(cfg)
    before = model.anchor_means.detach().clone()
    with torch.no_grad():
        placed = model.init_anchors_from_prior(_prior(), cfg.model.label_grid)
    assert 0 < placed <= 300
    assert torch.equal(model.anchor_means[placed:], before[placed:])           # the uniform start, untouched
    assert torch.sigmoid(model.anchor_opacities[placed:]).detach().numpy() == pytest.approx(cfg.model.init_opacity)
    with pytest.raises(ValueError, match="prior_share"):
        build_config("tiny", {"model.prior_share": "0"})
