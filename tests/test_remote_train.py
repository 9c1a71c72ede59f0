"""`gaussianad-train` and `gaussianad-eval` from a manifest URL (a real HTTP server on 127.0.0.1):
the same losses and metrics as from the local folder, also when the server cuts each shard's first
connection."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import train_data
from http_shards import Faults, ShardServer
from typer.testing import CliRunner

from cli.eval import app as eval_app
from cli.train import app as train_app
from shards.manifest import ShardManifest

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]
STEPS = 3


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "remote_train_shards", scenes=3, samples=3,
                                   maxcount=3, flags_of=train_data.mixed_flags)


def _train(manifest: str, out: Path) -> list[dict]:
    overrides = [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()]
    res = runner.invoke(train_app, ["--manifest", manifest, "--split", "all", "--config", "tiny", "--steps", str(STEPS), "--out",
                                    str(out), "--no-progress", *overrides, "train.batch_size=2",
                                    "train.num_workers=1", "train.deterministic=true", "train.log_every=1",
                                    "train.checkpoint_every=1000"])
    assert res.exit_code == 0, res.output
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _losses(records: list[dict]) -> list[tuple]:
    return [(r["step"], r["loss"], r["grad_norm"]) + tuple(sorted((k, v) for k, v in r.items() if k.startswith(
        "samples/"))) for r in records]


def _eval(checkpoint: Path, manifest: str, out: Path) -> dict:
    res = runner.invoke(eval_app, ["--checkpoint", str(checkpoint), "--manifest", manifest, "--out", str(out),
                                   "--no-progress", "--device", "cpu", "--max-samples", "4", "--baseline-split", "all"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    doc.pop("checkpoint")
    doc["baselines"].pop("source", None)
    return doc


@pytest.fixture(scope="module")
def local_run(shard_dir, tmp_path_factory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("local_run")
    return out, _train(str(shard_dir / "manifest.json"), out)


@pytest.mark.slow
def test_train_and_eval_from_a_url_equal_the_local_folder(shard_dir, local_run, tmp_path):
    local_out, local = local_run
    with ShardServer(shard_dir) as server:
        remote = _train(f"{server.url}/manifest.json", tmp_path / "run")
        checkpoint = local_out / "checkpoints" / "last.pt"
        remote_eval = _eval(checkpoint, f"{server.url}/manifest.json", tmp_path / "remote.json")
    assert len(local) == STEPS and _losses(remote) == _losses(local)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())["data"]
    assert recorded["manifest"] == f"{server.url}/manifest.json"
    assert recorded["urls"] == [f"{server.url}/{sh.name}" for sh in ShardManifest.load(shard_dir).shards]
    local_eval = _eval(checkpoint, str(shard_dir / "manifest.json"), tmp_path / "local.json")
    assert remote_eval == local_eval
    assert remote_eval["ablations"]["donors"]["missing"] is None  # donors were read by byte range
    assert any(rng is not None for m, p, rng, _ in server.log if m == "GET" and p.endswith(".tar"))


@pytest.mark.slow
def test_training_through_dropped_connections_sees_the_clean_runs_samples(shard_dir, local_run, tmp_path,
                                                                          monkeypatch):
    monkeypatch.setenv("GAUSSIANAD_READ_BACKOFF", "0.01")
    _, local = local_run
    with ShardServer(shard_dir, Faults(cut_after=30_000)) as server:
        remote = _train(f"{server.url}/manifest.json", tmp_path / "run")
    assert _losses(remote) == _losses(local)
    gets = server.gets()
    assert len(gets) > len(set(gets))  # shards were cut and read again


@pytest.mark.slow
def test_two_ddp_ranks_through_dropped_connections_take_the_same_steps(shard_dir, tmp_path):
    out = tmp_path / "ddp"
    overrides = [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()]
    with ShardServer(shard_dir, Faults(cut_after=30_000)) as server:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1", "--nproc_per_node",
               "2", "-m", "cli.train", "--manifest", f"{server.url}/manifest.json", "--split", "all", "--config", "tiny", "--steps",
               str(STEPS), "--out", str(out), "--no-progress", *overrides, "train.batch_size=1",
               "train.num_workers=0", "train.log_every=1", "train.checkpoint_every=1000"]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "GAUSSIANAD_READ_BACKOFF": "0.01"}
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reports = [json.loads((out / "ranks" / f"rank-{r:05d}.json").read_text()) for r in range(2)]
    assert reports[0]["steps"] == reports[1]["steps"] == STEPS
    assert reports[0]["param_sha256"] == reports[1]["param_sha256"]
    gets = server.gets()
    assert len(gets) > len(set(gets))  # shards were cut and read again


def test_training_from_a_server_that_always_fails_stops_naming_the_shard(shard_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("GAUSSIANAD_READ_ATTEMPTS", "3")
    monkeypatch.setenv("GAUSSIANAD_READ_BACKOFF", "0.05")
    overrides = [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()]
    with ShardServer(shard_dir, Faults(always_503=True)) as server:
        res = runner.invoke(train_app, ["--manifest", server.url, "--split", "all", "--config", "tiny", "--steps", "2", "--out",
                                        str(tmp_path / "run"), "--no-progress", *overrides, "train.num_workers=1"])
    shards = {f"{server.url}/{sh.name}" for sh in ShardManifest.load(shard_dir).shards}
    assert res.exit_code == 1
    line = res.output.strip().splitlines()[-1]
    assert line.startswith("error: unreachable after 3 tries (HTTP 503 Service Unavailable) | file: ")
    assert line.split("| file: ", 1)[1] in shards
    tries = [p for m, p, *_ in server.log if m == "GET" and p.endswith(".tar")]
    assert max(tries.count(p) for p in set(tries)) == 3  # the retry budget, no more
