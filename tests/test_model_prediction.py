"""Prediction reaches planning (paper Eq. 6, Eq. 8 / Fig. 2): the flow is conditioned on the plan,
step by step, and the planner refines its waypoints from the flowed Gaussians; both can be switched
off for the paper's ablations."""

from __future__ import annotations

import pytest
import torch

from model.config import build_config
from model.data.synthetic import make_synthetic_batch
from model.nn.gaussianad import build_model

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

_SMALL = {"model.num_gaussians": "512", "model.label_grid.voxel_size": "1,1,1", "model.grid.voxel_size": "2,2,2",
          "model.image_size": "64,96"}


def _model_and_batch(**switches: str):
    cfg = build_config("tiny", {**_SMALL, **{f"model.heads.{k}": v for k, v in switches.items()}})
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    return cfg, model, make_synthetic_batch(cfg, batch_size=2, seed=5)


def test_the_flow_changes_when_the_plan_changes_and_only_from_that_step_on():
    _, model, batch = _model_and_batch()
    with torch.no_grad():
        out = model(batch)
        gs = out.gaussians
        embed = model.embed(gs)
        plan = model.planning(gs, out.motion.tokens, out.map.features, batch.command)
        base = model.flow(gs, embed, plan.feature, plan.waypoints).displacements
        later = plan.waypoints.clone()
        later[:, 3:, :2] += 5.0                                  # a different plan from 2 s on
        moved = model.flow(gs, embed, plan.feature, later).displacements
        other_ego = model.flow(gs, embed, plan.feature.flip(0), plan.waypoints).displacements
    assert torch.equal(moved[:, :, :3], base[:, :, :3])          # steps before the change keep their flow
    assert (moved[:, :, 3:] - base[:, :, 3:]).abs().amax() > 0
    assert (other_ego - base).abs().amax() > 0                    # the ego token conditions it too


def test_the_forward_flow_reads_the_plan_only_when_switched_on():
    for on in ("true", "false"):
        _, model, batch = _model_and_batch(flow_from_plan=on, plan_from_future="false")
        with torch.no_grad():
            out = model(batch)
            unconditioned = model.flow(out.gaussians, model.embed(out.gaussians)).displacements
        assert torch.equal(out.flow.displacements, unconditioned) == (on == "false"), on


def test_the_planner_output_depends_on_the_flowed_gaussians_when_switched_on():
    _, model, batch = _model_and_batch()
    out = model(batch)
    g, = torch.autograd.grad(out.waypoints.sum(), out.flow.displacements, retain_graph=True)
    assert g.abs().sum() > 0
    with torch.no_grad():
        plan = model.planning(out.gaussians, out.motion.tokens, out.map.features, batch.command)
        still = model.planning.read_future(plan, out.gaussians, torch.zeros_like(out.flow.displacements))
        moving = model.planning.read_future(plan, out.gaussians, out.flow.displacements + 2.0)
    assert (moving.waypoints - still.waypoints).abs().amax() > 0

    _, model, batch = _model_and_batch(plan_from_future="false")
    out = model(batch)
    g, = torch.autograd.grad(out.waypoints.sum(), out.flow.displacements, allow_unused=True)
    assert g is None                                              # the first-pass plan never sees the flow
