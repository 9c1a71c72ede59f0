"""Model configuration: presets, dotted overrides and their validation, dict round trip."""

from __future__ import annotations

import pytest

from datatools.grid import DEFAULT_GRID
from model.config import (
    build_config,
    config_from_dict,
    config_to_dict,
    paper_config,
    preset_names,
    tiny_config,
)


def test_paper_preset_is_the_published_setup():
    m = paper_config().model
    assert m.backbone.depth == 101 and m.backbone.dcn_stages == (False, False, True, True)
    assert m.fpn.num_levels == 4 and m.fpn.channels == 128
    assert m.num_gaussians == 25600 and m.encoder.num_blocks == 4
    assert m.image_size[1] == 1600 and 864 <= m.image_size[0] <= 928
    assert m.grid == DEFAULT_GRID and m.grid.shape == (200, 200, 16)
    assert m.temporal.history_frames == 4


def test_tiny_preset_is_small_and_tiles_the_label_grid():
    m = tiny_config().model
    assert m.num_gaussians <= 8192 and m.backbone.depth == 18
    assert m.label_grid == DEFAULT_GRID
    # 1 m in x and y, the label's 0.5 m in z: a thin road layer pooled 2x in z would be drawn twice
    # as thick, and the per-voxel prior pooled that way loses a third of its IoU.
    assert [a // b for a, b in zip(m.label_grid.shape, m.grid.shape)] == [2, 2, 1]
    assert m.init_from_labels and not paper_config().model.init_from_labels
    assert set(preset_names()) == {"tiny", "paper"}


def test_overrides_parse_strings_and_native_values():
    cfg = build_config("tiny", {"model.num_gaussians": "2048", "loss.occ_weight": 2,
                                "model.grid.voxel_size": "2,2,2", "model.backbone.norm_eval": "true",
                                "loss.occ_class_weights": ",".join(["1"] * 17)})
    assert cfg.model.num_gaussians == 2048
    assert cfg.loss.occ_weight == 2.0 and isinstance(cfg.loss.occ_weight, float)
    assert cfg.model.grid.shape == (50, 50, 4)
    assert cfg.model.backbone.norm_eval is True
    assert cfg.loss.occ_class_weights == (1.0,) * 17
    assert tiny_config().model.num_gaussians != 2048   # presets are not mutated


@pytest.mark.parametrize("key, value, needle", [
    ("model.num_gausians", "1", "known: image_size"),
    ("model.backbone.dept", "50", "no field 'dept'"),
    ("loss.occ_weight", "heavy", "needs a number"),
    ("model.num_gaussians", "1.5", "needs an integer"),
    ("model.backbone", "x", "names a group"),
    ("model.grid.voxel_size", "0.7,1,1", "whole number of voxels"),
    ("model.grid.voxel_size", "0.4,0.4,0.4", "integer multiple"),
    ("model.backbone.dcn_stages", "true,true", "needs 4 comma-separated values"),
    ("model.backbone.dcn_stages", "false,false,true,true", "bottleneck"),   # tiny is a ResNet-18
    ("model.backbone.dcn_impl", "cuda", "dcn_impl must be one of"),
    ("name", "paper", "unknown config key"),
    ("loss.future_loss_steps", "0,7", "future_loss_steps"),
])
def test_bad_overrides_are_rejected_clearly(key, value, needle):
    with pytest.raises(ValueError, match=needle):
        build_config("tiny", {key: value})


def test_unknown_preset_is_rejected():
    with pytest.raises(ValueError, match="tiny, paper"):
        build_config("huge")


def test_dict_round_trip():
    for cfg in (tiny_config(), paper_config(), build_config("tiny", {"model.grid.voxel_size": "2,2,2"})):
        assert config_from_dict(config_to_dict(cfg)) == cfg
    data = config_to_dict(tiny_config())
    data["model"]["bogus"] = 1
    with pytest.raises(ValueError, match="bogus"):
        config_from_dict(data)


def test_a_grid_is_overridden_as_a_whole():
    # One field at a time, range_min (-20,-20,-4) with the default range_max (.., 4.75) would not be
    # a whole number of 0.5 m voxels: the grid's fields are set together, then validated.
    cfg = build_config("tiny", {"model.label_grid.range_min": "-20,-20,-4", "model.label_grid.range_max": "20,20,4",
                                "model.label_grid.voxel_size": "1,1,1", "model.grid.range_min": "-20,-20,-4",
                                "model.grid.range_max": "20,20,4", "model.grid.voxel_size": "2,2,2"})
    assert cfg.model.label_grid.shape == (40, 40, 8) and cfg.model.grid.shape == (20, 20, 4)
    with pytest.raises(ValueError, match="model.label_grid"):
        build_config("tiny", {"model.label_grid.range_min": "-20,-20,-4"})
    with pytest.raises(ValueError, match="unknown config key"):
        build_config("tiny", {"model.label_grid.origin": "0,0,0"})
