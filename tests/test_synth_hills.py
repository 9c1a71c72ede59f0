"""The hilly synthetic world: the level world tilted as a whole, recorded as nuScenes records it
(ego poses with the true pitch and roll and translation z = 0, boxes consistent with those poses)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes

from datatools.boxes import points_in_boxes_mask
from datatools.geometry import quaternion_to_yaw, transform_from_pose, transform_points
from datatools.synth import SynthConfig, generate

VERSION = "v1.0-synth"
GRADE = 4.0


def _config(grade: float) -> SynthConfig:
    return SynthConfig(scenes=1, samples=4, sweeps_per_keyframe=1, seed=5, cameras=False, turn_scenes=(),
                       grade_deg=grade)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    out = {}
    for grade in (0.0, GRADE):
        root = tmp_path_factory.mktemp("hills") / f"g{grade}"
        generate(_config(grade), root, progress=False)
        out[grade] = root
    return out


def test_hilly_poses_have_zero_z_and_the_true_pitch_while_the_ego_climbs(worlds) -> None:
    root = worlds[GRADE]
    nusc = NuScenes(VERSION, str(root), verbose=False)
    ups = []
    for pose in nusc.ego_pose:
        assert pose["translation"][2] == 0.0
        ups.append(transform_from_pose(pose["rotation"], [0, 0, 0])[:3, 2])
    tilt = np.rad2deg(np.arccos(np.clip(np.array(ups)[:, 2], -1, 1)))
    # the ground plane z = tan(g) (x + y) has a normal tilted by atan(sqrt 2 tan g)
    np.testing.assert_allclose(tilt, np.rad2deg(np.arctan(np.sqrt(2) * np.tan(np.deg2rad(GRADE)))), atol=1e-6)
    ego = json.loads((root / "truth" / "world.json").read_text())["scenes"][0]["ego"]
    xy = np.array([e["translation"][:2] for e in ego])
    z = np.array([e["translation"][2] for e in ego])
    travelled = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    np.testing.assert_allclose(np.abs(np.diff(z)), travelled * np.tan(np.deg2rad(GRADE)), rtol=1e-2)  # about the grade
    assert abs(z[-1] - z[0]) > 0.5


def test_hilly_sensor_data_and_truth_are_the_level_worlds(worlds) -> None:
    """Tilting the whole world changes no relative geometry: the scans (sensor frame) and the truth
    (ego frame) are byte-identical to the level world's."""
    for rel in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP", "truth/synth-0000"):
        flat = sorted((worlds[0.0] / rel).iterdir())
        hill = sorted((worlds[GRADE] / rel).iterdir())
        assert [p.name for p in flat] == [p.name for p in hill] and flat
        for a, b in zip(flat, hill):
            assert a.read_bytes() == b.read_bytes(), a.name


def test_hilly_boxes_hold_their_points_through_the_recorded_pose(worlds) -> None:
    """As in nuScenes, a box seen through its keyframe's z = 0 pose sits on the points of that scan:
    its annotated z is the true one lowered by the ego's height (a parked object's annotated z
    therefore changes along a climb)."""
    nusc = NuScenes(VERSION, str(worlds[GRADE]), verbose=False)
    got = want = 0
    static_z: dict[str, list[float]] = {}
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        g = transform_from_pose(pose["rotation"], pose["translation"]) @ transform_from_pose(cs["rotation"],
                                                                                              cs["translation"])
        pts = np.fromfile(worlds[GRADE] / sd["filename"], np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
        pg = transform_points(g, pts)
        for tok in sample["anns"]:
            ann = nusc.get("sample_annotation", tok)
            w, length, h = ann["size"]
            inside = points_in_boxes_mask(pg, np.array([ann["translation"]]), np.array([[length, w, h]]),
                                          np.array([quaternion_to_yaw(ann["rotation"])]))[:, 0]
            got += int(inside.sum())
            want += ann["num_lidar_pts"]
            static_z.setdefault(ann["instance_token"], []).append(ann["translation"][2])
    assert want > 100 and got >= 0.9 * want
    spread = [max(v) - min(v) for v in static_z.values() if len(v) == len(nusc.sample)]
    assert spread and max(spread) > 0.5
