"""Damaged shards: a truncated shard, a flipped byte, a missing member and an unknown schema version
are each caught by ``verify`` (naming shard and sample) and by the reader (a DataError naming both)."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
import zlib
from pathlib import Path

import pytest
from shards_labels import write_label_store

from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID
from shards.build import ShardConfig, write_shards
from shards.manifest import ShardManifest
from shards.reader import open_shards, shard_urls
from shards.schema import canonical_json
from shards.verify import verify_shards

TOKEN = "e93e98b63d3b40209056d129dc53ceee"
SHARD = "train-000000.tar"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory, realdata_dir) -> Path:
    tmp = tmp_path_factory.mktemp("corrupt")
    write_label_store(tmp / "labels", [("scene-0001", TOKEN)], DEFAULT_GRID)
    write_shards(ShardConfig(realdata_dir / "nuscenes-keyframe", "v1.0-mini", tmp / "labels", tmp / "shards",
                             split="train", progress=False))
    assert verify_shards(tmp / "shards", progress=False).ok
    return tmp / "shards"


@pytest.fixture()
def shards(pristine, tmp_path) -> Path:
    out = tmp_path / "shards"
    shutil.copytree(pristine, out)
    return out


def _members(path: Path) -> dict[str, tarfile.TarInfo]:
    with tarfile.open(path) as tar:
        return {info.name.partition(".")[2]: info for info in tar.getmembers()}


def _rewrite(path: Path, change) -> None:
    """Rewrite a shard's members through ``change(dict member -> bytes)`` (order kept)."""
    with tarfile.open(path) as tar:
        members = {i.name.partition(".")[2]: tar.extractfile(i).read() for i in tar.getmembers()}
    key = TOKEN
    members = change(members)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(f"{key}.{name}")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    path.write_bytes(buf.getvalue())


def _assert_caught(folder: Path, reader_match: str, verify_match: str, kind: str = "corrupt_shard") -> None:
    report = verify_shards(folder, progress=False)
    assert not report.ok
    named = [p for p in report.problems if p.shard == SHARD and p.sample == TOKEN]
    assert any(verify_match in p.message for p in named), report.describe()
    with pytest.raises(DataError, match=reader_match) as err:
        list(open_shards(folder))
    assert err.value.kind == kind
    assert SHARD in str(err.value)


@pytest.mark.parametrize("where", ["inside a member", "at a member boundary"])
def test_truncated_shard(shards, where):
    path = shards / SHARD
    data = path.read_bytes()
    info = _members(path)["cam_front.jpg"]
    cut = info.offset_data + info.size // 2 if where == "inside a member" else info.offset
    path.write_bytes(data[:cut])
    if where == "inside a member":
        _assert_caught(shards, "unexpected end of data", "tar cannot be read")
    else:  # tar ends cleanly there: the sample lacks the rest of its members
        _assert_caught(shards, "is missing \\(listed in meta.json\\)", "is missing (listed in meta.json)")
    assert any("truncated" in p.message for p in verify_shards(shards, progress=False).problems)


@pytest.mark.parametrize("member", ["meta.json", "calib.npz", "cam_front.jpg", "occ.npz", "agents.npz"])
def test_flipped_byte_in_a_member(shards, member):
    path = shards / SHARD
    info = _members(path)[member]
    data = bytearray(path.read_bytes())
    data[info.offset_data + info.size // 2] ^= 0x04
    path.write_bytes(bytes(data))
    want = "meta.json" if member == "meta.json" else f"member {member}"
    _assert_caught(shards, want, want)
    assert any("SHA-256" in p.message for p in verify_shards(shards, progress=False).problems)


def test_flipped_byte_in_a_tar_header(shards):
    path = shards / SHARD
    info = _members(path)["cam_back.jpg"]
    data = bytearray(path.read_bytes())
    data[info.offset + 10] ^= 0x01  # inside the member's name: the header checksum no longer matches
    path.write_bytes(bytes(data))
    _assert_caught(shards, "is missing", "is missing")


def test_missing_member(shards):
    _rewrite(shards / SHARD, lambda m: {k: v for k, v in m.items() if k != "cam_back.jpg"})
    _assert_caught(shards, "member cam_back.jpg is missing", "member cam_back.jpg is missing")


def test_unknown_schema_version_in_a_sample(shards):
    def bump(members: dict) -> dict:
        meta = json.loads(members["meta.json"])
        meta.pop("meta_crc32")
        meta["schema_version"] = 99
        meta["meta_crc32"] = f"{zlib.crc32(canonical_json(meta)):08x}"
        return {**members, "meta.json": canonical_json(meta)}

    _rewrite(shards / SHARD, bump)
    _assert_caught(shards, "schema version 99", "schema version 99", kind="unknown_schema")


def test_unknown_schema_version_in_the_manifest(shards):
    path = shards / "manifest.json"
    doc = json.loads(path.read_text())
    doc["schema_version"] = 99
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError, match="schema version 99") as err:
        shard_urls(shards)
    assert err.value.kind == "unknown_schema"
    with pytest.raises(DataError, match="schema version 99"):
        list(open_shards(shards))
    report = verify_shards(shards, progress=False)
    assert not report.ok and "schema version 99" in report.describe()


def test_manifest_counts_and_parquet_must_match(shards):
    path = shards / "manifest.json"
    doc = json.loads(path.read_text())
    doc["splits"]["train"]["shards"][0]["samples"][0]["supervision"][0] = False
    path.write_text(json.dumps(doc))
    report = verify_shards(shards, progress=False)
    messages = report.describe()
    assert "supervision flags differ from the manifest" in messages
    assert "recorded counts disagree" in messages and "manifest.parquet" in messages
    (shards / "stray.tar").write_bytes(b"")
    assert "not in the manifest" in verify_shards(shards, progress=False).describe()
    ShardManifest.load(shards)  # still a readable manifest: verify reports, it does not crash


def test_a_label_manifest_without_a_grid_is_refused_by_name(tmp_path) -> None:
    """The default grid changed between versions, so a store that does not say its grid is not read
    with a guessed one."""
    from shards.label_store import open_label_store

    write_label_store(tmp_path, [("scene-a", "a" * 32)], DEFAULT_GRID)
    path = tmp_path / "manifest.json"
    doc = json.loads(path.read_text())
    assert open_label_store(tmp_path).grid == DEFAULT_GRID
    del doc["grid"]
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError, match="no grid") as err:
        open_label_store(tmp_path)
    assert err.value.path == str(path)


def _as_version_1(members: dict, keep_depth: bool = False) -> dict:
    """The sample as schema 1 wrote it: no depth.npz member, no camera_depth flag."""
    meta = json.loads(members["meta.json"])
    meta.pop("meta_crc32")
    meta["schema_version"] = 1
    meta["supervision"].pop("camera_depth")
    if not keep_depth:
        meta["members"].pop("depth.npz")
    meta["meta_crc32"] = f"{zlib.crc32(canonical_json(meta)):08x}"
    return {**{k: v for k, v in members.items() if keep_depth or k != "depth.npz"}, "meta.json": canonical_json(meta)}


def test_version_1_samples_and_manifests_are_still_read(shards):
    from shards.reader import decode_sample
    from shards.schema import SCHEMA_VERSION

    assert SCHEMA_VERSION == 2
    with tarfile.open(shards / SHARD) as tar:
        members = {i.name.partition(".")[2]: tar.extractfile(i).read() for i in tar.getmembers()}
    assert "depth.npz" in members
    new = decode_sample({"__key__": TOKEN, "__url__": SHARD, **members})
    assert new.supervision.camera_depth and new.depth is not None
    old = decode_sample({"__key__": TOKEN, "__url__": SHARD, **_as_version_1(members)})
    assert old.meta.schema_version == 1 and not old.supervision.camera_depth and old.depth is None
    assert old.occupancy.semantics.tobytes() == new.occupancy.semantics.tobytes() and old.supervision.map == new.supervision.map
    with pytest.raises(DataError, match="depth.npz is not part of schema 1"):
        decode_sample({"__key__": TOKEN, "__url__": SHARD, **_as_version_1(members, keep_depth=True)})

    doc = json.loads((shards / "manifest.json").read_text())
    doc["schema_version"] = 1
    doc["supervision_flags"].remove("camera_depth")
    for split in doc["splits"].values():
        split["supervision_counts"].pop("camera_depth")
        for sh in split["shards"]:
            sh["supervision_counts"].pop("camera_depth")
            for s in sh["samples"]:
                s["supervision"] = s["supervision"][:-1]
    manifest = ShardManifest.from_dict(doc)
    assert manifest.schema_version == 1
    assert manifest.shards[0].samples[0].supervision == old.supervision.as_tuple()
    doc["supervision_flags"] = doc["supervision_flags"][1:]  # not a prefix: refused
    with pytest.raises(DataError, match="manifest lists flags"):
        ShardManifest.from_dict(doc)
