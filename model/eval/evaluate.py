"""Evaluation of a checkpoint on shards: the paper's metrics, as a JSON report and a printed table.

For every sample, in shard order (scenes in time order; the temporal state is carried within a
scene when the run trained scene-sequentially), the model runs in eval mode with the deterministic
image transform, and each metric takes the samples that have its labels:

- planning L2 / collision (``planning``; collision also needs ``motion``): :mod:`model.eval.metrics.planning`;
- occupancy mIoU / IoU (``occupancy``), over all voxels and inside ``mask_camera`` (samples with
  ``mask_camera``): :mod:`model.eval.metrics.occupancy`;
- 4D forecasting (``future_occupancy``) from the future Gaussians moved by their predicted flow:
  :mod:`model.eval.metrics.forecasting`;
- detection mAP / NDS (``detection``) through the devkit: against the dataroot's annotations when a
  dataroot is given, else against the shards' boxes (no bike-rack filter): :mod:`model.eval.metrics.detection`;
- map AP (``map``): :mod:`model.eval.metrics.map_ap`.

Predictions on a coarser grid than the labels are compared at the label resolution (each predicted
voxel covers its block of label voxels), so numbers are comparable across model grids.

Beside the model, the same samples score the input-free baselines of :mod:`model.eval.metrics.baselines`,
fitted on the training split's labels (``EvalConfig.baseline_data``): the per-voxel occupancy prior
(also as a forecast), Copy & Paste of the present labels (an oracle: it reads the current ground
truth), the per-command mean plan and constant velocity (which uses the ego's own past). The table
marks every model row that does not beat its prior.

The camera ablation (:mod:`model.eval.ablation`, ``EvalConfig.ablation``, on by default) runs the
same checkpoint on the same samples twice more, in the same loop: with each sample's images swapped
for another scene's, and with blank images; each pass carries its own temporal state and is scored
by the same accumulators (:class:`model.eval.scores.PassScores`). The decoded sample and its packed
labels serve all three passes; only the swapped pass reads its donor keyframe's sample once more.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
from tqdm import tqdm

from datatools.classes import OCC_NOISE
from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.supervision import OCC_UNKNOWN
from model.config import GaussianADConfig, config_from_dict
from model.data.loader import DataSource
from model.data.packed import PackedBatch, pack_samples
from model.eval.ablation import (
    CAMERA_GAIN_THRESHOLD,
    AblationPasses,
    AblationReport,
    DonorImages,
    DonorPlan,
    choose_donors,
    scene_index,
)
from model.eval.metrics.baselines import TrainingPriors, constant_velocity_plan, fit_training_priors
from model.eval.metrics.detection import DetectionResult
from model.eval.metrics.forecasting import ForecastAccumulator, ForecastResult
from model.eval.metrics.lifter_depth import LifterDepthResult
from model.eval.metrics.occupancy import OccupancyAccumulator, OccupancyResult
from model.eval.metrics.planning import BevGrid, PlanningAccumulator, PlanningResult, future_obstacles
from model.eval.scores import PassMetrics, PassScores, upsample_labels
from model.nn.gaussianad import build_model
from model.nn.output import ModelOutput
from model.nn.temporal import TemporalState
from model.train.checkpoint import load_checkpoint
from shards.manifest import MANIFEST_JSON, ShardManifest
from shards.reader import open_shards
from shards.remote import is_url, parent
from shards.sample import ShardSample

__all__ = ["EvalConfig", "EvalReport", "BaselineReport", "evaluate", "format_table", "upsample_labels",
           "write_report", "training_split_source"]


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    Attributes:
        checkpoint: a training checkpoint (its recorded config rebuilds the model).
        data: the shards.
        dataroot, version: the nuScenes-format dataroot for the devkit's detection GT (optional;
            ``version`` defaults to the manifest's source version).
        device: ``auto``, ``cpu`` or ``cuda``.
        max_samples: stop after this many samples (None: all).
        progress: show a progress bar.
        render: prediction-versus-truth pictures of the first ``render`` samples (0: none).
        render_dir: where those PNGs go (required when ``render`` > 0).
        baseline_data: the training split's shards the input-free baselines are fitted on (None: no
            baselines; see :func:`training_split_source`).
        ablation: run the camera ablation beside the model (:mod:`model.eval.ablation`).
        donor_data: the training split's shards, whose scenes lend their images when the evaluated
            split holds a single scene (None: ``baseline_data``).
    """

    checkpoint: Path
    data: DataSource
    dataroot: Optional[Path] = None
    version: Optional[str] = None
    device: str = "auto"
    max_samples: Optional[int] = None
    progress: bool = True
    render: int = 0
    render_dir: Optional[Path] = None
    baseline_data: Optional[DataSource] = None
    ablation: bool = True
    donor_data: Optional[DataSource] = None


@dataclass(frozen=True)
class BaselineReport:
    """The input-free baselines on the evaluated samples (None where no sample had the labels).

    Attributes:
        source: the training shards they were fitted on; num_train_occupancy / num_train_planning:
            training samples with those labels.
        occupancy_prior_all, occupancy_prior_camera: the per-voxel prior (all voxels, mask_camera).
        forecast_prior: the same prior as the forecast of every future step.
        forecast_copy_paste: the present labels as the forecast (oracle: reads the current GT).
        plan_command_mean: the mean training trajectory of the sample's driving command.
        plan_constant_velocity: constant velocity from the ego's own history (uses ego state).
    """

    source: str
    num_train_occupancy: int
    num_train_planning: int
    occupancy_prior_all: Optional[OccupancyResult]
    occupancy_prior_camera: Optional[OccupancyResult]
    forecast_prior: Optional[ForecastResult]
    forecast_copy_paste: Optional[ForecastResult]
    plan_command_mean: Optional[PlanningResult]
    plan_constant_velocity: Optional[PlanningResult]

    def to_dict(self) -> dict:
        def d(x):
            return None if x is None else x.to_dict()

        return {"source": self.source, "num_train_samples": {"occupancy": self.num_train_occupancy,
                                                             "planning": self.num_train_planning},
                "occupancy": {"prior": {"all": d(self.occupancy_prior_all),
                                        "camera_mask": d(self.occupancy_prior_camera)}},
                "forecasting": {"prior": d(self.forecast_prior), "copy_paste_oracle": d(self.forecast_copy_paste)},
                "planning": {"command_mean": d(self.plan_command_mean),
                             "constant_velocity_uses_ego_state": d(self.plan_constant_velocity)}}


@dataclass(frozen=True)
class EvalReport:
    """Every metric (see the ``to_dict`` methods of each result for the field meanings).

    Attributes:
        checkpoint, step: what was evaluated.
        num_samples: samples run through the model.
        planning, occupancy_all, occupancy_camera, forecasting, map: the results (None when no
            sample had the labels).
        detection: the devkit's mAP / NDS (None when no sample had boxes).
        counts: samples that had each metric's labels.
        baselines: the input-free baselines on the same samples (None without training labels).
        ablations: the camera ablation on the same samples (None when not asked for).
        lifter_depth: the lifter's depth and class against LiDAR (None without a lifter or
            ``camera_depth`` labels).
    """

    checkpoint: str
    step: int
    num_samples: int
    planning: Optional[Any]
    occupancy_all: Optional[Any]
    occupancy_camera: Optional[Any]
    forecasting: Optional[Any]
    detection: Optional[DetectionResult]
    map: Optional[Any]
    counts: dict[str, int]
    baselines: Optional[BaselineReport] = None
    ablations: Optional[AblationReport] = None
    lifter_depth: Optional[LifterDepthResult] = None

    @property
    def metrics(self) -> PassMetrics:
        """The model's metrics, as each ablation's are held."""
        return PassMetrics(self.planning, self.occupancy_all, self.occupancy_camera, self.forecasting,
                           self.detection, self.map, self.counts, self.lifter_depth)

    def to_dict(self) -> dict:
        def d(x):
            return None if x is None else x.to_dict()

        return _clean({"checkpoint": self.checkpoint, "step": self.step, "num_samples": self.num_samples,
                       **self.metrics.to_dict(), "baselines": d(self.baselines), "ablations": d(self.ablations)})


def _clean(x: Any) -> Any:
    """NaN -> None, so the report is strict JSON."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _device(pref: str) -> torch.device:
    if pref == "cpu" or (pref == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    return torch.device("cuda")


def _version(cfg: EvalConfig) -> str:
    if cfg.version:
        return cfg.version
    if cfg.data.source_version:
        return cfg.data.source_version
    found = sorted(p.name for p in Path(cfg.dataroot).iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    if len(found) != 1:
        raise DataError(f"cannot tell the dataroot's version (found {found}); pass --version", cfg.dataroot,
                        kind="missing_version")
    return found[0]


def evaluate(cfg: EvalConfig) -> EvalReport:
    """Run the checkpoint over the shards and compute every metric.

    Raises:
        DataError: bad checkpoint or shards, or shards whose grid differs from the model's label grid.
    """
    ck = load_checkpoint(cfg.checkpoint)
    model_cfg: GaussianADConfig = config_from_dict(ck.config["model"])
    sequential = bool(ck.config.get("train", {}).get("scene_sequential", False))
    device = _device(cfg.device)
    model = build_model(model_cfg).to(device)
    model.load_state_dict(ck.model)
    model.eval()
    label_grid = model_cfg.model.label_grid
    if cfg.data.grid is not None and cfg.data.grid != label_grid:
        raise DataError(f"shards' grid {cfg.data.grid.shape} differs from the model's label grid {label_grid.shape}",
                        cfg.data.description, kind="grid_mismatch")
    image_size = tuple(model_cfg.model.image_size)

    scores = PassScores(label_grid)
    base = None
    if cfg.baseline_data is not None:
        base = _Baselines(fit_training_priors(open_shards(list(cfg.baseline_data.urls))), scores.planning.bev)
    ablation = (AblationPasses(model, label_grid, _donor_images(cfg), device, image_size, sequential)
                if cfg.ablation else None)
    state: Optional[TemporalState] = None
    n = 0
    with torch.no_grad(), tqdm(desc="eval", unit="sample", disable=not cfg.progress) as bar:
        for sample in open_shards(list(cfg.data.urls)):
            if cfg.max_samples is not None and n >= cfg.max_samples:
                break
            packed = pack_samples([sample], image_size, None, sequential=sequential, grid=label_grid)
            batch = packed.to(device)
            out = model(batch, state if sequential else None)
            state = out.state
            n += 1
            bar.update(1)
            obstacles = _obstacles(sample, scores.planning.bev)
            scores.add(sample, packed, out, obstacles)
            if base is not None:
                base.add(sample, packed, obstacles)
            if ablation is not None:
                ablation.add(sample, packed, batch, obstacles)
            if n <= cfg.render:
                _render(cfg, sample, packed, out, label_grid, n)
    if n == 0:
        raise DataError("no sample to evaluate", cfg.data.description, kind="missing_shards")
    version = _version(cfg) if cfg.dataroot is not None else None
    metrics = scores.result(cfg.dataroot, version)
    return EvalReport(checkpoint=str(cfg.checkpoint), step=ck.step, num_samples=n, planning=metrics.planning,
                      occupancy_all=metrics.occupancy_all, occupancy_camera=metrics.occupancy_camera,
                      forecasting=metrics.forecasting, detection=metrics.detection, map=metrics.map,
                      counts=metrics.counts, lifter_depth=metrics.lifter_depth,
                      baselines=base.result(cfg.baseline_data.description) if base is not None else None,
                      ablations=ablation.result(metrics, cfg.dataroot, version) if ablation is not None else None)


def _donor_images(cfg: EvalConfig) -> DonorImages:
    """The swapped pass's donors (:func:`model.eval.ablation.choose_donors`) over the scenes of the
    evaluated shards, falling back to the training split's (``donor_data``, else ``baseline_data``)."""
    found = _manifest_file(cfg.data)
    if found is None:
        return DonorImages(DonorPlan({}, "", "no shard manifest: the scenes and their byte offsets are unknown"), {})
    index = scene_index(ShardManifest.load(found), parent(found), cfg.data.urls)
    train = cfg.donor_data if cfg.donor_data is not None else cfg.baseline_data
    train_file = _manifest_file(train) if train is not None else None
    fallback = scene_index(ShardManifest.load(train_file), parent(train_file), train.urls) if train_file else {}
    plan = choose_donors(list(index), list(fallback), "training split")
    return DonorImages(plan, {**fallback, **index})


def _obstacles(sample: ShardSample, bev: BevGrid) -> Optional[np.ndarray]:
    """The future occupancy of the sample's agents on the planning BEV grid, for the collision rate
    (None unless the sample has both planning and motion labels)."""
    sup = sample.supervision
    ag = sample.agents
    if not (sup.planning and sup.motion and ag is not None):
        return None
    return future_obstacles(ag.boxes, ag.det_label, ag.future, ag.future_valid.astype(bool), bev)


class _Baselines:
    """The baselines' accumulators over the evaluated samples (see :class:`BaselineReport`)."""

    def __init__(self, priors: TrainingPriors, bev: BevGrid) -> None:
        self.priors = priors
        self.occ_all, self.occ_cam = OccupancyAccumulator(), OccupancyAccumulator()
        self.n_occ = self.n_cam = self.n_plan = self.n_copy = 0
        self.fc_prior, self.fc_copy = ForecastAccumulator(), ForecastAccumulator()
        self.plan_mean, self.plan_cv = PlanningAccumulator(bev=bev), PlanningAccumulator(bev=bev)

    def add(self, sample: ShardSample, packed: PackedBatch, obstacles: Optional[np.ndarray]) -> None:
        """One evaluated sample: each baseline scores the labels the sample has."""
        sup = sample.supervision
        if sup.planning:
            self._add_plan(sample, obstacles)
        if sup.occupancy:
            self._add_occupancy(packed.occ_semantics[0].numpy(),
                                packed.mask_camera[0].numpy() if sup.mask_camera else None)
        if sup.future_occupancy:
            self._add_forecast(packed.occ_semantics[0].numpy() if sup.occupancy else None,
                               packed.future_semantics[0].numpy(), packed.future_valid[0].numpy())

    def _add_occupancy(self, gt: np.ndarray, mask: Optional[np.ndarray]) -> None:
        prior = self.priors.occupancy
        if prior is None:
            return
        _check_prior_shape(prior.labels, gt)
        self.occ_all.add(prior.labels, gt)
        self.n_occ += 1
        if mask is not None:
            self.occ_cam.add(prior.labels, gt, mask)
            self.n_cam += 1

    def _add_forecast(self, present: Optional[np.ndarray], future: np.ndarray, valid: np.ndarray) -> None:
        prior = self.priors.occupancy
        if prior is not None:
            _check_prior_shape(prior.labels, future[0])
            self.fc_prior.add(np.broadcast_to(prior.labels, future.shape), future, valid)
        if present is not None:
            # Unknown-class voxels (255) are pasted as 0, which the metrics count as empty.
            paste = np.where(present == OCC_UNKNOWN, OCC_NOISE, present)
            self.fc_copy.add(np.broadcast_to(paste, future.shape), future, valid)
            self.n_copy += 1

    def _add_plan(self, sample: ShardSample, obstacles: Optional[np.ndarray]) -> None:
        ego = sample.ego
        valid = ego.ego_future_valid.astype(bool)
        self.n_plan += 1
        if self.priors.planning is not None:
            self.plan_mean.add(self.priors.planning.plan(int(ego.command)), ego.ego_future, valid, obstacles)
        cv = constant_velocity_plan(sample.calib.ego_from_lidar[:2, 3], ego.ego_history,
                                    ego.ego_history_valid.astype(bool), ego.ego_velocity, len(valid))
        self.plan_cv.add(cv, ego.ego_future, valid, obstacles)

    def result(self, source: str) -> BaselineReport:
        p = self.priors
        has_prior = p.occupancy is not None
        return BaselineReport(
            source=source, num_train_occupancy=p.occupancy.num_samples if has_prior else 0,
            num_train_planning=int(p.planning.counts.sum()) if p.planning is not None else 0,
            occupancy_prior_all=self.occ_all.result() if self.n_occ else None,
            occupancy_prior_camera=self.occ_cam.result() if self.n_cam else None,
            forecast_prior=self.fc_prior.result() if has_prior and any(self.fc_prior.counts.values()) else None,
            forecast_copy_paste=self.fc_copy.result() if any(self.fc_copy.counts.values()) else None,
            plan_command_mean=self.plan_mean.result() if self.n_plan and p.planning is not None else None,
            plan_constant_velocity=self.plan_cv.result() if self.n_plan else None)


def _check_prior_shape(prior: np.ndarray, gt: np.ndarray) -> None:
    if prior.shape != gt.shape:
        raise DataError(f"the training labels' grid {prior.shape} differs from the evaluated labels' {gt.shape}",
                        kind="grid_mismatch")


def training_split_source(data: DataSource, split: str = "train") -> Optional[DataSource]:
    """The ``split`` shards of the manifest that describes ``data`` (its own manifest, or the one
    beside its first shard), or None when there is no manifest or it has no such split."""
    from model.data.loader import resolve_data_source

    file = _manifest_file(data)
    if file is None or split not in {s.name for s in ShardManifest.load(file).splits}:
        return None
    return resolve_data_source(None, str(file), split)


def _manifest_file(data: DataSource) -> Optional[str]:
    """The manifest that describes ``data`` (a path or a URL): its own manifest, or the one beside its first shard."""
    if data.manifest:
        return data.manifest
    if data.urls and not is_url(data.urls[0]):
        beside = Path(data.urls[0]).parent / MANIFEST_JSON
        if beside.is_file():
            return str(beside)
    return None


def _render(cfg: EvalConfig, sample: ShardSample, packed: PackedBatch, out: ModelOutput, grid: GridSpec,
            index: int) -> Path:
    """One prediction-versus-truth picture (``datatools.viz.compare``), captioned with its own metrics."""
    from datatools.viz.compare import PredictionPair, render_prediction
    from datatools.viz.image_io import write_png
    from datatools.viz.sample import boxes_from_array
    from model.eval.metrics.occupancy import occupancy_metrics

    if cfg.render_dir is None:
        raise ValueError("EvalConfig.render needs render_dir")
    sup = sample.supervision
    occ_pred = upsample_labels(out.occupancy[0].cpu().numpy(), grid.shape).astype(np.uint8)
    occ_true = packed.occ_semantics[0].numpy() if sup.occupancy else None
    captions = {}
    if occ_true is not None:
        r = occupancy_metrics(occ_pred, occ_true)
        captions["occupancy"] = f"this sample: mIoU {_f(r.miou, 100.0)} %  IoU {_f(r.iou, 100.0)} %"
    plan_true = packed.ego_future[0].numpy() if sup.planning else None
    if plan_true is not None:
        valid = packed.ego_future_mask[0].numpy()
        err = np.linalg.norm(out.waypoints[0, :, :2].cpu().numpy() - plan_true[:, :2], axis=1)
        captions["plan"] = "L2 per waypoint (m): " + " ".join(f"{e:.2f}" if v else "-" for e, v in zip(err, valid))
    ag = sample.agents if sup.detection else None
    future_pred = (upsample_labels(out.future_occupancy[0].cpu().numpy(), grid.shape).astype(np.uint8)
                   if out.future_occupancy is not None and sup.future_occupancy else None)
    pair = PredictionPair(
        token=sample.meta.token, grid=grid, occ_pred=occ_pred, occ_true=occ_true,
        occ_mask=packed.mask_camera[0].numpy() if sup.mask_camera else None,
        boxes_pred=boxes_from_array(out.boxes.boxes[0].cpu().numpy()) if ag is not None else None,
        boxes_true=boxes_from_array(ag.boxes) if ag is not None else None,
        box_scores=out.boxes.scores[0].cpu().numpy() if ag is not None else None,
        plan_pred=out.waypoints[0].cpu().numpy() if plan_true is not None else None, plan_true=plan_true,
        plan_valid=packed.ego_future_mask[0].numpy() if plan_true is not None else None,
        command=int(packed.command[0]) if plan_true is not None else -1,
        future_pred=future_pred, future_true=packed.future_semantics[0].numpy() if future_pred is not None else None,
        future_valid=packed.future_valid[0].numpy() if future_pred is not None else None, captions=captions)
    return write_png(Path(cfg.render_dir) / f"{index:03d}-{sample.meta.token}.png", render_prediction(pair))


def write_report(report: EvalReport, path: Path) -> None:
    """Write the report as strict JSON (NaN as null), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(report.to_dict(), indent=1, allow_nan=False))
    tmp.replace(path)


def _f(x: Optional[float], scale: float = 1.0, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


_BELOW = "  << not above the prior"


def _rows(name: str, tables: tuple, columns: tuple[str, ...], flag: str = "") -> list[str]:
    """A result's block of the table: its name, then one line per ``(label, {column: value}, scale)``."""
    lines = [f"  {name}{flag}"]
    for label, table, scale in tables:
        lines.append(f"    {label:<24}" + "".join(f"{_f(table[k], scale):>8}" for k in columns))
    return lines


_PLAN_COLUMNS = ("1s", "2s", "3s", "avg")
_FORECAST_COLUMNS = ("1s", "2s", "3s", "mean")


def _plan_rows(p: PlanningResult, name: str, flag: str = "") -> list[str]:
    return _rows(name, (("L2 (m) prefix_mean", p.l2_prefix_mean, 1.0), ("L2 (m) at_time", p.l2_at_time, 1.0),
                        ("collision (%) prefix_mean", p.collision_prefix_mean, 100.0),
                        ("collision (%) at_time", p.collision_at_time, 100.0)), _PLAN_COLUMNS, flag)


def _forecast_rows(fc: ForecastResult, name: str, flag: str = "") -> list[str]:
    return _rows(name, (("mIoU (%)", fc.miou, 100.0), ("IoU (%)", fc.iou, 100.0)), _FORECAST_COLUMNS, flag)


def _section(title: str, columns: tuple[str, ...], rows: Callable[..., list[str]], model: Any, below: bool,
             baselines: tuple[tuple[str, Any], ...]) -> list[str]:
    """A per-horizon block: the header, the model's rows (marked when ``below`` its prior), then
    each further ``(name, result)`` that has a result: the camera ablations, then the baselines."""
    lines = [f"{title:<28}" + "".join(f"{c:>8}" for c in columns)]
    lines += rows(model, "model", _BELOW if below else "")
    for name, result in baselines:
        if result is not None:
            lines += rows(result, name)
    return lines


def _not_above(model: Optional[float], prior: Optional[float], lower_is_better: bool = False) -> bool:
    """True when both are finite and the model does not beat the prior."""
    if model is None or prior is None or not (math.isfinite(model) and math.isfinite(prior)):
        return False
    return model >= prior if lower_is_better else model <= prior


_NOT_USING = "  << not using its cameras"


def _ablation_rows(report: EvalReport) -> tuple[tuple[str, PassMetrics], ...]:
    """The ablated passes that ran, by their table name."""
    a = report.ablations
    if a is None:
        return ()
    return ((("swapped images", a.swapped),) if a.swapped is not None else ()) + (("blank images", a.blank),)


def _occupancy_line(label: str, occ: OccupancyResult, flag: str = "") -> str:
    return f"{label:<28}mIoU {_f(occ.miou, 100.0):>6} %   IoU {_f(occ.iou, 100.0):>6} %" + flag


def _gain(x: Optional[float], scale: float = 100.0) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x * scale:+.2f}"


_GAIN_COLUMNS = ("occ IoU", "occ mIoU", "fc IoU", "fc mIoU", "det mAP", "plan L2")


def _camera_gain_rows(a: AblationReport) -> list[str]:
    """The block that says what the cameras gave: the model minus each ablation, in points (plan L2
    in metres, the ablation minus the model), and the verdict on the swapped images."""
    lines = [f"{'what the cameras gave':<28}" + "".join(f"{c:>10}" for c in _GAIN_COLUMNS),
             "  (model minus ablation, points; plan L2: ablation minus model, m; positive = the cameras helped)"]
    for name, g in (("swapped images", a.swapped_gain), ("blank images", a.blank_gain)):
        if g is None:
            lines.append(f"  {name:<26}not run: {a.donors.missing}")
            continue
        values = (_gain(g.occupancy_iou), _gain(g.occupancy_miou), _gain(g.forecast_iou_mean),
                  _gain(g.forecast_miou_mean), _gain(g.detection_map), _gain(g.plan_l2_prefix_mean_avg, 1.0))
        lines.append(f"  {name:<26}" + "".join(f"{v:>10}" for v in values))
    if a.not_using_cameras:
        lines.append(f"  {_NOT_USING.strip()}: swapped images within {CAMERA_GAIN_THRESHOLD * 100:.1f} "
                     "points of the real ones (occupancy IoU and mIoU)")
    return lines


def format_table(report: EvalReport) -> str:
    """A plain-text table of the headline numbers (percent for rates, IoUs and APs; metres for L2),
    with the camera ablation's rows (swapped images, blank images) under each model row, then the
    input-free baselines; a model row that does not beat its prior (IoU or mIoU; forecast mean IoU
    or mIoU; plan L2 prefix_mean avg) is marked, and so is a model that does not use its cameras.
    The last block says what the cameras gave (:class:`model.eval.ablation.CameraGain`)."""
    b = report.baselines
    ablated = _ablation_rows(report)
    not_using = report.ablations is not None and bool(report.ablations.not_using_cameras)
    lines = [f"checkpoint {report.checkpoint} (step {report.step}), {report.num_samples} samples"]
    if b is not None:
        lines.append(f"baselines fitted on {b.num_train_occupancy} occupancy / {b.num_train_planning} planning "
                     f"training samples ({b.source})")
    if report.ablations is not None and report.ablations.donors.source:
        lines.append(f"swapped images from another scene of the {report.ablations.donors.source}")
    p = report.planning
    if p is not None:
        mean = b.plan_command_mean if b is not None else None
        below = mean is not None and _not_above(p.l2_prefix_mean["avg"], mean.l2_prefix_mean["avg"], True)
        lines += _section("planning", _PLAN_COLUMNS, _plan_rows, p, below,
                          tuple((name, m.planning) for name, m in ablated)
                          + (("prior: per-command mean trajectory", mean),
                             ("constant velocity (uses ego state)", b.plan_constant_velocity if b is not None else None)))
    for label, field, occ, prior in (("occupancy (all voxels)", "occupancy_all", report.occupancy_all,
                                      b.occupancy_prior_all if b is not None else None),
                                     ("occupancy (mask_camera)", "occupancy_camera", report.occupancy_camera,
                                      b.occupancy_prior_camera if b is not None else None)):
        if occ is not None:
            below = prior is not None and (_not_above(occ.iou, prior.iou) or _not_above(occ.miou, prior.miou))
            lines.append(_occupancy_line(label, occ, _BELOW if below else ""))
            for name, m in ablated:
                if getattr(m, field) is not None:
                    flag = _NOT_USING if not_using and name == "swapped images" and field == "occupancy_all" else ""
                    lines.append(_occupancy_line(f"  {name}", getattr(m, field), flag))
            if prior is not None:
                lines.append(_occupancy_line("  prior: per-voxel class", prior))
    fc = report.forecasting
    if fc is not None:
        prior = b.forecast_prior if b is not None else None
        below = prior is not None and (_not_above(fc.iou["mean"], prior.iou["mean"])
                                       or _not_above(fc.miou["mean"], prior.miou["mean"]))
        lines += _section("4D forecasting", _FORECAST_COLUMNS, _forecast_rows, fc, below,
                          tuple((name, m.forecasting) for name, m in ablated)
                          + (("prior: per-voxel class", prior),
                             ("Copy&Paste of the present labels (oracle)",
                              b.forecast_copy_paste if b is not None else None)))
    d = report.detection
    if d is not None:
        lines.append(f"{'detection (' + d.gt_source + ' GT)':<28}mAP {_f(d.map, 100.0)} %   NDS {_f(d.nds, 100.0)} %")
        lines += [f"  {name:<26}mAP {_f(m.detection.map, 100.0)} %   NDS {_f(m.detection.nds, 100.0)} %"
                  for name, m in ablated if m.detection is not None]
    m = report.map
    if m is not None:
        lines.append(f"{'map AP (Chamfer)':<28}" + "  ".join(f"{c} {_f(v, 100.0)}" for c, v in m.class_ap.items())
                     + f"   mAP {_f(m.map, 100.0)} %")
        lines += [f"  {name:<26}mAP {_f(a.map.map, 100.0)} %" for name, a in ablated if a.map is not None]
    if report.lifter_depth is not None:
        lines += _lifter_rows(report.lifter_depth)
    if report.ablations is not None:
        lines += _camera_gain_rows(report.ablations)
    return "\n".join(lines)


def _lifter_rows(r: LifterDepthResult) -> list[str]:
    """The lifter against LiDAR: overall, then per class of the cells' nearest points."""
    lines = [f"{'lifter vs LiDAR':<28}{r.cells} cells, median depth error {_f(r.median_error_m)} m"]
    lines += [f"  {name:<26}{c.cells:>7} cells  class {_f(c.class_accuracy, 100.0, 1)} %  "
              f"depth error {_f(c.median_error_m)} m ({_f(c.median_relative_error, 100.0, 1)} %)"
              for name, c in r.per_class.items()]
    return lines
