"""The map: the town's vector map as a nuScenes map-expansion JSON, and its raster semantic prior.

`NuScenesMap(dataroot, map_name=location)` loads ``maps/expansion/<location>.json``; the devkit only
accepts its four real location names, so the synthetic town is filed under one of them (the
config's ``location``, ``singapore-onenorth`` by default). Layers written: road segments (pieces
and intersections), lanes (with left/right divider segments and straight arcline paths), drivable
area, road blocks, road and lane dividers, pedestrian crossings and walkways; the other layers are
present and empty. All coordinates are global metres.

The raster (``maps/<token>.png``, 0.1 m per pixel, 8-bit 0/255, origin at the bottom-left) marks
the drivable area, as the devkit's ``MapMask`` expects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from datatools.synth.tokens import make_token
from datatools.synth.town import TownLayout

__all__ = ["MapGeometry", "build_map", "write_map_expansion", "write_raster", "RASTER_RESOLUTION"]

RASTER_RESOLUTION = 0.1
"""Metres per pixel of the raster map (the devkit's native resolution)."""


@dataclass(frozen=True)
class MapGeometry:
    """The town's vector map, global frame, metres.

    Attributes:
        road_pieces: ``[(4, 2) polygon, ...]`` carriageway between intersections.
        intersections: ``[(4, 2) polygon, ...]``.
        lanes: ``[(polygon (4, 2), left (2, 2), right (2, 2), heading), ...]``: lane polygon, its left and
            right boundary (start, end) in driving direction, and its heading (radians, global).
        road_dividers: ``[(2, 2) polyline, ...]`` painted centre lines.
        lane_dividers: ``[(2, 2) polyline, ...]`` painted lines between lanes of one direction.
        crossings: ``[(4, 2) polygon, ...]`` zebra crossings.
        walkways: ``[(4, 2) polygon, ...]`` sidewalks.
        piece_of_divider, piece_of_crossing: index into ``road_pieces`` of each divider / crossing.
    """

    road_pieces: list
    intersections: list
    lanes: list
    road_dividers: list
    lane_dividers: list
    crossings: list
    walkways: list
    piece_of_divider: list
    piece_of_crossing: list


def _rect(town: TownLayout, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """Counter-clockwise rectangle, town -> global ``(4, 2)``."""
    return town.to_global(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))


def build_map(town: TownLayout) -> MapGeometry:
    """The vector map of ``town``."""
    hw, lw, sw, e = town.road_half_width, town.lane_width, town.sidewalk_width, town.half_extent
    lines = list(town.road_lines)
    g = MapGeometry([], [], [], [], [], [], [], [], [])
    breaks = [-e] + [v for c in lines for v in (c - hw, c + hw)] + [e]
    pieces = list(zip(breaks[0::2], breaks[1::2]))  # along-road spans between intersections

    def xy(along_x: bool, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.stack([a, b], axis=-1) if along_x else np.stack([b, a], axis=-1)

    for along_x in (True, False):
        for c in lines:
            for a0, a1 in pieces:
                piece = len(g.road_pieces)
                corners = xy(along_x, np.array([a0, a1, a1, a0]), np.array([c - hw, c - hw, c + hw, c + hw]))
                g.road_pieces.append(town.to_global(corners if along_x else corners[::-1]))
                # Paint (and so the dividers) stops short of the crossings at intersection ends.
                p0 = a0 + (sw + 1.0 if a0 > -e else 0.0)
                p1 = a1 - (sw + 1.0 if a1 < e else 0.0)
                g.road_dividers.append(town.to_global(xy(along_x, np.array([p0, p1]), np.array([c, c]))))
                g.piece_of_divider.append(piece)
                for k in range(1, town.lanes_per_direction):
                    for side in (-1, 1):
                        off = c + side * k * lw
                        g.lane_dividers.append(town.to_global(xy(along_x, np.array([p0, p1]), np.array([off, off]))))
                for direction in (1, -1):
                    # Right-hand traffic: +along keeps to the -across side when along x, +across when along y.
                    side = -direction if along_x else direction
                    heading = (0.0 if direction > 0 else np.pi) if along_x else (np.pi / 2 if direction > 0 else -np.pi / 2)
                    start, end = (a0, a1) if direction > 0 else (a1, a0)
                    for j in range(town.lanes_per_direction):
                        inner, outer = c + side * j * lw, c + side * (j + 1) * lw
                        # Looking along the heading, "left" is towards the centre line for the lanes on
                        # the right-hand side of the road.
                        left, right = inner, outer
                        poly = xy(along_x, np.array([start, end, end, start]), np.array([right, right, left, left]))
                        g.lanes.append((town.to_global(poly),
                                        town.to_global(xy(along_x, np.array([start, end]), np.array([left, left]))),
                                        town.to_global(xy(along_x, np.array([start, end]), np.array([right, right]))),
                                        float(heading + town.yaw)))
                for a_edge, outward in ((a0, -1.0), (a1, 1.0)):
                    if abs(a_edge) >= e:
                        continue
                    s0, s1 = sorted((a_edge, a_edge - outward * sw))
                    corners = xy(along_x, np.array([s0, s1, s1, s0]), np.array([c - hw, c - hw, c + hw, c + hw]))
                    g.crossings.append(town.to_global(corners if along_x else corners[::-1]))
                    g.piece_of_crossing.append(piece)
    for cx in lines:
        for cy in lines:
            g.intersections.append(_rect(town, cx - hw, cx + hw, cy - hw, cy + hw))
    for x0, x1, y0, y1, (rw, re, rs, rn) in town.blocks():
        if rw:
            g.walkways.append(_rect(town, x0, x0 + sw, y0, y1))
        if re:
            g.walkways.append(_rect(town, x1 - sw, x1, y0, y1))
        if rs:
            g.walkways.append(_rect(town, x0, x1, y0, y0 + sw))
        if rn:
            g.walkways.append(_rect(town, x0, x1, y1 - sw, y1))
    return g


class _Builder:
    """Accumulates nodes, lines and polygons with deterministic tokens."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.nodes: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self.count = 0

    def token(self, kind: str) -> str:
        self.count += 1
        return make_token(self.seed, f"map/{kind}/{self.count}")

    def node(self, p: np.ndarray) -> str:
        tok = self.token("node")
        self.nodes.append({"token": tok, "x": round(float(p[0]), 4), "y": round(float(p[1]), 4)})
        return tok

    def line(self, pts: np.ndarray) -> tuple[str, list[str]]:
        nodes = [self.node(p) for p in pts]
        tok = self.token("line")
        self.lines.append({"token": tok, "node_tokens": nodes})
        return tok, nodes

    def polygon(self, pts: np.ndarray) -> str:
        tok = self.token("polygon")
        self.polygons.append({"token": tok, "exterior_node_tokens": [self.node(p) for p in pts], "holes": []})
        return tok


def write_map_expansion(geom: MapGeometry, town: TownLayout, path: Path, seed: int) -> None:
    """Write the map-expansion JSON (version 1.3) that ``NuScenesMap`` loads."""
    b = _Builder(seed)
    drivable_token = b.token("drivable_area")
    piece_tokens, polygon_tokens = [], []
    road_segment = []
    for poly in geom.road_pieces:
        pt = b.polygon(poly)
        polygon_tokens.append(pt)
        tok = b.token("road_segment")
        piece_tokens.append(tok)
        road_segment.append({"token": tok, "polygon_token": pt, "is_intersection": False,
                             "drivable_area_token": drivable_token})
    for poly in geom.intersections:
        pt = b.polygon(poly)
        polygon_tokens.append(pt)
        road_segment.append({"token": b.token("road_segment"), "polygon_token": pt, "is_intersection": True,
                             "drivable_area_token": drivable_token})
    lane, arcline, connectivity = [], {}, {}
    for poly, left, right, heading in geom.lanes:
        pt = b.polygon(poly)
        from_edge, _ = b.line(np.stack([right[0], left[0]]))
        to_edge, _ = b.line(np.stack([right[1], left[1]]))
        tok = b.token("lane")
        lane.append({"token": tok, "polygon_token": pt, "lane_type": "CAR", "from_edge_line_token": from_edge,
                     "to_edge_line_token": to_edge,
                     "left_lane_divider_segments": [{"node_token": b.node(p), "segment_type": "DOUBLE_DASHED_WHITE"}
                                                    for p in left],
                     "right_lane_divider_segments": [{"node_token": b.node(p), "segment_type": "NIL"}
                                                     for p in right]})
        mid0, mid1 = (left[0] + right[0]) / 2, (left[1] + right[1]) / 2
        length = float(np.linalg.norm(mid1 - mid0))
        arcline[tok] = [{"start_pose": [float(mid0[0]), float(mid0[1]), heading],
                         "end_pose": [float(mid1[0]), float(mid1[1]), heading], "shape": "LSL",
                         "radius": 999.999, "segment_length": [0.0, length, 0.0]}]
        connectivity[tok] = {"incoming": [], "outgoing": []}
    road_divider = []
    for pts, piece in zip(geom.road_dividers, geom.piece_of_divider):
        lt, _ = b.line(pts)
        road_divider.append({"token": b.token("road_divider"), "line_token": lt,
                             "road_segment_token": piece_tokens[piece]})
    lane_divider = []
    for pts in geom.lane_dividers:
        lt, nodes = b.line(pts)
        lane_divider.append({"token": b.token("lane_divider"), "line_token": lt,
                             "lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                       for n in nodes]})
    ped_crossing = []
    for poly, piece in zip(geom.crossings, geom.piece_of_crossing):
        ped_crossing.append({"token": b.token("ped_crossing"), "polygon_token": b.polygon(poly),
                             "road_segment_token": piece_tokens[piece]})
    walkway = [{"token": b.token("walkway"), "polygon_token": b.polygon(poly)} for poly in geom.walkways]
    extent = _raster_extent(town)
    doc = {
        "version": "1.3",
        "canvas_edge": [extent[0], extent[1]],
        "node": b.nodes, "line": b.lines, "polygon": b.polygons,
        "drivable_area": [{"token": drivable_token, "polygon_tokens": polygon_tokens}],
        "road_segment": road_segment, "road_block": [], "lane": lane, "ped_crossing": ped_crossing,
        "walkway": walkway, "stop_line": [], "carpark_area": [], "road_divider": road_divider,
        "lane_divider": lane_divider, "traffic_light": [], "arcline_path_3": arcline,
        "connectivity": connectivity, "lane_connector": [],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, separators=(",", ":")))


def _raster_extent(town: TownLayout) -> tuple[float, float]:
    """Global ``(width, height)`` metres the raster must cover: from the origin to past the town."""
    e = town.half_extent
    corners = town.to_global(np.array([[-e, -e], [e, -e], [e, e], [-e, e]]))
    return float(np.ceil(corners[:, 0].max() + 20.0)), float(np.ceil(corners[:, 1].max() + 20.0))


def write_raster(geom: MapGeometry, town: TownLayout, path: Path) -> tuple[int, int]:
    """Write the drivable-area raster PNG; returns its ``(width, height)`` in pixels."""
    w_m, h_m = _raster_extent(town)
    w, h = int(round(w_m / RASTER_RESOLUTION)), int(round(h_m / RASTER_RESOLUTION))
    mask = np.zeros((h, w), np.uint8)
    for poly in geom.road_pieces + geom.intersections:
        px = np.round(poly[:, 0] / RASTER_RESOLUTION).astype(np.int32)
        py = np.round(h - poly[:, 1] / RASTER_RESOLUTION).astype(np.int32)  # row 0 is the top (max y)
        cv2.fillPoly(mask, [np.stack([px, py], axis=1)], 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding of the raster map failed")
    path.write_bytes(buf.tobytes())
    return w, h
