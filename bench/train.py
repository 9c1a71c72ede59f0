"""Benchmark of one training step (forward, losses, backward, AdamW) of a preset; prints JSON.

The batch is the model package's self-consistent synthetic batch (``model.data.synthetic``), so the
number measures the model and the optimiser, not the loader (see ``bench/loader.py``). Reported:
steps/s and samples/s after warm-up, and peak memory (resident set size on CPU, the CUDA caching
allocator's peak on a GPU).

    .venv/bin/python bench/train.py                       # tiny on CPU
    .venv/bin/python bench/train.py --preset paper --device cuda --amp bf16
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from model.config import build_config  # noqa: E402
from model.data.synthetic import make_synthetic_batch  # noqa: E402
from model.nn.gaussianad import build_model, compute_losses  # noqa: E402
from model.train.loop import build_optimizer  # noqa: E402
from model.train.train_config import build_train_config  # noqa: E402


def measure_train_step(preset: str, device: torch.device, amp: str = "off", batch_size: int = 1, steps: int = 3,
                       warmup: int = 1, overrides: Sequence[str] = ()) -> dict:
    """Seconds per optimizer step (after ``warmup`` steps) and peak memory of ``preset`` on ``device``.

    ``amp`` (off, bf16, fp16) applies on CUDA only; ``overrides`` are ``model.*`` / ``loss.*`` words.
    Peak memory is the CUDA caching allocator's ``max_memory_allocated`` over the timed steps, or the
    process's peak resident set on CPU.
    """
    cfg = build_config(preset, dict(o.split("=", 1) for o in overrides))
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train()
    opt = build_optimizer(model, build_train_config({}))
    batch = make_synthetic_batch(cfg, batch_size).to(device)
    use_amp = device.type == "cuda" and amp != "off"
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp == "fp16")

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=dtype) if use_amp else contextlib.nullcontext():
            losses = compute_losses(model(batch), batch, cfg)
        scaler.scale(losses.total).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        scaler.step(opt)
        scaler.update()
        return float(losses.total.detach())

    for _ in range(warmup):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    losses = [step() for _ in range(steps)]
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = (time.perf_counter() - t) / steps
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    params = sum(p.numel() for p in model.parameters())
    return {
        "benchmark": "train_step", "preset": preset, "overrides": list(overrides), "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch_threads": torch.get_num_threads(), "amp": amp if use_amp else "off",
        "batch_size": batch_size, "image_size": list(cfg.model.image_size),
        "num_gaussians": cfg.model.num_gaussians, "label_grid": list(cfg.model.label_grid.shape),
        "parameters": params, "seconds_per_step": round(seconds, 3), "steps_per_s": round(1 / seconds, 3),
        "samples_per_s": round(batch_size / seconds, 3),
        "peak_memory_MiB": round(peak, 1), "peak_memory_kind": "cuda_allocated" if device.type == "cuda" else "rss",
        "losses": [round(v, 4) for v in losses]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--amp", default="off", choices=["off", "bf16", "fp16"], help="autocast dtype on CUDA")
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3, help="timed steps")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads on CPU (0: default)")
    ap.add_argument("override", nargs="*", help="model.* / loss.* overrides, key=value")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(json.dumps(measure_train_step(args.preset, torch.device(args.device), args.amp, args.batch_size,
                                        args.steps, args.warmup, args.override), indent=1))


if __name__ == "__main__":
    main()
