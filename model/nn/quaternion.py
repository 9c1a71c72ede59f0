"""Quaternion and yaw helpers in torch (differentiable, batched).

Convention (as :mod:`datatools.geometry`): unit quaternions ``(w, x, y, z)``, w first; a quaternion
``q`` rotates local vectors into the parent frame, ``v_parent = R(q) @ v_local``; yaw is the rotation
about +z, counter-clockwise from +x, radians.

Geometry (projections, rigid transforms, covariances, waypoints) runs in float32 even under the
trainer's bf16 / fp16 autocast: ``with full_precision(x): ...`` switches autocast off on ``x``'s
device, and the code inside casts its inputs with ``.float()``. In half precision a pixel coordinate
near 1600 is off by up to 4 px and a mean 50 m out by 0.2 m.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor

__all__ = ["full_precision", "normalize_quaternion", "quaternion_to_matrix", "quaternion_multiply", "yaw_to_quaternion",
           "matrix_to_quaternion", "rigid_from_xy_yaw", "invert_rigid"]


@contextlib.contextmanager
def full_precision(like: Tensor) -> Iterator[None]:
    """Autocast off on ``like``'s device for the block (cast the block's inputs with ``.float()``)."""
    with torch.autocast(device_type=like.device.type, enabled=False):
        yield


def normalize_quaternion(q: Tensor, eps: float = 1e-8) -> Tensor:
    """``(..., 4)`` -> unit quaternions ``(..., 4)`` (a zero input becomes the identity)."""
    norm = q.norm(dim=-1, keepdim=True)
    identity = torch.zeros_like(q)
    identity[..., 0] = 1.0
    return torch.where(norm > eps, q / norm.clamp_min(eps), identity)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) -> rotation matrices ``(..., 3, 3)``."""
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(r: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` with w >= 0.

    Shepperd's method: pick the largest of the four candidate denominators for stability.
    """
    m = r.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = torch.stack([
        1 + trace,
        1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
        1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
        1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
    ], dim=-1)
    best = cands.argmax(dim=-1)
    s = torch.sqrt(cands.gather(1, best[:, None]).clamp_min(1e-12))[:, 0] * 2  # s = 4 * |component|
    q = torch.empty(m.shape[0], 4, dtype=r.dtype, device=r.device)
    for k in range(4):
        sel = best == k
        if not sel.any():
            continue
        mm, ss = m[sel], s[sel]
        if k == 0:
            q[sel] = torch.stack([0.25 * ss, (mm[:, 2, 1] - mm[:, 1, 2]) / ss,
                                  (mm[:, 0, 2] - mm[:, 2, 0]) / ss, (mm[:, 1, 0] - mm[:, 0, 1]) / ss], -1)
        elif k == 1:
            q[sel] = torch.stack([(mm[:, 2, 1] - mm[:, 1, 2]) / ss, 0.25 * ss,
                                  (mm[:, 0, 1] + mm[:, 1, 0]) / ss, (mm[:, 0, 2] + mm[:, 2, 0]) / ss], -1)
        elif k == 2:
            q[sel] = torch.stack([(mm[:, 0, 2] - mm[:, 2, 0]) / ss, (mm[:, 0, 1] + mm[:, 1, 0]) / ss,
                                  0.25 * ss, (mm[:, 1, 2] + mm[:, 2, 1]) / ss], -1)
        else:
            q[sel] = torch.stack([(mm[:, 1, 0] - mm[:, 0, 1]) / ss, (mm[:, 0, 2] + mm[:, 2, 0]) / ss,
                                  (mm[:, 1, 2] + mm[:, 2, 1]) / ss, 0.25 * ss], -1)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(*r.shape[:-2], 4)


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a ⊗ b`` of ``(..., 4)`` quaternions (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def yaw_to_quaternion(yaw: Tensor) -> Tensor:
    """Yaw ``(...)`` radians -> quaternions ``(..., 4)`` of the rotation about +z."""
    half = 0.5 * yaw
    zeros = torch.zeros_like(yaw)
    return torch.stack([torch.cos(half), zeros, zeros, torch.sin(half)], dim=-1)


def rigid_from_xy_yaw(xy_yaw: Tensor) -> Tensor:
    """Waypoints ``(..., 3)`` ``[x, y, yaw]`` -> ``(..., 4, 4)`` ``parent_from_waypoint`` transforms.

    A waypoint is the pose of a future ego frame expressed in the current one, so the result is
    ``ego_t_from_ego_t+k`` (z translation 0: nuScenes ego poses have none). Differentiable.
    """
    x, y, yaw = xy_yaw.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    rows = [c, -s, zero, x, s, c, zero, y, zero, zero, one, zero, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(*xy_yaw.shape[:-1], 4, 4)


def invert_rigid(t: Tensor) -> Tensor:
    """Inverse of rigid transforms ``(..., 4, 4)`` (exact for rotations)."""
    r = t[..., :3, :3]
    rt = r.transpose(-1, -2)
    trans = -(rt @ t[..., :3, 3:4])
    bottom = torch.zeros_like(t[..., 3:, :])
    bottom[..., 3] = 1.0
    return torch.cat([torch.cat([rt, trans], dim=-1), bottom], dim=-2)
