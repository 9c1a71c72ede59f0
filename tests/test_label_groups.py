"""The label-store contract (datatools.label_groups): the shard schema is built from it, and the
label build's writers write exactly its arrays."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from _extras_world import arc_path, keyframes_on_path, write_map_expansion
from shards_labels import label_arrays

from datatools.boxes import Boxes3D
from datatools.classes import OCC_EMPTY
from datatools.grid import GridSpec
from datatools.horizons import FUTURE_STEPS, HISTORY_STEPS
from datatools.label_groups import (
    HORIZONS,
    LABEL_FILE_NAMES,
    LABEL_GROUPS,
    Agents,
    CameraDepth,
    EgoMotion,
    FutureOccupancy,
    MapElements,
    Occupancy,
    group_of_file,
)
from datatools.records import Annotations
from shards.label_store import LABEL_FILES
from shards.sample import GROUP_TYPES, ShardSample
from shards.schema import MEMBERS, check_array, member_spec

GRID = GridSpec((-10.0, -10.0, -2.0), (10.0, 10.0, 2.0), (1.0, 1.0, 1.0))
GROUP_CLASSES = (Occupancy, FutureOccupancy, EgoMotion, Agents, MapElements, CameraDepth)


def _conforms(group, arrays: dict) -> None:
    """Exactly the group's arrays (required ones at least, stored order) with its dtypes and shapes."""
    names = [a.name for a in group.arrays if a.required or a.name in arrays]
    assert list(arrays) == names, group.file
    spec = member_spec(group.member)
    dims = dict(HORIZONS)
    for name, arr in arrays.items():
        assert check_array(spec.array(name), np.asarray(arr), dims, GRID) is None, (group.file, name)


def test_contract_is_the_shard_schema():
    label_members = [m for m in MEMBERS if m.kind == "npz" and m.name != "calib.npz"]
    assert [m.name for m in label_members] == [g.member for g in LABEL_GROUPS]
    for group, member in zip(LABEL_GROUPS, label_members):
        assert member.source == group.file
        assert [(a.name, a.dtype, a.shape, a.required) for a in member.arrays] == \
               [(a.name, a.dtype, a.shape, a.required) for a in group.arrays], group.file
    assert LABEL_FILES == tuple((g.member, g.file) for g in LABEL_GROUPS)
    assert LABEL_FILE_NAMES == ("labels.npz", "future.npz", "trajectory.npz", "agents.npz", "map.npz", "depth.npz")
    assert all(group_of_file(g.file) is g for g in LABEL_GROUPS) and group_of_file("occ.npz") is None
    for cls in GROUP_CLASSES:
        assert GROUP_TYPES[cls.GROUP.member] is cls
        assert tuple(f.name for f in fields(cls)) == cls.GROUP.names
    assert HORIZONS == {"F": FUTURE_STEPS, "T": FUTURE_STEPS, "P": HISTORY_STEPS}


def test_the_synthetic_store_follows_the_contract():
    arrays = label_arrays("0123456789abcdef" * 2, GRID)
    assert sorted(arrays) == sorted(g.stem for g in LABEL_GROUPS)
    for group in LABEL_GROUPS:
        _conforms(group, arrays[group.stem])


def test_optional_occupancy_arrays_are_left_out_and_order_is_kept():
    sem = np.full(GRID.shape, OCC_EMPTY, np.uint8)
    mask = np.ones(GRID.shape, np.uint8)
    assert list(Occupancy(semantics=sem).arrays()) == ["semantics"]
    both = Occupancy(semantics=sem, mask_camera=mask, mask_lidar=mask).arrays()
    assert list(both) == ["semantics", "mask_lidar", "mask_camera"]
    _conforms(Occupancy.GROUP, both)


def test_a_shard_sample_lists_the_groups_it_has_in_member_order():
    arrays = label_arrays("0123456789abcdef" * 2, GRID)
    groups = {cls: cls(**arrays[cls.GROUP.stem]) for cls in GROUP_CLASSES}
    whole = ShardSample(None, None, None, (), occupancy=groups[Occupancy], future=groups[FutureOccupancy],
                        ego=groups[EgoMotion], agents=groups[Agents], map=groups[MapElements],
                        depth=groups[CameraDepth])
    assert [g.GROUP for g in whole.label_groups()] == list(LABEL_GROUPS)
    part = ShardSample(None, None, None, (), map=groups[MapElements], occupancy=groups[Occupancy])
    assert [g.GROUP.member for g in part.label_groups()] == ["occ.npz", "map.npz"]
    assert ShardSample(None, None, None, ()).label_groups() == ()
    rebuilt = ShardSample.from_groups(None, None, None, (), reversed(whole.label_groups()))
    assert rebuilt == whole
    with pytest.raises(ValueError, match="two MapElements"):
        ShardSample.from_groups(None, None, None, (), [groups[MapElements], groups[MapElements]])


def _annotations(kfs) -> list[Annotations]:
    """Two boxes driving along with the ego in every keyframe (global frame)."""
    out = []
    for kf in kfs:
        c = kf.global_from_ego[:3, 3] + np.array([[5.0, 0.0, 0.5], [0.0, 4.0, 0.5]])
        boxes = Boxes3D(c, np.ones((2, 3)), np.zeros(2), np.zeros((2, 2)), np.array([4, 7], np.int64),
                        np.array(["a" * 32, "b" * 32], object))
        out.append(Annotations(boxes, np.array(["vehicle.car", "human.pedestrian.adult"], object),
                               np.array([0, 8], np.int64), np.array([10, 3], np.int64), np.array([4, 2], np.int64),
                               np.array(["x" * 32, "y" * 32], object)))
    return out


def test_label_writers_write_exactly_the_contract_arrays(tmp_path):
    from labels.agents import agent_labels
    from labels.future import future_labels
    from labels.trajectory import ego_trajectory

    kfs = keyframes_on_path(*arc_path(9, speed=5.0, radius=30.0))
    sems = [np.full(GRID.shape, OCC_EMPTY, np.uint8) for _ in kfs]
    _conforms(FutureOccupancy.GROUP, future_labels(kfs, 1, sems, GRID).arrays())
    times = np.array([k.lidar.timestamp for k in kfs])
    poses = np.array([k.global_from_ego for k in kfs])
    _conforms(EgoMotion.GROUP, ego_trajectory(kfs, 2, times, poses).arrays())
    agents = agent_labels(_annotations(kfs), 1, kfs[1].ego_from_global)
    assert isinstance(agents, Agents) and len(agents) == 2
    _conforms(Agents.GROUP, agents.arrays())


def test_vector_map_writes_the_contract_arrays(tmp_path):
    pytest.importorskip("nuscenes.map_expansion.map_api")
    from nuscenes.map_expansion.map_api import NuScenesMap

    from datatools.geometry import make_transform
    from labels.vectormap import MapIndex, vector_map

    write_map_expansion(tmp_path, "singapore-onenorth", dividers=[[(0.0, 100.0), (250.0, 100.0)]],
                        crossings=[[(230.0, 95.0), (234.0, 95.0), (234.0, 105.0), (230.0, 105.0)]],
                        segments=[[(0.0, 94.0), (500.0, 94.0), (500.0, 106.0), (0.0, 106.0)]])
    index = MapIndex(NuScenesMap(dataroot=str(tmp_path), map_name="singapore-onenorth"))
    vm = vector_map(index, make_transform(np.eye(3), [220.0, 100.0, 0.0]))
    assert isinstance(vm, MapElements) and len(vm.labels) > 0
    _conforms(MapElements.GROUP, vm.arrays())
