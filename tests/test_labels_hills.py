"""Height-consistent aggregation on a hill: the synthetic world on a 4 degree grade, recorded as
nuScenes records it (ego poses with z = 0 and the true pitch and roll), and the real sequence."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from datatools.nuscenes_source import NuScenesSource
from datatools.synth import SynthConfig, generate
from labels.aggregate import aggregate_scene
from labels.config import OccConfig
from labels.heights import HeightConfig, ground_cells, pitch_step, recover_heights
from labels.occupancy import label_keyframe
from labels.quality import QualityCounts, count_labels
from labels.semantics import static_labels
from labels.surface import surfaces

VERSION = "v1.0-synth"
FAST = OccConfig(static_cell=1.0, static_downsample=0.4, object_cell=0.4)
AS_GIVEN = dataclasses.replace(FAST, heights=HeightConfig(recover=False))
DRIVEABLE = 11


def _world(root, grade: float):
    generate(SynthConfig(scenes=1, samples=6, sweeps_per_keyframe=3, seed=0, cameras=False, turn_scenes=(),
                         grade_deg=grade), root, progress=False)
    return root


@pytest.fixture(scope="module")
def hill(tmp_path_factory):
    return _world(tmp_path_factory.mktemp("hill") / "root", 4.0)


def _label(root, config: OccConfig):
    src = NuScenesSource(root, VERSION)
    scene = src.scenes()[0]
    agg = aggregate_scene(src, scene, config)
    static = static_labels(agg, config)
    grids, truths = [], []
    for surface in surfaces(agg, config):
        grids.append(label_keyframe(surface, static, config))
        truths.append(np.load(root / "truth" / scene.name / f"{surface.keyframe.keyframe.token}.npz")["semantics"])
    return agg, grids, truths


def _thick_road_share(grids) -> float:
    """Share of the (x, y) columns holding driveable surface whose road spans three or more layers."""
    thick = cols = 0
    for g in grids:
        n = (g == DRIVEABLE).sum(axis=2)
        thick += int((n >= 3).sum())
        cols += int((n > 0).sum())
    return thick / max(cols, 1)


@pytest.mark.slow
def test_road_on_a_hill_lies_in_one_or_two_layers(hill) -> None:
    _, as_given, _ = _label(hill, AS_GIVEN)
    _, fixed, _ = _label(hill, FAST)
    assert _thick_road_share(as_given) > 0.2  # the poses as given stack the road in many layers
    assert _thick_road_share(fixed) < 0.01


@pytest.mark.slow
def test_recovered_heights_follow_the_true_climb_and_move_the_boxes(hill) -> None:
    agg, _, _ = _label(hill, FAST)
    ego = json.loads((hill / "truth" / "world.json").read_text())["scenes"][0]["ego"]
    true_z = np.array([e["translation"][2] for e in ego])
    got = np.array([agg.heights.at(kb.keyframe.lidar.timestamp) for kb in agg.keyframes])
    assert abs(true_z[-1] - true_z[0]) > 1.0
    np.testing.assert_allclose(got, true_z - true_z[0], atol=0.05)
    assert agg.heights.registered[1:].all()
    # every keyframe's pose and boxes carry the correction; a parked object keeps its height
    for kb, dz in zip(agg.keyframes, got):
        assert kb.keyframe.global_from_ego[2, 3] == pytest.approx(dz)
    src = NuScenesSource(hill, VERSION)
    raw = {kb.keyframe.token: src.annotations(kb.keyframe.lidar, "global").boxes for kb in agg.keyframes}
    for kb in agg.keyframes:
        np.testing.assert_allclose(kb.boxes.center[:, 2] - raw[kb.keyframe.token].center[:, 2],
                                   agg.heights.at(kb.keyframe.lidar.timestamp))


def test_faithful_mode_keeps_the_poses_as_given(hill) -> None:
    src = NuScenesSource(hill, VERSION)
    agg = aggregate_scene(src, src.scenes()[0], dataclasses.replace(FAST, mode="faithful"))
    assert not agg.heights.dz.any()
    assert all(kb.keyframe.global_from_ego[2, 3] == 0.0 for kb in agg.keyframes)


def test_pitch_integration_gives_the_grade_times_the_distance() -> None:
    pitch = np.deg2rad(4.0)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(pitch), 0, -np.sin(pitch)], [0, 1, 0], [np.sin(pitch), 0, np.cos(pitch)]]  # nose up
    nxt = pose.copy()
    nxt[:3, 3] = [10.0, 0.0, 0.0]
    assert pitch_step(pose, nxt) == pytest.approx(10.0 * np.tan(pitch))


@pytest.mark.slow
def test_hill_labels_are_as_good_as_the_level_worlds(hill, tmp_path) -> None:
    flat = _world(tmp_path / "flat", 0.0)
    scores = {}
    for name, root in (("flat", flat), ("hill", hill)):
        _, grids, truths = _label(root, FAST)
        counts = QualityCounts.zero()
        for g, t in zip(grids, truths):
            counts = counts + count_labels(g, t)
        scores[name] = counts.score()
    assert scores["hill"].iou >= scores["flat"].iou - 0.02
    assert scores["hill"].miou >= scores["flat"].miou - 0.02


@pytest.mark.slow
def test_real_sequence_road_in_one_or_two_layers(realdata_dir) -> None:
    """On the real sequence the recovered heights keep the road thin (poses as given: half the road
    columns span three or more layers), and the ego-frame grid holds what stands 3.25-4.75 m above
    the road (tree crowns, walls: the former [-5, 3] grid cut it)."""
    src = NuScenesSource(realdata_dir / "nuscenes-sequence", "v1.0-mini")
    config = OccConfig(static_cell=1.0, static_downsample=0.4, object_cell=0.4)
    scene = src.scenes()[0]
    agg = aggregate_scene(src, scene, config)
    static = static_labels(agg, config)
    grids = [label_keyframe(s, static, config) for s in surfaces(agg, config, agg.keyframes[::5])]
    assert _thick_road_share(grids) < 0.05
    top = config.grid.points_to_index(np.array([[0.0, 0.0, 3.25]]))[0, 2]
    high = np.concatenate([g[:, :, top:].ravel() for g in grids])
    assert np.isin(high, [15, 16]).sum() > 100  # manmade and vegetation above 3.25 m


def _pitched(x: float, pitch: float) -> np.ndarray:
    """Recorded pose at ``x`` along global x: rotation pitched nose-up by ``pitch``, z = 0."""
    pose = np.eye(4)
    c, s = np.cos(pitch), np.sin(pitch)
    pose[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]
    pose[0, 3] = x
    return pose


def test_ground_registration_reads_the_road_not_a_braking_pitch() -> None:
    """A straight 3 degree climb; at some scans the body pitches a further degree (braking or
    accelerating). Registering the ground recovers the true heights; integrating the pitch would
    take the body's pitch for grade."""
    grade, extra = np.deg2rad(3.0), np.deg2rad(1.0)
    xs = np.arange(0.0, 20.0, 0.5)
    body = np.where((np.arange(len(xs)) // 8) % 2 == 1, extra, 0.0)
    poses = np.array([_pitched(x, grade + b) for x, b in zip(xs, body)])
    true_z = xs * np.tan(grade)
    rng = np.random.default_rng(0)
    cells = []
    for x, z in zip(xs, true_z):
        gx, gy = rng.uniform(-20, 20, 4000) + x, rng.uniform(-20, 20, 4000)
        pts = np.stack([gx, gy, gx * np.tan(grade) - z + rng.normal(0, 0.01, 4000)], axis=1)  # as recorded
        cells.append(ground_cells(pts, poses[len(cells)], HeightConfig()))
    times = (np.arange(len(xs)) * 50_000).astype(np.int64)
    registered = recover_heights(poses, times, cells, HeightConfig())
    integrated = recover_heights(poses, times, [None] * len(xs), HeightConfig())
    assert registered.registered[1:].all() and not integrated.registered.any()
    np.testing.assert_allclose(registered.dz, true_z, atol=0.02)
    assert np.abs(integrated.dz - true_z).max() > 0.1
