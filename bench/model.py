"""Benchmark one GaussianAD training step (forward, losses, backward) at batch 1: time and peak memory.

Prints one JSON document with, per preset (``tiny``, ``paper``) and device (CPU; CUDA when present):
forward / loss / backward seconds (best of the timed steps after a warm-up step), the process CPU
seconds of that step (with one thread a load-independent measure of the work), the machine's load
average, peak memory, and,
when a training step does not fit, the error and an inference-only (``no_grad``) measurement.

    python bench/model.py [--presets tiny,paper] [--steps 3] [--mem-limit-gb 10] [--threads 0]

Each measurement runs in a child process. On the CPU the child's address space is capped at
``--mem-limit-gb`` (default: half of the available memory) so that a configuration that does not
fit fails with an allocation error and is reported, instead of exhausting the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from _common import peak_rss_mb

ROOT = Path(__file__).resolve().parents[1]


def _available_gb() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) / 2**20
    except OSError:
        pass
    return 8.0


def _child(preset: str, device_name: str, steps: int, mode: str, mem_limit_gb: float, threads: int) -> dict:
    """Runs inside the child process; returns the measurement."""
    if device_name == "cpu" and mem_limit_gb > 0:
        import resource

        limit = int(mem_limit_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    sys.path.insert(0, str(ROOT))
    import torch

    from model.config import build_config
    from model.data.synthetic import make_synthetic_batch
    from model.nn.gaussianad import build_model, compute_losses

    if threads:
        torch.set_num_threads(threads)
    device = torch.device(device_name)
    cfg = build_config(preset)
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    params = sum(p.numel() for p in model.parameters())
    batch = make_synthetic_batch(cfg, batch_size=1, seed=0).to(device)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    warmup = 1 if (preset == "tiny" or device.type == "cuda") else 0
    for i in range(warmup + steps):
        sync()
        c0 = time.process_time()
        t0 = time.perf_counter()
        if mode == "train":
            model.train()
            out = model(batch)
            sync()
            t1 = time.perf_counter()
            losses = compute_losses(out, batch, cfg)
            sync()
            t2 = time.perf_counter()
            model.zero_grad(set_to_none=True)
            losses.total.backward()
            sync()
            t3 = time.perf_counter()
            del out, losses
        else:
            model.eval()
            with torch.no_grad():
                out = model(batch)
            sync()
            t1 = t2 = t3 = time.perf_counter()
            del out
        cpu = time.process_time() - c0
        if i >= warmup:
            times.append((t1 - t0, t2 - t1, t3 - t2, cpu))
    best = min(times, key=lambda t: sum(t[:3]))
    res = {"preset": preset, "device": device_name, "mode": mode, "fits": True, "parameters": params,
           "gaussians": cfg.model.num_gaussians, "image_size": list(cfg.model.image_size),
           "grid": list(cfg.model.grid.shape), "timed_steps": len(times),
           "forward_s": round(best[0], 3), "loss_s": round(best[1], 3), "backward_s": round(best[2], 3),
           "step_s": round(sum(best[:3]), 3), "step_cpu_s": round(best[3], 3),
           "load_avg_1min": round(os.getloadavg()[0], 2)}
    if device.type == "cuda":
        res["peak_gpu_mem_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
        res["gpu"] = torch.cuda.get_device_name(device)
    res["peak_rss_mb"] = round(peak_rss_mb(), 1)
    res["cpu_threads"] = torch.get_num_threads()
    return res


def _run_child(preset: str, device: str, steps: int, mode: str, mem_limit_gb: float, threads: int,
               timeout_s: int) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", preset, device, mode, "--steps", str(steps),
           "--mem-limit-gb", str(mem_limit_gb), "--threads", str(threads)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=str(ROOT))
    except subprocess.TimeoutExpired:
        return {"preset": preset, "device": device, "mode": mode, "fits": False,
                "error": f"did not finish within {timeout_s} s"}
    for line in reversed(proc.stdout.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    tail = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()][-1:] or [f"exit code {proc.returncode}"]
    return {"preset": preset, "device": device, "mode": mode, "fits": False, "error": tail[0][:300],
            "mem_limit_gb": mem_limit_gb if device == "cpu" else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,paper")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--mem-limit-gb", type=float, default=0.0, help="CPU address-space cap (0: half the free memory)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per child process")
    ap.add_argument("--child", nargs=3, metavar=("PRESET", "DEVICE", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    limit = args.mem_limit_gb or round(_available_gb() / 2, 1)
    if args.child:
        preset, device, mode = args.child
        print(json.dumps(_child(preset, device, args.steps, mode, limit, args.threads)), flush=True)
        return
    import torch

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    report: dict = {"benchmark": "model step, batch 1", "torch": torch.__version__, "cpu_count": os.cpu_count(),
                    "machine": platform.processor() or platform.machine(), "cpu_mem_limit_gb": limit, "results": []}
    for preset in args.presets.split(","):
        for device in devices:
            steps = args.steps if (preset == "tiny" or device == "cuda") else 1
            res = _run_child(preset, device, steps, "train", limit, args.threads, args.timeout)
            report["results"].append(res)
            print(json.dumps(res), file=sys.stderr, flush=True)
            if not res["fits"]:
                inf = _run_child(preset, device, 1, "inference", limit, args.threads, args.timeout)
                report["results"].append(inf)
                print(json.dumps(inf), file=sys.stderr, flush=True)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
