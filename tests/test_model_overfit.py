"""Overfitting one synthetic sample: occupancy IoU rises far above its start, planning L2 falls."""

from __future__ import annotations

import pytest
import torch

from datatools.classes import OCC_EMPTY
from model.config import build_config
from model.data.synthetic import make_synthetic_batch
from model.losses.label_pool import pool_factor, pool_labels
from model.nn.gaussianad import build_model, compute_losses

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


@pytest.mark.slow
def test_overfit_one_sample_within_a_cpu_minute():
    torch.manual_seed(0)
    # A 2 m prediction grid pooled from 1 m labels keeps each step well under a second on one core.
    cfg = build_config("tiny", {"model.num_gaussians": "1024", "model.label_grid.voxel_size": "1,1,1",
                                "model.grid.voxel_size": "2,2,2", "model.image_size": "64,96"})
    batch = make_synthetic_batch(cfg, batch_size=1, seed=0)
    model = build_model(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    labels, valid = pool_labels(batch.occ_semantics, batch.mask_camera,
                                pool_factor(batch.grid_shape, cfg.model.grid.shape))
    supervised = valid & (labels != 0)
    occupied = (labels != OCC_EMPTY) & supervised

    def iou(occupancy: torch.Tensor) -> float:
        pred = (occupancy != OCC_EMPTY) & supervised
        return float((pred & occupied).sum()) / max(float((pred | occupied).sum()), 1.0)

    def l2(waypoints: torch.Tensor) -> float:
        return float((waypoints[..., :2] - batch.ego_future[..., :2]).norm(dim=-1).mean())

    first = None
    for _ in range(15):
        out = model(batch)
        if first is None:
            first = (iou(out.occupancy), l2(out.waypoints.detach()))
        losses = compute_losses(out, batch, cfg)
        opt.zero_grad()
        losses.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(batch)
    final_iou, final_l2 = iou(out.occupancy), l2(out.waypoints)
    assert final_iou > max(0.3, 5 * first[0]), (first, final_iou)
    assert final_l2 < 0.5 * first[1], (first, final_l2)
