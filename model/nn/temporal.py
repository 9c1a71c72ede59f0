"""Temporal fusion: previous frames' Gaussians moved by ego motion, fused by 4D sparse convolution.

State: after each forward the model returns a :class:`TemporalState` holding, for the last
``history_frames`` keyframes, the final Gaussian means and features (detached) expressed in the ego
frame of the keyframe that produced the state. At the next keyframe they are moved into its ego frame
with ``ego_from_prev = inverse(prev_ego_from_ego)``; samples flagged ``is_first`` (a new scene) drop
their history, and so does a sample whose previous keyframe is not the one the state was made from
(``Batch.prev_tokens`` against the state's ``tokens``: a keyframe skipped while sharding, or
shards streamed out of order), since ``prev_ego_from_ego`` would then move it by the wrong motion. Fusion voxelizes current and history means on a ``(t, x, y, z)`` grid (current frame at
the last ``t``) and runs a submanifold 4D convolution; current Gaussians read back their site's
output. Duplicates in one ``(t, x, y, z)`` voxel merge by mean (:mod:`model.nn.sparse_voxels`). Without
history the same convolution runs on the current frame alone, so its parameters always get gradients.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from datatools.grid import GridSpec
from model.nn.quaternion import full_precision, invert_rigid
from model.nn.sparse_voxels import gather_sites, scatter_mean, voxelize_sites
from model.nn.spconv_compat import spconv

__all__ = ["TemporalFrame", "TemporalState", "TemporalFusion", "advance_history"]


@dataclass(frozen=True)
class TemporalFrame:
    """One past keyframe's Gaussians.

    Attributes:
        means: ``(B, N, 3)`` metres, in the ego frame named by the owning state.
        features: ``(B, N, D)``.
        valid: ``(B,)`` bool, the sample has this frame (False after a scene start).
    """

    means: Tensor
    features: Tensor
    valid: Tensor


@dataclass(frozen=True)
class TemporalState:
    """Past frames, oldest first, all in the ego frame of the keyframe that returned the state.

    Attributes:
        frames: the past frames.
        tokens: per batch row, the sample token of that keyframe (empty: unknown, e.g. a state
            restored from a checkpoint; then only ``is_first`` decides).
    """

    frames: tuple[TemporalFrame, ...] = ()
    tokens: tuple[str, ...] = ()

    def to(self, device: torch.device | str) -> TemporalState:
        return TemporalState(tuple(TemporalFrame(f.means.to(device), f.features.to(device), f.valid.to(device))
                                   for f in self.frames), self.tokens)


def advance_history(state: TemporalState | None, prev_ego_from_ego: Tensor, is_first: Tensor,
                    batch_size: int, prev_tokens: Sequence[str] = ()) -> tuple[TemporalFrame, ...]:
    """Move a state's frames into the current ego frame and drop them for samples starting a scene
    or not continuing the state's keyframe.

    Args:
        state: the previous forward's state, or None.
        prev_ego_from_ego: ``(B, 4, 4)`` previous ego <- current ego.
        is_first: ``(B,)`` bool.
        prev_tokens: ``B`` previous-keyframe tokens (``Batch.prev_tokens``); checked against the
            state's tokens when both are known.
    Raises:
        ValueError: the state was made for another batch size.
    """
    if state is None or not state.frames:
        return ()
    if state.frames[0].means.shape[0] != batch_size:
        raise ValueError(f"temporal state holds {state.frames[0].means.shape[0]} samples, batch has {batch_size}; "
                         "pass prev_state=None when the batch composition changes")
    keep = ~is_first.to(torch.bool)
    if state.tokens and prev_tokens:
        follows = [a == b for a, b in zip(state.tokens, prev_tokens)]
        keep = keep & torch.tensor(follows, dtype=torch.bool, device=keep.device)
    out = []
    with full_precision(prev_ego_from_ego):
        cur_from_prev = invert_rigid(prev_ego_from_ego.float())
        r, t = cur_from_prev[:, :3, :3], cur_from_prev[:, :3, 3]
        for f in state.frames:
            means = f.means.float() @ r.transpose(-1, -2) + t[:, None, :]
            out.append(TemporalFrame(means, f.features, f.valid & keep))
    return tuple(out)


class TemporalFusion(nn.Module):
    """``(B, N, D)`` current features + history -> ``(B, N, D)`` update by a SubMConv4d over (t, x, y, z)."""

    def __init__(self, dim: int, grid: GridSpec, voxel_size: float, history_frames: int) -> None:
        super().__init__()
        self.grid = grid
        self.voxel_size = voxel_size
        self.history_frames = history_frames
        extent = [hi - lo for lo, hi in zip(grid.range_min, grid.range_max)]
        self.spatial_shape = (history_frames + 1,) + tuple(max(1, int(round(e / voxel_size))) for e in extent)
        self.conv = spconv.SubMConv4d(dim, dim, 3, padding=1, bias=False)
        self.norm = nn.LayerNorm(dim)

    def forward(self, features: Tensor, means: Tensor, history: tuple[TemporalFrame, ...]) -> Tensor:
        b, n, d = features.shape
        t_now = self.history_frames
        lo = means.new_tensor(self.grid.range_min)
        frames = list(history[-self.history_frames:]) if self.history_frames else []
        coords, batch, feats = [], [], []
        items = [(t_now - (len(frames) - j), f.means, f.features, f.valid) for j, f in enumerate(frames)]
        items.append((t_now, means, features, torch.ones(b, dtype=torch.bool, device=means.device)))
        for t, m, f, valid in items:
            xyz = torch.floor((m.detach() - lo) / self.voxel_size).to(torch.int64)          # (B, N, 3)
            tt = torch.full_like(xyz[..., :1], t)
            c = torch.cat([tt, xyz], dim=-1)
            # A sample without this frame gets out-of-range coordinates: its points are dropped.
            c = torch.where(valid[:, None, None], c, torch.full_like(c, -1))
            coords.append(c.reshape(-1, 4))
            batch.append(torch.arange(b, device=m.device).repeat_interleave(m.shape[1]))
            feats.append(f.reshape(-1, d).to(features.dtype))
        sites = voxelize_sites(torch.cat(coords), torch.cat(batch), self.spatial_shape, b)
        x = scatter_mean(torch.cat(feats), sites)
        st = spconv.SparseConvTensor(x, sites.indices, list(self.spatial_shape), b)
        st = self.conv(st)
        out = gather_sites(torch.relu(self.norm(st.features)), sites)
        return out[-b * n:].reshape(b, n, d)
