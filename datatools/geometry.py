"""Pure geometry: rigid transforms, quaternions, yaw, and point transforms.

Conventions (one source of truth, docs/design.md "Conventions"):

- A rigid transform is a ``(4, 4)`` float64 matrix named ``target_from_source``: it maps homogeneous
  points of the ``source`` frame into the ``target`` frame, ``p_target = T @ p_source``. Chains read
  right to left: ``global_from_lidar = global_from_ego @ ego_from_lidar``.
- Points are ``(N, 3)`` (or ``(N, C)`` with xyz first) inside the project. The devkit's ``(3, N)`` is
  converted once, in :mod:`datatools.nuscenes_source`.
- Quaternions are ``(w, x, y, z)``, w first, as in nuScenes and pyquaternion.
- Yaw is the rotation about +z, counter-clockwise from +x, radians.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "make_transform", "invert_transform", "transform_points", "transform_vectors",
    "quaternion_to_matrix", "matrix_to_quaternion", "yaw_to_quaternion", "quaternion_to_yaw",
    "matrix_to_yaw", "yaw_to_matrix", "wrap_angle", "transform_from_pose", "project_pinhole",
]


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation and ``(3,)`` translation -> ``(4, 4)`` float64 ``target_from_source``."""
    t = np.eye(4)
    t[:3, :3] = np.asarray(rotation, dtype=np.float64)
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def transform_from_pose(quaternion_wxyz: np.ndarray | list[float], translation: np.ndarray | list[float]) -> np.ndarray:
    """A nuScenes ``rotation`` / ``translation`` record pair -> ``(4, 4)`` ``parent_from_child``.

    For an ``ego_pose`` record this is ``global_from_ego``; for ``calibrated_sensor`` it is
    ``ego_from_sensor``.
    """
    return make_transform(quaternion_to_matrix(quaternion_wxyz), translation)


def invert_transform(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid ``(4, 4)`` transform (``source_from_target``), exact for rotations."""
    r = t[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``target_from_source`` to points.

    Args:
        t: ``(4, 4)`` rigid transform.
        points: ``(N, 3)`` or ``(N, C >= 3)``; extra columns are carried through unchanged.
    Returns:
        Same shape as ``points``, float64 for the xyz columns (extra columns keep their values).
    """
    p = np.asarray(points)
    xyz = p[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
    if p.shape[1] == 3:
        return xyz
    out = p.astype(np.float64, copy=True)
    out[:, :3] = xyz
    return out


def transform_vectors(t: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate direction vectors ``(N, 3)`` by the rotation part of ``t`` (no translation)."""
    return np.asarray(vectors, dtype=np.float64) @ t[:3, :3].T


def quaternion_to_matrix(q: np.ndarray | list[float]) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> ``(3, 3)`` rotation matrix (normalises first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation matrix -> unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_matrix(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians -> ``(3, 3)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_to_quaternion(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians -> quaternion ``(w, x, y, z)``."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def matrix_to_yaw(r: np.ndarray) -> float:
    """Heading of a rotation: the angle of its rotated +x axis in the xy-plane, radians in (-pi, pi]."""
    return float(np.arctan2(r[1, 0], r[0, 0]))


def quaternion_to_yaw(q: np.ndarray | list[float]) -> float:
    """Heading (about +z, from +x, counter-clockwise) of quaternion ``(w, x, y, z)``, radians."""
    return matrix_to_yaw(quaternion_to_matrix(q))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def project_pinhole(points_cam: np.ndarray, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of camera-frame points (x right, y down, z along the optical axis).

    Args:
        points_cam: ``(N, 3+)`` metres, camera frame.
        intrinsic: ``(3, 3)`` pixel-from-camera matrix.
    Returns:
        ``uv`` ``(N, 2)`` float64 pixels (column, row; inf or NaN where the depth is 0) and ``depth``
        ``(N,)`` float64, the camera-frame z in metres (negative behind the camera).
    """
    cam = np.asarray(points_cam, np.float64)[:, :3]
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ np.asarray(intrinsic, np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth
