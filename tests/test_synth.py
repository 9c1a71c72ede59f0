"""The synthetic dataroot, loaded by the real nuScenes devkit and checked against the analytic world."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import points_in_box

from datatools.classes import NUSCENES_LIDARSEG_NAMES
from datatools.geometry import invert_transform, transform_from_pose, transform_points
from datatools.synth import build_world

VERSION = "v1.0-synth"
_OBJECT_LABELS = {NUSCENES_LIDARSEG_NAMES.index(n) for n in (
    "vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult", "vehicle.bicycle",
    "movable_object.trafficcone", "movable_object.barrier")}


@pytest.fixture(scope="module")
def nusc(synth_root: Path) -> NuScenes:
    return NuScenes(version=VERSION, dataroot=str(synth_root), verbose=False)


@pytest.fixture(scope="module")
def world(synth_config):
    return build_world(synth_config)


def _global_from_lidar(nusc: NuScenes, sd: dict) -> np.ndarray:
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    return transform_from_pose(pose["rotation"], pose["translation"]) @ transform_from_pose(cs["rotation"], cs["translation"])


def _points(nusc: NuScenes, sd: dict) -> np.ndarray:
    return np.fromfile(Path(nusc.dataroot) / sd["filename"], dtype=np.float32).reshape(-1, 5)


def _lidar_sds(nusc: NuScenes, scene: dict) -> list[dict]:
    sample = nusc.get("sample", scene["first_sample_token"])
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    out = [sd]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        out.append(sd)
    return out


def test_devkit_loads_every_table(nusc: NuScenes, synth_root: Path, synth_config) -> None:
    assert len(nusc.scene) == 2
    assert len(nusc.sample) == 2 * synth_config.samples
    assert len(nusc.sensor) == 7
    assert len(nusc.lidarseg) == 2 * synth_config.samples
    assert {c["name"] for c in nusc.category} == set(NUSCENES_LIDARSEG_NAMES)
    assert nusc.sample_annotation, "the scenes must have annotated objects"
    for scene in nusc.scene:
        sds = _lidar_sds(nusc, scene)
        assert len(sds) == synth_config.scans_per_scene
        keys = [sd for sd in sds if sd["is_key_frame"]]
        assert len(keys) == synth_config.samples
        # nuScenes: a sweep belongs to the *next* keyframe's sample; 20 Hz spacing.
        for a, b in zip(sds[:-1], sds[1:]):
            assert b["timestamp"] - a["timestamp"] == 50_000
            if not a["is_key_frame"]:
                assert a["sample_token"] == b["sample_token"] or b["is_key_frame"]
        assert all(sd["filename"].startswith("sweeps/") for sd in sds if not sd["is_key_frame"])
    for cam in ("CAM_FRONT", "CAM_BACK_LEFT"):
        sd = nusc.get("sample_data", nusc.sample[1]["data"][cam])
        assert sd["width"] == 400 and sd["height"] == 225
        assert (synth_root / sd["filename"]).stat().st_size > 1000
        assert sd["prev"] == nusc.get("sample_data", nusc.sample[0]["data"][cam])["token"]
    for pose in nusc.ego_pose:
        assert pose["translation"][2] == 0.0
    splits = json.loads((synth_root / "synth_splits.json").read_text())
    assert splits == {"train": ["synth-0000"], "val": ["synth-0001"]}


def test_annotations_are_linked_across_keyframes(nusc: NuScenes) -> None:
    for inst in nusc.instance:
        ann = nusc.get("sample_annotation", inst["first_annotation_token"])
        n = 1
        while ann["next"]:
            nxt = nusc.get("sample_annotation", ann["next"])
            assert nxt["prev"] == ann["token"] and nxt["instance_token"] == inst["token"]
            assert nusc.get("sample", ann["sample_token"])["next"] == nxt["sample_token"]
            ann, n = nxt, n + 1
        assert ann["token"] == inst["last_annotation_token"] and n == inst["nbr_annotations"]
    vel = [nusc.box_velocity(a["token"]) for a in nusc.sample_annotation[:50]]
    assert np.isfinite(np.array(vel)).all()


def test_lidar_points_lie_on_the_analytic_surfaces(nusc: NuScenes, world, synth_config) -> None:
    tol = 3 * synth_config.lidar.range_noise + 1e-4
    for scene in nusc.scene:
        sds = _lidar_sds(nusc, scene)
        for sd in (sds[0], sds[4], sds[-1]):
            pts = _points(nusc, sd)
            assert len(pts) > 10_000
            glob = transform_points(_global_from_lidar(nusc, sd), pts[:, :3].astype(np.float64))
            dist = world.surface_distance(glob, sd["timestamp"])
            assert dist.max() < tol, f"{(dist > tol).sum()} points off the surfaces"
            ring = pts[:, 4]
            assert ring.min() >= 0 and ring.max() <= 31 and np.all(ring == np.round(ring))
            assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 255
            # The ego car's own returns are gone: nothing within its footprint.
            ego = transform_points(invert_transform(_global_from_lidar(nusc, sd)), pts[:, :3].astype(np.float64))
            assert not np.any((np.abs(ego[:, 0]) < 0.9) & (np.abs(ego[:, 1]) < 2.0) & (ego[:, 2] > -1.2))


def test_lidarseg_matches_points_and_world(nusc: NuScenes, world) -> None:
    for sample in nusc.sample[::3]:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        rec = nusc.get("lidarseg", sd["token"])
        labels = np.fromfile(Path(nusc.dataroot) / rec["filename"], dtype=np.uint8)
        pts = _points(nusc, sd)
        assert len(labels) == len(pts)
        glob = transform_points(_global_from_lidar(nusc, sd), pts[:, :3].astype(np.float64))
        cls = world.classify(glob, sd["timestamp"])
        # Only points within range noise of two surfaces (kerb edges) may disagree with the nearest one.
        assert (cls.label == labels).mean() > 0.995
        seen = set(np.unique(labels).tolist())
        for name in ("flat.driveable_surface", "flat.sidewalk", "static.manmade", "static.vegetation"):
            assert NUSCENES_LIDARSEG_NAMES.index(name) in seen


def test_object_points_lie_in_their_boxes_and_counts_match(nusc: NuScenes, world) -> None:
    checked = 0
    for sample in nusc.sample:
        sd_token = sample["data"]["LIDAR_TOP"]
        sd = nusc.get("sample_data", sd_token)
        pc = LidarPointCloud.from_file(str(Path(nusc.dataroot) / sd["filename"]))
        _, boxes, _ = nusc.get_sample_data(sd_token)
        by_instance = {}
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            inside = points_in_box(box, pc.points[:3])
            assert int(inside.sum()) == ann["num_lidar_pts"], box.name
            by_instance[ann["instance_token"]] = inside
        labels = np.fromfile(Path(nusc.dataroot) / nusc.get("lidarseg", sd_token)["filename"], dtype=np.uint8)
        glob = transform_points(_global_from_lidar(nusc, sd), pc.points[:3].T.astype(np.float64))
        cls = world.classify(glob, sd["timestamp"])
        obj = np.isin(labels, list(_OBJECT_LABELS))
        for inst in np.unique(cls.instance[obj]):
            assert inst in by_instance, "every LiDAR-visible agent is annotated"
            mine = obj & (cls.instance == inst)
            assert by_instance[inst][mine].all()
            checked += int(mine.sum())
    assert checked > 500


def test_get_boxes_on_sweeps_matches_the_analytic_motion(nusc: NuScenes, world) -> None:
    scene = nusc.scene[0]
    sw = world.scenes[0]
    sds = [sd for sd in _lidar_sds(nusc, scene) if not sd["is_key_frame"]]
    sd = sds[len(sds) // 2]
    t = sw.seconds(sd["timestamp"])
    by_token = {a.instance_token: a for a in sw.agents}
    boxes = nusc.get_boxes(sd["token"])
    assert boxes
    moving = 0
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        agent = by_token[ann["instance_token"]]
        if ann["prev"] == "":
            continue  # the devkit returns the next keyframe's box as is for new instances
        np.testing.assert_allclose(box.center, agent.center_at(np.array([t]))[0], atol=1e-6)
        moving += agent.moving
    assert moving > 0


def test_multisweep_aggregates_the_sweeps(nusc: NuScenes) -> None:
    sample = nusc.sample[3]
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
    assert pc.points.shape[0] == 4 and pc.points.shape[1] > 150_000
    assert np.unique(np.round(times, 3)).size == 10
    assert np.isclose(times.max(), 0.45)


def test_map_expansion_loads(synth_root: Path, nusc: NuScenes) -> None:
    from nuscenes.map_expansion.map_api import NuScenesMap

    log = nusc.get("log", nusc.scene[0]["log_token"])
    m = NuScenesMap(dataroot=str(synth_root), map_name=log["location"])
    sample = nusc.sample[0]
    pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
    x, y = pose["translation"][:2]
    recs = m.get_records_in_patch((x - 40, y - 40, x + 40, y + 40),
                                  ["road_divider", "lane_divider", "ped_crossing", "road_segment", "lane"])
    for layer in ("road_divider", "lane_divider", "ped_crossing", "road_segment", "lane"):
        assert recs[layer], layer
    geom = m.get_map_geom((x, y, 60, 30), 0.0, ["ped_crossing", "road_divider", "lane"])
    assert all(len(g) > 0 for _, g in geom)
    assert m.record_on_point(x, y, "drivable_area")
    lane = m.get_closest_lane(x, y, radius=5)
    assert lane and m.discretize_lanes([lane], 1.0)[lane]
    mask = nusc.get("map", log["map_token"])["mask"]
    assert mask.is_on_mask(x, y)[0]


def test_turn_scene_turns(nusc: NuScenes, synth_root: Path) -> None:
    from datatools.geometry import quaternion_to_yaw

    doc = json.loads((synth_root / "truth" / "world.json").read_text())
    turns = {s["name"]: s for s in doc["scenes"]}
    assert turns["synth-0001"]["turn"] == 1 and turns["synth-0000"]["turn"] == 0
    for scene in nusc.scene:
        first = nusc.get("sample", scene["first_sample_token"])
        last = nusc.get("sample", scene["last_sample_token"])
        yaws = [quaternion_to_yaw(nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
                                  ["rotation"]) for s in (first, last)]
        change = np.rad2deg(np.angle(np.exp(1j * (yaws[1] - yaws[0]))))
        if scene["name"] == "synth-0001":
            assert change > 60.0
        else:
            assert abs(change) < 1.0
