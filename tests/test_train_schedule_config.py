"""The learning-rate schedule (a pure function of the step) and the validated train config."""

from __future__ import annotations

import pytest

from model.train.schedule import CosineSchedule, bounded_warmup, lr_factor
from model.train.train_config import (
    TrainConfig,
    build_train_config,
    preset_train_config,
    train_config_from_dict,
)


def test_warmup_is_linear_and_cosine_ends_at_the_floor():
    s = CosineSchedule(total_steps=110, warmup_steps=10, warmup_start=0.1, min_ratio=0.01)
    assert s.factor(0) == pytest.approx(0.1)
    assert s.factor(5) == pytest.approx(0.55)
    assert s.factor(10) == pytest.approx(1.0)
    assert s.factor(60) == pytest.approx(0.01 + 0.99 * 0.5)  # half-way through the cosine
    assert s.factor(110) == pytest.approx(0.01)
    assert s.factor(500) == pytest.approx(0.01)
    values = [s.factor(i) for i in range(10, 111)]
    assert all(a >= b for a, b in zip(values, values[1:]))  # monotone decay after warm-up


def test_schedule_without_warmup_starts_at_the_peak():
    assert lr_factor(0, 100, 0, 0.5, 0.0) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        CosineSchedule(total_steps=0, warmup_steps=0, warmup_start=0.1, min_ratio=0.0)


def test_warmup_is_bounded_by_a_fraction_of_the_run():
    assert bounded_warmup(600, 500, 0.1) == 60       # a short run does not spend its budget warming up
    assert bounded_warmup(60, 500, 0.1) == 6
    assert bounded_warmup(20_000, 500, 0.1) == 500   # a long run keeps the warm-up it asked for
    assert bounded_warmup(5, 500, 0.1) == 0
    assert bounded_warmup(100, 30, 1.0) == 30
    assert bounded_warmup(100, 30, 0.0) == 0
    for bad in ((0, 10, 0.1), (10, -1, 0.1), (10, 10, 1.5)):
        with pytest.raises(ValueError):
            bounded_warmup(*bad)


def test_default_train_config_reaches_its_peak_lr_early_in_a_short_run():
    from model.train.loop import _schedule

    cfg = build_train_config({"steps": 60})
    s = _schedule(cfg)
    assert s.warmup_steps <= 6 and s.factor(6) == pytest.approx(1.0, abs=0.01)
    with pytest.raises(ValueError, match="warmup_max_fraction"):
        build_train_config({"warmup_max_fraction": "2"})


def test_overrides_parse_to_the_field_types():
    cfg = build_train_config({"train.steps": "200", "lr": "1e-4", "scene_sequential": "true",
                              "aug_scale": "1.0,1.2", "amp": "fp16"})
    assert cfg.steps == 200 and cfg.lr == 1e-4 and cfg.scene_sequential is True
    assert cfg.aug_scale == (1.0, 1.2) and cfg.amp == "fp16"
    assert train_config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("overrides, message", [
    ({"train.stpes": "10"}, "unknown train config key"),
    ({"steps": "ten"}, "needs an integer"),
    ({"steps": "0"}, "must be >= 1"),
    ({"amp": "fp8"}, "train.amp must be one of"),
    ({"aug_scale": "1.0"}, "needs 2 comma-separated values"),
    ({"scene_sequential": "maybe"}, "needs true/false"),
])
def test_bad_overrides_are_rejected_with_a_clear_message(overrides, message):
    with pytest.raises(ValueError, match=message):
        build_train_config(overrides)


def test_the_unknown_key_message_lists_the_valid_keys():
    with pytest.raises(ValueError) as err:
        build_train_config({"learning_rate": 1})
    assert "lr" in str(err.value) and "batch_size" in str(err.value)
    assert TrainConfig().weight_decay == 0.01 and TrainConfig().backbone_lr_mult == 0.1


def test_each_preset_has_its_trainer_defaults_and_overrides_go_on_top():
    assert preset_train_config("paper") == TrainConfig()            # the paper's AdamW 2e-4, backbone 0.1x
    tiny = preset_train_config("tiny")
    assert tiny.lr > TrainConfig().lr and tiny.backbone_lr_mult == 1.0   # from scratch: the backbone at full rate
    over = build_train_config({"train.lr": "3e-4"}, base=tiny)
    assert over.lr == 3e-4 and over.backbone_lr_mult == tiny.backbone_lr_mult
    with pytest.raises(ValueError, match="unknown preset"):
        preset_train_config("huge")
