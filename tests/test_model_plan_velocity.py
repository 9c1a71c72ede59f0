"""The planner's velocity base (``model.heads.plan_velocity_base``): a fresh planner started on the
training mean drives exactly the constant-velocity baseline of :mod:`model.eval.metrics.baselines`, and
the network's output moves the plan from there."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.config import build_config
from model.data.synthetic import make_synthetic_batch
from model.eval.metrics.baselines import constant_velocity_plan
from model.nn.gaussianad import build_model

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

_SMALL = {"model.num_gaussians": "256", "model.label_grid.voxel_size": "1,1,1", "model.grid.voxel_size": "2,2,2",
          "model.image_size": "64,96"}


def _fresh(velocity_base: bool):
    cfg = build_config("tiny", {**_SMALL, "model.heads.plan_velocity_base": str(velocity_base).lower()})
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    model.init_plan_from_mean(np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], axis=1))
    batch = make_synthetic_batch(cfg, batch_size=2, seed=3)
    # a history that drives 1.5 m forward and 0.2 m left per 0.5 s, the last step of sample 1 missing
    lidar = batch.ego_from_lidar[:, :2, 3]
    steps = torch.arange(-4, 0, dtype=torch.float32)[None, :, None] * torch.tensor([1.5, 0.2])
    batch.ego_history[:, :, :2] = lidar[:, None] + steps
    batch.ego_history_mask[:] = True
    batch.ego_history_mask[1, -1] = False
    batch.ego_velocity[:] = torch.tensor([4.0, -1.0])           # sample 1 falls back on it
    return model, batch


def test_a_fresh_planner_with_the_velocity_base_is_the_constant_velocity_baseline():
    model, batch = _fresh(True)
    with torch.no_grad():
        plan = model(batch).plan.waypoints[..., :2].numpy()
    for i in range(2):
        want = constant_velocity_plan(batch.ego_from_lidar[i, :2, 3].numpy(), batch.ego_history[i].numpy(),
                                      batch.ego_history_mask[i].numpy(), batch.ego_velocity[i].numpy())
        np.testing.assert_allclose(plan[i], want, atol=0.02)   # the refinement starts near, not at, zero
    assert plan[1, -1, 1] < -2.0                               # sample 1 drives its velocity, to the right


def test_without_the_base_a_fresh_planner_drives_the_mean_whatever_the_history():
    model, batch = _fresh(False)
    with torch.no_grad():
        plan = model(batch).plan.waypoints[..., :2].numpy()
    np.testing.assert_allclose(plan[0], plan[1], atol=0.02)
    np.testing.assert_allclose(plan[0, :, 0], np.arange(1, 7) * 2.0, atol=0.02)


def test_the_velocity_base_needs_the_ego_history():
    with pytest.raises(ValueError, match="plan_velocity_base needs"):
        build_config("tiny", {"model.heads.use_ego_history": "false"})
