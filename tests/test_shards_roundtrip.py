"""The real nuScenes keyframe and a hand-written label store go into a shard and come back equal.

Checked through the project's reader and through plain ``webdataset`` with no project code: arrays
bit-exact, JPEG bytes identical, calibration composed the devkit's way, keys exactly as documented.
Also: missing or bad label groups, bad images, and two runs giving identical bytes.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import webdataset as wds
from shards_labels import ALL_GROUPS, write_label_store

from datatools.errors import DataError
from datatools.geometry import transform_points
from datatools.grid import DEFAULT_GRID
from datatools.nuscenes_source import NuScenesSource
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS
from shards.build import ShardConfig, write_shards
from shards.reader import decode_images, open_shards
from shards.schema import MEMBERS, META_KEYS
from shards.verify import verify_shards

TOKEN = "e93e98b63d3b40209056d129dc53ceee"
SCENE = "scene-0001"
VERSION = "v1.0-mini"
STEM_TO_MEMBER = {"labels": "occ.npz", "future": "future.npz", "trajectory": "ego.npz", "agents": "agents.npz",
                  "map": "map.npz", "depth": "depth.npz"}
GROUP_ATTR = {"labels": "occupancy", "future": "future", "trajectory": "ego", "agents": "agents", "map": "map",
              "depth": "depth"}


def _shard(dataroot: Path, labels: Path | None, out: Path, **kw) -> object:
    return write_shards(ShardConfig(dataroot, VERSION, labels, out, split="train", progress=False, **kw))


@pytest.fixture(scope="module")
def packed(tmp_path_factory, realdata_dir):
    """The real keyframe with every label group, sharded once for the module."""
    tmp = tmp_path_factory.mktemp("real_shards")
    dataroot = realdata_dir / "nuscenes-keyframe"
    written = write_label_store(tmp / "labels", [(SCENE, TOKEN)], DEFAULT_GRID)
    summary = _shard(dataroot, tmp / "labels", tmp / "shards")
    return dataroot, tmp, written, summary


def test_real_keyframe_round_trip_through_the_reader(packed):
    dataroot, tmp, written, summary = packed
    assert summary.num_samples == 1 and summary.problems == () and summary.shards_written == 1
    (sample,) = list(open_shards(tmp / "shards"))
    assert sample.meta.token == TOKEN and sample.meta.scene == SCENE and sample.meta.is_first
    assert sample.supervision.as_tuple() == (True,) * len(SUPERVISION_FLAGS)
    src = NuScenesSource(dataroot, VERSION)
    kf = src.keyframe(TOKEN)
    assert sample.meta.timestamp == kf.timestamp
    for i, channel in enumerate(CAMERA_CHANNELS):
        assert sample.jpeg[i] == kf.cameras[channel].image_path.read_bytes()  # original bytes, not re-encoded
    for stem, arrays in written[TOKEN].items():
        group = getattr(sample, GROUP_ATTR[stem])
        for name, value in arrays.items():
            got = getattr(group, name)
            assert got.dtype == value.dtype and got.shape == value.shape, (stem, name)
            assert got.tobytes() == value.tobytes(), (stem, name)  # bit-exact, NaN included
    c = sample.calib
    np.testing.assert_array_equal(c.ego_from_lidar, kf.ego_from_lidar)
    np.testing.assert_array_equal(c.global_from_ego, kf.global_from_ego)
    np.testing.assert_array_equal(c.prev_ego_from_ego, np.eye(4))
    assert c.camera_present.tolist() == [1] * 6 and c.image_size.tolist() == [[1600, 900]] * 6


def test_calibration_projects_like_the_devkit(packed):
    """A box centre taken into each camera through ``ego_from_cam`` lands where the devkit's chain
    (global -> ego at the camera's time -> camera) puts it, and the intrinsics are the table's."""
    dataroot, tmp, _, _ = packed
    (sample,) = list(open_shards(tmp / "shards"))
    src = NuScenesSource(dataroot, VERSION)
    kf = src.keyframe(TOKEN)
    centres_global = src.annotations(kf.lidar, frame="global").boxes.center
    centres_ego = transform_points(kf.ego_from_global, centres_global)
    for i, channel in enumerate(CAMERA_CHANNELS):
        cam = kf.cameras[channel]
        ours = transform_points(np.linalg.inv(sample.calib.ego_from_cam[i]), centres_ego)
        devkit = transform_points(np.linalg.inv(cam.ego_from_cam) @ np.linalg.inv(cam.global_from_ego),
                                  centres_global)
        np.testing.assert_allclose(ours, devkit, atol=1e-9)
        np.testing.assert_array_equal(sample.calib.intrinsics[i], cam.intrinsic)
        np.testing.assert_array_equal(sample.calib.sensor_ego_from_cam[i], cam.ego_from_cam)


def test_plain_webdataset_yields_exactly_the_documented_keys(packed):
    dataroot, tmp, written, _ = packed
    url = str(tmp / "shards" / "train-000000.tar")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # webdataset warns that shardshuffle is unset
        (raw,) = list(wds.WebDataset(url).decode())
    assert raw["__key__"] == TOKEN
    documented = {m.name for m in MEMBERS}
    assert {k for k in raw if not k.startswith("__")} == documented
    assert set(raw["meta.json"]) == {k.name for k in META_KEYS}
    assert raw["meta.json"]["supervision"] == {f: True for f in SUPERVISION_FLAGS}
    for m in MEMBERS:
        if m.kind == "npz":
            assert list(raw[m.name]) == [a.name for a in m.arrays], m.name
    for stem, arrays in written[TOKEN].items():
        for name, value in arrays.items():
            assert raw[STEM_TO_MEMBER[stem]][name].tobytes() == value.tobytes()
    src = NuScenesSource(dataroot, VERSION)
    for channel, cam in src.keyframe(TOKEN).cameras.items():
        assert raw[f"{channel.lower()}.jpg"] == cam.image_path.read_bytes()


def test_decode_images_full_and_dct_reduced(packed):
    dataroot, tmp, _, _ = packed
    (sample,) = list(open_shards(tmp / "shards"))
    full = decode_images(sample)
    front = cv2.imdecode(np.frombuffer(sample.jpeg[0], np.uint8), cv2.IMREAD_COLOR)
    assert full.images.shape == (6, 900, 1600, 3) and full.images.dtype == np.uint8
    np.testing.assert_array_equal(full.images[0], front[..., ::-1])  # RGB
    np.testing.assert_array_equal(full.calib.intrinsics, sample.calib.intrinsics)
    half = decode_images(sample, reduce=2)
    assert half.images.shape == (6, 450, 800, 3)
    np.testing.assert_allclose(half.calib.intrinsics[:, :2], sample.calib.intrinsics[:, :2] / 2)
    assert half.calib.image_size.tolist() == [[800, 450]] * 6
    # the reduced decode is a faithful downscale, not a different picture
    small = cv2.resize(full.images[0], (800, 450), interpolation=cv2.INTER_AREA).astype(np.int16)
    assert np.abs(small - half.images[0]).mean() < 4.0
    with pytest.raises(ValueError):
        decode_images(sample, reduce=3)


def test_two_runs_give_identical_bytes_and_verify_passes(packed, tmp_path):
    dataroot, tmp, _, first = packed
    again = _shard(dataroot, tmp / "labels", tmp_path / "again")
    a, b = tmp / "shards", tmp_path / "again"
    assert (a / "train-000000.tar").read_bytes() == (b / "train-000000.tar").read_bytes()
    assert (a / "manifest.json").read_bytes() == (b / "manifest.json").read_bytes()
    assert (a / "manifest.parquet").read_bytes() == (b / "manifest.parquet").read_bytes()
    assert again.num_bytes == first.num_bytes
    report = verify_shards(a, progress=False)
    assert report.ok, report.describe()
    assert report.samples_checked == 1


def test_sample_without_labels_is_packed_with_flags_false(realdata_dir, tmp_path):
    dataroot = realdata_dir / "nuscenes-keyframe"
    write_label_store(tmp_path / "labels", [(SCENE, TOKEN)], DEFAULT_GRID, groups={TOKEN: ()})
    summary = _shard(dataroot, tmp_path / "labels", tmp_path / "s")
    (sample,) = list(open_shards(tmp_path / "s"))
    assert sample.supervision.as_tuple() == (False,) * len(SUPERVISION_FLAGS)
    assert sample.occupancy is None and sample.agents is None and sample.map is None
    assert summary.num_samples == 1 and summary.problems == ()
    # and with no label store at all
    _shard(dataroot, None, tmp_path / "none")
    (bare,) = list(open_shards(tmp_path / "none"))
    assert bare.supervision.as_tuple() == (False,) * len(SUPERVISION_FLAGS)
    assert bare.jpeg == sample.jpeg


def test_bad_label_groups_are_left_out_and_reported(realdata_dir, tmp_path):
    dataroot = realdata_dir / "nuscenes-keyframe"
    labels = tmp_path / "labels"
    written = write_label_store(labels, [(SCENE, TOKEN)], DEFAULT_GRID)
    folder = labels / SCENE / TOKEN
    occ = written[TOKEN]["labels"]
    np.savez_compressed(folder / "labels.npz", semantics=occ["semantics"], flow=occ["flow"])  # no masks
    agents = dict(written[TOKEN]["agents"], boxes=written[TOKEN]["agents"]["boxes"].astype(np.float64))
    np.savez_compressed(folder / "agents.npz", **agents)  # wrong dtype
    np.savez_compressed(folder / "map.npz", **written[TOKEN]["map"], debug=np.zeros(2))  # undocumented array
    (folder / "future.npz").write_bytes(b"not a zip")
    summary = _shard(dataroot, labels, tmp_path / "s")
    kinds = sorted(p.kind for p in summary.problems)
    # two unusable files, one dropped array, and a cleared flag each for the two masks, future
    # occupancy, detection and motion
    assert kinds == ["bad_label_file"] * 2 + ["flag_without_data"] * 5 + ["undocumented_array"]
    assert all(p.action == "noted" and p.sample == TOKEN for p in summary.problems)
    (sample,) = list(open_shards(tmp_path / "s"))
    flags = sample.supervision
    assert flags.occupancy and flags.flow and not flags.mask_lidar and not flags.mask_camera
    assert not flags.detection and not flags.motion and not flags.future_occupancy
    assert flags.map and flags.planning
    assert sample.occupancy.mask_lidar is None and sample.agents is None and sample.future is None
    np.testing.assert_array_equal(sample.map.polylines, written[TOKEN]["map"]["polylines"])
    assert verify_shards(tmp_path / "s", progress=False).ok


def test_missing_or_corrupt_image_skips_the_sample_unless_strict(realdata_dir, tmp_path):
    dataroot = tmp_path / "root"
    shutil.copytree(realdata_dir / "nuscenes-keyframe", dataroot)
    write_label_store(tmp_path / "labels", [(SCENE, TOKEN)], DEFAULT_GRID, groups={TOKEN: ALL_GROUPS[:1]})
    image = next((dataroot / "samples" / "CAM_BACK").glob("*.jpg"))
    image.write_bytes(image.read_bytes()[:50_000])
    summary = _shard(dataroot, tmp_path / "labels", tmp_path / "s")
    assert summary.num_samples == 0
    (problem,) = summary.problems
    assert problem.kind == "corrupt_image" and problem.sample == TOKEN and problem.action == "skipped"
    assert problem.path == str(image) and "truncated" in problem.message
    with pytest.raises(DataError, match="CAM_BACK image is corrupt"):
        _shard(dataroot, tmp_path / "labels", tmp_path / "strict", strict=True)
    image.unlink()
    summary = _shard(dataroot, tmp_path / "labels", tmp_path / "s2")
    assert summary.num_samples == 0 and summary.problems[0].kind == "missing_image"
    assert verify_shards(tmp_path / "s2", progress=False).ok  # an empty shard is still a valid one
