"""`gaussianad-data verify / inspect / show` on a shard folder's URL (a real HTTP server on 127.0.0.1),
and `gaussianad-data shard --out file://...` (fsspec's local filesystem)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from http_shards import ShardServer, copy_with_flipped_byte, served_shards
from typer.testing import CliRunner

from cli.data import app
from shards.manifest import ShardManifest
from shards.reader import open_shards

runner = CliRunner()


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return served_shards(tmp_path_factory.getbasetemp())


def test_verify_and_inspect_a_url(shard_dir):
    local_inspect = runner.invoke(app, ["inspect", str(shard_dir)])
    with ShardServer(shard_dir) as server:
        verified = runner.invoke(app, ["verify", f"{server.url}/manifest.json", "--quiet"])
        inspected = runner.invoke(app, ["inspect", server.url])
    assert verified.exit_code == 0, verified.output
    assert verified.output.startswith(f"OK: 3 shards, 9 samples checked in {server.url},")
    assert inspected.exit_code == 0, inspected.output
    # the same table, under the URL's name
    assert inspected.output.replace(server.url, str(shard_dir)) == local_inspect.output
    assert "(missing)" not in inspected.output
    assert {m for m, *_ in server.log} == {"GET", "HEAD"}  # inspect asks whether shards exist, reads none


def test_verify_a_url_names_the_damaged_shard(shard_dir, tmp_path):
    entry = ShardManifest.load(shard_dir).shards[1]
    damaged = copy_with_flipped_byte(shard_dir, tmp_path / "s", entry.name, entry.samples[1].offset + 700)
    (damaged / ShardManifest.load(shard_dir).shards[0].name).unlink()
    with ShardServer(damaged) as server:
        verified = runner.invoke(app, ["verify", server.url, "--quiet", "--no-images"])
        inspected = runner.invoke(app, ["inspect", server.url])
    assert verified.exit_code == 1
    first = ShardManifest.load(shard_dir).shards[0].name
    assert f"  {first}: shard file is missing" in verified.output
    assert f"  {entry.name}: SHA-256" in verified.output
    assert f"  {entry.name} sample {entry.samples[1].token}:" in verified.output
    assert f"{first} (missing)" in inspected.output


def test_show_a_sample_from_a_url(shard_dir, tmp_path):
    with ShardServer(shard_dir) as server:
        res = runner.invoke(app, ["show", "--shards", server.url, "--index", "4", "--out", str(tmp_path / "remote"),
                                  "--only", "bev,cameras_occupancy"])
    local = runner.invoke(app, ["show", "--shards", str(shard_dir), "--index", "4", "--out", str(tmp_path / "local"),
                                "--only", "bev,cameras_occupancy"])
    assert res.exit_code == 0 and local.exit_code == 0, res.output + local.output
    for name in ("bev.png", "cameras_occupancy.png"):
        assert (tmp_path / "remote" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()


def test_shard_out_to_a_file_url_writes_the_same_bytes(shard_dir, tmp_path):
    pytest.importorskip("fsspec")
    root = shard_dir.parent
    out = tmp_path / "bucket" / "shards"
    args = ["shard", "--dataroot", str(root / "data"), "--version", "v1.0-synth", "--labels", str(root / "labels"),
            "--maxcount", "3", "--quiet", "--out", f"file://{out}"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "3 shards (3 written, 0 kept)" in res.output and f"-> file://{out}" in res.output
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["manifest.json", "manifest.parquet", *(sh.name for sh in ShardManifest.load(out).shards)])
    assert json.loads((out / "manifest.json").read_text()) == json.loads((shard_dir / "manifest.json").read_text())
    for sh in ShardManifest.load(shard_dir).shards:
        assert (out / sh.name).read_bytes() == (shard_dir / sh.name).read_bytes()
    again = runner.invoke(app, args)  # the shards are there already: only the manifests go up again
    assert again.exit_code == 0 and "3 shards (0 written, 3 kept)" in again.output, again.output
    verified = runner.invoke(app, ["verify", f"file://{out}", "--quiet"])
    assert verified.exit_code == 0, verified.output
    assert [s.meta.token for s in open_shards(f"file://{out}")] == [s.meta.token for s in open_shards(shard_dir)]


def test_a_protocol_without_its_package_is_an_error_naming_it():
    res = runner.invoke(app, ["inspect", "nosuchproto://bucket/shards"])
    assert res.exit_code == 1
    assert res.output.startswith("error: fsspec cannot open nosuchproto:// here")
    assert res.output.rstrip().endswith("| file: nosuchproto://bucket/shards/manifest.json")
    if importlib.util.find_spec("s3fs") is None:
        res = runner.invoke(app, ["inspect", "s3://bucket/shards"])
        assert res.exit_code == 1 and "s3fs" in res.output
