"""Benchmark Gaussian-to-voxel splatting (forward + backward): time, peak memory, scaling in N.

Prints one JSON document. Default: 25,600 Gaussians (the paper's count, scales 0.08-0.64 m as the
``paper`` preset, uniform means, random rotations) onto the 200x200x16 grid (640,000 voxels) with
16 semantic channels, on the CPU and, when one is present, on a CUDA GPU; then the time for
N = 3,200 ... 51,200 Gaussians with a linear fit ``t = fixed + c·N`` (R²) and the log-log slope
over the two largest N (linear: ≈ 1).

    python bench/splat.py [--gaussians 25600] [--repeats 3] [--threads 2] [--no-scaling]

Peak memory: CPU from the process's peak resident set (reset before each measurement through
``/proc/self/clear_refs`` where Linux allows it), GPU from ``torch.cuda.max_memory_allocated``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import peak_rss_mb  # noqa: E402

from datatools.grid import DEFAULT_GRID  # noqa: E402
from model.config import paper_config  # noqa: E402
from model.nn.splat import gaussian_boxes, splat  # noqa: E402


def splat_inputs(n: int, device: torch.device, seed: int = 0) -> list[torch.Tensor]:
    """The benchmark's splatting inputs for ``n`` Gaussians (means, scales, rotations, opacities, semantics;
    batch 1, drawn on the CPU from ``seed``, so every device gets the same values), requiring grad."""
    g = torch.Generator().manual_seed(seed)
    m = paper_config().model
    lo, hi = torch.tensor(DEFAULT_GRID.range_min), torch.tensor(DEFAULT_GRID.range_max)
    means = lo + torch.rand(1, n, 3, generator=g) * (hi - lo)
    scales = m.scale_min + (m.scale_max - m.scale_min) * torch.rand(1, n, 3, generator=g)
    rots = torch.randn(1, n, 4, generator=g)
    opac = torch.rand(1, n, generator=g)
    sem = torch.softmax(torch.randn(1, n, 16, generator=g), dim=-1)
    return [t.to(device).requires_grad_() for t in (means, scales, rots, opac, sem)]


def _reset_peak_rss() -> None:
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(n: int, device: torch.device, repeats: int) -> dict:
    """Best-of-``repeats`` forward and backward seconds and peak memory for ``n`` Gaussians."""
    cfg = paper_config().model.splat
    xs = splat_inputs(n, device)
    with torch.no_grad():
        from model.nn.gaussians import GaussianSet

        gs = GaussianSet(*xs[:4], xs[4], xs[4])
        _, radius = gaussian_boxes(xs[0], gs.covariances(), DEFAULT_GRID, cfg.cutoff_sigma, cfg.max_radius)
        box_pairs = int((2 * radius + 1).prod(dim=-1).sum())
    upstream = None
    fwd, bwd = math.inf, math.inf
    base_rss = peak_rss_mb() if device.type == "cpu" else 0.0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base_gpu = torch.cuda.memory_allocated(device)
    else:
        _reset_peak_rss()
        base_rss = peak_rss_mb()
    for _ in range(repeats + 1):          # the first run warms up allocators and kernels
        for x in xs:
            x.grad = None
        _sync(device)
        t0 = time.perf_counter()
        out = splat(*xs, grid=DEFAULT_GRID, cutoff_sigma=cfg.cutoff_sigma, max_radius=cfg.max_radius,
                    chunk_pairs=cfg.chunk_pairs)
        _sync(device)
        t1 = time.perf_counter()
        if upstream is None:
            upstream = torch.randn_like(out)
        out.backward(upstream)
        _sync(device)
        t2 = time.perf_counter()
        fwd, bwd = min(fwd, t1 - t0), min(bwd, t2 - t1)
        del out
    result = {"gaussians": n, "voxels": DEFAULT_GRID.num_voxels, "channels": 16, "box_pairs": box_pairs,
              "chunk_pairs": cfg.chunk_pairs, "forward_s": round(fwd, 4), "backward_s": round(bwd, 4),
              "total_s": round(fwd + bwd, 4)}
    if device.type == "cuda":
        result["peak_mem_mb"] = round((torch.cuda.max_memory_allocated(device) - base_gpu) / 2**20, 1)
        result["field_mb"] = round(DEFAULT_GRID.num_voxels * 16 * 4 / 2**20, 1)
    else:
        result["peak_rss_mb"] = round(peak_rss_mb(), 1)
        result["peak_rss_increase_mb"] = round(peak_rss_mb() - base_rss, 1)
        result["field_mb"] = round(DEFAULT_GRID.num_voxels * 16 * 4 / 2**20, 1)
    return result


def _fit(xs: list[float], ys: list[float]) -> tuple[float, float, float]:
    """Least squares ``y = a + b x``: ``(a, b, R²)``."""
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    a = my - b * mx
    ss_res = sum((y - a - b * x) ** 2 for x, y in zip(xs, ys))
    ss_tot = sum((y - my) ** 2 for y in ys) or 1e-30
    return a, b, 1 - ss_res / ss_tot


def _scaling_summary(points: list[dict]) -> dict:
    """Linear fit of time in N (a fixed cost for the field buffers plus a per-Gaussian cost) and the
    log-log slope over the two largest N (1.0 = linear)."""
    ns = [float(p["gaussians"]) for p in points]
    ts = [p["total_s"] for p in points]
    a, b, r2 = _fit(ns, ts)
    top = sorted(points, key=lambda p: p["gaussians"])[-2:]
    slope = math.log(top[1]["total_s"] / top[0]["total_s"]) / math.log(top[1]["gaussians"] / top[0]["gaussians"])
    return {"fixed_s": round(a, 4), "us_per_gaussian": round(b * 1e6, 3), "linear_r2": round(r2, 4),
            "loglog_slope_top": round(slope, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", type=int, default=25600)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--scaling", default="3200,6400,12800,25600,51200")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    report: dict = {"benchmark": "splat", "torch": torch.__version__, "cpu_threads": torch.get_num_threads(),
                    "machine": platform.processor() or platform.machine(), "results": {}}
    for dev in devices:
        entry: dict = {"main": measure(args.gaussians, dev, args.repeats)}
        if dev.type == "cuda":
            entry["gpu"] = torch.cuda.get_device_name(dev)
        if not args.no_scaling:
            pts = [measure(int(n), dev, args.repeats) for n in args.scaling.split(",")]
            entry["scaling"] = [{k: p[k] for k in ("gaussians", "box_pairs", "total_s")} for p in pts]
            entry["scaling_fit"] = _scaling_summary(pts)
        report["results"][dev.type] = entry
        print(json.dumps({dev.type: entry["main"]}), file=sys.stderr, flush=True)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
