"""The future-scene transform: predicted future Gaussians seen from the planned ego poses.

Waypoint ``w_k = (x, y, yaw)`` is the planned pose of the ego at step ``k`` in the current ego frame,
i.e. ``ego_t_from_ego_t+k = [[R(yaw), (x, y, 0)], [0, 1]]``. The future Gaussians ``r^{T+k}``
(current frame) are moved into the planned future ego frame by its inverse (rotation by ``-yaw``
about +z after translating by ``-(x, y)``); the transform is differentiable, so a loss on the moved
Gaussians reaches the waypoints.
"""

from __future__ import annotations

from torch import Tensor

from model.gaussians import GaussianSet
from model.quaternion import invert_rigid, rigid_from_xy_yaw

__all__ = ["to_planned_frames", "to_frames", "planned_in_true_current"]


def to_planned_frames(future: tuple[GaussianSet, ...], waypoints: Tensor) -> tuple[GaussianSet, ...]:
    """Move step ``k``'s Gaussians by the inverse of waypoint ``k``.

    Args:
        future: ``F`` sets in the current ego frame.
        waypoints: ``(B, F, 3)`` ``[x, y, yaw]``.
    Returns:
        ``F`` sets, each in its planned future ego frame.
    """
    fut_from_cur = invert_rigid(rigid_from_xy_yaw(waypoints))                       # (B, F, 4, 4)
    return tuple(g.transformed(fut_from_cur[:, k]) for k, g in enumerate(future))


def to_frames(future: tuple[GaussianSet, ...], future_ego_from_ego: Tensor) -> tuple[GaussianSet, ...]:
    """Move step ``k``'s Gaussians into the future frames of given poses.

    Args:
        future_ego_from_ego: ``(B, F, 4, 4)``: here the batch's field ``ego_t <- ego_t+k`` whose
            inverse maps current-frame points into future frame ``k``.
    """
    fut_from_cur = invert_rigid(future_ego_from_ego)
    return tuple(g.transformed(fut_from_cur[:, k]) for k, g in enumerate(future))


def planned_in_true_current(planned: tuple[GaussianSet, ...], true_waypoints: Tensor) -> tuple[GaussianSet, ...]:
    """Planned-frame Gaussians brought back to the current frame through the *true* future pose.

    The label store resamples future occupancy into the current ego frame (README, ``future.npz``).
    Comparing those labels with ``T_true_k @ T_plan_k^-1 @ r^{T+k}`` keeps the paper's objective:
    a perfect plan makes the transform the identity, and any planning error displaces the
    predicted scene against its labels, so the loss gradient still reaches the waypoints.

    Args:
        planned: ``F`` sets in their planned future frames (:func:`to_planned_frames`).
        true_waypoints: ``(B, F, 3)`` ground-truth ``[x, y, yaw]`` in the current ego frame (the
            same convention as the planned waypoints).
    Returns:
        ``F`` sets in the current ego frame as the labels see it.
    """
    cur_from_fut = rigid_from_xy_yaw(true_waypoints)
    return tuple(g.transformed(cur_from_fut[:, k]) for k, g in enumerate(planned))
