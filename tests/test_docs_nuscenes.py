"""docs/nuscenes.md's commands run as written: the v1.0-mini block end to end on a synthetic world
whose version and split names are mini's, and every documented `paper` command passes the trainer's
pretrained-weights check."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
import train_data
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.eval import app as eval_app
from cli.train import app as train_app
from model.config import build_config
from model.nn.weights import random_frozen_backbone

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "nuscenes.md"
BEGIN, END = "<!-- nuscenes-mini:begin -->", "<!-- nuscenes-mini:end -->"
runner = CliRunner()

# Sizes for a CPU test, added to the documented commands (they change how long, not what, is run).
_QUICK = {
    "build-occ": ["--workers", "1", "--no-progress"],
    "shard": ["--quiet"],
    "verify": ["--quiet"],
    "check": ["--no-progress"],
    "gaussianad-train": ["--no-progress", "train.batch_size=1", "train.num_workers=0", "train.checkpoint_every=1",
                         *(f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()
                           if not k.startswith(("model.grid", "model.label_grid", "model.heads.neck",
                                                "model.encoder.self"))),
                         "model.heads.neck_voxel_size=2"],
    "gaussianad-eval": ["--no-progress", "--device", "cpu", "--max-samples", "2", "--no-ablation"],
}


def _commands(text: str) -> list[list[str]]:
    """The shell words of each command of the page's v1.0-mini block."""
    block = text.split(BEGIN, 1)[1].split(END, 1)[0]
    body = re.search(r"```bash\n(.*?)```", block, re.S).group(1).replace("\\\n", " ")
    return [shlex.split(line) for line in body.splitlines() if line.strip() and not line.startswith("#")]


def _run(words: list[str], env: dict[str, str]):
    words = [re.sub(r"\$(\w+)", lambda m: env[m.group(1)], w) for w in words]
    tool = words[0]
    if tool == "gaussianad-data":
        return runner.invoke(data_app, [*words[1:], *_QUICK[words[1]]])
    if tool == "gaussianad-train":
        steps = words.index("--steps") + 1
        words[steps] = "2"
        return runner.invoke(train_app, [*words[1:], *_QUICK[tool]])
    if tool == "gaussianad-eval":
        return runner.invoke(eval_app, [*words[1:], *_QUICK[tool]])
    raise AssertionError(f"docs/nuscenes.md's mini block runs {tool!r}, which this test does not know")


@pytest.mark.slow
def test_the_mini_commands_run_on_a_mini_shaped_world(tmp_path, one_intra_op_thread):
    from datatools.synth import SynthConfig, generate

    root = tmp_path / "nuscenes"
    generate(SynthConfig(version="v1.0-mini", scenes=3, samples=3, sweeps_per_keyframe=1, val_scenes=1,
                         image_size=(160, 90), truth=False), root, progress=False)
    assert set(json.loads((root / "v1.0-mini" / "splits.json").read_text())) == {"mini_train", "mini_val"}
    env = {"NUSCENES": str(root), "WORK": str(tmp_path / "work")}
    commands = _commands(PAGE.read_text(encoding="utf-8"))
    assert [c[:2] for c in commands][:3] == [["gaussianad-data", "check"], ["gaussianad-data", "build-occ"],
                                            ["gaussianad-data", "shard"]]
    outputs = []
    for words in commands:
        res = _run(words, env)
        assert res.exit_code == 0, (words, res.output)
        outputs.append(res.output)
    work = tmp_path / "work"
    manifest = json.loads((work / "shards" / "manifest.json").read_text())
    assert set(manifest["splits"]) == {"mini_train", "mini_val"}
    # the trainer took mini_train without being told, and the evaluation mini_val with mini_train's baselines
    trained = json.loads((work / "run" / "config.json").read_text())
    assert "mini_train-" in json.dumps(trained["data"]) and "mini_val-" not in json.dumps(trained["data"])
    report = json.loads((work / "run" / "metrics.json").read_text())
    assert report["baselines"] is not None and "no baselines" not in outputs[-1]
    assert report["num_samples"] == 2


def _paper_commands() -> list[list[str]]:
    """Every documented command that trains `paper` (docs/nuscenes.md and docs/training.md)."""
    found = []
    for page in ("nuscenes.md", "training.md"):
        text = re.sub(r"\s*\\?\n\s*", " ", (ROOT / "docs" / page).read_text(encoding="utf-8"))
        for chunk in re.findall(r"(?:torchrun|gaussianad-train)[^`]*?--config paper[^`]*", text):
            found.append(shlex.split(chunk))
    return found


def test_every_documented_paper_command_names_pretrained_weights():
    commands = _paper_commands()
    assert len(commands) >= 2
    for words in commands:
        overrides = dict(w.split("=", 1) for w in words if re.match(r"(model|loss)\.", w))
        assert "model.backbone.pretrained" in overrides, words
        cfg = build_config("paper", overrides)
        assert random_frozen_backbone(cfg.model.backbone) is None, words
    # and the check it passes is real: paper without weights is refused
    assert "model.backbone.pretrained" in random_frozen_backbone(build_config("paper").model.backbone)
