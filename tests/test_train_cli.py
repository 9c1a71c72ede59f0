"""The two console scripts end to end: gaussianad-train on a shard pattern, then gaussianad-eval."""

from __future__ import annotations

import json
import shutil
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
import train_data
from cli_output import unboxed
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
def test_resume_continues_an_interrupted_run(trained, shard_dir, tmp_path):
    # the run as it was after its step-2 checkpoint; --resume takes its configuration from its config.json
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(trained / "checkpoints" / "step-00000002.pt", run / "checkpoints")
    for name in ("config.json", "metrics.jsonl"):
        shutil.copy(trained / name, run)
    res = runner.invoke(train_app, ["--manifest", str(shard_dir), "--split", "all", "--resume", str(run), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "trained steps 2..3" in res.output
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 3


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
    (tmp_path / "x").mkdir()
    res = runner.invoke(train_app, ["--shards", str(shard_dir / "all-000000.tar"), "--resume", str(tmp_path / "x"),
                                    "--config", "tiny"])
    assert res.exit_code == 1 and "nothing to resume" in res.output
    res = runner.invoke(train_app, ["--shards", str(shard_dir / "all-000000.tar"), "--resume", str(tmp_path / "y")])
    assert res.exit_code == 2 and "doesnotexist" in unboxed(res.output)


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
    # the camera ablation, on by default: both ablated passes scored like the model, on the same samples
    abl = doc["ablations"]
    assert abl["donors"]["source"] == "evaluated split"
    scenes = sorted({sh_scene for sp in manifest["splits"].values() for sh in sp["shards"] for sh_scene in sh["scenes"]})
    assert abl["donors"]["scenes"] == {s: scenes[(i + 1) % len(scenes)] for i, s in enumerate(scenes)}
    for name in ("swapped_images", "blank_images"):
        assert set(abl[name]) == {"counts", "planning", "occupancy", "forecasting", "detection", "map", "lifter_depth"}
        assert abl[name]["counts"] == doc["counts"]
        assert abl[name]["occupancy"]["all"]["num_voxels"] == doc["occupancy"]["all"]["num_voxels"]
        assert abl[name]["detection"]["gt_source"] == doc["detection"]["gt_source"]
        gain = abl["camera_gain"][name]
        assert gain["occupancy"]["all"]["iou"] == pytest.approx(
            doc["occupancy"]["all"]["iou"] - abl[name]["occupancy"]["all"]["iou"])
        ablated_l2, model_l2 = abl[name]["planning"]["l2"]["prefix_mean"]["avg"], doc["planning"]["l2"]["prefix_mean"]["avg"]
        if ablated_l2 is None or model_l2 is None:       # no sample reaches 2 s / 3 s on these short scenes
            assert gain["plan_l2_prefix_mean_avg"] is None
        else:                                            # the sign: positive when the cameras helped
            assert gain["plan_l2_prefix_mean_avg"] == pytest.approx(ablated_l2 - model_l2)
    assert isinstance(abl["not_using_cameras"], bool)
    lines = res.output.splitlines()
    occ = next(i for i, x in enumerate(lines) if x.startswith("occupancy (all voxels)"))
    assert lines[occ + 1].lstrip().startswith("swapped images") and lines[occ + 2].lstrip().startswith("blank images")
    assert "what the cameras gave" in res.output
    assert ("not using its cameras" in res.output) == abl["not_using_cameras"]


def test_coarse_predictions_are_compared_at_label_resolution():
    pred = np.arange(8).reshape(2, 2, 2)
    up = upsample_labels(pred, (4, 4, 2))
    assert up.shape == (4, 4, 2) and np.array_equal(up[2:, :2, 1], np.full((2, 2), pred[1, 0, 1]))


def _eval(trained: Path, out: Path, *args: str):
    res = runner.invoke(eval_app, ["--checkpoint", str(trained / "checkpoints" / "step-00000003.pt"), "--out", str(out),
                                   "--no-progress", "--device", "cpu", *args])
    assert res.exit_code == 0, res.output
    return res, json.loads(out.read_text())


@pytest.mark.slow
def test_no_ablation_leaves_the_ablation_out(trained, shard_dir, tmp_path):
    res, doc = _eval(trained, tmp_path / "m.json", "--manifest", str(shard_dir), "--max-samples", "2",
                     "--no-ablation")
    assert doc["ablations"] is None and doc["occupancy"]["all"] is not None
    assert "swapped images" not in res.output and "blank images" not in res.output
    assert "what the cameras gave" not in res.output


def _resplit(shard_dir: Path, folder: Path, splits: dict[str, list[str]]) -> Path:
    """The same shards under a manifest whose splits are ``{split: [shard names]}``."""
    folder.mkdir()
    doc = json.loads((shard_dir / "manifest.json").read_text())
    shards = {sh["name"]: sh for sp in doc["splits"].values() for sh in sp["shards"]}
    for name in shards:
        (folder / name).symlink_to(shard_dir / name)
    doc["splits"] = {split: {"num_scenes": len({s for n in names for s in shards[n]["scenes"]}),
                             "shards": [shards[n] for n in names], "problems": []}
                     for split, names in splits.items()}
    (folder / "manifest.json").write_text(json.dumps(doc))
    return folder / "manifest.json"


@pytest.mark.slow
def test_a_single_scene_split_takes_its_donors_from_the_training_split(trained, shard_dir, tmp_path):
    # all-000002.tar holds one scene (synth-0004); the other two shards hold the four others
    manifest = _resplit(shard_dir, tmp_path / "split", {"val": ["all-000002.tar"],
                                                         "train": ["all-000000.tar", "all-000001.tar"]})
    res, doc = _eval(trained, tmp_path / "m.json", "--manifest", str(manifest), "--split", "val",
                     "--max-samples", "2")
    donors = doc["ablations"]["donors"]
    assert donors["source"] == "training split" and donors["scenes"] == {"synth-0004": "synth-0000"}
    assert doc["ablations"]["swapped_images"]["counts"] == doc["counts"]
    assert "swapped images from another scene of the training split" in res.output
    # the same without baselines: the donors still come from the training split
    _, doc = _eval(trained, tmp_path / "n.json", "--manifest", str(manifest), "--split", "val", "--max-samples", "1",
                   "--no-baselines")
    assert doc["baselines"] is None and doc["ablations"]["donors"]["scenes"] == {"synth-0004": "synth-0000"}
    # no other scene anywhere: said so in the report and the table, and the blank pass still runs
    alone = _resplit(shard_dir, tmp_path / "alone", {"val": ["all-000002.tar"], "train": ["all-000002.tar"]})
    res, doc = _eval(trained, tmp_path / "o.json", "--manifest", str(alone), "--split", "val", "--max-samples", "1")
    abl = doc["ablations"]
    assert abl["swapped_images"] is None and abl["camera_gain"]["swapped_images"] is None
    assert "one scene" in abl["donors"]["missing"] and abl["blank_images"]["counts"] == doc["counts"]
    assert f"swapped images            not run: {abl['donors']['missing']}" in res.output


@pytest.mark.slow
def test_swapped_and_blank_images_change_the_prediction(trained, shard_dir):
    import torch

    from model.config import config_from_dict
    from model.data.packed import pack_samples
    from model.eval.ablation import blank_images, swap_images
    from model.nn.gaussianad import build_model
    from model.train.checkpoint import load_checkpoint

    ck = load_checkpoint(trained / "checkpoints" / "step-00000003.pt")
    cfg = config_from_dict(ck.config["model"])
    model = build_model(cfg)
    model.load_state_dict(ck.model)
    model.eval()
    size = tuple(cfg.model.image_size)
    samples = list(islice(open_shards(train_data.shard_paths(shard_dir)), 8))
    donor = next(s for s in samples if s.meta.scene != samples[0].meta.scene)
    changed = []
    with torch.no_grad():
        for sample in samples[:2]:
            packed = pack_samples([sample], size, None, grid=cfg.model.label_grid)
            swapped = swap_images(packed, sample, donor.jpeg, size, True)
            # only the pixels change: calibration, projections, ego state and labels stay the sample's own
            assert not torch.equal(swapped.images, packed.images)
            for name in ("img_from_ego", "intrinsics", "ego_from_cam", "occ_semantics", "ego_future", "command"):
                assert torch.equal(getattr(swapped, name), getattr(packed, name)), name
            batch = packed.to("cpu")
            blank = blank_images(batch)
            assert torch.count_nonzero(blank.images) == 0 and torch.count_nonzero(batch.images) > 0
            real = model(batch).occ_log_probs
            changed.append((real - model(swapped.to("cpu")).occ_log_probs).abs().max().item())
            assert not torch.equal(real, model(blank).occ_log_probs)
    # the trained checkpoint reads its images: another scene's move its occupancy probabilities
    assert min(changed) > 1e-4
