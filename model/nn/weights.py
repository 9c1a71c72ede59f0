"""Loading pretrained backbone weights from a file the user names (nothing is downloaded).

Accepted files: anything ``torch.load(weights_only=True)`` reads that holds a state dict, either at the
top level (torchvision) or under ``state_dict`` / ``model`` (mmcv / mmdet checkpoints). Keys are
remapped: a leading ``module.`` (DDP) is dropped; when keys start with ``img_backbone.`` (mmdet3d
detectors, FCOS3D) or ``backbone.`` (mmdet detectors), only those are taken, prefix removed. Keys that
match a parameter or buffer with the same shape are loaded; the rest are reported.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from datatools.errors import DataError
from model.config import BackboneConfig

__all__ = ["WeightsReport", "load_backbone_weights", "remap_backbone_keys", "random_frozen_backbone"]

_BACKBONE_PREFIXES = ("img_backbone.", "backbone.")


@dataclass(frozen=True)
class WeightsReport:
    """What loading a checkpoint did.

    Attributes:
        path: the file.
        loaded: model keys that received a tensor.
        missing: model keys the file did not provide (they keep their initialisation).
        unexpected: file keys (after remapping) with no counterpart in the model.
        shape_mismatch: ``(key, file shape, model shape)`` for keys that were skipped.
    """

    path: str
    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]
    shape_mismatch: tuple[tuple[str, tuple[int, ...], tuple[int, ...]], ...]

    def summary(self) -> str:
        """One line for logs, plus the first few keys of each problem list."""
        def head(keys: tuple[str, ...]) -> str:
            return ", ".join(keys[:5]) + (" ..." if len(keys) > 5 else "")

        parts = [f"{self.path}: loaded {len(self.loaded)} tensors"]
        if self.missing:
            parts.append(f"missing {len(self.missing)} ({head(self.missing)})")
        if self.unexpected:
            parts.append(f"unexpected {len(self.unexpected)} ({head(self.unexpected)})")
        if self.shape_mismatch:
            parts.append(f"shape mismatch {len(self.shape_mismatch)} "
                         f"({head(tuple(k for k, _, _ in self.shape_mismatch))})")
        return "; ".join(parts)


def remap_backbone_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Strip ``module.``, then keep only (and strip) ``img_backbone.`` / ``backbone.`` keys if present."""
    out = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}
    for prefix in _BACKBONE_PREFIXES:
        if any(k.startswith(prefix) for k in out):
            return {k[len(prefix):]: v for k, v in out.items() if k.startswith(prefix)}
    return out


def load_backbone_weights(backbone: nn.Module, path: str | Path) -> WeightsReport:
    """Load a torchvision- or mmdet-style checkpoint into ``backbone`` (in place).

    Raises:
        DataError: the file is missing, unreadable, or holds no tensors.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError("backbone weights file not found", path=p, kind="missing_file")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or pickled-object files
        raise DataError(f"cannot read backbone weights ({type(exc).__name__}: {exc})", path=p,
                        kind="bad_weights") from exc
    if isinstance(ckpt, dict):
        for key in ("state_dict", "model"):
            if key in ckpt and isinstance(ckpt[key], dict):
                ckpt = ckpt[key]
                break
    if not isinstance(ckpt, dict) or not any(isinstance(v, torch.Tensor) for v in ckpt.values()):
        raise DataError("backbone weights file holds no state dict of tensors", path=p, kind="bad_weights")
    state = remap_backbone_keys({k: v for k, v in ckpt.items() if isinstance(v, torch.Tensor)})
    own = backbone.state_dict()
    loadable, mismatch = {}, []
    for k, v in state.items():
        if k in own:
            if tuple(own[k].shape) == tuple(v.shape):
                loadable[k] = v
            else:
                mismatch.append((k, tuple(v.shape), tuple(own[k].shape)))
    backbone.load_state_dict(loadable, strict=False)
    return WeightsReport(
        path=str(p), loaded=tuple(sorted(loadable)),
        missing=tuple(sorted(k for k in own if k not in state)),
        unexpected=tuple(sorted(k for k in state if k not in own)),
        shape_mismatch=tuple(mismatch),
    )


def random_frozen_backbone(cfg: BackboneConfig) -> str | None:
    """Why training with ``cfg`` would hold randomly initialised backbone weights fixed, or None.

    Freezing stages (``frozen_stages >= 0``) and freezing BatchNorm statistics (``norm_eval``) assume
    pretrained weights; without ``pretrained`` the frozen stem keeps its random filters and every
    BatchNorm its initial statistics (mean 0, variance 1) for the whole run.
    """
    if cfg.pretrained:
        return None
    held = []
    if cfg.frozen_stages >= 0:
        stages = f" and stages 1..{cfg.frozen_stages}" if cfg.frozen_stages >= 1 else ""
        held.append(f"model.backbone.frozen_stages={cfg.frozen_stages} freezes the stem{stages}")
    if cfg.norm_eval:
        held.append("model.backbone.norm_eval=true holds every BatchNorm at its initial statistics")
    if not held:
        return None
    return ("model.backbone.pretrained is empty, so the backbone starts from random weights, but "
            + " and ".join(held) + ", so they would never train. Pass backbone weights from a file with "
            "model.backbone.pretrained=PATH (torchvision ImageNet or FCOS3D ResNet-101-DCN; nothing is "
            "downloaded), or train the whole backbone with model.backbone.frozen_stages=-1 "
            "model.backbone.norm_eval=false")
