"""The two console scripts end to end: gaussianad-train on a shard pattern, then gaussianad-eval."""

from __future__ import annotations

import json
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
import train_data
from typer.testing import CliRunner

from cli.eval import app as eval_app
from cli.train import app as train_app
from datatools.supervision import SUPERVISION_FLAGS
from model.eval.evaluate import upsample_labels
from model.eval.metrics.baselines import fit_training_priors
from model.eval.metrics.occupancy import occupancy_metrics
from model.train.train_config import preset_train_config
from shards.reader import open_shards

runner = CliRunner()
EVAL_SAMPLES = 8


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "train_shards", flags_of=train_data.mixed_flags)


def _overrides() -> list[str]:
    return [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()]


@pytest.fixture(scope="module")
def trained(shard_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli_run")
    pattern = str(shard_dir / "all-{000000..000002}.tar")
    res = runner.invoke(train_app, ["--shards", pattern, "--config", "tiny", "--steps", "3", "--out", str(out),
                                    "--no-progress", *_overrides(), "train.batch_size=1", "train.num_workers=0",
                                    "train.checkpoint_every=2"])
    assert res.exit_code == 0, res.output
    assert "trained steps 0..3" in res.output
    return out


@pytest.mark.slow
def test_train_writes_metrics_checkpoints_and_tensorboard(trained):
    records = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert records and all({"step", "loss"} <= set(r) for r in records) and records[-1]["step"] == 3
    assert sorted(p.name for p in (trained / "checkpoints").iterdir()) == ["last.pt", "step-00000002.pt",
                                                                          "step-00000003.pt"]
    last = (trained / "checkpoints" / "last.pt").read_bytes()
    assert last == (trained / "checkpoints" / "step-00000003.pt").read_bytes()
    assert any(p.name.startswith("events.out.tfevents") for p in (trained / "tensorboard").iterdir())
    recorded = json.loads((trained / "config.json").read_text())["train"]
    assert recorded["steps"] == 3
    assert recorded["lr"] == preset_train_config("tiny").lr            # --config tiny brings its trainer defaults


@pytest.mark.slow
def test_resume_continues_to_a_larger_budget(trained, shard_dir):
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--steps", "4", "--out", str(trained), "--resume",
                                    "--no-progress", *_overrides(), "train.batch_size=1", "train.num_workers=0",
                                    "train.checkpoint_every=2"])
    assert res.exit_code == 0, res.output
    assert "trained steps 3..4" in res.output
    steps = [json.loads(line)["step"] for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 4


def test_bad_overrides_and_inputs_fail_with_a_message(tmp_path, shard_dir):
    res = runner.invoke(train_app, ["--shards", str(shard_dir / "all-000000.tar"), "--out", str(tmp_path),
                                    "train.learning_rate=1"])
    assert res.exit_code != 0 and "unknown train config key" in res.output
    res = runner.invoke(train_app, ["--shards", str(shard_dir / "all-000000.tar"), "--out", str(tmp_path),
                                    "model.num_gausians=3"])
    assert res.exit_code != 0 and "unknown config key" in res.output
    res = runner.invoke(train_app, ["--shards", str(shard_dir / "all-000000.tar"), "--out", str(tmp_path),
                                    "train.scene_sequential=false"])
    assert res.exit_code == 2 and "history_frames=1 needs the previous keyframes" in res.output
    res = runner.invoke(train_app, ["--shards", str(tmp_path / "missing.tar"), "--out", str(tmp_path)])
    assert res.exit_code == 1 and "does not exist" in res.output
    res = runner.invoke(train_app, ["--shards", str(shard_dir / "all-000000.tar"), "--out", str(tmp_path / "x"),
                                    "--resume"])
    assert res.exit_code == 1 and "nothing to resume" in res.output


@pytest.mark.slow
@pytest.mark.parametrize("with_dataroot", [True, False])
def test_eval_writes_every_metric_and_prints_the_table(trained, shard_dir, tmp_path, with_dataroot):
    out = tmp_path / "metrics.json"
    args = ["--checkpoint", str(trained / "checkpoints" / "step-00000003.pt"), "--manifest",
            str(shard_dir / "manifest.json"), "--out", str(out), "--no-progress", "--device", "cpu",
            "--max-samples", str(EVAL_SAMPLES)]
    if with_dataroot:
        args += ["--dataroot", str(shard_dir.parent / "data"), "--render", "2"]
    else:
        args += ["--baseline-split", "all"]  # these shards have one split, "all"
    res = runner.invoke(eval_app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    manifest = json.loads((shard_dir / "manifest.json").read_text())
    flags = [dict(zip(SUPERVISION_FLAGS, s["supervision"])) for sp in manifest["splits"].values()
             for sh in sp["shards"] for s in sh["samples"]][:EVAL_SAMPLES]  # shard order
    assert doc["num_samples"] == len(flags) == EVAL_SAMPLES
    assert doc["counts"]["occupancy"] == sum(f["occupancy"] for f in flags)
    assert doc["counts"]["planning"] == sum(f["planning"] for f in flags)
    assert doc["counts"]["detection"] == sum(f["detection"] for f in flags)
    assert set(doc["planning"]["l2"]) == {"prefix_mean", "at_time"}
    assert doc["planning"]["l2"]["at_time"]["1s"] > 0
    assert 0 <= doc["occupancy"]["all"]["iou"] <= 1 and doc["occupancy"]["camera_mask"] is not None
    assert set(doc["forecasting"]["miou"]) == {"1s", "2s", "3s", "mean"}
    assert doc["detection"]["gt_source"] == ("dataroot" if with_dataroot else "arrays")
    det = doc["detection"]
    assert 0 <= det["NDS"] <= 1
    # NDS is the devkit's formula of the reported components: (5 mAP + sum of max(0, 1 - TP error)) / 10
    # (an undefined, NaN -> null, error scores 0)
    errs = det["tp_errors"]
    assert set(errs) == {"trans_err", "scale_err", "orient_err", "vel_err", "attr_err"}
    tp = sum(0.0 if e is None else max(0.0, 1.0 - e) for e in errs.values())
    assert det["NDS"] == pytest.approx((5 * det["mAP"] + tp) / 10, abs=1e-6)
    assert set(doc["map"]["ap"]["divider"]) == {"0.5", "1.0", "1.5"}
    for line in ("L2 (m) prefix_mean", "collision (%) at_time", "occupancy (mask_camera)", "4D forecasting", "mAP"):
        assert line in res.output
    base = doc["baselines"]
    if with_dataroot:  # no "train" split: said so, and no baselines
        assert base is None and "no 'train' split" in res.output
    else:
        n_occ = sum(f["occupancy"] for sp in manifest["splits"].values() for sh in sp["shards"]
                    for f in (dict(zip(SUPERVISION_FLAGS, x["supervision"])) for x in sh["samples"]))
        assert base["num_train_samples"]["occupancy"] == n_occ
        assert 0 < base["occupancy"]["prior"]["all"]["iou"] <= 1
        # the prior's scores, recomputed here from the shards: fit on every sample of the "all" split,
        # scored on the evaluated samples that have occupancy
        urls = [str(shard_dir / sh["name"]) for sp in manifest["splits"].values() for sh in sp["shards"]]
        prior = fit_training_priors(open_shards(urls)).occupancy
        gts = [smp.occupancy.semantics for smp in islice(open_shards(urls), EVAL_SAMPLES)
               if smp.supervision.occupancy]
        assert len(gts) == doc["counts"]["occupancy"] > 0
        want = occupancy_metrics(np.stack([prior.labels] * len(gts)), np.stack(gts))
        got = base["occupancy"]["prior"]["all"]
        assert got["iou"] == pytest.approx(want.iou, abs=1e-6) and got["miou"] == pytest.approx(want.miou, abs=1e-6)
        assert got["num_voxels"] == want.num_voxels
        # and the model row is scored on the same voxels
        assert doc["occupancy"]["all"]["num_voxels"] == want.num_voxels
        assert set(base["planning"]) == {"command_mean", "constant_velocity_uses_ego_state"}
        assert base["planning"]["command_mean"]["l2"]["prefix_mean"]["1s"] >= 0
        assert set(base["forecasting"]) == {"prior", "copy_paste_oracle"}
        for line in ("prior: per-voxel class", "prior: per-command mean trajectory",
                     "constant velocity (uses ego state)", "Copy&Paste of the present labels (oracle)"):
            assert line in res.output
    pictures = sorted((tmp_path / "eval_pictures").glob("*.png")) if with_dataroot else []
    assert len(pictures) == (2 if with_dataroot else 0)


def test_coarse_predictions_are_compared_at_label_resolution():
    pred = np.arange(8).reshape(2, 2, 2)
    up = upsample_labels(pred, (4, 4, 2))
    assert up.shape == (4, 4, 2) and np.array_equal(up[2:, :2, 1], np.full((2, 2), pred[1, 0, 1]))
