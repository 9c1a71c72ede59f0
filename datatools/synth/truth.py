"""Analytic ground-truth occupancy and flow of a keyframe, on a voxel grid in its ego frame.

Definition (what a perfect surface labeller would mark):

- A voxel is *occupied* when the boundary surface of some solid crosses it: it intersects the solid
  but does not lie entirely inside it. Solids are the primitives of the world (building boxes,
  kerb and lawn slabs, trunks, crowns, poles, agent bodies). Interiors of large solids (a building's
  inside) stay empty, as they are for LiDAR-derived labels. The ground is the plane ``z = road_z``
  (a surface, so exactly one layer of voxels, ``[-0.5, 0)`` on the default grid).
- The class of an occupied voxel is that of the highest-priority surface crossing it: agents
  (vehicles, pedestrians, cyclists, cones, barriers) > manmade > vegetation > sidewalk > other flat >
  terrain > driveable surface. So a voxel holding a car's wheel-arch and the road is ``car``; a voxel
  spanning a kerb is ``sidewalk``. Ids are :data:`datatools.classes.OCC_CLASSES`, 17 = empty.
- The ego car itself is not part of the truth (labels remove it too).
- Flow is the motion of the voxel's owning agent over the next 0.5 s relative to the ground,
  expressed in the keyframe's ego frame (metres per 0.5 s); zero for everything static.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.classes import LIDARSEG_TO_OCC, OCC_EMPTY
from datatools.grid import GridSpec
from datatools.synth.primitives import KIND_BOX, KIND_CYLINDER, Primitives
from datatools.synth.world import SceneWorld, World

__all__ = ["TruthFrame", "truth_occupancy", "CLASS_PRIORITY", "FLOW_HORIZON_S"]

FLOW_HORIZON_S = 0.5
"""Flow is the displacement over this many seconds (one keyframe interval)."""

CLASS_PRIORITY = np.zeros(18, np.int16)
"""Priority of each occupancy id when several surfaces share a voxel (higher wins)."""
for _occ, _rank in {1: 100, 2: 100, 3: 100, 4: 100, 5: 100, 6: 100, 7: 100, 8: 100, 9: 100, 10: 100,
                    15: 60, 16: 50, 13: 40, 12: 35, 14: 30, 11: 20, 0: 10}.items():
    CLASS_PRIORITY[_occ] = _rank


@dataclass(frozen=True)
class TruthFrame:
    """Truth of one keyframe.

    Attributes:
        semantics: ``(X, Y, Z)`` uint8 occupancy ids (17 empty), grid indexed ``[x, y, z]``, ego frame.
        flow: ``(X, Y, Z, 3)`` float32 metres per 0.5 s, ego frame.
        ego_from_global: ``(4, 4)`` the keyframe's ego frame.
    """

    semantics: np.ndarray
    flow: np.ndarray
    ego_from_global: np.ndarray


def truth_occupancy(world: World, scene: SceneWorld, timestamp_us: int, grid: GridSpec) -> TruthFrame:
    """Analytic occupancy and flow at the keyframe ``timestamp_us`` of ``scene``, on ``grid`` (ego frame)."""
    global_from_ego = world.global_from_ego(scene, timestamp_us)
    ego_from_global = np.linalg.inv(global_from_ego)
    ego_yaw = float(np.arctan2(global_from_ego[1, 0], global_from_ego[0, 0]))
    shape = grid.shape
    sem = np.full(shape, OCC_EMPTY, np.uint8)
    rank = np.zeros(shape, np.int16)
    flow = np.zeros((*shape, 3), np.float32)
    vmin = np.asarray(grid.range_min)
    vs = np.asarray(grid.voxel_size)
    # Ground plane: one layer, classed by the town map at each voxel centre.
    iz = int(np.floor((world.town.road_z - vmin[2]) / vs[2]))
    if 0 <= iz < shape[2]:
        cx = vmin[0] + (np.arange(shape[0]) + 0.5) * vs[0]
        cy = vmin[1] + (np.arange(shape[1]) + 0.5) * vs[1]
        gx, gy = np.meshgrid(cx, cy, indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size), np.ones(gx.size)], axis=1) @ global_from_ego.T
        occ = LIDARSEG_TO_OCC[world.ground_label(pts[:, :2])].reshape(shape[:2])
        sem[:, :, iz] = occ
        rank[:, :, iz] = CLASS_PRIORITY[occ]
    prims = world.primitives(scene, timestamp_us)
    centers = prims.center @ ego_from_global[:3, :3].T + ego_from_global[:3, 3]
    ego_prims = Primitives(prims.kind, centers, prims.half, prims.yaw - ego_yaw, prims.label, prims.owner,
                           prims.color, prims.reflectivity)
    radius = ego_prims.bounding_radius()
    lo_g, hi_g = vmin, np.asarray(grid.range_max)
    gap = np.maximum(np.maximum(lo_g - centers, centers - hi_g), 0)
    near = np.flatnonzero(np.linalg.norm(gap, axis=1) <= radius)
    rot = ego_from_global[:3, :3]
    agent_flow = np.array([rot @ a.velocity * FLOW_HORIZON_S for a in scene.agents]).reshape(-1, 3)
    corners = ego_prims.select(near).corners()
    for j, p in enumerate(near):
        i0 = np.clip(np.floor((corners[j].min(axis=0) - vmin) / vs).astype(int), 0, shape)
        i1 = np.clip(np.floor((corners[j].max(axis=0) - vmin) / vs).astype(int) + 1, 0, shape)
        if np.any(i1 <= i0):
            continue
        axes = [vmin[a] + (np.arange(i0[a], i1[a]) + 0.5) * vs[a] for a in range(3)]
        vc = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        surf = _surface_voxels(vc, vs / 2, int(ego_prims.kind[p]), centers[p], ego_prims.half[p],
                               float(ego_prims.yaw[p]))
        if not surf.any():
            continue
        idx = np.argwhere(surf.reshape(i1 - i0)) + i0
        occ = int(LIDARSEG_TO_OCC[prims.label[p]])
        r = CLASS_PRIORITY[occ]
        sel = rank[idx[:, 0], idx[:, 1], idx[:, 2]] < r
        idx = idx[sel]
        sem[idx[:, 0], idx[:, 1], idx[:, 2]] = occ
        rank[idx[:, 0], idx[:, 1], idx[:, 2]] = r
        owner = int(prims.owner[p])
        flow[idx[:, 0], idx[:, 1], idx[:, 2]] = agent_flow[owner] if owner >= 0 else 0.0
    return TruthFrame(sem, flow, ego_from_global)


def _surface_voxels(vc: np.ndarray, hv: np.ndarray, kind: int, center: np.ndarray, half: np.ndarray,
                    yaw: float) -> np.ndarray:
    """``(M,)`` bool: voxels (centres ``vc`` ``(M, 3)``, half sizes ``hv``) crossed by the solid's surface."""
    d = vc - center
    if kind == KIND_BOX:
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        u = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        w = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        # Separating axes: the world x, y, z axes and the box's two horizontal axes.
        ex = c * half[0] + s * half[1]
        ey = s * half[0] + c * half[1]
        pu = hv[0] * c + hv[1] * s
        pw = hv[0] * s + hv[1] * c
        meets = ((np.abs(d[:, 0]) <= hv[0] + ex) & (np.abs(d[:, 1]) <= hv[1] + ey)
                 & (np.abs(d[:, 2]) <= hv[2] + half[2]) & (np.abs(u) <= half[0] + pu) & (np.abs(w) <= half[1] + pw))
        inside = (np.abs(u) + pu <= half[0]) & (np.abs(w) + pw <= half[1]) & (np.abs(d[:, 2]) + hv[2] <= half[2])
        return meets & ~inside
    if kind == KIND_CYLINDER:
        qx = np.maximum(np.abs(d[:, 0]) - hv[0], 0)
        qy = np.maximum(np.abs(d[:, 1]) - hv[1], 0)
        zin = np.abs(d[:, 2]) <= hv[2] + half[2]
        meets = zin & (qx ** 2 + qy ** 2 <= half[0] ** 2)
        inside = ((np.abs(d[:, 0]) + hv[0]) ** 2 + (np.abs(d[:, 1]) + hv[1]) ** 2 <= half[0] ** 2) & (
            np.abs(d[:, 2]) + hv[2] <= half[2])
        return meets & ~inside
    q = np.maximum(np.abs(d) - hv, 0)
    meets = (q ** 2).sum(axis=1) <= half[0] ** 2
    inside = ((np.abs(d) + hv) ** 2).sum(axis=1) <= half[0] ** 2
    return meets & ~inside
