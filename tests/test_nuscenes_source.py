"""The nuScenes source on the real keyframe and sequence, and its errors on bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from datatools.boxes import points_in_boxes_mask
from datatools.errors import DataError
from datatools.geometry import invert_transform, transform_points
from datatools.nuscenes_source import NuScenesSource, load_points_file
from datatools.records import CAMERA_CHANNELS


@pytest.fixture(scope="module")
def keyframe_source(realdata_dir: Path) -> NuScenesSource:
    return NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-mini")


@pytest.fixture(scope="module")
def sequence_source(realdata_dir: Path) -> NuScenesSource:
    return NuScenesSource(realdata_dir / "nuscenes-sequence", "v1.0-mini")


def test_real_keyframe_boxes_hold_exactly_their_lidar_points(keyframe_source):
    scene = keyframe_source.scene("scene-0001")
    kf = keyframe_source.keyframes(scene)[0]
    pts = keyframe_source.load_points(kf.lidar, "global")
    assert pts.shape == (34720, 5)
    ann = keyframe_source.annotations(kf.lidar, "global")
    assert len(ann) == 10
    counts = points_in_boxes_mask(pts, ann.boxes.center, ann.boxes.size, ann.boxes.yaw).sum(axis=0)
    np.testing.assert_array_equal(counts, ann.num_lidar_pts)
    assert set(ann.category) == {"movable_object.trafficcone", "vehicle.truck", "vehicle.car",
                                 "human.pedestrian.construction_worker"}
    # no prev/next annotations in the fixture: the devkit cannot estimate velocities
    assert np.isnan(ann.boxes.velocity).all()


def test_real_keyframe_points_project_into_all_six_images(keyframe_source):
    kf = keyframe_source.keyframes("scene-0001")[0]
    assert tuple(kf.cameras) == CAMERA_CHANNELS
    pts_global = keyframe_source.load_points(kf.lidar, "global")[:, :3]
    for channel, cam in kf.cameras.items():
        assert (cam.width, cam.height) == (1600, 900)
        assert cam.image_path.is_file()
        p_cam = transform_points(invert_transform(cam.global_from_cam), pts_global)
        front = p_cam[:, 2] > 1.0
        uvw = p_cam[front] @ cam.intrinsic.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        inside = (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 1)
        assert inside.sum() > 2000, channel  # the devkit's own check finds 2,767..4,314 per camera


def test_frames_are_consistent(keyframe_source):
    kf = keyframe_source.keyframes("scene-0001")[0]
    lidar = keyframe_source.load_points(kf.lidar, "lidar")
    ego = keyframe_source.load_points(kf.lidar, "ego")
    glob = keyframe_source.load_points(kf.lidar, "global")
    custom = keyframe_source.load_points(kf.lidar, kf.ego_from_global)
    np.testing.assert_allclose(transform_points(kf.ego_from_lidar, lidar[:, :3]), ego[:, :3], atol=1e-6)
    np.testing.assert_allclose(custom[:, :3], ego[:, :3], atol=1e-6)
    np.testing.assert_allclose(transform_points(kf.global_from_ego, ego[:, :3]), glob[:, :3], atol=1e-6)
    # the LiDAR sits about 1.8 m above the ego origin, which lies on the ground
    assert 1.5 < kf.ego_from_lidar[2, 3] < 2.2
    assert kf.global_from_ego[2, 3] == 0.0


def test_real_sequence_scenes_sweeps_lidarseg(sequence_source):
    scene = sequence_source.scenes()[0]
    assert len(scene) == 11
    kfs = sequence_source.keyframes(scene)
    assert [k.index for k in kfs] == list(range(11))
    assert all(a.timestamp < b.timestamp for a, b in zip(kfs, kfs[1:]))
    assert kfs[0].prev == "" and kfs[-1].next == "" and kfs[0].next == kfs[1].token
    sweeps = sequence_source.sweeps(scene)
    assert len(sweeps) == 11 and all(s.is_key_frame for s in sweeps)
    labels = sequence_source.lidarseg(kfs[0])
    pts = sequence_source.load_points(kfs[0].lidar)
    assert labels is not None and len(labels) == len(pts)
    ann = sequence_source.annotations(kfs[5].lidar, kfs[5].ego_from_global)
    assert len(ann) > 30 and ann.frame == "custom"
    # tracked instances keep their token across keyframes
    a0 = set(sequence_source.annotations(kfs[0].lidar).boxes.instance)
    a1 = set(sequence_source.annotations(kfs[1].lidar).boxes.instance)
    assert len(a0 & a1) > 20
    moving = np.linalg.norm(ann.boxes.velocity, axis=1)
    assert np.nanmax(moving) > 1.0  # some tracked objects move


def test_missing_dataroot_and_version(tmp_path, realdata_dir):
    with pytest.raises(DataError, match="dataroot does not exist") as e:
        NuScenesSource(tmp_path / "nope", "v1.0-mini")
    assert "nope" in str(e.value)
    with pytest.raises(DataError, match="version folder 'v1.0-trainval' not found") as e:
        NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-trainval")
    assert "v1.0-mini" in str(e.value)
    root = tmp_path / "root"
    shutil.copytree(realdata_dir / "nuscenes-keyframe" / "v1.0-mini", root / "v1.0-mini")
    (root / "v1.0-mini" / "instance.json").unlink()
    with pytest.raises(DataError, match="instance.json"):
        NuScenesSource(root, "v1.0-mini")


def test_truncated_and_nan_point_files_name_the_file(tmp_path, realdata_dir):
    src = next((realdata_dir / "nuscenes-keyframe" / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    data = src.read_bytes()
    trunc = tmp_path / "trunc.pcd.bin"
    trunc.write_bytes(data[:-7])
    with pytest.raises(DataError, match="truncated") as e:
        load_points_file(trunc, "tok123")
    assert str(trunc) in str(e.value) and "tok123" in str(e.value) and e.value.kind == "truncated_points"
    pts = np.frombuffer(data, np.float32).reshape(-1, 5).copy()
    pts[10, 1] = np.nan
    bad = tmp_path / "nan.pcd.bin"
    pts.tofile(bad)
    with pytest.raises(DataError, match="NaN") as e:
        load_points_file(bad)
    assert str(bad) in str(e.value)
    with pytest.raises(DataError, match="missing"):
        load_points_file(tmp_path / "absent.pcd.bin")


def test_unknown_split_is_a_clear_error(keyframe_source):
    assert keyframe_source.scene_names("train") == ["scene-0001"]
    assert keyframe_source.scene_names("val") == []
    with pytest.raises(DataError, match="unknown split 'banana'"):
        keyframe_source.scene_names("banana")
