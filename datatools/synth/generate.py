"""The generator driver: world -> sensors -> nuScenes dataroot, map, splits and analytic truth.

Output layout (``out`` is the dataroot)::

    out/<version>/*.json                 the 13 tables (+ lidarseg.json, splits.json)
    out/samples/LIDAR_TOP/*.pcd.bin      keyframe scans     (5 x float32: x, y, z, intensity, ring)
    out/sweeps/LIDAR_TOP/*.pcd.bin       the sweeps between keyframes
    out/samples/CAM_*/*.jpg              keyframe images
    out/lidarseg/<version>/<sd_token>_lidarseg.bin     uint8 lidarseg index per point
    out/maps/<token>.png                 raster drivable area (0.1 m/px)
    out/maps/expansion/<location>.json   vector map (NuScenesMap)
    out/synth_splits.json                {"train": [...], "val": [...]} (mini_train / mini_val for v1.0-mini)
    out/truth/<scene>/<sample>.npz       analytic occupancy (semantics, flow) per keyframe
    out/truth/world.json                 the analytic description (poses, agents, map elements)
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from datatools.atomic_io import write_npz_atomic
from datatools.boxes import points_in_boxes_mask
from datatools.errors import DataError
from datatools.geometry import make_transform, transform_points, yaw_to_matrix
from datatools.splits import version_split_pair
from datatools.synth.cameras import CAMERAS, render
from datatools.synth.config import SynthConfig
from datatools.synth.lidar import LidarScan, ego_from_lidar, scan
from datatools.synth.mapgen import MapGeometry, build_map, write_map_expansion, write_raster
from datatools.synth.summary import SynthSummary
from datatools.synth.truth import truth_occupancy
from datatools.synth.world import SceneWorld, World, build_world
from datatools.synth.writer import NuScenesTables, pose_record

__all__ = ["generate", "annotated_keyframes", "OUTPUTS"]

OUTPUTS = ("samples", "sweeps", "maps", "lidarseg", "truth", "synth_splits.json")
"""Top-level entries of a dataroot besides the version folder (what ``overwrite`` replaces)."""


def annotated_keyframes(hits: np.ndarray) -> np.ndarray:
    """Which agents are annotated at which keyframe, from their LiDAR hits.

    Like nuScenes, an object is annotated while it is observed: from the first to the last keyframe
    at which its keyframe scan has at least one point on it, including the keyframes in between
    (where it may be fully occluded, so a few annotations have ``num_lidar_pts == 0``).

    Args:
        hits: ``(A, K)`` int points on each agent in each keyframe scan.
    Returns:
        ``(A, K)`` bool.
    """
    out = np.zeros(hits.shape, bool)
    for i, row in enumerate(hits):
        k = np.flatnonzero(row > 0)
        if len(k):
            out[i, k[0]:k[-1] + 1] = True
    return out


def _prepare_out(out: Path, config: SynthConfig, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise DataError("output path exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise DataError("output folder is not empty (pass overwrite to replace a previous dataroot)", out)
        for name in (config.version, *OUTPUTS):
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def generate(config: SynthConfig, out: Path, overwrite: bool = False, progress: bool = True) -> SynthSummary:
    """Generate the synthetic dataroot of ``config`` into ``out``.

    Args:
        config: what to generate.
        out: the dataroot folder (created; must be empty unless ``overwrite``).
        overwrite: replace a previous dataroot's files in ``out``.
        progress: show a tqdm progress bar over LiDAR scans.
    Returns:
        :class:`SynthSummary`.
    Raises:
        DataError: ``out`` is a file, or a non-empty folder without ``overwrite``.
    """
    start = time.time()
    out = Path(out)
    _prepare_out(out, config, overwrite)
    world = build_world(config)
    tables = NuScenesTables(config.seed)
    seed = config.seed
    version = config.version
    geom = _recorded_map(build_map(world.town), world)
    map_token = tables.token("map/town")
    write_map_expansion(geom, world.town, out / "maps" / "expansion" / f"{config.location}.json", seed)
    write_raster(geom, world.town, out / "maps" / f"{map_token}.png")
    sensors = {}
    for channel, modality in [("LIDAR_TOP", "lidar")] + [(c.channel, "camera") for c in CAMERAS]:
        sensors[channel] = tables.add("sensor", {"token": tables.token(f"sensor/{channel}"), "channel": channel,
                                                 "modality": modality})["token"]
    counts = {"points": 0, "boxes": 0, "images": 0, "lidarseg": 0, "keyframes": 0, "sweeps": 0}
    total_scans = sum(config.scans_per_scene for _ in world.scenes)
    bar = tqdm(total=total_scans, desc="synth", unit="scan", disable=not progress)
    log_tokens = []
    description_scenes = []
    for scene in world.scenes:
        token, annotated = _write_scene(world, scene, tables, sensors, out, counts, bar)
        log_tokens.append(token)
        description_scenes.append(_describe_scene(world, scene, tables, annotated))
    bar.close()
    tables.add("map", {"token": map_token, "log_tokens": log_tokens, "category": "semantic_prior",
                       "filename": f"maps/{map_token}.png"})
    tables.write(out / version)
    n_val = config.num_val_scenes
    names = [s.name for s in world.scenes]
    pair = version_split_pair(version)  # train / val; mini_train / mini_val for a world named v1.0-mini
    splits = {pair.train: names[:len(names) - n_val], pair.eval: names[len(names) - n_val:]}
    (out / "synth_splits.json").write_text(json.dumps(splits, indent=1))
    (out / version / "splits.json").write_text(json.dumps(splits, indent=1))
    if config.truth:
        (out / "truth").mkdir(exist_ok=True)
        doc = {"seed": seed, "version": version, "location": config.location,
               "grid": config.truth_grid.to_dict(), "road_z": world.town.road_z, "grade_deg": config.grade_deg,
               "global_from_level": world.global_from_level().tolist(),
               "global_from_town": world.town.global_from_town().tolist(),
               "scenes": description_scenes, "map": _describe_map(geom)}
        (out / "truth" / "world.json").write_text(json.dumps(doc, indent=1))
    nbytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return SynthSummary(out, version, len(world.scenes), counts["keyframes"], counts["sweeps"], counts["points"],
                        counts["boxes"], len(tables.tables["instance"]), counts["images"], counts["lidarseg"],
                        nbytes, time.time() - start)


def _write_scene(world: World, scene: SceneWorld, tables: NuScenesTables, sensors: dict, out: Path,
                 counts: dict, bar: tqdm) -> tuple[str, np.ndarray]:
    """Write one scene's records and files; returns its log token and the annotation mask ``(A, K)``."""
    config = world.config
    seed, name = config.seed, scene.name
    tok = tables.token
    log_token = tok(f"log/{name}")
    logfile = f"n000-synth-seed{seed}-{scene.index:04d}"
    tables.add("log", {"token": log_token, "logfile": logfile, "vehicle": "n000", "date_captured": "2018-08-01",
                       "location": config.location})
    calib = {}
    for channel in sensors:
        if channel == "LIDAR_TOP":
            t, r = pose_record(ego_from_lidar())
            k: list = []
        else:
            cam = next(c for c in CAMERAS if c.channel == channel)
            t, r = pose_record(cam.ego_from_cam())
            k = cam.intrinsic(*config.image_size).tolist()
        calib[channel] = tables.add("calibrated_sensor", {
            "token": tok(f"calibrated_sensor/{name}/{channel}"), "sensor_token": sensors[channel],
            "translation": t, "rotation": r, "camera_intrinsic": k})["token"]
    key_ts = scene.keyframe_timestamps()
    sample_tokens = [tok(f"sample/{name}/{k}") for k in range(scene.samples)]
    for k, ts in enumerate(key_ts):
        tables.add("sample", {"token": sample_tokens[k], "timestamp": int(ts),
                              "prev": sample_tokens[k - 1] if k > 0 else "",
                              "next": sample_tokens[k + 1] if k + 1 < scene.samples else "",
                              "scene_token": scene.token})
    tables.add("scene", {"token": scene.token, "log_token": log_token, "nbr_samples": scene.samples,
                         "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                         "name": name, "description": _scene_text(scene)})
    scan_ts = scene.scan_timestamps()
    m = scene.sweeps_per_keyframe + 1
    # Keyframe scans first: they decide which agents are annotated where (and so the annotation links).
    key_scans = {j: scan(world, scene, int(scan_ts[j]), _scan_rng(config.seed, scene, j))
                 for j in range(0, len(scan_ts), m)}
    hits = np.stack([key_scans[j].hits_per_owner for j in sorted(key_scans)], axis=1)
    annotated = annotated_keyframes(hits.reshape(len(scene.agents), scene.samples))  # (A, K)
    ann_tokens = [[tok(f"sample_annotation/{name}/{a.name}/{k}") if annotated[i, k] else ""
                   for k in range(scene.samples)] for i, a in enumerate(scene.agents)]
    lidar_tokens = [tok(f"sample_data/{name}/LIDAR_TOP/{j}") for j in range(len(scan_ts))]
    cam_tokens = {c.channel: [tok(f"sample_data/{name}/{c.channel}/{k}") for k in range(scene.samples)]
                  for c in CAMERAS}
    for j, ts in enumerate(scan_ts):
        key = j % m == 0 and j // m < scene.samples
        k = min(j // m + (0 if key else 1), scene.samples - 1)  # trailing sweeps: the last sample
        sc = key_scans.pop(j) if key else scan(world, scene, int(ts), _scan_rng(seed, scene, j))
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{int(ts)}.pcd.bin"
        (out / filename).parent.mkdir(parents=True, exist_ok=True)
        sc.points.tofile(out / filename)
        sd_token = lidar_tokens[j]
        _add_sample_data(tables, sd_token, sample_tokens[k], calib["LIDAR_TOP"], int(ts), "pcd", key, 0, 0,
                         filename, lidar_tokens[j - 1] if j > 0 else "",
                         lidar_tokens[j + 1] if j + 1 < len(scan_ts) else "",
                         world.recorded_ego_pose(scene, int(ts)))
        counts["points"] += len(sc.points)
        if key:
            counts["keyframes"] += 1
            _write_keyframe(world, scene, k, sc, sd_token, sample_tokens, ann_tokens, annotated, cam_tokens,
                            calib, logfile, tables, out, counts)
        else:
            counts["sweeps"] += 1
        bar.update(1)
    for i, a in enumerate(scene.agents):
        ks = np.flatnonzero(annotated[i])
        if len(ks):
            tables.add("instance", {"token": a.instance_token, "category_token": tables.category_token(a.category),
                                    "nbr_annotations": int(len(ks)),
                                    "first_annotation_token": ann_tokens[i][ks[0]],
                                    "last_annotation_token": ann_tokens[i][ks[-1]]})
    return log_token, annotated


def _scan_rng(seed: int, scene: SceneWorld, j: int) -> np.random.Generator:
    """The noise generator of scan ``j`` of ``scene``: independent of the order scans are made in."""
    return np.random.default_rng([seed, 2, scene.index, j])


def _add_sample_data(tables: NuScenesTables, token: str, sample_token: str, calib_token: str, ts: int, fmt: str,
                     key: bool, width: int, height: int, filename: str, prev: str, nxt: str,
                     global_from_ego: np.ndarray) -> None:
    t, r = pose_record(global_from_ego)
    t[2] = 0.0  # nuScenes ego poses carry no height
    tables.add("ego_pose", {"token": token, "timestamp": ts, "rotation": r, "translation": t})
    tables.add("sample_data", {"token": token, "sample_token": sample_token, "ego_pose_token": token,
                               "calibrated_sensor_token": calib_token, "timestamp": ts, "fileformat": fmt,
                               "is_key_frame": key, "height": height, "width": width, "filename": filename,
                               "prev": prev, "next": nxt})


def _write_keyframe(world: World, scene: SceneWorld, k: int, sc: LidarScan, sd_token: str, sample_tokens: list,
                    ann_tokens: list, annotated: np.ndarray, cam_tokens: dict, calib: dict, logfile: str,
                    tables: NuScenesTables, out: Path, counts: dict) -> None:
    config = world.config
    ts = int(sc.timestamp)
    if scene.lidarseg:
        rel = f"lidarseg/{config.version}/{sd_token}_lidarseg.bin"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        sc.label.astype(np.uint8).tofile(out / rel)
        tables.lidarseg.append({"token": sd_token, "sample_data_token": sd_token, "filename": rel})
        counts["lidarseg"] += 1
    visible = np.zeros(len(scene.agents), np.int64)
    unoccluded = np.zeros(len(scene.agents), np.int64)
    if config.cameras:
        w, h = config.image_size
        for cam in CAMERAS:
            r = render(world, scene, cam, ts, config.image_size)
            filename = f"samples/{cam.channel}/{logfile}__{cam.channel}__{r.timestamp}.jpg"
            (out / filename).parent.mkdir(parents=True, exist_ok=True)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            (out / filename).write_bytes(buf.tobytes())
            toks = cam_tokens[cam.channel]
            _add_sample_data(tables, toks[k], sample_tokens[k], calib[cam.channel], r.timestamp, "jpg", True, w, h,
                             filename, toks[k - 1] if k > 0 else "", toks[k + 1] if k + 1 < scene.samples else "",
                             world.recorded_ego_pose(scene, r.timestamp))
            visible += r.visible
            unoccluded += r.unoccluded
            counts["images"] += 1
    else:
        visible = sc.hits_per_owner
        unoccluded = np.maximum(sc.hits_per_owner, 1)
    points_global = transform_points(sc.global_from_lidar, sc.points[:, :3].astype(np.float64))
    t = scene.seconds(ts)
    ego_height = float(world.true_ego_pose(scene, ts)[2, 3])
    for i, a in enumerate(scene.agents):
        if not annotated[i, k]:
            continue
        centre = a.center_at(np.array([t]))[0]
        inside = points_in_boxes_mask(points_global, centre[None], np.array([a.size]), np.array([a.yaw]))[:, 0]
        frac = visible[i] / unoccluded[i] if unoccluded[i] > 0 else 0.0
        vis = "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"
        rec_centre, rec_yaw = world.recorded_box(centre, a.yaw, ego_height)
        _, rot = pose_record(make_transform(yaw_to_matrix(rec_yaw), rec_centre))
        length, w, h = a.size
        prev_tok = ann_tokens[i][k - 1] if k > 0 else ""
        next_tok = ann_tokens[i][k + 1] if k + 1 < scene.samples else ""
        tables.add("sample_annotation", {
            "token": ann_tokens[i][k], "sample_token": sample_tokens[k], "instance_token": a.instance_token,
            "visibility_token": vis, "attribute_tokens": [tables.attribute_token(a.attribute)] if a.attribute else [],
            "translation": [float(v) for v in rec_centre], "size": [float(w), float(length), float(h)], "rotation": rot,
            "prev": prev_tok, "next": next_tok, "num_lidar_pts": int(inside.sum()), "num_radar_pts": 0})
        counts["boxes"] += 1
    if config.truth:
        frame = truth_occupancy(world, scene, ts, config.truth_grid)
        path = out / "truth" / scene.name / f"{sample_tokens[k]}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_npz_atomic(path, {"semantics": frame.semantics, "flow": frame.flow})


def _scene_text(scene: SceneWorld) -> str:
    what = {1: "left turn at an intersection", -1: "right turn at an intersection", 0: "straight through an intersection"}
    seg = "" if scene.lidarseg else ", no lidarseg"
    return f"Synthetic town drive, {what[scene.turn]}, {len(scene.agents)} agents{seg}"


def _describe_scene(world: World, scene: SceneWorld, tables: NuScenesTables, annotated: np.ndarray) -> dict:
    """The analytic truth of one scene for ``truth/world.json`` (recorded global frame; the ego's
    ``translation`` is its true position, with the height the recorded pose leaves out)."""
    ts = scene.keyframe_timestamps()
    h = world.global_from_level()
    ego = []
    for k, t in enumerate(ts):
        g = world.true_ego_pose(scene, int(t))
        ego.append({"sample_token": tables.token(f"sample/{scene.name}/{k}"), "timestamp": int(t),
                    "translation": [float(v) for v in g[:3, 3]],
                    "yaw": float(np.arctan2(g[1, 0], g[0, 0])),
                    "velocity": [float(v) for v in h[:3, :3] @ world.ego_velocity(scene, int(t))]})
    yaws = np.unwrap([e["yaw"] for e in ego])
    agents = []
    for i, a in enumerate(scene.agents):
        centres = a.center_at(scene.seconds(ts)) @ h[:3, :3].T + h[:3, 3]
        agents.append({"name": a.name, "instance_token": a.instance_token, "category": a.category,
                       "attribute": a.attribute, "size_lwh": [float(v) for v in a.size], "yaw": a.yaw,
                       "velocity": [float(v) for v in a.velocity], "moving": a.moving,
                       "keyframes": [{"sample_token": tables.token(f"sample/{scene.name}/{k}"),
                                      "annotated": bool(annotated[i, k]),
                                      "center": [float(v) for v in centres[k]], "yaw": a.yaw,
                                      "velocity": [float(v) for v in a.velocity]} for k in range(len(ts))]})
    return {"name": scene.name, "token": scene.token, "turn": scene.turn,
            "yaw_change_deg": float(np.rad2deg(yaws[-1] - yaws[0])), "lidarseg": scene.lidarseg,
            "ego": ego, "agents": agents}


def _recorded_map(geom: MapGeometry, world: World) -> MapGeometry:
    """The level town's map in the recorded global frame (the ground projection of the tilted town;
    identity for a level world). Lane headings are unchanged: the town's axes stay perpendicular."""
    if world.config.grade_deg == 0.0:
        return geom
    xy = world.recorded_xy
    return MapGeometry([xy(p) for p in geom.road_pieces], [xy(p) for p in geom.intersections],
                       [(xy(p), xy(left), xy(right), heading) for p, left, right, heading in geom.lanes],
                       [xy(p) for p in geom.road_dividers], [xy(p) for p in geom.lane_dividers],
                       [xy(p) for p in geom.crossings], [xy(p) for p in geom.walkways],
                       list(geom.piece_of_divider), list(geom.piece_of_crossing))


def _describe_map(geom) -> dict:
    return {"road_dividers": [p.tolist() for p in geom.road_dividers],
            "lane_dividers": [p.tolist() for p in geom.lane_dividers],
            "ped_crossings": [p.tolist() for p in geom.crossings],
            "road_segments": [p.tolist() for p in geom.road_pieces + geom.intersections]}
