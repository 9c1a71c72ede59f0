"""The training loop on real synthetic shards with a shrunken ``tiny`` model (CPU).

One module-level run (8 steps, mixed supervision) serves several checks: the loss goes down, every
loss term is applied to exactly the samples that have its labels, nothing is NaN, checkpoints hold
what they should, and resuming from the step-4 checkpoint reproduces steps 5..8.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import train_data
from torch.nn.modules.module import register_module_forward_pre_hook

from datatools.classes import OCC_EMPTY, OCC_NUM_CLASSES
from model.config import build_config
from model.data.loader import DataSource, StreamConfig, build_loader, resolve_data_source
from model.eval.evaluate import EvalConfig, evaluate
from model.losses.class_weights import occupancy_label_counts
from model.losses.occupancy_loss import class_weights_from_counts
from model.nn.gaussianad import build_model, compute_losses
from model.nn.spconv_compat import describe_backend
from model.nn.temporal import TemporalFusion
from model.nn.weights import random_frozen_backbone
from model.train.checkpoint import load_checkpoint
from model.train.loop import LOSS_TERMS, TrainingDiverged, TrainRun, build_optimizer, stream_config, train
from model.train.train_config import TrainConfig, build_train_config
from shards.reader import open_shards
from shards.schema import SCHEMA_VERSION

STEPS = 8


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "train_shards", flags_of=train_data.mixed_flags)


def _run(shard_dir: Path, out: Path, resume=None, model_over: dict | None = None, **train_over) -> TrainRun:
    over = {"steps": STEPS, "batch_size": 2, "lr": 3e-3, "warmup_steps": 0, "log_every": 1, "checkpoint_every": 4,
            "num_workers": 1, "shuffle_buffer": 8, "augment": False, "seed": 1, "deterministic": True,
            "image_every": 2}
    over.update(train_over)
    # class weights from the training labels: the trainer's default (tiny itself trains unweighted)
    model = build_config("tiny", {**train_data.MICRO_OVERRIDES, "loss.occ_class_weights_from_labels": "true",
                                  **(model_over or {})})
    return TrainRun(out=out, model=model, train=build_train_config(over),
                    data=resolve_data_source(manifest=str(shard_dir / "manifest.json")), resume=resume, progress=False)


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def first_run(shard_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run = _run(shard_dir, out)
    summary = train(run)
    return run, summary


def _fixed_batch(shard_dir: Path, cfg) -> object:
    """Two samples with every label (the first two of flag pattern 'all'), no augmentation."""
    stream = StreamConfig(urls=tuple(train_data.shard_paths(shard_dir)), batch_size=4, num_workers=0,
                          image_size=tuple(cfg.model.image_size), grid=train_data.GRID, shuffle_buffer=0,
                          augment=False)
    return next(build_loader(stream)).to("cpu")


@pytest.mark.slow
def test_training_lowers_the_loss_on_a_fixed_batch(shard_dir, first_run):
    run, summary = first_run
    assert summary.steps == STEPS and summary.nonfinite_skips == 0
    batch = _fixed_batch(shard_dir, run.model)
    torch.manual_seed(run.train.seed)
    before = build_model(run.model)  # the run's initial weights (same seed, same construction)
    after = build_model(run.model)
    after.load_state_dict(load_checkpoint(summary.checkpoint).model)
    with torch.no_grad():
        l0 = compute_losses(before.train()(batch), batch, run.model)
        l1 = compute_losses(after.train()(batch), batch, run.model)
    assert float(l1.total) < 0.95 * float(l0.total), (float(l0.total), float(l1.total))
    for name in ("occupancy", "detection_cls", "detection_box", "map_cls", "future_occupancy"):
        assert float(getattr(l1, name).value) < float(getattr(l0, name).value), name
    # The planner starts at the constant-velocity plan (plan_velocity_base), already close on this
    # batch; in 8 steps shared with the lifter's terms it moves but need not improve on one batch.
    assert float(l1.planning.value) != float(l0.planning.value)


@pytest.mark.slow
def test_tensorboard_gets_prediction_versus_truth_pictures(first_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, _ = first_run
    events = EventAccumulator(str(run.out / "tensorboard"), size_guidance={"images": 0})
    events.Reload()
    images = events.Images("train/prediction_vs_truth")
    # Every second step, when some sample of the batch has occupancy or a trajectory to show.
    stream = itertools.islice(build_loader(stream_config(run, 0, 1, 0, 0)), STEPS)
    shown = [s for s, b in enumerate(stream, 1) if s % 2 == 0 and bool((b.supervision.occupancy |
                                                                        b.supervision.planning).any())]
    assert [im.step for im in images] == shown and shown
    assert images[0].width > 200 and images[0].height > 200


@pytest.mark.slow
def test_each_loss_is_applied_to_the_samples_that_have_its_labels(first_run):
    run, _ = first_run
    records = _records(run.out)
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))
    stream = itertools.islice(build_loader(stream_config(run, 0, 1, 0, 0)), STEPS)
    for rec, batch in zip(records, stream):
        sup = batch.supervision
        assert math.isfinite(rec["loss"])
        assert rec["samples/occupancy"] == int(sup.occupancy.sum())
        assert rec["samples/detection_cls"] == int(sup.detection.sum())
        assert rec["samples/map_cls"] == int(sup.map.sum())
        planning = int((sup.planning & batch.ego_future_mask.any(1)).sum())
        assert rec["samples/planning"] == planning
        assert rec["samples/future_occupancy"] <= int(sup.future_occupancy.sum())
        for name in LOSS_TERMS:  # a term is logged exactly when some sample used it
            assert (rec[f"loss/{name}"] is None) == (rec[f"samples/{name}"] == 0)
    # The mixture really is mixed: some steps had no occupancy sample, some no boxes.
    assert any(r["samples/occupancy"] == 0 for r in records) or any(r["samples/detection_cls"] == 0 for r in records)
    assert sum(r["samples/occupancy"] for r in records) < 2 * STEPS


@pytest.mark.slow
def test_checkpoints_hold_the_run_and_resuming_reproduces_the_losses(shard_dir, first_run, tmp_path):
    run, _ = first_run
    ck = load_checkpoint(run.out / "checkpoints" / "step-00000004.pt")
    assert ck.step == 4 and ck.micro_batches == 4 and ck.schema_version == SCHEMA_VERSION
    assert ck.config["train"]["lr"] == 3e-3 and ck.config["model"]["model"]["num_gaussians"] == 256
    assert "+" in ck.code_version and ck.optimizer["param_groups"][0]["base_lr"] == 3e-3
    resumed = train(_run(shard_dir, tmp_path, resume=ck.path))
    assert resumed.first_step == 4 and resumed.steps == STEPS
    a = {r["step"]: r for r in _records(run.out)}
    b = {r["step"]: r for r in _records(tmp_path)}
    assert sorted(b) == [5, 6, 7, 8]
    for s in b:
        assert b[s]["loss"] == a[s]["loss"], s
        assert b[s]["lr"] == a[s]["lr"]
        for name in LOSS_TERMS:
            assert b[s][f"samples/{name}"] == a[s][f"samples/{name}"]
    final_a = load_checkpoint(run.out / "checkpoints" / f"step-{STEPS:08d}.pt").model
    final_b = load_checkpoint(tmp_path / "checkpoints" / f"step-{STEPS:08d}.pt").model
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)


@pytest.mark.slow
def test_non_finite_steps_are_skipped_counted_and_stop_the_run(shard_dir, tmp_path):
    run = _run(shard_dir, tmp_path, steps=3, max_nonfinite=5, checkpoint_every=10)
    run = TrainRun(out=run.out, model=build_config("tiny", {**train_data.MICRO_OVERRIDES, "loss.occ_weight": "inf"}),
                   train=run.train, data=run.data, progress=False)
    summary = train(run)
    records = _records(tmp_path)
    batches = list(itertools.islice(build_loader(stream_config(run, 0, 1, 0, 0)), 3))
    expected = list(itertools.accumulate(int(bool(b.supervision.occupancy.any())) for b in batches))
    assert [r["nonfinite_skips"] for r in records] == expected
    assert summary.nonfinite_skips == expected[-1] >= 1
    strict = TrainRun(out=tmp_path / "strict", model=run.model, train=build_train_config(
        {**run.train.to_dict(), "max_nonfinite": 0}), data=run.data, progress=False)
    with pytest.raises(TrainingDiverged, match="non-finite"):
        train(strict)


def test_backbone_learns_ten_times_slower_and_weight_decay_is_set():
    cfg = build_config("tiny", train_data.MICRO_OVERRIDES)
    model = build_model(cfg)
    opt = build_optimizer(model, build_train_config({"lr": 1e-3}))
    groups = {g["name"]: g for g in opt.param_groups}
    assert groups["backbone"]["base_lr"] == pytest.approx(1e-4) and groups["model"]["base_lr"] == 1e-3
    assert all(g["weight_decay"] == 0.01 for g in opt.param_groups)
    n_backbone = sum(p.numel() for p in model.backbone.parameters() if p.requires_grad)
    assert sum(p.numel() for p in groups["backbone"]["params"]) == n_backbone


@pytest.mark.slow
def test_accumulation_and_scene_sequential_temporal_state(shard_dir, tmp_path):
    run = _run(shard_dir, tmp_path / "acc", steps=2, accumulate=2, checkpoint_every=2, num_workers=2)
    summary = train(run)
    ck = load_checkpoint(summary.checkpoint)
    assert ck.micro_batches == 4
    assert len(ck.temporal) == 1  # scene-sequential by default; tiny keeps one frame of history
    assert ck.temporal[0]["means"].shape[0] == run.train.batch_size
    records = _records(run.out)
    # Two micro-batches of two samples per step: up to four samples per term.
    assert max(r["samples/detection_cls"] for r in records) <= 4
    assert sum(r["samples/detection_cls"] + r["samples/occupancy"] for r in records) > 4
    shuffled = _run(shard_dir, tmp_path / "random", steps=2, scene_sequential=False, checkpoint_every=2,
                    model_over={"model.temporal.history_frames": "0"})
    assert load_checkpoint(train(shuffled).checkpoint).temporal == []  # random mode keeps no temporal state


def test_a_history_that_cannot_arrive_is_refused(shard_dir, tmp_path):
    assert TrainConfig().scene_sequential
    with pytest.raises(ValueError, match="history_frames=1 needs the previous keyframes"):
        _run(shard_dir, tmp_path, scene_sequential=False)


@pytest.mark.slow
def test_history_reaches_the_temporal_block_in_training_and_evaluation(shard_dir, tmp_path):
    seen: list[int] = []

    def count_history(module, args):
        if isinstance(module, TemporalFusion):
            seen.append(sum(int(f.valid.sum()) for f in args[2]))   # past frames present, over the batch

    handle = register_module_forward_pre_hook(count_history)
    try:
        summary = train(_run(shard_dir, tmp_path, steps=4, checkpoint_every=4))     # the default stream
        trained = list(seen)
        seen.clear()
        evaluate(EvalConfig(summary.checkpoint, resolve_data_source(manifest=str(shard_dir / "manifest.json")),
                            device="cpu", max_samples=6, progress=False, ablation=False))
    finally:
        handle.remove()
    assert len(trained) == 4 and trained[0] == 0 and sum(trained[1:]) >= 4
    order = [s.meta.is_first for s in itertools.islice(open_shards(train_data.shard_paths(shard_dir)), 6)]
    assert seen == [0 if first else 1 for first in order]    # one frame of history inside each scene


def test_a_frozen_randomly_initialised_backbone_is_refused(tmp_path):
    data = DataSource(urls=("unused.tar",), schema_version=1, grid=None, description="unused")
    small = {"model.num_gaussians": "64", "model.image_size": "64,96"}
    with pytest.raises(ValueError, match="pretrained is empty.*frozen_stages=1 freezes the stem and stages 1..1.*"
                                         "norm_eval=true holds every BatchNorm"):
        TrainRun(out=tmp_path, model=build_config("paper", small), train=TrainConfig(), data=data)
    weights = tmp_path / "resnet101.pth"
    weights.write_bytes(b"")   # only named here; build_model reads it (and reports a bad file)
    TrainRun(out=tmp_path, model=build_config("paper", {**small, "model.backbone.pretrained": str(weights)}),
             train=TrainConfig(), data=data)
    TrainRun(out=tmp_path, model=build_config("paper", {**small, "model.backbone.frozen_stages": "-1",
                                                        "model.backbone.norm_eval": "false"}),
             train=TrainConfig(), data=data)
    assert random_frozen_backbone(build_config("tiny").model.backbone) is None


@pytest.mark.slow
def test_occupancy_class_weights_come_from_the_training_label_counts(shard_dir, first_run):
    run, summary = first_run
    counts = np.zeros(18, np.int64)
    for sample in open_shards(train_data.shard_paths(shard_dir)):
        if sample.occupancy is not None:
            sem = sample.occupancy.semantics
            mask = sample.occupancy.mask_camera
            ids = sem[mask.astype(bool)] if mask is not None else sem.reshape(-1)
            counts += np.bincount(ids[(ids >= 1) & (ids <= OCC_EMPTY)], minlength=OCC_NUM_CLASSES)[:OCC_NUM_CLASSES]
    assert counts[4] > 0 and counts[11] > 0 and counts[OCC_EMPTY] > counts[4]     # cars, road, mostly empty
    assert occupancy_label_counts(train_data.shard_paths(shard_dir)) == tuple(int(c) for c in counts[1:])
    expected = class_weights_from_counts([int(c) for c in counts[1:]])
    doc = json.loads((run.out / "config.json").read_text())
    recorded = doc["model"]["loss"]["occ_class_weights"]
    np.testing.assert_allclose(recorded, expected, atol=1e-6)
    # the sparse-convolution backend the run was built with, and why, beside the config
    assert doc["sparse_conv"] == describe_backend() and doc["sparse_conv"]["reason"]
    ck = load_checkpoint(summary.checkpoint)
    assert ck.config["model"]["loss"]["occ_class_weights"] == recorded     # resume and evaluation use them
    assert recorded[16] < recorded[3]                                      # frequent empty weighs less than car


def test_shards_on_another_label_grid_are_refused(tmp_path):
    from datatools.grid import SURROUNDOCC_GRID

    cfg = build_config("tiny")
    same = DataSource(urls=("unused.tar",), schema_version=1, grid=cfg.model.label_grid, description="unused")
    TrainRun(out=tmp_path, model=cfg, train=TrainConfig(), data=same)
    other = DataSource(urls=("unused.tar",), schema_version=1, grid=SURROUNDOCC_GRID, description="unused")
    assert SURROUNDOCC_GRID.shape == cfg.model.label_grid.shape      # same shape, another volume
    with pytest.raises(ValueError, match="shards' label grid"):
        TrainRun(out=tmp_path, model=cfg, train=TrainConfig(), data=other)
