"""Time and visibility: the future-occupancy sequence T ... T+F, the visibility masks, the flow field.

All panels are BEV pictures in the current ego frame (see :mod:`datatools.viz.bev_view`); future
occupancy is the label store's ``future_semantics``, already resampled into the current frame, so
static structure stays put from panel to panel and only moving things move.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from datatools.classes import OCC_EMPTY
from datatools.grid import GridSpec
from datatools.viz.bev import grid_plot, occupancy_plot, value_counts
from datatools.viz.bev_view import BevView
from datatools.viz.legend import grid as grid_layout
from datatools.viz.legend import hstack, legend_panel, put_text, titled
from datatools.viz.palette import BACKGROUND, EMPTY_COLOR, FOREGROUND, occupancy_legend_entries

__all__ = ["STATIC_COLOR", "render_future_sequence", "render_visibility", "render_flow", "flow_colors"]

STATIC_COLOR = (88, 88, 96)
"""Flow picture: occupied columns that do not move."""

_COMPACT = (34, 6, 8, 30)  # margins of the small panels


def _bev_panel(view: BevView, grid: GridSpec, semantics: np.ndarray, title: str) -> np.ndarray:
    img = view.canvas()
    view.paste_plot(img, occupancy_plot(view, grid, semantics))
    view.draw_axes(img, tick=25.0)
    return titled(img, title, scale=0.5)


def _blank_panel(view: BevView, title: str, note: str) -> np.ndarray:
    img = view.canvas()
    u0, v0 = view.plot_origin
    pw, ph = view.plot_size
    img[v0:v0 + ph, u0:u0 + pw] = (60, 60, 66)
    put_text(img, note, (u0 + pw // 2, v0 + ph // 2), scale=0.5, anchor="center")
    view.draw_axes(img, tick=25.0)
    return titled(img, title, scale=0.5)


def render_future_sequence(current: Optional[np.ndarray], future: np.ndarray, future_valid: Optional[np.ndarray],
                           grid: GridSpec, step_seconds: float = 0.5, pixels_per_voxel: int = 2,
                           columns: int = 4, title: str = "") -> np.ndarray:
    """Occupancy at T, T+1 ... T+F side by side (rows of ``columns``), with the class legend.

    Args:
        current: ``(X, Y, Z)`` uint8 occupancy at T, or None to start at T+1.
        future: ``(F, X, Y, Z)`` uint8 occupancy at T+1..T+F in the current ego frame.
        future_valid: ``(F,)`` bool; invalid steps (past the scene's end) show as a grey panel.
        step_seconds: time between steps (keyframes: 0.5 s).
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    view = BevView.for_grid(grid, pixels_per_voxel, margin=_COMPACT)
    valid = np.ones(len(future), bool) if future_valid is None else np.asarray(future_valid, bool)
    panels = []
    counts: dict[int, int] = {}
    if current is not None:
        panels.append(_bev_panel(view, grid, current, "T (now)"))
        counts = value_counts(current)
    for k, (sem, ok) in enumerate(zip(future, valid), start=1):
        name = f"T+{k}  (+{k * step_seconds:g} s)"
        panels.append(_bev_panel(view, grid, sem, name) if ok else _blank_panel(view, name, "no label"))
    legend = legend_panel(occupancy_legend_entries(counts if counts else None), title="class" +
                          ("  voxels at T" if counts else ""))
    body = grid_layout(panels, columns)
    out = hstack([body, legend])
    return titled(out, title or "future occupancy in the current ego frame (x forward up, y left left, metres; "
                  "top-most voxel per column)")


def _coverage_plot(view: BevView, grid: GridSpec, mask: np.ndarray, tint: tuple[int, int, int]) -> np.ndarray:
    """Fraction of each column's voxels inside ``mask`` as brightness of ``tint``."""
    frac = np.asarray(mask, bool).mean(axis=2)
    rgb = (np.asarray(tint, np.float64) * frac[..., None] + np.asarray(EMPTY_COLOR) * (1 - frac[..., None]))
    return grid_plot(view, grid, rgb.astype(np.uint8), np.asarray(EMPTY_COLOR, np.uint8))


def render_visibility(semantics: Optional[np.ndarray], mask_lidar: Optional[np.ndarray],
                      mask_camera: Optional[np.ndarray], grid: GridSpec, pixels_per_voxel: int = 2,
                      title: str = "") -> np.ndarray:
    """The visibility masks next to the occupancy they mask.

    Panels: occupancy; ``mask_lidar`` and ``mask_camera`` as the fraction of each column's voxels
    observed (black none .. bright all); the occupancy with the voxels outside ``mask_camera``
    removed (what an Occ3D-style camera-masked evaluation scores).

    Args:
        semantics, mask_lidar, mask_camera: ``(X, Y, Z)`` arrays, any may be None.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    view = BevView.for_grid(grid, pixels_per_voxel, margin=_COMPACT)
    panels = []
    if semantics is not None:
        panels.append(_bev_panel(view, grid, semantics, "occupancy"))
    for name, mask, tint in (("mask_lidar", mask_lidar, (255, 210, 120)), ("mask_camera", mask_camera, (120, 200, 255))):
        if mask is None:
            continue
        img = view.canvas()
        view.paste_plot(img, _coverage_plot(view, grid, mask, tint))
        view.draw_axes(img, tick=25.0)
        panels.append(titled(img, f"{name}: observed share of column ({100 * np.mean(mask):.1f} % of voxels)",
                             scale=0.42))
    if semantics is not None and mask_camera is not None:
        masked = np.where(np.asarray(mask_camera, bool), semantics, OCC_EMPTY).astype(np.uint8)
        panels.append(_bev_panel(view, grid, masked, "occupancy inside mask_camera"))
    if not panels:
        raise ValueError("render_visibility needs at least one of semantics, mask_lidar, mask_camera")
    return titled(grid_layout(panels, 4), title or "visibility masks, BEV (x forward up, y left left, metres)")


def flow_colors(flow_xy: np.ndarray, max_speed: float, min_brightness: float = 0.0) -> np.ndarray:
    """Colour-code 2D motion: hue = direction in the ego frame, brightness = speed (``max_speed`` = full).

    Args:
        flow_xy: ``(..., 2)`` metres per step, ego frame.
        min_brightness: brightness of the slowest non-zero motion (0..1), so that slow movers stay
            visible next to fast ones.
    Returns:
        ``(..., 3)`` uint8 RGB; zero motion is black.
    """
    f = np.asarray(flow_xy, np.float64)
    angle = np.degrees(np.arctan2(f[..., 1], f[..., 0])) % 360.0
    speed = np.hypot(f[..., 0], f[..., 1])
    mag = np.clip(speed / max(max_speed, 1e-6), 0, 1)
    mag = np.where(speed > 0, min_brightness + (1 - min_brightness) * mag, 0.0)
    hsv = np.stack([angle / 2, np.full_like(angle, 255), mag * 255], axis=-1).astype(np.uint8)
    shape = hsv.shape
    rgb = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB)
    return rgb.reshape(shape)


def render_flow(semantics: Optional[np.ndarray], flow: np.ndarray, grid: GridSpec, pixels_per_voxel: int = 4,
                step_seconds: float = 0.5, arrow_every: int = 3, title: str = "") -> np.ndarray:
    """The per-voxel flow field from above.

    Each column shows the motion of its fastest occupied voxel, colour-coded by :func:`flow_colors`
    (inset wheel), with white arrows every ``arrow_every`` voxels showing the motion in one second;
    static occupied columns are grey (:data:`STATIC_COLOR`).

    Args:
        semantics: ``(X, Y, Z)`` occupancy (voxels that are empty here are ignored), or None.
        flow: ``(X, Y, Z, 3)`` metres per ``step_seconds``, ego frame.
    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    f = np.nan_to_num(np.asarray(flow, np.float32)[..., :2])
    speed = np.hypot(f[..., 0], f[..., 1])
    if semantics is not None:
        speed = np.where(semantics != OCC_EMPTY, speed, 0)
    k = np.argmax(speed, axis=2)
    col_flow = np.take_along_axis(f, k[..., None, None], axis=2)[:, :, 0]
    col_speed = np.take_along_axis(speed, k[..., None], axis=2)[..., 0]
    col_flow[col_speed == 0] = 0
    max_speed = float(max(col_speed.max(), 1e-3))
    view = BevView.for_grid(grid, pixels_per_voxel)
    img = view.canvas()
    rgb = flow_colors(col_flow, max_speed, min_brightness=0.4)
    if semantics is not None:
        # Static occupied columns in grey, so the moving things stand out against the scene.
        occupied = (semantics != OCC_EMPTY).any(axis=2)
        rgb[(col_speed == 0) & occupied] = STATIC_COLOR
        rgb[(col_speed == 0) & ~occupied] = EMPTY_COLOR
    else:
        rgb[col_speed == 0] = EMPTY_COLOR
    view.paste_plot(img, grid_plot(view, grid, rgb, np.asarray(EMPTY_COLOR, np.uint8)))
    ix, iy = np.nonzero(col_speed > 0.02)
    keep = (ix % arrow_every == 0) & (iy % arrow_every == 0)
    centres = grid.index_to_center(np.stack([ix[keep], iy[keep], np.zeros(keep.sum(), np.int64)], axis=1))[:, :2]
    seconds = 1.0 / step_seconds
    ends = centres + col_flow[ix[keep], iy[keep]] * seconds
    for a, b in zip(view.to_pixel(centres), view.to_pixel(ends)):
        cv2.arrowedLine(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), FOREGROUND, 1,
                        cv2.LINE_AA, tipLength=0.3)
    view.clear_margins(img)
    view.draw_axes(img)
    _wheel_inset(img, view, max_speed / step_seconds)
    return titled(img, title or f"flow (ego frame): hue = direction, brightness = speed; arrows = motion in 1 s; "
                  f"max {max_speed / step_seconds:.1f} m/s")


def _wheel_inset(img: np.ndarray, view: BevView, max_speed_mps: float, radius: int = 36) -> None:
    u0, v0 = view.plot_origin
    cu, cv = u0 + radius + 10, v0 + radius + 10
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    # Image right is -y and image up is +x in the ego frame: convert pixel offsets to ego directions.
    ego = np.stack([-yy, -xx], axis=-1).astype(np.float64) / radius
    inside = np.hypot(xx, yy) <= radius
    wheel = flow_colors(ego, 1.0)
    patch = img[cv - radius:cv + radius + 1, cu - radius:cu + radius + 1]
    patch[inside] = wheel[inside]
    cv2.circle(img, (cu, cv), radius, BACKGROUND, 1, cv2.LINE_AA)
    put_text(img, "+x", (cu, cv - radius - 2), scale=0.35, anchor="center")
    put_text(img, f"{max_speed_mps:.1f} m/s", (cu, cv + radius + 14), scale=0.35, anchor="center")
