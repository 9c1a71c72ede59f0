"""`gaussianad-data shard / verify / inspect` end to end on the real keyframe: exit codes and what they print."""

from __future__ import annotations

import pytest
import typer
from shards_labels import write_label_store
from typer.testing import CliRunner

from cli.cmd_shard import parse_size
from cli.data import app
from datatools.grid import DEFAULT_GRID

TOKEN = "e93e98b63d3b40209056d129dc53ceee"


def test_parse_size_units():
    assert parse_size("1GB") == 10**9 and parse_size("500MB") == 5 * 10**8 and parse_size("2GiB") == 2 * 2**30
    assert parse_size("1.5kb") == 1500 and parse_size("4096") == 4096
    for bad in ("1XB", "-1MB", "0", "lots"):
        with pytest.raises(typer.BadParameter):
            parse_size(bad)


def test_shard_verify_inspect_commands(realdata_dir, tmp_path):
    runner = CliRunner()
    write_label_store(tmp_path / "labels", [("scene-0001", TOKEN)], DEFAULT_GRID)
    args = ["shard", "--dataroot", str(realdata_dir / "nuscenes-keyframe"), "--version", "v1.0-mini",
            "--labels", str(tmp_path / "labels"), "--out", str(tmp_path / "s"), "--split", "train", "--quiet"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "train: 1 shards (1 written, 0 kept), 1 samples" in result.output
    assert "problems: 0 samples skipped" in result.output

    result = runner.invoke(app, ["verify", str(tmp_path / "s"), "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("OK: 1 shards, 1 samples")

    result = runner.invoke(app, ["inspect", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    assert "train-000000.tar" in result.output and "[train] total" in result.output
    assert "occupancy_semantics" in result.output and "1 / 1" in result.output

    tar = tmp_path / "s" / "train-000000.tar"
    data = bytearray(tar.read_bytes())
    data[len(data) // 2] ^= 0xFF
    tar.write_bytes(bytes(data))
    result = runner.invoke(app, ["verify", str(tmp_path / "s"), "--quiet"])
    assert result.exit_code == 1
    assert f"train-000000.tar sample {TOKEN}:" in result.output and "FAILED" in result.output

    result = runner.invoke(app, [*args[:-1], "--maxsize", "lots"])
    assert result.exit_code == 2 and "maxsize" in result.output.lower()
    result = runner.invoke(app, [*args[:4], "v1.0-nope", *args[5:]])
    assert result.exit_code == 1 and "v1.0-nope" in result.output
    result = runner.invoke(app, [*args[:-3], "--split", "nosuchsplit"])
    assert result.exit_code == 1 and "unknown split" in result.output
