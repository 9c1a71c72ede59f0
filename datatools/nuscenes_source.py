"""The nuScenes source: the official ``nuscenes-devkit`` behind typed records.

Everything that crosses this boundary is converted once, here:

- the devkit's ``(3, N)`` points become ``(N, C)`` arrays;
- nuScenes box sizes ``(w, l, h)`` become ``(l, w, h)``;
- ``rotation`` / ``translation`` records become ``(4, 4)`` ``target_from_source`` matrices;
- missing or damaged files become :class:`~datatools.errors.DataError` naming the file and sample.

Any ``version`` the devkit loads works (``v1.0-mini``, ``v1.0-trainval``, ``v1.0-test``, or a custom
folder such as the synthetic world's ``v1.0-synth``). Splits are the devkit's official ones, or, for a
custom dataroot, the devkit's custom-split file ``<dataroot>/<version>/splits.json``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from functools import cached_property
from pathlib import Path
from typing import Optional, Union

import numpy as np

from datatools.boxes import Boxes3D, from_nuscenes_size
from datatools.classes import category_to_detection, category_to_occ
from datatools.errors import DataError
from datatools.geometry import quaternion_to_yaw, transform_from_pose, transform_points
from datatools.lidarseg_files import devkit_view, lidarseg_file_report
from datatools.records import (
    CAMERA_CHANNELS,
    REQUIRED_TABLES,
    Annotations,
    CameraRecord,
    Keyframe,
    LidarSweep,
    SceneRecord,
)

__all__ = ["NuScenesSource", "load_points_file", "load_lidarseg_file", "Frame"]

Frame = Union[str, np.ndarray]
"""A target frame: ``"lidar"`` (the scan's sensor), ``"ego"`` (the ego at the scan's timestamp),
``"global"``, or a ``(4, 4)`` ``target_from_global`` matrix (e.g. a keyframe's ``ego_from_global``)."""

_POINT_DIMS = 5  # x, y, z, intensity, ring (float32 each): the nuScenes .pcd.bin layout


def load_points_file(path: Path | str, sample: Optional[str] = None) -> np.ndarray:
    """Read a nuScenes LiDAR ``.pcd.bin``.

    Args:
        path: the file.
        sample: sample token, only used to name it in errors.
    Returns:
        ``(N, 5)`` float32 ``[x, y, z, intensity, ring]`` in the sensor frame, metres.
    Raises:
        DataError: missing file, size not a multiple of 20 bytes (truncated), or non-finite coordinates.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except FileNotFoundError:
        raise DataError("LiDAR point file is missing", path, sample, kind="missing_file") from None
    nbytes = raw.size * 4
    if path.stat().st_size % (4 * _POINT_DIMS) != 0:
        raise DataError(f"LiDAR point file is truncated: {path.stat().st_size} bytes is not a multiple of "
                        f"{4 * _POINT_DIMS} (5 float32 per point)", path, sample, kind="truncated_points")
    points = raw.reshape(nbytes // (4 * _POINT_DIMS), _POINT_DIMS)
    bad = ~np.isfinite(points[:, :3]).all(axis=1)
    if bad.any():
        raise DataError(f"LiDAR point file has {int(bad.sum())} points with NaN or infinite coordinates",
                        path, sample, kind="nan_points")
    return points


def load_lidarseg_file(path: Path | str, num_points: int, sample: Optional[str] = None) -> np.ndarray:
    """Read a lidarseg ``.bin`` (one uint8 lidarseg index per point).

    Returns ``(N,)`` uint8. Raises :class:`DataError` when missing or when its length is not ``num_points``.
    """
    path = Path(path)
    try:
        labels = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise DataError("lidarseg file is missing", path, sample, kind="missing_lidarseg") from None
    if len(labels) != num_points:
        raise DataError(f"lidarseg file has {len(labels)} labels for {num_points} points", path, sample,
                        kind="bad_lidarseg")
    if labels.size and labels.max() > 31:
        raise DataError(f"lidarseg index {int(labels.max())} out of range 0..31", path, sample, kind="bad_lidarseg")
    return labels


class NuScenesSource:
    """Typed access to one nuScenes-format dataroot through the official devkit.

    Args:
        dataroot: the folder holding ``<version>/``, ``samples/``, ``sweeps/``, ``maps/``.
        version: the table folder, e.g. ``v1.0-mini``.
    Raises:
        DataError: the dataroot or version folder is missing, or a table file is missing or unreadable.
    """

    def __init__(self, dataroot: Path | str, version: str) -> None:
        self.dataroot = Path(dataroot).resolve()
        self.version = version
        if not self.dataroot.is_dir():
            raise DataError("nuScenes dataroot does not exist", self.dataroot, kind="missing_dataroot")
        table_root = self.dataroot / version
        if not table_root.is_dir():
            found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and p.name.startswith("v"))
            raise DataError(f"version folder {version!r} not found in the dataroot (found: {found or 'none'})",
                            table_root, kind="missing_version")
        for table in REQUIRED_TABLES:
            if not (table_root / f"{table}.json").is_file():
                raise DataError(f"nuScenes table {table}.json is missing", table_root / f"{table}.json",
                                kind="missing_table")
        from nuscenes.nuscenes import NuScenes

        self.lidarseg_files = lidarseg_file_report(self.dataroot, version)
        # The devkit refuses a dataroot whose lidarseg files do not match its records one for one; it
        # then loads a view without the records of the missing files, and the samples of those files
        # build without lidarseg (each reported as missing_lidarseg, naming its file).
        devkit_root = devkit_view(self.dataroot, version, self.lidarseg_files) \
            if self.lidarseg_files.devkit_refuses else self.dataroot
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.nusc = NuScenes(version=version, dataroot=str(devkit_root), verbose=False)
        except json.JSONDecodeError as exc:
            raise DataError(f"a nuScenes table is not valid JSON: {exc}", table_root, kind="bad_table") from None
        except AssertionError as exc:
            raise DataError(f"the devkit refused the dataroot: {exc}", table_root, kind="bad_table") from None
        # The devkit has the records parsed already, unless it read a view that leaves some out.
        if not self.lidarseg_files.has_table:
            records = []
        elif self.lidarseg_files.devkit_refuses:
            records = json.loads((table_root / "lidarseg.json").read_text())
        else:
            records = self.nusc.lidarseg
        self._lidarseg_by_sd = {rec["sample_data_token"]: rec for rec in records}
        self._maps: dict = {}

    # ----------------------------------------------------------------------------------- scenes
    def scene_names(self, split: Optional[str] = None) -> list[str]:
        """Scene names present in the dataroot, in table order, optionally restricted to ``split``.

        ``split`` is a devkit split name (``train``, ``val``, ``test``, ``mini_train``, ``mini_val``, ...)
        or a key of the dataroot's custom ``<version>/splits.json`` (the synthetic world writes one).
        """
        names = [s["name"] for s in self.nusc.scene]
        if split is None:
            return names
        wanted = set(self.split_scene_names(split))
        return [n for n in names if n in wanted]

    def split_scene_names(self, split: str) -> list[str]:
        """All scene names of ``split`` (whether or not the dataroot holds them)."""
        from nuscenes.utils.splits import create_splits_scenes

        custom = self.dataroot / self.version / "splits.json"
        if custom.is_file():
            splits = json.loads(custom.read_text())
            if split in splits:
                return list(splits[split])
        official = create_splits_scenes()
        if split in official:
            return list(official[split])
        known = sorted(official) + (sorted(json.loads(custom.read_text())) if custom.is_file() else [])
        raise DataError(f"unknown split {split!r}; known: {', '.join(known)}", custom if custom.is_file() else None,
                        kind="unknown_split")

    def scenes(self, split: Optional[str] = None) -> list[SceneRecord]:
        """Scenes in table order (optionally of one split), each with its sample tokens in time order."""
        wanted = None if split is None else set(self.scene_names(split))
        return [self._scene_record(s) for s in self.nusc.scene if wanted is None or s["name"] in wanted]

    def scene(self, name_or_token: str) -> SceneRecord:
        for s in self.nusc.scene:
            if name_or_token in (s["name"], s["token"]):
                return self._scene_record(s)
        raise DataError(f"no scene named {name_or_token!r}", self.dataroot / self.version / "scene.json",
                        kind="unknown_scene")

    def _scene_record(self, s: dict) -> SceneRecord:
        tokens = []
        tok = s["first_sample_token"]
        while tok:
            tokens.append(tok)
            tok = self.nusc.get("sample", tok)["next"]
        log = self.nusc.get("log", s["log_token"])
        return SceneRecord(s["token"], s["name"], s.get("description", ""), log["location"], s["log_token"],
                           tuple(tokens))

    # -------------------------------------------------------------------------------- keyframes
    def keyframes(self, scene: SceneRecord | str) -> list[Keyframe]:
        """Every keyframe of a scene, in time order."""
        rec = scene if isinstance(scene, SceneRecord) else self.scene(scene)
        return [self.keyframe(tok, _scene=rec, _index=i) for i, tok in enumerate(rec.sample_tokens)]

    def keyframe(self, sample_token: str, _scene: Optional[SceneRecord] = None,
                 _index: Optional[int] = None) -> Keyframe:
        """The keyframe of ``sample_token`` with its LiDAR scan, cameras and lidarseg path."""
        try:
            sample = self.nusc.get("sample", sample_token)
        except KeyError:
            raise DataError("unknown sample token", self.dataroot / self.version / "sample.json",
                            sample_token, kind="unknown_sample") from None
        scene = _scene or self._scene_record(self.nusc.get("scene", sample["scene_token"]))
        index = _index if _index is not None else scene.sample_tokens.index(sample_token)
        if "LIDAR_TOP" not in sample["data"]:
            raise DataError("sample has no LIDAR_TOP data", self.dataroot / self.version / "sample_data.json",
                            sample_token, kind="missing_lidar")
        lidar = self._sweep(self.nusc.get("sample_data", sample["data"]["LIDAR_TOP"]))
        cameras = {}
        for channel in CAMERA_CHANNELS:
            if channel in sample["data"]:
                cameras[channel] = self._camera(self.nusc.get("sample_data", sample["data"][channel]))
        seg = self._lidarseg_by_sd.get(lidar.token)
        seg_path = self.dataroot / seg["filename"] if seg is not None else None
        return Keyframe(sample_token, scene.name, scene.token, index, sample["timestamp"], sample["prev"],
                        sample["next"], lidar, cameras, seg_path, scene.location)

    def _sweep(self, sd: dict) -> LidarSweep:
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return LidarSweep(sd["token"], sd["timestamp"], self.dataroot / sd["filename"], bool(sd["is_key_frame"]),
                          sd["sample_token"], transform_from_pose(cs["rotation"], cs["translation"]),
                          transform_from_pose(pose["rotation"], pose["translation"]))

    def _camera(self, sd: dict) -> CameraRecord:
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        channel = self.nusc.get("sensor", cs["sensor_token"])["channel"]
        return CameraRecord(channel, sd["token"], self.dataroot / sd["filename"], int(sd["width"]), int(sd["height"]),
                            np.asarray(cs["camera_intrinsic"], np.float64),
                            transform_from_pose(cs["rotation"], cs["translation"]),
                            transform_from_pose(pose["rotation"], pose["translation"]), int(sd["timestamp"]))

    # ----------------------------------------------------------------------------------- sweeps
    def sweeps(self, scene: SceneRecord | str) -> list[LidarSweep]:
        """Every LIDAR_TOP scan of a scene from its first keyframe on, in time order.

        Keyframe scans are included (``is_key_frame``), and so are the sweeps after the last keyframe
        (their ``sample_token`` is a sample of the scene); sweeps before the first keyframe are not.
        """
        rec = scene if isinstance(scene, SceneRecord) else self.scene(scene)
        first = self.nusc.get("sample", rec.sample_tokens[0])
        samples = set(rec.sample_tokens)
        sd = self.nusc.get("sample_data", first["data"]["LIDAR_TOP"])
        out = [self._sweep(sd)]
        while sd["next"]:
            sd = self.nusc.get("sample_data", sd["next"])
            if sd["sample_token"] not in samples:
                break
            out.append(self._sweep(sd))
        return out

    def load_points(self, sweep: LidarSweep, frame: Frame = "lidar") -> np.ndarray:
        """Points of one scan.

        Args:
            sweep: the scan.
            frame: see :data:`Frame`.
        Returns:
            ``(N, 5)`` float64 ``[x, y, z, intensity, ring]``, xyz in metres in ``frame``.
        Raises:
            DataError: missing, truncated or NaN point file.
        """
        pts = load_points_file(sweep.path, sweep.sample_token).astype(np.float64)
        return transform_points(self._target_from_lidar(sweep, frame), pts)

    @staticmethod
    def _target_from_lidar(sweep: LidarSweep, frame: Frame) -> np.ndarray:
        if isinstance(frame, np.ndarray):
            return frame @ sweep.global_from_lidar
        if frame == "lidar":
            return np.eye(4)
        if frame == "ego":
            return sweep.ego_from_lidar
        if frame == "global":
            return sweep.global_from_lidar
        raise ValueError(f"unknown frame {frame!r}: use 'lidar', 'ego', 'global' or a 4x4 target_from_global")

    def has_lidarseg_record(self, lidar_token: str) -> bool:
        """Whether ``lidarseg.json`` has a record for this LiDAR ``sample_data`` token (its file may be missing:
        :attr:`lidarseg_files`)."""
        return lidar_token in self._lidarseg_by_sd

    def lidarseg(self, keyframe: Keyframe, num_points: Optional[int] = None) -> Optional[np.ndarray]:
        """lidarseg indices ``(N,)`` uint8 of the keyframe scan, or None when the sample has none."""
        if keyframe.lidarseg_path is None:
            return None
        if num_points is None:
            num_points = os.path.getsize(keyframe.lidar.path) // (4 * _POINT_DIMS)
        return load_lidarseg_file(keyframe.lidarseg_path, num_points, keyframe.token)

    # ------------------------------------------------------------------------------------ boxes
    def annotations(self, sweep_or_token: LidarSweep | str, frame: Frame = "global") -> Annotations:
        """Boxes at a scan's timestamp (the devkit's interpolation between keyframes for a sweep).

        Args:
            sweep_or_token: a :class:`LidarSweep` or any ``sample_data`` token.
            frame: ``"global"``, ``"ego"`` (the ego at the scan's timestamp), ``"lidar"``, or a
                ``(4, 4)`` ``target_from_global``.
        Returns:
            :class:`Annotations` with ``boxes.label`` = occupancy id, velocities (m/s, the devkit's
            ``box_velocity`` of the annotation, NaN when it cannot be estimated) rotated into ``frame``.
        """
        sd_token = sweep_or_token.token if isinstance(sweep_or_token, LidarSweep) else sweep_or_token
        sd = self.nusc.get("sample_data", sd_token)
        boxes = self.nusc.get_boxes(sd_token)
        n = len(boxes)
        center = np.array([b.center for b in boxes], np.float64).reshape(n, 3)
        size = from_nuscenes_size(np.array([b.wlh for b in boxes], np.float64).reshape(n, 3))
        yaw = np.array([quaternion_to_yaw(b.orientation.elements) for b in boxes], np.float64)
        anns = [self.nusc.get("sample_annotation", b.token) for b in boxes]
        vel = np.array([self._velocity(a["token"]) for a in anns], np.float64).reshape(n, 2)
        category = np.array([a["category_name"] for a in anns], dtype=object)
        key = bool(sd["is_key_frame"])
        out = Annotations(
            boxes=Boxes3D(center, size, yaw, vel, np.array([category_to_occ(c) for c in category], np.int64),
                          np.array([a["instance_token"] for a in anns], dtype=object)),
            category=category,
            detection_label=np.array([category_to_detection(c) for c in category], np.int64),
            num_lidar_pts=np.array([a["num_lidar_pts"] if key else -1 for a in anns], np.int64),
            visibility=np.array([int(a["visibility_token"] or 0) for a in anns], np.int64),
            token=np.array([a["token"] for a in anns], dtype=object),
            frame="global",
        )
        if isinstance(frame, str) and frame == "global":
            return out
        sweep = sweep_or_token if isinstance(sweep_or_token, LidarSweep) else self._sweep(sd)
        if isinstance(frame, np.ndarray):
            return out.transformed(frame, "custom")
        target_from_global = {"ego": sweep.ego_from_global, "lidar": sweep.lidar_from_global}.get(frame)
        if target_from_global is None:
            raise ValueError(f"unknown frame {frame!r}")
        return out.transformed(target_from_global, frame)

    def _velocity(self, ann_token: str) -> np.ndarray:
        v = self._velocity_cache.get(ann_token)
        if v is None:
            v = self.nusc.box_velocity(ann_token)[:2]
            self._velocity_cache[ann_token] = v
        return v

    @cached_property
    def _velocity_cache(self) -> dict:
        return {}

    # -------------------------------------------------------------------------------------- map
    def map_expansion_path(self, location: str) -> Path:
        return self.dataroot / "maps" / "expansion" / f"{location}.json"

    def has_map_expansion(self, location: str) -> bool:
        return self.map_expansion_path(location).is_file()

    def map_api(self, location: str):
        """The devkit's ``NuScenesMap`` for ``location`` (cached); DataError when the expansion is missing."""
        if location not in self._maps:
            path = self.map_expansion_path(location)
            if not path.is_file():
                raise DataError(f"no map expansion for location {location!r}", path, kind="missing_map")
            from nuscenes.map_expansion.map_api import NuScenesMap

            self._maps[location] = NuScenesMap(dataroot=str(self.dataroot), map_name=location)
        return self._maps[location]

    def can_bus_dir(self) -> Optional[Path]:
        """The CAN bus expansion folder (``<dataroot>/can_bus`` or beside the dataroot), or None."""
        for cand in (self.dataroot / "can_bus", self.dataroot.parent / "can_bus"):
            if cand.is_dir():
                return cand
        return None
