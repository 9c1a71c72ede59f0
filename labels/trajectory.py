"""Ego trajectory labels: future and past waypoints, velocity, acceleration and the driving command.

Definitions (the current keyframe's ego frame: x forward, y left, z up; keyframes 0.5 s apart):

- **Waypoint** ``k`` (``k = 1..6`` in the future, ``-4..-1`` in the past) is ``(x, y, yaw)``: ``x, y``
  = where the LIDAR_TOP origin is at keyframe ``t+k``, expressed in the current ego frame (VAD and
  ST-P3 track the LiDAR, not the ego origin; with nuScenes' roof LiDAR a car at rest has waypoints
  ``(0.94, 0.0)``, the mounting position), ``yaw`` = the ego heading at ``t+k`` minus the current
  heading, wrapped to ``[-pi, pi)``. A step outside the scene is invalid (zeros, validity 0).
  History is stored oldest first (``t-4, t-3, t-2, t-1``).
- **Velocity and acceleration** ``(3,)`` in m/s and m/s^2, current ego frame, of the ego origin,
  relative to the ground. From the CAN bus ``<scene>_pose.json`` message nearest the keyframe
  (within 0.1 s) when the dataroot has the CAN bus expansion; otherwise from the ego poses of the
  scene's LiDAR scans near the keyframe, by a least-squares quadratic in time (its derivatives at
  the keyframe): the scans within 0.3 s when there are at least 5 (20 Hz sweeps: 13), else those
  within 1.25 s (keyframes only, 0.5 s apart: 3 to 5). A short window follows changes of speed and
  curvature; the long one is all that keyframe-only data allows. With fewer than 3 poses the
  acceleration, with fewer than 2 also the velocity, is NaN.
- **Command** (ST-P3 / UniAD / VAD): ``0`` right, ``1`` left, ``2`` straight, from the lateral
  displacement ``dy`` of the LiDAR between now and the 3 s waypoint (``y_6 - y_lidar_now`` in ego
  axes): ``dy >= 2`` left, ``dy <= -2`` right, else straight. When the 3 s waypoint is invalid the
  last valid one is used (VAD fills invalid future offsets with zeros, so its cumulative endpoint is
  the last valid position); with no valid waypoint the command is straight.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from datatools import label_groups
from datatools.errors import DataError
from datatools.geometry import matrix_to_yaw
from datatools.horizons import FUTURE_STEPS, HISTORY_STEPS
from datatools.records import Keyframe

__all__ = ["EgoTrajectory", "ego_waypoints", "driving_command", "ego_motion_from_poses", "ego_motion_from_can_bus",
           "ego_trajectory", "COMMAND_RIGHT", "COMMAND_LEFT", "COMMAND_STRAIGHT",
           "HISTORY_WAYPOINTS", "EgoMotion"]

COMMAND_RIGHT, COMMAND_LEFT, COMMAND_STRAIGHT = 0, 1, 2
HISTORY_WAYPOINTS = HISTORY_STEPS
_COMMAND_THRESHOLD = 2.0  # metres of lateral displacement at 3 s
_POSE_WINDOWS = (0.3, 1.25)  # seconds either side of the keyframe for the quadratic fit
_MIN_POSES_SHORT = 5  # poses the short window needs (20 Hz sweeps give 13)
_CAN_MAX_GAP = 0.1  # seconds between the keyframe and the nearest CAN pose message


@dataclass(frozen=True)
class EgoMotion:
    """Ego velocity and acceleration at a keyframe.

    Attributes:
        velocity: ``(3,)`` float64 m/s, current ego frame (NaN when unknown).
        acceleration: ``(3,)`` float64 m/s^2, current ego frame (NaN when unknown).
        source: ``can_bus``, ``poses`` or ``none``.
    """

    velocity: np.ndarray
    acceleration: np.ndarray
    source: str


@dataclass(frozen=True)
class EgoTrajectory:
    """The ``trajectory.npz`` group of one keyframe (see the module docstring).

    Attributes:
        future: ``(6, 3)`` float32 ``[x, y, yaw]``; future_valid ``(6,)`` uint8.
        history: ``(4, 3)`` float32, oldest first; history_valid ``(4,)`` uint8.
        motion: velocity and acceleration with their source.
        command: 0 right, 1 left, 2 straight.
    """

    future: np.ndarray
    future_valid: np.ndarray
    history: np.ndarray
    history_valid: np.ndarray
    motion: EgoMotion
    command: int

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``trajectory.npz`` arrays, named as in the label store."""
        return label_groups.EgoMotion(
            ego_future=self.future.astype(np.float32), ego_future_valid=self.future_valid,
            ego_history=self.history.astype(np.float32), ego_history_valid=self.history_valid,
            ego_velocity=self.motion.velocity.astype(np.float32),
            ego_acceleration=self.motion.acceleration.astype(np.float32),
            command=np.asarray(self.command, np.int64)).arrays()


def ego_waypoints(keyframes: Sequence[Keyframe], index: int, offsets: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints of the keyframes ``index + offset`` in ``keyframes[index]``'s ego frame.

    Returns:
        ``(K, 3)`` float64 ``[x, y, yaw]`` (LiDAR origin position, heading change) and ``(K,)``
        uint8 validity (0 and zeros for offsets outside the scene).
    """
    kf = keyframes[index]
    out = np.zeros((len(offsets), 3))
    valid = np.zeros(len(offsets), np.uint8)
    for i, off in enumerate(offsets):
        j = index + off
        if not 0 <= j < len(keyframes):
            continue
        other = keyframes[j]
        ego_from_other = kf.ego_from_global @ other.global_from_ego
        lidar = ego_from_other @ other.ego_from_lidar
        out[i] = (lidar[0, 3], lidar[1, 3], matrix_to_yaw(ego_from_other[:3, :3]))
        valid[i] = 1
    return out, valid


def driving_command(future: np.ndarray, valid: np.ndarray, lidar_y_now: float = 0.0,
                    threshold: float = _COMMAND_THRESHOLD) -> int:
    """The ±2 m command from the last valid waypoint's lateral displacement (module docstring).

    Args:
        future: ``(T, 2+)`` waypoints, current ego frame.
        valid: ``(T,)`` validity.
        lidar_y_now: the LiDAR's current ``y`` in the ego frame (the displacement's origin).
        threshold: metres.
    """
    ok = np.flatnonzero(np.asarray(valid) > 0)
    if len(ok) == 0:
        return COMMAND_STRAIGHT
    dy = float(future[ok[-1], 1]) - lidar_y_now
    if dy >= threshold:
        return COMMAND_LEFT
    if dy <= -threshold:
        return COMMAND_RIGHT
    return COMMAND_STRAIGHT


def ego_motion_from_poses(timestamps_us: np.ndarray, global_from_ego: np.ndarray, t_us: int,
                          ego_from_global: np.ndarray, window: float | None = None) -> EgoMotion:
    """Velocity and acceleration at ``t_us`` from timed ego poses (quadratic least squares).

    Args:
        timestamps_us: ``(S,)`` microseconds of the poses.
        global_from_ego: ``(S, 4, 4)`` poses.
        t_us: the keyframe time.
        ego_from_global: ``(4, 4)`` the keyframe's inverse pose (the output frame).
        window: seconds either side of ``t_us`` to fit over; None picks 0.3 s when that holds at
            least 5 poses, else 1.25 s (module docstring).
    """
    tau = (np.asarray(timestamps_us, np.int64) - int(t_us)) / 1e6
    if window is None:
        short, long = _POSE_WINDOWS
        window = short if int((np.abs(tau) <= short + 1e-6).sum()) >= _MIN_POSES_SHORT else long
    near = np.abs(tau) <= window + 1e-6
    tau = tau[near]
    tau, first = np.unique(tau, return_index=True)
    pos = np.asarray(global_from_ego)[near][first][:, :3, 3]
    pos = pos @ ego_from_global[:3, :3].T + ego_from_global[:3, 3]
    nan3 = np.full(3, np.nan)
    if len(tau) < 2:
        return EgoMotion(nan3, nan3.copy(), "none")
    if len(tau) == 2:
        v = (pos[1] - pos[0]) / (tau[1] - tau[0])
        return EgoMotion(v, nan3, "poses")
    design = np.stack([np.ones_like(tau), tau, tau ** 2], axis=1)
    coef, *_ = np.linalg.lstsq(design, pos, rcond=None)
    return EgoMotion(coef[1], 2.0 * coef[2], "poses")


def ego_motion_from_can_bus(can_bus_dir: Path, scene_name: str, t_us: int) -> Optional[EgoMotion]:
    """Velocity and acceleration from the CAN bus pose message nearest ``t_us``.

    Returns None when ``<can_bus_dir>/<scene>_pose.json`` is missing or has no message within
    0.1 s. The CAN bus expansion records both in the ego frame of the message, which is the
    keyframe's ego frame to within the few milliseconds between them.

    Raises:
        DataError: the file exists but is not valid JSON or lacks the ``utime``/``vel``/``accel`` keys.
    """
    path = Path(can_bus_dir) / f"{scene_name}_pose.json"
    if not path.is_file():
        return None
    try:
        msgs = json.loads(path.read_text())
        utime = np.array([m["utime"] for m in msgs], np.int64)
        if len(utime) == 0:
            return None
        i = int(np.argmin(np.abs(utime - int(t_us))))
        if abs(int(utime[i]) - int(t_us)) > _CAN_MAX_GAP * 1e6:
            return None
        vel = np.asarray(msgs[i]["vel"], np.float64).reshape(3)
        acc = np.asarray(msgs[i]["accel"], np.float64).reshape(3)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DataError(f"CAN bus pose file is unreadable: {exc}", path, scene_name, kind="bad_can_bus") from None
    return EgoMotion(vel, acc, "can_bus")


def ego_trajectory(keyframes: Sequence[Keyframe], index: int, scan_times_us: np.ndarray,
                   scan_global_from_ego: np.ndarray, can_bus_dir: Optional[Path] = None) -> EgoTrajectory:
    """The ego trajectory group of ``keyframes[index]``.

    Args:
        keyframes: the scene's keyframes in time order.
        index: the current keyframe.
        scan_times_us: ``(S,)`` timestamps of every LiDAR scan of the scene (sweeps and keyframes).
        scan_global_from_ego: ``(S, 4, 4)`` their ego poses.
        can_bus_dir: the CAN bus expansion folder, or None.
    """
    kf = keyframes[index]
    future, fvalid = ego_waypoints(keyframes, index, range(1, FUTURE_STEPS + 1))
    history, hvalid = ego_waypoints(keyframes, index, range(-HISTORY_WAYPOINTS, 0))
    motion = ego_motion_from_can_bus(can_bus_dir, kf.scene_name, kf.lidar.timestamp) if can_bus_dir else None
    if motion is None:
        motion = ego_motion_from_poses(scan_times_us, scan_global_from_ego, kf.lidar.timestamp, kf.ego_from_global)
    command = driving_command(future, fvalid, float(kf.ego_from_lidar[1, 3]))
    return EgoTrajectory(future, fvalid, history, hvalid, motion, command)
