"""The extra label groups inside ``build-occ``: files beside labels.npz, flags and reasons in the manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datatools.classes import OCC_EMPTY


@pytest.mark.slow
def test_build_occ_writes_the_extra_groups_with_flags_and_reasons(realdata_dir, tmp_path):
    from labels.build import BuildOptions, build_occ
    from labels.config import OccConfig

    root = realdata_dir / "nuscenes-keyframe"
    out = tmp_path / "store"
    token = "e93e98b63d3b40209056d129dc53ceee"
    stale = out / "scene-0001" / token / "map.npz"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"left by an earlier build")
    summary = build_occ(OccConfig(), root, "v1.0-mini", out, BuildOptions(workers=1), progress=False)
    assert summary.ok
    folder = out / "scene-0001" / token
    with np.load(folder / "labels.npz", allow_pickle=False) as z:
        assert z.files == ["semantics", "mask_lidar", "mask_camera"]  # no flow: nothing to derive it from
        occupied = z["semantics"] != OCC_EMPTY
        assert z["mask_camera"][occupied].mean() > 0.2 and z["mask_lidar"][occupied].mean() > 0.3
    assert sorted(p.name for p in folder.iterdir()) == ["agents.npz", "depth.npz", "labels.npz", "trajectory.npz"]
    manifest = json.loads((out / "manifest.json").read_text())
    sample = manifest["samples"][0]
    flags, reasons = sample["flags"], sample["reasons"]
    assert flags["mask_lidar"] and flags["mask_camera"] and flags["detection"] and flags["camera_depth"]
    for flag in ("flow", "future_occupancy", "planning", "motion", "map"):
        assert not flags[flag] and reasons[flag]
    assert "no map expansion" in reasons["map"]
    assert manifest["summary"]["flag_counts"]["mask_camera"] == 1
    timing = manifest["scenes"][0]["timing"]
    assert timing["extras"] > 0
    # each group's own seconds (wall, CPU) are recorded, and they are part of the extras stage
    assert set(timing["groups"]) == {"mask_lidar", "mask_camera", "flow", "future", "trajectory", "agents", "map",
                                     "camera_depth"}
    assert timing["groups"]["mask_camera"][0] > 0 and timing["groups"]["mask_camera"][1] > 0
    assert sum(w for w, _ in timing["groups"].values()) <= timing["extras"] + 1e-3
    assert timing["cpu"]["surface"] > 0 and set(timing["cpu"]) == {"aggregate", "surface", "label", "extras", "write"}
    from labels.scene_task import SceneTiming
    assert SceneTiming.from_dict(timing).to_dict() == timing


def _keyframe_copy(realdata_dir, tmp_path, name: str):
    import shutil

    root = tmp_path / name
    shutil.copytree(realdata_dir / "nuscenes-keyframe", root)
    return root


@pytest.mark.slow
def test_build_occ_camera_depth_degrades_on_missing_images(realdata_dir, tmp_path):
    """A missing image file leaves its camera out (reported, naming the file); with no image file or
    no camera sample_data at all the sample gets no depth file and the flag False, with a reason."""
    from datatools.nuscenes_source import NuScenesSource
    from labels.build import BuildOptions, build_occ
    from labels.config import OccConfig

    token = "e93e98b63d3b40209056d129dc53ceee"
    one = _keyframe_copy(realdata_dir, tmp_path, "one_missing")
    back = NuScenesSource(one, "v1.0-mini").keyframe(token).cameras["CAM_BACK"].image_path
    back.unlink()
    summary = build_occ(OccConfig(), one, "v1.0-mini", tmp_path / "s1", BuildOptions(workers=1), progress=False)
    assert summary.ok
    manifest = json.loads((tmp_path / "s1" / "manifest.json").read_text())
    sample = manifest["samples"][0]
    assert sample["flags"]["camera_depth"]
    missing = [p for p in sample["problems"] if p["kind"] == "missing_image"]
    assert len(missing) == 1 and missing[0]["path"] == str(back) and missing[0]["action"] == "degraded"
    with np.load(tmp_path / "s1" / "scene-0001" / token / "depth.npz", allow_pickle=False) as z:
        assert z.files == ["points", "camera", "semantics", "image_hw"]
        assert set(np.unique(z["camera"])) == {0, 1, 2, 4, 5} and (z["image_hw"][3] == 0).all()

    for p in (one / "samples").glob("CAM_*/*.jpg"):
        p.unlink()
    build_occ(OccConfig(), one, "v1.0-mini", tmp_path / "s2", BuildOptions(workers=1), progress=False)
    sample = json.loads((tmp_path / "s2" / "manifest.json").read_text())["samples"][0]
    assert not sample["flags"]["camera_depth"] and "image" in sample["reasons"]["camera_depth"]
    assert not (tmp_path / "s2" / "scene-0001" / token / "depth.npz").exists()

    none = _keyframe_copy(realdata_dir, tmp_path, "no_cameras")
    tables = none / "v1.0-mini"
    records = json.loads((tables / "sample_data.json").read_text())
    (tables / "sample_data.json").write_text(json.dumps([r for r in records if "CAM_" not in r["filename"]]))
    summary = build_occ(OccConfig(), none, "v1.0-mini", tmp_path / "s3", BuildOptions(workers=1), progress=False)
    assert summary.ok
    sample = json.loads((tmp_path / "s3" / "manifest.json").read_text())["samples"][0]
    assert sample["flags"]["occupancy"] and not sample["flags"]["camera_depth"]
    assert sample["reasons"]["camera_depth"] == "the sample has no camera"
    assert not (tmp_path / "s3" / "scene-0001" / token / "depth.npz").exists()
