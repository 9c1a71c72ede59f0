"""The future-scene path: planned frames built from the ego pose the waypoints imply, and the
future loss limited to the steps whose ego pose is known."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
import train_data

from model.config import build_config
from model.data.loader import StreamConfig, build_loader
from model.data.synthetic import make_synthetic_batch
from model.nn.future import ego_poses_from_waypoints, to_frames, to_planned_frames
from model.nn.gaussianad import build_model, compute_losses
from model.nn.gaussians import GaussianSet
from model.nn.quaternion import normalize_quaternion

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


@pytest.fixture(scope="session")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "train_shards", flags_of=train_data.mixed_flags)


def _gaussians(b: int, n: int = 50, seed: int = 0) -> GaussianSet:
    g = torch.Generator().manual_seed(seed)
    return GaussianSet(torch.randn(b, n, 3, generator=g) * 10, torch.rand(b, n, 3, generator=g) + 0.2,
                       normalize_quaternion(torch.randn(b, n, 4, generator=g)), torch.rand(b, n, generator=g),
                       torch.randn(b, n, 16, generator=g), torch.randn(b, n, 8, generator=g))


def test_the_planned_frame_is_the_ego_pose_the_waypoints_imply(shard_dir):
    # Real shards: ego_future holds the LiDAR origin's future positions, future_ego_from_ego the
    # true ego poses (the synthetic world is flat, so the planar pose is exact).
    stream = StreamConfig(urls=tuple(train_data.shard_paths(shard_dir)), batch_size=16, num_workers=0,
                          image_size=(64, 112), grid=train_data.GRID, shuffle_buffer=0, augment=False)
    batch = next(build_loader(stream)).to("cpu")
    valid = batch.ego_future_mask & batch.future_valid
    assert valid.sum() >= 6
    assert (batch.ego_from_lidar[:, 0, 3].abs() > 0.5).all()           # the LiDAR sits ahead of the ego origin
    poses = ego_poses_from_waypoints(batch.ego_future, batch.ego_from_lidar)
    torch.testing.assert_close(poses[valid], batch.future_ego_from_ego[valid], atol=1e-4, rtol=0)
    gs = _gaussians(batch.batch_size)
    planned = to_planned_frames((gs,) * 6, batch.ego_future, batch.ego_from_lidar)
    true = to_frames((gs,) * 6, batch.future_ego_from_ego)
    for k in range(6):
        rows = valid[:, k]
        torch.testing.assert_close(planned[k].means[rows], true[k].means[rows], atol=1e-3, rtol=0)
        torch.testing.assert_close(planned[k].rotations[rows], true[k].rotations[rows], atol=1e-4, rtol=0)


def test_masked_waypoints_get_no_gradient_from_the_future_loss():
    cfg = build_config("tiny", {"model.num_gaussians": "512", "model.label_grid.voxel_size": "1,1,1",
                                "model.grid.voxel_size": "2,2,2", "model.image_size": "64,96"})
    only_future = {f.name: 0.0 for f in dataclasses.fields(cfg.loss)
                   if f.name.endswith("_weight") and f.name not in ("future_occ_weight", "future_lovasz_weight")}
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, future_loss_steps=(1, 2, 3, 4, 5, 6),
                                                            **only_future))
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = make_synthetic_batch(cfg, batch_size=2, seed=3)
    mask = batch.ego_future_mask.clone()
    mask[0, 3:] = False                                      # sample 0: the scene ends after 1.5 s
    batch = dataclasses.replace(batch, ego_future_mask=mask)
    out = model(batch)
    losses = compute_losses(out, batch, cfg)
    assert losses.future_occupancy.samples == 2
    g, = torch.autograd.grad(losses.total, out.waypoints)
    assert g[0, 3:].abs().sum() == 0                        # padding waypoints are not trained
    assert g[0, :3].abs().sum() > 0 and g[1].abs().sum() > 0
