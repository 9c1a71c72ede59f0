"""`gaussianad-data synth`: write a synthetic nuScenes-format dataroot from the analytic town."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import typer

from cli.errors import handle_errors


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 400x225, got {text!r}") from None
    return w, h


def _parse_scenes(text: str, scenes: int) -> tuple[int, ...]:
    """Comma-separated scene indices or names (``synth-0003``) -> indices."""
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part.isdigit():
            out.append(int(part))
        elif part.startswith("synth-") and part[6:].isdigit():
            out.append(int(part[6:]))
        else:
            raise typer.BadParameter(f"expected scene indices or names like synth-0001, got {part!r}")
    bad = [i for i in out if not 0 <= i < scenes]
    if bad:
        raise typer.BadParameter(f"scene index {bad[0]} out of range 0..{scenes - 1}")
    return tuple(sorted(set(out)))


def synth(
    out: Path = typer.Option(..., "--out", help="Dataroot folder to write (created; must be empty unless --force)."),
    scenes: Optional[int] = typer.Option(None, help="Number of scenes (default 2; bench preset 1)."),
    samples: Optional[int] = typer.Option(None, help="Keyframes (2 Hz) per scene (default 6; bench preset 40)."),
    seed: int = typer.Option(0, help="Everything is a deterministic function of the seed."),
    sweeps_per_keyframe: Optional[int] = typer.Option(None, help="LiDAR sweeps between keyframes (default 9)."),
    image_size: str = typer.Option("400x225", help="Camera image WIDTHxHEIGHT (intrinsics scale from 1600x900)."),
    no_lidarseg_scenes: str = typer.Option("", help="Scenes written without lidarseg: indices or names, comma-separated."),
    turn_scenes: Optional[str] = typer.Option(None, help="Scenes whose ego turns (default: every odd index)."),
    val_scenes: Optional[int] = typer.Option(None, help="The last N scenes form the val split (default 1 when there "
                                             "are several scenes)."),
    nuscenes_sized: bool = typer.Option(False, "--nuscenes-sized", help="Benchmark preset: one scene of 40 keyframes, "
                                        "9 sweeps between them, about 35k points a sweep, with a turn."),
    cameras: bool = typer.Option(True, "--cameras/--no-cameras", help="Render the six camera images."),
    truth: bool = typer.Option(True, "--truth/--no-truth", help="Write the analytic truth (truth/ beside the "
                               "tables)."),
    force: bool = typer.Option(False, "--force", help="Replace a previous synthetic dataroot in --out."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar over LiDAR scans."),
) -> None:
    """Write a small but format-exact nuScenes dataroot (LiDAR, lidarseg, cameras, boxes, map) and its truth."""
    from datatools.synth import NUSCENES_SIZED, SynthConfig, generate

    base = NUSCENES_SIZED if nuscenes_sized else SynthConfig()
    n_scenes = scenes if scenes is not None else base.scenes
    if n_scenes < 1:
        raise typer.BadParameter("--scenes must be >= 1")
    changes: dict = {"scenes": n_scenes, "seed": seed, "image_size": _parse_size(image_size),
                     "no_lidarseg_scenes": _parse_scenes(no_lidarseg_scenes, n_scenes),
                     "cameras": cameras, "truth": truth}
    if samples is not None:
        changes["samples"] = samples
    if sweeps_per_keyframe is not None:
        changes["sweeps_per_keyframe"] = sweeps_per_keyframe
    if turn_scenes is not None:
        changes["turn_scenes"] = _parse_scenes(turn_scenes, n_scenes)
    elif base.turn_scenes is not None and any(i >= n_scenes for i in base.turn_scenes):
        changes["turn_scenes"] = None
    if base.val_scenes is not None and base.val_scenes >= n_scenes:
        changes["val_scenes"] = None
    if val_scenes is not None:
        changes["val_scenes"] = val_scenes
    try:
        config = dataclasses.replace(base, **changes)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    with handle_errors():
        summary = generate(config, out, overwrite=force, progress=progress)
    typer.echo(str(summary))
