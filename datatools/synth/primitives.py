"""Solid primitives of the analytic world: oriented boxes, vertical cylinders and spheres.

Everything in the synthetic world (buildings, kerbs, lawns, tree trunks and crowns, poles, car bodies,
pedestrians, cones) is a union of these three convex solids, so ray casting, surface distances and
voxel occupancy all have exact closed forms. A :class:`Primitives` is a struct of arrays in one frame
(global, unless stated otherwise) at one instant.

Shape parameters (``half``):

- box: ``(l/2, w/2, h/2)`` along its own axes; the box is rotated by ``yaw`` about +z.
- cylinder: ``(r, r, h/2)``; its axis is vertical through ``center`` (``yaw`` is ignored).
- sphere: ``(r, r, r)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KIND_BOX", "KIND_CYLINDER", "KIND_SPHERE", "Primitives", "make_primitives"]

KIND_BOX = 0
KIND_CYLINDER = 1
KIND_SPHERE = 2


@dataclass(frozen=True)
class Primitives:
    """P primitives in one frame at one instant.

    Attributes:
        kind: ``(P,)`` int8, one of ``KIND_*``.
        center: ``(P, 3)`` float64 metres, centre of the solid.
        half: ``(P, 3)`` float64 metres, half extents (see the module docstring).
        yaw: ``(P,)`` float64 radians about +z (boxes only).
        label: ``(P,)`` uint8 nuScenes lidarseg index of the surface.
        owner: ``(P,)`` int32 index of the agent it belongs to in its scene, -1 for static structure.
        color: ``(P, 3)`` uint8 RGB albedo used by the cameras.
        reflectivity: ``(P,)`` float32 in ``[0, 1]``, LiDAR intensity scale.
    """

    kind: np.ndarray
    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    label: np.ndarray
    owner: np.ndarray
    color: np.ndarray
    reflectivity: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @classmethod
    def empty(cls) -> Primitives:
        return cls(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint8),
                   np.zeros(0, np.int32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32))

    @classmethod
    def concat(cls, parts: list[Primitives]) -> Primitives:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def select(self, index: np.ndarray) -> Primitives:
        """The primitives at ``index`` (bool mask or integer indices)."""
        return Primitives(*(getattr(self, f)[index] for f in _FIELDS))

    def placed(self, position: np.ndarray, yaw: float, owner: int) -> Primitives:
        """Primitives given in a body frame, placed at ``position`` ``(3,)`` with heading ``yaw``."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Primitives(self.kind, self.center @ rot.T + position, self.half, self.yaw + yaw, self.label,
                          np.full(len(self), owner, np.int32), self.color, self.reflectivity)

    def bounding_radius(self) -> np.ndarray:
        """``(P,)`` radius of a sphere about ``center`` that contains each solid, metres."""
        h = self.half
        box = np.sqrt((h ** 2).sum(axis=1))
        cyl = np.hypot(h[:, 0], h[:, 2])
        return np.where(self.kind == KIND_BOX, box, np.where(self.kind == KIND_CYLINDER, cyl, h[:, 0]))

    def xy_radius(self) -> np.ndarray:
        """``(P,)`` radius of a vertical cylinder about ``center`` that contains each solid, metres."""
        h = self.half
        return np.where(self.kind == KIND_BOX, np.hypot(h[:, 0], h[:, 1]), h[:, 0])

    def z_half(self) -> np.ndarray:
        """``(P,)`` half height of each solid, metres."""
        return self.half[:, 2]

    def corners(self) -> np.ndarray:
        """``(P, 8, 3)`` corners of each solid's bounding box (exact for boxes, axis-aligned otherwise)."""
        sx = np.array([1, 1, -1, -1, 1, 1, -1, -1], np.float64)
        sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], np.float64)
        sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], np.float64)
        yaw = np.where(self.kind == KIND_BOX, self.yaw, 0.0)
        lx = sx[None] * self.half[:, :1]
        ly = sy[None] * self.half[:, 1:2]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = c * lx - s * ly + self.center[:, :1]
        y = s * lx + c * ly + self.center[:, 1:2]
        z = sz[None] * self.half[:, 2:3] + self.center[:, 2:3]
        return np.stack([x, y, z], axis=-1)


_FIELDS = ("kind", "center", "half", "yaw", "label", "owner", "color", "reflectivity")


def make_primitives(kind: list[int], center: list, half: list, yaw: list, label: list, color: list,
                    reflectivity: list, owner: int = -1) -> Primitives:
    """Build a :class:`Primitives` from Python lists (one entry per primitive)."""
    n = len(kind)
    return Primitives(np.asarray(kind, np.int8).reshape(n), np.asarray(center, np.float64).reshape(n, 3),
                      np.asarray(half, np.float64).reshape(n, 3), np.asarray(yaw, np.float64).reshape(n),
                      np.asarray(label, np.uint8).reshape(n), np.full(n, owner, np.int32),
                      np.asarray(color, np.uint8).reshape(n, 3), np.asarray(reflectivity, np.float32).reshape(n))
