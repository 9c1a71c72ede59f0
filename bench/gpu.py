"""The GPU check: every CUDA path of the trainer, measured against the CPU path in one run; JSON lines.

One line per measurement (``"part"`` says which), printed as it finishes and written to ``--out``;
every line measured on CUDA carries ``"gpu"`` (``torch.cuda.get_device_name``):

- ``env``: torch and its CUDA, the GPUs, the spconv build and whether it fits (``cli.wheels``), the
  deformable-convolution kernels in use;
- ``cuda``: only without CUDA: says so (the CUDA parts are skipped, the CPU parts run, exit 0);
- ``splat``: 25,600 Gaussians onto the 200 x 200 x 16 grid (640,000 voxels), forward + backward, on
  the CPU and on CUDA from the same inputs; ``splat_compare``: values and gradients CUDA vs CPU;
- ``dcn``: one deformable 3x3 layer of the paper backbone (stage 3: 256 channels at 1/16 of
  896 x 1600, six cameras) forward + backward, plain PyTorch vs torchvision where it runs, and their
  agreement; ``backbone``: the paper's ResNet-101-DCN forward + backward with each (CUDA, bf16);
- ``paper_train``: one ``paper`` training step (forward, losses, backward, AdamW) at batch 1 and 2
  with bf16 autocast: seconds per step and ``torch.cuda.max_memory_allocated`` (``fits: false`` on
  out-of-memory); ``paper_infer``: inference with and without pruning (and, at the first
  ``--prune-ratios`` value, on the CPU: with CUDA present, or with ``--cpu-paper``);
- ``tiny_train``: ``tiny`` trained ``--tiny-steps`` steps by the real trainer from shards of the
  synthetic world (built once into ``--work``: synth -> build-occ -> shard), the first and last
  losses, steps/s and samples/s; ``loader``: the loader alone on the same stream (samples/s, also
  with the transfer to the device), beside the step rate;
- ``jpeg``: the six real 1600 x 900 nuScenes photos decoded by OpenCV on one CPU thread (the loader's
  decoder) and by ``torchvision.io.decode_jpeg`` on each device where torchvision runs (nvJPEG on CUDA);
- ``spconv_parity``: the model's own sparse layers (the encoder's SubMConv3d stack, the temporal
  SubMConv4d, the neck's SubMConv3d / strided SparseConv3d / max pool) with identical weights and
  inputs on each installed GPU backend (spconv's CUDA build, spconv-triton), forward and backward in
  fp32 and under bf16 autocast: relative differences of outputs, input and weight gradients, where both
  run (``spconv_backends`` says which do, and why not); ``spconv_step``: one ``tiny`` and one ``paper``
  training step (bf16) with each backend;
- ``ddp``: DistributedDataParallel over NCCL (gloo on CPU) with one rank in this process, against
  plain training from the same seed; with two or more GPUs also ``torchrun`` of ``gaussianad-train``
  over all of them.

    .venv/bin/python bench/gpu.py [--parts splat,dcn,paper,tiny,jpeg,spconv,ddp] [--out bench_out/gpu-check.jsonl]
    make gpu-check                      # the same, after checking the installed wheels

Exit status: 0 when every part ran (an out-of-memory step is a result, not a failure), 1 when a part
raised (its line has ``"error"``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Callable, Optional

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from loader import REALDATA  # noqa: E402
from splat import measure as measure_splat  # noqa: E402
from splat import splat_inputs  # noqa: E402
from train import measure_train_step  # noqa: E402

from datatools.grid import DEFAULT_GRID  # noqa: E402
from model.config import build_config, paper_config  # noqa: E402
from model.nn.deform_conv import ModulatedDeformConv2d, resolve_dcn_impl, torchvision_status  # noqa: E402
from model.nn.splat import splat  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("splat", "dcn", "paper", "tiny", "jpeg", "spconv", "ddp")
VERSION = "v1.0-synth"


class _Report:
    """Prints JSON lines (and appends them to a file), tagging CUDA lines with the card's name."""

    def __init__(self, out: Optional[Path]) -> None:
        self.out = out
        self.failed = False
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text("")                      # one run per file

    def emit(self, record: dict, device: Optional[torch.device] = None) -> None:
        if device is not None and device.type == "cuda":
            record = {**record, "gpu": torch.cuda.get_device_name(device)}
        line = json.dumps(record)
        print(line, flush=True)
        if self.out is not None:
            with self.out.open("a") as f:
                f.write(line + "\n")

    def run(self, part: str, fn: Callable[[], None]) -> None:
        """Run one part; an exception becomes an ``error`` line and a non-zero exit, not a crash."""
        try:
            fn()
        except Exception as exc:
            self.failed = True
            self.emit({"part": part, "error": f"{type(exc).__name__}: {exc}"[:1000],
                       "traceback": traceback.format_exc()[-3000:]})
        finally:
            if torch.cuda.is_available():
                torch.cuda.empty_cache()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)


def _peak_mb(device: torch.device) -> Optional[float]:
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1) if device.type == "cuda" else None


def _autocast(device: torch.device, amp: str):
    if device.type != "cuda" or amp == "off":
        return contextlib.nullcontext()
    return torch.autocast("cuda", dtype=torch.bfloat16 if amp == "bf16" else torch.float16)


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """``max |a - b| / max(max |b|, tiny)`` on the CPU in float64."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


# --------------------------------------------------------------------------------------------- env
def _env(rep: _Report, cuda: bool) -> None:
    from cli.wheels import choice_for_torch, installed_spconv, spconv_mismatch
    from model.nn.spconv_compat import describe_backend

    installed = installed_spconv()
    try:
        from spconv.cppconstants import COMPILED_CUDA_ARCHS, CPU_ONLY_BUILD

        spconv_info = {"spconv_cpu_only_build": bool(CPU_ONLY_BUILD), "spconv_cuda_archs": sorted(COMPILED_CUDA_ARCHS)}
    except Exception as exc:
        spconv_info = {"spconv_error": str(exc)[:300]}
    try:
        spconv_info["spconv_setup_choice"] = choice_for_torch().record()
    except Exception as exc:
        spconv_info["spconv_setup_choice"] = {"error": str(exc)[:300]}
    spconv_info["sparse_conv"] = describe_backend()
    rec = {"part": "env", "torch": torch.__version__, "torch_cuda": torch.version.cuda, "cuda_available": cuda,
           "gpu_count": torch.cuda.device_count() if cuda else 0,
           "gpus": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
           "cpu_count": os.cpu_count(), "cpu_threads": torch.get_num_threads(),
           "machine": platform.processor() or platform.machine(), "python": platform.python_version(),
           "spconv_dists": installed,
           "wheels_problem": spconv_mismatch(torch.__version__, torch.version.cuda, installed,
                                             torch_hip=getattr(torch.version, "hip", None),
                                             capability=torch.cuda.get_device_capability(0) if cuda else None),
           **spconv_info, "dcn_auto": resolve_dcn_impl("auto"), "torchvision": torchvision_status()}
    rep.emit(rec, torch.device("cuda") if cuda else None)
    if not cuda:
        why = ("torch is a CPU build" if torch.version.cuda is None
               else f"torch is built for CUDA {torch.version.cuda} but sees no GPU")
        rep.emit({"part": "cuda", "available": False,
                  "message": f"no CUDA device ({why}): the CUDA parts are skipped, the CPU parts run"})


# ------------------------------------------------------------------------------------------- splat
def _splat(rep: _Report, devices: list[torch.device], n: int, repeats: int) -> None:
    for dev in devices:
        rep.emit({"part": "splat", "device": dev.type, **measure_splat(n, dev, repeats)}, dev)
    if len(devices) < 2:
        return
    cfg = paper_config().model.splat
    results = []
    for dev in devices:
        xs = splat_inputs(n, dev)
        out = splat(*xs, grid=DEFAULT_GRID, cutoff_sigma=cfg.cutoff_sigma, max_radius=cfg.max_radius,
                    chunk_pairs=cfg.chunk_pairs)
        upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(dev)
        out.backward(upstream)
        results.append((out.detach().cpu(), [x.grad.cpu() for x in xs]))
        del out
    (ref, ref_g), (got, got_g) = results
    names = ("means", "scales", "rotations", "opacities", "semantics")
    errs = {"field": _rel_err(got, ref), **{f"grad_{k}": _rel_err(g, r) for k, g, r in zip(names, got_g, ref_g)}}
    tol = 1e-3  # float32 sums in a different order over up to ~1e7 pairs
    rep.emit({"part": "splat_compare", "gaussians": n, "voxels": DEFAULT_GRID.num_voxels, "rel_err": errs,
              "tolerance": tol, "equal": all(e <= tol for e in errs.values())}, devices[-1])


# --------------------------------------------------------------------------------------------- dcn
def _time_fwd_bwd(fn: Callable[[], torch.Tensor], device: torch.device, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` forward and backward seconds of ``fn()`` (one warm-up run)."""
    fwd = bwd = math.inf
    for _ in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        y = fn()
        _sync(device)
        t1 = time.perf_counter()
        y.float().square().mean().backward()
        _sync(device)
        t2 = time.perf_counter()
        fwd, bwd = min(fwd, t1 - t0), min(bwd, t2 - t1)
        del y
    return fwd, bwd


def _dcn_layer(rep: _Report, dev: torch.device, shape: tuple[int, int, int, int], repeats: int) -> None:
    impls = ["torch"] + (["torchvision"] if resolve_dcn_impl("auto") == "torchvision" else [])
    b, c, h, w = shape
    x = torch.randn(b, c, h, w, generator=torch.Generator().manual_seed(0)).to(dev).requires_grad_()
    outputs = {}
    for impl in impls:
        torch.manual_seed(0)
        layer = ModulatedDeformConv2d(c, c, 3, 1, 1, impl=impl)
        with torch.no_grad():                      # offsets of a few pixels, as a trained layer has
            layer.conv_offset.weight.normal_(0, 0.01)
            layer.conv_offset.bias.normal_(0, 1.0)
        layer = layer.to(dev)
        _peak_reset(dev)
        fwd, bwd = _time_fwd_bwd(lambda layer=layer: layer(x), dev, repeats)
        rep.emit({"part": "dcn", "device": dev.type, "impl": impl, "shape": list(shape), "forward_s": round(fwd, 4),
                  "backward_s": round(bwd, 4), "total_s": round(fwd + bwd, 4), "peak_mem_mb": _peak_mb(dev)}, dev)
        x.grad = None
        layer.zero_grad(set_to_none=True)
        y = layer(x)
        y.float().square().mean().backward()
        outputs[impl] = (y.detach().cpu(), x.grad.detach().cpu(), layer.conv_offset.weight.grad.detach().cpu())
        x.grad = None
    if len(outputs) == 2:
        (ry, rx, ro), (ty, tx, to) = outputs["torch"], outputs["torchvision"]
        errs = {"output": _rel_err(ty, ry), "grad_input": _rel_err(tx, rx), "grad_offset_weight": _rel_err(to, ro)}
        rep.emit({"part": "dcn_compare", "device": dev.type, "rel_err": errs, "tolerance": 1e-3,
                  "equal": all(e <= 1e-3 for e in errs.values())}, dev)


def _backbone(rep: _Report, dev: torch.device, amp: str, repeats: int) -> None:
    """The paper's ResNet-101-DCN on six 896 x 1600 images, forward + backward, per DCN impl."""
    from model.nn.resnet import ResNet

    m = paper_config().model
    impls = ["torch"] + (["torchvision"] if resolve_dcn_impl("auto") == "torchvision" else [])
    x = torch.randn(6, 3, *m.image_size, generator=torch.Generator().manual_seed(0)).to(dev)
    for impl in impls:
        torch.manual_seed(0)
        cfg = dataclasses.replace(m.backbone, dcn_impl=impl)
        net = ResNet(cfg).to(dev).train()
        _peak_reset(dev)

        def step(net=net) -> torch.Tensor:
            with _autocast(dev, amp):
                return sum(o.float().mean() for o in net(x))

        try:
            fwd, bwd = _time_fwd_bwd(step, dev, repeats)
        except torch.cuda.OutOfMemoryError as exc:
            rep.emit({"part": "backbone", "device": dev.type, "impl": impl, "fits": False, "error": str(exc)[:300]}, dev)
            continue
        finally:
            net.zero_grad(set_to_none=True)
        rep.emit({"part": "backbone", "device": dev.type, "impl": impl, "amp": amp if dev.type == "cuda" else "off",
                  "images": [6, *m.image_size],
                  "fits": True, "forward_s": round(fwd, 4), "backward_s": round(bwd, 4),
                  "step_s": round(fwd + bwd, 4), "peak_mem_mb": _peak_mb(dev)}, dev)
        del net


# ------------------------------------------------------------------------------------------- paper
def _paper_train(rep: _Report, dev: torch.device, batches: list[int], steps: int) -> None:
    for bs in batches:
        try:
            res = measure_train_step("paper", dev, amp="bf16", batch_size=bs, steps=steps, warmup=1)
        except torch.cuda.OutOfMemoryError as exc:
            rep.emit({"part": "paper_train", "device": dev.type, "batch_size": bs, "amp": "bf16", "fits": False,
                      "error": str(exc)[:300], "total_mem_mb": round(torch.cuda.get_device_properties(dev).total_memory / 2**20)}, dev)
            continue
        rep.emit({"part": "paper_train", "device": dev.type, "fits": True, **res}, dev)


def _paper_infer(rep: _Report, dev: torch.device, prune_ratios: list[float], amp: str, repeats: int) -> None:
    from model.data.synthetic import make_synthetic_batch
    from model.nn.gaussianad import build_model

    for ratio in prune_ratios:
        cfg = build_config("paper", {"model.prune_ratio": str(ratio)})
        torch.manual_seed(0)
        model = build_model(cfg).to(dev).eval()
        batch = make_synthetic_batch(cfg, 1).to(dev)
        _peak_reset(dev)
        best = math.inf
        for _ in range(repeats + (1 if dev.type == "cuda" else 0)):
            _sync(dev)
            t = time.perf_counter()
            with torch.no_grad(), _autocast(dev, amp):
                out = model(batch)
            _sync(dev)
            best = min(best, time.perf_counter() - t)
            del out
        rep.emit({"part": "paper_infer", "device": dev.type, "prune_ratio": ratio, "amp": amp if dev.type == "cuda" else "off",
                  "gaussians": cfg.model.num_gaussians, "seconds": round(best, 4), "peak_mem_mb": _peak_mb(dev)}, dev)
        del model, batch


# -------------------------------------------------------------------------------------------- tiny
def _synthetic_shards(work: Path) -> Path:
    """Shards of a small synthetic world (2 scenes x 6 keyframes: synth -> build-occ -> shard), built once."""
    from datatools.synth import SynthConfig, generate
    from labels.build import build_occ
    from labels.config import OccConfig
    from shards.build import ShardConfig, write_shards

    shards = work / "shards"
    if (shards / "manifest.json").is_file():
        return shards / "manifest.json"
    root, store = work / "dataroot", work / "labels"
    if not (root / VERSION).is_dir():
        generate(SynthConfig(scenes=2, samples=6, seed=0, sweeps_per_keyframe=2), root, progress=False)
    summary = build_occ(OccConfig(), root, VERSION, store, progress=False)
    if not summary.ok:
        raise RuntimeError(f"label build failed:\n{summary}")
    for split in ("train", "val"):
        write_shards(ShardConfig(root, VERSION, store, shards, split=split, fsync=False, progress=False))
    return shards / "manifest.json"


def _tiny(rep: _Report, dev: torch.device, manifest: Path, split: str, steps: int, overrides: list[str],
          work: Path, loader_batches: int) -> None:
    import shutil

    from model.config import build_config as build_model_config
    from model.data.loader import build_loader, resolve_data_source
    from model.train.loop import TrainRun, stream_config, train
    from model.train.train_config import build_train_config

    data = resolve_data_source(manifest=str(manifest), split=split)
    model_cfg = build_model_config("tiny", dict(o.split("=", 1) for o in overrides))
    workers = max(1, min(4, (os.cpu_count() or 2) - 1))
    tcfg = build_train_config({"steps": steps, "device": dev.type, "log_every": 1, "checkpoint_every": steps,
                               "image_every": 0, "tensorboard": False, "num_workers": workers,
                               "warmup_steps": min(10, steps // 5), "amp": "bf16"})
    out = work / f"tiny-run-{dev.type}"
    shutil.rmtree(out, ignore_errors=True)
    run = TrainRun(out=out, model=model_cfg, train=tcfg, data=data, progress=False)
    _peak_reset(dev)
    summary = train(run)
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records]
    k = max(1, min(5, len(losses) // 4))
    first, last = sum(losses[:k]) / k, sum(losses[-k:]) / k
    steady = [r["samples_per_s"] for r in records[len(records) // 2:] if r.get("samples_per_s")]
    rep.emit({"part": "tiny_train", "device": dev.type, "steps": summary.steps, "batch_size": tcfg.batch_size,
              "amp": tcfg.amp if dev.type == "cuda" else "off", "num_workers": workers,
              "loss_first": round(first, 4), "loss_last": round(last, 4), "loss_falling": last < first,
              "seconds": round(summary.seconds, 2), "steps_per_s": round(summary.steps / summary.seconds, 3),
              "samples_per_s_run": round(summary.samples_per_s, 3),
              "samples_per_s_steady": round(sorted(steady)[len(steady) // 2], 3) if steady else None,
              "peak_mem_mb": _peak_mb(dev), "nonfinite_skips": summary.nonfinite_skips}, dev)
    # The loader alone on the same stream: does it keep up with the step rate?
    cfg = stream_config(run, 0, 1, 0, 0, cuda=dev.type == "cuda")
    rates = {}
    for to_device in (False, True):
        it = build_loader(cfg)
        for _ in range(2 * workers):
            next(it)
        t = time.perf_counter()
        n = 0
        for _ in range(loader_batches):
            packed = next(it)
            n += tcfg.batch_size
            if to_device:
                packed.to(dev, non_blocking=True)
        _sync(dev)
        rates[to_device] = n / (time.perf_counter() - t)
        with contextlib.suppress(Exception):
            it.close()
    rep.emit({"part": "loader", "device": dev.type, "num_workers": workers, "batch_size": tcfg.batch_size,
              "image_size": list(model_cfg.model.image_size), "samples_per_s": round(rates[False], 2),
              "samples_per_s_with_to_device": round(rates[True], 2),
              "train_samples_per_s_run": round(summary.samples_per_s, 3)}, dev)


# -------------------------------------------------------------------------------------------- jpeg
def _jpeg(rep: _Report, devices: list[torch.device], seconds: float) -> None:
    """Decoding the six real 1600 x 900 nuScenes photos: OpenCV on one CPU thread (the loader's decoder)
    against ``torchvision.io.decode_jpeg`` batched on the device, where torchvision runs; the number
    that decides whether decoding should move to the GPU."""
    import cv2
    import numpy as np

    photos = sorted((REALDATA / "nuscenes-keyframe" / "samples").glob("CAM_*/*.jpg"))
    if not photos:
        rep.emit({"part": "jpeg", "skipped": f"no real photos under {REALDATA.name}/nuscenes-keyframe"})
        return
    data = [p.read_bytes() for p in photos]

    def rate(decode_all: Callable[[], None], device: torch.device) -> float:
        decode_all()                                # warm-up
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            decode_all()
            n += len(data)
        _sync(device)
        return n / (time.perf_counter() - t)

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cpu_rate = rate(lambda: [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in data],
                        torch.device("cpu"))
    finally:
        cv2.setNumThreads(threads)
    rep.emit({"part": "jpeg", "device": "cpu", "decoder": "opencv", "threads": 1, "images": len(data),
              "image_size": [900, 1600], "images_per_s": round(cpu_rate, 1)})
    try:
        from torchvision.io import decode_jpeg
    except Exception as exc:
        rep.emit({"part": "jpeg", "decoder": "torchvision", "skipped": torchvision_status(), "error_import": str(exc)[:200]})
        return
    tensors = [torch.frombuffer(bytearray(b), dtype=torch.uint8) for b in data]
    for dev in devices:
        r = rate(lambda dev=dev: decode_jpeg(tensors, device=dev), dev)
        rep.emit({"part": "jpeg", "device": dev.type, "decoder": "torchvision.io.decode_jpeg", "images": len(data),
                  "batched": True, "images_per_s": round(r, 1)}, dev)


# ------------------------------------------------------------------------------------------ spconv
SPCONV_TOLERANCE = {"fp32": 1e-4, "bf16": 3e-2}
"""Largest relative difference (of the largest magnitude) accepted between two backends: fp32 sums in
another order; bf16 rounds each product's inputs to 8 bits of mantissa."""


def _device_backends(dev: torch.device) -> tuple[list[str], dict[str, str]]:
    """The installed sparse-convolution backends that run on ``dev``, and why each other one does not."""
    from model.nn.spconv_compat import SpconvBuildError, installed_backends, load_backend

    ok, why = [], {}
    for name in installed_backends():
        try:
            load_backend(name)
        except SpconvBuildError as exc:
            why[name] = str(exc)[:300]
            continue
        if name == "spconv" and dev.type == "cuda":
            from spconv.cppconstants import CPU_ONLY_BUILD

            if CPU_ONLY_BUILD:
                why[name] = "spconv is its CPU-only build"
                continue
        if name == "triton" and dev.type != "cuda":
            why[name] = "spconv-triton's kernels run on GPU tensors only"
            continue
        ok.append(name)
    return ok, why


def _sparse_layers(cfg, seed: int) -> dict[str, tuple[torch.nn.Module, Callable[[torch.device], tuple]]]:
    """The model's sparse modules built with the active backend, each with a maker of its inputs
    (features and Gaussian means spread over the grid; two history frames for the temporal fusion)."""
    from model.nn.encoder import SparseSelfEncoding
    from model.nn.gaussians import GaussianSet
    from model.nn.neck import SparseNeck
    from model.nn.temporal import TemporalFrame, TemporalFusion

    m = cfg.model
    d, n = m.embed_dim, min(m.num_gaussians, 25600)
    lo, hi = torch.tensor(m.grid.range_min), torch.tensor(m.grid.range_max)

    def means(g: torch.Generator) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(1, n, 3, generator=g)

    def feats(g: torch.Generator, k: int = d) -> torch.Tensor:
        return torch.randn(1, n, k, generator=g)

    def enc_inputs(dev: torch.device) -> tuple:
        g = torch.Generator().manual_seed(seed)
        return (feats(g).to(dev).requires_grad_(), means(g).to(dev))

    def temporal_inputs(dev: torch.device) -> tuple:
        g = torch.Generator().manual_seed(seed)
        f, x = feats(g).to(dev).requires_grad_(), means(g).to(dev)
        hist = tuple(TemporalFrame(means(g).to(dev), feats(g).to(dev), torch.ones(1, dtype=torch.bool, device=dev))
                     for _ in range(m.temporal.history_frames))
        return (f, x, hist)

    def neck_inputs(dev: torch.device) -> tuple:
        g = torch.Generator().manual_seed(seed)
        rot = torch.nn.functional.normalize(torch.randn(1, n, 4, generator=g), dim=-1)
        gs = GaussianSet(means(g), 0.5 + torch.rand(1, n, 3, generator=g), rot, torch.rand(1, n, generator=g),
                         torch.randn(1, n, 16, generator=g), feats(g))
        gs = GaussianSet(*(t.to(dev) for t in (gs.means, gs.scales, gs.rotations, gs.opacities, gs.semantics)),
                         gs.features.to(dev).requires_grad_())
        return (gs,)

    torch.manual_seed(seed)
    e = m.encoder
    return {"encoder_self": (SparseSelfEncoding(d, m.grid, e.self_voxel_size, e.self_conv_layers), enc_inputs),
            "temporal": (TemporalFusion(d, m.grid, m.temporal.voxel_size, m.temporal.history_frames), temporal_inputs),
            "neck": (SparseNeck(d, m.grid, m.heads.neck_voxel_size), neck_inputs)}


def _run_sparse(layer: torch.nn.Module, inputs: tuple, dev: torch.device, dtype: str) -> dict[str, torch.Tensor]:
    """Forward and backward of one layer; its output, the gradient of its features input and of each weight."""
    layer.zero_grad(set_to_none=True)
    with _autocast(dev, "bf16" if dtype == "bf16" else "off"):
        out = layer(*inputs)
    y = out.features if hasattr(out, "features") else out
    upstream = torch.randn(y.shape, generator=torch.Generator().manual_seed(7)).to(dev)
    (y.float() * upstream).sum().backward()
    x = inputs[0].features if hasattr(inputs[0], "features") else inputs[0]
    res = {"output": y.detach().float().cpu(), "grad_input": x.grad.detach().cpu()}
    x.grad = None
    res.update({f"grad_{k}": p.grad.detach().cpu() for k, p in layer.named_parameters() if p.grad is not None})
    return res


def _spconv_parity(rep: _Report, dev: torch.device, backends: list[str], preset: str, overrides: list[str],
                   dtypes: tuple[str, ...]) -> None:
    """The model's sparse layers on ``backends[0]`` against ``backends[1]`` (same weights, same inputs)."""
    from model.nn.spconv_compat import using_backend

    cfg = build_config(preset, dict(o.split("=", 1) for o in overrides))
    results: dict[str, dict[str, dict[str, dict[str, torch.Tensor]]]] = {}
    weights: dict[str, dict] = {}
    for b in backends:
        with using_backend(b):
            for name, (layer, make) in _sparse_layers(cfg, 0).items():
                if name in weights:
                    layer.load_state_dict(weights[name], strict=True)   # the first backend's weights
                else:
                    weights[name] = {k: v.clone() for k, v in layer.state_dict().items()}
                layer = layer.to(dev).train()
                for dtype in dtypes:
                    results.setdefault(name, {}).setdefault(dtype, {})[b] = _run_sparse(layer, make(dev), dev, dtype)
    ref, other = backends[0], backends[1]
    for name, by_dtype in results.items():
        for dtype, by_backend in by_dtype.items():
            a, b = by_backend[ref], by_backend[other]
            errs = {k: _rel_err(b[k], a[k]) for k in a}
            tol = SPCONV_TOLERANCE[dtype]
            rep.emit({"part": "spconv_parity", "device": dev.type, "preset": preset, "layer": name, "dtype": dtype,
                      "reference": ref, "other": other, "output_shape": list(a["output"].shape), "rel_err": errs,
                      "tolerance": tol, "equal": all(e <= tol for e in errs.values())}, dev)


def _spconv_step(rep: _Report, dev: torch.device, backends: list[str], presets: list[str], steps: int,
                 overrides: list[str]) -> None:
    """Seconds per training step of each preset with each backend (bf16 on CUDA)."""
    from model.nn.spconv_compat import using_backend

    for preset in presets:
        for b in backends:
            with using_backend(b):
                try:
                    res = measure_train_step(preset, dev, amp="bf16", batch_size=1, steps=steps, warmup=1,
                                             overrides=overrides if preset == "tiny" else ())
                except torch.cuda.OutOfMemoryError as exc:
                    rep.emit({"part": "spconv_step", "device": dev.type, "preset": preset, "backend": b,
                              "fits": False, "error": str(exc)[:300]}, dev)
                    continue
            rep.emit({"part": "spconv_step", "device": dev.type, "preset": preset, "backend": b, "fits": True,
                      **res}, dev)


def _spconv(rep: _Report, dev: torch.device, steps: int, overrides: list[str], cpu_check: bool) -> None:
    """Which backends run on ``dev``; their parity where two do and their step times. On the CPU
    (``cpu_check``) spconv runs against itself at the tiny preset: a check of this harness."""
    ok, why = _device_backends(dev)
    rep.emit({"part": "spconv_backends", "device": dev.type, "runs": ok, "does_not_run": why}, dev)
    pair = ok[:2] if len(ok) >= 2 else (ok * 2 if cpu_check and ok else [])
    dtypes = ("fp32", "bf16") if dev.type == "cuda" else ("fp32",)
    if pair:
        _spconv_parity(rep, dev, pair, "tiny" if cpu_check else "paper", overrides if cpu_check else [], dtypes)
    else:
        rep.emit({"part": "spconv_parity", "device": dev.type,
                  "skipped": f"needs two backends that run here; runs: {ok}, does not run: {why}"}, dev)
    _spconv_step(rep, dev, ok, ["tiny"] if cpu_check else ["tiny", "paper"], steps, overrides)


# --------------------------------------------------------------------------------------------- ddp
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_one_rank(rep: _Report, dev: torch.device, steps: int, overrides: list[str]) -> None:
    """DDP (NCCL on CUDA, gloo on CPU) with world size 1 in this process, against plain training."""
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from model.data.synthetic import make_synthetic_batch
    from model.nn.gaussianad import build_model, compute_losses
    from model.train.distributed import touch_all_parameters
    from model.train.loop import build_optimizer
    from model.train.train_config import build_train_config

    cfg = build_config("tiny", dict(o.split("=", 1) for o in overrides))
    backend = "nccl" if dev.type == "cuda" else "gloo"
    batch = make_synthetic_batch(cfg, 1).to(dev)

    def run(wrap: bool) -> tuple[list[torch.Tensor], float]:
        torch.manual_seed(0)
        model = build_model(cfg).to(dev).train()
        net = DistributedDataParallel(model, device_ids=[dev.index or 0] if dev.type == "cuda" else None) if wrap else model
        opt = build_optimizer(model, build_train_config({}))
        t = 0.0
        for i in range(steps + 1):
            _sync(dev)
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss = touch_all_parameters(net, compute_losses(net(batch), batch, cfg).total)
            loss.backward()
            opt.step()
            _sync(dev)
            if i:                                   # the first step warms up
                t += time.perf_counter() - t0
        return [p.detach().cpu() for p in model.parameters()], t / steps

    plain, t_plain = run(False)
    dist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{_free_port()}", rank=0, world_size=1)
    try:
        wrapped, t_ddp = run(True)
    finally:
        dist.destroy_process_group()
    err = max(float((a - b).abs().max()) for a, b in zip(wrapped, plain))
    rep.emit({"part": "ddp", "device": dev.type, "backend": backend, "world_size": 1, "steps": steps,
              "seconds_per_step_ddp": round(t_ddp, 4), "seconds_per_step_plain": round(t_plain, 4),
              "max_param_diff_vs_plain": err}, dev)


def _ddp_torchrun(rep: _Report, manifest: Path, split: str, gpus: int, steps: int, overrides: list[str],
                  work: Path) -> None:
    """``torchrun`` of the real trainer over every GPU: same steps on every rank, identical parameters."""
    out = work / "ddp-run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(gpus),
           "-m", "cli.train", "--manifest", str(manifest), "--split", split, "--config", "tiny", "--steps", str(steps),
           "--out", str(out), "--no-progress", *overrides, "train.device=cuda", "train.log_every=1",
           f"train.checkpoint_every={steps}", "train.image_every=0", "train.tensorboard=false"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"torchrun failed ({proc.returncode}): {proc.stderr[-2000:]}")
    reports = [json.loads(p.read_text()) for p in sorted((out / "ranks").glob("rank-*.json"))]
    rep.emit({"part": "ddp_torchrun", "backend": "nccl", "world_size": gpus, "steps": [r["steps"] for r in reports],
              "identical_parameters": len({r["param_sha256"] for r in reports}) == 1, "wall_s": round(seconds, 1)},
             torch.device("cuda"))


# -------------------------------------------------------------------------------------------- main
def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    ap.add_argument("--gaussians", type=int, default=25600, help="splatting: Gaussians onto the 200x200x16 grid")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (best of) after one warm-up")
    ap.add_argument("--dcn-shape", default="", help="B,C,H,W of the DCN layer (default: 6,256,56,100 on CUDA, "
                    "1,64,28,50 on CPU)")
    ap.add_argument("--backbone-cpu", action="store_true", help="also time the paper backbone on the CPU")
    ap.add_argument("--paper-batches", default="1,2")
    ap.add_argument("--paper-steps", type=int, default=3)
    ap.add_argument("--prune-ratios", default="0,0.5", help="paper inference: model.prune_ratio values")
    ap.add_argument("--cpu-paper", action="store_true", help="paper inference on the CPU too (default only with CUDA)")
    ap.add_argument("--tiny-steps", type=int, default=50)
    ap.add_argument("--loader-batches", type=int, default=40)
    ap.add_argument("--ddp-steps", type=int, default=5)
    ap.add_argument("--spconv-steps", type=int, default=3, help="spconv: timed training steps per preset and backend")
    ap.add_argument("--spconv-cpu", action="store_true", help="spconv: also on the CPU with the backends that run "
                    "there (spconv against itself at the tiny preset with --override: checks the harness)")
    ap.add_argument("--shards", type=Path, default=None, help="a shard manifest to train tiny on (default: build "
                    "shards of the synthetic world into --work)")
    ap.add_argument("--split", default="train", help="the split of --shards to train on")
    ap.add_argument("--work", type=Path, default=Path("/tmp/gaussianad-gpu-check"))
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="model.* / loss.* override for the tiny and ddp parts (repeatable)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON lines to this file (replaced)")
    args = ap.parse_args(argv)
    parts = [p for p in args.parts.split(",") if p]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        ap.error(f"unknown parts {unknown}; valid: {', '.join(PARTS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    rep = _Report(args.out)
    cuda = torch.cuda.is_available()
    cpu, gpu = torch.device("cpu"), torch.device("cuda", 0)
    devices = [cpu] + ([gpu] if cuda else [])
    rep.run("env", lambda: _env(rep, cuda))
    args.work.mkdir(parents=True, exist_ok=True)
    manifest: list[Path] = []

    def shards() -> Path:
        if not manifest:
            manifest.append(args.shards or _synthetic_shards(args.work))
        return manifest[0]

    if "splat" in parts:
        rep.run("splat", lambda: _splat(rep, devices, args.gaussians, args.repeats))
    if "dcn" in parts:
        for dev in devices:
            shape = tuple(int(v) for v in args.dcn_shape.split(",")) if args.dcn_shape else (
                (6, 256, 56, 100) if dev.type == "cuda" else (1, 64, 28, 50))
            rep.run("dcn", lambda dev=dev, shape=shape: _dcn_layer(rep, dev, shape, args.repeats))
            if dev.type == "cuda" or args.backbone_cpu:
                rep.run("backbone", lambda dev=dev: _backbone(rep, dev, "bf16", args.repeats))
    if "paper" in parts:
        ratios = [float(r) for r in args.prune_ratios.split(",")]
        if cuda:
            rep.run("paper_train", lambda: _paper_train(rep, gpu, [int(b) for b in args.paper_batches.split(",")],
                                                        args.paper_steps))
            rep.run("paper_infer", lambda: _paper_infer(rep, gpu, ratios, "bf16", args.repeats))
        if cuda or args.cpu_paper:
            rep.run("paper_infer", lambda: _paper_infer(rep, cpu, ratios[:1], "off", 1))  # minutes on a CPU: one
    if "tiny" in parts:
        for dev in devices:
            steps = args.tiny_steps
            rep.run("tiny_train", lambda dev=dev, steps=steps: _tiny(rep, dev, shards(), args.split, steps,
                                                                     args.override, args.work, args.loader_batches))
    if "jpeg" in parts:
        rep.run("jpeg", lambda: _jpeg(rep, devices, 2.0))
    if "spconv" in parts:
        if cuda:
            rep.run("spconv", lambda: _spconv(rep, gpu, args.spconv_steps, [], False))
        if args.spconv_cpu:
            rep.run("spconv", lambda: _spconv(rep, cpu, args.spconv_steps, args.override, True))
    if "ddp" in parts:
        for dev in devices:
            rep.run("ddp", lambda dev=dev: _ddp_one_rank(rep, dev, args.ddp_steps, args.override))
        if cuda and torch.cuda.device_count() > 1:
            rep.run("ddp_torchrun", lambda: _ddp_torchrun(rep, shards(), args.split, torch.cuda.device_count(), 10,
                                                          args.override, args.work))
    return 1 if rep.failed else 0


if __name__ == "__main__":
    sys.exit(main())
