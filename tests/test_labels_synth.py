"""build-occ on the synthetic world: quality floor against the analytic truth, independence from the
worker count, byte-identical resume after SIGKILL, the no-lidarseg rule, and every bad-input case."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from datatools.boxes import points_in_boxes
from datatools.classes import OCC_EMPTY
from datatools.errors import DataError
from datatools.nuscenes_source import NuScenesSource
from datatools.supervision import OCC_UNKNOWN
from labels.baseline import single_frame_labels
from labels.build import BuildOptions, build_occ
from labels.config import OccConfig
from labels.quality import QualityCounts, count_labels
from labels.resume import LOCK_NAME

REPO = Path(__file__).resolve().parents[1]
VERSION = "v1.0-synth"
QUALITY_FLOOR = {"precision": 0.92, "iou": 0.42, "miou": 0.36}
"""Measured on this fixture's scene synth-0000 (default mode): precision 0.94, IoU 0.44, mIoU 0.38. (It
was IoU 0.57 when every synthetic scene drove 5 m/s in one lane: the ego now drives its own speed
profile, lane and manoeuvres per scene, and a faster pass leaves fewer sweeps on each surface.)"""
FAST_FIELDS = {"static_cell": 1.0, "static_downsample": 0.4, "object_cell": 0.4}
FAST = OccConfig(**FAST_FIELDS)
"""Coarser meshing for the tests of the machinery (same code paths, a third of the time)."""


def _label_files(out: Path) -> dict[str, bytes]:
    """Every label file of a store (not the manifest or scene records, whose timing differs, nor the
    store's lock)."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in ("manifest.json", "scene.json", LOCK_NAME)}


def _without_timing(obj):
    if isinstance(obj, dict):
        return {k: _without_timing(v) for k, v in obj.items() if k not in ("timing", "peak_rss_mib")}
    if isinstance(obj, list):
        return [_without_timing(v) for v in obj]
    return obj


def _manifest(out: Path) -> dict:
    return _without_timing(json.loads((out / "manifest.json").read_text()))


@pytest.fixture(scope="module")
def built(synth_root, tmp_path_factory):
    """Both scenes, fast meshing, every label group, one worker: the reference of the machinery tests."""
    out = tmp_path_factory.mktemp("labels") / "w1"
    summary = build_occ(FAST, synth_root, VERSION, out, BuildOptions(workers=1), progress=False)
    return summary, out


@pytest.mark.slow
def test_quality_floor_against_the_analytic_truth(synth_root, tmp_path):
    out = tmp_path / "default"
    summary = build_occ(OccConfig(), synth_root, VERSION, out,
                        BuildOptions(scenes=("synth-0000",), workers=1, extras=False), progress=False)
    assert not summary.failed and summary.num_samples == 6
    src = NuScenesSource(synth_root, VERSION)
    counts, baseline = QualityCounts.zero(), QualityCounts.zero()
    for scene in summary.scenes:
        for sample in scene.samples:
            truth = np.load(synth_root / "truth" / scene.scene / f"{sample.token}.npz")["semantics"]
            counts = counts + count_labels(np.load(out / sample.path)["semantics"], truth)
            baseline = baseline + count_labels(single_frame_labels(src, src.keyframe(sample.token), OccConfig()), truth)
    score, single = counts.score(), baseline.score()
    assert score.precision >= QUALITY_FLOOR["precision"], score
    assert score.iou >= QUALITY_FLOOR["iou"], score
    assert score.miou >= QUALITY_FLOOR["miou"], score
    assert score.iou > 4 * single.iou and score.miou > 2 * single.miou  # what aggregation and meshing add
    assert score.per_class_iou["driveable_surface"] > 0.6 and score.per_class_iou["car"] > 0.3


@pytest.mark.slow
def test_output_does_not_depend_on_the_worker_count(synth_root, built, tmp_path):
    summary, out = built
    assert [r.status for r in summary.scenes] == ["done", "done"] and summary.num_samples == 12
    out2 = tmp_path / "w2"
    summary2 = build_occ(FAST, synth_root, VERSION, out2, BuildOptions(workers=2), progress=False)
    assert summary2.workers == 2 and [r.status for r in summary2.scenes] == ["done", "done"]
    assert _label_files(out2) == _label_files(out)
    assert _manifest(out2) == _manifest(out)
    # nothing left to do
    again = build_occ(FAST, synth_root, VERSION, out2, BuildOptions(workers=2), progress=False)
    assert [r.status for r in again.scenes] == ["reused", "reused"]
    assert _label_files(out2) == _label_files(out)
    part = build_occ(FAST, synth_root, VERSION, out2, BuildOptions(scenes=("synth-0001",), workers=2),
                     progress=False)
    assert [r.scene for r in part.scenes] == ["synth-0001"]
    whole = _manifest(out2)  # still lists the scene the earlier runs finished
    assert whole["dataset"]["scenes_requested"] == ["synth-0001"]
    assert {**whole, "dataset": None} == {**_manifest(out), "dataset": None}


def _scene_part(files: dict[str, bytes], scene: str) -> dict[str, bytes]:
    return {k: v for k, v in files.items() if k.startswith(f"{scene}/")}


def _scene_manifest(out: Path, scene: str) -> tuple[list, list]:
    m = _manifest(out)
    return [s for s in m["scenes"] if s["name"] == scene], [s for s in m["samples"] if s["scene"] == scene]


@pytest.mark.slow
def test_sigkill_mid_scene_then_rerun_gives_the_same_bytes(synth_root, built, tmp_path):
    _, reference = built
    out = tmp_path / "killed"
    scene = "synth-0001"
    cmd = [sys.executable, "-c", "from labels.build import BuildOptions, build_occ; "
           "from labels.config import OccConfig; "
           f"build_occ(OccConfig(**{FAST_FIELDS!r}), {str(synth_root)!r}, {VERSION!r}, {str(out)!r}, "
           f"BuildOptions(scenes=({scene!r},), workers=1), progress=False)"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None and not list((out / scene).glob("*/labels.npz")):
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    written = list((out / scene).glob("*/labels.npz"))
    assert written and not (out / scene / "scene.json").exists(), "the kill did not land mid-scene"
    summary = build_occ(FAST, synth_root, VERSION, out, BuildOptions(scenes=(scene,), workers=1),
                        progress=False)
    assert [r.status for r in summary.scenes] == ["done"]
    assert _label_files(out) == _scene_part(_label_files(reference), scene)
    assert _scene_manifest(out, scene) == _scene_manifest(reference, scene)
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]


def _copy(root: Path, dst: Path) -> Path:
    shutil.copytree(root, dst, ignore=shutil.ignore_patterns("truth"))
    return dst


@pytest.mark.slow
def test_scene_without_lidarseg_gets_box_classes_and_unknown_static(synth_root, tmp_path):
    root = _copy(synth_root, tmp_path / "nolidarseg")
    (root / VERSION / "lidarseg.json").unlink()
    shutil.rmtree(root / "lidarseg")
    out = tmp_path / "out"
    summary = build_occ(FAST, root, VERSION, out,
                        BuildOptions(scenes=("synth-0000",), workers=1, keyframe_limit=2, extras=False),
                        progress=False)
    assert not summary.failed and summary.num_samples == 2
    assert not [p for p in summary.problems if p.kind == "missing_lidarseg"]  # the documented rule, not a problem
    src = NuScenesSource(root, VERSION)
    grid = OccConfig().grid
    for sample in summary.scenes[0].samples:
        assert sample.flags["occupancy"] and not sample.flags["occupancy_semantics"]
        assert "no lidarseg" in sample.reasons["occupancy_semantics"]
        sem = np.load(out / sample.path)["semantics"]
        assert set(np.unique(sem)) <= {0, OCC_EMPTY, OCC_UNKNOWN} | set(range(1, 11))  # only box classes are named
        assert (sem == OCC_UNKNOWN).sum() > 5000
        kf = src.keyframe(sample.token)
        ann = src.annotations(kf.lidar, kf.ego_from_global)
        named = np.argwhere((sem >= 1) & (sem <= 10))
        owner = points_in_boxes(grid.index_to_center(named), ann.boxes.center, ann.boxes.size * 1.2 + 0.5,
                                ann.boxes.yaw)
        assert len(named) > 50 and (owner >= 0).mean() > 0.95


def _add_empty_box(root: Path, sample_token: str) -> str:
    """Annotate a box 30 m above a real one at ``sample_token``: no ray ever reaches it. Returns its instance."""
    table = root / VERSION
    anns = json.loads((table / "sample_annotation.json").read_text())
    insts = json.loads((table / "instance.json").read_text())
    src_ann = next(a for a in anns if a["sample_token"] == sample_token)
    src_inst = next(i for i in insts if i["token"] == src_ann["instance_token"])
    ann = {**src_ann, "token": "e" * 32, "instance_token": "f" * 32, "prev": "", "next": "", "num_lidar_pts": 0,
           "translation": [src_ann["translation"][0], src_ann["translation"][1], src_ann["translation"][2] + 30.0]}
    inst = {**src_inst, "token": "f" * 32, "nbr_annotations": 1, "first_annotation_token": ann["token"],
            "last_annotation_token": ann["token"]}
    (table / "sample_annotation.json").write_text(json.dumps([*anns, ann]))
    (table / "instance.json").write_text(json.dumps([*insts, inst]))
    return inst["token"]


def _sweep_files(src: NuScenesSource, scene: str) -> list[Path]:
    return [s.path for s in src.sweeps(scene) if not s.is_key_frame]


@pytest.mark.slow
def test_bad_input_is_named_degraded_as_documented_and_leaves_other_scenes_alone(synth_root, built, tmp_path):
    _, reference = built
    root = _copy(synth_root, tmp_path / "bad")
    src = NuScenesSource(root, VERSION)
    sweeps = _sweep_files(src, "synth-0000")
    truncated, nan, missing = sweeps[3], sweeps[12], sweeps[21]
    truncated.write_bytes(truncated.read_bytes()[:-7])
    pts = np.fromfile(nan, np.float32).reshape(-1, 5)
    pts[100, 0] = np.nan
    pts.tofile(nan)
    missing.unlink()
    kfs = src.keyframes("synth-0000")
    seg_table = root / VERSION / "lidarseg.json"
    records = json.loads(seg_table.read_text())
    no_seg = next(r for r in records if r["sample_data_token"] == kfs[2].lidar.token)
    (root / no_seg["filename"]).unlink()
    seg_table.write_text(json.dumps([r for r in records if r is not no_seg]))
    short_seg = root / next(r for r in records if r["sample_data_token"] == kfs[4].lidar.token)["filename"]
    short_seg.write_bytes(short_seg.read_bytes()[:-10])
    floating = _add_empty_box(root, kfs[1].token)

    out = tmp_path / "out"
    summary = build_occ(FAST, root, VERSION, out, BuildOptions(workers=1), progress=False)
    assert not summary.failed and summary.num_samples == 12  # every sample still has labels
    found = {p.kind: p for p in summary.problems}
    assert found["truncated_points"].path == str(truncated) and found["truncated_points"].action == "skipped_sweep"
    assert found["nan_points"].path == str(nan)
    assert found["missing_file"].path == str(missing)
    assert found["missing_lidarseg"].sample == kfs[2].token and found["missing_lidarseg"].action == "degraded"
    assert found["bad_lidarseg"].sample == kfs[4].token and found["bad_lidarseg"].path == str(short_seg)
    assert found["empty_box"].sample == kfs[1].token and floating in found["empty_box"].message
    sweep_samples = {p.sample for p in summary.problems if p.action == "skipped_sweep"}
    assert sweep_samples <= {k.token for k in kfs}  # each names the keyframe the sweep belongs to
    text = str(summary)
    for kind in ("truncated_points", "nan_points", "missing_file", "missing_lidarseg", "bad_lidarseg", "empty_box"):
        assert kind in text
    manifest = json.loads((out / "manifest.json").read_text())
    scene0 = manifest["scenes"][0]
    assert scene0["num_scans"] == scene0["num_scans_total"] - 3
    assert {p["kind"] for p in scene0["problems"]} >= {"truncated_points", "nan_points", "missing_file"}
    per_sample = {s["token"]: s for s in manifest["samples"]}
    assert any(p["kind"] == "missing_lidarseg" for p in per_sample[kfs[2].token]["problems"])
    degraded = np.load(out / per_sample[kfs[2].token]["path"])["semantics"]
    assert (degraded == OCC_UNKNOWN).sum() > 0 and not per_sample[kfs[2].token]["flags"]["occupancy_semantics"]
    # the untouched scene comes out exactly as from the clean dataset
    clean = _scene_part(_label_files(reference), "synth-0001")
    assert clean and _scene_part(_label_files(out), "synth-0001") == clean
    # --strict: the same store, every scene reused, the problems still fail the run
    args = ["build-occ", "--dataroot", str(root), "--version", VERSION, "--out", str(out), "--workers", "1",
            "--no-progress"]
    from cli.data import app

    strict = CliRunner().invoke(app, [*args, "--strict"])
    assert strict.exit_code == 1 and "truncated_points" in strict.output and "FAILED" in strict.output
    assert CliRunner().invoke(app, args).exit_code == 0


def test_unknown_scene_is_refused_by_name(synth_root, tmp_path):
    with pytest.raises(DataError, match="synth-9999"):
        build_occ(OccConfig(), synth_root, VERSION, tmp_path / "out",
                  BuildOptions(scenes=("synth-9999",), workers=1), progress=False)
    assert not (tmp_path / "out").exists()
