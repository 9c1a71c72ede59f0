"""`gaussianad-data show`: pictures of one sample (occupancy, boxes, map, trajectories, cameras, future).

Three ways to name the sample:

- ``--labels L --sample TOKEN`` (add ``--dataroot D --version V`` for the camera images and LiDAR);
- ``--shards S --index i`` (or ``--sample TOKEN``): everything from a shard, images included;
- ``--dataroot D --version V [--sample TOKEN]``: no labels needed (LiDAR points, boxes, images).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer

from cli.errors import handle_errors
from cli.locations import require_path
from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.viz.sample import VizSample
from datatools.viz.show import ShowOptions, render_sample

if TYPE_CHECKING:
    from shards.sample import ShardSample


def show(
    out: Path = typer.Option(..., "--out", help="Folder for the PNG files (created)."),
    labels: Optional[Path] = typer.Option(None, "--labels", help="Label store written by build-occ."),
    sample: Optional[str] = typer.Option(None, "--sample", help="Sample token (default: the first sample)."),
    shards: Optional[str] = typer.Option(None, "--shards", help="A shard .tar, or a folder of shards (or its "
                                         "manifest.json); a path or a URL."),
    index: Optional[int] = typer.Option(None, "--index", help="With --shards: the i-th sample, in shard order."),
    dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="nuScenes-format dataroot (images, LiDAR)."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Table folder inside the dataroot."),
    camera_width: int = typer.Option(533, "--camera-width", min=64, help="Width of each camera image, pixels."),
    max_width: int = typer.Option(0, "--max-width", min=0, help="Downscale wider pictures to this width (0: no)."),
    palette_colors: int = typer.Option(0, "--palette-colors", min=0, max=256,
                                       help="Quantise to N colours (small PNGs for docs); 0 = full colour."),
    hide_3d: list[int] = typer.Option([], "--hide-3d", help="Occupancy id left out of the 3D view (repeatable)."),
    azimuth: float = typer.Option(-150.0, "--azimuth", help="3D view: direction to the camera, degrees from +x."),
    elevation: float = typer.Option(40.0, "--elevation", help="3D view: camera elevation, degrees."),
    extent_3d: Optional[float] = typer.Option(None, "--extent-3d", min=1.0,
                                              help="3D view: only |x|, |y| <= this many metres (default: whole grid)."),
    only: str = typer.Option("", "--only", help="Comma-separated pictures to make (bev, bev_lidar, occupancy_3d, "
                             "cameras_occupancy, cameras_boxes, cameras_lidar, future, visibility, flow); default all."),
) -> None:
    """Write PNG pictures of one sample: BEV with legend, 3D voxels, cameras with projections, future, masks, flow."""
    sources = [name for name, value in (("--labels", labels), ("--shards", shards)) if value is not None]
    if len(sources) > 1:
        raise typer.BadParameter("give --labels or --shards, not both")
    if not sources and dataroot is None:
        raise typer.BadParameter("name a sample with --labels L --sample T, --shards S --index i, "
                                 "or --dataroot D --version V [--sample T]")
    if index is not None and shards is None:
        raise typer.BadParameter("--index goes with --shards")
    from datatools.viz.show import PICTURE_NAMES

    wanted = tuple(n.strip().removesuffix(".png") for n in only.split(",") if n.strip())
    bad = [n for n in wanted if f"{n}.png" not in PICTURE_NAMES]
    if bad:
        raise typer.BadParameter(f"--only: unknown picture(s) {', '.join(bad)}; known: "
                                 f"{', '.join(n[:-4] for n in PICTURE_NAMES)}")
    if shards is not None:
        require_path(shards, "--shards")
    for name, path in (("--labels", labels), ("--dataroot", dataroot)):
        if path is not None and not path.exists():
            raise typer.BadParameter(f"{name} {path} does not exist")
    with handle_errors():
        viz = resolve_sample(labels=labels, shards=shards, index=index, dataroot=dataroot, version=version,
                             sample=sample)
        result = render_sample(viz, out, ShowOptions(camera_width=camera_width, max_width=max_width,
                                                     palette_colors=palette_colors, azimuth_deg=azimuth,
                                                     elevation_deg=elevation, hide_3d=tuple(hide_3d),
                                                     extent_3d=extent_3d, only=wanted))
    for pic in result.pictures:
        typer.echo(f"{pic.path}  ({pic.size[0]}x{pic.size[1]})  {pic.description}")
    for name, reason in result.skipped:
        typer.echo(f"  (no {name}: {reason})")


def resolve_sample(labels: Optional[Path] = None, shards: Optional[Path | str] = None, index: Optional[int] = None,
                   dataroot: Optional[Path] = None, version: str = "v1.0-trainval",
                   sample: Optional[str] = None) -> VizSample:
    """The sample ``show`` draws, from shards, a label store (plus a dataroot for images), or a dataroot.

    For other front ends (``make demo``): ``render_sample(resolve_sample(...), out)``.

    Raises:
        DataError: a missing or unreadable store, shard or dataroot, or an unknown sample.
    """
    if shards is not None:
        return _from_shards(shards, index, sample)
    if labels is not None:
        return _from_labels(labels, sample, dataroot, version)
    if dataroot is None:
        raise ValueError("resolve_sample needs labels, shards or a dataroot")
    return _from_dataroot(dataroot, version, sample)


def _from_dataroot(dataroot: Path, version: str, token: Optional[str]) -> VizSample:
    from datatools.nuscenes_source import NuScenesSource
    from datatools.viz.inputs import from_dataroot

    src = NuScenesSource(dataroot, version)
    if token is None:
        scenes = src.scenes()
        if not scenes or not scenes[0].sample_tokens:
            raise DataError("the dataroot has no samples", dataroot / version, kind="empty_dataroot")
        token = scenes[0].sample_tokens[0]
    return from_dataroot(src, token)


def _from_labels(labels: Path, token: Optional[str], dataroot: Optional[Path], version: str) -> VizSample:
    from datatools.viz.inputs import load_label_folder, with_sensors
    from shards.label_store import open_label_store

    store = open_label_store(labels)
    if token is None:
        if not store.scenes:
            raise DataError("the label store's manifest lists no samples", labels / "manifest.json",
                            kind="missing_labels")
        token = next(iter(store.scenes))
    scene = store.scenes.get(token)
    if scene is None:
        # Not in the manifest (a build still running): find the folder by its token.
        found = sorted(p.parent.name for p in labels.glob(f"*/{token}") if p.is_dir())
        if not found:
            raise DataError("sample not found in the label store", labels, token, kind="unknown_sample")
        scene = found[0]
    viz = load_label_folder(store.sample_dir(scene, token), token, scene, store.grid)
    if dataroot is None:
        return viz
    return with_sensors(viz, _from_dataroot(dataroot, version, token))


def _from_shards(shards: Path | str, index: Optional[int], token: Optional[str]) -> VizSample:
    """Find the sample (by position across the shards, or by token) and read it, images decoded;
    ``shards`` is a path or a URL."""
    from shards.manifest import MANIFEST_JSON, ShardManifest
    from shards.reader import decode_images, open_shards
    from shards.remote import join, manifest_location, parent, redact

    if str(shards).endswith(".tar"):
        url, position, grid = str(shards), None, None
    else:
        found = manifest_location(shards, MANIFEST_JSON)
        manifest = ShardManifest.load(found)
        folder = parent(found)
        entries = [(sh.name, s) for split in manifest.splits for sh in split.shards for s in sh.samples]
        if token is not None:
            hits = [e for e in entries if e[1].token == token]
            if not hits:
                raise DataError("sample not found in the shards' manifest", redact(shards), token, kind="unknown_sample")
            name, entry = hits[0]
        else:
            i = 0 if index is None else index
            if not 0 <= i < len(entries):
                raise DataError(f"--index {i} out of range: the shards hold {len(entries)} samples", redact(shards),
                                kind="unknown_sample")
            name, entry = entries[i]
        url, position, grid = join(folder, name), entry.position, manifest.grid
    wanted = None
    for i, s in enumerate(open_shards([url])):
        if (token is not None and s.meta.token == token) or (token is None and i == (
                position if position is not None else (index or 0))):
            wanted = s
            break
    if wanted is None:
        raise DataError("sample not found in the shard", url, token, kind="unknown_sample")
    return _shard_to_viz(decode_images(wanted), grid)


def _shard_to_viz(s: ShardSample, grid: Optional[GridSpec]) -> VizSample:
    """A decoded :class:`shards.sample.ShardSample` as a :class:`VizSample` (one conversion path: the
    label-store arrays, keyed by the label-store file each shard member comes from)."""
    import numpy as np

    from datatools.geometry import invert_transform
    from datatools.records import CAMERA_CHANNELS
    from datatools.viz.inputs import sample_from_label_arrays, with_sensors
    from datatools.viz.sample import CameraView

    arrays = {group.GROUP.file: group.arrays() for group in s.label_groups()}
    if grid is None:  # a lone .tar: take the grid's shape from the occupancy, the default range otherwise
        grid = GridSpec()
        if s.occupancy is not None and tuple(s.occupancy.semantics.shape) != grid.shape:
            raise DataError(f"a lone shard with a non-default grid {s.occupancy.semantics.shape}: give the shard "
                            f"folder (its manifest has the grid)", s.meta.url, s.meta.token, kind="bad_labels")
    cal = s.calib
    viz = sample_from_label_arrays(s.meta.token, s.meta.scene, grid, arrays, cal.ego_from_lidar[:2, 3])
    cams = tuple(CameraView(ch, s.images[i], np.asarray(cal.intrinsics[i], np.float64),
                            invert_transform(np.asarray(cal.ego_from_cam[i], np.float64)))
                 for i, ch in enumerate(CAMERA_CHANNELS) if cal.camera_present[i] and s.images is not None)
    return with_sensors(viz, VizSample(s.meta.token, grid=grid, cameras=cams, points=None,
                                       lidar_origin=cal.ego_from_lidar[:2, 3].copy()))
