"""Vector map polylines from a map expansion: clipping, ego frame, resampling, the devkit's geometry."""

from __future__ import annotations

import numpy as np
import pytest
from _extras_world import write_map_expansion

from datatools.classes import MAP_CLASSES
from datatools.geometry import make_transform, yaw_to_matrix
from labels.vectormap import MapIndex, VectorMapConfig, resample_polyline, vector_map

DIV, PED, BND = (MAP_CLASSES.index(c) for c in ("divider", "ped_crossing", "boundary"))
LOCATION = "singapore-onenorth"


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    """A straight east-west road (y 94..106) with its centre divider at y = 100, a diagonal divider,
    and one zebra crossing at x 230..234."""
    root = tmp_path_factory.mktemp("map")
    write_map_expansion(
        root, LOCATION,
        dividers=[[(0.0, 100.0), (250.0, 100.0), (500.0, 100.0)], [(180.0, 60.0), (260.0, 140.0)]],
        crossings=[[(230.0, 95.0), (234.0, 95.0), (234.0, 105.0), (230.0, 105.0)]],
        segments=[[(0.0, 94.0), (500.0, 94.0), (500.0, 106.0), (0.0, 106.0)]],
    )
    from nuscenes.map_expansion.map_api import NuScenesMap

    api = NuScenesMap(dataroot=str(root), map_name=LOCATION)
    return api, MapIndex(api)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    return make_transform(yaw_to_matrix(yaw), [x, y, 0.0])


def test_polylines_land_where_the_map_puts_them_in_the_ego_frame(town):
    _, index = town
    vm = vector_map(index, _pose(210.0, 103.0, 0.0))
    assert vm.polylines.dtype == np.float32 and vm.polylines.shape[1:] == (20, 2)
    assert vm.labels.dtype == np.int64
    div = vm.polylines[vm.labels == DIV]
    centre = [p for p in div if np.allclose(p[:, 1], -3.0, atol=1e-4)]
    assert len(centre) == 1  # the centre divider, clipped to the 60 m patch, evenly resampled
    np.testing.assert_allclose(centre[0][:, 0], np.linspace(-30.0, 30.0, 20), atol=1e-4)
    ped = vm.polylines[vm.labels == PED]
    assert len(ped) == 1
    ring = ped[0]
    np.testing.assert_allclose(ring[0], ring[-1], atol=1e-4)  # a closed contour
    on_edge = (np.isclose(ring[:, 0], 20.0, atol=1e-3) | np.isclose(ring[:, 0], 24.0, atol=1e-3)
               | np.isclose(ring[:, 1], -8.0, atol=1e-3) | np.isclose(ring[:, 1], 2.0, atol=1e-3))
    assert on_edge.all()
    x, y = ring[:, 0], ring[:, 1]
    assert 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) > 0  # counter-clockwise
    bnd = vm.polylines[vm.labels == BND]
    levels = sorted(round(float(np.mean(p[:, 1])), 3) for p in bnd)
    assert levels == [-9.0, 3.0]  # the road's two edges; the patch border is not a boundary
    for p in bnd:
        assert np.ptp(p[:, 1]) < 1e-3 and np.ptp(p[:, 0]) == pytest.approx(60.0, abs=1e-3)


def test_the_patch_turns_with_the_ego(town):
    _, index = town
    vm = vector_map(index, _pose(200.0, 103.0, np.pi / 2))
    div = vm.polylines[vm.labels == DIV]
    centre = [p for p in div if np.allclose(p[:, 0], -3.0, atol=1e-4)]
    assert len(centre) == 1  # now across the patch: 30 m wide in ego y
    assert np.ptp(centre[0][:, 1]) == pytest.approx(30.0, abs=1e-3)
    small = vector_map(index, _pose(200.0, 103.0, 0.0), VectorMapConfig(patch_x=20.0, patch_y=10.0, num_points=5))
    assert small.polylines.shape[1] == 5
    assert np.abs(small.polylines[..., 0]).max() <= 10.0 + 1e-6 and np.abs(small.polylines[..., 1]).max() <= 5.0 + 1e-6
    assert small.counts()["ped_crossing"] == 0  # the crossing is 30 m ahead, outside the small patch


def test_a_line_crossing_the_patch_without_a_vertex_inside_is_kept(town):
    _, index = town
    # the diagonal divider has vertices only at (180, 60) and (260, 140): both outside the patch
    vm = vector_map(index, _pose(220.0, 100.0, 0.0))
    div = vm.polylines[vm.labels == DIV]
    diagonal = [p for p in div if np.ptp(p[:, 1]) > 1.0]
    assert len(diagonal) == 1
    d = np.diff(diagonal[0], axis=0)
    np.testing.assert_allclose(d[:, 1] / d[:, 0], 1.0, atol=1e-4)


def test_dividers_match_the_devkit_clipping(town):
    api, index = town
    pose = _pose(215.0, 98.0, 0.4)
    vm = vector_map(index, pose)
    ours = sorted((p for p in vm.polylines[vm.labels == DIV]), key=lambda p: float(p[0, 0]))
    # devkit: patch (x, y, height along its y, width along its x), angle in degrees
    geoms = api.explorer.get_map_geom((215.0, 98.0, 30.0, 60.0), np.degrees(0.4), ["road_divider"])[0][1]
    theirs = sorted((resample_polyline(np.asarray(g.coords), 20) for g in geoms), key=lambda p: float(p[0, 0]))
    assert len(ours) == len(theirs) == 2
    for a, b in zip(ours, theirs):
        if np.linalg.norm(a[0] - b[0]) > np.linalg.norm(a[0] - b[-1]):
            b = b[::-1]
        np.testing.assert_allclose(a, b, atol=1e-3)


def test_resampling_keeps_the_ends_and_spaces_points_evenly():
    line = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    out = resample_polyline(line, 8)
    np.testing.assert_allclose(out[0], [0, 0])
    np.testing.assert_allclose(out[-1], [3, 4])
    np.testing.assert_allclose(np.linalg.norm(np.diff(out, axis=0), axis=1), 1.0)
