"""build-occ on a local Ray instance: the same bytes as the process executor, and a scene whose Ray
worker dies is retried on another."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from labels.build import BuildOptions, build_occ
from labels.config import OccConfig
from labels.executors import run_ray
from labels.scene_task import SceneResult, SceneTask, run_scene_task

ray = pytest.importorskip("ray")

VERSION = "v1.0-synth"
FAST = OccConfig(static_cell=1.0, static_downsample=0.4, object_cell=0.4)


def _label_files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in ("manifest.json", "scene.json") and not p.name.startswith(".")}


def _die_once(task: SceneTask) -> SceneResult:
    """Kill the Ray worker process the first time it runs a task, then build normally."""
    marker = Path(task.out) / ".worker-died-once"
    if not marker.exists():
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.touch()
        os._exit(1)
    return run_scene_task(task)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    # this test module is not importable inside Ray's workers: ship _die_once by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


@pytest.mark.slow
def test_ray_executor_gives_the_process_executors_bytes_and_survives_a_dead_worker(synth_root, tmp_path, local_ray):
    kw = dict(scenes=("synth-0000",), keyframe_limit=2, extras=False)
    reference = build_occ(FAST, synth_root, VERSION, tmp_path / "process", BuildOptions(workers=1, **kw),
                          progress=False)
    on_ray = build_occ(FAST, synth_root, VERSION, tmp_path / "ray",
                       BuildOptions(workers=2, executor="ray", **kw), progress=False)
    assert on_ray.executor == "ray" and [r.status for r in on_ray.scenes] == ["done"]
    assert _label_files(tmp_path / "ray") == _label_files(tmp_path / "process")
    assert [s.flags for s in on_ray.scenes[0].samples] == [s.flags for s in reference.scenes[0].samples]

    out = tmp_path / "retried"
    task = SceneTask(str(synth_root), VERSION, "synth-0000", str(out), FAST, (), 2, False)
    results: list[SceneResult] = []
    run_ray([task], results.append, workers=2, fn=_die_once)
    assert (out / ".worker-died-once").exists()  # the first attempt did die
    assert [r.status for r in results] == ["done"]
    assert _label_files(out) == _label_files(tmp_path / "process")
