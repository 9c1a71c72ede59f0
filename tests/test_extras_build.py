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
    assert sorted(p.name for p in folder.iterdir()) == ["agents.npz", "labels.npz", "trajectory.npz"]
    manifest = json.loads((out / "manifest.json").read_text())
    sample = manifest["samples"][0]
    flags, reasons = sample["flags"], sample["reasons"]
    assert flags["mask_lidar"] and flags["mask_camera"] and flags["detection"]
    for flag in ("flow", "future_occupancy", "planning", "motion", "map"):
        assert not flags[flag] and reasons[flag]
    assert "no map expansion" in reasons["map"]
    assert manifest["summary"]["flag_counts"]["mask_camera"] == 1
    assert manifest["scenes"][0]["timing"]["extras"] > 0
