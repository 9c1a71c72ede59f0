"""Bird's-eye-view layers: occupancy (top-most occupied voxel per column), boxes with headings, map
polylines, ego and agent trajectories, the driving command, LiDAR points; and the composed picture.

Every drawing function works in place on a picture made by :meth:`BevView.canvas` and uses the
view's metres -> pixels map, so a metric point lands on the same pixel in every layer.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from datatools.boxes import Boxes3D
from datatools.classes import MAP_CLASSES, OCC_EMPTY
from datatools.grid import GridSpec
from datatools.viz.bev_view import BevView
from datatools.viz.legend import colorbar_panel, legend_panel, put_text, titled, vstack
from datatools.viz.palette import (
    BACKGROUND,
    COMMAND_NAMES,
    EGO_COLOR,
    EMPTY_COLOR,
    FUTURE_COLOR,
    HISTORY_COLOR,
    MAP_COLORS,
    class_name,
    map_legend_entries,
    occupancy_legend_entries,
    occupancy_lut,
)
from datatools.viz.sample import EgoMotion, MapLayer, VizSample

__all__ = [
    "EGO_LENGTH", "EGO_WIDTH", "top_view", "grid_plot", "occupancy_plot", "draw_boxes", "draw_map",
    "draw_ego", "draw_points", "POINT_Z_RANGE", "height_colors", "value_counts", "render_bev", "render_points_bev",
]

EGO_LENGTH = 4.084
EGO_WIDTH = 1.85
"""The nuScenes ego car (Renault Zoe) footprint, metres; drawn centred 0.5 m ahead of the LiDAR
origin, as the planning collision check places it."""

_LINE = cv2.LINE_AA


def top_view(semantics: np.ndarray, empty: int = OCC_EMPTY) -> tuple[np.ndarray, np.ndarray]:
    """The top-most occupied voxel of every column.

    Args:
        semantics: ``(X, Y, Z)`` uint8 occupancy ids; every value but ``empty`` counts as occupied
            (0 noise and 255 unknown included).
    Returns:
        ``values`` ``(X, Y)`` uint8 (``empty`` where the column is empty) and ``z_index`` ``(X, Y)``
        int64 (-1 where empty).
    """
    occ = semantics != empty
    z = semantics.shape[2]
    top = z - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    has = occ.any(axis=2)
    values = np.take_along_axis(semantics, top[..., None], axis=2)[..., 0]
    values = np.where(has, values, empty).astype(np.uint8)
    return values, np.where(has, top, -1).astype(np.int64)


def grid_plot(view: BevView, grid: GridSpec, cells: np.ndarray, fill: np.ndarray | tuple = EMPTY_COLOR
              ) -> np.ndarray:
    """Sample a per-column array of ``grid`` at every pixel centre of the view's plot area.

    Args:
        view: the BEV view; grid: the grid ``cells`` is indexed by.
        cells: ``(X, Y, ...)`` any dtype, indexed ``[ix, iy]`` like the grid.
        fill: value for pixels outside the grid.
    Returns:
        ``(H, W, ...)`` plot-area raster, same dtype as ``cells``.
    """
    x, y = view.pixel_centres()
    ix = np.floor((x - grid.range_min[0]) / grid.voxel_size[0]).astype(np.int64)
    iy = np.floor((y - grid.range_min[1]) / grid.voxel_size[1]).astype(np.int64)
    okx = (ix >= 0) & (ix < grid.shape[0])
    oky = (iy >= 0) & (iy < grid.shape[1])
    out = cells[np.clip(ix, 0, grid.shape[0] - 1)[:, None], np.clip(iy, 0, grid.shape[1] - 1)[None, :]]
    inside = okx[:, None] & oky[None, :]
    if not inside.all():
        out = out.copy()
        out[~inside] = fill
    return out


def occupancy_plot(view: BevView, grid: GridSpec, semantics: np.ndarray, shade_height: bool = False
                   ) -> np.ndarray:
    """The occupancy seen from above, in class colours.

    Args:
        semantics: ``(X, Y, Z)`` uint8 occupancy ids.
        shade_height: darken lower voxels (up to 45 % at the grid's floor) to show relief; off by
            default so each pixel is exactly its class colour.
    Returns:
        ``(H, W, 3)`` uint8 RGB plot-area raster for :meth:`BevView.paste_plot`.
    """
    values, z = top_view(semantics)
    rgb = occupancy_lut()[values]
    if shade_height:
        factor = np.where(z >= 0, 0.55 + 0.45 * (z + 1) / semantics.shape[2], 1.0)
        rgb = (rgb * factor[..., None]).astype(np.uint8)
    return grid_plot(view, grid, rgb, np.asarray(EMPTY_COLOR, np.uint8))


def _px(view: BevView, xy: np.ndarray) -> np.ndarray:
    # OpenCV's fixed-point drawing: 4 fractional bits keep sub-pixel positions for anti-aliased lines.
    return np.round(view.to_pixel(xy) * 16).astype(np.int32)


def _polyline(img: np.ndarray, pts: np.ndarray, color, thickness: int, closed: bool = False,
              halo: bool = True) -> None:
    if halo:
        cv2.polylines(img, [pts], closed, (0, 0, 0), thickness + 2, _LINE, shift=4)
    cv2.polylines(img, [pts], closed, tuple(int(c) for c in color), thickness, _LINE, shift=4)


def draw_boxes(img: np.ndarray, view: BevView, boxes: Boxes3D, colors: Optional[np.ndarray] = None,
               thickness: int = 2, fill_alpha: float = 0.0, futures: Optional[np.ndarray] = None,
               futures_valid: Optional[np.ndarray] = None, velocity_seconds: float = 1.0) -> None:
    """Box footprints with a heading tick from the centre to the front edge, in place.

    Args:
        boxes: ego-frame boxes; their ``label`` (occupancy id) picks the colour unless ``colors``.
        colors: ``(N, 3)`` RGB per box, optional.
        fill_alpha: 0..1 opacity of a fill in the box colour.
        futures: ``(N, T, 2)`` future xy of each box (drawn as a thin line of dots), optional.
        velocity_seconds: draw each finite velocity as an arrow of ``velocity * seconds`` metres.
    """
    if len(boxes) == 0:
        return
    lut = occupancy_lut()
    cols = lut[np.clip(boxes.label, 0, 255)] if colors is None else np.asarray(colors, np.uint8)
    corners = boxes.corners()[:, :4, :2]  # bottom face: front-left, front-right, rear-right, rear-left
    if fill_alpha > 0:
        layer = img.copy()
        for b in range(len(boxes)):
            cv2.fillPoly(layer, [_px(view, corners[b])], tuple(int(c) for c in cols[b]), _LINE, shift=4)
        cv2.addWeighted(layer, fill_alpha, img, 1 - fill_alpha, 0, dst=img)
    for b in range(len(boxes)):
        c = cols[b]
        _polyline(img, _px(view, corners[b]), c, thickness, closed=True)
        front = corners[b, :2].mean(axis=0)
        _polyline(img, _px(view, np.stack([boxes.center[b, :2], front])), EGO_COLOR, 1)
        vel = boxes.velocity[b]
        if np.all(np.isfinite(vel)) and np.hypot(*vel) * velocity_seconds > 0.5:
            a, e = view.to_pixel(np.stack([boxes.center[b, :2], boxes.center[b, :2] + vel * velocity_seconds]))
            cv2.arrowedLine(img, tuple(np.round(a).astype(int)), tuple(np.round(e).astype(int)),
                            (200, 200, 200), 1, _LINE, tipLength=0.25)
        if futures is not None:
            valid = np.ones(futures.shape[1], bool) if futures_valid is None else np.asarray(futures_valid[b], bool)
            path = np.concatenate([boxes.center[b:b + 1, :2], futures[b][valid]])
            if len(path) > 1:
                _polyline(img, _px(view, path), c, 1, halo=False)
                for p in view.to_pixel(path[1:]):
                    cv2.circle(img, tuple(np.round(p).astype(int)), 2, tuple(int(x) for x in c), -1, _LINE)


def draw_map(img: np.ndarray, view: BevView, layer: MapLayer, thickness: int = 2) -> None:
    """Map polylines in their class colours (:data:`MAP_COLORS`), in place."""
    for line, label in zip(layer.polylines, layer.labels):
        name = MAP_CLASSES[int(label)] if 0 <= int(label) < len(MAP_CLASSES) else None
        color = MAP_COLORS.get(name, (200, 200, 200))
        _polyline(img, _px(view, np.asarray(line)[:, :2]), color, thickness, halo=False)


def draw_ego(img: np.ndarray, view: BevView, ego: Optional[EgoMotion], origin: Optional[np.ndarray] = None) -> None:
    """The ego footprint, its past (dots) and future (line with waypoints; hollow = invalid) and
    its command, in place.

    Args:
        ego: the ego motion, or None to draw only the footprint.
        origin: ``(2,)`` ego-frame xy of the LiDAR now, where the waypoints start (default ``(0, 0)``).
    """
    o = np.zeros(2) if origin is None else np.asarray(origin, np.float64).reshape(2)
    centre = o + np.array([0.5, 0.0])
    hl, hw = EGO_LENGTH / 2, EGO_WIDTH / 2
    foot = centre + np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    cv2.fillPoly(img, [_px(view, foot)], (70, 70, 80), _LINE, shift=4)
    _polyline(img, _px(view, foot), EGO_COLOR, 1, closed=True)
    _polyline(img, _px(view, np.stack([centre, foot[:2].mean(axis=0)])), EGO_COLOR, 1)
    if ego is None:
        return
    hist = np.asarray(ego.history)[np.asarray(ego.history_valid, bool), :2]
    if len(hist):
        _polyline(img, _px(view, np.concatenate([hist, o[None]])), HISTORY_COLOR, 1)
        for p in view.to_pixel(hist):
            cv2.circle(img, tuple(np.round(p).astype(int)), 3, HISTORY_COLOR, -1, _LINE)
    fut = np.asarray(ego.future)[:, :2]
    valid = np.asarray(ego.future_valid, bool)
    if valid.any():
        _polyline(img, _px(view, np.concatenate([o[None], fut[valid]])), FUTURE_COLOR, 2)
    for p, ok in zip(view.to_pixel(fut), valid):
        cv2.circle(img, tuple(np.round(p).astype(int)), 4, FUTURE_COLOR, -1 if ok else 1, _LINE)
    if 0 <= ego.command < len(COMMAND_NAMES):
        text = f"command: {COMMAND_NAMES[ego.command]}"
    else:
        text = "command: unknown"
    if not valid.any():
        text += " (no valid future waypoint)"
    u0, v0 = view.plot_origin
    put_text(img, text, (u0 + 8, v0 + 20), FUTURE_COLOR, scale=0.5)


POINT_Z_RANGE = (-1.5, 3.5)
"""Heights (ego frame, metres; the origin is on the ground) spanned by the points' colour map."""


def height_colors() -> np.ndarray:
    """``(256, 3)`` uint8 RGB: the turbo colour map the points are drawn with, low to high."""
    return cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0, ::-1].copy()


def draw_points(img: np.ndarray, view: BevView, points: np.ndarray, z_range: tuple[float, float] = POINT_Z_RANGE,
                dot: int = 2) -> None:
    """LiDAR points as ``dot`` x ``dot`` pixel squares coloured by height (turbo colour map over
    ``z_range`` metres; the ego frame's origin is on the ground), in place.

    Args:
        points: ``(N, 3+)`` ego-frame metres.
    """
    uv = np.floor(view.to_pixel(points[:, :2])).astype(np.int64)
    u0, v0 = view.plot_origin
    pw, ph = view.plot_size
    ok = (uv[:, 0] >= u0) & (uv[:, 0] < u0 + pw) & (uv[:, 1] >= v0) & (uv[:, 1] < v0 + ph)
    z = np.clip((points[ok, 2] - z_range[0]) / (z_range[1] - z_range[0]), 0, 1)
    order = np.argsort(z)  # higher points drawn last, so walls and objects read over the ground
    colors = height_colors()[(z[order] * 255).astype(np.uint8)]
    sel = uv[ok][order]
    for du in range(dot):
        for dv in range(dot):
            img[np.minimum(sel[:, 1] + dv, v0 + ph - 1), np.minimum(sel[:, 0] + du, u0 + pw - 1)] = colors


def value_counts(semantics: np.ndarray) -> dict[int, int]:
    """Voxel count of every value present in a semantics grid: ``{value: count}``."""
    counts = np.bincount(np.asarray(semantics, np.uint8).ravel(), minlength=256)
    return {int(v): int(c) for v, c in enumerate(counts) if c}


def _line_legend(sample: VizSample) -> list[tuple[str, tuple[int, int, int]]]:
    rows = []
    if sample.map is not None:
        rows += map_legend_entries()
    if sample.ego is not None:
        rows += [("ego past", HISTORY_COLOR), ("ego future (hollow: invalid)", FUTURE_COLOR)]
    if sample.boxes is not None:
        rows += [("box: class colour, white = heading", EGO_COLOR)]
    return rows


def render_bev(sample: VizSample, view: Optional[BevView] = None, legend: bool = True,
               shade_height: bool = False, points: bool = False) -> np.ndarray:
    """The composed bird's-eye view of one sample.

    Occupancy (top-most occupied voxel per column, class colours), then map polylines, boxes with
    headings and futures, LiDAR points (when asked or when there is no occupancy), the ego with its
    past, future and command; ticks in metres, scale bar, and a legend of the class table with voxel
    counts.

    Args:
        sample: the layers; any may be missing.
        view: defaults to the sample's grid at 4 pixels per voxel.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    view = view or BevView.for_grid(sample.grid)
    img = view.canvas()
    if sample.semantics is not None:
        view.paste_plot(img, occupancy_plot(view, sample.grid, sample.semantics, shade_height))
    drew_points = sample.points is not None and (points or sample.semantics is None)
    if drew_points:
        draw_points(img, view, sample.points)
    if sample.map is not None:
        draw_map(img, view, sample.map)
    if sample.boxes is not None:
        draw_boxes(img, view, sample.boxes, futures=sample.box_futures, futures_valid=sample.box_futures_valid,
                   fill_alpha=0.0 if sample.semantics is not None else 0.35)
    draw_ego(img, view, sample.ego, sample.lidar_origin)
    view.clear_margins(img)   # layers may run past the plot's edge (a polyline leaving the grid)
    view.draw_axes(img)
    what = "occupancy (top-most voxel per column)" if sample.semantics is not None else "LiDAR points (colour = height)"
    img = titled(img, f"BEV {what} - {sample.scene} {sample.token}", scale=0.5)
    if not legend:
        return img
    parts = []
    if sample.semantics is not None:
        parts.append(legend_panel(occupancy_legend_entries(value_counts(sample.semantics)),
                                  title="class  voxels"))
    elif sample.boxes is not None and len(sample.boxes):
        labels, counts = np.unique(sample.boxes.label, return_counts=True)
        lut = occupancy_lut()
        parts.append(legend_panel([(f"{lab:>3} {class_name(int(lab))}  {n}", tuple(int(c) for c in lut[lab]))
                                   for lab, n in zip(labels, counts)], title="box class  boxes"))
    lines = _line_legend(sample)
    if lines:
        parts.append(legend_panel(lines, title="lines", marker="line"))
    if drew_points:
        parts.append(colorbar_panel(height_colors(), POINT_Z_RANGE, "point height z"))
    if not parts:
        return img
    return np.concatenate([img, _fit_height(vstack(parts), img.shape[0])], axis=1)


def render_points_bev(points: np.ndarray, boxes: Optional[Boxes3D] = None, view: Optional[BevView] = None,
                      title: str = "") -> np.ndarray:
    """LiDAR points from above (colour = height) with optional boxes; ego frame. ``(H, W, 3)`` RGB."""
    view = view or BevView()
    img = view.canvas()
    draw_points(img, view, points)
    if boxes is not None:
        draw_boxes(img, view, boxes, fill_alpha=0.35)
    draw_ego(img, view, None)
    view.clear_margins(img)
    view.draw_axes(img)
    img = titled(img, title) if title else img
    return np.concatenate([img, _fit_height(colorbar_panel(height_colors(), POINT_Z_RANGE, "point height z"),
                                            img.shape[0])], axis=1)


def _fit_height(panel: np.ndarray, height: int) -> np.ndarray:
    if panel.shape[0] >= height:
        return panel[:height]
    out = np.empty((height, panel.shape[1], 3), np.uint8)
    out[:] = BACKGROUND
    out[:panel.shape[0]] = panel
    return out
