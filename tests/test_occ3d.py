"""Occ3D-nuScenes: its grid by name (`build-occ --set grid=occ3d`), its export layout and class ids,
the model's grids following the shards' label grid, and the whole path on that grid scored against
the synthetic truth on it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import train_data
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.eval import app as eval_app
from cli.train import app as train_app
from datatools.config_io import apply_overrides
from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID, OCC3D_GRID, GridSpec
from labels.build import BuildOptionError, BuildOptions
from labels.config import OccConfig
from labels.export_occ3d import OCC3D_CLASSES, occ3d_arrays, occ3d_path
from labels.score_store import score_store
from model.config import build_config
from model.label_grid import follow_label_grid

runner = CliRunner()

OCC3D_NUSCENES_CLASSES = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle",
                          "pedestrian", "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat",
                          "sidewalk", "terrain", "manmade", "vegetation", "free")
"""Occ3D-nuScenes' published class list, by id."""


def test_the_occ3d_grid_is_one_word():
    assert GridSpec.named("occ3d") == OCC3D_GRID and OCC3D_GRID.shape == (200, 200, 16)
    assert OCC3D_GRID.point_cloud_range == [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]
    assert apply_overrides(OccConfig(), {"grid": "occ3d"}, what="label config").grid == OCC3D_GRID
    assert apply_overrides(OccConfig(), {"grid": "default"}, what="label config").grid == DEFAULT_GRID
    with pytest.raises(ValueError, match=r"label config key 'grid': unknown grid name 'occ4d' \(known: default, occ3d"):
        apply_overrides(OccConfig(), {"grid": "occ4d"}, what="label config")


def test_occ3d_arrays_take_occ3d_class_ids_and_masks():
    assert OCC3D_CLASSES == OCC3D_NUSCENES_CLASSES
    sem = np.full(OCC3D_GRID.shape, 17, np.uint8)
    sem[:18, 0, 0] = np.arange(18)
    sem[1, 1, 0] = 255                                  # occupied, class unknown (no lidarseg)
    mask = np.zeros(OCC3D_GRID.shape, bool)
    mask[2, 2, 2] = True
    out = occ3d_arrays(sem, mask, None)
    assert set(out) == {"semantics", "mask_lidar", "mask_camera"}
    assert all(a.dtype == np.uint8 and a.shape == (200, 200, 16) for a in out.values())
    assert out["semantics"][:18, 0, 0].tolist() == list(range(18))   # 0 others .. 16 vegetation, 17 free
    assert out["semantics"][1, 1, 0] == 0 and out["semantics"][5, 5, 5] == 17
    assert out["mask_lidar"].sum() == 1 and out["mask_lidar"][2, 2, 2] == 1
    assert not out["mask_camera"].any()                 # not built: nothing observed
    with pytest.raises(ValueError, match="Occ3D labels are"):
        occ3d_arrays(np.zeros(DEFAULT_GRID.shape[:2] + (8,), np.uint8), None, None)


def test_the_model_grids_follow_the_label_grid():
    tiny = follow_label_grid(build_config("tiny"), OCC3D_GRID)
    assert tiny.model.label_grid == OCC3D_GRID
    assert tiny.model.grid.voxel_size == (0.8, 0.8, 0.4) and tiny.model.grid.shape == (100, 100, 16)
    paper = follow_label_grid(build_config("paper"), OCC3D_GRID)
    assert paper.model.grid == OCC3D_GRID
    assert follow_label_grid(build_config("tiny"), None) == build_config("tiny")
    # grids set by hand stay as set (the trainer then refuses shards on another grid)
    hand = {"model.label_grid": "default"}
    assert follow_label_grid(build_config("tiny", hand), OCC3D_GRID, hand).model.label_grid == DEFAULT_GRID


def test_the_occ3d_export_needs_its_grid_and_its_masks(tmp_path):
    with pytest.raises(BuildOptionError, match="drop --no-extras"):
        BuildOptions(exports=("occ3d",), extras=False)
    res = runner.invoke(data_app, ["build-occ", "--dataroot", str(tmp_path), "--version", "v1.0-mini", "--out",
                                   str(tmp_path / "out"), "--no-progress", "--export", "occ3d"])
    assert res.exit_code == 2 and "--set grid=occ3d" in res.output and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_occ3d_labels_from_one_switch_score_train_and_evaluate_without_overrides(tmp_path, one_intra_op_thread):
    from datatools.synth import SynthConfig, generate

    root = tmp_path / "dataroot"
    generate(SynthConfig(scenes=2, samples=3, sweeps_per_keyframe=4, val_scenes=1, image_size=(160, 90),
                         truth_grid=OCC3D_GRID), root, progress=False)
    labels, shards, run = tmp_path / "labels", tmp_path / "shards", tmp_path / "run"
    res = runner.invoke(data_app, ["build-occ", "--dataroot", str(root), "--version", "v1.0-synth", "--out",
                                   str(labels), "--workers", "1", "--no-progress", "--set", "grid=occ3d",
                                   "--export", "occ3d"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((labels / "manifest.json").read_text())
    assert GridSpec.from_dict(manifest["grid"]) == OCC3D_GRID
    # the export: Occ3D's layout, its ids, the store's own masks
    sample = next(s for s in manifest["samples"] if s.get("path"))
    native = np.load(labels / sample["path"])
    exported = np.load(occ3d_path(labels, sample["scene"], sample["token"]))
    assert sample["exports"]["occ3d"] == f"occ3d/gts/{sample['scene']}/{sample['token']}/labels.npz"
    assert np.array_equal(exported["semantics"], np.where(native["semantics"] == 255, 0, native["semantics"]))
    assert np.array_equal(exported["mask_camera"], native["mask_camera"].astype(np.uint8))
    assert np.array_equal(exported["mask_lidar"], native["mask_lidar"].astype(np.uint8))
    # against the analytic truth on the same grid (measured here: IoU 0.425, mIoU 0.321)
    score = score_store(labels, root / "truth", progress=False).score
    assert score.iou >= 0.40 and score.miou >= 0.28
    for split in ("train", "val"):
        res = runner.invoke(data_app, ["shard", "--dataroot", str(root), "--version", "v1.0-synth", "--labels",
                                       str(labels), "--out", str(shards), "--split", split, "--quiet"])
        assert res.exit_code == 0, res.output
    # no grid override: the label grid comes from the manifest, the prediction grid follows it
    micro = [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()
             if not k.startswith(("model.grid", "model.label_grid", "model.heads.neck", "model.encoder.self"))]
    res = runner.invoke(train_app, ["--manifest", str(shards), "--config", "tiny", "--steps", "2", "--out", str(run),
                                    "--no-progress", *micro, "train.batch_size=1", "train.num_workers=0"])
    assert res.exit_code == 0, res.output
    model = json.loads((run / "config.json").read_text())["model"]["model"]
    assert GridSpec.from_dict(model["label_grid"]) == OCC3D_GRID
    assert tuple(model["grid"]["voxel_size"]) == (0.8, 0.8, 0.4)
    res = runner.invoke(eval_app, ["--checkpoint", str(run / "checkpoints" / "last.pt"), "--manifest", str(shards),
                                   "--out", str(run / "m.json"), "--no-progress", "--device", "cpu", "--max-samples",
                                   "2", "--no-ablation"])
    assert res.exit_code == 0, res.output
    assert json.loads((run / "m.json").read_text())["occupancy"]["all"]["iou"] is not None


def test_a_truth_on_another_grid_of_the_same_shape_is_refused(tmp_path):
    (tmp_path / "labels").mkdir()
    (tmp_path / "truth").mkdir()
    (tmp_path / "labels" / "manifest.json").write_text(json.dumps({"grid": DEFAULT_GRID.to_dict()}))
    (tmp_path / "truth" / "world.json").write_text(json.dumps({"grid": OCC3D_GRID.to_dict()}))
    with pytest.raises(DataError, match="the truth is on the grid") as err:
        score_store(tmp_path / "labels", tmp_path / "truth", progress=False)
    assert err.value.path.endswith("world.json")
    assert Path(err.value.path).name == "world.json"
