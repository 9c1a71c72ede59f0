"""Where scene tasks run: in this process, in a local process pool, or on a Ray cluster.

All three run the same function (:func:`labels.scene_task.run_scene_task` unless told otherwise) on
the same :class:`~labels.scene_task.SceneTask` values and hand each :class:`SceneResult` to
``on_result`` as soon as it exists, in completion order (the caller orders the manifest).

- The process pool forks from the parent where the platform allows it, so workers inherit the
  already loaded dataset tables instead of reading them again. A worker that dies (killed, out of
  memory) breaks the pool; its unfinished tasks are retried in a fresh pool, ``retries`` times.
- Ray (optional extra ``ray``) runs each scene as a remote task with ``max_retries``, so a task whose
  worker process dies is re-run on another; each Ray worker opens the dataset once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Optional

from labels.problems import Problem
from labels.scene_task import SceneResult, SceneTask, failed_result, run_scene_task

__all__ = ["EXECUTORS", "run_inline", "run_process_pool", "run_ray"]

EXECUTORS: tuple[str, ...] = ("process", "ray")

TaskFn = Callable[[SceneTask], SceneResult]
ResultFn = Callable[[SceneResult], None]


def run_inline(tasks: list[SceneTask], on_result: ResultFn, on_keyframe: Optional[Callable[[], None]] = None) -> None:
    """Run the tasks one after the other in this process (``--workers 1``)."""
    for task in tasks:
        on_result(run_scene_task(task, on_keyframe))


def _limit_threads(threads: int) -> None:
    """Worker initializer: at most ``threads`` OpenMP / BLAS threads in this process, so that N
    workers do not each start a thread per core. Labels do not depend on it: normals are computed
    per point and Poisson runs on its own pinned thread count."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)  # libraries loaded from now on
    try:
        from threadpoolctl import threadpool_limits  # libraries already loaded, when it is installed
    except ImportError:
        return
    threadpool_limits(threads)


def _context():
    return mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")


def run_process_pool(tasks: list[SceneTask], workers: int, on_result: ResultFn, fn: TaskFn = run_scene_task,
                     retries: int = 2) -> None:
    """Run the tasks on ``workers`` local processes, one scene per task.

    Args:
        tasks: scenes to build.
        workers: process count (capped at the number of tasks).
        on_result: receives every result, in completion order.
        fn: the task function (module level, so that it can be sent to a worker).
        retries: how often a task whose pool broke under it (a worker died) is tried again.
    """
    pending = list(tasks)
    attempts: dict[str, int] = {}
    while pending:
        broken: list[SceneTask] = []
        n = max(1, min(workers, len(pending)))
        threads = max(1, (os.cpu_count() or 1) // n)
        with ProcessPoolExecutor(max_workers=n, mp_context=_context(), initializer=_limit_threads,
                                 initargs=(threads,)) as pool:
            futures = {pool.submit(fn, task): task for task in pending}
            for fut in as_completed(futures):
                task = futures[fut]
                try:
                    on_result(fut.result())
                except BrokenProcessPool:
                    broken.append(task)
        pending = []
        for task in broken:
            attempts[task.scene] = attempts.get(task.scene, 0) + 1
            if attempts[task.scene] <= retries:
                pending.append(task)
            else:
                on_result(failed_result(task, Problem(
                    "worker_died", f"the worker process died {attempts[task.scene]} times while this scene was "
                    "being built (killed or out of memory)", None, task.scene, "skipped_scene")))


def run_ray(tasks: list[SceneTask], on_result: ResultFn, workers: int, address: Optional[str] = None,
            fn: TaskFn = run_scene_task, max_retries: int = 3) -> None:
    """Run the tasks as Ray tasks, one CPU each.

    Args:
        tasks: scenes to build.
        on_result: receives every result, in completion order.
        workers: CPUs of the local Ray instance started when ``address`` is None and Ray is not
            running in this process yet (ignored for an existing cluster).
        address: a Ray cluster address (``ray://host:10001``, ``auto``), or None.
        fn: the task function.
        max_retries: re-runs of a task whose worker process died.
    Raises:
        RuntimeError: Ray is not installed.
    """
    try:
        import ray
    except ImportError:
        raise RuntimeError("the ray executor needs Ray: pip install 'gaussianad[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=max_retries)(fn)
        refs = {remote.remote(task): task for task in tasks}
        remaining = list(refs)
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1)
            for ref in done:
                try:
                    on_result(ray.get(ref))
                except ray.exceptions.RayError as exc:
                    task = refs[ref]
                    on_result(failed_result(task, Problem(
                        "worker_died", f"Ray could not finish this scene after {max_retries} retries: "
                        f"{type(exc).__name__}", None, task.scene, "skipped_scene")))
    finally:
        if started:
            ray.shutdown()
