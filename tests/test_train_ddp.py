"""DDP with torchrun on CPU (gloo): two ranks over shards of unequal sizes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import train_data

REPO = Path(__file__).resolve().parents[1]
STEPS = 10


def _phase_by_scene(index: int) -> tuple[str, ...]:
    """The mixed flags, shifted by one per scene (four samples each): the ranks stream scenes in
    step, so this is what puts different label groups on them in one step."""
    return train_data.mixed_flags(index + index // 4)


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    return train_data.build_shards(tmp_path_factory.getbasetemp() / "ddp_shards", flags_of=_phase_by_scene)


@pytest.mark.slow
def test_two_ranks_take_the_same_steps_never_hang_and_end_identical(shard_dir, tmp_path):
    sizes = [len(s["samples"]) for sp in json.loads((shard_dir / "manifest.json").read_text())["splits"].values()
             for s in sp["shards"]]
    assert len(set(sizes)) > 1  # unequal shards: rank 0 reads 8 + 4 samples, rank 1 reads 8
    out = tmp_path / "run"
    overrides = [f"{k}={v}" for k, v in train_data.MICRO_OVERRIDES.items()]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1", "--nproc_per_node", "2",
           "-m", "cli.train", "--manifest", str(shard_dir / "manifest.json"), "--split", "all",
           "--config", "tiny",
           "--steps", str(STEPS), "--out", str(out), "--no-progress", *overrides,
           "train.batch_size=1", "train.num_workers=0", "train.log_every=1", "train.checkpoint_every=5",
           "train.shuffle_buffer=4", "train.warmup_steps=0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    # A hang would hit the timeout and fail the test instead of blocking the suite.
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reports = [json.loads((out / "ranks" / f"rank-{r:05d}.json").read_text()) for r in range(2)]
    assert [r["world_size"] for r in reports] == [2, 2]
    assert reports[0]["steps"] == reports[1]["steps"] == STEPS
    assert reports[0]["micro_batches"] == reports[1]["micro_batches"] == STEPS
    assert reports[0]["param_sha256"] == reports[1]["param_sha256"]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))
    # Counts are summed over both ranks (one sample each per step).
    assert all(r["samples/detection_cls"] <= 2 and r["samples/occupancy"] <= 2 for r in records)
    assert any(r["samples/occupancy"] == 1 for r in records)  # ranks with different label groups in one step
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.pt", "step-00000005.pt",
                                                                      "step-00000010.pt"]
