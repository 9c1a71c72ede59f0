"""The town: a grid of four-lane roads with kerbed sidewalks, lawns, pedestrian crossings and paint.

Everything here is in the *town frame* (metres, x east, y north, z up, road surface at
``road_z``); :meth:`TownLayout.global_from_town` places the town in the nuScenes global frame,
rotated and offset so that no road is axis-aligned in global coordinates and every global
coordinate is positive (the devkit's raster map has its origin at the bottom-left corner).

Roads run along ``x = c`` and ``y = c`` for every ``c`` in ``road_lines`` and span the whole town.
Each has ``lanes_per_direction`` lanes of ``lane_width`` each way (right-hand traffic), a kerb
``kerb_height`` high and a sidewalk ``sidewalk_width`` wide on both sides. Pedestrian crossings lie
on every road arm just outside each intersection, in line with the sidewalks of the crossing road.

Heights, and why: the road surface is at ``z = 0`` in the level frame, and the ego origin is on
it (as in nuScenes), so the road is at ``z = 0`` in every ego frame: the centre of the default
grid's 0.5 m voxel layer ``[-0.25, 0.25)``, not on a boundary, so ground points and ground truth
never straddle two layers. Kerbs (top ``0.15``) and lawns (top ``0.13``) stay in that layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TownLayout"]


@dataclass(frozen=True)
class TownLayout:
    """Geometry of the road network (town frame unless stated).

    Attributes:
        road_lines: centre-line coordinates of the roads along both axes, metres.
        half_extent: the town covers ``[-half_extent, half_extent]^2``, metres.
        lane_width: metres.
        lanes_per_direction: lanes each way.
        sidewalk_width: metres; pedestrian crossings are as wide.
        road_z: height of the road surface, metres.
        kerb_height: sidewalk top above the road, metres.
        lawn_height: lawn top above the road, metres.
        yaw: rotation of the town frame in the global frame, radians.
        offset: global ``(x, y)`` of the town origin, metres.
    """

    road_lines: tuple[float, ...] = (-100.0, 0.0, 100.0)
    half_extent: float = 160.0
    lane_width: float = 3.5
    lanes_per_direction: int = 2
    sidewalk_width: float = 3.0
    road_z: float = 0.0
    kerb_height: float = 0.15
    lawn_height: float = 0.13
    yaw: float = 0.3
    offset: tuple[float, float] = (300.0, 300.0)

    @property
    def road_half_width(self) -> float:
        return self.lane_width * self.lanes_per_direction

    @property
    def sidewalk_z(self) -> float:
        return self.road_z + self.kerb_height

    def global_from_town(self) -> np.ndarray:
        """``(4, 4)`` float64 rigid transform town -> global (rotation about z and an xy offset)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        t = np.eye(4)
        t[:2, :2] = [[c, -s], [s, c]]
        t[:2, 3] = self.offset
        return t

    def to_town(self, xy_global: np.ndarray) -> np.ndarray:
        """Global ``(N, 2)`` metres -> town ``(N, 2)`` metres."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = np.asarray(xy_global, np.float64)[:, :2] - np.asarray(self.offset)
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)

    def to_global(self, xy_town: np.ndarray) -> np.ndarray:
        """Town ``(N, 2)`` metres -> global ``(N, 2)`` metres."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        p = np.asarray(xy_town, np.float64).reshape(-1, 2)
        return np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], axis=1) + np.asarray(self.offset)

    def _line_offsets(self, v: np.ndarray) -> np.ndarray:
        """Signed offset of each coordinate from its nearest road line, ``(N,)``."""
        lines = np.asarray(self.road_lines)
        k = np.argmin(np.abs(v[:, None] - lines[None]), axis=1)
        return v - lines[k]

    def on_road(self, xy_town: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the point lies on a carriageway or an intersection (inside the town)."""
        p = np.asarray(xy_town, np.float64)
        hw = self.road_half_width
        inside = np.all(np.abs(p) <= self.half_extent, axis=1)
        return inside & ((np.abs(self._line_offsets(p[:, 0])) < hw) | (np.abs(self._line_offsets(p[:, 1])) < hw))

    def paint(self, xy_town: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: road paint at the point (centre double line, dashed lane lines, zebra crossings)."""
        p = np.asarray(xy_town, np.float64)
        hw = self.road_half_width
        ox = self._line_offsets(p[:, 0])  # offset from the nearest north-south road
        oy = self._line_offsets(p[:, 1])  # offset from the nearest east-west road
        out = np.zeros(len(p), bool)
        for along, across, along_off in ((p[:, 0], oy, ox), (p[:, 1], ox, oy)):
            on_arm = (np.abs(across) < hw) & (np.abs(along_off) >= hw)
            gap = np.abs(along_off) - hw  # distance from the intersection edge along the road
            crossing = on_arm & (gap < self.sidewalk_width)
            zebra = crossing & (np.mod(across + hw, 1.0) < 0.5)
            lines_zone = on_arm & (gap > self.sidewalk_width + 1.0)
            centre = np.abs(np.abs(across) - 0.15) < 0.06
            lane = np.zeros(len(p), bool)
            for k in range(1, self.lanes_per_direction):
                lane |= (np.abs(np.abs(across) - k * self.lane_width) < 0.075) & (np.mod(along, 9.0) < 3.0)
            edge = np.abs(np.abs(across) - (hw - 0.3)) < 0.075
            out |= zebra | (lines_zone & (centre | lane | edge))
        return out & np.all(np.abs(p) <= self.half_extent, axis=1)

    def blocks(self) -> list[tuple[float, float, float, float, tuple[bool, bool, bool, bool]]]:
        """City blocks between the roads: ``(x0, x1, y0, y1, (road_w, road_e, road_s, road_n))`` where the
        flags say which sides face a road (the rest face the town edge). Bounds are the kerb lines."""
        hw = self.road_half_width
        edges = [-self.half_extent, *self.road_lines, self.half_extent]
        spans = []
        for a, b in zip(edges[:-1], edges[1:]):
            ra, rb = a in self.road_lines, b in self.road_lines
            spans.append((a + hw if ra else a, b - hw if rb else b, ra, rb))
        return [(x0, x1, y0, y1, (rw, re, rs, rn)) for (x0, x1, rw, re) in spans for (y0, y1, rs, rn) in spans]

    def intersections(self) -> list[tuple[float, float]]:
        """Centres of the intersections, town frame."""
        return [(x, y) for x in self.road_lines for y in self.road_lines]
