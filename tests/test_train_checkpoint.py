"""Checkpoints: full contents, safe loading, atomic writes, RNG round trip, retention."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from datatools.errors import DataError
from model.train.checkpoint import (
    capture_rng,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    restore_rng,
    save_checkpoint,
    step_checkpoint_path,
)


def _save(path, model, opt, step=7):
    return save_checkpoint(path, step=step, micro_batches=14, model=model.state_dict(), optimizer=opt.state_dict(),
                           scaler={}, schedule={"total_steps": 100, "warmup_steps": 5}, rng=capture_rng(),
                           counters={"nonfinite_skips": 1}, config={"train": {"lr": 0.1}, "model": {"name": "tiny"}},
                           schema_version=1, version="0.1.0+test")


def test_round_trip_restores_model_optimizer_and_metadata(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters(), lr=0.1, weight_decay=0.01)
    model(torch.randn(2, 4)).sum().backward()
    opt.step()
    ckpt = load_checkpoint(_save(tmp_path / "c.pt", model, opt))
    assert ckpt.step == 7 and ckpt.micro_batches == 14 and ckpt.schema_version == 1
    assert ckpt.code_version == "0.1.0+test" and ckpt.config["model"]["name"] == "tiny"
    assert ckpt.counters == {"nonfinite_skips": 1}
    fresh = torch.nn.Linear(4, 3)
    fresh.load_state_dict(ckpt.model)
    assert torch.equal(fresh.weight, model.weight)
    opt2 = torch.optim.AdamW(fresh.parameters(), lr=0.1)
    opt2.load_state_dict(ckpt.optimizer)
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])


def test_rng_state_round_trips():
    state = capture_rng()
    a = (random.random(), np.random.rand(), torch.rand(1).item())
    restore_rng(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == a


def test_pickled_objects_are_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": 1, "payload": object()}, path)  # an arbitrary object needs the unsafe unpickler
    with pytest.raises(DataError, match="cannot be read safely"):
        load_checkpoint(path)
    torch.save({"format": 99}, tmp_path / "future.pt")
    with pytest.raises(DataError, match="format"):
        load_checkpoint(tmp_path / "future.pt")


def test_a_failed_write_leaves_the_previous_checkpoint_intact(tmp_path):
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.AdamW(model.parameters())
    path = _save(tmp_path / "c.pt", model, opt, step=3)
    with pytest.raises(Exception):  # noqa: B017 - any pickling error will do
        save_checkpoint(path, step=4, micro_batches=0, model=model.state_dict(), optimizer={"bad": lambda: 0},
                        scaler={}, schedule={}, rng=capture_rng(), counters={}, config={}, schema_version=1)
    assert load_checkpoint(path).step == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]  # no temporary left behind


def test_latest_and_pruning(tmp_path):
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.AdamW(model.parameters())
    for step in (5, 10, 15):
        _save(step_checkpoint_path(tmp_path, step), model, opt, step)
    assert latest_checkpoint(tmp_path).name == "step-00000015.pt"
    prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-00000010.pt", "step-00000015.pt"]
    assert latest_checkpoint(tmp_path / "none") is None
