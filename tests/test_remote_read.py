"""Reading shards over HTTP from a real server on 127.0.0.1: the manifest, the shards, byte ranges,
dropped and stalled connections, a server that always fails, credentials kept out of messages."""

from __future__ import annotations

import tarfile
import time
from pathlib import Path

import pytest
import train_data
from http_shards import Faults, ShardServer, copy_with_flipped_byte, served_shards

from datatools.errors import DataError
from model.data.loader import StreamConfig, build_loader, resolve_data_source
from shards.manifest import ShardManifest
from shards.reader import open_shards, shard_urls
from shards.remote import RetryPolicy, read_range, redact
from shards.streaming import tar_samples


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return served_shards(tmp_path_factory.getbasetemp())


@pytest.fixture
def quick_retries(monkeypatch):
    """Three tries, 10 ms apart, a 1 s stall timeout."""
    monkeypatch.setenv("GAUSSIANAD_READ_ATTEMPTS", "3")
    monkeypatch.setenv("GAUSSIANAD_READ_BACKOFF", "0.01")
    monkeypatch.setenv("GAUSSIANAD_READ_TIMEOUT", "1")


def _local(shard_dir: Path) -> list[tuple[str, str, bytes]]:
    return [(s.meta.token, s.meta.scene, s.jpeg[0]) for s in open_shards(shard_dir)]


def _shard_names(shard_dir: Path) -> list[str]:
    return [sh.name for sh in ShardManifest.load(shard_dir).shards]


def test_a_manifest_url_reads_the_same_samples_as_the_folder(shard_dir):
    with ShardServer(shard_dir) as server:
        url = f"{server.url}/manifest.json"
        assert ShardManifest.load(url) == ShardManifest.load(shard_dir)
        assert ShardManifest.load(server.url) == ShardManifest.load(shard_dir)  # a folder URL means its manifest
        assert shard_urls(url) == [f"{server.url}/{n}" for n in _shard_names(shard_dir)]
        got = [(s.meta.token, s.meta.scene, s.jpeg[0]) for s in open_shards(url)]
        data = resolve_data_source(manifest=url)
    assert got == _local(shard_dir) and len(got) == 9
    assert data.urls == tuple(f"{server.url}/{n}" for n in _shard_names(shard_dir))
    assert data.grid == ShardManifest.load(shard_dir).grid and data.manifest == url
    gets = server.gets()
    assert sorted(gets) == sorted(f"/{n}" for n in _shard_names(shard_dir))  # each shard streamed once


def test_a_byte_range_reads_one_sample(shard_dir):
    entry = ShardManifest.load(shard_dir).shards[1]
    sample = entry.samples[1]
    with ShardServer(shard_dir) as server:
        got = read_range(f"{server.url}/{entry.name}", sample.offset, sample.bytes)
    assert got == (shard_dir / entry.name).read_bytes()[sample.offset:sample.offset + sample.bytes]
    assert server.log[-1][2] == f"bytes={sample.offset}-{sample.offset + sample.bytes - 1}"


@pytest.mark.parametrize("cut_after", [700, 40_000])  # inside the first sample; further into the shard
def test_a_dropped_connection_is_read_again_without_duplicates(shard_dir, quick_retries, cut_after):
    size = (shard_dir / _shard_names(shard_dir)[0]).stat().st_size
    assert cut_after < size
    with ShardServer(shard_dir, Faults(cut_after=cut_after)) as server:
        got = [(s.meta.token, s.meta.scene, s.jpeg[0]) for s in open_shards(f"{server.url}/manifest.json")]
    assert got == _local(shard_dir)
    gets = server.gets()
    for name in _shard_names(shard_dir):
        assert gets.count(f"/{name}") == 2  # cut once, then read whole


def test_a_stalled_connection_times_out_and_is_read_again(shard_dir, quick_retries):
    with ShardServer(shard_dir, Faults(stall_after=5000, stall_s=3.0)) as server:
        t0 = time.perf_counter()
        got = [(s.meta.token, s.meta.scene, s.jpeg[0]) for s in open_shards(f"{server.url}/manifest.json")]
        elapsed = time.perf_counter() - t0
    assert got == _local(shard_dir)
    assert elapsed < 3 * 3.0  # each stall ended by the 1 s timeout, not by the server (shards stall in parallel)


def test_a_server_that_always_fails_is_a_named_error_within_the_budget(shard_dir, quick_retries):
    with ShardServer(shard_dir, Faults(always_503=True)) as server:
        urls = shard_urls(f"{server.url}/manifest.json")
        t0 = time.perf_counter()
        with pytest.raises(DataError) as err:
            list(tar_samples(iter([{"url": urls[0]}])))
        elapsed = time.perf_counter() - t0
    assert err.value.kind == "unreachable" and err.value.path == urls[0]
    assert "unreachable after 3 tries" in err.value.message and "503" in err.value.message
    assert elapsed < RetryPolicy.from_env().budget_s + 2.0
    assert server.gets().count(f"/{_shard_names(shard_dir)[0]}") == 3


def test_a_missing_shard_or_manifest_is_named_at_once(shard_dir, quick_retries, tmp_path):
    with ShardServer(tmp_path) as server:
        with pytest.raises(DataError) as err:
            ShardManifest.load(f"{server.url}/shards/manifest.json")
        assert err.value.kind == "missing_manifest" and err.value.path == f"{server.url}/shards/manifest.json"
        with pytest.raises(DataError) as err:
            list(tar_samples(iter([{"url": f"{server.url}/gone.tar"}])))
        assert err.value.kind == "missing_shards" and err.value.path == f"{server.url}/gone.tar"
        assert server.gets() == ["/gone.tar"]  # not retried


def test_credentials_are_sent_but_never_named(shard_dir, quick_retries):
    with ShardServer(shard_dir, Faults(always_503=True)) as server:
        secret = server.url.replace("http://", "http://reader:s3cret@")
        assert ShardManifest.load(f"{secret}/manifest.json") == ShardManifest.load(shard_dir)
        data = resolve_data_source(manifest=f"{secret}/manifest.json")
        with pytest.raises(DataError) as err:
            list(tar_samples(iter([{"url": data.urls[0]}])))
    assert all(auth == "Basic cmVhZGVyOnMzY3JldA==" for *_, auth in server.log)  # reader:s3cret
    assert "s3cret" not in str(err.value) and "s3cret" not in repr(data.to_dict())
    assert redact("https://u:p@host/a/b.tar?X-Amz-Signature=abc") == "https://host/a/b.tar?..."


def test_bad_retry_settings_are_an_error_naming_the_variable(monkeypatch):
    monkeypatch.setenv("GAUSSIANAD_READ_ATTEMPTS", "many")
    with pytest.raises(DataError, match="GAUSSIANAD_READ_ATTEMPTS='many' is not a number"):
        RetryPolicy.from_env()
    monkeypatch.setenv("GAUSSIANAD_READ_ATTEMPTS", "0")
    with pytest.raises(DataError, match="attempts must be >= 1"):
        RetryPolicy.from_env()


@pytest.mark.parametrize("scene_sequential", [True, False])
def test_the_training_stream_over_a_faulty_server_equals_the_local_one(shard_dir, quick_retries, scene_sequential):
    def tokens(urls: tuple[str, ...]) -> list[list[str]]:
        cfg = StreamConfig(urls=urls, batch_size=2, num_workers=1, image_size=(32, 56), grid=train_data.GRID,
                           scene_sequential=scene_sequential, shuffle_buffer=4, seed=3)
        loader = build_loader(cfg)
        return [next(loader).tokens for _ in range(8)]

    local = tokens(tuple(str(shard_dir / n) for n in _shard_names(shard_dir)))
    with ShardServer(shard_dir, Faults(cut_after=20_000)) as server:
        remote = tokens(resolve_data_source(manifest=f"{server.url}/manifest.json").urls)
    assert remote == local
    assert len(server.gets()) > len(set(server.gets()))  # connections were cut and read again


def test_a_damaged_shard_fails_its_checksum_with_its_url_named(shard_dir, quick_retries, tmp_path):
    entry = ShardManifest.load(shard_dir).shards[1]
    with tarfile.open(shard_dir / entry.name) as tar:
        jpeg = tar.getmember(f"{entry.samples[2].token}.cam_front.jpg").offset_data + 100
    damaged = copy_with_flipped_byte(shard_dir, tmp_path / "s", entry.name, jpeg)
    with ShardServer(damaged) as server:
        with pytest.raises(DataError) as err:
            list(open_shards(f"{server.url}/manifest.json"))
    assert err.value.kind == "corrupt_shard" and err.value.path == f"{server.url}/{entry.name}"
    assert err.value.sample == entry.samples[2].token and "CRC-32" in err.value.message
