"""Geometry stays float32 under bf16 autocast (CPU autocast here; CUDA's uses the same op lists):
camera projection, Gaussian transforms and covariances, waypoints, flow and the future transforms."""

from __future__ import annotations

import pytest
import torch

from model.config import build_config
from model.data.synthetic import make_synthetic_batch
from model.nn.encoder import project_points
from model.nn.future import planned_in_true_current, to_planned_frames
from model.nn.gaussianad import build_model
from model.nn.temporal import advance_history

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

_SMALL = {"model.num_gaussians": "512", "model.label_grid.voxel_size": "1,1,1", "model.grid.voxel_size": "2,2,2",
          "model.image_size": "64,96"}


def _autocast():
    return torch.autocast("cpu", dtype=torch.bfloat16)


def test_projection_is_float32_and_exact_under_autocast():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(1, 200, 3, generator=g) * 20
    proj = torch.eye(4).repeat(1, 2, 1, 1)
    proj[..., 0, :] = torch.tensor([1266.0, 816.0, 0.0, 10.0])      # a nuScenes-sized camera looking along +y
    proj[..., 1, :] = torch.tensor([0.0, 491.0, -1266.0, 5.0])
    proj[..., 2, :] = torch.tensor([0.0, 1.0, 0.0, 0.5])
    with _autocast():
        # A bf16 input, as a Linear layer under autocast would hand it over.
        uv, depth = project_points(pts.to(torch.bfloat16).float(), proj)
    assert uv.dtype == torch.float32 and depth.dtype == torch.float32
    p64 = pts.to(torch.bfloat16).double()
    cam = torch.einsum("bcij,bpj->bcpi", proj.double(), torch.cat([p64, torch.ones_like(p64[..., :1])], -1))
    front = cam[..., 2] > 1.0
    ref_uv = cam[..., :2] / cam[..., 2:3]
    assert front.sum() > 50
    torch.testing.assert_close(uv.double()[front], ref_uv[front], atol=1e-2, rtol=1e-5)
    torch.testing.assert_close(depth.double(), cam[..., 2], atol=1e-4, rtol=1e-6)


def test_model_geometry_stays_float32_under_bf16_autocast():
    # spconv's CPU kernels have no bf16, so the pieces around the sparse convolutions run under
    # autocast one by one, on inputs from a plain forward, against the same calls without autocast.
    cfg = build_config("tiny", _SMALL)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batch = make_synthetic_batch(cfg, batch_size=1, seed=1)
    with torch.no_grad():
        out = model(batch)
        gs = out.gaussians
        q = gs.features + model.embed(gs)
        block = model.blocks[0]
        # Pure geometry: float32 and the same values as without autocast.
        geometry = {
            "covariances": lambda: gs.covariances(), "precisions": lambda: gs.precisions(),
            "rotation matrices": lambda: gs.rotation_matrices(),
            "transformed means": lambda: gs.transformed(batch.prev_ego_from_ego).means,
            "fixed key points": lambda: block.cross_attention.key_points(q, gs)[:, :, :7],
            "planned frames": lambda: to_planned_frames(out.future_current, out.waypoints,
                                                        batch.ego_from_lidar)[3].means,
            "true current": lambda: planned_in_true_current(out.future_planned, batch.ego_future,
                                                            batch.ego_from_lidar)[3].means,
            "history": lambda: advance_history(out.state, batch.prev_ego_from_ego, torch.zeros(1, dtype=torch.bool),
                                               1)[0].means,
        }
        # Decoded from a bf16 layer, then float32 arithmetic (cumulative sums, bounded updates).
        decoded = {
            "key points": lambda: block.cross_attention.key_points(q, gs),
            "refined means": lambda: block.refine(gs, q, gs.features).means,
            "refined scales": lambda: block.refine(gs, q, gs.features).scales,
            "waypoints": lambda: model.planning(gs, out.motion.tokens, out.map.features, batch.command).waypoints,
            "flow": lambda: model.flow(gs, model.embed(gs)).displacements,
        }
        plain = {name: f() for name, f in geometry.items()}
        with _autocast():
            mixed = {name: f() for name, f in geometry.items()}
            dtypes = {name: f().dtype for name, f in decoded.items()}
    for name in geometry:
        assert mixed[name].dtype == torch.float32, name
        torch.testing.assert_close(mixed[name], plain[name], atol=1e-4, rtol=1e-5, msg=name)
    assert all(d == torch.float32 for d in dtypes.values()), dtypes
