"""Small fixes of the label builder, each against a tiny synthetic world: a missing lidarseg file
stays in its keyframe, the sweeps after the last keyframe are used, a store built by other code or
from other tables is rebuilt, and a second run is kept off a store being written."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from datatools.errors import DataError
from datatools.nuscenes_source import NuScenesSource
from datatools.supervision import OCC_UNKNOWN
from datatools.synth import SynthConfig, generate
from labels.aggregate import aggregate_scene
from labels.build import BuildOptions, build_occ
from labels.config import OccConfig
from labels.occupancy import label_keyframe
from labels.resume import code_fingerprint, store_lock
from labels.semantics import static_labels
from labels.surface import surfaces

VERSION = "v1.0-synth"
FAST = OccConfig(static_cell=1.0, static_downsample=0.4, object_cell=0.4)
TINY = SynthConfig(scenes=1, samples=4, sweeps_per_keyframe=2, trailing_sweeps=2, seed=2, cameras=False,
                   turn_scenes=())


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "root"
    generate(TINY, root, progress=False)
    return root


def test_sweeps_after_the_last_keyframe_are_aggregated(tiny) -> None:
    src = NuScenesSource(tiny, VERSION)
    scene = src.scenes()[0]
    sweeps = src.sweeps(scene)
    assert len(sweeps) == TINY.scans_per_scene
    assert [s.is_key_frame for s in sweeps[-3:]] == [True, False, False]
    agg = aggregate_scene(src, scene, FAST)
    assert agg.num_scans == agg.num_scans_total == TINY.scans_per_scene
    assert len(agg.scan_origins) == TINY.scans_per_scene
    assert np.isin([TINY.scans_per_scene - 2, TINY.scans_per_scene - 1], agg.static_scan).all()


@pytest.mark.slow
def test_a_missing_lidarseg_file_affects_only_its_keyframe(tiny, tmp_path) -> None:
    root = tmp_path / "root"
    shutil.copytree(tiny, root, ignore=shutil.ignore_patterns("truth"))
    src = NuScenesSource(root, VERSION)
    kfs = src.keyframes(src.scenes()[0])
    records = json.loads((root / VERSION / "lidarseg.json").read_text())
    gone = next(r for r in records if r["sample_data_token"] == kfs[1].lidar.token)
    (root / gone["filename"]).unlink()  # the devkit wants one file per record: both go
    (root / VERSION / "lidarseg.json").write_text(json.dumps([r for r in records if r is not gone]))
    src = NuScenesSource(root, VERSION)
    agg = aggregate_scene(src, src.scenes()[0], FAST)
    assert any(p.kind == "missing_lidarseg" and p.sample == kfs[1].token for p in agg.problems)
    static = static_labels(agg, FAST)
    unknown = {s.keyframe.keyframe.index: int((label_keyframe(s, static, FAST) == OCC_UNKNOWN).sum())
               for s in surfaces(agg, FAST)}
    assert unknown[1] > 0
    assert unknown[0] == unknown[2] == unknown[3] == 0


def _build(root, out):
    options = BuildOptions(workers=1, keyframe_limit=1, extras=False)
    return build_occ(FAST, root, VERSION, out, options, progress=False)


@pytest.mark.slow
def test_a_stale_store_is_rebuilt_after_a_code_or_table_change(tiny, tmp_path) -> None:
    root = tmp_path / "root"
    shutil.copytree(tiny, root, ignore=shutil.ignore_patterns("truth"))
    out = tmp_path / "out"
    assert [r.status for r in _build(root, out).scenes] == ["done"]
    assert [r.status for r in _build(root, out).scenes] == ["reused"]
    # a record written by other code: the same configuration, another code fingerprint
    record = out / "synth-0000" / "scene.json"
    doc = json.loads(record.read_text())
    assert f"code:{code_fingerprint()}" in doc["build_key"]
    doc["build_key"] = doc["build_key"].replace(f"code:{code_fingerprint()}", "code:0123456789abcdef")
    record.write_text(json.dumps(doc))
    assert [r.status for r in _build(root, out).scenes] == ["done"]
    # another revision of the dataset's tables
    table = root / VERSION / "scene.json"
    scenes = json.loads(table.read_text())
    scenes[0]["description"] += " (revised)"
    table.write_text(json.dumps(scenes))
    assert [r.status for r in _build(root, out).scenes] == ["done"]
    assert [r.status for r in _build(root, out).scenes] == ["reused"]


def test_a_second_run_is_kept_off_a_store_being_written(tiny, tmp_path) -> None:
    out = tmp_path / "out"
    with store_lock(out):
        with pytest.raises(DataError, match="another build-occ run") as err:
            _build(tiny, out)
        assert err.value.kind == "store_locked"
    assert not (out / "synth-0000").exists()  # the refused run wrote nothing
    with store_lock(out):  # released by the refused run as well
        pass
