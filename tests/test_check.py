"""`gaussianad-data check` on the real fixtures and on copies of the synthetic world with parts deleted:
each missing part is named with its consequence, and the exit code says whether the default path runs."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from conftest import SYNTH_VERSION
from typer.testing import CliRunner

from cli.data import app
from datatools.check import check_dataroot
from datatools.errors import DataError
from datatools.measured_costs import MEASURED
from datatools.nuscenes_source import NuScenesSource

runner = CliRunner()


def _copy(src: Path, dst: Path) -> Path:
    """A copy of a dataroot made of hard links (instant; deleting a file of the copy leaves the original)."""
    shutil.copytree(src, dst, copy_function=os.link)
    return dst


def _check(root: Path, *extra: str):
    return runner.invoke(app, ["check", "--dataroot", str(root), "--version", SYNTH_VERSION, "--workers", "2",
                               "--no-progress", *extra])


@pytest.fixture()
def world(synth_root, tmp_path) -> Path:
    return _copy(synth_root, tmp_path / "dataroot")


def _lidar_records(root: Path) -> list[dict]:
    return json.loads((root / SYNTH_VERSION / "sample_data.json").read_text())


def test_a_whole_world_passes_and_the_estimates_scale_the_measured_costs(world):
    report = check_dataroot(world, SYNTH_VERSION, workers=2, progress=False)
    assert report.ok and report.keyframes == 12 and report.scenes == 2
    for group in ("lidarseg", "sweeps", "cameras", "maps", "map expansion"):
        assert report.finding(group).status == "ok", report.describe()
    assert "9.0 LiDAR sweeps between keyframes" in report.finding("sweeps").what
    assert report.finding("CAN bus").status == "missing" and "ego poses" in report.finding("CAN bus").cost
    assert {s.name: (s.held, s.keyframes) for s in report.splits} == {"train": (1, 6), "val": (1, 6)}
    assert (report.pair.train, report.pair.eval) == ("train", "val")
    build, shard = report.estimates
    assert build.cpu_s == pytest.approx(12 * MEASURED.keyframe_cpu_s)
    assert build.wall_s == pytest.approx(MEASURED.build_wall_s(12, 2))
    assert build.disk_bytes == pytest.approx(12 * MEASURED.label_bytes)
    images = sum(p.stat().st_size for p in (world / "samples").rglob("*.jpg"))  # keyframe images only
    assert shard.disk_bytes == pytest.approx(images + 12 * MEASURED.label_bytes, rel=1e-6)
    res = _check(world)
    assert res.exit_code == 0 and "the default path can run" in res.output
    assert _check(world, "--strict").exit_code == 1  # the CAN bus is missing


def test_a_missing_lidarseg_file_is_named_and_the_build_reads_the_rest(world):
    records = json.loads((world / SYNTH_VERSION / "lidarseg.json").read_text())
    gone = records[3]["filename"]
    (world / gone).unlink()
    from nuscenes.nuscenes import NuScenes

    with pytest.raises(AssertionError, match=f"there are {len(records) - 1} label files but {len(records)} lidarseg"):
        NuScenes(version=SYNTH_VERSION, dataroot=str(world), verbose=False)  # the devkit alone stops
    report = check_dataroot(world, SYNTH_VERSION, progress=False)
    seg = report.finding("lidarseg")
    assert report.ok and seg.status == "partial" and seg.files == (gone,)
    assert f"there are {len(records) - 1} label files but {len(records)} lidarseg records" in seg.cost
    assert "without lidarseg" in seg.cost and "--strict" in seg.cost
    # the project's source loads it, and the sample of that file reads as missing lidarseg, naming it
    src = NuScenesSource(world, SYNTH_VERSION)
    kf = next(k for rec in src.scenes() for k in src.keyframes(rec) if k.lidar.token == records[3]["sample_data_token"])
    with pytest.raises(DataError, match="lidarseg file is missing") as err:
        src.lidarseg(kf)
    assert err.value.path.endswith(gone) and err.value.kind == "missing_lidarseg"
    others = [k for k in src.keyframes(kf.scene_name) if k.token != kf.token]
    assert src.lidarseg(others[0]) is not None
    res = _check(world)
    assert res.exit_code == 0 and gone in res.output
    assert _check(world, "--strict").exit_code == 1


def test_no_lidarseg_costs_the_static_classes(world):
    (world / SYNTH_VERSION / "lidarseg.json").unlink()
    shutil.rmtree(world / "lidarseg")
    seg = check_dataroot(world, SYNTH_VERSION, progress=False).finding("lidarseg")
    assert seg.status == "missing" and "255" in seg.cost and "nuScenes-lidarseg-all-v1.0.tar.bz2" in seg.cost


def test_missing_sweeps_keyframe_scans_and_images_are_listed(world):
    records = _lidar_records(world)
    sweep = next(r["filename"] for r in records if not r["is_key_frame"] and "LIDAR_TOP" in r["filename"])
    key = next(r["filename"] for r in records if r["is_key_frame"] and "LIDAR_TOP" in r["filename"])
    image = next(r["filename"] for r in records if r["is_key_frame"] and "CAM_BACK/" in r["filename"])
    for rel in (sweep, key, image):
        (world / rel).unlink()
    report = check_dataroot(world, SYNTH_VERSION, progress=False)
    sweeps, cameras = report.finding("sweeps"), report.finding("cameras")
    assert sweeps.status == "partial" and set(sweeps.files) == {sweep, key}
    assert "1 keyframe scan(s) and 1 sweep file(s) missing" in sweeps.what and "no labels" in sweeps.cost
    assert cameras.status == "partial" and cameras.files == (image,) and "shard skips" in cameras.cost
    assert "71 of 72 keyframe images" in cameras.what
    assert report.ok  # each costs samples, not the run


def test_a_missing_map_expansion_costs_the_vector_map(world):
    (world / "maps" / "expansion" / "singapore-onenorth.json").unlink()
    found = check_dataroot(world, SYNTH_VERSION, progress=False).finding("map expansion")
    assert found.status == "missing" and found.files == ("maps/expansion/singapore-onenorth.json",)
    assert "map AP" in found.cost and "nuScenes-map-expansion-v1.3.zip" in found.cost


def test_a_partial_can_bus_beside_the_dataroot_names_the_scenes_without_it(world):
    (world.parent / "can_bus").mkdir()
    (world.parent / "can_bus" / "synth-0000_pose.json").write_text("[]")
    found = check_dataroot(world, SYNTH_VERSION, progress=False).finding("CAN bus")
    assert found.status == "partial" and "beside the dataroot" in found.what
    assert found.files == ("can_bus/synth-0001_pose.json",)


@pytest.mark.parametrize("part", ["table", "basemap", "version"])
def test_what_stops_the_default_path_exits_1_with_the_reason(world, part):
    if part == "table":
        (world / SYNTH_VERSION / "sample.json").unlink()
        expect = "sample.json"
    elif part == "basemap":
        rec = json.loads((world / SYNTH_VERSION / "map.json").read_text())[0]
        (world / rec["filename"]).unlink()
        expect = rec["filename"]
    else:
        shutil.rmtree(world / SYNTH_VERSION)
        expect = f"no table folder {SYNTH_VERSION}/"
    res = _check(world)
    assert res.exit_code == 1 and expect in res.output and "the default path cannot run" in res.output


def test_the_real_fixtures(realdata_dir):
    seq = check_dataroot(realdata_dir / "nuscenes-sequence", "v1.0-mini", progress=False)
    assert seq.keyframes == 11 and seq.finding("lidarseg").status == "ok"
    assert seq.finding("sweeps").status == "missing"          # its LiDAR records link keyframe to keyframe
    assert seq.finding("cameras").status == "missing" and seq.finding("map expansion").status == "missing"
    # scene-realseq is in no v1.0-mini split: nothing to train on by default
    assert not seq.ok and "'mini_train'" in seq.finding("splits").what
    one = check_dataroot(realdata_dir / "nuscenes-keyframe", "v1.0-mini", progress=False)
    assert one.finding("cameras").status == "ok" and one.finding("lidarseg").status == "missing"
    assert {"train", "train_detect"} == {s.name for s in one.splits}  # scene-0001 trains in trainval
    res = runner.invoke(app, ["check", "--dataroot", str(realdata_dir / "nuscenes-keyframe"), "--version",
                              "v1.0-mini", "--no-progress"])
    assert res.exit_code == 1 and "training split 'mini_train'" in res.output


def test_a_stray_lidarseg_file_is_named_and_ignored(world):
    stray = world / "lidarseg" / SYNTH_VERSION / "0123_lidarseg.bin"
    stray.write_bytes(b"\0" * 4)
    seg = check_dataroot(world, SYNTH_VERSION, progress=False).finding("lidarseg")
    assert seg.status == "partial" and seg.files == (f"lidarseg/{SYNTH_VERSION}/0123_lidarseg.bin",)
    assert "stray" in seg.what and "label files but" in seg.cost
    src = NuScenesSource(world, SYNTH_VERSION)  # loads: the view leaves the stray file out
    kf = src.keyframes(src.scenes()[0])[0]
    assert src.lidarseg(kf) is not None
