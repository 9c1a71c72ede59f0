"""`gaussianad-data show` end to end: the real keyframe from its dataroot alone, a label store of the
same keyframe with the dataroot for images, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli.cmd_show import show
from datatools.boxes import box_corners, points_in_boxes
from datatools.classes import OCC_EMPTY
from datatools.grid import DEFAULT_GRID
from datatools.nuscenes_source import NuScenesSource

_TOKEN = "e93e98b63d3b40209056d129dc53ceee"   # the real keyframe's sample
_SCENE = "scene-0001"


def _run(args: list[str]):
    app = typer.Typer()
    app.command()(show)
    return CliRunner().invoke(app, args)


def _png_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path))
    assert img is not None, path
    return img.shape[1], img.shape[0]


@pytest.fixture(scope="module")
def keyframe_root(realdata_dir: Path) -> Path:
    return realdata_dir / "nuscenes-keyframe"


def test_real_keyframe_from_the_dataroot_alone(keyframe_root, tmp_path):
    r = _run(["--dataroot", str(keyframe_root), "--version", "v1.0-mini", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    for name in ("bev.png", "cameras_boxes.png", "cameras_lidar.png"):
        assert str(tmp_path / name) in r.output
    assert "no occupancy_3d.png: no occupancy" in r.output
    assert _png_size(tmp_path / "cameras_boxes.png") == (3 * 533 + 2 * 4, 26 + 2 * 300 + 4)
    assert _png_size(tmp_path / "bev.png")[1] == 26 + 874


def _write_label_store(root: Path, src: NuScenesSource) -> None:
    """A label store of the real keyframe in the published layout: its boxes voxelised on a flat road."""
    kf = src.keyframe(_TOKEN)
    ann = src.annotations(kf.lidar, "ego")
    sem = np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)
    sem[:, :, 9] = 11                                    # ground: z in [-0.5, 0) m
    centres = DEFAULT_GRID.voxel_centers().reshape(-1, 3)
    inside = points_in_boxes(centres, ann.boxes.center, ann.boxes.size, ann.boxes.yaw)
    flat = sem.reshape(-1)
    flat[inside >= 0] = ann.boxes.label[inside[inside >= 0]]
    flow = np.zeros((*DEFAULT_GRID.shape, 3), np.float16)
    flow.reshape(-1, 3)[inside >= 0, 0] = 1.0
    folder = root / _SCENE / _TOKEN
    folder.mkdir(parents=True)
    mask = np.zeros(DEFAULT_GRID.shape, np.uint8)
    mask[60:140, 60:140] = 1
    np.savez_compressed(folder / "labels.npz", semantics=sem, mask_lidar=mask, mask_camera=mask, flow=flow)
    np.savez_compressed(folder / "future.npz", future_tokens=np.array(["", ""]), future_valid=np.array([1, 0], np.uint8),
                        future_ego_from_ego=np.stack([np.eye(4)] * 2), future_semantics=np.stack([sem, sem]))
    fut = np.array([[2.0 * k, 0.3 * k, 0.0] for k in range(1, 7)], np.float32)
    np.savez_compressed(folder / "trajectory.npz", ego_future=fut, ego_future_valid=np.ones(6, np.uint8),
                        ego_history=-fut[:4][::-1], ego_history_valid=np.ones(4, np.uint8),
                        ego_velocity=np.zeros(3, np.float32), ego_acceleration=np.zeros(3, np.float32),
                        command=np.array(2, np.int64))
    b = ann.boxes
    n = len(b)
    np.savez_compressed(folder / "agents.npz",
                        boxes=np.concatenate([b.center, b.size, b.yaw[:, None]], axis=1).astype(np.float32),
                        velocity=np.zeros((n, 2), np.float32), det_label=ann.detection_label,
                        occ_label=b.label.astype(np.uint8), instance=b.instance.astype(str),
                        num_lidar_pts=ann.num_lidar_pts, visibility=ann.visibility,
                        future=np.repeat(b.center[:, None, :2], 6, axis=1).astype(np.float32),
                        future_valid=np.ones((n, 6), np.uint8))
    line = np.stack([np.linspace(-20, 20, 20), np.full(20, 6.0)], axis=1)[None].astype(np.float32)
    np.savez_compressed(folder / "map.npz", polylines=line, labels=np.array([0], np.int64))
    manifest = {"format": "gaussianad-labels", "format_version": 1, "grid": DEFAULT_GRID.to_dict(), "config": {},
                "samples": [{"token": _TOKEN, "scene": _SCENE, "flags": {"occupancy": True}}]}
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def label_store(keyframe_root, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("labels")
    _write_label_store(root, NuScenesSource(keyframe_root, "v1.0-mini"))
    return root


def test_label_store_with_dataroot_writes_every_picture(label_store, keyframe_root, tmp_path):
    r = _run(["--labels", str(label_store), "--sample", _TOKEN, "--dataroot", str(keyframe_root),
              "--version", "v1.0-mini", "--out", str(tmp_path), "--camera-width", "320"])
    assert r.exit_code == 0, r.output
    names = ["bev.png", "bev_lidar.png", "occupancy_3d.png", "cameras_occupancy.png", "cameras_boxes.png",
             "cameras_lidar.png", "future.png", "visibility.png", "flow.png"]
    for name in names:
        assert (tmp_path / name).is_file(), (name, r.output)
        assert str(tmp_path / name) in r.output
    assert "(no " not in r.output
    assert _png_size(tmp_path / "occupancy_3d.png") == (1100, 726)
    assert _png_size(tmp_path / "cameras_occupancy.png") == (3 * 320 + 8, 26 + 2 * 180 + 4)


def test_label_store_alone_and_small_palette_pictures(label_store, tmp_path):
    r = _run(["--labels", str(label_store), "--out", str(tmp_path), "--palette-colors", "64", "--max-width", "600"])
    assert r.exit_code == 0, r.output               # default sample: the manifest's first
    assert "no cameras_occupancy.png: no camera images" in r.output
    w, _ = _png_size(tmp_path / "bev.png")
    assert w == 600
    with open(tmp_path / "bev.png", "rb") as f:
        header = f.read(26)
    assert header[24:26] == bytes([8, 3])             # 8-bit palette PNG
    only = tmp_path / "only"
    r = _run(["--labels", str(label_store), "--out", str(only), "--only", "bev,flow"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in only.iterdir()) == ["bev.png", "flow.png"]
    r = _run(["--labels", str(label_store), "--out", str(only), "--only", "bev,birdseye"])
    assert r.exit_code != 0 and "birdseye" in r.output


def test_bad_input_names_the_file(label_store, tmp_path):
    import shutil

    bad = tmp_path / "labels"
    shutil.copytree(label_store, bad)
    (bad / _SCENE / _TOKEN / "labels.npz").write_bytes(b"not a zip")
    r = _run(["--labels", str(bad), "--sample", _TOKEN, "--out", str(tmp_path / "o")])
    assert r.exit_code == 1
    assert "labels.npz" in r.output and _TOKEN in r.output
    r = _run(["--labels", str(bad), "--sample", "0" * 32, "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "sample not found" in r.output
    r = _run(["--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "name a sample" in r.output


@pytest.mark.slow
def test_shards_by_index_and_by_token_match_the_label_store(label_store, keyframe_root, tmp_path):
    from shards.build import ShardConfig, write_shards

    shard_dir = tmp_path / "shards"
    write_shards(ShardConfig(keyframe_root, "v1.0-mini", label_store, shard_dir, fsync=False, progress=False))
    by_index = tmp_path / "a"
    r = _run(["--shards", str(shard_dir), "--index", "0", "--out", str(by_index), "--camera-width", "320"])
    assert r.exit_code == 0, r.output
    for name in ("bev.png", "occupancy_3d.png", "cameras_occupancy.png", "cameras_boxes.png", "future.png",
                 "visibility.png", "flow.png"):
        assert (by_index / name).is_file(), (name, r.output)
    # The same pictures from the label store and its dataroot: the shard carries the same arrays.
    ref = tmp_path / "ref"
    assert _run(["--labels", str(label_store), "--sample", _TOKEN, "--dataroot", str(keyframe_root), "--version",
                 "v1.0-mini", "--out", str(ref), "--camera-width", "320"]).exit_code == 0
    for name in ("bev.png", "occupancy_3d.png", "future.png", "cameras_occupancy.png"):
        a, b = cv2.imread(str(by_index / name)), cv2.imread(str(ref / name))
        assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).mean() < 0.5, name
    by_token = tmp_path / "b"
    tar = next(shard_dir.glob("*.tar"))
    r = _run(["--shards", str(tar), "--sample", _TOKEN, "--out", str(by_token)])
    assert r.exit_code == 0 and (by_token / "bev.png").is_file(), r.output
    r = _run(["--shards", str(shard_dir), "--index", "5", "--out", str(tmp_path / "c")])
    assert r.exit_code == 1 and "out of range" in r.output


def test_show_is_registered_in_gaussianad_data():
    from cli.data import app

    r = CliRunner().invoke(app, ["show", "--help"])
    assert r.exit_code == 0 and "--labels" in r.output and "--shards" in r.output


def test_missing_or_corrupt_image_names_the_file(keyframe_root, tmp_path):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(keyframe_root, root)
    front = next((root / "samples" / "CAM_FRONT").glob("*.jpg"))
    front.write_bytes(front.read_bytes()[:200])          # truncated JPEG: header only
    r = _run(["--dataroot", str(root), "--version", "v1.0-mini", "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and front.name in r.output and "cannot be decoded" in r.output
    front.unlink()
    r = _run(["--dataroot", str(root), "--version", "v1.0-mini", "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and front.name in r.output and "missing" in r.output


@pytest.mark.slow
def test_build_occ_labels_of_the_real_keyframe_line_up_with_its_boxes(keyframe_root, tmp_path):
    """The whole chain: build-occ's store -> show -> the car-coloured pixels of the BEV lie in the
    real cars' footprints (labels, boxes and picture agree on frame, orientation and scale)."""
    from datatools.classes import OCC_COLORS
    from datatools.viz.bev_view import BevView
    from datatools.viz.legend import TITLE_HEIGHT
    from labels.build import BuildOptions, build_occ
    from labels.config import OccConfig

    store = tmp_path / "labels"
    build_occ(OccConfig(), keyframe_root, "v1.0-mini", store, BuildOptions(workers=1), progress=False)
    out = tmp_path / "o"
    r = _run(["--labels", str(store), "--sample", _TOKEN, "--dataroot", str(keyframe_root), "--version", "v1.0-mini",
              "--out", str(out), "--only", "occupancy_3d,cameras_occupancy"])
    assert r.exit_code == 0, r.output
    assert (out / "occupancy_3d.png").is_file() and (out / "cameras_occupancy.png").is_file()
    # The BEV without the boxes drawn (they are outlined in their class colour): only the voxels are car blue.
    for f in (store / _SCENE / _TOKEN).glob("agents.npz"):
        f.unlink()
    assert _run(["--labels", str(store), "--sample", _TOKEN, "--out", str(out), "--only", "bev"]).exit_code == 0
    bev = cv2.cvtColor(cv2.imread(str(out / "bev.png")), cv2.COLOR_BGR2RGB)[TITLE_HEIGHT:]
    car_px = (bev == OCC_COLORS[4]).all(axis=2)
    car_px[:, 860:] = False                               # the legend's car swatch
    src = NuScenesSource(keyframe_root, "v1.0-mini")
    boxes = src.annotations(src.keyframe(_TOKEN).lidar, "ego").boxes
    cars = boxes[np.flatnonzero(boxes.label == 4)]
    assert len(cars) == 2
    view = BevView.for_grid(DEFAULT_GRID)
    grown = cars.size.copy()
    grown[:, :2] += 1.0                                   # 0.5 m margin: voxels overhang the box edges
    footprints = np.zeros(car_px.shape, np.uint8)
    for corners in box_corners(cars.center, grown, cars.yaw)[:, :4, :2]:
        cv2.fillPoly(footprints, [np.round(view.to_pixel(corners)).astype(np.int32)], 1)
        inside_this = np.zeros_like(footprints)
        cv2.fillPoly(inside_this, [np.round(view.to_pixel(corners)).astype(np.int32)], 1)
        assert (car_px & inside_this.astype(bool)).sum() >= 100      # each car shows (>= 6 voxels)
    assert (car_px & ~footprints.astype(bool)).sum() <= 0.05 * car_px.sum()
