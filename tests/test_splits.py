"""The training / evaluation split defaults of gaussianad-train and gaussianad-eval, and the guard
against training on the evaluation split (datatools.splits, shards.splits)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from cli.train import app as train_app
from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID
from datatools.splits import custom_split_names, version_split_pair
from shards.manifest import ShardEntry, ShardManifest, SourceInfo, SplitEntry
from shards.schema import SCHEMA_VERSION
from shards.splits import EvalSplitError, evaluation_splits, training_split

runner = CliRunner()


def _manifest(version: str, splits: dict[str, list[str]], dataroot: str = "") -> ShardManifest:
    """A manifest whose splits hold one shard each with these scenes (no samples: the rule reads names)."""
    entries = tuple(SplitEntry(name, len(scenes), (ShardEntry(f"{name}-000000.tar", "0" * 64, 0, tuple(scenes), ()),))
                    for name, scenes in splits.items())
    return ShardManifest(SCHEMA_VERSION, DEFAULT_GRID, SourceInfo(dataroot, version), None, entries)


MINI = {"mini_train": ["scene-0061", "scene-0553"], "mini_val": ["scene-0103"]}


def test_each_version_has_its_pair(tmp_path):
    assert (version_split_pair("v1.0-mini").train, version_split_pair("v1.0-mini").eval) == ("mini_train", "mini_val")
    assert (version_split_pair("v1.0-trainval").train, version_split_pair("v1.0-trainval").eval) == ("train", "val")
    # a custom dataroot: its splits.json decides
    (tmp_path / "v1.0-custom").mkdir()
    (tmp_path / "v1.0-custom" / "splits.json").write_text(json.dumps({"mini_val": [], "mini_train": []}))
    names = custom_split_names(tmp_path, "v1.0-custom")
    assert names == ["mini_train", "mini_val"]
    assert version_split_pair("v1.0-custom", names).train == "mini_train"
    assert version_split_pair("v1.0-custom", None).train == "train"
    assert custom_split_names(tmp_path, "v1.0-none") is None


def test_training_defaults_to_the_versions_training_split_and_refuses_the_evaluation_split():
    man = _manifest("v1.0-mini", MINI)
    assert training_split(man) == "mini_train"
    with pytest.raises(EvalSplitError, match="'mini_val' is the evaluation split.*--allow-eval-split"):
        training_split(man, "mini_val")
    assert training_split(man, "mini_val", allow_eval_split=True) == "mini_val"
    # a split holding the evaluation scenes counts as the evaluation split
    both = _manifest("v1.0-mini", {**MINI, "all": MINI["mini_train"] + MINI["mini_val"]})
    with pytest.raises(EvalSplitError, match="shares 1 scene.*scene-0103"):
        training_split(both, "all")
    assert training_split(both, "all", allow_eval_split=True) == "all"


def test_a_missing_training_split_says_what_the_manifest_holds_and_how_to_make_it():
    man = _manifest("v1.0-mini", {"all": MINI["mini_train"]})
    with pytest.raises(DataError, match=r"no 'mini_train' split \(has: all\).*--split mini_train") as err:
        training_split(man, where="S/manifest.json")
    assert err.value.path == "S/manifest.json"
    with pytest.raises(DataError, match=r"no 'train' split \(has: all\)$"):
        training_split(man, "train")
    assert training_split(man, "all") == "all"  # named, and no evaluation split beside it to share scenes with


def test_evaluation_defaults_to_the_matching_pair():
    chosen = evaluation_splits(_manifest("v1.0-mini", MINI))
    assert (chosen.split, chosen.baseline, chosen.notes, chosen.baseline_missing) == ("mini_val", "mini_train", (), "")
    chosen = evaluation_splits(_manifest("v1.0-trainval", {"train": ["a"], "val": ["b"]}), None, "val")
    assert (chosen.split, chosen.baseline) == ("val", "val")
    # only "all": every split is scored, and the missing baselines' split is explained
    chosen = evaluation_splits(_manifest("v1.0-mini", {"all": ["a"]}))
    assert chosen.split is None and "no 'mini_val' split" in chosen.notes[0] and "every split" in chosen.notes[0]
    assert "training split of v1.0-mini's official splits" in chosen.baseline_missing
    assert "has: all" in chosen.baseline_missing and "--baseline-split" in chosen.baseline_missing
    # without a manifest (a shard pattern) nothing is chosen but the baselines' old default
    assert evaluation_splits(None).split is None and evaluation_splits(None).baseline == "train"


def test_train_command_refuses_the_evaluation_split_without_the_flag(tmp_path):
    man = _manifest("v1.0-mini", MINI)
    man.write(tmp_path)
    res = runner.invoke(train_app, ["--manifest", str(tmp_path), "--split", "mini_val", "--out", str(tmp_path / "r"),
                                    "--no-progress"])
    assert res.exit_code == 2 and "--allow-eval-split" in res.output
    # with the flag the split is accepted and the run goes on to read its shards (absent here)
    res = runner.invoke(train_app, ["--manifest", str(tmp_path), "--split", "mini_val", "--allow-eval-split",
                                    "--out", str(tmp_path / "r"), "--no-progress"])
    assert res.exit_code == 1 and "mini_val-000000.tar" in res.stderr and "does not exist" in res.stderr
    _manifest("v1.0-mini", {"all": ["a"]}).write(tmp_path)
    res = runner.invoke(train_app, ["--manifest", str(tmp_path), "--out", str(tmp_path / "r"), "--no-progress"])
    assert res.exit_code == 1 and "no 'mini_train' split (has: all)" in res.stderr
