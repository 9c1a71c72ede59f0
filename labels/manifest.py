"""The label store's manifest (``<out>/manifest.json``) and the per-scene records it is built from.

Layout of ``manifest.json`` (stable JSON, sorted keys):

- ``format`` / ``format_version``: ``gaussianad-labels`` / 1;
- ``code_version``: ``{"package": <gaussianad version>, "git": <git describe or null>}``;
- ``config``: :meth:`OccConfig.to_dict`; ``extras_config``: the extra label groups' parameters
  (null when they were not built); ``grid``: :meth:`GridSpec.to_dict`; ``build_key``;
- ``dataset``: ``{"version", "split", "scenes_requested"}``; ``exports``; ``keyframe_limit``;
- ``supervision_flags``: the flag names in order;
- ``scenes``: per scene in dataset order: name, token, status, number of keyframes, ``timing``
  (seconds per stage), ``peak_rss_mib``, scans aggregated, ``problems`` (:meth:`Problem.to_dict`);
- ``samples``: per keyframe in scene and time order: token, scene, index, timestamp, ``path`` of its
  ``labels.npz``, ``flags`` (every supervision flag), ``reasons`` (for every False flag),
  ``occupied_voxels``, ``exports`` and the ``problems`` that name it;
- ``summary``: counts.

Only ``timing`` and ``peak_rss_mib`` differ between two runs over the same input (a scene finished
by an earlier run keeps that run's values and reads ``done``).
"""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path
from typing import Optional

from datatools.atomic_io import write_json_atomic
from datatools.supervision import SUPERVISION_FLAGS
from labels.config import OccConfig
from labels.extras import extras_config
from labels.scene_task import SCENE_RECORD, SceneResult

__all__ = ["MANIFEST_NAME", "FORMAT", "FORMAT_VERSION", "code_version", "manifest_dict", "write_manifest",
           "read_scene_record"]

MANIFEST_NAME = "manifest.json"
FORMAT = "gaussianad-labels"
FORMAT_VERSION = 1


def code_version() -> dict:
    """``{"package": version, "git": describe}``; ``git`` is None outside a git checkout."""
    try:
        package = metadata.version("gaussianad")
    except metadata.PackageNotFoundError:
        package = "unknown"
    git = None
    try:
        run = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=10)
        if run.returncode == 0:
            git = run.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        git = None
    return {"package": package, "git": git}


def read_scene_record(out: Path | str, scene: str) -> Optional[SceneResult]:
    """The finished-scene record of ``scene``, or None when absent or unreadable (then it is rebuilt)."""
    import json

    path = Path(out) / scene / SCENE_RECORD
    try:
        return SceneResult.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def manifest_dict(config: OccConfig, results: list[SceneResult], *, version: str, split: Optional[str],
                  scenes_requested: Optional[list[str]], exports: tuple, keyframe_limit: Optional[int],
                  build_key: str, code: dict, extras: bool = True) -> dict:
    """The manifest as a JSON-ready dict (see the module docstring)."""
    scenes, samples = [], []
    for r in results:
        status = "done" if r.status == "reused" else r.status  # a finished scene reads the same, whichever run
        scenes.append({"name": r.scene, "token": r.token, "status": status, "num_keyframes": r.num_keyframes,
                       "num_scans": r.num_scans, "num_scans_total": r.num_scans_total, "timing": r.timing.to_dict(),
                       "peak_rss_mib": round(r.peak_rss_mib, 1), "problems": [p.to_dict() for p in r.problems]})
        for s in r.samples:
            d = s.to_dict()
            d["scene"] = r.scene
            d["problems"] = [p.to_dict() for p in r.problems if p.sample == s.token]
            samples.append(d)
    problems = [p for r in results for p in r.problems]
    summary = {
        "scenes": len(results),
        "scenes_failed": sum(r.status == "failed" for r in results),
        "samples": len(samples),
        "samples_with_labels": sum(bool(s["path"]) for s in samples),
        "problems": len(problems),
        "flag_counts": {f: sum(bool(s["flags"][f]) for s in samples) for f in SUPERVISION_FLAGS},
    }
    extras_cfg = extras_config(config).to_dict() if extras else None
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "code_version": code, "config": config.to_dict(),
            "extras_config": extras_cfg,
            "grid": config.grid.to_dict(), "build_key": build_key,
            "dataset": {"version": version, "split": split, "scenes_requested": scenes_requested},
            "exports": sorted(exports), "keyframe_limit": keyframe_limit,
            "supervision_flags": list(SUPERVISION_FLAGS), "scenes": scenes, "samples": samples, "summary": summary}


def write_manifest(out: Path | str, manifest: dict) -> Path:
    """Atomically write ``<out>/manifest.json``; returns its path."""
    path = Path(out) / MANIFEST_NAME
    write_json_atomic(path, manifest)
    return path
