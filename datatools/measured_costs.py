"""Measured per-keyframe costs of ``build-occ`` and ``shard``, the one place estimates read them from.

Every number is a measurement of ``docs/benchmarks.md``, named there with the command that made it
(a shared 2-core x86_64 machine); ``gaussianad-data check`` scales them by a dataroot's keyframes,
image bytes and workers, and ``docs/nuscenes.md`` quotes the same scaling for v1.0-mini and
trainval. When a benchmark is re-run, change the number here and in the benchmark's table.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MeasuredCosts", "MEASURED"]


@dataclass(frozen=True)
class MeasuredCosts:
    """Per-keyframe costs.

    Attributes:
        occupancy_cpu_s: ``build-occ`` occupancy, default mode, CPU seconds per keyframe (all sweeps
            aggregated, height recovery on): ``bench/build_occ.py --workers 1 --modes default``,
            "Re-measured with this version's height recovery, grid and semantics" (2.27).
        extras_cpu_s: every other label group of a keyframe (LiDAR and camera masks, flow, future,
            trajectories, agents, map, camera depth), CPU seconds, median: ``bench/masks.py
            --repeats 3``, "all extra groups of a synthetic keyframe" (1.55; the camera mask is most
            of it).
        worker_peak_mib: peak resident memory of one ``build-occ`` worker on nuScenes-sized scenes,
            MiB: ``bench/build_occ.py``, default mode, 1 worker (1466); the devkit's tables come on
            top (``check`` measures them on the dataroot it reads).
        two_worker_speedup: throughput of 2 workers over 1 on 2 cores (``bench/build_occ.py``:
            2.06 / 1.24 keyframes/s = 1.66); more workers are assumed to scale as well (not
            measured beyond 2).
        label_bytes: bytes of labels per keyframe, every group at the default grid: ``bench/shard.py
            --scenes 2 --samples 4 --workers 1 --repeats 1`` (``label_MB`` 2.0 over 8 samples; the
            real LiDAR sequence's store, without camera masks, took 155 kB per keyframe).
        shard_mb_s: MB/s one ``shard`` worker writes end to end (JPEGs and labels with their
            checksums, warm cache): the same run, 9.93 MB in ``end_to_end_seconds`` 0.149.
        shard_peak_mib: peak resident memory of ``gaussianad-data shard`` with one worker, MiB,
            devkit tables of a small world included (``/usr/bin/time -v``, the same world: 212).
    """

    occupancy_cpu_s: float = 2.27
    extras_cpu_s: float = 1.55
    worker_peak_mib: float = 1466.0
    two_worker_speedup: float = 1.66
    label_bytes: float = 250_000.0
    shard_mb_s: float = 66.0
    shard_peak_mib: float = 212.0

    @property
    def keyframe_cpu_s(self) -> float:
        """``build-occ`` CPU seconds per keyframe with every label group (the default)."""
        return self.occupancy_cpu_s + self.extras_cpu_s

    def build_wall_s(self, keyframes: int, workers: int) -> float:
        """Estimated ``build-occ`` wall seconds for ``keyframes`` on ``workers`` workers."""
        efficiency = 1.0 if workers <= 1 else self.two_worker_speedup / 2.0
        return keyframes * self.keyframe_cpu_s / (max(1, workers) * efficiency)


MEASURED = MeasuredCosts()
"""The numbers of ``docs/benchmarks.md``."""
