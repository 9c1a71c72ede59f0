"""Benchmark of ``build-occ`` on nuScenes-sized synthetic scenes; prints one JSON object per line,
one per mode and worker count.

The data is the synthetic generator's bench preset (``NUSCENES_SIZED``: 40 keyframes, 9 sweeps
between them, about 35k points a sweep), with ``--scenes`` scenes (default 2, so that 2 workers have
a scene each; cameras off: occupancy does not read them). It is generated once into ``--data``.

Each measurement runs in a fresh process into a fresh label store:

- ``default`` mode, every keyframe of every scene, for each ``--workers`` count;
- ``faithful`` mode (SurroundOcc's Poisson of the whole merged cloud per keyframe), the first
  ``--faithful-keyframes`` keyframes of each scene (every sweep is still aggregated), since one
  faithful keyframe costs minutes.

Fields: ``mode``, ``workers``, ``seconds_per_keyframe`` (worker-seconds per keyframe: each scene's
aggregation spread over all its keyframes plus its per-keyframe work; for the faithful mode this
extrapolates the built keyframes to the whole scene), ``wall_seconds``, ``keyframes``,
``keyframes_per_second`` (throughput of the run), ``peak_rss_mib`` (largest peak resident memory
of a worker process; with one worker the run's own process), per-stage seconds, and the machine.
``cpu_seconds_per_keyframe`` is the CPU time of the run (all its child processes) per built keyframe
(for the faithful mode it includes the whole scenes' aggregation; Ray's workers are not children of
the run, so there it counts only the driver), ``task_cpu_seconds_per_keyframe`` the CPU seconds the
scene tasks recorded inside themselves, for every executor, and ``load_average_before`` the
machine's 1-minute load when the measurement started: on a shared machine, read both.
The other label groups (masks, flow, future, trajectories, agents, map, camera depth) are built
too unless ``--no-extras``. After each measurement's row come its **group rows** (``"row": "group"``),
one per label group, with its seconds per keyframe, wall and CPU: ``occupancy`` (with its stages
``aggregate``, ``surface``, ``label``; the scene's aggregation spread over all its keyframes),
each extra group (``mask_lidar``, ``mask_camera``, ``flow``, ``future``, ``trajectory``,
``agents``, ``map``, ``camera_depth``), ``extras_scene`` (the extra groups' once-per-scene work:
the aggregated LiDAR rays, the annotations) and ``write``, so that a slowdown shows where it happens.

The synthetic scenes have no cameras (the occupancy does not read them), so the camera groups are
measured on the real fixtures (``shared/realdata``, when present), each built the same way in its own
process with one worker, default mode: ``real_keyframe`` (one keyframe, six 1600x900 cameras, one
scan) and ``real_sequence`` (11 keyframes with their sweeps and lidarseg, no cameras); ``--no-real``
leaves them out.

``--executors process,ray`` repeats the synthetic default-mode measurements on Ray (a local Ray
instance with ``--workers`` CPUs, started inside the measurement, as ``build-occ --executor ray``
does). Every row has ``overhead_per_task_s``: the run's wall seconds times its workers, less the
seconds its scene tasks spent inside themselves, per task: start-up, scheduling, idle workers and
the hand-back of results (with one worker, the devkit's loading and the manifest).

Run: ``.venv/bin/python bench/build_occ.py [--workers 1,2] [--faithful-keyframes 1] [--data DIR]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

REALDATA = REPO.parent / "shared" / "realdata"
REAL_FIXTURES = {"real_keyframe": "nuscenes-keyframe", "real_sequence": "nuscenes-sequence"}


def _ensure_data(data: Path, scenes: int) -> Path:
    from datatools.synth import NUSCENES_SIZED, generate

    config = dataclasses.replace(NUSCENES_SIZED, scenes=scenes, cameras=False, val_scenes=None)
    stamp = data / "bench_config.json"
    want = json.dumps({"scenes": scenes, "samples": config.samples, "sweeps": config.sweeps_per_keyframe,
                       "azimuth_steps": config.lidar.azimuth_steps, "seed": config.seed})
    if stamp.is_file() and stamp.read_text() == want:
        return data
    t = time.perf_counter()
    print(f"generating {scenes} nuScenes-sized synthetic scene(s) into {data} ...", file=sys.stderr, flush=True)
    generate(config, data, progress=False, overwrite=True)
    stamp.write_text(want)
    print(f"  done in {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
    return data


def _child(args: argparse.Namespace) -> None:
    """One measurement, in its own process: build, then print the raw summary as JSON."""
    import resource

    from labels.build import BuildOptions, build_occ
    from labels.config import OccConfig

    def cpu() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    t, c = time.perf_counter(), cpu()
    load = os.getloadavg()[0]
    options = BuildOptions(workers=args.workers, keyframe_limit=args.keyframe_limit, extras=args.extras,
                           executor=args.executor)
    summary = build_occ(OccConfig(mode=args.mode), args.data, args.version, args.out, options, progress=False)
    wall, cpu_s = time.perf_counter() - t, cpu() - c

    scenes = []
    for r in summary.scenes:
        scenes.append({"keyframes_built": r.num_keyframes, "timing": r.timing.to_dict(), "peak_rss_mib": r.peak_rss_mib,
                       "status": r.status, "problems": len(r.problems)})
    print(json.dumps({"wall": wall, "cpu": cpu_s, "load_before": load, "scenes": scenes,
                      "self_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))


def _measure(mode: str, workers: int, data: Path, work: Path, keyframe_limit: int | None, extras: bool,
             keyframes_per_scene: int | None, source: str = "synthetic", version: str = "v1.0-synth",
             executor: str = "process") -> list[dict]:
    """One build in a fresh process: its summary row, then one row per label group.

    ``keyframes_per_scene``: keyframes of each scene (to spread the aggregation over all of them when
    ``keyframe_limit`` builds fewer); None: every keyframe is built."""
    out = work / f"{source}-{mode}-{executor}-w{workers}"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, __file__, "--child", "--mode", mode, "--workers", str(workers), "--data", str(data),
           "--out", str(out), "--version", version, "--executor", executor] + (["--keyframe-limit", str(keyframe_limit)] if keyframe_limit else []) + \
        ([] if extras else ["--no-extras"])
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"{source} {mode} x{workers} failed:\n{run.stderr[-3000:]}")
    raw = json.loads(run.stdout.strip().splitlines()[-1])
    built = sum(s["keyframes_built"] for s in raw["scenes"])
    worker_seconds = 0.0
    stages: dict[str, float] = {}
    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}
    for s in raw["scenes"]:
        t = s["timing"]
        # aggregation belongs to all keyframes of the scene
        share = s["keyframes_built"] / keyframes_per_scene if keyframes_per_scene else 1.0
        worker_seconds += t["aggregate"] * share + (t["total"] - t["aggregate"])
        for k, v in t.items():
            if isinstance(v, (int, float)):
                stages[k] = stages.get(k, 0.0) + v
        for k in ("aggregate", "surface", "label", "write"):
            f = share if k == "aggregate" else 1.0
            wall[k] = wall.get(k, 0.0) + t[k] * f
            cpu[k] = cpu.get(k, 0.0) + t.get("cpu", {}).get(k, 0.0) * f
        groups = t.get("groups", {})
        for k, (w, c) in groups.items():
            wall[k] = wall.get(k, 0.0) + w
            cpu[k] = cpu.get(k, 0.0) + c
        if groups:  # the extras stage outside the groups: the scene's aggregated LiDAR rays, annotations
            wall["extras_scene"] = wall.get("extras_scene", 0.0) + t["extras"] - sum(w for w, _ in groups.values())
            cpu["extras_scene"] = (cpu.get("extras_scene", 0.0) + t.get("cpu", {}).get("extras", 0.0)
                                   - sum(c for _, c in groups.values()))
    rss = max([s["peak_rss_mib"] for s in raw["scenes"]] + ([raw["self_rss_mib"]] if workers == 1 else []))
    head = {"source": source, "mode": mode, "workers": workers, "executor": executor}
    in_tasks = sum(s["timing"]["total"] for s in raw["scenes"])
    summary = {**head, "seconds_per_keyframe": round(worker_seconds / built, 3),
               "wall_seconds": round(raw["wall"], 2), "keyframes": built,
               "keyframes_per_second": round(built / raw["wall"], 3), "peak_rss_mib": round(rss, 1),
               "cpu_seconds_per_keyframe": round(raw["cpu"] / built, 3),
               "task_cpu_seconds_per_keyframe": round(sum(cpu.values()) / built, 3),
               "load_average_before": round(raw["load_before"], 2),
               "scenes": len(raw["scenes"]), "keyframes_per_scene": keyframes_per_scene,
               "overhead_per_task_s": round((raw["wall"] * workers - in_tasks) / max(len(raw["scenes"]), 1), 2),
               "keyframe_limit": keyframe_limit, "extras": extras,
               "stage_seconds": {k: round(v, 2) for k, v in stages.items()},
               "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}
    return [summary] + _group_rows(head, wall, cpu, built)


_OCCUPANCY_STAGES = ("aggregate", "surface", "label")


def _group_rows(head: dict, wall: dict, cpu: dict, built: int) -> list[dict]:
    """One row per label group (seconds per built keyframe, wall and CPU): occupancy with its stages,
    then each extra group that was timed, then the writing of the files."""
    def per(d: dict, k: str) -> float:
        return round(d.get(k, 0.0) / built, 4)

    rows = [{**head, "row": "group", "group": "occupancy",
             "wall_s_per_keyframe": round(sum(per(wall, k) for k in _OCCUPANCY_STAGES), 4),
             "cpu_s_per_keyframe": round(sum(per(cpu, k) for k in _OCCUPANCY_STAGES), 4),
             "stages": {k: {"wall_s_per_keyframe": per(wall, k), "cpu_s_per_keyframe": per(cpu, k)}
                        for k in _OCCUPANCY_STAGES}}]
    for k in [k for k in wall if k not in _OCCUPANCY_STAGES and k != "write"] + ["write"]:
        rows.append({**head, "row": "group", "group": k, "wall_s_per_keyframe": per(wall, k),
                     "cpu_s_per_keyframe": per(cpu, k)})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=REPO / "bench_out" / "synth_nuscenes_sized")
    p.add_argument("--work", type=Path, default=REPO / "bench_out" / "build_occ")
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    p.add_argument("--faithful-keyframes", type=int, default=1, help="faithful mode: keyframes per scene (0: skip)")
    p.add_argument("--modes", default="default,faithful")
    p.add_argument("--no-extras", dest="extras", action="store_false", help="occupancy only")
    p.add_argument("--no-real", dest="real", action="store_false", help="skip the real fixtures")
    p.add_argument("--executors", default="process", help="comma-separated: process, ray (default-mode synthetic runs)")
    # internal: one measurement in a child process
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--mode", default="default", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--keyframe-limit", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--version", default="v1.0-synth", help=argparse.SUPPRESS)
    p.add_argument("--executor", default="process", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        args.workers = int(args.workers)
        _child(args)
        return
    data = _ensure_data(args.data, args.scenes)
    from datatools.synth import NUSCENES_SIZED

    args.work.mkdir(parents=True, exist_ok=True)

    for mode in args.modes.split(","):
        limit = None
        if mode == "faithful":
            if args.faithful_keyframes <= 0:
                continue
            limit = args.faithful_keyframes
        executors = args.executors.split(",") if mode == "default" else ["process"]
        for executor in executors:
            for w in (int(v) for v in args.workers.split(",")):
                _emit(_measure(mode, w, data, args.work, limit, args.extras, NUSCENES_SIZED.samples,
                               executor=executor))
    if args.real and "default" in args.modes.split(","):
        for source, folder in REAL_FIXTURES.items():
            if (REALDATA / folder).is_dir():
                _emit(_measure("default", 1, REALDATA / folder, args.work, None, args.extras, None,
                                       source, "v1.0-mini"))


def _emit(rows: list[dict]) -> None:
    for r in rows:
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
