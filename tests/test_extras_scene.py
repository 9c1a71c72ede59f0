"""SceneExtras end to end: flags and reasons on the real data, and every group against the synthetic
world's analytic truth (agents' velocities and paths, ego poses and turns, map elements)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import binary_dilation
from shapely.geometry import LineString, Point, Polygon

from datatools.boxes import points_in_boxes
from datatools.classes import MAP_CLASSES, OCC_DYNAMIC, OCC_EMPTY
from datatools.geometry import transform_points, yaw_to_matrix
from datatools.grid import DEFAULT_GRID
from datatools.label_groups import LABEL_GROUPS
from datatools.nuscenes_source import NuScenesSource
from labels.extras import EXTRA_FLAGS, SceneExtras
from labels.trajectory import COMMAND_LEFT, COMMAND_STRAIGHT
from shards.schema import member_spec

SHARD_MEMBER = {g.stem: g.member for g in LABEL_GROUPS}
AGENT_CLASSES = (1, 8, *OCC_DYNAMIC)


def _check_schema(extras) -> None:
    """Every array conforms to the shard schema (dtype, shape) the shard writer checks."""
    from shards.schema import check_array

    occ = member_spec("occ.npz")
    for name, arr in extras.label_arrays.items():
        assert check_array(occ.array(name), arr, {}, DEFAULT_GRID) is None, name
    for stem, arrays in extras.files.items():
        spec = member_spec(SHARD_MEMBER[stem])
        dims: dict = {}
        assert [a.name for a in spec.arrays] == list(arrays), stem
        for name, arr in arrays.items():
            assert check_array(spec.array(name), arr, dims, DEFAULT_GRID) is None, (stem, name)
            assert arr.dtype != object


def _scan_grid(src, kf) -> np.ndarray:
    """A stand-in occupancy: the voxels holding the keyframe's own returns (class unknown, 255)."""
    pts = src.load_points(kf.lidar, "ego")[:, :3]
    pts = pts[np.abs(pts).max(axis=1) > 3.0]
    sem = np.full(DEFAULT_GRID.shape, OCC_EMPTY, np.uint8)
    idx = DEFAULT_GRID.voxelize(pts)
    sem[idx[:, 0], idx[:, 1], idx[:, 2]] = 255
    return sem


def _written(extras, folder):
    """The extras as the build writes them (atomic deterministic npz) and reads them back."""
    from datatools.atomic_io import write_npz_atomic
    from labels.extras import KeyframeExtras

    files = {}
    for stem, arrays in {"labels": extras.label_arrays, **extras.files}.items():
        write_npz_atomic(folder / f"{stem}.npz", arrays)
        with np.load(folder / f"{stem}.npz", allow_pickle=False) as z:
            files[stem] = {k: z[k] for k in z.files}
    return KeyframeExtras(files.pop("labels"), files, extras.flags, extras.reasons)


def test_real_sequence_flags_and_reasons(realdata_dir, tmp_path):
    src = NuScenesSource(realdata_dir / "nuscenes-sequence", "v1.0-mini")
    kfs = src.keyframes(src.scenes()[0])
    sems = [_scan_grid(src, k) for k in kfs]
    sems[5] = None  # a keyframe whose occupancy failed
    se = SceneExtras(src, kfs, sems, DEFAULT_GRID)
    first = se.keyframe(0)
    assert set(first.flags) == set(EXTRA_FLAGS)
    assert first.flags == {"mask_lidar": True, "mask_camera": False, "flow": True, "future_occupancy": True,
                           "detection": True, "motion": True, "planning": True, "map": False,
                           "camera_depth": False}
    assert first.reasons["mask_camera"] == "the sample has no camera" == first.reasons["camera_depth"]
    assert "no map expansion" in first.reasons["map"]
    assert set(first.reasons) == {f for f, v in first.flags.items() if not v}
    assert set(first.label_arrays) == {"mask_lidar", "flow"}  # no made-up camera mask
    assert set(first.files) == {"future", "trajectory", "agents"}  # no map file
    _check_schema(first)
    _check_schema(_written(first, tmp_path))  # what lands on disk conforms too (e.g. the 0-d command)
    assert first.files["future"]["future_valid"].tolist() == [1, 1, 1, 1, 0, 1]
    last = se.keyframe(len(kfs) - 1)
    for flag in ("future_occupancy", "planning", "motion"):
        assert not last.flags[flag] and "last keyframe" in last.reasons[flag]
    assert "future" not in last.files and "trajectory" in last.files
    gap = se.keyframe(5)
    assert not gap.flags["flow"] and gap.reasons["flow"] == "no occupancy for this keyframe"
    assert gap.flags["mask_lidar"] and gap.flags["planning"]
    _check_real_groups(src, kfs, sems, first)


def _check_real_groups(src, kfs, sems, ex) -> None:
    """The first keyframe's groups against what the dataset itself says (poses, boxes, the scan)."""
    e0 = kfs[0].ego_from_global
    # future: one warp per later keyframe with its relative ego pose; the keyframe without occupancy
    # is an identity pose, no token and an all-ignore grid
    fut = ex.files["future"]
    assert fut["future_semantics"].shape == (6, *DEFAULT_GRID.shape)
    assert fut["future_tokens"].tolist() == [k.token for k in kfs[1:5]] + ["", kfs[6].token]
    for k in (0, 1, 2, 3, 5):
        np.testing.assert_allclose(fut["future_ego_from_ego"][k], e0 @ kfs[k + 1].global_from_ego, atol=1e-5)
        warped = fut["future_semantics"][k]
        assert 0.5 * (sems[k + 1] == 255).sum() < (warped == 255).sum() < 1.5 * (sems[k + 1] == 255).sum()
        # the warp is the later keyframe's grid moved into this frame: its voxels lie on that
        # keyframe's returns mapped here (within a voxel)
        pts = src.load_points(kfs[k + 1].lidar, "ego")[:, :3]
        here = transform_points(e0 @ kfs[k + 1].global_from_ego, pts[np.abs(pts).max(axis=1) > 3.0])
        hit = np.zeros(DEFAULT_GRID.shape, bool)
        idx = DEFAULT_GRID.voxelize(here)
        hit[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        assert binary_dilation(hit, np.ones((3, 3, 3), bool))[warped == 255].mean() > 0.9
    np.testing.assert_array_equal(fut["future_ego_from_ego"][4], np.eye(4))
    assert not fut["future_semantics"][4].any()
    # trajectory: the next 6 keyframes' LiDAR origins in this ego frame, all valid (11 keyframes)
    traj = ex.files["trajectory"]
    assert traj["ego_future"].shape == (6, 3) and traj["ego_future_valid"].tolist() == [1] * 6
    assert traj["ego_history_valid"].sum() == 0                # the first keyframe has no past
    for k in range(1, 7):
        origin = (e0 @ kfs[k].global_from_ego @ kfs[k].ego_from_lidar)[:3, 3]
        np.testing.assert_allclose(traj["ego_future"][k - 1, :2], origin[:2], atol=1e-3)
    # agents: one row per annotated box, centred where the annotation is, and a future point for each
    # later keyframe that annotates the same instance
    now = src.annotations(kfs[0].lidar, e0)
    ag = ex.files["agents"]
    assert len(now) > 10 and ag["boxes"].shape == (len(now), 7)
    assert ag["instance"].tolist() == [str(t) for t in now.boxes.instance]
    np.testing.assert_allclose(ag["boxes"][:, :3], now.boxes.center, atol=1e-3)
    mine = set(ag["instance"].tolist())
    later = [{str(t) for t in src.annotations(kfs[k].lidar, e0).boxes.instance} for k in range(1, 7)]
    assert ag["future_valid"].sum(axis=0).tolist() == [len(mine & s) for s in later]
    # flow: zero on the voxels outside every annotated box (nothing else moves), non-zero in some boxes
    flow = ex.label_arrays["flow"].astype(np.float32)
    occ = np.argwhere(sems[0] != OCC_EMPTY)
    owner = points_in_boxes(DEFAULT_GRID.index_to_center(occ), now.boxes.center, now.boxes.size + 1.0, now.boxes.yaw)
    outside = tuple(occ[owner < 0].T)
    assert len(occ[owner < 0]) > 1000 and not flow[outside].any()
    assert (np.abs(np.nan_to_num(flow)).max(axis=-1) > 0.05).sum() > 50
    # mask_lidar: the voxels holding the scan's own returns are observed, and not everything is
    lid = ex.label_arrays["mask_lidar"]
    assert lid[sems[0] == 255].mean() > 0.95 and 0.02 < lid.mean() < 0.9


def test_real_keyframe_has_camera_mask_but_no_motion(realdata_dir):
    src = NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-mini")
    kfs = src.keyframes(src.scenes()[0])
    ex = SceneExtras(src, kfs, [_scan_grid(src, kfs[0])], DEFAULT_GRID).keyframe(0)
    assert ex.flags["mask_camera"] and ex.label_arrays["mask_camera"].sum() > 10_000
    # one annotated sample: no next annotation, no velocity -> no flow label rather than zeros
    assert not ex.flags["flow"] and "motion estimate" in ex.reasons["flow"]
    assert ex.flags["detection"] and not ex.flags["motion"] and not ex.flags["planning"]
    assert np.isnan(ex.files["trajectory"]["ego_velocity"]).all()  # a single pose: velocity unknown
    _check_schema(ex)


@pytest.fixture(scope="module")
def synth(synth_root):
    src = NuScenesSource(synth_root, "v1.0-synth")
    world = json.loads((synth_root / "truth" / "world.json").read_text())
    out = {}
    for scene in src.scenes():
        kfs = src.keyframes(scene)
        truth = [np.load(synth_root / "truth" / scene.name / f"{k.token}.npz") for k in kfs]
        sems = [t["semantics"] for t in truth]
        se = SceneExtras(src, kfs, sems, DEFAULT_GRID)
        desc = next(s for s in world["scenes"] if s["name"] == scene.name)
        out[scene.name] = (kfs, truth, [se.keyframe(i) for i in range(len(kfs))], desc)
    return out, world


@pytest.mark.slow
def test_synthetic_flags_schema_and_masks(synth):
    scenes, _ = synth
    for kfs, truth, extras, _ in scenes.values():
        for i, ex in enumerate(extras):
            last = i == len(kfs) - 1
            want = {f: True for f in EXTRA_FLAGS}
            if last:
                want.update(future_occupancy=False, planning=False, motion=False)
            assert ex.flags == want, (i, ex.reasons)
            _check_schema(ex)
        cam = extras[0].label_arrays["mask_camera"]
        lid = extras[0].label_arrays["mask_lidar"]
        occ = truth[0]["semantics"] != OCC_EMPTY
        r = np.linalg.norm(DEFAULT_GRID.voxel_centers()[..., :2], axis=-1)
        ring = occ & (r > 6.0) & (r < 20.0)
        # cameras and LiDAR see most occupied surface a few metres out, and nothing below the ground
        # (58 % for the cameras on the first keyframe since the ego's lane and speed vary per scene)
        assert cam[ring].mean() > 0.55 and lid[ring].mean() > 0.5
        ground = DEFAULT_GRID.points_to_index(np.zeros((1, 3)))[0, 2]  # the road's layer
        assert not cam[:, :, :ground].any() and not lid[:, :, :ground].any()
        assert cam.sum() > 50_000 and lid.sum() > 20_000


@pytest.mark.slow
def test_synthetic_flow_is_the_analytic_velocity_times_half_a_second(synth, synth_root):
    scenes, _ = synth
    src = NuScenesSource(synth_root, "v1.0-synth")

    def se_boxes(kf):
        return src.annotations(kf.lidar, kf.ego_from_global).boxes

    for kfs, truth, extras, desc in scenes.values():
        for i in (0, len(kfs) - 1):
            flow = extras[i].label_arrays["flow"].astype(np.float64)
            tflow = truth[i]["flow"].astype(np.float64)
            moving = np.linalg.norm(tflow, axis=-1) > 0
            assert moving.sum() > 200
            r = kfs[i].ego_from_global[:3, :3]
            speeds = {tuple(np.round(r @ np.asarray(a["velocity"]) * 0.5, 6)) for a in desc["agents"] if a["moving"]}
            mine = np.isfinite(flow[..., 0]) & (np.linalg.norm(np.nan_to_num(flow), axis=-1) > 0)
            # each labelled voxel moves with one of the agents: velocity (rotated into ego) x 0.5 s
            got = flow[mine]
            best = np.min([np.abs(got - np.asarray(v)).max(axis=1) for v in speeds], axis=0)
            assert best.max() < 5e-3
            np.testing.assert_allclose(flow[moving & mine], tflow[moving & mine], atol=5e-3)
            # the truth also moves agents nobody annotated at this keyframe (out of range, hidden):
            # coverage is counted over the voxels of annotated boxes
            boxes = se_boxes(kfs[i])
            idx = np.argwhere(moving)
            inside = points_in_boxes(DEFAULT_GRID.index_to_center(idx), boxes.center, boxes.size + 1.0, boxes.yaw) >= 0
            annotated = np.zeros_like(moving)
            annotated[tuple(idx[inside].T)] = True
            assert annotated.sum() > 200
            assert (annotated & mine).sum() >= 0.95 * annotated.sum()
            static = truth[i]["semantics"] != OCC_EMPTY
            static &= ~np.isin(truth[i]["semantics"], AGENT_CLASSES)
            assert not np.any(flow[static])


@pytest.mark.slow
def test_synthetic_future_reproduces_the_static_scene_within_one_voxel(synth):
    scenes, _ = synth
    kfs, truth, extras, _ = scenes["synth-0001"]  # the turning drive
    fut = extras[0].files["future"]
    cur = truth[0]["semantics"]
    ball = np.ones((3, 3, 3), bool)
    agents_now = np.isin(cur, AGENT_CLASSES)
    for k in np.flatnonzero(fut["future_valid"]):
        warped = fut["future_semantics"][k]
        known = warped != 0
        moving = binary_dilation(agents_now | np.isin(warped, AGENT_CLASSES), ball, iterations=2)
        w_static = known & (warped != OCC_EMPTY) & ~moving
        c_static = (cur != OCC_EMPTY) & ~moving & ~binary_dilation(~known, ball)
        assert np.all(binary_dilation(cur != OCC_EMPTY, ball)[w_static])
        assert np.all(binary_dilation(known & (warped != OCC_EMPTY), ball)[c_static])
        np.testing.assert_allclose(fut["future_ego_from_ego"][k], kfs[0].ego_from_global @ kfs[k + 1].global_from_ego)


@pytest.mark.slow
def test_synthetic_turn_command_and_waypoints_follow_the_ego_path(synth):
    from datatools.synth.lidar import ego_from_lidar

    scenes, _ = synth
    lidar = ego_from_lidar()[:3, 3]
    for name, want in (("synth-0000", COMMAND_STRAIGHT), ("synth-0001", COMMAND_LEFT)):
        kfs, _, extras, desc = scenes[name]
        traj = extras[0].files["trajectory"]
        assert int(traj["command"]) == want
        assert desc["turn"] == (1 if want == COMMAND_LEFT else 0)
        ego = desc["ego"]
        g0 = np.eye(4)
        g0[:3, :3] = yaw_to_matrix(ego[0]["yaw"])
        g0[:3, 3] = ego[0]["translation"]
        inv = np.linalg.inv(g0)
        for k in range(1, len(kfs)):
            gk = yaw_to_matrix(ego[k]["yaw"]) @ lidar + np.asarray(ego[k]["translation"])
            expected = inv[:3, :3] @ gk + inv[:3, 3]
            np.testing.assert_allclose(traj["ego_future"][k - 1, :2], expected[:2], atol=1e-3)
        speed = np.linalg.norm(ego[0]["velocity"][:2])
        assert np.linalg.norm(traj["ego_velocity"][:2]) == pytest.approx(speed, rel=0.05)


@pytest.mark.slow
def test_synthetic_agent_futures_follow_the_agents_paths(synth):
    scenes, _ = synth
    checked = 0
    for kfs, _, extras, desc in scenes.values():
        ag = extras[0].files["agents"]
        row = {t: i for i, t in enumerate(ag["instance"])}
        e = kfs[0].ego_from_global
        for a in desc["agents"]:
            if a["instance_token"] not in row:
                assert not a["keyframes"][0]["annotated"]
                continue
            i = row[a["instance_token"]]
            for k in range(1, len(kfs)):
                step = a["keyframes"][k]
                assert ag["future_valid"][i, k - 1] == int(step["annotated"])
                if step["annotated"]:
                    c = e[:3, :3] @ np.asarray(step["center"]) + e[:3, 3]
                    np.testing.assert_allclose(ag["future"][i, k - 1], c[:2], atol=1e-3)
                    checked += 1
    assert checked > 50


@pytest.mark.slow
def test_synthetic_map_dividers_and_crossings_come_back_where_the_generator_put_them(synth):
    scenes, world = synth
    div, ped = MAP_CLASSES.index("divider"), MAP_CLASSES.index("ped_crossing")
    for kfs, _, extras, _ in scenes.values():
        m = extras[0].files["map"]
        e = kfs[0].ego_from_global

        def to_ego(pts, e=e):
            return np.asarray(pts, float) @ e[:2, :2].T + e[:2, 3]

        dividers = [LineString(to_ego(p)) for p in world["map"]["road_dividers"] + world["map"]["lane_dividers"]]
        crossings = [Polygon(to_ego(p)) for p in world["map"]["ped_crossings"]]
        patch = Polygon([(-30, -15), (30, -15), (30, 15), (-30, 15)])
        # (a 20-point crossing contour cuts the rectangle's corners by up to about 0.4 m)
        for label, shapes, tol in ((div, dividers, 1e-3), (ped, [c.exterior for c in crossings], 0.5)):
            mine = m["polylines"][m["labels"] == label]
            assert len(mine) > 0
            for poly in mine:  # every resampled point lies on one of the generator's elements
                d = min(max(s.distance(Point(q)) for q in poly) for s in shapes)
                assert d < 1e-3
            # and every element reaching well into the patch is there
            for s in shapes:
                inside = s.intersection(patch)
                if inside.length > 2.0:
                    probe = inside.interpolate(0.5, normalized=True)
                    assert min(LineString(p).distance(probe) for p in mine) < tol


@pytest.mark.parametrize("content", ["{not json", '{"version": "1.0"}', '{"version": "1.3", "canvas_edge": [1, 1]}'])
def test_an_unreadable_map_expansion_clears_the_map_flag_and_the_rest_is_built(realdata_dir, tmp_path, content):
    import shutil

    root = tmp_path / "dataroot"
    shutil.copytree(realdata_dir / "nuscenes-keyframe", root)
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / "singapore-onenorth.json").write_text(content)
    src = NuScenesSource(root, "v1.0-mini")
    kfs = src.keyframes(src.scenes()[0])
    se = SceneExtras(src, kfs, [_scan_grid(src, kfs[0])], DEFAULT_GRID)
    ex = se.keyframe(0)
    assert not ex.flags["map"] and ex.reasons["map"].startswith("map expansion unreadable")
    assert "map" not in ex.files
    assert [p.kind for p in se.problems] == ["bad_map"] and se.problems[0].action == "degraded"
    assert ex.flags["mask_lidar"] and ex.flags["mask_camera"] and ex.flags["detection"]
