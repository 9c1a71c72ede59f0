"""Runs from files: ``gaussianad-train --config FILE``, ``--print-config``, ``--resume RUN`` reading the
run's own ``RUN/config.json``, and the refusal of a resume that changes the schedule."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import train_data
from cli_output import unboxed
from typer.testing import CliRunner

from cli.train import app as train_app
from model.train.run_config import resolve_run_config

runner = CliRunner()

# A deterministic two-step run of the shrunken tiny model, logged and checkpointed at every step.
RUN_OVERRIDES = [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()] + [
    "train.batch_size=1", "train.num_workers=0", "train.deterministic=true", "train.log_every=1",
    "train.checkpoint_every=1", "train.tensorboard=false", "train.image_every=0", "train.augment=false"]


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "train_shards", flags_of=train_data.mixed_flags)


@pytest.fixture(scope="module")
def first_run(shard_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("first_run")
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--config", "tiny", "--steps", "2", "--out", str(out),
                                    "--no-progress", *RUN_OVERRIDES])
    assert res.exit_code == 0, res.output
    return out


def _losses(run: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())}


def _printed(*args: str) -> dict:
    res = runner.invoke(train_app, [*args, "--print-config"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_a_run_repeats_from_its_own_record(first_run, shard_dir, tmp_path):
    # the record holds the micro model and the train overrides: nothing is typed again
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--config", str(first_run / "config.json"),
                                    "--out", str(tmp_path / "again"), "--no-progress"])
    assert res.exit_code == 0, res.output
    first, again = (json.loads((run / "config.json").read_text()) for run in (first_run, tmp_path / "again"))
    assert again["model"] == first["model"] and again["train"] == first["train"] and again["data"] == first["data"]
    assert first["train"]["steps"] == 2 and first["model"]["model"]["num_gaussians"] == 256
    assert _losses(tmp_path / "again") == _losses(first_run) and len(_losses(first_run)) == 2


def test_resume_reads_the_run_record_and_refuses_a_changed_schedule(first_run, shard_dir, tmp_path):
    # no --config and no overrides: the run's own configuration, so the checkpoint matches
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--resume", str(first_run), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "trained steps 2..2" in res.output
    # more steps would stretch the cosine schedule the run followed: refused, naming the field
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--resume", str(first_run), "--steps", "3",
                                    "--no-progress"])
    assert res.exit_code == 2, res.output
    assert "train.steps is 3, the checkpoint's 2" in res.stderr and "schedule" in res.stderr
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--resume", str(first_run), "--no-progress",
                                    "train.warmup_steps=1"])
    assert res.exit_code == 2 and "train.warmup_steps is 1" in res.stderr, res.output
    # a field that may change on resume is accepted
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--resume", str(first_run), "--no-progress",
                                    "train.log_every=5"])
    assert res.exit_code == 0, res.output


def test_resume_alone_trains_on_the_shards_the_run_recorded(first_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(first_run, run)
    res = runner.invoke(train_app, ["--resume", str(run), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "trained steps 2..2" in res.output
    # a record without its data section: the error names the record and says what to give
    doc = json.loads((run / "config.json").read_text())
    del doc["data"]
    (run / "config.json").write_text(json.dumps(doc))
    res = runner.invoke(train_app, ["--resume", str(run), "--no-progress"])
    assert res.exit_code == 1 and "give --shards or --manifest" in res.stderr and "config.json" in res.stderr


def test_print_config_prints_the_resolved_config_and_does_not_train(tmp_path):
    doc = _printed("--config", "paper", "--steps", "7", "train.lr=1e-4", "model.num_gaussians=64", "--out",
                   str(tmp_path / "run"))
    assert not (tmp_path / "run").exists()
    assert doc == resolve_run_config("paper", {"model.num_gaussians": "64"},
                                     {"train.lr": "1e-4", "train.steps": "7"}).to_dict()
    assert (doc["preset"], doc["train"]["steps"], doc["train"]["lr"], doc["model"]["num_gaussians"]) == (
        "paper", 7, 1e-4, 64)
    # what it prints is a config file, read back to the same configuration; overrides go on top of it
    (tmp_path / "c.json").write_text(json.dumps(doc))
    assert _printed("--config", str(tmp_path / "c.json")) == doc
    again = _printed("--config", str(tmp_path / "c.json"), "loss.occ_weight=3")
    assert again["loss"]["occ_weight"] == 3 and doc["loss"]["occ_weight"] != 3
    assert {k: v for k, v in again.items() if k != "loss"} == {k: v for k, v in doc.items() if k != "loss"}


def test_a_yaml_file_with_some_sections_applies_them_on_the_preset(tmp_path):
    (tmp_path / "run.yaml").write_text("preset: tiny\nmodel:\n  num_gaussians: 128\n  grid:\n    voxel_size: [1, 1, 1]\n"
                                       "loss:\n  occ_weight: 2\ntrain:\n  lr: 5.0e-4\n  steps: 9\n")
    doc = _printed("--config", str(tmp_path / "run.yaml"))
    want = resolve_run_config("tiny", {"model.num_gaussians": "128", "model.grid.voxel_size": "1,1,1",
                                       "loss.occ_weight": "2"}, {"train.lr": "5e-4", "train.steps": "9"})
    assert doc == want.to_dict() and doc["model"]["grid"]["voxel_size"] == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("content, key", [
    ({"train": {"learning_rate": 1}}, "learning_rate"),
    ({"model": {"num_gausians": 8}}, "num_gausians"),
    ({"optimizer": {}}, "optimizer"),
])
def test_an_unknown_key_in_a_file_is_a_usage_error_naming_key_and_file(tmp_path, content, key):
    path = tmp_path / "bad-config.json"
    path.write_text(json.dumps(content))
    res = runner.invoke(train_app, ["--config", str(path), "--print-config"])
    assert res.exit_code == 2, res.output
    message = unboxed(res.stderr)
    assert key in message and "bad-config.json" in message and ("known:" in message or "keysare" in message)


def test_a_file_that_is_missing_or_malformed_is_a_usage_error(tmp_path):
    (tmp_path / "broken.json").write_text("{not json")
    for name, needle in (("missing.json", "does not exist"), ("broken.json", "not valid JSON")):
        res = runner.invoke(train_app, ["--config", str(tmp_path / name), "--print-config"])
        assert res.exit_code == 2 and needle.replace(" ", "") in unboxed(res.stderr) and name in unboxed(res.stderr)
