"""3D boxes: a small typed structure plus vectorised corners and points-in-boxes.

Box convention (docs/design.md "Conventions")::

              +y (left)
               ^
        c3 ----|---- c0          top view of one box, yaw = 0
         |     |     |           centre (x, y, z) is the box centre (not its bottom)
         |     o-----|--> +x     size (l, w, h): l along the heading (+x at yaw 0),
         |           |           w across it (+y), h along +z
        c2 --------- c1          yaw: rotation about +z, counter-clockwise from +x

nuScenes stores sizes as ``(w, l, h)``; :func:`from_nuscenes_size` converts once at the boundary.
Corner order: bottom face ``c0..c3`` (front-left, front-right, rear-right, rear-left), then the top
face in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Boxes3D", "box_corners", "points_in_boxes", "points_in_boxes_mask", "from_nuscenes_size"]


def from_nuscenes_size(wlh: np.ndarray) -> np.ndarray:
    """nuScenes ``(w, l, h)`` -> project ``(l, w, h)``; ``(..., 3)`` -> ``(..., 3)``."""
    wlh = np.asarray(wlh, dtype=np.float64)
    return wlh[..., [1, 0, 2]]


@dataclass(frozen=True)
class Boxes3D:
    """N boxes in one frame.

    Attributes:
        center: ``(N, 3)`` float64 metres, box centre.
        size: ``(N, 3)`` float64 metres, ``(l, w, h)``.
        yaw: ``(N,)`` float64 radians about +z from +x.
        velocity: ``(N, 2)`` float64 m/s in the same frame (NaN where unknown).
        label: ``(N,)`` int64 class id (table depends on use; occupancy ids by default).
        instance: ``(N,)`` object array of instance tokens (str).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    label: np.ndarray
    instance: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.center)
        for name, tail in (("center", (3,)), ("size", (3,)), ("yaw", ()), ("velocity", (2,)),
                           ("label", ()), ("instance", ())):
            arr = getattr(self, name)
            if arr.shape != (n, *tail):
                raise ValueError(f"Boxes3D.{name} has shape {arr.shape}, expected {(n, *tail)}")

    def __len__(self) -> int:
        return len(self.center)

    @classmethod
    def empty(cls) -> Boxes3D:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)),
                   np.zeros(0, np.int64), np.zeros(0, object))

    def corners(self) -> np.ndarray:
        """``(N, 8, 3)`` corners, see the module docstring for their order."""
        return box_corners(self.center, self.size, self.yaw)

    def __getitem__(self, idx: np.ndarray | slice) -> Boxes3D:
        return Boxes3D(self.center[idx], self.size[idx], self.yaw[idx], self.velocity[idx],
                       self.label[idx], self.instance[idx])

    def transformed(self, target_from_source: np.ndarray) -> Boxes3D:
        """The same boxes in another frame (rotation about z assumed for the yaw, as in nuScenes)."""
        r = target_from_source[:3, :3]
        center = self.center @ r.T + target_from_source[:3, 3]
        dyaw = np.arctan2(r[1, 0], r[0, 0])
        yaw = (self.yaw + dyaw + np.pi) % (2 * np.pi) - np.pi
        vel = np.concatenate([self.velocity, np.zeros((len(self), 1))], axis=1) @ r.T
        return Boxes3D(center, self.size.copy(), yaw, vel[:, :2], self.label.copy(), self.instance.copy())


def box_corners(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Corners of boxes.

    Args:
        center: ``(N, 3)`` metres.
        size: ``(N, 3)`` ``(l, w, h)`` metres.
        yaw: ``(N,)`` radians.
    Returns:
        ``(N, 8, 3)`` float64, same frame as ``center``.
    """
    center = np.asarray(center, np.float64).reshape(-1, 3)
    size = np.asarray(size, np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    local = np.stack([sx[None] * size[:, :1], sy[None] * size[:, 1:2], sz[None] * size[:, 2:3]], axis=-1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + center[:, None, :]


def _box_hits(points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: np.ndarray):
    """Yield ``(box_index, point_indices)`` for every box; the shared kernel of the two functions below."""
    p = np.asarray(points, np.float64)[:, :3]
    center = np.asarray(center, np.float64).reshape(-1, 3)
    size = np.asarray(size, np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    # One box at a time keeps memory at O(N) for multi-million-point aggregated clouds. Points are
    # sorted by x once, so each box only looks at the slab of points within its bounding radius in x,
    # then a bounding-sphere test, then the exact one: only the few nearby points get rotated.
    radius2 = (size ** 2).sum(axis=1) / 4
    order = np.argsort(p[:, 0], kind="stable")
    xs = p[order, 0]
    for b in range(len(center)):
        reach = np.sqrt(radius2[b] + 1e-9) + 1e-9
        lo = int(np.searchsorted(xs, center[b, 0] - reach, side="left"))
        hi = int(np.searchsorted(xs, center[b, 0] + reach, side="right"))
        cand = order[lo:hi]
        d = p[cand] - center[b]
        near = cand[(d * d).sum(axis=1) <= radius2[b] + 1e-9]
        if len(near) == 0:
            yield b, near
            continue
        dn = p[near] - center[b]
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        lx = c * dn[:, 0] + s * dn[:, 1]
        ly = -s * dn[:, 0] + c * dn[:, 1]
        half = size[b] / 2
        inside = (np.abs(lx) <= half[0]) & (np.abs(ly) <= half[1]) & (np.abs(dn[:, 2]) <= half[2])
        yield b, near[inside]


def points_in_boxes_mask(points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Which points lie inside which boxes (boundary inclusive, as the devkit's ``points_in_box``).

    Args:
        points: ``(N, 3+)`` metres, same frame as the boxes.
        center, size, yaw: ``(B, 3)``, ``(B, 3)`` ``(l, w, h)``, ``(B,)``.
    Returns:
        ``(N, B)`` bool.
    """
    out = np.zeros((len(points), len(np.asarray(center).reshape(-1, 3))), dtype=bool)
    for b, idx in _box_hits(points, center, size, yaw):
        out[idx, b] = True
    return out


def points_in_boxes(points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Index of the box containing each point, -1 where none (the lowest box index wins on overlap).

    Args, frames and units as :func:`points_in_boxes_mask`. Returns ``(N,)`` int64. Memory is
    ``O(N)``, so it suits aggregated multi-sweep clouds.
    """
    out = np.full(len(points), -1, np.int64)
    for b, idx in _box_hits(points, center, size, yaw):
        free = idx[out[idx] < 0]
        out[free] = b
    return out
