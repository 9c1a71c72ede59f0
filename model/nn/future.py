"""The future-scene transform: predicted future Gaussians seen from the planned ego poses.

A waypoint ``w_k = (x, y, yaw)`` is where the LiDAR origin will be at step ``k`` and the ego's heading
change, both in the current ego frame (the label convention, VAD / ST-P3: docs/design.md, Conventions). It is
not the ego pose: the ego origin sits ``ego_from_lidar``'s translation ``l`` behind the LiDAR (0.94 m
forward, 1.84 m up on nuScenes). The planned ego pose is therefore::

    ego_t_from_ego_t+k = [[R(yaw), (x, y, 0) - (R(yaw) l)_xy], [0, 1]]

(planar: waypoints have no height, pitch or roll; nuScenes ego poses have z = 0). The future
Gaussians ``r^{T+k}`` (current frame) are moved into the planned future ego frame by its inverse. The
transform is differentiable, so a loss on the moved Gaussians reaches the waypoints. It runs in
float32 with autocast off (see :func:`model.nn.quaternion.full_precision`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.nn.gaussians import GaussianSet
from model.nn.quaternion import full_precision, invert_rigid, rigid_from_xy_yaw

__all__ = ["ego_poses_from_waypoints", "to_planned_frames", "to_frames", "planned_in_true_current"]


def ego_poses_from_waypoints(waypoints: Tensor, ego_from_lidar: Tensor) -> Tensor:
    """LiDAR-origin waypoints -> the planar ego poses they imply.

    Args:
        waypoints: ``(B, F, 3)`` ``[x, y, yaw]`` (m, m, rad), current ego frame, LiDAR origin.
        ego_from_lidar: ``(B, 4, 4)`` the LiDAR extrinsics of the sample (the future keyframes of a
            scene share the sensor).
    Returns:
        ``(B, F, 4, 4)`` float32 ``ego_t_from_ego_t+k`` (differentiable in ``waypoints``).
    """
    with full_precision(waypoints):
        w = waypoints.float()
        pose = rigid_from_xy_yaw(w)                                                  # LiDAR position, ego yaw
        lever = ego_from_lidar.float()[:, None, :3, 3]                               # (B, 1, 3)
        c, s = torch.cos(w[..., 2]), torch.sin(w[..., 2])
        dx = c * lever[..., 0] - s * lever[..., 1]
        dy = s * lever[..., 0] + c * lever[..., 1]
        shift = torch.stack([dx, dy, torch.zeros_like(dx)], dim=-1)                  # (B, F, 3)
        translation = pose[..., :3, 3] - shift
        top = torch.cat([pose[..., :3, :3], translation[..., None]], dim=-1)
        return torch.cat([top, pose[..., 3:, :]], dim=-2)


def to_planned_frames(future: tuple[GaussianSet, ...], waypoints: Tensor,
                      ego_from_lidar: Tensor) -> tuple[GaussianSet, ...]:
    """Move step ``k``'s Gaussians into the ego frame planned for step ``k``.

    Args:
        future: ``F`` sets in the current ego frame.
        waypoints: ``(B, F, 3)`` planned ``[x, y, yaw]`` (LiDAR origin, current ego frame).
        ego_from_lidar: ``(B, 4, 4)``.
    Returns:
        ``F`` sets, each in its planned future ego frame (float32 geometry).
    """
    return to_frames(future, ego_poses_from_waypoints(waypoints, ego_from_lidar))


def to_frames(future: tuple[GaussianSet, ...], future_ego_from_ego: Tensor) -> tuple[GaussianSet, ...]:
    """Move step ``k``'s Gaussians into the future frames of given poses.

    Args:
        future_ego_from_ego: ``(B, F, 4, 4)`` ``ego_t <- ego_t+k`` (the batch's field of that name,
            or :func:`ego_poses_from_waypoints`) whose inverse maps current-frame points into future
            frame ``k``.
    """
    with full_precision(future_ego_from_ego):
        fut_from_cur = invert_rigid(future_ego_from_ego.float())
        return tuple(g.transformed(fut_from_cur[:, k]) for k, g in enumerate(future))


def planned_in_true_current(planned: tuple[GaussianSet, ...], true_waypoints: Tensor,
                            ego_from_lidar: Tensor) -> tuple[GaussianSet, ...]:
    """Planned-frame Gaussians brought back to the current frame through the *true* future pose.

    The label store resamples future occupancy into the current ego frame (docs/labels.md, ``future.npz``).
    Comparing those labels with ``T_true_k @ T_plan_k^-1 @ r^{T+k}`` keeps the paper's objective:
    a perfect plan makes the transform the identity, and any planning error displaces the
    predicted scene against its labels, so the loss gradient still reaches the waypoints.

    Args:
        planned: ``F`` sets in their planned future frames (:func:`to_planned_frames`).
        true_waypoints: ``(B, F, 3)`` ground-truth ``[x, y, yaw]`` in the current ego frame (the
            same convention as the planned waypoints).
        ego_from_lidar: ``(B, 4, 4)``.
    Returns:
        ``F`` sets in the current ego frame as the labels see it.
    """
    cur_from_fut = ego_poses_from_waypoints(true_waypoints, ego_from_lidar)
    with full_precision(cur_from_fut):
        return tuple(g.transformed(cur_from_fut[:, k]) for k, g in enumerate(planned))
