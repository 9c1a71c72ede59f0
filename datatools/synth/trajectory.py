"""The ego vehicle's drive: a path of straight lines and circular arcs, and a speed profile (a smooth
sinusoid, or piecewise linear: stops, starts, slowing down).

Poses are of the ego frame's origin (on the road centre line of the car, at the rear axle, on the
road surface's plane ``z = 0`` of the ego frame), heading along the path, in the town frame. The path
extends straight beyond both ends, so poses slightly before the first or after the last keyframe (the
cameras fire up to 45 ms before the LiDAR) are defined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EgoPath"]


@dataclass(frozen=True)
class EgoPath:
    """A drive through the town.

    Attributes:
        start: ``(x, y)`` town frame at ``s = 0``, metres.
        start_yaw: heading at ``s = 0``, radians.
        segments: ``((length, curvature), ...)``: metres and 1/metres (positive turns left).
        speed: mean speed, m/s.
        speed_wobble: relative amplitude of a sinusoidal speed change (gives non-zero acceleration).
        wobble_period: seconds.
        speed_knots: ``((t, v), ...)`` a piecewise-linear speed profile (seconds from the first
            keyframe, m/s >= 0; the first at ``t = 0``, times increasing) that replaces the
            sinusoid; constant at the end speeds outside the knots. Empty: the sinusoid.
    """

    start: tuple[float, float]
    start_yaw: float
    segments: tuple[tuple[float, float], ...]
    speed: float
    speed_wobble: float = 0.1
    wobble_period: float = 8.0
    speed_knots: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if self.speed_knots:
            kt, kv = np.asarray(self.speed_knots, np.float64).T
            if kt[0] != 0.0 or np.any(np.diff(kt) <= 0) or np.any(kv < 0):
                raise ValueError(f"speed_knots must start at t = 0 with increasing times and speeds >= 0, "
                                 f"got {self.speed_knots}")

    def arc_length(self, t: np.ndarray) -> np.ndarray:
        """Distance driven after ``t`` seconds (``t`` may be negative), metres; ``v(t) = v0 (1 + a sin wt)``."""
        t = np.asarray(t, np.float64)
        if self.speed_knots:
            kt, kv = np.asarray(self.speed_knots, np.float64).T
            at_knots = np.concatenate([[0.0], np.cumsum(np.diff(kt) * (kv[:-1] + kv[1:]) / 2)])
            i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 1)
            # Trapezoid from the knot before t (before the first knot: the first speed, constant).
            return at_knots[i] + (t - kt[i]) * (kv[i] + np.interp(t, kt, kv)) / 2
        w = 2 * np.pi / self.wobble_period
        return self.speed * (t + self.speed_wobble * (1 - np.cos(w * t)) / w)

    def speed_at(self, t: np.ndarray) -> np.ndarray:
        """Speed at ``t``, m/s."""
        if self.speed_knots:
            kt, kv = np.asarray(self.speed_knots, np.float64).T
            return np.interp(np.asarray(t, np.float64), kt, kv)
        w = 2 * np.pi / self.wobble_period
        return self.speed * (1 + self.speed_wobble * np.sin(w * np.asarray(t, np.float64)))

    def pose_at_length(self, s: np.ndarray) -> np.ndarray:
        """``(N, 3)`` ``(x, y, yaw)`` town frame at arc lengths ``s`` ``(N,)`` metres."""
        s = np.atleast_1d(np.asarray(s, np.float64))
        x = np.full(len(s), float(self.start[0]))
        y = np.full(len(s), float(self.start[1]))
        yaw = np.full(len(s), float(self.start_yaw))
        # Before the path: straight back along the start heading.
        before = s < 0
        x[before] += s[before] * np.cos(self.start_yaw)
        y[before] += s[before] * np.sin(self.start_yaw)
        px, py, pyaw, s0 = float(self.start[0]), float(self.start[1]), float(self.start_yaw), 0.0
        for i, (length, k) in enumerate(self.segments):
            last = i == len(self.segments) - 1
            sel = (s >= s0) & ((s < s0 + length) | last)
            u = s[sel] - s0
            if last:
                # Beyond the end the path continues straight on along the final heading.
                u_arc = np.minimum(u, length)
                extra = np.maximum(u - length, 0.0)
            else:
                u_arc, extra = u, np.zeros_like(u)
            ax, ay, ayaw = _advance(px, py, pyaw, u_arc, k)
            x[sel] = ax + extra * np.cos(ayaw)
            y[sel] = ay + extra * np.sin(ayaw)
            yaw[sel] = ayaw
            px, py, pyaw = (float(v[0]) for v in _advance(px, py, pyaw, np.array([length]), k))
            s0 += length
        return np.stack([x, y, yaw], axis=1)

    def pose(self, t: np.ndarray) -> np.ndarray:
        """``(N, 3)`` ``(x, y, yaw)`` town frame at times ``t`` ``(N,)`` seconds after the first keyframe."""
        return self.pose_at_length(self.arc_length(t))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """``(N, 2)`` town-frame velocity at ``t``, m/s."""
        p = self.pose(t)
        v = self.speed_at(t)
        return np.stack([v * np.cos(p[:, 2]), v * np.sin(p[:, 2])], axis=1)


def _advance(x: float, y: float, yaw: float, u: np.ndarray, k: float):
    """Pose after driving ``u`` metres with curvature ``k`` from ``(x, y, yaw)``."""
    if abs(k) < 1e-12:
        return x + u * np.cos(yaw), y + u * np.sin(yaw), np.full_like(u, yaw)
    yaw_u = yaw + k * u
    return x + (np.sin(yaw_u) - np.sin(yaw)) / k, y - (np.cos(yaw_u) - np.cos(yaw)) / k, yaw_u
