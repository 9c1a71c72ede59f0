"""``labels.build.BuildOptions``: the one check of a build-occ run's choices, by the library and the
command line alike (no dataset is opened here)."""

from __future__ import annotations

import dataclasses

import pytest
from typer.testing import CliRunner

from cli.data import app
from labels.build import BuildOptionError, BuildOptions, build_occ
from labels.config import OccConfig

runner = CliRunner()


@pytest.mark.parametrize("fields, name", [
    ({"executor": "dask"}, "executor"),
    ({"ray_address": "ray://head:10001"}, "ray_address"),  # the default executor is the process pool
    ({"workers": 0}, "workers"),
    ({"workers": 1.5}, "workers"),
    ({"workers": True}, "workers"),
    ({"keyframe_limit": 0}, "keyframe_limit"),
    ({"keyframe_limit": -3}, "keyframe_limit"),
    ({"exports": ("kitti",)}, "exports"),
    ({"exports": "surroundocc"}, "exports"),
    ({"scenes": "scene-0001"}, "scenes"),
    ({"scenes": ("scene-0001", "")}, "scenes"),
])
def test_each_bad_option_is_a_value_error_naming_it(fields, name):
    with pytest.raises(ValueError, match=rf"^{name} ") as raised:
        BuildOptions(**fields)
    assert isinstance(raised.value, BuildOptionError) and raised.value.field == name
    assert str(raised.value) == f"{name} {raised.value.reason}"


def test_options_are_normalised():
    options = BuildOptions(scenes=["b", "a"], exports=["surroundocc", "surroundocc"], workers=2,
                           executor="ray", ray_address="ray://head:10001", keyframe_limit=1)
    assert options.exports == ("surroundocc",)  # sorted and unique: it is part of the build key
    assert options.scenes == ("b", "a")  # the order given, as the manifest records it
    assert options.worker_count == 2
    default = BuildOptions()
    assert default.scenes is None and default.exports == () and default.executor == "process"
    assert default.worker_count >= 1 and default.extras and not default.strict
    with pytest.raises(dataclasses.FrozenInstanceError):
        default.workers = 3  # type: ignore[misc]


def test_build_occ_takes_only_an_options_object(tmp_path):
    with pytest.raises(TypeError, match="BuildOptions"):
        build_occ(OccConfig(), tmp_path, "v1.0-mini", tmp_path / "out", {"workers": 1})  # type: ignore[arg-type]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, option", [
    (["--workers", "0"], "--workers"),
    (["--keyframe-limit", "0"], "--keyframe-limit"),
    (["--ray-address", "ray://head:10001"], "--ray-address"),
    (["--executor", "process", "--ray-address", "ray://head:10001"], "--ray-address"),
])
def test_the_cli_reports_a_bad_option_as_a_usage_error_naming_it(tmp_path, args, option):
    result = runner.invoke(app, ["build-occ", "--dataroot", str(tmp_path), "--version", "v1.0-mini",
                                 "--out", str(tmp_path / "out"), "--no-progress", *args])
    assert result.exit_code == 2, result.output
    assert "Invalid value for" in result.stderr and option in result.stderr, result.stderr
    assert "Traceback" not in result.output and not (tmp_path / "out").exists()


@pytest.mark.parametrize("setting, message", [
    ("heights.recover=maybe", "needs true/false"),
    ("box_scal=1.2", "known: mode, grid"),
    ("box_scale", "is not key=value"),
    ("box_scale=0.5", "box_scale must be >= 1"),
])
def test_a_bad_generator_setting_is_a_usage_error(tmp_path, setting, message):
    result = runner.invoke(app, ["build-occ", "--dataroot", str(tmp_path), "--version", "v1.0-mini",
                                 "--out", str(tmp_path / "out"), "--no-progress", "--set", setting])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.stderr.split()), result.stderr
    assert not (tmp_path / "out").exists()


def test_generator_settings_reach_the_recorded_config(synth_root, tmp_path):
    import json

    out = tmp_path / "labels"
    result = runner.invoke(app, ["build-occ", "--dataroot", str(synth_root), "--version", "v1.0-synth",
                                 "--out", str(out), "--scenes", "synth-0000", "--keyframe-limit", "1", "--workers",
                                 "1", "--no-extras", "--no-progress", "--semantic-max-distance", "2",
                                 "--set", "heights.recover=false", "--set", "box_scale=1.25",
                                 "--set", "ego_half_extent=2.5,2.5,3"])
    assert result.exit_code == 0, result.output
    recorded = OccConfig.from_dict(json.loads((out / "manifest.json").read_text())["config"])
    assert recorded == dataclasses.replace(OccConfig(), semantic_max_distance=2.0, box_scale=1.25,
                                           ego_half_extent=(2.5, 2.5, 3.0),
                                           heights=dataclasses.replace(OccConfig().heights, recover=False))


def test_workers_with_a_ray_address_is_said_to_be_ignored(tmp_path):
    result = runner.invoke(app, ["build-occ", "--dataroot", str(tmp_path), "--version", "v1.0-mini", "--out",
                                 str(tmp_path / "out"), "--no-progress", "--executor", "ray", "--ray-address",
                                 "ray://head:10001", "--workers", "3"])
    assert "--workers 3 is ignored with --ray-address" in result.stderr
    assert result.exit_code == 1 and "version folder 'v1.0-mini' not found" in result.stderr  # before any cluster
    result = runner.invoke(app, ["build-occ", "--dataroot", str(tmp_path), "--version", "v1.0-mini", "--out",
                                 str(tmp_path / "out"), "--no-progress", "--executor", "ray", "--workers", "3"])
    assert "ignored" not in result.stderr and result.exit_code == 1
