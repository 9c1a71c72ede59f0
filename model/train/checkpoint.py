"""Training checkpoints: written atomically, loaded with ``torch.load(weights_only=True)``.

A checkpoint is one ``torch.save`` file holding only tensors, numbers, strings, lists and dicts (no
pickled objects), so the safe loader reads it and a checkpoint from an untrusted source cannot run
code. Contents (keys of the saved dict):

- ``format``: layout version of this file (:data:`CHECKPOINT_FORMAT`);
- ``step``: optimizer steps completed; ``micro_batches``: micro-batches consumed per rank (the
  data position used to replay the stream on resume);
- ``model``: the model's ``state_dict`` (unwrapped from DDP);
- ``optimizer``: AdamW's ``state_dict``; ``scaler``: the fp16 gradient scaler's (empty otherwise);
- ``schedule``: the learning-rate schedule's parameters (the rate itself is a function of ``step``);
- ``rng``: Python, NumPy, torch CPU (and CUDA) generator states, as tensors;
- ``counters``: skipped non-finite steps and similar run counters;
- ``temporal``: the temporal encoder's state (scene-sequential runs; per frame ``means``,
  ``features``, ``valid`` tensors), so a resumed run continues its scenes as if never stopped;
- ``config``: JSON text of ``{"model": ..., "train": ..., "data": ...}``, the full configuration;
- ``schema_version``: the shard schema version the run trained on; ``code_version``: the
  package version and git commit of the code that wrote it.

Files are written to a temporary name in the same folder and moved into place with ``os.replace``,
so a crash never leaves a half-written checkpoint under the real name.
"""

from __future__ import annotations

import json
import os
import random
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from datatools.errors import DataError

__all__ = ["CHECKPOINT_FORMAT", "Checkpoint", "save_checkpoint", "load_checkpoint", "capture_rng",
           "restore_rng", "code_version", "step_checkpoint_path", "latest_checkpoint", "prune_checkpoints",
           "link_last", "LAST_NAME"]

CHECKPOINT_FORMAT = 1
_STEP_NAME = re.compile(r"^step-(\d{8})\.pt$")


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint (see the module docstring for each field)."""

    step: int
    micro_batches: int
    model: dict[str, torch.Tensor]
    optimizer: dict[str, Any]
    scaler: dict[str, Any]
    schedule: dict[str, Any]
    rng: dict[str, Any]
    counters: dict[str, int]
    temporal: list[dict[str, torch.Tensor]]
    config: dict[str, Any]
    schema_version: int
    code_version: str
    path: Path


def code_version() -> str:
    """``<package version>+<git commit>`` of this code (``+unknown`` outside a git checkout)."""
    from importlib import metadata

    try:
        version = metadata.version("gaussianad")
    except metadata.PackageNotFoundError:
        version = "0+local"
    try:
        commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=Path(__file__).resolve().parent,
                                capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return f"{version}+{commit or 'unknown'}"


def capture_rng() -> dict[str, Any]:
    """Every random generator's state as tensors and ints (safe to ``torch.load(weights_only=True)``)."""
    py_version, py_state, py_gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    state = {
        "python_version": int(py_version), "python": torch.tensor(py_state, dtype=torch.int64),
        "python_gauss": float(py_gauss) if py_gauss is not None else None,
        "numpy_name": str(np_name), "numpy": torch.from_numpy(np.asarray(np_keys, np.int64).copy()),
        "numpy_pos": int(np_pos), "numpy_has_gauss": int(np_has_gauss), "numpy_gauss": float(np_gauss),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Restore the generators captured by :func:`capture_rng`."""
    random.setstate((state["python_version"], tuple(int(v) for v in state["python"].tolist()),
                     state["python_gauss"]))
    np.random.set_state((state["numpy_name"], state["numpy"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_gauss"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path | str, *, step: int, micro_batches: int, model: dict[str, torch.Tensor],
                    optimizer: dict[str, Any], scaler: dict[str, Any], schedule: dict[str, Any],
                    rng: dict[str, Any], counters: dict[str, int], config: dict[str, Any],
                    schema_version: int, version: Optional[str] = None,
                    temporal: Optional[list[dict[str, torch.Tensor]]] = None) -> Path:
    """Write a checkpoint atomically (temporary file in the same folder + ``os.replace``).

    Args:
        path: destination file.
        step, micro_batches: progress counters.
        model, optimizer, scaler: ``state_dict()`` of each.
        schedule: the schedule's parameters.
        rng: :func:`capture_rng`'s result.
        counters: run counters (ints).
        config: the full configuration as plain JSON-able data.
        schema_version: shard schema version of the training data.
        version: code version string (default :func:`code_version`).
        temporal: the temporal state's frames as tensors (empty when there is none).
    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT, "step": int(step), "micro_batches": int(micro_batches),
        "model": {k: v.detach().cpu() for k, v in model.items()}, "optimizer": optimizer, "scaler": scaler,
        "schedule": schedule, "rng": rng, "counters": {k: int(v) for k, v in counters.items()},
        "temporal": [{k: v.detach().cpu() for k, v in f.items()} for f in (temporal or [])],
        "config": json.dumps(config, sort_keys=True), "schema_version": int(schema_version),
        "code_version": version if version is not None else code_version(),
    }
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: Path | str, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint with the safe loader.

    Raises:
        DataError: missing or unreadable file, a file the safe loader refuses (it holds pickled
            objects), or a format this code does not know.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("checkpoint file does not exist", path, kind="missing_file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # the safe unpickler raises several types; all mean "not a checkpoint we read"
        raise DataError(f"checkpoint cannot be read safely: {type(exc).__name__}: {exc}", path,
                        kind="bad_checkpoint") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise DataError(f"checkpoint format {found!r} is not {CHECKPOINT_FORMAT}", path, kind="bad_checkpoint")
    return Checkpoint(step=int(data["step"]), micro_batches=int(data["micro_batches"]), model=data["model"],
                      optimizer=data["optimizer"], scaler=data["scaler"], schedule=data["schedule"],
                      rng=data["rng"], counters=dict(data["counters"]), temporal=list(data.get("temporal", [])),
                      config=json.loads(data["config"]),
                      schema_version=int(data["schema_version"]), code_version=str(data["code_version"]),
                      path=path)


def step_checkpoint_path(folder: Path | str, step: int) -> Path:
    """``<folder>/step-00001234.pt``."""
    return Path(folder) / f"step-{step:08d}.pt"


LAST_NAME = "last.pt"
"""``RUN/checkpoints/last.pt``: always the most recent checkpoint (a hard link, or a copy where links fail)."""


def link_last(path: Path | str) -> Path:
    """Point ``<folder>/last.pt`` at ``path`` atomically; returns the ``last.pt`` path."""
    import shutil

    path = Path(path)
    last = path.parent / LAST_NAME
    tmp = path.parent / f".{LAST_NAME}.tmp-{os.getpid()}"
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(path, tmp)
    except OSError:
        shutil.copyfile(path, tmp)
    os.replace(tmp, last)
    return last


def latest_checkpoint(folder: Path | str) -> Optional[Path]:
    """The step checkpoint with the highest step in ``folder`` (``None`` when there is none)."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    found = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := _STEP_NAME.match(p.name)))
    return found[-1][1] if found else None


def prune_checkpoints(folder: Path | str, keep: int) -> list[Path]:
    """Delete all but the ``keep`` most recent step checkpoints; returns the deleted paths."""
    folder = Path(folder)
    found = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := _STEP_NAME.match(p.name)))
    doomed = [p for _, p in found[:-keep]] if keep > 0 else [p for _, p in found]
    for p in doomed:
        p.unlink()
    return doomed
