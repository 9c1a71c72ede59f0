"""`gaussianad-data build-occ`: semantic occupancy labels (and the label groups beside them) for a
nuScenes-format dataset, one parallel, resumable task per scene."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from cli.errors import EXIT_DATA, handle_errors
from cli.overrides import key_values
from datatools.config_io import apply_overrides
from labels.config import MODES, OccConfig

_OCC = OccConfig()
"""The generator's defaults, for the help texts."""

Mode = Enum("Mode", {mode: mode for mode in MODES}, type=str)
"""``--mode``: the values of :data:`labels.config.MODES` (a light import, unlike the executors' and the
scene task's modules, whose choices below are copied and kept in step by a test)."""


class Executor(str, Enum):
    """``--executor``: the values of ``labels.executors.EXECUTORS``."""

    process = "process"
    ray = "ray"


class Export(str, Enum):
    """``--export``: the values of ``labels.scene_task.EXPORTS``."""

    surroundocc = "surroundocc"
    occ3d = "occ3d"


_FLAGS = {"split": "--split", "scenes": "--scenes", "workers": "--workers", "executor": "--executor",
          "ray_address": "--ray-address", "exports": "--export", "keyframe_limit": "--keyframe-limit",
          "extras": "--extras/--no-extras", "strict": "--strict"}
"""The flag of each ``labels.build.BuildOptions`` field, to name it in a usage error."""


def _scene_list(values: Optional[list[str]]) -> Optional[list[str]]:
    """``--scenes a --scenes b`` and ``--scenes a,b`` alike -> names, order kept, duplicates dropped."""
    if not values:
        return None
    out: list[str] = []
    for v in values:
        for name in (p.strip() for p in v.split(",")):
            if name and name not in out:
                out.append(name)
    return out or None


def build_occ(
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes-format dataroot (holds <version>/, samples/, sweeps/)."),
    version: str = typer.Option(..., "--version", help="Table folder, e.g. v1.0-trainval, v1.0-mini, v1.0-synth."),
    out: Path = typer.Option(..., "--out", help="Label store to write (created; finished scenes are kept)."),
    split: Optional[str] = typer.Option(None, "--split", help="Devkit split (train, val, mini_train, ...) or a key "
                                        "of <version>/splits.json."),
    scenes: Optional[list[str]] = typer.Option(None, "--scenes", help="Scene names (repeat or comma-separate)."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Parallel scene tasks (default: all "
                                          "cores)."),
    executor: Executor = typer.Option(Executor.process, "--executor", help="process (local pool) or ray."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster to join (default: start a "
                                              "local one)."),
    mode: Mode = typer.Option(Mode.default, "--mode", help="default (mesh once per scene) or faithful (SurroundOcc's "
                              "Poisson per keyframe)."),
    export: Optional[list[Export]] = typer.Option(None, "--export", help="Extra output format (repeatable)."),
    strict: bool = typer.Option(False, "--strict", help="Exit non-zero when any problem is met."),
    semantic_max_distance: Optional[float] = typer.Option(
        None, "--semantic-max-distance",
        help=f"Reach (m) of the nearest-labelled-point rule at the ego (default {_OCC.semantic_max_distance}): an "
        "occupied voxel takes the class of the nearest labelled point within it, plus "
        f"{_OCC.semantic_reach_per_metre} m per metre of range for the static map (object points keep it); voxels "
        "no point reaches take their neighbours' class along the surface (semantic_propagate), or 0 without it."),
    keyframe_limit: Optional[int] = typer.Option(None, "--keyframe-limit", help="Only the first N keyframes of "
                                                 "each scene (quick looks)."),
    extras: bool = typer.Option(True, "--extras/--no-extras", help="Also build the label groups beside occupancy "
                                "(visibility masks, flow, future, trajectories, agents, map)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar over keyframes."),
    settings: Optional[list[str]] = typer.Option(None, "--set", help="A generator setting KEY=VALUE (repeatable), "
                                                 "keys as in the manifest's config, e.g. heights.recover=false, "
                                                 "box_scale=1.2, grid=occ3d (Occ3D-nuScenes' 0.4 m grid); applied "
                                                 "after --mode and --semantic-max-distance."),
) -> None:
    """Build SurroundOcc-quality semantic occupancy labels from multi-frame LiDAR and boxes."""
    from labels.build import BuildOptionError, BuildOptions
    from labels.build import build_occ as run

    if not dataroot.is_dir():
        raise typer.BadParameter(f"dataroot {dataroot} is not a folder", param_hint="--dataroot")
    if out.exists() and not out.is_dir():
        raise typer.BadParameter(f"{out} exists and is not a folder", param_hint="--out")
    try:
        options = BuildOptions(split=split, scenes=_scene_list(scenes), workers=workers,
                               executor=executor.value, ray_address=ray_address,
                               exports=tuple(e.value for e in export or ()), keyframe_limit=keyframe_limit,
                               extras=extras, strict=strict)
    except BuildOptionError as exc:
        raise typer.BadParameter(exc.reason, param_hint=_FLAGS.get(exc.field, exc.field)) from None
    if ray_address and workers is not None:
        typer.echo(f"note: --workers {workers} is ignored with --ray-address: the cluster runs one scene per CPU it "
                   "has", err=True)
    changes: dict[str, object] = {"mode": mode.value}
    if semantic_max_distance is not None:
        changes["semantic_max_distance"] = semantic_max_distance
    changes.update(key_values(settings or (), param_hint="--set"))
    try:
        config = apply_overrides(OccConfig(), changes, what="label config")
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    with handle_errors(RuntimeError):  # RuntimeError: the ray executor without Ray installed
        try:
            summary = run(config, dataroot, version, out, options, progress=progress)
        except BuildOptionError as exc:  # an export the settings cannot give (occ3d off Occ3D's grid)
            raise typer.BadParameter(exc.reason, param_hint=_FLAGS.get(exc.field, exc.field)) from None
    typer.echo(str(summary))
    if not summary.ok:
        raise typer.Exit(EXIT_DATA)
