"""Visibility masks on geometry where the answer is known: exact traversal, walls, frustums, coverage."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.grid import DEFAULT_GRID, GridSpec
from labels.visibility import (
    CameraView,
    VisibilityConfig,
    camera_pixel_stride,
    camera_visibility,
    lidar_visibility,
    traverse_rays,
)

SMALL = GridSpec((-5.0, -4.0, -3.0), (5.0, 4.0, 2.0), (0.5, 0.5, 0.5))

# A nuScenes-like front camera: optical axis along ego +x, image x to the right (ego -y), image y down.
CAM_FROM_EGO_ROT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
K_FRONT = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])


def _front_camera(position=(1.7, 0.0, 1.5), intrinsic=K_FRONT, yaw: float = 0.0) -> CameraView:
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.eye(4)
    t[:3, :3] = rz @ CAM_FROM_EGO_ROT.T
    t[:3, 3] = position
    return CameraView(intrinsic, t, 1600, 900)


def _segment_box_overlap(o: np.ndarray, e: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Length of segment o->e inside each box [lo, hi) (negative when they miss): ``(V,)`` metres."""
    d = e - o
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo - o) / d
        tb = (hi - o) / d
    ta = np.where(d == 0, np.where((o >= lo) & (o <= hi), -np.inf, np.inf), ta)
    tb = np.where(d == 0, np.where((o >= lo) & (o <= hi), np.inf, -np.inf), tb)
    t0 = np.maximum(np.minimum(ta, tb).max(axis=1), 0.0)
    t1 = np.minimum(np.maximum(ta, tb).min(axis=1), 1.0)
    return (t1 - t0) * np.linalg.norm(d)


def _voxel_boxes(grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    idx = np.stack(np.unravel_index(np.arange(grid.num_voxels), grid.shape), axis=1)
    lo = np.asarray(grid.range_min) + idx * np.asarray(grid.voxel_size)
    return lo, lo + np.asarray(grid.voxel_size)


def test_traversal_is_exactly_the_voxels_a_segment_passes_through():
    rng = np.random.default_rng(3)
    o = rng.uniform(-7, 7, (300, 3))
    e = rng.uniform(-7, 7, (300, 3))
    hit = traverse_rays(o, e - o, 0.0, 1.0, SMALL)
    lo, hi = _voxel_boxes(SMALL)
    for r in range(len(o)):
        got = np.zeros(SMALL.num_voxels, bool)
        got[hit.voxel[hit.ray == r]] = True
        overlap = _segment_box_overlap(o[r], e[r], lo, hi)
        # Every voxel the segment really crosses is listed; nothing it misses is (a crossing
        # shorter than 1e-3 m, a graze at an edge, may go either way).
        assert np.all(got[overlap > 1e-3]), r
        assert np.all(overlap[got] > -1e-6), r
        # t is where the ray enters the voxel
        for v, t in zip(hit.voxel[hit.ray == r], hit.t[hit.ray == r]):
            p = o[r] + (e[r] - o[r]) * min(t + 1e-4 / np.linalg.norm(e[r] - o[r]), 1.0)
            assert np.all(p >= lo[v] - 1e-3) and np.all(p <= hi[v] + 1e-3)


def test_traversal_handles_axis_parallel_rays_and_origins_outside_the_grid():
    # Along +x at y, z inside the grid, from outside on the left to outside on the right: every
    # x-column voxel of that row, once.
    hit = traverse_rays(np.array([[-9.0, 0.25, 0.25]]), np.array([[1.0, 0.0, 0.0]]), 0.0, 20.0, SMALL)
    idx = np.stack(np.unravel_index(hit.voxel, SMALL.shape), axis=1)
    assert sorted(set(idx[:, 0].tolist())) == list(range(SMALL.shape[0]))
    assert set(map(tuple, idx[:, 1:].tolist())) == {(8, 6)}
    # A ray that never meets the grid lists nothing.
    miss = traverse_rays(np.array([[0.0, 9.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]), 0.0, 20.0, SMALL)
    assert len(miss.voxel) == 0


def test_lidar_mask_marks_free_space_and_the_return_but_nothing_beyond():
    origin = np.array([0.1, 0.1, 0.1])
    ret = np.array([[3.9, 0.1, 0.1]])  # 3.8 m ahead along +x
    mask = lidar_visibility(ret, origin, SMALL)
    ix = np.flatnonzero(mask.any(axis=(1, 2)))
    first = SMALL.points_to_index(origin[None])[0]
    last = SMALL.points_to_index(ret)[0]
    assert ix.tolist() == list(range(first[0], last[0] + 1))
    assert mask[tuple(last)] == 1 and mask[last[0] + 1, last[1], last[2]] == 0
    assert mask.sum() == last[0] - first[0] + 1


def test_lidar_mask_of_a_real_keyframe(realdata_dir):
    from datatools.nuscenes_source import NuScenesSource

    src = NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-mini")
    kf = src.keyframes(src.scenes()[0])[0]
    pts = src.load_points(kf.lidar, "ego")[:, :3]
    mask = lidar_visibility(pts, kf.ego_from_lidar[:3, 3], DEFAULT_GRID)
    assert mask.dtype == np.uint8 and mask.shape == DEFAULT_GRID.shape
    inside = DEFAULT_GRID.voxelize(pts)
    assert np.all(mask[inside[:, 0], inside[:, 1], inside[:, 2]] == 1)  # every return's voxel
    sensor = DEFAULT_GRID.points_to_index(kf.ego_from_lidar[:3, 3][None])[0]
    assert mask[tuple(sensor)] == 1
    # far more voxels are seen free than hold a return, and far from everything
    assert 5 * len(inside) < mask.sum() < DEFAULT_GRID.num_voxels // 4


def test_a_wall_hides_what_is_behind_it():
    grid = GridSpec((-20.0, -20.0, -2.0), (20.0, 20.0, 6.0), (0.5, 0.5, 0.5))
    occ = np.zeros(grid.shape, bool)
    wall_ix = grid.points_to_index(np.array([[10.2, 0.0, 0.0]]))[0, 0]
    occ[wall_ix] = True  # the whole plane x in [10, 10.5)
    mask = camera_visibility(occ, [_front_camera()], grid)
    assert mask[wall_ix + 1:].sum() == 0  # nothing behind the wall
    # The wall straight ahead of the camera and the free space in front of it are seen.
    ahead = grid.points_to_index(np.array([[10.2, 0.0, 1.5], [6.0, 0.0, 1.5]]))
    assert mask[tuple(ahead[0])] == 1 and mask[tuple(ahead[1])] == 1
    # A small box hides a thin column behind it, not its neighbours.
    occ2 = np.zeros(grid.shape, bool)
    blocker = grid.points_to_index(np.array([[5.2, 0.2, 1.7]]))[0]
    occ2[tuple(blocker)] = True
    mask2 = camera_visibility(occ2, [_front_camera(position=(0.2, 0.2, 1.7))], grid)
    behind = grid.points_to_index(np.array([[9.2, 0.2, 1.7], [15.2, 0.2, 1.7]]))
    aside = grid.points_to_index(np.array([[9.2, 1.7, 1.7]]))
    assert mask2[tuple(blocker)] == 1
    assert mask2[tuple(behind[0])] == 0 and mask2[tuple(behind[1])] == 0
    assert mask2[tuple(aside[0])] == 1


def test_camera_mask_does_not_depend_on_how_rays_are_chunked():
    # A wall ahead, a pole before it, and nothing within the first band: some bands stop no ray,
    # others stop many; the mask is a union over rays, so any chunking must give the same voxels.
    grid = GridSpec((-20.0, -20.0, -2.0), (20.0, 20.0, 6.0), (0.5, 0.5, 0.5))
    occ = np.zeros(grid.shape, bool)
    occ[grid.points_to_index(np.array([[12.2, 0.0, 0.0]]))[0, 0]] = True
    pole = grid.points_to_index(np.array([[8.2, 1.2, 0.0]]))[0]
    occ[pole[0], pole[1], :] = True
    views = [_front_camera(), _front_camera(yaw=np.pi / 2)]
    masks = [camera_visibility(occ, views, grid, VisibilityConfig(ray_chunk=c)) for c in (16_000, 60_000, 997)]
    assert masks[0].sum() > 1000 and masks[0][pole[0], pole[1]].any()
    assert all(np.array_equal(masks[0], m) for m in masks[1:])


def _outside_frustum(view: CameraView, grid: GridSpec) -> np.ndarray:
    """Voxels entirely outside the camera's viewing pyramid (all 8 corners beyond one side plane)."""
    k_inv = np.linalg.inv(view.intrinsic)
    corners_px = np.array([[0, 0, 1], [view.width, 0, 1], [view.width, view.height, 1], [0, view.height, 1]], float)
    rays = corners_px @ k_inv.T  # camera frame
    normals = [np.cross(rays[i], rays[(i + 1) % 4]) for i in range(4)]  # inward for this winding
    lo, hi = _voxel_boxes(grid)
    vs = np.asarray(grid.voxel_size)
    offsets = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)]) * vs
    cam_from_frame = np.linalg.inv(view.frame_from_cam)
    out = np.zeros(grid.num_voxels, bool)
    corners = lo[:, None, :] + offsets[None]  # (V, 8, 3)
    pc = corners @ cam_from_frame[:3, :3].T + cam_from_frame[:3, 3]
    for n in normals + [np.array([0.0, 0.0, 1.0])]:
        out |= np.all(pc @ n < 0, axis=1)
    return out.reshape(grid.shape)


def test_voxels_outside_every_frustum_are_never_camera_visible():
    grid = GridSpec((-20.0, -20.0, -2.0), (20.0, 20.0, 4.0), (0.5, 0.5, 0.5))
    views = [_front_camera(), _front_camera(position=(-0.5, 0.3, 1.6), yaw=np.pi * 0.8)]
    occ = np.zeros(grid.shape, bool)
    occ[:, :, 2] = True  # a floor
    mask = camera_visibility(occ, views, grid)
    outside = _outside_frustum(views[0], grid) & _outside_frustum(views[1], grid)
    assert outside.sum() > grid.num_voxels // 3  # the test has teeth: most of the grid is outside
    assert mask[outside].sum() == 0
    assert mask[:, :, :2].sum() == 0  # under the floor
    assert mask[~outside].sum() > 0


@pytest.mark.slow
def test_every_unoccluded_voxel_in_the_frustum_is_hit_at_the_documented_density():
    view = _front_camera()
    occ = np.zeros(DEFAULT_GRID.shape, bool)
    mask = camera_visibility(occ, [view], DEFAULT_GRID)
    # Voxels whose centre projects inside the image: the spacing guarantees a ray through each.
    centres = DEFAULT_GRID.voxel_centers().reshape(-1, 3)
    cam_from_frame = np.linalg.inv(view.frame_from_cam)
    pc = centres @ cam_from_frame[:3, :3].T + cam_from_frame[:3, 3]
    front = pc[:, 2] > 0.5
    uv = pc[front] @ view.intrinsic.T
    uv = uv[:, :2] / uv[:, 2:]
    margin = 0.5
    inside = (uv[:, 0] > margin) & (uv[:, 0] < view.width - margin) & (uv[:, 1] > margin) & (
        uv[:, 1] < view.height - margin)
    should = np.flatnonzero(front)[inside]
    assert len(should) > 50_000
    assert np.all(mask.reshape(-1)[should] == 1)
    # and the density really is what the bound says: a sparser lattice misses some of them
    coarse = camera_visibility(occ, [view], DEFAULT_GRID, VisibilityConfig(camera_stride_px=24.0))
    assert np.any(coarse.reshape(-1)[should] == 0)


def test_pixel_stride_bound():
    # front camera on the default grid: about 6 px; twice the focal length allows twice the spacing
    s = camera_pixel_stride(K_FRONT, DEFAULT_GRID, 72.0)
    assert 5.5 < s < 6.5
    assert camera_pixel_stride(2 * K_FRONT, DEFAULT_GRID, 72.0) == pytest.approx(2 * s)


def test_camera_mask_of_the_real_keyframe(realdata_dir):
    from datatools.nuscenes_source import NuScenesSource

    src = NuScenesSource(realdata_dir / "nuscenes-keyframe", "v1.0-mini")
    kf = src.keyframes(src.scenes()[0])[0]
    pts = src.load_points(kf.lidar, "ego")[:, :3]
    pts = pts[np.abs(pts).max(axis=1) > 3.0]
    occ = np.zeros(DEFAULT_GRID.shape, bool)
    idx = DEFAULT_GRID.voxelize(pts)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    views = [CameraView(c.intrinsic, kf.ego_from_global @ c.global_from_cam, c.width, c.height)
             for c in kf.cameras.values()]
    mask = camera_visibility(occ, views, DEFAULT_GRID)
    # The six cameras see all around the car at their height, a few metres out.
    ang = np.linspace(-np.pi, np.pi, 36, endpoint=False)
    ring = np.stack([6 * np.cos(ang), 6 * np.sin(ang), np.full_like(ang, 1.6)], axis=1)
    ring_idx = DEFAULT_GRID.points_to_index(ring)
    assert np.all(mask[ring_idx[:, 0], ring_idx[:, 1], ring_idx[:, 2]] == 1)
    # Directly above the camera rig is outside every frustum.
    top = DEFAULT_GRID.points_to_index(np.array([[0.9, 0.0, 2.9]]))[0]
    assert mask[tuple(top)] == 0
    assert mask.sum() > 20_000


def test_frustum_range_bounds_every_voxel_in_view():
    from labels.visibility import frustum_max_range

    grid = GridSpec((-20.0, -20.0, -2.0), (20.0, 20.0, 4.0), (0.5, 0.5, 0.5))
    for view in (_front_camera(), _front_camera(position=(-0.5, 0.3, 1.6), yaw=2.4)):
        r = frustum_max_range(view, grid)
        cam_from_frame = np.linalg.inv(view.frame_from_cam)
        centres = grid.voxel_centers().reshape(-1, 3)
        pc = centres @ cam_from_frame[:3, :3].T + cam_from_frame[:3, 3]
        front = pc[:, 2] > 0
        uv = pc[front] @ view.intrinsic.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= view.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= view.height)
        farthest = np.linalg.norm(pc[front][inside], axis=1).max()
        assert farthest <= r <= farthest + 1.0  # tight: within a voxel diagonal or so


def test_lidar_mask_casts_each_return_from_its_own_scan_origin():
    """Occ3D's mask over an aggregated cloud: a return seen from another scan marks the voxels along
    that scan's ray, not along a ray from the keyframe's sensor."""
    target = np.array([[4.2, 0.1, -0.2]])
    here, there = np.array([-4.2, 0.3, -0.1]), np.array([4.0, 3.6, -0.3])
    from_there = lidar_visibility(target, there[None], SMALL)
    from_here = lidar_visibility(target, here, SMALL)
    both = lidar_visibility(np.concatenate([target, target]), np.stack([here, there]), SMALL)
    iy = SMALL.points_to_index(np.array([[4.1, 2.0, -0.2], [0.0, 0.2, -0.2]]))
    assert from_there[tuple(iy[0])] == 1 and from_there[tuple(iy[1])] == 0  # along x = 4.1 only
    assert from_here[tuple(iy[0])] == 0 and from_here[tuple(iy[1])] == 1  # along y = 0.2 only
    np.testing.assert_array_equal(both, from_here | from_there)
    with pytest.raises(ValueError, match="origins"):
        lidar_visibility(target, np.stack([here, there]), SMALL)


@pytest.mark.slow
def test_aggregated_lidar_mask_observes_more_of_a_real_scene(realdata_dir):
    """On the real sequence the aggregated mask holds the keyframe-only one and sees far more of
    the content beyond 25 m, which one scan's rings leave mostly unobserved."""
    from datatools.nuscenes_source import NuScenesSource
    from labels.aggregate import aggregate_scene, static_rays
    from labels.config import OccConfig
    from labels.extras import SceneExtras, extras_config

    src = NuScenesSource(realdata_dir / "nuscenes-sequence", "v1.0-mini")
    cfg = OccConfig()
    agg = aggregate_scene(src, src.scenes()[0], cfg)
    kfs = [kb.keyframe for kb in agg.keyframes]
    ex = extras_config(cfg)
    rays = static_rays(agg, ex.visibility.aggregate_cell)
    single = SceneExtras(src, kfs, [None] * len(kfs), cfg.grid, ex, agg.heights)._mask_lidar(kfs[5])
    merged = SceneExtras(src, kfs, [None] * len(kfs), cfg.grid, ex, agg.heights, rays)._mask_lidar(kfs[5])
    assert np.all(merged >= single)
    centres = cfg.grid.voxel_centers()
    far = np.hypot(centres[..., 0], centres[..., 1]) > 25.0
    assert merged[far].mean() > 2.0 * single[far].mean()
