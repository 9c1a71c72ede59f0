"""The streaming pipeline on real (small synthetic) shards: typed batches, splitting, replay, scene order."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import train_data

from datatools.errors import DataError
from datatools.supervision import SUPERVISION_FLAGS
from model.data.loader import StreamConfig, build_loader, resolve_data_source, slot_shards
from model.data.packed import choose_reduce
from shards.reader import open_shards
from shards.schema import SCHEMA_VERSION


@pytest.fixture(scope="session")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "train_shards", flags_of=train_data.mixed_flags)


def _cfg(shard_dir: Path, **kw) -> StreamConfig:
    base = dict(urls=tuple(train_data.shard_paths(shard_dir)), batch_size=2, num_workers=0, image_size=(64, 112),
                grid=train_data.GRID, shuffle_buffer=8, seed=3)
    base.update(kw)
    return StreamConfig(**base)


def _take(cfg: StreamConfig, n: int):
    return list(itertools.islice(build_loader(cfg), n))


def _manifest_flags(shard_dir: Path) -> dict[str, dict[str, bool]]:
    doc = json.loads((shard_dir / "manifest.json").read_text())
    return {s["token"]: dict(zip(SUPERVISION_FLAGS, s["supervision"]))
            for sp in doc["splits"].values() for sh in sp["shards"] for s in sh["samples"]}


def test_batches_follow_the_contract_and_carry_each_samples_flags(shard_dir):
    flags = _manifest_flags(shard_dir)
    batches = [p.to("cpu") for p in _take(_cfg(shard_dir), 3)]
    for b in batches:
        b.validate()
        assert b.images.shape[-2:] == (64, 112) and b.occ_semantics.shape[1:] == train_data.GRID.shape
        for i, token in enumerate(b.tokens):
            for name in SUPERVISION_FLAGS:
                assert bool(getattr(b.supervision, name)[i]) == flags[token][name], (token, name)
            if not flags[token]["occupancy"]:
                assert int(b.occ_semantics[i].max()) == 0  # absent labels are "ignore"
            if not flags[token]["detection"]:
                assert not b.gt_box_mask[i].any()
        assert b.is_first.all()  # random mode: no temporal context between batches
    mixed = {tuple(flags[t][f] for f in ("occupancy", "detection", "planning")) for b in batches for t in b.tokens}
    assert len(mixed) >= 2


def test_the_batch_projection_maps_box_centres_like_the_raw_calibration(shard_dir):
    # Without augmentation the model image is the stored image resized to the model width (bottom kept).
    batch = _take(_cfg(shard_dir, augment=False, shuffle_buffer=0), 1)[0]
    sample = next(iter(open_shards(train_data.shard_paths(shard_dir)[0])))
    assert batch.tokens[0] == sample.meta.token
    k = sample.calib.intrinsics[0]
    w, h = sample.calib.image_size[0]
    s = 112 / w
    crop_y = round(h * s) - 64
    point = np.array([10.0, 0.5, 1.0, 1.0])
    cam = np.linalg.inv(sample.calib.ego_from_cam[0]) @ point
    u, v = (k @ cam[:3])[:2] / cam[2]
    expected = np.array([s * (u + 0.5) - 0.5, s * (v + 0.5) - 0.5 - crop_y])
    p = batch.img_from_ego[0, 0].double() @ torch.tensor(point)
    np.testing.assert_allclose((p[:2] / p[2]).numpy(), expected, atol=1e-3)


def test_the_stream_is_deterministic_and_replay_skips_exactly(shard_dir):
    cfg = _cfg(shard_dir, num_workers=2)
    full = _take(cfg, 5)
    again = _take(cfg, 5)
    assert [b.tokens for b in full] == [b.tokens for b in again]
    assert torch.equal(full[4].images, again[4].images)  # same augmentation draws
    resumed = _take(_cfg(shard_dir, num_workers=2, skip_batches=3), 2)
    assert [b.tokens for b in resumed] == [b.tokens for b in full[3:5]]
    assert torch.equal(resumed[1].images, full[4].images) and torch.equal(resumed[1].img_from_ego, full[4].img_from_ego)


def test_ranks_and_workers_get_disjoint_shards_and_no_slot_is_empty():
    urls = [f"s{i}.tar" for i in range(5)]
    slots = [slot_shards(urls, r, 2, w, 2) for r in range(2) for w in range(2)]
    assert all(slots)
    assert sorted(u for s in slots for u in s) == sorted(urls)
    few = [slot_shards(urls[:1], r, 2, w, 2) for r in range(2) for w in range(2)]
    assert few == [["s0.tar"]] * 4  # repeated rather than leaving a rank without data


def test_scene_sequential_slots_walk_their_scenes_in_order(shard_dir):
    cfg = _cfg(shard_dir, scene_sequential=True, num_workers=2, shuffle_buffer=0)
    batches = _take(cfg, 6)
    order = {}
    for sample in open_shards(train_data.shard_paths(shard_dir)):
        order[sample.meta.token] = (sample.meta.scene, sample.meta.sample_index)
    for slot in range(cfg.batch_size):
        seq = [order[b.tokens[slot]] for b in batches]
        firsts = [bool(b.is_first[slot]) for b in batches]
        for (scene_a, idx_a), (scene_b, idx_b), first, a, b in zip(seq, seq[1:], firsts[1:], batches, batches[1:]):
            if scene_a == scene_b:
                assert idx_b == idx_a + 1 and not first
                assert b.prev_tokens[slot] == a.tokens[slot]      # what the temporal state checks
            else:
                assert idx_b == 0 and first and b.prev_tokens[slot] == ""
    assert {order[b.tokens[0]][0] for b in batches}.isdisjoint({order[b.tokens[1]][0] for b in batches})
    resumed = _take(_cfg(shard_dir, scene_sequential=True, num_workers=2, shuffle_buffer=0, skip_batches=4), 2)
    assert [b.tokens for b in resumed] == [b.tokens for b in batches[4:6]]


def test_data_source_from_pattern_and_manifest(shard_dir):
    urls = train_data.shard_paths(shard_dir)
    pattern = str(shard_dir / f"all-{{000000..{len(urls) - 1:06d}}}.tar")
    a = resolve_data_source(shards=pattern)
    b = resolve_data_source(manifest=str(shard_dir / "manifest.json"))
    assert list(a.urls) == urls == list(b.urls)
    assert a.grid == train_data.GRID == b.grid and a.schema_version == b.schema_version == SCHEMA_VERSION
    with pytest.raises(DataError, match="does not exist"):
        resolve_data_source(shards=str(shard_dir / "nope-{0..1}.tar"))
    with pytest.raises(DataError, match="exactly one"):
        resolve_data_source()


def test_dct_reduction_is_picked_from_the_model_width():
    assert choose_reduce(1600, 1600, 1.1) == 1
    assert choose_reduce(1600, 704, 1.1) == 2
    assert choose_reduce(1600, 160, 1.1) == 8
