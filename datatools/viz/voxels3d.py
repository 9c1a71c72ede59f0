"""An oblique, shaded 3D picture of occupied voxels: a CPU software renderer with no display.

How it works: an orthographic camera looks at the grid from ``azimuth`` / ``elevation``. Of every
occupied voxel only the faces that point towards the camera *and* touch an empty neighbour can be
seen (at most 3 of 6 directions face an orthographic camera, and faces between two occupied voxels
are hidden); typically a few tens of thousands remain. They are drawn back to front (the painter's
algorithm, which is exact for equal axis-aligned cubes ordered by centre depth under an orthographic
view) with ``cv2.fillConvexPoly``, each face tinted by Lambert shading of its normal, at twice the
output resolution and then area-downsampled for anti-aliasing. About a second for 100k faces on one
core.

Why not a library: open3d's offscreen renderer needs EGL or a display; matplotlib's ``voxels`` builds
one Poly3DCollection patch per face and takes minutes for a 200 x 200 x 16 grid; mayavi needs VTK
and a GUI. This needs only numpy and OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from datatools.classes import OCC_EMPTY
from datatools.grid import GridSpec
from datatools.viz.legend import put_text, titled
from datatools.viz.palette import BACKGROUND, EGO_COLOR, occupancy_lut

__all__ = ["OrthoCamera", "ScreenFit", "fit_grid", "crop_xy", "visible_faces", "face_shade", "render_voxels_3d"]

# Unit-cube face corners (in voxel units from the voxel's min corner) for the 6 axis directions,
# each listed counter-clockwise when seen from outside.
_FACE_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
_FACE_CORNERS = np.array([
    [[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]],
    [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0]],
    [[0, 1, 0], [0, 1, 1], [1, 1, 1], [1, 1, 0]],
    [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]],
    [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    [[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]],
], dtype=np.float64)


class OrthoCamera:
    """An orthographic camera looking at the origin from ``azimuth`` / ``elevation``.

    Args:
        azimuth_deg: direction *towards the camera* in the xy-plane, degrees counter-clockwise from
            +x (ego frame): -150 looks from behind the ego and slightly to its right.
        elevation_deg: angle of the camera above the xy-plane, degrees.
    """

    def __init__(self, azimuth_deg: float = -150.0, elevation_deg: float = 40.0) -> None:
        az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
        self.to_camera = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        forward = -self.to_camera
        right = np.cross(forward, [0.0, 0.0, 1.0])
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, forward)
        self.forward = forward

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(..., 3)`` metres -> screen ``(..., 2)`` (x right, y down, metres) and depth ``(...)``
        (larger = farther from the camera)."""
        p = np.asarray(points, np.float64)
        screen = np.stack([p @ self.right, -(p @ self.up)], axis=-1)
        return screen, p @ self.forward


@dataclass(frozen=True)
class ScreenFit:
    """Screen metres -> output pixels: ``pixel = screen * scale + offset`` (output resolution)."""

    camera: OrthoCamera
    scale: float
    offset: np.ndarray

    def to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Ego-frame points ``(N, 3)`` metres -> ``(N, 2)`` float pixel ``(u, v)`` of the output picture
        (before any title strip)."""
        xy, _ = self.camera.project(np.asarray(points, np.float64).reshape(-1, 3))
        return xy * self.scale + self.offset


def fit_grid(grid: GridSpec, camera: OrthoCamera, width: int, height: int, fill: float = 0.94) -> ScreenFit:
    """The framing that fits the whole grid's box (not just what is occupied, so the same grid always
    gets the same framing) into ``width`` x ``height`` pixels, centred."""
    lo, hi = np.asarray(grid.range_min), np.asarray(grid.range_max)
    box = lo + np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) * (hi - lo)
    box_xy, _ = camera.project(box)
    span = box_xy.max(axis=0) - box_xy.min(axis=0)
    scale = fill * min(width / span[0], height / span[1])
    offset = np.array([width, height]) / 2 - scale * (box_xy.max(axis=0) + box_xy.min(axis=0)) / 2
    return ScreenFit(camera, float(scale), offset)


def face_shade(direction: np.ndarray, light: tuple[float, float, float], ambient: float) -> float:
    """Lambert factor of a face with outward normal ``direction``: ``ambient + (1 - ambient) max(0, n.l)``."""
    ldir = np.asarray(light, np.float64) / np.linalg.norm(light)
    return float(ambient + (1 - ambient) * max(0.0, float(np.asarray(direction, np.float64) @ ldir)))


def crop_xy(semantics: np.ndarray, grid: GridSpec, extent: float) -> tuple[np.ndarray, GridSpec]:
    """The part of a grid within ``extent`` metres of the origin in x and y (whole voxels), as a new grid.

    Returns:
        The cropped ``(X', Y', Z)`` array (a view) and its :class:`GridSpec`.
    """
    lo, vs = np.asarray(grid.range_min), np.asarray(grid.voxel_size)
    start = np.clip(np.floor((-extent - lo[:2]) / vs[:2]).astype(int), 0, np.asarray(grid.shape[:2]))
    stop = np.clip(np.ceil((extent - lo[:2]) / vs[:2]).astype(int), 0, np.asarray(grid.shape[:2]))
    if np.any(stop <= start):
        raise ValueError(f"extent {extent} m leaves nothing of the grid {grid.point_cloud_range}")
    new_lo = (lo[0] + start[0] * vs[0], lo[1] + start[1] * vs[1], lo[2])
    new_hi = (lo[0] + stop[0] * vs[0], lo[1] + stop[1] * vs[1], grid.range_max[2])
    return semantics[start[0]:stop[0], start[1]:stop[1]], GridSpec(new_lo, new_hi, grid.voxel_size)


def visible_faces(occupied: np.ndarray, camera: OrthoCamera) -> list[tuple[int, np.ndarray]]:
    """The faces that can be seen: facing ``camera`` and next to an empty voxel (or the grid edge).

    Args:
        occupied: ``(X, Y, Z)`` bool.
    Returns:
        ``[(direction index into the 6 axis directions, (K, 3) int64 voxel indices), ...]``.
    """
    out = []
    padded = np.pad(occupied, 1, constant_values=False)
    sx, sy, sz = occupied.shape
    for d, n in enumerate(_FACE_DIRS):
        if n @ camera.to_camera <= 1e-9:
            continue
        neighbour = padded[1 + n[0]:1 + n[0] + sx, 1 + n[1]:1 + n[1] + sy, 1 + n[2]:1 + n[2] + sz]
        idx = np.argwhere(occupied & ~neighbour)
        if len(idx):
            out.append((d, idx))
    return out


def render_voxels_3d(semantics: np.ndarray, grid: GridSpec, width: int = 1100, height: int = 700,
                     camera: Optional[OrthoCamera] = None, hide: tuple[int, ...] = (),
                     light: tuple[float, float, float] = (-0.35, 0.45, 0.82), ambient: float = 0.45,
                     supersample: int = 2, edges: bool = True, extent: Optional[float] = None,
                     title: str = "") -> np.ndarray:
    """An oblique shaded render of the occupied voxels.

    Args:
        semantics: ``(X, Y, Z)`` uint8 occupancy ids; every value but 17 (empty) and ``hide`` is drawn
            in its class colour (255 = occupied-unknown in grey).
        grid: the grid (voxel size and range, metres, ego frame).
        width, height: output size in pixels (a title strip is added above when ``title``).
        camera: view direction; default from behind-right and above.
        hide: values not to draw (e.g. ``(11,)`` to lift the road off the picture).
        light: direction towards the light, ego frame; ``ambient``: the light every face gets.
        edges: draw a thin darker outline on each face (only where a voxel is at least 6 px wide).
        extent: only the voxels within ``extent`` metres of the ego in x and y, framed to fill the
            picture (None: the whole grid).
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    if extent is not None:
        semantics, grid = crop_xy(semantics, grid, extent)
    camera = camera or OrthoCamera()
    ss = max(1, int(supersample))
    img = np.empty((height * ss, width * ss, 3), np.uint8)
    img[:] = BACKGROUND
    occupied = semantics != OCC_EMPTY
    for v in hide:
        occupied &= semantics != v
    vs = np.asarray(grid.voxel_size)
    lo = np.asarray(grid.range_min)
    fit = fit_grid(grid, camera, width * ss, height * ss)
    scale, offset = fit.scale, fit.offset

    faces = visible_faces(occupied, camera)
    lut = occupancy_lut().astype(np.float64)
    polys, depths, colors = [], [], []
    for d, idx in faces:
        corners = lo + (idx[:, None, :] + _FACE_CORNERS[d][None]) * vs   # (K, 4, 3) metres
        xy, _ = camera.project(corners)
        _, depth = camera.project(lo + (idx + 0.5) * vs)
        shade = face_shade(_FACE_DIRS[d], light, ambient)
        polys.append(np.round((xy * scale + offset) * 16).astype(np.int32))
        depths.append(depth)
        colors.append(np.clip(lut[semantics[idx[:, 0], idx[:, 1], idx[:, 2]]] * shade, 0, 255))
    if polys:
        poly = np.concatenate(polys)
        order = np.argsort(-np.concatenate(depths), kind="stable")
        poly = poly[order]
        color = np.concatenate(colors)[order].astype(np.uint8)
        voxel_px = scale * float(vs.min()) / ss
        edge = (color * 0.6).astype(np.uint8).tolist() if edges and voxel_px >= 6 else None
        fill = color.tolist()
        for k in range(len(poly)):
            cv2.fillConvexPoly(img, poly[k], fill[k], cv2.LINE_8, shift=4)
            if edge is not None:
                cv2.polylines(img, [poly[k]], True, edge[k], 1, cv2.LINE_8, shift=4)
    _draw_ego_and_axes(img, camera, scale, offset, grid, ss)
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA) if ss > 1 else img
    n_vox = int(occupied.sum())
    put_text(img, f"{n_vox} occupied voxels ({vs[0]:g} m), azimuth/elevation view, orthographic", (8, height - 10),
             scale=0.42)
    return titled(img, title) if title else img


def _draw_ego_and_axes(img: np.ndarray, camera: OrthoCamera, scale: float, offset: np.ndarray,
                       grid: GridSpec, ss: int) -> None:
    """Ego footprint as a wireframe box at the origin, and an x/y/z triad of known lengths."""
    def px(p: np.ndarray) -> np.ndarray:
        xy, _ = camera.project(p)
        return np.round(xy * scale + offset).astype(np.int32)

    # nuScenes ego: 4.084 x 1.85 m, about 1.6 m high, centre ~1.4 m ahead of the ego origin (rear axle).
    cx, hl, hw, h = 1.44, 2.042, 0.925, 1.6
    base = np.array([[cx + hl, hw, 0], [cx + hl, -hw, 0], [cx - hl, -hw, 0], [cx - hl, hw, 0]])
    top = base + [0, 0, h]
    for a, b in [(0, 1), (1, 2), (2, 3), (3, 0)]:
        for ring in (base, top):
            cv2.line(img, tuple(px(ring[a])), tuple(px(ring[b])), EGO_COLOR, ss, cv2.LINE_AA)
        cv2.line(img, tuple(px(base[a])), tuple(px(top[a])), EGO_COLOR, ss, cv2.LINE_AA)
    # The axis triad sits in the bottom-left corner of the picture, drawn to the same scale as the scene.
    h = img.shape[0]
    zero, _ = camera.project(np.zeros(3))
    tips = [(camera.project(np.eye(3)[a] * (10.0 if a < 2 else 5.0))[0] - zero) * scale for a in range(3)]
    reach = np.min(np.minimum(np.stack(tips), 0.0), axis=0)   # how far left / up the arrows go
    base_px = np.array([max(70 * ss, 24 * ss - reach[0]), h - 60 * ss], np.float64)
    for axis, (name, color) in enumerate([("x", (255, 80, 80)), ("y", (80, 255, 80)), ("z", (90, 140, 255))]):
        unit = np.zeros(3)
        unit[axis] = 10.0 if axis < 2 else 5.0
        tip, _ = camera.project(unit)
        end = base_px + (tip - zero) * scale
        cv2.arrowedLine(img, tuple(np.round(base_px).astype(int)), tuple(np.round(end).astype(int)), color, 2 * ss,
                        cv2.LINE_AA, tipLength=0.15)
        put_text(img, name, (int(end[0]) + 4 * ss, int(end[1]) - 4 * ss), color, scale=0.5 * ss, thickness=ss)
    put_text(img, "x, y: 10 m, z: 5 m", (int(base_px[0]) - 50 * ss, int(base_px[1]) + 24 * ss), scale=0.42 * ss,
             thickness=ss)
