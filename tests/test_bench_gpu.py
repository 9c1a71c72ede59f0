"""bench/gpu.py's CPU branch: without CUDA it says so, runs the CPU parts, prints parseable JSON lines
and exits 0; a part that fails is an error line and exit 1 (the CUDA branch needs a GPU, so only the
lines a CPU gives are checked here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import train_data

REPO = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, list[dict]]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "gpu.py"), "--work", str(tmp_path / "work"),
                           "--threads", "1", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    return proc, lines


def _parts(lines: list[dict], part: str) -> list[dict]:
    return [r for r in lines if r["part"] == part]


@pytest.mark.slow
def test_cpu_parts_print_json_lines_and_exit_0(tmp_path):
    out = tmp_path / "gpu.jsonl"
    proc, lines = _run(tmp_path, "--parts", "splat,dcn,jpeg", "--gaussians", "300", "--repeats", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [json.loads(line) for line in out.read_text().splitlines()] == lines
    (env,) = _parts(lines, "env")
    assert env["torch"] == torch.__version__ and env["wheels_problem"] is None
    if not torch.cuda.is_available():
        (note,) = _parts(lines, "cuda")
        assert note["available"] is False and "skipped" in note["message"]
        assert not any("gpu" in r for r in lines)
    (sp,) = [r for r in _parts(lines, "splat") if r["device"] == "cpu"]
    assert sp["gaussians"] == 300 and sp["voxels"] == 640_000 and sp["box_pairs"] > 0 and sp["total_s"] > 0
    dcn = [r for r in _parts(lines, "dcn") if r["device"] == "cpu"]
    assert {r["impl"] for r in dcn} == {"torch"} | ({"torchvision"} if env["dcn_auto"] == "torchvision" else set())
    jpeg = [r for r in _parts(lines, "jpeg") if r.get("decoder") == "opencv"]
    if (REPO.parent / "shared" / "realdata" / "nuscenes-keyframe").is_dir():
        assert jpeg[0]["images"] == 6 and jpeg[0]["images_per_s"] > 0
    assert all("error" not in r for r in lines)


@pytest.mark.slow
def test_tiny_training_loader_and_ddp_parts_on_cpu(tmp_path):
    shards = train_data.build_shards(tmp_path / "shards", scenes=2, samples=4)
    overrides = [w for k, v in train_data.MICRO_OVERRIDES.items() for w in ("--override", f"{k}={v}")]
    proc, lines = _run(tmp_path, "--parts", "tiny,ddp", "--shards", str(shards / "manifest.json"),
                       "--split", "all", "--tiny-steps", "4", "--loader-batches", "3", "--ddp-steps", "2", *overrides)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (tiny,) = [r for r in _parts(lines, "tiny_train") if r["device"] == "cpu"]
    assert tiny["steps"] == 4 and tiny["nonfinite_skips"] == 0 and tiny["steps_per_s"] > 0
    (loader,) = [r for r in _parts(lines, "loader") if r["device"] == "cpu"]
    assert loader["samples_per_s"] > 0 and loader["image_size"] == [64, 112]
    (ddp,) = [r for r in _parts(lines, "ddp") if r["device"] == "cpu"]
    assert ddp["backend"] == "gloo" and ddp["world_size"] == 1
    assert ddp["max_param_diff_vs_plain"] <= 1e-6   # one DDP rank trains exactly like plain training


@pytest.mark.slow
def test_spconv_backend_part_on_cpu_checks_its_harness_and_times_tiny(tmp_path):
    overrides = [w for k, v in train_data.MICRO_OVERRIDES.items() for w in ("--override", f"{k}={v}")]
    proc, lines = _run(tmp_path, "--parts", "spconv", "--spconv-cpu", "--spconv-steps", "1", *overrides)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (env,) = _parts(lines, "env")
    assert env["sparse_conv"]["backend"] in ("spconv", "triton") and env["spconv_setup_choice"]["reason"]
    (cpu,) = [r for r in _parts(lines, "spconv_backends") if r["device"] == "cpu"]
    assert cpu["runs"] == ["spconv"]                      # spconv-triton, where installed, needs a GPU
    if "triton" in cpu["does_not_run"]:
        assert "GPU" in cpu["does_not_run"]["triton"]
    parity = [r for r in _parts(lines, "spconv_parity") if r["device"] == "cpu"]
    assert {r["layer"] for r in parity} == {"encoder_self", "temporal", "neck"}
    for r in parity:    # one backend against itself on one thread: the harness copies weights and inputs exactly
        assert r["dtype"] == "fp32" and r["equal"] and set(r["rel_err"].values()) == {0.0}
        assert "output" in r["rel_err"] and "grad_input" in r["rel_err"] and len(r["rel_err"]) > 3
    (step,) = [r for r in _parts(lines, "spconv_step") if r["device"] == "cpu"]
    assert step["preset"] == "tiny" and step["backend"] == "spconv" and step["fits"] and step["seconds_per_step"] > 0


@pytest.mark.slow
def test_a_failing_part_is_an_error_line_and_exit_1_and_unknown_parts_are_refused(tmp_path):
    proc, lines = _run(tmp_path, "--parts", "tiny", "--shards", str(tmp_path / "missing" / "manifest.json"))
    assert proc.returncode == 1
    (err,) = [r for r in lines if "error" in r]
    assert err["part"] == "tiny_train" and "missing" in err["error"]
    proc, _ = _run(tmp_path, "--parts", "splat,warp")
    assert proc.returncode == 2 and "unknown parts ['warp']" in proc.stderr
