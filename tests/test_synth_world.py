"""The synthetic world beyond the devkit: analytic truth, camera/LiDAR consistency, determinism,
the no-lidarseg option, the CLI and the benchmark preset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes

from datatools.classes import OCC_DYNAMIC, OCC_EMPTY, lidarseg_to_occ
from datatools.geometry import invert_transform, transform_from_pose, transform_points
from datatools.grid import DEFAULT_GRID
from datatools.synth import NUSCENES_SIZED, SynthConfig, build_world, generate
from datatools.synth.cameras import CAMERAS, render

VERSION = "v1.0-synth"
_TINY = SynthConfig(scenes=1, samples=2, sweeps_per_keyframe=1, image_size=(64, 36), seed=3, val_scenes=0)


@pytest.fixture(scope="module")
def nusc(synth_root: Path) -> NuScenes:
    return NuScenes(version=VERSION, dataroot=str(synth_root), verbose=False)


@pytest.fixture(scope="module")
def world(synth_config):
    return build_world(synth_config)


def _pose(nusc: NuScenes, sd: dict, table: str, field: str) -> np.ndarray:
    rec = nusc.get(table, sd[field])
    return transform_from_pose(rec["rotation"], rec["translation"])


def _keyframe(nusc: NuScenes, sample: dict):
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pts = np.fromfile(Path(nusc.dataroot) / sd["filename"], np.float32).reshape(-1, 5)
    labels = np.fromfile(Path(nusc.dataroot) / nusc.get("lidarseg", sd["token"])["filename"], np.uint8)
    return sd, pts, labels


def test_truth_holds_every_lidar_point(nusc: NuScenes, synth_root: Path) -> None:
    for sample in nusc.sample[::4]:
        sd, pts, labels = _keyframe(nusc, sample)
        ego = transform_points(_pose(nusc, sd, "calibrated_sensor", "calibrated_sensor_token"), pts[:, :3].astype(float))
        scene = nusc.get("scene", sample["scene_token"])
        with np.load(synth_root / "truth" / scene["name"] / f"{sample['token']}.npz", allow_pickle=False) as z:
            sem, flow = z["semantics"], z["flow"]
        assert sem.shape == DEFAULT_GRID.shape and sem.dtype == np.uint8
        assert flow.shape == (*DEFAULT_GRID.shape, 3) and flow.dtype == np.float32
        idx = DEFAULT_GRID.points_to_index(ego)
        ok = DEFAULT_GRID.valid_index(idx)
        at = sem[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
        # Every LiDAR return lies on a surface, so its voxel is occupied in the truth (but for the few that
        # range noise pushes across a voxel face) ...
        assert (at != OCC_EMPTY).mean() > 0.995, (at == OCC_EMPTY).mean()
        # ... and mostly with the point's class (kerbs and ground under feet go to the higher-priority class).
        assert (at == lidarseg_to_occ(labels[ok])).mean() > 0.9
        # The whole ground is one voxel layer, [-0.25, 0.25) m: the road plane is at z = 0.
        assert np.all(sem[:, :, 6] != OCC_EMPTY)
        assert sem[100, 100, 6] == 11  # driveable surface under the ego
        moving = np.linalg.norm(flow, axis=-1) > 0
        assert moving.any() and np.isin(sem[moving], OCC_DYNAMIC).all()


def test_truth_flow_is_the_agent_motion(nusc: NuScenes, synth_root: Path, world) -> None:
    sc = world.scenes[0]
    k = 2
    ts = int(sc.keyframe_timestamps()[k])
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    for _ in range(k):
        sample = nusc.get("sample", sample["next"])
    with np.load(synth_root / "truth" / sc.name / f"{sample['token']}.npz") as z:
        sem, flow = z["semantics"], z["flow"]
    ego_from_global = invert_transform(world.global_from_ego(sc, ts))
    checked = 0
    for agent in sc.agents:
        c = transform_points(ego_from_global, agent.center_at(np.array([sc.seconds(ts)])))[0]
        i = DEFAULT_GRID.points_to_index(c[None])[0]
        if not agent.moving or not DEFAULT_GRID.valid_index(i[None])[0] or np.abs(c[:2]).max() > 45:
            continue
        lo, hi = np.maximum(i - 1, 0), i + 2
        block_sem = sem[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        block_flow = flow[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]][block_sem == sem[tuple(i)]]
        if sem[tuple(i)] == OCC_EMPTY or len(block_flow) == 0:
            continue
        expected = ego_from_global[:3, :3] @ agent.velocity * 0.5
        np.testing.assert_allclose(block_flow[np.linalg.norm(block_flow - expected, axis=1).argmin()], expected,
                                   atol=1e-5)
        checked += 1
    assert checked > 0


def test_images_are_consistent_with_the_lidar(nusc: NuScenes, world) -> None:
    sc = world.scenes[0]
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sample = nusc.get("sample", sample["next"])
    sd, pts, labels = _keyframe(nusc, sample)
    global_pts = transform_points(_pose(nusc, sd, "ego_pose", "ego_pose_token")
                                  @ _pose(nusc, sd, "calibrated_sensor", "calibrated_sensor_token"), pts[:, :3].astype(float))
    cls = world.classify(global_pts, sd["timestamp"])
    static = cls.instance == ""
    for cam in (CAMERAS[0], CAMERAS[4]):
        csd = nusc.get("sample_data", sample["data"][cam.channel])
        jpg = cv2.cvtColor(cv2.imread(str(Path(nusc.dataroot) / csd["filename"])), cv2.COLOR_BGR2RGB)
        assert jpg.shape == (csd["height"], csd["width"], 3)
        r = render(world, sc, cam, sd["timestamp"], (csd["width"], csd["height"]))
        assert r.timestamp == csd["timestamp"]
        assert np.abs(jpg.astype(int) - r.image.astype(int)).mean() < 6
        # Project with the stored calibration, exactly as a consumer of the dataroot would.
        cam_from_global = invert_transform(_pose(nusc, csd, "ego_pose", "ego_pose_token")
                                           @ _pose(nusc, csd, "calibrated_sensor", "calibrated_sensor_token"))
        pc = transform_points(cam_from_global, global_pts)
        k = np.array(nusc.get("calibrated_sensor", csd["calibrated_sensor_token"])["camera_intrinsic"])
        front = pc[:, 2] > 1.0
        uv = (pc[front] @ k.T)[:, :2] / pc[front, 2:3]
        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (col >= 0) & (col < csd["width"]) & (row >= 0) & (row < csd["height"])
        assert inside.sum() > 500
        z = pc[front][inside, 2]
        dz = np.abs(r.depth[row[inside], col[inside]] - z)
        still = static[front][inside]
        # Static surfaces: same depth wherever the camera sees what the LiDAR saw (parallax hides a few;
        # the pixel the point falls in spans a depth range that grows with distance at grazing angles).
        assert np.median(dz[still] / z[still]) < 0.01 and (dz[still] < 0.1 * z[still] + 0.05).mean() > 0.8
        owners = {a.instance_token: i for i, a in enumerate(sc.agents)}
        obj = ~still
        if obj.sum() > 20:
            want = np.array([owners[t] for t in cls.instance[front][inside][obj]])
            assert (r.owner[row[inside][obj], col[inside][obj]] == want).mean() > 0.6


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate(_TINY, a, progress=False)
    generate(_TINY, b, progress=False)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 30
    assert sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file()) == files
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    generate(dataclasses.replace(_TINY, seed=4, cameras=False), c, progress=False)
    pcd = sorted((c / "samples" / "LIDAR_TOP").iterdir())[0]
    mine = sorted((a / "samples" / "LIDAR_TOP").iterdir())[0]
    assert pcd.read_bytes() != mine.read_bytes()
    with pytest.raises(Exception, match="not empty"):
        generate(_TINY, a, progress=False)


def test_scenes_without_lidarseg(tmp_path: Path) -> None:
    cfg = dataclasses.replace(_TINY, scenes=2, cameras=False, no_lidarseg_scenes=(0,), val_scenes=1)
    generate(cfg, tmp_path / "partial", progress=False)
    nusc = NuScenes(version=VERSION, dataroot=str(tmp_path / "partial"), verbose=False)
    with_seg = {nusc.get("sample", nusc.get("sample_data", r["sample_data_token"])["sample_token"])["scene_token"]
                for r in nusc.lidarseg}
    names = {nusc.get("scene", t)["name"] for t in with_seg}
    assert names == {"synth-0001"} and len(nusc.lidarseg) == 2
    doc = json.loads((tmp_path / "partial" / "truth" / "world.json").read_text())
    assert [s["lidarseg"] for s in doc["scenes"]] == [False, True]
    none = dataclasses.replace(cfg, no_lidarseg_scenes=(0, 1))
    generate(none, tmp_path / "none", progress=False)
    assert not (tmp_path / "none" / VERSION / "lidarseg.json").exists()
    assert not hasattr(NuScenes(version=VERSION, dataroot=str(tmp_path / "none"), verbose=False), "lidarseg")


def test_cli_writes_a_dataroot(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.data import app

    out = tmp_path / "cli"
    args = ["synth", "--out", str(out), "--scenes", "2", "--samples", "2", "--sweeps-per-keyframe", "1",
            "--image-size", "48x27", "--no-lidarseg-scenes", "synth-0000", "--seed", "5", "--no-truth"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "2 scenes, 4 keyframes, 2 sweeps" in res.output
    assert len(list((out / "lidarseg" / VERSION).iterdir())) == 2 and not (out / "truth").exists()
    assert json.loads((out / "synth_splits.json").read_text()) == {"train": ["synth-0000"], "val": ["synth-0001"]}
    held = tmp_path / "held"
    res = CliRunner().invoke(app, ["synth", "--out", str(held), "--scenes", "3", "--samples", "2",
                                   "--sweeps-per-keyframe", "0", "--image-size", "48x27", "--no-truth",
                                   "--no-cameras", "--val-scenes", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads((held / "synth_splits.json").read_text())["val"] == ["synth-0001", "synth-0002"]
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 1 and "not empty" in again.output
    bad = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "x"), "--image-size", "big"])
    assert bad.exit_code != 0


def test_nuscenes_sized_preset_scan() -> None:
    from datatools.synth.lidar import scan

    assert NUSCENES_SIZED.samples == 40 and NUSCENES_SIZED.sweeps_per_keyframe == 9
    w = build_world(NUSCENES_SIZED)
    sc = w.scenes[0]
    assert sc.turn != 0 and len(sc.scan_timestamps()) == 40 + 39 * 9
    n = len(scan(w, sc, int(sc.scan_timestamps()[200]), np.random.default_rng(0)).points)
    assert 30_000 < n < 40_000
