"""Small hand-built worlds for the extras tests: keyframe records on a chosen ego path, and a minimal
map expansion the devkit's ``NuScenesMap`` loads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from datatools.geometry import make_transform, yaw_to_matrix
from datatools.records import Keyframe, LidarSweep

EGO_FROM_LIDAR = make_transform(yaw_to_matrix(-np.pi / 2), [0.94, 0.0, 1.84])
"""nuScenes-like roof LiDAR: 0.94 m ahead of the ego origin, 1.84 m up, x to the right."""


def keyframes_on_path(xy: np.ndarray, yaw: np.ndarray, dt: float = 0.5, scene: str = "scene-test") -> list[Keyframe]:
    """Keyframes whose ego poses are ``(x, y, yaw)``, ``dt`` seconds apart."""
    out = []
    n = len(xy)
    for i in range(n):
        ts = int(1_000_000_000 + round(i * dt * 1e6))
        pose = make_transform(yaw_to_matrix(float(yaw[i])), [float(xy[i][0]), float(xy[i][1]), 0.0])
        tok = f"{i:032x}"
        lidar = LidarSweep(f"lidar{i:027x}", ts, Path(f"/nonexistent/{i}.pcd.bin"), True, tok, EGO_FROM_LIDAR, pose)
        out.append(Keyframe(tok, scene, "s" * 32, i, ts, f"{i - 1:032x}" if i else "",
                            f"{i + 1:032x}" if i + 1 < n else "", lidar))
    return out


def arc_path(n: int, speed: float, radius: float | None, dt: float = 0.5, x0=(100.0, 200.0), yaw0: float = 0.3):
    """Poses of an ego driving at ``speed`` on a circle of ``radius`` (left turn for > 0, right for
    < 0, straight for None), starting at ``x0`` heading ``yaw0``."""
    s = speed * dt * np.arange(n)
    if radius is None:
        local = np.stack([s, np.zeros(n)], axis=1)
        yaw = np.full(n, yaw0)
    else:
        phi = s / radius
        local = np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], axis=1)
        yaw = yaw0 + phi
    c, sn = np.cos(yaw0), np.sin(yaw0)
    xy = np.asarray(x0) + local @ np.array([[c, sn], [-sn, c]])
    return xy, yaw


def write_map_expansion(dataroot: Path, location: str, dividers: list, crossings: list, segments: list) -> Path:
    """A map expansion with road dividers (polylines), ped crossings and road segments (polygons,
    exterior only), in global coordinates. Returns the JSON path."""
    nodes, lines, polygons = [], [], []

    def node(p) -> str:
        tok = f"node-{len(nodes)}"
        nodes.append({"token": tok, "x": float(p[0]), "y": float(p[1])})
        return tok

    def line(pts) -> str:
        tok = f"line-{len(lines)}"
        lines.append({"token": tok, "node_tokens": [node(p) for p in pts]})
        return tok

    def polygon(pts) -> str:
        tok = f"polygon-{len(polygons)}"
        polygons.append({"token": tok, "exterior_node_tokens": [node(p) for p in pts], "holes": []})
        return tok

    segs = [{"token": f"seg-{i}", "polygon_token": polygon(p), "is_intersection": False,
             "drivable_area_token": ""} for i, p in enumerate(segments)]
    doc = {
        "version": "1.3", "canvas_edge": [3000.0, 3000.0],
        "road_segment": segs,
        "road_divider": [{"token": f"rd-{i}", "line_token": line(p), "road_segment_token": ""}
                         for i, p in enumerate(dividers)],
        "lane_divider": [],
        "ped_crossing": [{"token": f"pc-{i}", "polygon_token": polygon(p), "road_segment_token": ""}
                         for i, p in enumerate(crossings)],
        "drivable_area": [], "road_block": [], "lane": [], "walkway": [], "stop_line": [], "carpark_area": [],
        "traffic_light": [], "arcline_path_3": {}, "connectivity": {}, "lane_connector": [],
    }
    doc.update({"node": nodes, "line": lines, "polygon": polygons})
    path = Path(dataroot) / "maps" / "expansion" / f"{location}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path
