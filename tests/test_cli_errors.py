"""The exit-code policy of the console apps (cli/errors.py): bad input data exits 1 with one
``error: ...`` line naming the file, a diverged run exits 3, anything else keeps its traceback."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.errors import EXIT_DATA, EXIT_DIVERGED, handle_errors
from cli.eval import app as eval_app
from cli.train import app as train_app
from datatools.errors import DataError

runner = CliRunner()


@pytest.fixture
def bad_manifest(tmp_path):
    folder = tmp_path / "shards"
    folder.mkdir()
    (folder / "manifest.json").write_text("{not json")
    return folder


def _assert_data_error(result, name: str) -> None:
    assert result.exit_code == EXIT_DATA == 1, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and name in lines[0], result.stderr
    assert "Traceback" not in result.output


def test_data_app_maps_a_data_error_to_exit_1_naming_the_file(bad_manifest):
    _assert_data_error(runner.invoke(data_app, ["inspect", str(bad_manifest)]), "manifest.json")
    _assert_data_error(runner.invoke(data_app, ["verify", str(bad_manifest), "--quiet"]), "manifest.json")


def test_train_app_maps_a_data_error_to_exit_1_naming_the_file(bad_manifest, tmp_path):
    result = runner.invoke(train_app, ["--manifest", str(bad_manifest), "--out", str(tmp_path / "run"),
                                       "--no-progress"])
    _assert_data_error(result, "manifest.json")


def test_eval_app_maps_a_data_error_to_exit_1_naming_the_file(bad_manifest, tmp_path):
    checkpoint = tmp_path / "step-00000001.pt"
    checkpoint.write_bytes(b"")
    result = runner.invoke(eval_app, ["--checkpoint", str(checkpoint), "--manifest", str(bad_manifest),
                                      "--out", str(tmp_path / "eval.json"), "--no-progress"])
    _assert_data_error(result, "manifest.json")


def test_shards_and_manifest_together_are_a_usage_error(bad_manifest, tmp_path):
    for app, extra in ((train_app, []), (eval_app, ["--checkpoint", str(bad_manifest / "manifest.json")])):
        result = runner.invoke(app, [*extra, "--out", str(tmp_path / "o"), "--manifest", str(bad_manifest),
                                     "--shards", "x.tar"])
        assert result.exit_code == 2 and "give exactly one of --shards and --manifest" in result.output


def test_handle_errors_codes(capsys):
    from model.train.loop import TrainingDiverged

    with pytest.raises(typer.Exit) as exit_:
        with handle_errors():
            raise DataError("shard is truncated", "S/train-000000.tar", "tok")
    assert exit_.value.exit_code == EXIT_DATA
    assert capsys.readouterr().err == "error: shard is truncated | file: S/train-000000.tar | sample: tok\n"
    with pytest.raises(typer.Exit) as exit_:
        with handle_errors():
            raise TrainingDiverged("5 steps had a non-finite loss")
    assert exit_.value.exit_code == EXIT_DIVERGED == 3
    with pytest.raises(typer.Exit) as exit_:
        with handle_errors(RuntimeError):
            raise RuntimeError("the ray executor needs Ray")
    assert exit_.value.exit_code == EXIT_DATA
    with pytest.raises(typer.Exit) as exit_:           # an explicit exit passes through, code kept
        with handle_errors(RuntimeError):
            raise typer.Exit(0)
    assert exit_.value.exit_code == 0
    with pytest.raises(KeyError):                      # a bug keeps its traceback
        with handle_errors():
            raise KeyError("x")


@pytest.mark.parametrize("app, args, option, choices", [
    (data_app, ["build-occ", "--dataroot", "{tmp}", "--version", "v", "--mode", "fast"], "--mode",
     ("default", "faithful")),
    (data_app, ["build-occ", "--dataroot", "{tmp}", "--version", "v", "--executor", "dask"], "--executor",
     ("process", "ray")),
    (data_app, ["build-occ", "--dataroot", "{tmp}", "--version", "v", "--export", "kitti"], "--export",
     ("surroundocc", "occ3d")),
    (train_app, ["--config", "huge"], "--config", ("tiny", "paper")),
    (eval_app, ["--checkpoint", "{tmp}/c.pt", "--device", "tpu"], "--device", ("auto", "cpu", "cuda")),
])
def test_a_bad_choice_is_a_usage_error_listing_the_choices(tmp_path, app, args, option, choices):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert option in result.stderr and all(repr(c) in result.stderr for c in choices), result.stderr


def test_choices_match_the_library():
    from cli.cmd_build_occ import Executor, Export, Mode
    from cli.eval import Device
    from labels.config import MODES
    from labels.executors import EXECUTORS
    from labels.scene_task import EXPORTS

    assert tuple(m.value for m in Mode) == MODES and tuple(e.value for e in Executor) == EXECUTORS
    assert tuple(e.value for e in Export) == EXPORTS
    assert [d.value for d in Device] == ["auto", "cpu", "cuda"]
