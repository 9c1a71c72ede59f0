"""The camera ablation: the same checkpoint on the same samples with its cameras taken away.

A perception number means something only against the same model without its images. Two ablated
passes run beside the real one, sample by sample, in the same order and with the same handling of
the temporal state (each pass carries its own state from keyframe to keyframe, so the history
frames that state holds were made from ablated images too):

- **swapped images**: each sample's camera images are those of a keyframe of ANOTHER scene
  (:func:`choose_donors`: the evaluated split's scenes in sorted order, scene ``i`` takes its images
  from scene ``(i + 1) mod n``, keyframe ``k`` from the donor's keyframe ``min(k, len - 1)``; a split
  of one scene takes the first other scene of the training split). Only the pixels change:
  calibration, poses, ego state, command and labels stay the sample's own. A donor keyframe is read
  from its shard at the byte offset the manifest records (one sample, not the shard again); a
  camera the donor lacks is left black, as the loader packs an absent camera.
- **blank images**: every image is the ImageNet mean colour (RGB 123.675, 116.28, 103.53 of 255,
  :data:`BLANK_RGB`), which normalises to exactly 0: the normalised images are all zeros.

Each pass is scored by the same accumulators as the model (:class:`model.eval.scores.PassScores`).
The **camera gain** (:class:`CameraGain`) is the model minus each ablation for the occupancy IoU,
mIoU and per-class IoU, detection mAP and the forecast mean IoU / mIoU, and the ablation minus the
model for the plan L2: positive means the cameras helped. A model whose swapped-images occupancy
IoU and mIoU are each within :data:`CAMERA_GAIN_THRESHOLD` of its real ones is reported as not
using its cameras.
"""

from __future__ import annotations

import dataclasses
import io
import math
import tarfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

from datatools.grid import GridSpec
from model.data.batch import Batch
from model.data.packed import IMAGENET_MEAN, PackedBatch, pack_samples
from model.eval.scores import PassMetrics, PassScores
from model.nn.temporal import TemporalState
from shards.manifest import ShardManifest
from shards.reader import decode_sample
from shards.remote import is_url, join, read_range, redact
from shards.sample import ShardSample

__all__ = ["BLANK_RGB", "CAMERA_GAIN_THRESHOLD", "DonorPlan", "choose_donors", "donor_keyframe", "SampleLocation",
           "scene_index", "DonorImages", "swap_images", "blank_images", "CameraGain", "camera_gain",
           "AblationReport", "AblationPasses"]

BLANK_RGB: tuple[float, float, float] = IMAGENET_MEAN
"""The blank image's colour (RGB, 0..255): the ImageNet mean, which normalises to 0."""
CAMERA_GAIN_THRESHOLD = 0.005
"""A swapped-images occupancy IoU and mIoU each within this (0.5 percentage points) of the real ones:
the model is not using its cameras."""


@dataclass(frozen=True)
class DonorPlan:
    """Which scene lends its images to which.

    Attributes:
        donors: evaluated scene -> donor scene (never itself).
        source: where the donors come from (``"evaluated split"``, ``"training split 'train'"``),
            ``""`` without donors.
        missing: why there are no donors (``""`` when there are).
    """

    donors: dict[str, str]
    source: str
    missing: str = ""

    def to_dict(self) -> dict:
        return {"source": self.source or None, "scenes": self.donors, "keyframe": "min(k, donor keyframes - 1)",
                "missing": self.missing or None}


def choose_donors(scenes: Sequence[str], fallback: Sequence[str] = (),
                  fallback_name: str = "training split") -> DonorPlan:
    """The donor of every scene: in sorted order scene ``i`` takes scene ``(i + 1) mod n``; a single
    scene takes the first (sorted) scene of ``fallback`` other than itself; with neither, no donors
    and ``missing`` says why."""
    ordered = sorted(set(scenes))
    if len(ordered) >= 2:
        return DonorPlan({s: ordered[(i + 1) % len(ordered)] for i, s in enumerate(ordered)}, "evaluated split")
    if not ordered:
        return DonorPlan({}, "", "no scene to evaluate")
    others = sorted(set(fallback) - set(ordered))
    if others:
        return DonorPlan({ordered[0]: others[0]}, fallback_name)
    return DonorPlan({}, "", f"the evaluated split holds one scene and the {fallback_name} no other one")


def donor_keyframe(keyframe: int, donor_keyframes: int) -> int:
    """The donor's keyframe for keyframe ``keyframe`` (0-based): the same, or the donor's last."""
    if donor_keyframes < 1:
        raise ValueError("a donor scene needs at least one keyframe")
    return min(int(keyframe), donor_keyframes - 1)


@dataclass(frozen=True)
class SampleLocation:
    """Where a sample lies: its shard file, the byte offset of its first tar header and its size."""

    url: str
    offset: int
    size: int


def scene_index(manifest: ShardManifest, folder: Union[Path, str], urls: Optional[Sequence[str]] = None
                ) -> dict[str, list[SampleLocation]]:
    """Scene -> its keyframes' locations in keyframe order, over the manifest's shards in ``folder``
    (a path or a URL; only those among ``urls`` when given)."""
    wanted = None if urls is None else {_same(u) for u in urls}
    index: dict[str, list[tuple[int, SampleLocation]]] = {}
    for shard in manifest.shards:
        url = join(folder, shard.name)
        if wanted is not None and _same(url) not in wanted:
            continue
        for s in shard.samples:
            index.setdefault(s.scene, []).append((s.sample_index, SampleLocation(url, s.offset, s.bytes)))
    return {scene: [loc for _, loc in sorted(locs, key=lambda x: x[0])] for scene, locs in index.items()}


class DonorImages:
    """The donor keyframes' JPEGs, read from their shards on demand."""

    def __init__(self, plan: DonorPlan, index: dict[str, list[SampleLocation]]) -> None:
        self.plan = plan
        self.index = index

    def jpegs(self, scene: str, keyframe: int) -> Optional[tuple[Optional[bytes], ...]]:
        """The six JPEGs (camera order, None where absent) of the donor of ``scene``'s keyframe, or
        None when the scene has no donor."""
        donor = self.plan.donors.get(scene)
        if donor is None or not self.index.get(donor):
            return None
        locations = self.index[donor]
        return _read_sample(locations[donor_keyframe(keyframe, len(locations))]).jpeg


def _same(location: str) -> str:
    """A location spelled one way (local paths normalised; URLs as they are)."""
    return location if is_url(location) else str(Path(location))


def _read_sample(loc: SampleLocation) -> ShardSample:
    """One sample read from its byte range of a shard, on disk or at a URL (an HTTP range request;
    members grouped as webdataset does, checked by :func:`shards.reader.decode_sample`)."""
    chunk = read_range(loc.url, loc.offset, loc.size)
    raw: dict = {"__url__": redact(loc.url)}
    with tarfile.open(fileobj=io.BytesIO(chunk), mode="r:") as tar:
        for info in tar:
            if info.isfile():
                key, _, member = info.name.partition(".")
                raw["__key__"] = key
                raw[member] = tar.extractfile(info).read()
    return decode_sample(raw)


def swap_images(packed: PackedBatch, sample: ShardSample, jpeg: tuple[Optional[bytes], ...],
                image_size: tuple[int, int], sequential: bool) -> PackedBatch:
    """``packed`` (one sample) with its images decoded from ``jpeg`` instead: the deterministic
    evaluation transform maps the donor's pixels into the model image, while the intrinsics,
    projections, poses and labels stay the sample's own."""
    present = sample.calib.camera_present.astype(bool) & np.array([j is not None for j in jpeg])
    pixels_only = dataclasses.replace(sample, jpeg=tuple(jpeg),
                                      calib=dataclasses.replace(sample.calib, camera_present=present),
                                      occupancy=None, future=None, ego=None, agents=None, map=None)
    donor = pack_samples([pixels_only], image_size, None, sequential=sequential)
    return dataclasses.replace(packed, images=donor.images, image_warp=donor.image_warp)


def blank_images(batch: Batch) -> Batch:
    """``batch`` with every image blank (:data:`BLANK_RGB`, which normalises to zeros)."""
    return dataclasses.replace(batch, images=torch.zeros_like(batch.images))


@dataclass(frozen=True)
class CameraGain:
    """What the cameras gave: the model minus an ablation (plan L2: the ablation minus the model),
    so positive = the cameras helped; fractions (L2 in metres), None where either side lacks it.

    Attributes:
        occupancy_iou, occupancy_miou: all voxels; camera_iou, camera_miou: inside mask_camera.
        per_class: occupancy IoU per class name (all voxels; classes scored on both sides).
        detection_map, forecast_iou_mean, forecast_miou_mean, plan_l2_prefix_mean_avg.
    """

    occupancy_iou: Optional[float]
    occupancy_miou: Optional[float]
    camera_iou: Optional[float]
    camera_miou: Optional[float]
    per_class: dict[str, float]
    detection_map: Optional[float]
    forecast_iou_mean: Optional[float]
    forecast_miou_mean: Optional[float]
    plan_l2_prefix_mean_avg: Optional[float]

    def to_dict(self) -> dict:
        return {"occupancy": {"all": {"iou": self.occupancy_iou, "miou": self.occupancy_miou,
                                      "per_class": self.per_class},
                              "camera_mask": {"iou": self.camera_iou, "miou": self.camera_miou}},
                "detection_map": self.detection_map,
                "forecasting": {"iou_mean": self.forecast_iou_mean, "miou_mean": self.forecast_miou_mean},
                "plan_l2_prefix_mean_avg": self.plan_l2_prefix_mean_avg}


def _minus(a: Optional[float], b: Optional[float]) -> Optional[float]:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
        return None
    return float(a) - float(b)


def _get(result: object, *path: str) -> Optional[float]:
    """``result.path[0]``, then ``[path[1]]`` of that (a dict), or None along the way."""
    x: object = result
    for i, p in enumerate(path):
        if x is None:
            return None
        x = getattr(x, p) if i == 0 else x.get(p)  # type: ignore[union-attr]
    return x  # type: ignore[return-value]


def camera_gain(model: PassMetrics, ablated: PassMetrics) -> CameraGain:
    """The model's metrics minus an ablation's (see :class:`CameraGain` for the sign)."""
    m, a = model, ablated
    m_cls = m.occupancy_all.per_class if m.occupancy_all is not None else {}
    a_cls = a.occupancy_all.per_class if a.occupancy_all is not None else {}
    per_class = {k: g for k in m_cls if (g := _minus(m_cls[k], a_cls.get(k))) is not None}
    return CameraGain(
        occupancy_iou=_minus(_get(m.occupancy_all, "iou"), _get(a.occupancy_all, "iou")),
        occupancy_miou=_minus(_get(m.occupancy_all, "miou"), _get(a.occupancy_all, "miou")),
        camera_iou=_minus(_get(m.occupancy_camera, "iou"), _get(a.occupancy_camera, "iou")),
        camera_miou=_minus(_get(m.occupancy_camera, "miou"), _get(a.occupancy_camera, "miou")),
        per_class=per_class, detection_map=_minus(_get(m.detection, "map"), _get(a.detection, "map")),
        forecast_iou_mean=_minus(_get(m.forecasting, "iou", "mean"), _get(a.forecasting, "iou", "mean")),
        forecast_miou_mean=_minus(_get(m.forecasting, "miou", "mean"), _get(a.forecasting, "miou", "mean")),
        plan_l2_prefix_mean_avg=_minus(_get(a.planning, "l2_prefix_mean", "avg"),
                                       _get(m.planning, "l2_prefix_mean", "avg")))


@dataclass(frozen=True)
class AblationReport:
    """The two ablated passes, scored like the model, and what the cameras gave.

    Attributes:
        swapped, blank: the ablations' metrics (``swapped`` None when there was no donor scene:
            ``donors.missing`` says why).
        donors: the donor plan of the swapped pass.
        swapped_gain, blank_gain: the model minus each ablation.
    """

    swapped: Optional[PassMetrics]
    blank: PassMetrics
    donors: DonorPlan
    swapped_gain: Optional[CameraGain]
    blank_gain: CameraGain

    @property
    def not_using_cameras(self) -> Optional[bool]:
        """True when the swapped images score as well as the real ones (occupancy IoU and mIoU gains
        each below :data:`CAMERA_GAIN_THRESHOLD`); None without a swapped pass or occupancy."""
        g = self.swapped_gain
        if g is None or g.occupancy_iou is None or g.occupancy_miou is None:
            return None
        return g.occupancy_iou < CAMERA_GAIN_THRESHOLD and g.occupancy_miou < CAMERA_GAIN_THRESHOLD

    def to_dict(self) -> dict:
        def d(x):
            return None if x is None else x.to_dict()

        return {"swapped_images": d(self.swapped), "blank_images": self.blank.to_dict(),
                "donors": self.donors.to_dict(), "blank_rgb": list(BLANK_RGB),
                "camera_gain": {"sign": "model minus ablation (plan L2: ablation minus model): positive = the "
                                        "cameras helped",
                                "swapped_images": d(self.swapped_gain), "blank_images": self.blank_gain.to_dict()},
                "not_using_cameras": self.not_using_cameras, "threshold": CAMERA_GAIN_THRESHOLD}


class AblationPasses:
    """The ablated passes, run beside the real pass one sample at a time (see the module docstring).

    Args:
        model: the evaluated model (eval mode).
        label_grid: the labels' grid (the accumulators').
        donors: the swapped pass's donor images (a plan without donors: no swapped pass).
        device, image_size, sequential: as the real pass runs.
    """

    def __init__(self, model: torch.nn.Module, label_grid: GridSpec, donors: DonorImages, device: torch.device,
                 image_size: tuple[int, int], sequential: bool) -> None:
        self.model, self.donors, self.device = model, donors, device
        self.image_size, self.sequential = image_size, sequential
        self.swapped = PassScores(label_grid) if donors.plan.donors else None
        self.blank = PassScores(label_grid)
        self.state: dict[str, Optional[TemporalState]] = {"swapped": None, "blank": None}

    def _run(self, name: str, batch: Batch):
        out = self.model(batch, self.state[name] if self.sequential else None)
        self.state[name] = out.state
        return out

    def add(self, sample: ShardSample, packed: PackedBatch, batch: Batch, obstacles: Optional[np.ndarray]) -> None:
        """One evaluated sample: ``packed`` and its ``batch`` on the device, as the real pass ran them."""
        self.blank.add(sample, packed, self._run("blank", blank_images(batch)), obstacles)
        if self.swapped is None:
            return
        jpeg = self.donors.jpegs(sample.meta.scene, sample.meta.sample_index)
        if jpeg is None:
            raise ValueError(f"scene {sample.meta.scene} has no donor scene in the plan")
        swapped = swap_images(packed, sample, jpeg, self.image_size, self.sequential)
        self.swapped.add(sample, packed, self._run("swapped", swapped.to(self.device)), obstacles)

    def result(self, model: PassMetrics, dataroot: Optional[Path], version: Optional[str]) -> AblationReport:
        """Both ablations' metrics and their gains against the model's ``model``."""
        blank = self.blank.result(dataroot, version)
        swapped = self.swapped.result(dataroot, version) if self.swapped is not None else None
        return AblationReport(swapped, blank, self.donors.plan,
                              camera_gain(model, swapped) if swapped is not None else None, camera_gain(model, blank))
