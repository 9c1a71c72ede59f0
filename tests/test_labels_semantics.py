"""Semantics without ignore stripes: a reach that grows with range and labels carried along the
occupied surface."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from datatools.nuscenes_source import NuScenesSource
from labels.aggregate import aggregate_scene
from labels.config import OccConfig
from labels.occupancy import label_keyframe_detail
from labels.quality import QualityCounts, count_labels
from labels.semantics import propagate_labels, static_labels
from labels.surface import surfaces

VERSION = "v1.0-synth"


def test_labels_travel_along_the_surface_by_majority() -> None:
    line = np.array([[i, 0, 0] for i in range(10)] + [[5, 5, 5]], np.int64)  # a row and an island
    classes = np.zeros(len(line), np.uint8)
    classes[0] = 13
    missing = np.ones(len(line), bool)
    missing[0] = False
    got, steps = propagate_labels(line, classes, missing, (10, 10, 10))
    np.testing.assert_array_equal(got[:10], 13)
    np.testing.assert_array_equal(steps[:10], np.arange(10))
    assert got[10] == 0 and steps[10] == -1  # nothing labelled is connected to it
    # a voxel between two labelled neighbours of one class and one of another takes the majority
    vox = np.array([[1, 1, 1], [0, 1, 1], [2, 1, 1], [1, 0, 1], [1, 1, 0]], np.int64)
    cls = np.array([0, 11, 11, 15, 0], np.uint8)
    miss = np.array([True, False, False, False, True])
    got, _ = propagate_labels(vox, cls, miss, (3, 3, 3))
    assert got[0] == 11


@pytest.mark.slow
def test_no_ignore_stripes_on_a_scene_with_lidarseg(synth_root) -> None:
    src = NuScenesSource(synth_root, VERSION)
    scene = src.scene("synth-0000")
    fast = OccConfig(static_cell=1.0, static_downsample=0.4, object_cell=0.4)
    capped = dataclasses.replace(fast, semantic_reach_per_metre=0.0, semantic_propagate=False)
    agg = aggregate_scene(src, scene, fast)
    static = static_labels(agg, fast)
    share, counts = {}, {}
    for name, cfg in (("capped", capped), ("new", fast)):
        zero = occupied = 0
        counts[name] = QualityCounts.zero()
        for surface in surfaces(agg, cfg, agg.keyframes[::2]):
            lab = label_keyframe_detail(surface, static, cfg)
            zero += int((lab.classes == 0).sum())
            occupied += len(lab.classes)
            truth = np.load(synth_root / "truth" / scene.name / f"{surface.keyframe.keyframe.token}.npz")
            counts[name] = counts[name] + count_labels(lab.semantics, truth["semantics"])
        share[name] = zero / occupied
    assert share["capped"] > 0.05  # the fixed 1 m cap: stripes of class 0 between far rings
    assert share["new"] < 0.01
    assert counts["new"].score().miou >= counts["capped"].score().miou
