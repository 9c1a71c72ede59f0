"""The six camera images with boxes, occupancy or LiDAR points projected into them.

A misaligned overlay shows at once a wrong calibration, a wrong frame (LiDAR versus ego, keyframe ego
versus camera ego) or swapped box sizes. Projection is the pinhole model::

    p_cam = cam_from_ego @ p_ego          (camera frame: x right, y down, z forward, metres)
    (u, v) = (K @ p_cam)[:2] / z          (pixels; the centre of pixel (i, j) is (i + 0.5, j + 0.5)
                                           in OpenCV's drawing, (i, j) in nuScenes' convention, as here)

Points with ``z`` under :data:`NEAR` are behind or too close to the camera and are not drawn; box
edges that cross that plane are clipped to it, so a box beside the car still shows its visible part.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Optional

import cv2
import numpy as np

from datatools.boxes import Boxes3D
from datatools.classes import OCC_EMPTY
from datatools.geometry import project_pinhole, transform_points
from datatools.grid import GridSpec
from datatools.records import CAMERA_CHANNELS
from datatools.viz.legend import grid as grid_layout
from datatools.viz.legend import put_text, titled
from datatools.viz.palette import EGO_COLOR, occupancy_lut
from datatools.viz.sample import CameraView

__all__ = [
    "NEAR", "MOSAIC_ORDER", "BOX_EDGES", "project_points", "scale_camera", "surface_voxels",
    "draw_boxes_on_image", "draw_points_on_image", "draw_occupancy_on_image", "render_camera_mosaic",
]

NEAR = 0.1
"""Nearest depth drawn, metres in front of the camera."""

MOSAIC_ORDER: tuple[str, ...] = (
    "CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT",
)
"""Layout of the 2 x 3 mosaic: front row left to right, back row below."""

BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7),
)
"""The 12 edges of a box by corner index (:func:`datatools.boxes.box_corners` order); the front face
is corners 0, 1, 5, 4."""


def project_points(points: np.ndarray, camera: CameraView) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points into a camera image.

    Args:
        points: ``(N, 3+)`` metres, keyframe ego frame.
        camera: intrinsics and ``cam_from_ego``.
    Returns:
        ``uv`` ``(N, 2)`` float64 pixels (NaN where ``depth < NEAR``) and ``depth`` ``(N,)`` float64,
        metres along the camera's optical axis.
    """
    uv, depth = project_pinhole(transform_points(camera.cam_from_ego, np.asarray(points)[:, :3]), camera.intrinsic)
    uv[depth < NEAR] = np.nan
    return uv, depth


def scale_camera(camera: CameraView, scale: float) -> CameraView:
    """The same camera with its image resized by ``scale`` (area averaging) and intrinsics to match.

    The principal point follows OpenCV's resize, which maps pixel centres: ``c' = s (c + 0.5) - 0.5``.
    """
    if scale == 1.0:
        return camera
    h, w = camera.image.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    image = cv2.resize(camera.image, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    sx, sy = size[0] / w, size[1] / h
    k = camera.intrinsic.astype(np.float64).copy()
    k[0, 0] *= sx
    k[0, 1] *= sx
    k[1, 1] *= sy
    k[0, 2] = sx * (k[0, 2] + 0.5) - 0.5
    k[1, 2] = sy * (k[1, 2] + 0.5) - 0.5
    return CameraView(camera.channel, image, k, camera.cam_from_ego)


def surface_voxels(semantics: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Centres and values of occupied voxels that touch an empty voxel (the rest cannot be seen).

    Returns:
        ``(M, 3)`` float64 ego-frame centres, metres, and ``(M,)`` uint8 values.
    """
    occ = semantics != OCC_EMPTY
    padded = np.pad(occ, 1, constant_values=False)
    inner = np.ones_like(occ)
    sx, sy, sz = occ.shape
    for axis in range(3):
        for step in (-1, 1):
            sl = [slice(1, 1 + sx), slice(1, 1 + sy), slice(1, 1 + sz)]
            sl[axis] = slice(1 + step, 1 + step + occ.shape[axis])
            inner &= padded[tuple(sl)]
    idx = np.argwhere(occ & ~inner)
    return grid.index_to_center(idx), semantics[idx[:, 0], idx[:, 1], idx[:, 2]]


def _clip_segment(a: np.ndarray, b: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Clip a camera-frame segment to ``z >= NEAR``; None when it lies wholly behind."""
    if a[2] < NEAR and b[2] < NEAR:
        return None
    if a[2] < NEAR or b[2] < NEAR:
        t = (NEAR - a[2]) / (b[2] - a[2])
        c = a + t * (b - a)
        return (c, b) if a[2] < NEAR else (a, c)
    return a, b


def draw_boxes_on_image(img: np.ndarray, camera: CameraView, boxes: Boxes3D,
                        colors: Optional[np.ndarray] = None, thickness: int = 2) -> int:
    """Draw box wireframes (front face crossed) projected into ``camera``'s image, in place.

    Args:
        img: ``(H, W, 3)`` RGB of the camera's resolution.
        boxes: keyframe ego-frame boxes; ``label`` (occupancy id) picks the colour unless ``colors``.
    Returns:
        The number of boxes with at least one corner in front of the camera and inside the image.
    """
    if len(boxes) == 0:
        return 0
    lut = occupancy_lut()
    cols = lut[np.clip(boxes.label, 0, 255)] if colors is None else np.asarray(colors, np.uint8)
    corners = boxes.corners()
    cam = corners @ camera.cam_from_ego[:3, :3].T + camera.cam_from_ego[:3, 3]   # (N, 8, 3)
    h, w = img.shape[:2]
    shown = 0
    dots: list = []
    for b in range(len(boxes)):
        uv, depth = project_points(corners[b], camera)
        inside = (depth >= NEAR) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if not inside.any():
            continue
        shown += 1
        color = tuple(int(c) for c in cols[b])
        for i, j in (*BOX_EDGES, (0, 5), (1, 4)):
            seg = _clip_segment(cam[b, i], cam[b, j])
            if seg is None:
                continue
            ends = np.stack(seg) @ camera.intrinsic.T
            ends = ends[:, :2] / ends[:, 2:3]
            if not np.all(np.abs(ends) < 1e6):
                continue
            p, q = (np.round(ends * 16).astype(np.int64)).tolist()
            cv2.line(img, tuple(p), tuple(q), color, thickness if (i, j) not in ((0, 5), (1, 4)) else 1,
                     cv2.LINE_AA, shift=4)
        dots.extend(uv[inside].tolist())
    # Corner dots last, so no other box's edge covers them: they mark exactly where the corners project.
    for u, v in dots:
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 2 * 16, EGO_COLOR, -1, cv2.LINE_AA, shift=4)
    return shown


def draw_points_on_image(img: np.ndarray, camera: CameraView, points: np.ndarray,
                         colors: Optional[np.ndarray] = None, radius: int = 2, max_depth: float = 60.0) -> int:
    """Draw ego-frame points as dots, far first, coloured by ``colors`` ``(N, 3)`` RGB or by depth.

    Returns:
        The number of points drawn.
    """
    uv, depth = project_points(points, camera)
    h, w = img.shape[:2]
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ok &= depth <= max_depth
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(-depth[idx], kind="stable")]
    if colors is None:
        levels = (np.clip(depth[idx] / max_depth, 0, 1) * 255).astype(np.uint8)
        cols = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0, ::-1].tolist()
    else:
        cols = np.asarray(colors, np.uint8)[idx].tolist()
    pix = np.round(uv[idx]).astype(np.int64).tolist()
    for (u, v), c in zip(pix, cols):
        cv2.circle(img, (u, v), radius, c, -1)
    return len(idx)


def draw_occupancy_on_image(img: np.ndarray, camera: CameraView, centres: np.ndarray, values: np.ndarray,
                            voxel_size: float, alpha: float = 0.6, max_depth: float = 60.0) -> int:
    """Overlay the visible surface voxels as dots of their projected size, far first, in class colours.

    Args:
        centres, values: from :func:`surface_voxels`.
        voxel_size: metres, sets the dot size (its projection at each voxel's depth).
        alpha: opacity of the overlay over the photo.
    Returns:
        The number of voxels drawn.
    """
    uv, depth = project_points(centres, camera)
    h, w = img.shape[:2]
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -8) & (uv[:, 0] < w + 8) & (uv[:, 1] >= -8) & (uv[:, 1] < h + 8)
    ok &= depth <= max_depth
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(-depth[idx], kind="stable")]
    focal = float(camera.intrinsic[0, 0])
    radius = np.clip(0.5 * focal * voxel_size / depth[idx], 1, 40).astype(np.int64).tolist()
    cols = occupancy_lut()[values[idx]].tolist()
    pix = np.round(uv[idx]).astype(np.int64).tolist()
    layer = img.copy()
    for (u, v), r, c in zip(pix, radius, cols):
        cv2.rectangle(layer, (u - r, v - r), (u + r, v + r), c, -1)
    cv2.addWeighted(layer, alpha, img, 1 - alpha, 0, dst=img)
    return len(idx)


def render_camera_mosaic(cameras: Sequence[CameraView], boxes: Optional[Boxes3D] = None,
                         semantics: Optional[np.ndarray] = None, grid: Optional[GridSpec] = None,
                         points: Optional[np.ndarray] = None, width: int = 533, title: str = "") -> np.ndarray:
    """The cameras in a 2 x 3 mosaic (:data:`MOSAIC_ORDER`) with the given layers projected.

    Args:
        cameras: any subset of the six cameras, full resolution (each is scaled to ``width``).
        boxes: ego-frame boxes, drawn as wireframes with white corner dots.
        semantics, grid: occupancy to overlay (surface voxels); both or neither.
        points: ``(N, 3+)`` ego-frame LiDAR points, drawn coloured by depth.
        width: width of each image in the mosaic, pixels.
    Returns:
        ``(H, W, 3)`` uint8 RGB; each image is labelled with its channel and what it shows.
    """
    by_name = {c.channel: c for c in cameras}
    order = [c for c in MOSAIC_ORDER if c in by_name] + [c for c in by_name if c not in MOSAIC_ORDER]
    surface = surface_voxels(semantics, grid) if semantics is not None and grid is not None else None
    tiles = []
    for name in order:
        cam = by_name[name]
        cam = scale_camera(cam, width / cam.image.shape[1])
        img = cam.image.copy()
        notes = []
        if surface is not None:
            n = draw_occupancy_on_image(img, cam, surface[0], surface[1], float(min(grid.voxel_size)))
            notes.append(f"{n} voxels")
        if points is not None:
            # Dots of 3 px on full-size tiles, 1 px on small ones, so the photo stays visible.
            n = draw_points_on_image(img, cam, points, radius=1 if width >= 500 else 0)
            notes.append(f"{n} points")
        if boxes is not None:
            n = draw_boxes_on_image(img, cam, boxes)
            notes.append(f"{n} boxes")
        put_text(img, name, (6, 18), scale=0.5)
        if notes:
            put_text(img, ", ".join(notes), (6, img.shape[0] - 8), scale=0.42)
        tiles.append(img)
    missing = [c for c in CAMERA_CHANNELS if c not in by_name]
    mosaic = grid_layout(tiles, 3, gap=4)
    if missing:
        title = f"{title}  (no image: {', '.join(missing)})".strip()
    return titled(mosaic, title) if title else mosaic
