"""Sharding the synthetic world: splits, whole scenes in time order, shard limits, parallel writers,
resuming a killed run, and a shard truncated between samples."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from shards_labels import label_arrays, write_label_store

import shards.build
from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.nuscenes_source import NuScenesSource
from shards.build import ShardConfig, write_shards
from shards.inspect import inspect_shards
from shards.manifest import ShardManifest
from shards.plan import ShardLimits
from shards.reader import open_shards, shard_urls
from shards.verify import verify_shards

VERSION = "v1.0-synth"
GRID = GridSpec((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), (0.5, 0.5, 0.5))  # small grid: fast, and not the default


@pytest.fixture(scope="module")
def world(synth_root, tmp_path_factory):
    """The shared synthetic dataroot with a hand-written label store on a small grid."""
    src = NuScenesSource(synth_root, VERSION)
    samples = [(s.name, tok) for s in src.scenes() for tok in s.sample_tokens]
    labels = tmp_path_factory.mktemp("synth_labels") / "labels"
    last = samples[-1][1]
    write_label_store(labels, samples, GRID, groups={last: ("labels",)})
    return synth_root, labels, src


def _run(world, out: Path, split=None, **kw):
    root, labels, _ = world
    kw.setdefault("progress", False)
    return write_shards(ShardConfig(root, VERSION, labels, out, split=split, **kw))


def _tars(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.tar"))}


def test_splits_share_a_folder_with_scenes_whole_and_in_time_order(world, tmp_path):
    root, _, src = world
    out = tmp_path / "s"
    train, val = _run(world, out, "train"), _run(world, out, "val")
    assert (train.num_samples, val.num_samples) == (6, 6)
    manifest = ShardManifest.load(out)
    assert [s.name for s in manifest.splits] == ["train", "val"]
    assert manifest.grid == GRID and manifest.source.version == VERSION
    assert [sh.name for sh in manifest.split("train").shards] == ["train-000000.tar"]
    assert shard_urls(out, "val") == [str(out / "val-000000.tar")]
    scenes = {"train": src.scene_names("train"), "val": src.scene_names("val")}
    for split in ("train", "val"):
        got = list(open_shards(out, split=split))
        assert [s.meta.scene for s in got] == [scenes[split][0]] * 6
        assert [s.meta.sample_index for s in got] == list(range(6))
        assert [s.meta.token for s in got] == list(src.scene(scenes[split][0]).sample_tokens)
        assert [s.meta.is_first for s in got] == [True] + [False] * 5
        np.testing.assert_array_equal(got[0].calib.prev_ego_from_ego, np.eye(4))
        for prev, cur in zip(got, got[1:]):
            expected = np.linalg.inv(prev.calib.global_from_ego) @ cur.calib.global_from_ego
            np.testing.assert_allclose(cur.calib.prev_ego_from_ego, expected, atol=1e-9)
            assert cur.meta.prev == prev.meta.token and prev.meta.next == cur.meta.token
        assert all(s.occupancy.semantics.shape == GRID.shape for s in got)
    # the last sample of the world has only its occupancy file: packed, with the other flags false
    last = list(open_shards(out, split="val"))[-1]
    assert last.supervision.occupancy and not last.supervision.planning and last.ego is None
    report = verify_shards(out, progress=False)
    assert report.ok and report.samples_checked == 12, report.describe()
    text = inspect_shards(out).describe()
    assert "train-000000.tar" in text and "val-000000.tar" in text and "planning" in text and "5 / 6" in text


def test_limits_close_shards_between_scenes(world, tmp_path):
    one = _run(world, tmp_path / "one")
    assert (one.shards_written, one.num_samples) == (1, 12)
    for name, limits in (("count", ShardLimits(maxcount=4)), ("size", ShardLimits(maxsize=1))):
        out = tmp_path / name
        summary = _run(world, out, limits=limits)
        assert summary.shards_written == 2, name  # a scene larger than the limit gets a shard of its own
        manifest = ShardManifest.load(out)
        assert [len(sh.scenes) for sh in manifest.shards] == [1, 1]
        assert [len(sh.samples) for sh in manifest.shards] == [6, 6]
        assert [sh.name for sh in manifest.shards] == ["all-000000.tar", "all-000001.tar"]


def test_parallel_writers_write_the_same_bytes(world, tmp_path):
    limits = ShardLimits(maxcount=6)
    _run(world, tmp_path / "w1", limits=limits, workers=1)
    parallel = _run(world, tmp_path / "w2", limits=limits, workers=2)
    assert parallel.shards_written == 2
    assert _tars(tmp_path / "w1") == _tars(tmp_path / "w2")
    assert (tmp_path / "w1" / "manifest.json").read_bytes() == (tmp_path / "w2" / "manifest.json").read_bytes()


def test_a_killed_run_resumes_to_the_same_bytes(world, tmp_path, monkeypatch):
    limits = ShardLimits(maxcount=6)
    reference = tmp_path / "reference"
    _run(world, reference, limits=limits)
    out = tmp_path / "killed"
    real_write = shards.build.write_shard
    calls = []

    def dying_write(plan, *args, **kwargs):
        calls.append(plan.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the run dies while writing its second shard
        return real_write(plan, *args, **kwargs)

    monkeypatch.setattr(shards.build, "write_shard", dying_write)
    with pytest.raises(KeyboardInterrupt):
        _run(world, out, limits=limits)
    monkeypatch.undo()
    # what a SIGKILL would leave: the finished first shard, a half-written temporary, no manifest
    assert sorted(p.name for p in out.glob("*.tar")) == ["all-000000.tar"]
    assert not (out / "manifest.json").exists()
    (out / ".all-000001.tar.tmp").write_bytes(b"half a shard")
    resumed = _run(world, out, limits=limits)
    assert (resumed.shards_reused, resumed.shards_written) == (1, 1)
    assert _tars(out) == _tars(reference)
    assert (out / "manifest.json").read_bytes() == (reference / "manifest.json").read_bytes()
    assert not list(out.glob(".*.tmp"))
    again = _run(world, out, limits=limits)
    assert (again.shards_reused, again.shards_written) == (2, 0)


def test_changed_labels_rewrite_only_their_shard(world, tmp_path):
    root, labels, src = world
    copy = tmp_path / "labels"
    shutil.copytree(labels, copy)
    limits = ShardLimits(maxcount=6)
    out = tmp_path / "s"
    write_shards(ShardConfig(root, VERSION, copy, out, limits=limits, progress=False))
    before = _tars(out)
    scene = src.scenes()[1]
    token = scene.sample_tokens[0]
    np.savez_compressed(copy / scene.name / token / "map.npz", **label_arrays(token, GRID, seed=7)["map"])
    summary = write_shards(ShardConfig(root, VERSION, copy, out, limits=limits, progress=False))
    assert (summary.shards_reused, summary.shards_written) == (1, 1)
    after = _tars(out)
    assert after["all-000000.tar"] == before["all-000000.tar"]
    assert after["all-000001.tar"] != before["all-000001.tar"]
    assert verify_shards(out, progress=False).ok


def test_shard_truncated_between_samples(world, tmp_path):
    out = tmp_path / "s"
    _run(world, out, "train")
    manifest = ShardManifest.load(out)
    shard = manifest.split("train").shards[0]
    path = out / shard.name
    path.write_bytes(path.read_bytes()[:shard.samples[3].offset])  # three whole samples remain
    with pytest.raises(DataError, match="before its last sample") as err:
        list(open_shards(out))
    assert err.value.sample == shard.samples[2].token and shard.name in str(err.value)
    report = verify_shards(out, progress=False)
    assert any(p.sample == shard.samples[3].token and "first one missing" in p.message for p in report.problems)


def test_a_folder_of_another_origin_is_refused(world, realdata_dir, tmp_path):
    out = tmp_path / "s"
    _run(world, out, "train")
    other = ShardConfig(realdata_dir / "nuscenes-keyframe", "v1.0-mini", None, out, split="train", progress=False)
    with pytest.raises(DataError, match="another dataroot"):
        write_shards(other)
    summary = write_shards(ShardConfig(**{**other.__dict__, "overwrite": True}))
    assert summary.num_samples == 1
    assert [s.name for s in ShardManifest.load(out).splits] == ["train"]
    assert verify_shards(out, progress=False).ok
