"""Camera depth labels (labels.camera_depth): the keyframe scan projected into the cameras, checked
against the devkit's own projection on the real keyframe and against the synthetic world's renders."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SYNTH_VERSION
from scipy.spatial import cKDTree

from datatools.classes import OCC_DYNAMIC
from datatools.label_groups import CameraDepth
from datatools.nuscenes_source import NuScenesSource
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import OCC_UNKNOWN
from labels.camera_depth import MIN_DEPTH, camera_depth, point_semantics
from shards.schema import check_array, member_spec


def _depth(src: NuScenesSource, kf) -> CameraDepth:
    pts = src.load_points(kf.lidar, "lidar")[:, :3]
    return camera_depth(pts, point_semantics(src.lidarseg(kf, len(pts)), len(pts)), kf.lidar, kf.cameras)


def _conforms(depth: CameraDepth) -> None:
    spec = member_spec(CameraDepth.GROUP.member)
    dims: dict = {}
    for name, arr in depth.arrays().items():
        assert check_array(spec.array(name), arr, dims, None) is None, name


@pytest.fixture(scope="module")
def real(realdata_dir):
    src = NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-mini")
    kf = src.keyframes(src.scene_names()[0])[0]
    return src, kf, _depth(src, kf)


def test_real_keyframe_has_sensible_depth_in_every_camera(real):
    _, kf, d = real
    _conforms(d)
    assert len(d.points) > 10_000
    counts = np.bincount(d.camera, minlength=len(CAMERA_CHANNELS))
    assert (counts > 1000).all(), counts
    depth = d.points[:, 2]
    assert depth.min() >= MIN_DEPTH and np.quantile(depth, 0.99) < 80.0 and depth.max() < 130.0
    assert (d.image_hw == [900, 1600]).all()
    front = d.points[d.camera == 0]
    inside = (front[:, 0] >= -0.5) & (front[:, 0] < 1599.5) & (front[:, 1] >= -0.5) & (front[:, 1] < 899.5)
    assert inside.all()
    # the ground below the horizon: most CAM_FRONT points are in the lower half of the image
    assert (front[:, 1] > 450).mean() > 0.6
    assert (d.semantics == OCC_UNKNOWN).all()  # the fixture has no lidarseg
    # sorted by camera, then depth
    assert (np.diff(d.camera.astype(int)) >= 0).all()
    same = np.diff(d.camera.astype(int)) == 0
    assert (np.diff(depth)[same] >= 0).all()


def test_real_keyframe_matches_the_devkits_map_pointcloud_to_image(real):
    src, kf, d = real
    for k, channel in enumerate(CAMERA_CHANNELS):
        pc, depth, _ = src.nusc.explorer.map_pointcloud_to_image(kf.lidar.token, kf.cameras[channel].token)
        theirs = np.column_stack([pc[0], pc[1], depth])
        ours = d.points[d.camera == k].astype(np.float64)
        w, h = kf.cameras[channel].width, kf.cameras[channel].height
        # the devkit keeps 1 < u < W - 1, 1 < v < H - 1 and depth > 1 m: the same points, inside a margin
        margin = (ours[:, 0] > 1) & (ours[:, 0] < w - 1) & (ours[:, 1] > 1) & (ours[:, 1] < h - 1) & (ours[:, 2] > 1)
        assert margin.sum() == len(theirs) and len(theirs) > 1000, channel
        dist, _ = cKDTree(ours[margin]).query(theirs)
        assert dist.max() < 0.05, (channel, dist.max())  # the devkit projects in float32 (global coordinates)


def test_deterministic_and_cameras_left_out_get_no_points(real):
    src, kf, d = real
    again = _depth(src, kf)
    for name, arr in d.arrays().items():
        assert arr.tobytes() == again.arrays()[name].tobytes(), name
    pts = src.load_points(kf.lidar, "lidar")[:, :3]
    part = camera_depth(pts, point_semantics(None, len(pts)), kf.lidar,
                        {c: kf.cameras[c] for c in ("CAM_FRONT", "CAM_BACK")})
    assert set(np.unique(part.camera)) == {0, 3}
    assert (part.image_hw[[1, 2, 4, 5]] == 0).all() and (part.image_hw[[0, 3]] == [900, 1600]).all()
    assert np.array_equal(part.points, d.points[(d.camera == 0) | (d.camera == 3)])
    empty = camera_depth(pts, point_semantics(None, len(pts)), kf.lidar, {})
    assert empty.points.shape == (0, 3) and empty.camera.shape == (0,) and (empty.image_hw == 0).all()
    _conforms(empty)


@pytest.mark.slow
def test_synthetic_points_land_on_the_pixel_that_shows_their_surface(synth_root, synth_config):
    """Re-render the synthetic cameras: a projected point's depth is the rendered surface's depth at
    its pixel, and a point of a moving-object class lands on a pixel showing an agent."""
    from datatools.synth import build_world
    from datatools.synth.cameras import CAMERAS, render

    src = NuScenesSource(synth_root, SYNTH_VERSION)
    world = build_world(synth_config)
    scene = world.scenes[0]
    kf = src.keyframes(scene.name)[2]
    d = _depth(src, kf)
    _conforms(d)
    assert (d.semantics != OCC_UNKNOWN).all() and (d.semantics > 0).mean() > 0.95  # lidarseg classes
    agree, agent_ok, agents = [], 0, 0
    for k, cam in enumerate(CAMERAS):
        assert cam.channel == CAMERA_CHANNELS[k]
        r = render(world, scene, cam, kf.lidar.timestamp, synth_config.image_size)
        pts = d.points[d.camera == k]
        assert len(pts) > 200, cam.channel
        h, w = r.depth.shape
        assert tuple(d.image_hw[k]) == (h, w)
        col = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
        rendered = r.depth[row, col]
        agree.append(np.abs(rendered - pts[:, 2]) <= 0.05 * pts[:, 2] + 0.1)
        dynamic = np.isin(d.semantics[d.camera == k], OCC_DYNAMIC)
        agents += int(dynamic.sum())
        agent_ok += int((r.owner[row, col][dynamic] >= 0).sum())
    agree = np.concatenate(agree)
    assert agree.mean() > 0.9, agree.mean()
    assert agents > 50 and agent_ok / agents > 0.8, (agent_ok, agents)
