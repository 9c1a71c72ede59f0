"""The occupancy label builder's parts on tiny, exactly known inputs: config, deterministic atomic
files, downsampling, normals, Poisson, voxelization, capped semantics, quality scores, export."""

from __future__ import annotations

import dataclasses
import os
import time
import zipfile

import numpy as np
import pytest

from datatools.atomic_io import npz_bytes, remove_stale_temporaries, write_npz_atomic
from datatools.boxes import Boxes3D
from datatools.classes import OCC_EMPTY
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.supervision import OCC_UNKNOWN
from labels.aggregate import enlarged_boxes
from labels.config import OccConfig
from labels.densify import (
    depth_for_cell,
    estimate_normals,
    poisson_vertices,
    poisson_vertices_many,
    voxel_downsample,
)
from labels.export_surroundocc import surroundocc_array, surroundocc_path
from labels.quality import QualityCounts, count_labels, score_labels
from labels.semantics import StaticLabels, nearest_labels, semantics_grid
from labels.voxelize import occupied_voxels


def test_config_defaults_are_surroundocc_and_round_trip():
    c = OccConfig()
    assert (c.poisson_depth, c.density_quantile, c.normals_knn, c.ego_half_extent) == (10, 0.1, 20, (3.0, 3.0, 3.0))
    assert c.grid == DEFAULT_GRID and c.grid.shape == (200, 200, 16) and c.grid.voxel_size == (0.5, 0.5, 0.5)
    assert c.grid.point_cloud_range == [-50, -50, -3.25, 50, 50, 4.75]
    assert (c.box_scale, c.box_lower, c.mode) == (1.1, 0.1, "default")
    d = c.to_dict()
    assert OccConfig.from_dict(d) == c
    assert c.fingerprint() == OccConfig().fingerprint()
    assert dataclasses.replace(c, semantic_max_distance=2.0).fingerprint() != c.fingerprint()
    with pytest.raises(ValueError):
        OccConfig(mode="fast")
    with pytest.raises(ValueError):
        OccConfig(box_scale=0.9)
    with pytest.raises(ValueError):
        OccConfig.from_dict({**d, "unknown_field": 1})


def test_npz_bytes_are_deterministic_and_pickle_free(tmp_path):
    arrays = {"semantics": np.arange(24, dtype=np.uint8).reshape(2, 3, 4), "scalar": np.array(3, np.int64)}
    a = npz_bytes(arrays)
    time.sleep(1.1)  # zip timestamps have 2 s resolution: a time-stamped writer would differ now
    assert npz_bytes(arrays) == a
    path = tmp_path / "s" / "labels.npz"
    write_npz_atomic(path, arrays)
    assert path.read_bytes() == a
    with np.load(path, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["semantics"], arrays["semantics"])
        assert z["scalar"].shape == ()
    with zipfile.ZipFile(path) as zf:
        assert [i.filename for i in zf.infolist()] == ["semantics.npy", "scalar.npy"]
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in zf.infolist())
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["labels.npz"]
    (tmp_path / "s" / f".labels.npz.tmp-{os.getpid() + 1}").write_bytes(b"partial")
    assert remove_stale_temporaries(tmp_path) == 1
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["labels.npz"]


def test_voxel_downsample_averages_cells_and_keeps_first_attribute():
    pts = np.array([[0.01, 0.01, 0.01], [0.09, 0.09, 0.09], [0.5, 0.5, 0.5], [0.02, 0.08, 0.05]])
    tag = np.array([7, 8, 9, 10])
    out, first = voxel_downsample(pts, 0.1, tag)
    assert out.shape == (2, 3)
    row = int(np.argmin(out[:, 0]))
    np.testing.assert_allclose(out[row], pts[[0, 1, 3]].mean(axis=0), atol=1e-6)
    assert first[row] == 7 and first[1 - row] == 9
    same, _ = voxel_downsample(pts[::-1], 0.1, tag[::-1])
    np.testing.assert_allclose(np.sort(same, axis=0), np.sort(out, axis=0), atol=1e-6)


def _sphere(n: int, radius: float, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True) * radius


def test_normals_point_to_the_sensor_and_poisson_rebuilds_a_sphere():
    plane = np.stack(np.meshgrid(np.linspace(0, 5, 30), np.linspace(0, 5, 30), [0.0]), -1).reshape(-1, 3)
    n_up = estimate_normals(plane, np.array([2.5, 2.5, 3.0]), 20)
    n_down = estimate_normals(plane, np.array([2.5, 2.5, -3.0]), 20)
    np.testing.assert_allclose(n_up[:, 2], 1.0, atol=1e-6)
    np.testing.assert_allclose(n_down[:, 2], -1.0, atol=1e-6)
    pts = _sphere(4000, 2.0)
    normals = estimate_normals(pts, pts * 3.0, 20)  # each point seen from outside
    assert (np.einsum("ij,ij->i", normals, pts) > 0).all()
    depth = depth_for_cell(pts, 0.1, 10)
    assert depth == 6  # 4.4 m cube / 2^6 = 0.07 m <= 0.1 m < 4.4 / 2^5
    v = poisson_vertices(pts, normals, depth, 0.1, threads=1)
    r = np.linalg.norm(v, axis=1)
    assert len(v) > 1000 and abs(np.median(r) - 2.0) < 0.05 and r.max() < 2.3
    np.testing.assert_array_equal(poisson_vertices(pts, normals, depth, 0.1, threads=1), v)  # deterministic
    few = pts[:5]
    np.testing.assert_array_equal(poisson_vertices(few, normals[:5], depth, 0.1), few)


def test_poisson_many_meshes_each_cloud_in_its_own_frame():
    a = _sphere(3000, 1.0, 1)
    b = _sphere(3000, 2.0, 2) * [1.0, 1.0, 0.5]
    clouds = [(a, estimate_normals(a, a * 4, 20)), (b, estimate_normals(b, b * 4, 20)), (a[:3], a[:3])]
    va, vb, vc = poisson_vertices_many(clouds, 0.1, 0.1)
    assert abs(np.median(np.linalg.norm(va, axis=1)) - 1.0) < 0.05
    rb = np.linalg.norm(vb / [1.0, 1.0, 0.5], axis=1)
    assert abs(np.median(rb) - 2.0) < 0.1 and np.abs(vb).max() < 2.5
    np.testing.assert_array_equal(vc, a[:3])  # too small to mesh: its points


def test_voxelize_in_another_frame():
    grid = GridSpec((0, 0, 0), (2, 2, 2), (1, 1, 1))
    pts = np.array([[0.5, 0.5, 0.5], [0.6, 0.4, 0.5], [1.5, 0.5, 0.5], [5, 5, 5]])
    np.testing.assert_array_equal(occupied_voxels(pts, grid), [[0, 0, 0], [1, 0, 0]])
    shift = np.eye(4)
    shift[:3, 3] = [0, 1, 1]
    np.testing.assert_array_equal(occupied_voxels(pts, grid, shift), [[0, 1, 1], [1, 1, 1]])


def test_semantics_nearest_labelled_point_with_a_cap():
    from scipy.spatial import cKDTree

    static_pts = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]], np.float32)
    static = StaticLabels(static_pts, np.array([11, 15], np.uint8), cKDTree(static_pts))
    scene_from_ego = np.eye(4)
    scene_from_ego[:3, 3] = [10.0, 0.0, 0.0]  # ego origin sits at the scene's (10, 0, 0)
    ego_from_scene = np.linalg.inv(scene_from_ego)
    queries = np.array([[0.3, 0, 0], [-9.8, 0, 0], [5.0, 0, 0], [2.0, 0, 0], [0.0, 2.2, 0]])
    obj = np.array([[2.0, 0.4, 0.0], [0.0, 2.0, 0.0]])
    got = nearest_labels(queries, ego_from_scene, static, obj, np.array([4, OCC_UNKNOWN], np.uint8), 1.0)
    # 15 manmade at the ego origin, 11 at the scene origin, nothing within 1 m, car, unknown-class
    np.testing.assert_array_equal(got, [15, 11, 0, 4, OCC_UNKNOWN])
    grid = semantics_grid(np.array([[0, 0, 0], [1, 1, 1]]), np.array([4, 0], np.uint8),
                          GridSpec((0, 0, 0), (2, 2, 2), (1, 1, 1)))
    assert grid[0, 0, 0] == 4 and grid[1, 1, 1] == 0 and (grid == OCC_EMPTY).sum() == 6


def test_quality_scores_on_known_grids():
    truth = np.full((4, 4, 2), OCC_EMPTY, np.uint8)
    truth[0, :, 0] = 11          # 4 road voxels
    truth[1, 0, 1] = 4           # 1 car voxel
    pred = truth.copy()
    pred[0, 3, 0] = OCC_EMPTY           # one road missed
    pred[3, 3, 1] = 15           # one false manmade
    pred[1, 0, 1] = 0            # car voxel occupied but ignored
    s = score_labels(pred, truth)
    assert (s.precision, s.recall, s.iou) == (4 / 5, 4 / 5, 4 / 6)
    assert s.per_class_iou["driveable_surface"] == 3 / 4
    assert s.per_class_iou["car"] == 0.0 and s.per_class_iou["manmade"] == 0.0
    assert np.isnan(s.per_class_iou["bus"])
    assert s.miou == pytest.approx((3 / 4 + 0.0) / 2)  # classes present in the truth only
    perfect = score_labels(truth, truth)
    assert perfect.iou == 1.0 and perfect.miou == 1.0
    total = count_labels(pred, truth) + count_labels(truth, truth)
    assert isinstance(total, QualityCounts) and total.score().iou == pytest.approx(9 / 11)


def test_surroundocc_export_rows_and_name(tmp_path):
    sem = np.full((200, 200, 16), OCC_EMPTY, np.uint8)
    sem[10, 20, 3] = 4
    sem[11, 20, 3] = 0
    sem[12, 20, 3] = OCC_UNKNOWN
    rows = surroundocc_array(sem)
    assert rows.dtype == np.int64
    np.testing.assert_array_equal(rows, [[10, 20, 3, 4], [11, 20, 3, 0], [12, 20, 3, 0]])
    name = "n015-2018-07-18-11-07-57+0800__LIDAR_TOP__1531883530449377.pcd.bin"
    assert surroundocc_path(tmp_path, f"/data/samples/LIDAR_TOP/{name}") == \
        tmp_path / "surroundocc" / "samples" / f"{name}.npy"


def test_enlarged_boxes_grow_ten_percent_and_drop_the_bottom():
    boxes = Boxes3D(np.array([[1.0, 2.0, 1.0]]), np.array([[4.0, 2.0, 2.0]]), np.zeros(1), np.zeros((1, 2)),
                    np.array([4]), np.array(["i"], object))
    center, size = enlarged_boxes(boxes, OccConfig())
    np.testing.assert_allclose(size, [[4.4, 2.2, 2.2]])
    bottom = center[0, 2] - size[0, 2] / 2
    top = center[0, 2] + size[0, 2] / 2
    assert bottom == pytest.approx(0.0 - 0.1) and top == pytest.approx(-0.1 + 2.2)


def test_default_grid_holds_surroundoccs_volume_in_the_ego_frame() -> None:
    """SurroundOcc's z range [-5, 3] is in the LiDAR frame, 1.84 m above the ego origin: the native
    ego-frame grid holds that volume, the top of a 4.5 m object, and the road inside one layer."""
    from datatools.grid import DEFAULT_GRID, SURROUNDOCC_GRID

    lidar_z = 1.84
    assert DEFAULT_GRID.shape == SURROUNDOCC_GRID.shape == (200, 200, 16)
    assert DEFAULT_GRID.range_min[2] <= SURROUNDOCC_GRID.range_min[2] + lidar_z + 0.1
    assert DEFAULT_GRID.range_max[2] >= SURROUNDOCC_GRID.range_max[2] + lidar_z - 0.1
    assert DEFAULT_GRID.contains(np.array([[10.0, -20.0, 4.5]]))[0]
    road = DEFAULT_GRID.points_to_index(np.array([[0.0, 0.0, -0.2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.2]]))
    assert len(set(road[:, 2])) == 1  # road returns +-0.2 m around z = 0 share one layer


@pytest.mark.slow
def test_lattice_vertices_belong_to_the_cloud_whose_box_holds_them() -> None:
    """Clouds meshed side by side on one lattice: Poisson's closing balloons reach into the
    neighbours' lattice cells, and those vertices must not be handed to the neighbours."""
    from labels.densify import ownership_margin, poisson_vertices_many

    rng = np.random.default_rng(0)

    def cap(radius: float, n: int, z_min: float) -> tuple[np.ndarray, np.ndarray]:
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v = v[v[:, 2] > z_min]
        return v * radius, v

    big, small = cap(2.0, 6000, 0.6), cap(0.3, 800, -1.0)  # a shallow open cap balloons under it
    clouds = [big, small, cap(1.0, 3000, 0.3), small, big]
    margin = ownership_margin(0.2)
    for (pts, _), v in zip(clouds, poisson_vertices_many(clouds, 0.2, 0.0)):
        assert len(v)
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        assert np.all((v >= lo) & (v <= hi))
