"""build-occ on real nuScenes data: the 11-keyframe sequence (lidarseg, tracked boxes, no sweeps) in
both modes with the SurroundOcc export, and the single keyframe without lidarseg."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_dilation
from typer.testing import CliRunner

from datatools.boxes import points_in_boxes
from datatools.classes import OCC_EMPTY, OCC_NUM_CLASSES
from datatools.geometry import transform_points
from datatools.grid import SURROUNDOCC_GRID
from datatools.nuscenes_source import NuScenesSource
from datatools.supervision import OCC_UNKNOWN, SUPERVISION_FLAGS
from labels.build import BuildOptions, build_occ
from labels.config import OccConfig
from labels.heights import HeightConfig

SURROUNDOCC_RANGE = (31_000, 40_000)  # SurroundOcc's own generator on this sequence, per keyframe
# What the export measures on this sequence with the current code (voxel rows per keyframe, workers=1):
# the default mode's 11 keyframes, and the faithful mode's first keyframe. Each count must stay within
# 15 % of its measured value: room for small changes of the aggregation and meshing, while losing or
# duplicating a sixth of the surfaces fails (the former bound, 0.7 x 31 000 .. 2 x 40 000, let the
# count double).
DEFAULT_EXPORT_MEASURED = (31_797, 34_172, 36_270, 37_401, 37_897, 37_710, 37_803, 37_069, 36_962, 35_785, 34_862)
FAITHFUL_EXPORT_MEASURED = 32_846
EXPORT_MARGIN = 0.15


def _sequence(realdata_dir: Path) -> Path:
    return realdata_dir / "nuscenes-sequence"


@pytest.fixture(scope="module")
def sequence_default(realdata_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("seq_default")
    summary = build_occ(OccConfig(), _sequence(realdata_dir), "v1.0-mini", out,
                        BuildOptions(workers=1, exports=("surroundocc",)), progress=False)
    return summary, out


def _export_in_ego(src: NuScenesSource, rows: np.ndarray, kf) -> np.ndarray:
    centres = SURROUNDOCC_GRID.index_to_center(rows[:, :3])  # the export's grid is in the LiDAR frame
    return transform_points(kf.ego_from_lidar, centres)


@pytest.mark.slow
def test_real_sequence_default_mode_with_surroundocc_export(realdata_dir, sequence_default):
    summary, out = sequence_default
    assert summary.ok and len(summary.scenes) == 1 and summary.num_samples == 11
    src = NuScenesSource(_sequence(realdata_dir), "v1.0-mini")
    kfs = src.keyframes(src.scenes()[0])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["mode"] == "default" and manifest["grid"]["shape"] == [200, 200, 16]
    assert [s["token"] for s in manifest["samples"]] == [k.token for k in kfs]
    grid = OccConfig().grid
    for kf, sample, measured in zip(kfs, manifest["samples"], DEFAULT_EXPORT_MEASURED):
        assert set(sample["flags"]) == set(SUPERVISION_FLAGS)
        assert sample["flags"]["occupancy"] and sample["flags"]["occupancy_semantics"]
        with np.load(out / sample["path"], allow_pickle=False) as z:
            sem = z["semantics"]
        assert sem.shape == (200, 200, 16) and sem.dtype == np.uint8
        assert set(np.unique(sem)) <= set(range(18))
        # the export: SurroundOcc's name and (N, 4) voxel rows in the keyframe's LiDAR frame
        rel = sample["exports"]["surroundocc"]
        assert rel == f"surroundocc/samples/{kf.lidar.path.name}.npy"
        rows = np.load(out / rel, allow_pickle=False)
        assert rows.dtype == np.int64 and rows.shape[1] == 4
        assert (rows[:, :3] >= 0).all() and (rows[:, :3] < [200, 200, 16]).all() and rows[:, 3].max() <= 16
        assert abs(len(rows) - measured) <= EXPORT_MARGIN * measured, (len(rows), measured)
        # the two grids describe the same surfaces: export voxels land on occupied native voxels
        idx = grid.points_to_index(_export_in_ego(src, rows, kf))
        ok = grid.valid_index(idx)
        hit = sem[idx[ok, 0], idx[ok, 1], idx[ok, 2]] != OCC_EMPTY
        near = hit.mean()
        assert near > 0.6, near
    # semantics: the ground layer is mostly driveable surface, and cars sit in the car boxes
    sem = np.load(out / manifest["samples"][5]["path"])["semantics"]
    counts = np.bincount(sem[sem != OCC_EMPTY], minlength=OCC_NUM_CLASSES)
    assert counts[11] > 3000 and counts[4] > 100
    ann = src.annotations(kfs[5].lidar, kfs[5].ego_from_global)
    cars = ann.boxes[ann.boxes.label == 4]
    car_vox = np.argwhere(sem == 4)
    owner = points_in_boxes(grid.index_to_center(car_vox), cars.center, cars.size * 1.3 + 0.5, cars.yaw)
    assert (owner >= 0).mean() > 0.9


@pytest.mark.slow
def test_real_sequence_faithful_mode_matches_surroundoccs_counts(realdata_dir, sequence_default, tmp_path):
    out = tmp_path / "faithful"
    summary = build_occ(OccConfig(mode="faithful"), _sequence(realdata_dir), "v1.0-mini", out,
                        BuildOptions(workers=1, exports=("surroundocc",), keyframe_limit=1), progress=False)
    assert summary.ok and summary.num_samples == 1
    sample = summary.scenes[0].samples[0]
    rows = np.load(out / sample.exports["surroundocc"])
    # the per-keyframe loop is SurroundOcc's: its voxel count falls in the range its generator gives
    assert SURROUNDOCC_RANGE[0] <= len(rows) <= SURROUNDOCC_RANGE[1], len(rows)
    assert abs(len(rows) - FAITHFUL_EXPORT_MEASURED) <= EXPORT_MARGIN * FAITHFUL_EXPORT_MEASURED, len(rows)
    # with the same poses (faithful keeps them as given; the default mode's heights would move the
    # other scans' road off the faithful mode's many layers) the default mode finds the surfaces
    # the faithful one finds, give or take one voxel
    as_given = build_occ(OccConfig(heights=HeightConfig(recover=False)), _sequence(realdata_dir), "v1.0-mini",
                         tmp_path / "as_given", BuildOptions(workers=1, keyframe_limit=1, extras=False),
                         progress=False)
    default = np.load(tmp_path / "as_given" / as_given.scenes[0].samples[0].path)["semantics"]
    faithful = np.load(out / sample.path)["semantics"]
    near_default = binary_dilation(default != OCC_EMPTY, np.ones((3, 3, 3), bool))
    covered = near_default[faithful != OCC_EMPTY].mean()
    assert covered > 0.95, covered


def test_real_keyframe_without_lidarseg_gets_box_classes(realdata_dir, tmp_path):
    root = realdata_dir / "nuscenes-keyframe"
    out = tmp_path / "kf"
    summary = build_occ(OccConfig(), root, "v1.0-mini", out, BuildOptions(workers=1), progress=False)
    assert summary.num_samples == 1 and not summary.failed
    kinds = {p.kind: p for p in summary.problems}
    assert kinds["single_keyframe_scene"].sample == "e93e98b63d3b40209056d129dc53ceee"
    assert "single_keyframe_scene" in str(summary)
    sample = summary.scenes[0].samples[0]
    assert sample.flags["occupancy"] and not sample.flags["occupancy_semantics"]
    assert "lidarseg" in sample.reasons["occupancy_semantics"]
    sem = np.load(out / sample.path)["semantics"]
    assert (sem == OCC_UNKNOWN).sum() > 1000  # static structure: occupied, class unknown
    src = NuScenesSource(root, "v1.0-mini")
    kf = src.keyframes("scene-0001")[0]
    ann = src.annotations(kf.lidar, kf.ego_from_global)
    grid = OccConfig().grid
    occupied = np.argwhere((sem != OCC_EMPTY) & (sem != 0))
    owner = points_in_boxes(grid.index_to_center(occupied), ann.boxes.center, ann.boxes.size, ann.boxes.yaw)
    inside = owner >= 0
    got = sem[tuple(occupied[inside].T)]
    assert inside.sum() > 50
    assert (got == ann.boxes.label[owner[inside]]).mean() > 0.9  # objects take their box class
    assert {4, 10} <= set(got.tolist())
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["samples"][0]["problems"][0]["kind"] == "single_keyframe_scene"
    assert CliRunner().invoke(_app(), _cli_args(root, out) + ["--strict"]).exit_code == 1
    assert CliRunner().invoke(_app(), _cli_args(root, out)).exit_code == 0


def _app():
    from cli.data import app

    return app


def _cli_args(root: Path, out: Path) -> list[str]:
    return ["build-occ", "--dataroot", str(root), "--version", "v1.0-mini", "--out", str(out), "--workers", "1",
            "--no-progress"]


def test_unknown_category_is_named_and_its_voxels_ignored(realdata_dir, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(realdata_dir / "nuscenes-keyframe", root)
    table = root / "v1.0-mini" / "category.json"
    cats = json.loads(table.read_text())
    for c in cats:
        if c["name"] == "vehicle.truck":
            c["name"] = "vehicle.hovertruck"
    table.write_text(json.dumps(cats))
    out = tmp_path / "out"
    result = CliRunner().invoke(_app(), _cli_args(root, out))
    assert result.exit_code == 0, result.output
    assert "unknown_category" in result.output
    manifest = json.loads((out / "manifest.json").read_text())
    unknown = [p for p in manifest["scenes"][0]["problems"] if p["kind"] == "unknown_category"]
    assert len(unknown) == 3 and all(p["sample"] == "e93e98b63d3b40209056d129dc53ceee" for p in unknown)
    assert all("vehicle.hovertruck" in p["message"] for p in unknown)
    sem = np.load(out / manifest["samples"][0]["path"])["semantics"]
    assert (sem == 10).sum() == 0  # no truck class anywhere: those voxels are ignore, not guessed
    src = NuScenesSource(root, "v1.0-mini")
    kf = src.keyframes("scene-0001")[0]
    ann = src.annotations(kf.lidar, kf.ego_from_global)
    trucks = ann.boxes[ann.category == "vehicle.hovertruck"]
    grid = OccConfig().grid
    occ = np.argwhere(sem != OCC_EMPTY)
    owner = points_in_boxes(grid.index_to_center(occ), trucks.center, trucks.size, trucks.yaw)
    assert (owner >= 0).sum() > 20 and (sem[tuple(occ[owner >= 0].T)] == 0).mean() > 0.9
