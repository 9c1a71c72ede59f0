"""All the pictures of one sample, written as PNGs: the library side of ``gaussianad-data show``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm import tqdm

from datatools.viz.bev import render_bev, render_points_bev
from datatools.viz.bev_view import BevView
from datatools.viz.cameras import render_camera_mosaic
from datatools.viz.future import render_flow, render_future_sequence, render_visibility
from datatools.viz.image_io import resize_to_width, write_png
from datatools.viz.sample import VizSample
from datatools.viz.voxels3d import OrthoCamera, render_voxels_3d

__all__ = ["PICTURE_NAMES", "ShowOptions", "Picture", "ShowResult", "render_sample"]

PICTURE_NAMES: tuple[str, ...] = (
    "bev.png", "bev_lidar.png", "occupancy_3d.png", "cameras_occupancy.png", "cameras_boxes.png",
    "cameras_lidar.png", "future.png", "visibility.png", "flow.png",
)
"""Every picture :func:`render_sample` can write, in the order it writes them."""


@dataclass(frozen=True)
class ShowOptions:
    """How :func:`render_sample` draws.

    Attributes:
        camera_width: width of each camera image in the mosaics, pixels.
        max_width: downscale any picture wider than this (0: never).
        palette_colors: 0 for full-colour PNGs; up to 256 for small palette PNGs (documentation).
        azimuth_deg, elevation_deg: direction of the 3D view (see :class:`OrthoCamera`).
        hide_3d: occupancy ids left out of the 3D view (e.g. ``(11,)``: the road).
        extent_3d: the 3D view shows only ``|x|, |y| <=`` this many metres (None: the whole grid).
        shade_height: darken lower voxels in the BEV to show relief.
        only: picture names (``bev``, ``occupancy_3d``, ...; see :func:`render_sample`) to make;
            empty: all of them.
    """

    camera_width: int = 533
    max_width: int = 0
    palette_colors: int = 0
    azimuth_deg: float = -150.0
    elevation_deg: float = 40.0
    hide_3d: tuple[int, ...] = ()
    extent_3d: Optional[float] = None
    shade_height: bool = False
    only: tuple[str, ...] = ()


@dataclass(frozen=True)
class Picture:
    """One written picture: its file, its pixel size ``(width, height)``, and what it shows."""

    path: Path
    size: tuple[int, int]
    description: str


@dataclass(frozen=True)
class ShowResult:
    """What :func:`render_sample` wrote, and which pictures it could not make and why."""

    pictures: tuple[Picture, ...]
    skipped: tuple[tuple[str, str], ...] = field(default_factory=tuple)


def render_sample(sample: VizSample, out_dir: Path | str, options: ShowOptions = ShowOptions()) -> ShowResult:
    """Write every picture the sample's layers allow into ``out_dir``.

    Pictures (file: content; made when the layers exist):

    - ``bev.png``: occupancy from above (or LiDAR points without occupancy) with the class legend,
      boxes with headings, map polylines, ego past/future and command; metres on the axes.
    - ``bev_lidar.png``: LiDAR points from above with boxes (when there is occupancy too).
    - ``occupancy_3d.png``: oblique shaded 3D render of the occupied voxels.
    - ``cameras_occupancy.png``: the six images with the occupancy's visible voxels projected.
    - ``cameras_boxes.png``: the six images with box wireframes (white dots: corners).
    - ``cameras_lidar.png``: the six images with the LiDAR points, coloured by depth.
    - ``future.png``: future occupancy T..T+F side by side.
    - ``visibility.png``: ``mask_lidar`` / ``mask_camera`` and the masked occupancy.
    - ``flow.png``: per-voxel flow, colour-coded, with arrows.

    Returns:
        The pictures written and the ones skipped with the reason.
    """
    out = Path(out_dir)
    s = sample
    title = f"{s.scene} {s.token}".strip()
    jobs: list[tuple[str, str, object]] = []
    skipped: list[tuple[str, str]] = []

    unknown = [n for n in options.only if f"{n}.png" not in PICTURE_NAMES]
    if unknown:
        raise ValueError(f"unknown picture name(s) {unknown}; known: {', '.join(n[:-4] for n in PICTURE_NAMES)}")

    def job(name: str, description: str, fn, reason_if_missing: str | None) -> None:
        if options.only and name[:-4] not in options.only:
            return
        if reason_if_missing is None:
            jobs.append((name, description, fn))
        else:
            skipped.append((name, reason_if_missing))

    has_sem = s.semantics is not None
    has_any_bev = has_sem or s.points is not None or s.boxes is not None or s.map is not None
    job("bev.png", "bird's-eye view: occupancy/points, boxes, map, ego trajectory, command",
        lambda: render_bev(s, shade_height=options.shade_height), None if has_any_bev else "no layer to draw")
    job("bev_lidar.png", "LiDAR points from above with boxes",
        lambda: render_points_bev(s.points, s.boxes, BevView.for_grid(s.grid), f"BEV LiDAR points - {title}"),
        None if has_sem and s.points is not None else "needs both occupancy and points (else bev.png has them)")
    job("occupancy_3d.png", "oblique shaded 3D render of the occupied voxels",
        lambda: render_voxels_3d(s.semantics, s.grid, camera=OrthoCamera(options.azimuth_deg, options.elevation_deg),
                                 hide=options.hide_3d, extent=options.extent_3d, title=f"occupancy 3D - {title}"),
        None if has_sem else "no occupancy")
    cams = s.cameras
    job("cameras_occupancy.png", "camera images with the occupancy projected",
        lambda: render_camera_mosaic(cams, semantics=s.semantics, grid=s.grid, width=options.camera_width,
                                     title=f"occupancy projected into the cameras - {title}"),
        None if cams and has_sem else ("no camera images" if not cams else "no occupancy"))
    job("cameras_boxes.png", "camera images with the boxes projected",
        lambda: render_camera_mosaic(cams, boxes=s.boxes, width=options.camera_width,
                                     title=f"boxes projected into the cameras - {title}"),
        None if cams and s.boxes is not None else ("no camera images" if not cams else "no boxes"))
    job("cameras_lidar.png", "camera images with the LiDAR points projected (colour = depth)",
        lambda: render_camera_mosaic(cams, points=s.points, width=options.camera_width,
                                     title=f"LiDAR points projected into the cameras (colour = depth) - {title}"),
        None if cams and s.points is not None else ("no camera images" if not cams else "no LiDAR points"))
    job("future.png", "future occupancy T..T+F",
        lambda: render_future_sequence(s.semantics, s.future_semantics, s.future_valid, s.grid,
                                       title=f"future occupancy (current ego frame) - {title}"),
        None if s.future_semantics is not None else "no future occupancy")
    job("visibility.png", "visibility masks",
        lambda: render_visibility(s.semantics, s.mask_lidar, s.mask_camera, s.grid,
                                  title=f"visibility masks - {title}"),
        None if s.mask_lidar is not None or s.mask_camera is not None else "no visibility masks")
    job("flow.png", "occupancy flow",
        lambda: render_flow(s.semantics, s.flow, s.grid), None if s.flow is not None else "no flow")

    pictures = []
    for name, description, fn in tqdm(jobs, desc=f"pictures of {s.token[:8]}", unit="png", leave=False):
        img = np.asarray(fn())
        if options.max_width:
            img = resize_to_width(img, options.max_width)
        path = write_png(out / name, img, options.palette_colors)
        pictures.append(Picture(path, (img.shape[1], img.shape[0]), description))
    return ShowResult(tuple(pictures), tuple(skipped))
