"""Vector map labels: divider, pedestrian-crossing and road-boundary polylines around the ego.

The construction follows MapTR / VAD on the nuScenes map expansion:

- **divider**: the ``road_divider`` and ``lane_divider`` lines;
- **ped_crossing**: the contours of the union of the ``ped_crossing`` polygons;
- **boundary**: the contours (outer rings and holes) of the union of the ``road_segment`` and
  ``lane`` polygons, i.e. the edge of the road surface.

Every line is clipped to a patch centred on the ego origin and aligned with its heading (60 m along
x by 30 m along y by default), expressed in the keyframe's ego frame (``x, y`` only; the map is 2D),
split into its connected pieces, and resampled to 20 points evenly spaced by arc length, first and
last point on the piece's ends (a closed contour inside the patch starts and ends at the same
point). Contours are oriented counter-clockwise (holes clockwise) before clipping, so every
polyline has a defined direction. Clipping is exact (shapely); unlike the devkit's
``get_records_in_patch``, a line that crosses the patch without a vertex inside is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient
from shapely.ops import linemerge, unary_union

from datatools.classes import MAP_CLASSES
from datatools.geometry import matrix_to_yaw
from datatools.label_groups import MAP_POINTS, MapElements

__all__ = ["VectorMapConfig", "VectorMap", "MapIndex", "vector_map", "resample_polyline"]

_DIVIDER, _PED, _BOUNDARY = (MAP_CLASSES.index(c) for c in ("divider", "ped_crossing", "boundary"))


@dataclass(frozen=True)
class VectorMapConfig:
    """Parameters of the vector map label.

    Attributes:
        patch_x: patch length along the ego x axis (forward), metres.
        patch_y: patch width along the ego y axis (left), metres.
        num_points: points per polyline.
        min_length: pieces shorter than this (metres) are dropped (clipping leaves slivers).
    """

    patch_x: float = 60.0
    patch_y: float = 30.0
    num_points: int = MAP_POINTS
    min_length: float = 1e-3


class VectorMap(MapElements):
    """The ``map.npz`` group of one keyframe (:class:`datatools.label_groups.MapElements`).

    Attributes:
        polylines: ``(M, K, 2)`` float32 metres, keyframe ego frame.
        labels: ``(M,)`` int64 index into :data:`datatools.classes.MAP_CLASSES`.
    """

    def counts(self) -> dict[str, int]:
        """Polylines per map class."""
        return {name: int((self.labels == i).sum()) for i, name in enumerate(MAP_CLASSES)}


class MapIndex:
    """The map expansion's geometry for the three classes, in global coordinates, with spatial
    indexes, built once per location (building reads every record; querying a patch is then cheap).

    Args:
        map_api: the devkit's ``NuScenesMap``.
    """

    def __init__(self, map_api) -> None:
        explorer = map_api.explorer
        lines = [explorer.extract_line(r["line_token"]) for layer in ("road_divider", "lane_divider")
                 for r in getattr(map_api, layer)]
        self.dividers = [g for g in lines if not g.is_empty]
        self.crossings = [_valid(explorer.extract_polygon(r["polygon_token"])) for r in map_api.ped_crossing]
        self.surfaces = [_valid(explorer.extract_polygon(r["polygon_token"]))
                         for layer in ("road_segment", "lane") for r in getattr(map_api, layer)]
        self.crossings = [g for g in self.crossings if not g.is_empty]
        self.surfaces = [g for g in self.surfaces if not g.is_empty]
        self._trees = {name: shapely.STRtree(geoms) for name, geoms in
                       (("dividers", self.dividers), ("crossings", self.crossings), ("surfaces", self.surfaces))}

    def query(self, name: str, patch: Polygon) -> list[BaseGeometry]:
        """Geometries of ``name`` (``dividers``, ``crossings``, ``surfaces``) whose bounds meet ``patch``."""
        geoms = getattr(self, name)
        if not geoms:
            return []
        idx = np.sort(self._trees[name].query(patch))
        return [geoms[i] for i in idx]


def _valid(g: BaseGeometry) -> BaseGeometry:
    # Map polygons are occasionally self-touching; make_valid keeps their area (the devkit skips
    # invalid polygons, which would drop road surface).
    return g if g.is_valid else shapely.make_valid(g)


def resample_polyline(coords: np.ndarray, num_points: int) -> np.ndarray:
    """``(P, 2)`` polyline -> ``(num_points, 2)`` points evenly spaced by arc length, ends kept."""
    c = np.asarray(coords, np.float64)
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.linspace(0.0, s[-1], num_points)
    return np.stack([np.interp(target, s, c[:, 0]), np.interp(target, s, c[:, 1])], axis=1)


def _pieces(g: BaseGeometry) -> list[LineString]:
    """The connected line pieces of a clipping result (points and empty parts dropped)."""
    lines, stack = [], [g]
    while stack:
        h = stack.pop()
        if h.is_empty:
            continue
        if isinstance(h, LineString):
            lines.append(LineString(h.coords))
        elif hasattr(h, "geoms"):
            stack.extend(reversed(list(h.geoms)))
    if len(lines) > 1:
        # Clipping splits a ring at its start point and a line where it leaves and re-enters;
        # pieces that meet end to end are one polyline.
        return [p for p in shapely.get_parts(linemerge(lines)) if isinstance(p, LineString)]
    return lines


def _contours(polygons: list[BaseGeometry], clip: Polygon) -> list[BaseGeometry]:
    """Oriented rings (outer counter-clockwise, holes clockwise) of the union of ``polygons``, each
    clipped to ``clip`` first to bound the work."""
    if not polygons:
        return []
    merged = unary_union([p.intersection(clip) for p in polygons])
    rings: list[BaseGeometry] = []
    for p in shapely.get_parts(merged):
        if not isinstance(p, Polygon) or p.is_empty:
            continue
        p = orient(p, sign=1.0)
        rings.append(LineString(p.exterior.coords))
        rings.extend(LineString(r.coords) for r in p.interiors)
    return rings


def vector_map(index: MapIndex, global_from_ego: np.ndarray, config: VectorMapConfig = VectorMapConfig()) -> VectorMap:
    """The vector map around one keyframe.

    Args:
        index: the location's :class:`MapIndex`.
        global_from_ego: ``(4, 4)`` the keyframe's ego pose.
        config: patch size and points per polyline.
    Returns:
        :class:`VectorMap`, dividers first, then crossings, then boundaries.
    """
    yaw = matrix_to_yaw(global_from_ego[:3, :3])
    cx, cy = float(global_from_ego[0, 3]), float(global_from_ego[1, 3])
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = config.patch_x / 2, config.patch_y / 2

    def patch_of(mx: float, my: float) -> Polygon:
        local = np.array([[-mx, -my], [mx, -my], [mx, my], [-mx, my]])
        return Polygon(np.stack([cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1]], 1))

    patch = patch_of(hx, hy)
    # Polygons are cut to a patch 1 m larger before their union: the cut edges then lie outside
    # the real patch and vanish when the contours are clipped to it.
    wide = patch_of(hx + 1.0, hy + 1.0)
    groups = [
        (_DIVIDER, index.query("dividers", patch)),
        (_PED, _contours(index.query("crossings", wide), wide)),
        (_BOUNDARY, _contours(index.query("surfaces", wide), wide)),
    ]
    lines, labels = [], []
    for label, geoms in groups:
        for g in geoms:
            for piece in _pieces(g.intersection(patch)):
                if piece.length < config.min_length:
                    continue
                xy = np.asarray(piece.coords)[:, :2] - (cx, cy)
                ego = np.stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]], axis=1)
                lines.append(resample_polyline(ego, config.num_points))
                labels.append(label)
    if not lines:
        return VectorMap(np.zeros((0, config.num_points, 2), np.float32), np.zeros(0, np.int64))
    return VectorMap(np.stack(lines).astype(np.float32), np.asarray(labels, np.int64))
