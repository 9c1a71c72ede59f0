"""Occupancy flow: per voxel, where the object it belongs to carries it over the next 0.5 s.

Definition (keyframe ego frame, metres per 0.5 s, relative to the ground):

- Every box of the keyframe has a pose ``P_t`` (centre, yaw) and a pose ``P_{t+h}`` at ``h = 0.5 s``
  later, both expressed in the *current* ego frame (a frame fixed to the ground at time ``t``), so
  their difference is the object's own motion, not the ego's.
- ``P_{t+h}`` comes from the same instance's annotation at the next keyframe (the box poses,
  including their rotation), interpolated linearly in centre and yaw to exactly ``h`` when the next
  keyframe is not 0.5 s away. An instance without an annotation at the next keyframe falls back to
  its annotated velocity: ``centre + (vx, vy, 0) * h``, yaw unchanged. With neither, the object's
  motion is unknown.
- A voxel belongs to a box when it is occupied, its centre lies in the box scaled by
  ``box_scale`` (the occupancy pipeline keeps an object's points within its box enlarged by the
  same factor) and then grown by ``margin`` on every side (a voxel holding such a point has its
  centre up to half a voxel farther out), and its class is not a static surface (11 driveable
  surface ... 16 vegetation), so the road under a car does not move with it. The first box (in
  annotation order) wins on overlap.
- ``flow(x) = P_{t+h} P_t^{-1} x - x`` for such a voxel's centre ``x``: the rigid motion of the box,
  so a turning car's corners move differently from its centre. Every other voxel has flow 0.
  Voxels of a box whose motion is unknown are NaN ("do not supervise").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.boxes import Boxes3D, points_in_boxes
from datatools.classes import OCC_EMPTY
from datatools.geometry import wrap_angle
from datatools.grid import GridSpec

__all__ = ["FlowConfig", "BoxMotion", "box_motion", "occupancy_flow", "STATIC_SURFACE_CLASSES",
           "MOTION_FROM_NEXT", "MOTION_FROM_VELOCITY", "MOTION_UNKNOWN"]

STATIC_SURFACE_CLASSES: tuple[int, ...] = (11, 12, 13, 14, 15, 16)
"""Occupancy ids that never move with a box: driveable surface, other flat, sidewalk, terrain,
manmade, vegetation."""

MOTION_FROM_NEXT, MOTION_FROM_VELOCITY, MOTION_UNKNOWN = 0, 1, -1


@dataclass(frozen=True)
class FlowConfig:
    """Parameters of the flow label.

    Attributes:
        horizon: seconds of motion the flow spans (0.5 s: one keyframe interval).
        box_scale: factor on box sizes when collecting a box's voxels (the build passes the
            occupancy pipeline's own object enlargement).
        margin: metres then added to every side.
    """

    horizon: float = 0.5
    box_scale: float = 1.0
    margin: float = 0.25


@dataclass(frozen=True)
class BoxMotion:
    """Each box's pose ``horizon`` seconds later, in the current ego frame.

    Attributes:
        center: ``(N, 3)`` float64 metres.
        yaw: ``(N,)`` float64 radians.
        source: ``(N,)`` int8: :data:`MOTION_FROM_NEXT` (next keyframe's annotation),
            :data:`MOTION_FROM_VELOCITY` (annotated velocity) or :data:`MOTION_UNKNOWN`.
    """

    center: np.ndarray
    yaw: np.ndarray
    source: np.ndarray

    @property
    def known(self) -> np.ndarray:
        return self.source != MOTION_UNKNOWN


def box_motion(boxes: Boxes3D, next_boxes: Boxes3D | None, dt_next: float | None,
               horizon: float = 0.5) -> BoxMotion:
    """Where each box is ``horizon`` seconds later.

    Args:
        boxes: the keyframe's boxes in its ego frame (velocity in m/s, NaN where unknown).
        next_boxes: the next keyframe's boxes transformed into the *same* (current) ego frame, or
            None at the end of a scene. Matched by instance token.
        dt_next: seconds from this keyframe to the next (ignored without ``next_boxes``).
        horizon: seconds.
    Returns:
        :class:`BoxMotion` aligned with ``boxes``.
    """
    n = len(boxes)
    center = np.full((n, 3), np.nan)
    yaw = np.full(n, np.nan)
    source = np.full(n, MOTION_UNKNOWN, np.int8)
    if next_boxes is not None and len(next_boxes) and dt_next is not None and dt_next > 0:
        where = {tok: i for i, tok in enumerate(next_boxes.instance)}
        match = np.array([where.get(tok, -1) for tok in boxes.instance], np.int64)
        has = match >= 0
        if has.any():
            m = match[has]
            s = horizon / dt_next
            # Linear interpolation of the pose to exactly `horizon` (the devkit interpolates boxes
            # between keyframes the same way).
            center[has] = boxes.center[has] + (next_boxes.center[m] - boxes.center[has]) * s
            yaw[has] = boxes.yaw[has] + wrap_angle(next_boxes.yaw[m] - boxes.yaw[has]) * s
            source[has] = MOTION_FROM_NEXT
    vel_ok = (source == MOTION_UNKNOWN) & np.all(np.isfinite(boxes.velocity), axis=1)
    if vel_ok.any():
        center[vel_ok, :2] = boxes.center[vel_ok, :2] + boxes.velocity[vel_ok] * horizon
        center[vel_ok, 2] = boxes.center[vel_ok, 2]
        yaw[vel_ok] = boxes.yaw[vel_ok]
        source[vel_ok] = MOTION_FROM_VELOCITY
    return BoxMotion(center, yaw, source)


def occupancy_flow(semantics: np.ndarray, grid: GridSpec, boxes: Boxes3D, motion: BoxMotion,
                   config: FlowConfig = FlowConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The flow grid of one keyframe (see the module docstring for the definition).

    Args:
        semantics: ``grid.shape`` uint8 occupancy ids (17 empty; everything else occupied).
        grid: the label grid, keyframe ego frame.
        boxes: the keyframe's boxes, same frame.
        motion: :func:`box_motion` of those boxes.
        config: margin.
    Returns:
        ``flow`` ``(*grid.shape, 3)`` float16, metres per ``config.horizon``, ego frame (NaN for
        voxels of boxes with unknown motion), and ``owner`` ``grid.shape`` int32: the index of the
        box each voxel was assigned to, -1 for none.
    """
    sem = np.asarray(semantics)
    if sem.shape != grid.shape:
        raise ValueError(f"semantics has shape {sem.shape}, the grid is {grid.shape}")
    flow = np.zeros((grid.num_voxels, 3), np.float32)
    owner = np.full(grid.num_voxels, -1, np.int32)
    if len(boxes):
        movable = (sem != OCC_EMPTY) & ~np.isin(sem, STATIC_SURFACE_CLASSES)
        cand = np.flatnonzero(movable.reshape(-1))
        idx = np.stack(np.unravel_index(cand, grid.shape), axis=1)
        centres = grid.index_to_center(idx)
        which = points_in_boxes(centres, boxes.center, boxes.size * config.box_scale + 2 * config.margin, boxes.yaw)
        inside = which >= 0
        cand, centres, which = cand[inside], centres[inside], which[inside]
        owner[cand] = which
        c0, y0 = boxes.center[which], boxes.yaw[which]
        c1, y1 = motion.center[which], motion.yaw[which]
        # Into the box frame at t, out of the box frame at t + horizon.
        d = centres - c0
        cos0, sin0 = np.cos(y0), np.sin(y0)
        lx = cos0 * d[:, 0] + sin0 * d[:, 1]
        ly = -sin0 * d[:, 0] + cos0 * d[:, 1]
        cos1, sin1 = np.cos(y1), np.sin(y1)
        moved = np.stack([c1[:, 0] + cos1 * lx - sin1 * ly, c1[:, 1] + sin1 * lx + cos1 * ly,
                          c1[:, 2] + d[:, 2]], axis=1)
        flow[cand] = moved - centres  # NaN where the box's motion is unknown
    return flow.reshape(*grid.shape, 3).astype(np.float16), owner.reshape(grid.shape)
