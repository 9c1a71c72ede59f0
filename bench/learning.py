"""Learning benchmark: does a model trained on a fresh synthetic world beat the input-free baselines
on held-out scenes? Prints JSON lines: one per pipeline stage, then one per evaluated step count (the
learning curve: the model's metrics and the baselines', wall and CPU time so far, the seeds).

It runs the user path, as the command-line tools a user runs, in a work folder::

    gaussianad-data synth -> build-occ -> shard (train, val) -> gaussianad-train -> gaussianad-eval

The run trains once for the largest step count and saves a checkpoint at every step count asked
for; each is evaluated on the val split (held-out scenes), so the earlier points are checkpoints
of one run part-way through its schedule, and the last is the full budget.

Each curve line also carries the camera ablation of that evaluation (``ablations``: the swapped-
and blank-images headline numbers and what the cameras gave, see ``model/eval/ablation.py``), the
per-class occupancy IoU of the model and of the prior (``per_class_iou``), and, unless
``--no-fit-check``, a **fit check**: the same checkpoint evaluated on its own training scenes
(``fit_check``: the non-ground classes' IoU, every class but ids 11-14, and detection mAP, beside the
prior on the same samples), so that underfitting shows apart from generalisation. With a lifter and
``camera_depth`` labels, ``lifter_depth`` gives the lifter's median depth error and class accuracy
against the cells' nearest LiDAR points, per class (``model/eval/metrics/lifter_depth.py``).

    .venv/bin/python bench/learning.py --seed 1 --train-seed 0 --steps 150,300,600
    .venv/bin/python bench/learning.py --work /tmp/learn --reuse-data --steps 600 model.num_gaussians=4096

Trailing ``group.key=value`` words are passed to ``gaussianad-train`` (model.*, loss.*, train.*).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from datatools.classes import OCC_CLASSES

_BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = _BIN / name
    return str(path) if path.exists() else name


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(stage: str, cmd: list[str], log: Path) -> dict:
    """Run one command (output to ``log``); its wall and CPU seconds."""
    t0, c0 = time.perf_counter(), _cpu_children()
    with log.open("a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        res = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=os.environ.copy())
    if res.returncode != 0:
        tail = log.read_text().splitlines()[-20:]
        raise SystemExit(f"{stage} failed (exit {res.returncode}); see {log}:\n" + "\n".join(tail))
    return {"stage": stage, "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(_cpu_children() - c0, 2)}


def _emit(record: dict) -> None:
    print(json.dumps(record, allow_nan=False), flush=True)


def _num(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else round(float(x), 4)


def _headline(doc: dict) -> dict:
    """The model's headline numbers from a metrics JSON."""
    occ = (doc.get("occupancy") or {}).get("all") or {}
    plan = doc.get("planning") or {}
    fc = doc.get("forecasting") or {}
    return {"occupancy": {"iou": _num(occ.get("iou")), "miou": _num(occ.get("miou"))},
            "planning": _plan(plan), "forecasting": _forecast(fc)}


def _plan(p: dict | None) -> dict | None:
    if not p:
        return None
    return {"l2_prefix_mean_avg": _num(p["l2"]["prefix_mean"]["avg"]), "l2_at_time_avg": _num(p["l2"]["at_time"]["avg"]),
            "collision_prefix_mean_avg": _num(p["collision_rate"]["prefix_mean"]["avg"])}


def _forecast(f: dict | None) -> dict | None:
    if not f:
        return None
    return {"miou_mean": _num(f["miou"]["mean"]), "iou_mean": _num(f["iou"]["mean"])}


def _baselines(doc: dict) -> dict | None:
    b = doc.get("baselines")
    if not b:
        return None
    prior = b["occupancy"]["prior"]["all"] or {}
    return {"occupancy_prior": {"iou": _num(prior.get("iou")), "miou": _num(prior.get("miou"))},
            "forecast_prior": _forecast(b["forecasting"]["prior"]),
            "forecast_copy_paste_oracle": _forecast(b["forecasting"]["copy_paste_oracle"]),
            "plan_command_mean": _plan(b["planning"]["command_mean"]),
            "plan_constant_velocity_uses_ego_state": _plan(b["planning"]["constant_velocity_uses_ego_state"])}


_GROUND_IDS = (11, 12, 13, 14)
"""driveable_surface, other_flat, sidewalk, terrain: left out of the fit check's per-class IoU."""
_NON_GROUND = tuple(OCC_CLASSES[i] for i in range(1, 17) if i not in _GROUND_IDS)


def _per_class(occ: dict | None, names: tuple[str, ...] | None = None) -> dict | None:
    """Class name -> IoU (rounded), over the classes in the truth or the prediction."""
    if not occ:
        return None
    return {k: _num(v) for k, v in occ["per_class"].items() if v is not None and (names is None or k in names)}


def _prior_occupancy(doc: dict) -> dict | None:
    b = doc.get("baselines")
    return b["occupancy"]["prior"]["all"] if b else None


def _ablation_headline(doc: dict) -> dict | None:
    """The swapped- and blank-images headline numbers and what the cameras gave (model minus ablation)."""
    a = doc.get("ablations")
    if not a:
        return None
    out = {"not_using_cameras": a["not_using_cameras"], "donors": a["donors"]["source"]}
    for name in ("swapped_images", "blank_images"):
        run, gain = a[name], a["camera_gain"][name]
        out[name] = None if run is None else {**_headline(run), "detection_map": _num((run.get("detection") or {}).get("mAP"))}
        out[f"camera_gain_{name}"] = None if gain is None else {
            "occupancy_iou": _num(gain["occupancy"]["all"]["iou"]), "occupancy_miou": _num(gain["occupancy"]["all"]["miou"]),
            "forecast_iou_mean": _num(gain["forecasting"]["iou_mean"]), "detection_map": _num(gain["detection_map"]),
            "plan_l2_prefix_mean_avg": _num(gain["plan_l2_prefix_mean_avg"])}
    return out


def _lifter(doc: dict) -> dict | None:
    """The lifter against LiDAR: the median depth error, and per class of the cells' nearest points
    its cells, class accuracy and median depth error (m)."""
    r = doc.get("lifter_depth")
    if not r:
        return None
    return {"median_error_m": _num(r["median_error_m"]),
            "per_class": {k: {"cells": v["cells"], "class_accuracy": _num(v["class_accuracy"]),
                              "median_error_m": _num(v["median_error_m"])} for k, v in r["per_class"].items()}}


def _fit_check(doc: dict) -> dict:
    """The evaluation on the training scenes: non-ground per-class IoU and detection mAP, model and prior."""
    occ = (doc.get("occupancy") or {}).get("all")
    return {"train_samples": doc["num_samples"],
            "model": {"occupancy_iou_non_ground": _per_class(occ, _NON_GROUND),
                      "detection_map": _num((doc.get("detection") or {}).get("mAP"))},
            "prior": {"occupancy_iou_non_ground": _per_class(_prior_occupancy(doc), _NON_GROUND),
                      "detection_map": None}}


def _beats(model: dict, base: dict | None) -> dict | None:
    if base is None:
        return None
    mo, po = model["occupancy"], base["occupancy_prior"]
    mp, pp = model["planning"], base["plan_command_mean"]
    out = {"occupancy_iou": None, "occupancy_miou": None, "plan_l2": None}
    if mo["iou"] is not None and po["iou"] is not None:
        out["occupancy_iou"] = mo["iou"] > po["iou"]
        out["occupancy_miou"] = mo["miou"] > po["miou"]
    if mp and pp and mp["l2_prefix_mean_avg"] is not None and pp["l2_prefix_mean_avg"] is not None:
        out["plan_l2"] = mp["l2_prefix_mean_avg"] < pp["l2_prefix_mean_avg"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1, help="synthetic world seed")
    ap.add_argument("--train-seed", type=int, default=0, help="train.seed (model initialisation, data order)")
    ap.add_argument("--scenes", type=int, default=8, help="synthetic scenes (>= 6)")
    ap.add_argument("--val-scenes", type=int, default=2, help="the last N scenes are held out for evaluation")
    ap.add_argument("--samples", type=int, default=10, help="keyframes per scene")
    ap.add_argument("--steps", default="150,300,600", help="comma-separated step counts to evaluate")
    ap.add_argument("--config", default="tiny", help="model preset")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one, removed)")
    ap.add_argument("--reuse-data", action="store_true", help="keep the dataroot, labels and shards of --work")
    ap.add_argument("--fit-check", action=argparse.BooleanOptionalAction, default=True,
                    help="also evaluate each checkpoint on its own training scenes (non-ground IoU, mAP)")
    ap.add_argument("overrides", nargs="*", help="group.key=value passed to gaussianad-train")
    args = ap.parse_args()
    if args.scenes < 6 or not 1 <= args.val_scenes < args.scenes:
        ap.error("need at least 6 scenes and 1..scenes-1 val scenes")
    steps = sorted({int(s) for s in args.steps.split(",") if s.strip()})
    if not steps or steps[0] < 1:
        ap.error("--steps needs positive step counts")

    temp = args.work is None
    work = Path(tempfile.mkdtemp(prefix="learning-")) if temp else args.work
    work.mkdir(parents=True, exist_ok=True)
    log = work / "commands.log"
    data, labels, shards, run = work / "dataroot", work / "labels", work / "shards", work / "run"
    seeds = {"world": args.seed, "train": args.train_seed}
    common = {"bench": "learning", "config": args.config, "seeds": seeds, "scenes": args.scenes,
              "val_scenes": args.val_scenes, "samples": args.samples, "overrides": args.overrides,
              "threads": int(os.environ.get("OMP_NUM_THREADS", "0") or 0), "cpus": os.cpu_count()}
    try:
        if not (args.reuse_data and (shards / "manifest.json").is_file()):
            for p in (data, labels, shards):
                shutil.rmtree(p, ignore_errors=True)
            dt = _tool("gaussianad-data")
            version = "v1.0-synth"
            stages = [
                ("synth", [dt, "synth", "--out", str(data), "--scenes", str(args.scenes), "--samples",
                           str(args.samples), "--val-scenes", str(args.val_scenes), "--seed", str(args.seed),
                           "--no-truth"]),
                ("build-occ", [dt, "build-occ", "--dataroot", str(data), "--version", version, "--out", str(labels),
                               "--no-progress"]),
                ("shard-train", [dt, "shard", "--dataroot", str(data), "--version", version, "--labels", str(labels),
                                 "--out", str(shards), "--split", "train", "--no-progress"]),
                ("shard-val", [dt, "shard", "--dataroot", str(data), "--version", version, "--labels", str(labels),
                               "--out", str(shards), "--split", "val", "--no-progress"]),
            ]
            for stage, cmd in stages:
                _emit({**common, **_run(stage, cmd, log)})
        shutil.rmtree(run, ignore_errors=True)
        every = math.gcd(*steps)
        train = [_tool("gaussianad-train"), "--manifest", str(shards), "--split", "train", "--config", args.config,
                 "--steps", str(steps[-1]), "--out", str(run), "--no-progress", f"train.seed={args.train_seed}",
                 f"train.checkpoint_every={every}", f"train.keep_checkpoints={steps[-1] // every + 1}",
                 "train.tensorboard=false", *args.overrides]
        timing = _run("train", train, log)
        _emit({**common, **timing})
        records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
        for step in steps:
            ck = run / "checkpoints" / f"step-{step:08d}.pt"
            if not ck.is_file():
                raise SystemExit(f"no checkpoint at step {step} in {run / 'checkpoints'}")
            out = work / "eval" / f"step-{step:08d}.json"
            ev = _run("eval", [_tool("gaussianad-eval"), "--checkpoint", str(ck), "--manifest", str(shards),
                               "--split", "val", "--out", str(out), "--no-progress"], log)
            doc = json.loads(out.read_text())
            model = _headline(doc)
            base = _baselines(doc)
            fit = None
            if args.fit_check:
                fit_out = work / "eval" / f"step-{step:08d}-train.json"
                fit_ev = _run("eval-train", [_tool("gaussianad-eval"), "--checkpoint", str(ck), "--manifest",
                                             str(shards), "--split", "train", "--out", str(fit_out), "--no-progress",
                                             "--no-ablation"], log)
                fit = {**_fit_check(json.loads(fit_out.read_text())), "eval_wall_s": fit_ev["wall_s"]}
            seen = [r for r in records if r.get("step", 0) <= step and "loss" in r]
            _emit({**common, "stage": "curve", "step": step, "val_samples": doc["num_samples"], "model": model,
                   "baselines": base, "beats_baseline": _beats(model, base),
                   "per_class_iou": {"model": _per_class((doc.get("occupancy") or {}).get("all")),
                                     "prior": _per_class(_prior_occupancy(doc))},
                   "detection_map": _num((doc.get("detection") or {}).get("mAP")), "lifter_depth": _lifter(doc),
                   "ablations": _ablation_headline(doc), "fit_check": fit,
                   "train_loss": _num(seen[-1]["loss"]) if seen else None,
                   "train_wall_s_total": timing["wall_s"], "train_cpu_s_total": timing["cpu_s"],
                   "train_loop_s_at_step": _num(seen[-1].get("time_s")) if seen else None,
                   "eval_wall_s": ev["wall_s"], "eval_cpu_s": ev["cpu_s"]})
    finally:
        if temp:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
