"""One scene's story: the ego's drive (straight through or turning at an intersection, changing lanes,
cruising, stopping, starting or slowing down) and the agents spawned along it, with no two bodies ever
overlapping at any instant of the scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.synth.agents import AGENT_KINDS, Agent, make_body, random_size
from datatools.synth.tokens import make_token
from datatools.synth.town import TownLayout
from datatools.synth.trajectory import EgoPath

__all__ = ["EgoBody", "EGO_BODY", "plan_route", "spawn_agents"]


@dataclass(frozen=True)
class EgoBody:
    """The ego car's box in its own ego frame (origin at the rear axle, on the road plane).

    Attributes:
        length, width, height: metres (the ego box of docs/design.md is 4.084 m x 1.85 m).
        center_x: x of the box centre, metres ahead of the ego origin.
    """

    length: float = 4.084
    width: float = 1.85
    height: float = 1.56
    center_x: float = 1.3


EGO_BODY = EgoBody()

_TURN_LEFT, _STRAIGHT, _TURN_RIGHT = 1, 0, -1


def plan_route(town: TownLayout, duration: float, turn: int, rng: np.random.Generator) -> EgoPath:
    """The ego's path and speed profile for a scene of ``duration`` seconds.

    Every scene drives differently (all drawn from ``rng``, so a seed gives the same drive):

    - speed: a cruise speed (3-11 m/s straight, 3.5-6 m/s turning) and a behaviour: keep it
      (within +-15 %), stop (brake at 2-3.5 m/s^2 to a standstill, wait 1-3 s, pull away at
      1.5-2.5 m/s^2), start from a standstill, or slow down; a turning scene never stops, so it
      still sees most of its 90 degrees;
    - lane: straight scenes start in the inner or the outer lane of their direction and, in about
      half of them, change to the other lane (an S-curve of two arcs over about 2.5 s of driving) when
      the scene is long enough to hold the whole manoeuvre; turning scenes keep to the inner lane;
    - turns: a straight scene crosses an intersection at mid-scene; a turning scene (``turn`` +1
      left, -1 right) is placed so that the quarter-circle turn lies in the middle of the scene.

    Args:
        town: the road layout.
        duration: seconds from the first to the last keyframe.
        turn: +1 left, 0 straight, -1 right.
        rng: seeded generator.
    """
    hw, lw = town.road_half_width, town.lane_width
    knots = _speed_profile(duration, turn, rng)
    outer = (town.lanes_per_direction - 0.5) * lw
    start_lateral, lane_change = lw / 2, 0.0
    if turn == _STRAIGHT and town.lanes_per_direction > 1:
        start_lateral = lw / 2 if rng.uniform() < 0.5 else outer
        if rng.uniform() < 0.5:
            lane_change = (outer if start_lateral == lw / 2 else lw / 2) - start_lateral
    change_at = rng.uniform(0.15, 0.5)
    margin = town.half_extent - 45.0
    candidates = [tuple(c) for c in rng.permutation(np.array(town.intersections()))]
    candidates.append((0.0, 0.0))
    probe = EgoPath((0.0, 0.0), 0.0, ((1.0, 0.0),), knots[0][1], speed_knots=knots)
    length = float(probe.arc_length(np.array([duration]))[0])
    segments_lc = _lane_change(length, lane_change, change_at, length / max(duration, 1e-6))
    for cx, cy in candidates:
        heading = float(rng.integers(4)) * np.pi / 2
        d = np.array([np.cos(heading), np.sin(heading)])
        right = np.array([np.sin(heading), -np.cos(heading)])
        lane = np.array([cx, cy]) + right * start_lateral
        if turn == _STRAIGHT:
            start = lane - d * (length / 2)
            segments = segments_lc
        else:
            radius = hw + lw / 2 if turn == _TURN_LEFT else hw - lw / 2
            arc = radius * np.pi / 2
            approach = max(0.0, (length - arc) / 2)
            entry = lane - d * hw
            start = entry - d * approach
            segments = ((approach, 0.0), (arc, turn / radius), (max(length, 10.0) + 100.0, 0.0))
        path = EgoPath((float(start[0]), float(start[1])), heading, segments, knots[0][1], speed_knots=knots)
        poses = path.pose(np.linspace(-0.5, duration + 0.5, 50))
        if np.all(np.abs(poses[:, :2]) < margin):
            return path
    raise AssertionError("the town's central intersection always fits a route")  # pragma: no cover


_STOP, _START, _SLOW = "stop", "start", "slow"


def _speed_profile(duration: float, turn: int, rng: np.random.Generator) -> tuple[tuple[float, float], ...]:
    """Speed knots ``((t, v), ...)`` (s, m/s) of one scene; see :func:`plan_route`."""
    v = float(rng.uniform(3.0, 11.0) if turn == _STRAIGHT else rng.uniform(3.5, 6.0))
    behaviours = ("cruise", _STOP, _START, _SLOW) if turn == _STRAIGHT else ("cruise", _SLOW)
    what = behaviours[int(rng.integers(len(behaviours)))]
    end = max(duration, 0.5) + 1.0
    if what == _STOP:
        brake_from = float(rng.uniform(0.0, 0.3)) * duration
        t_stop = brake_from + v / float(rng.uniform(2.0, 3.5))
        wait = float(rng.uniform(1.0, 3.0))
        go = t_stop + wait + v / float(rng.uniform(1.5, 2.5))
        knots = [(0.0, v), (brake_from, v), (t_stop, 0.0), (t_stop + wait, 0.0), (go, v)]
    elif what == _START:
        t0 = float(rng.uniform(0.0, 0.4)) * duration
        knots = [(0.0, 0.0), (t0, 0.0), (t0 + v / float(rng.uniform(1.5, 2.5)), v)]
    elif what == _SLOW:
        knots = [(0.0, v), (end, v * float(rng.uniform(0.3, 0.6)))]
    else:
        knots = [(0.0, v), (end, v * float(rng.uniform(0.85, 1.15)))]
    out: list[tuple[float, float]] = []
    for t, speed in knots:
        if not out or t > out[-1][0] + 1e-6:
            out.append((float(t), float(speed)))
    return tuple(out)


def _lane_change(length: float, shift: float, at: float, mean_speed: float) -> tuple[tuple[float, float], ...]:
    """Path segments of a straight drive of ``length`` m with a lateral ``shift`` (m, + left) as an
    S-curve of two equal opposite arcs starting at ``at`` (fraction of ``length``); a plain straight
    line when ``shift`` is 0 or the manoeuvre (about 2.5 s of driving, 12-30 m) does not fit."""
    straight = ((length + 100.0, 0.0),)
    span = float(np.clip(2.5 * mean_speed, 12.0, 30.0))
    begin = at * length
    if shift == 0.0 or begin + span > 0.9 * length:
        return straight
    # Two arcs of angle theta and radius r: lateral 2 r (1 - cos theta), longitudinal 2 r sin theta.
    theta = 2.0 * float(np.arctan(abs(shift) / span))
    radius = span / (2.0 * np.sin(theta))
    k = float(np.sign(shift)) / radius
    arc = radius * theta
    return ((begin, 0.0), (arc, k), (arc, -k), (length + 100.0, 0.0))


@dataclass(frozen=True)
class _Candidate:
    kind: str
    attribute: str
    size: tuple[float, float, float]
    center: np.ndarray  # (3,) town frame at t = 0
    velocity: np.ndarray  # (2,) town frame
    yaw: float  # town frame


def spawn_agents(town: TownLayout, path: EgoPath, duration: float, density: float, max_range: float,
                 rng: np.random.Generator, seed: int, scene_name: str) -> tuple[Agent, ...]:
    """Agents along the route of one scene, global frame.

    Vehicles drive in lanes or park at the kerb, cyclists ride near the kerb, pedestrians walk or
    stand on sidewalks (crossing roads on the zebra crossings), and road works (a barrier and a line of
    cones) close part of an outer lane. Candidates overlapping the ego or an accepted agent at any
    instant (checked every 0.1 s, with a 0.3 m margin) are dropped.
    """
    times = np.arange(-0.2, duration + 0.2001, 0.1)
    ego = path.pose(times)
    ego_c = ego[:, :2] + EGO_BODY.center_x * np.stack([np.cos(ego[:, 2]), np.sin(ego[:, 2])], axis=1)
    ego_half = np.array([EGO_BODY.length / 2, EGO_BODY.width / 2])
    route = path.pose(np.linspace(0, duration, max(2, int(duration) + 2)))[:, :2]
    length = float(path.arc_length(np.array([duration]))[0])
    scale = density * (length + 120.0) / 120.0
    plan = [("parked_car", 9), ("moving_car", 7), ("truck", 1.5), ("bus", 0.8), ("pedestrian", 12),
            ("cyclist", 2), ("roadworks", 0.8)]
    accepted: list[_Candidate] = []
    tracks: list[tuple[np.ndarray, float, np.ndarray]] = []  # (centres (T, 2), yaw, half (2,))
    for what, base in plan:
        count = int(np.floor(base * scale + rng.uniform()))
        for _ in range(count):
            for _attempt in range(25):
                group = _propose(what, town, route, max_range, rng)
                if group is None:
                    continue
                ok = True
                new_tracks = []
                for cand in group:
                    centres = cand.center[None, :2] + times[:, None] * cand.velocity[None]
                    half = np.array(cand.size[:2]) / 2 + 0.3
                    if np.any(np.abs(centres) > town.half_extent - 5.0):
                        ok = False
                        break
                    if np.any(_overlap(centres, np.full(len(times), cand.yaw), half, ego_c, ego[:, 2], ego_half)):
                        ok = False
                        break
                    for oc, oyaw, ohalf in tracks + new_tracks:
                        if np.any(_overlap(centres, np.full(len(times), cand.yaw), half, oc,
                                           np.full(len(times), oyaw), ohalf)):
                            ok = False
                            break
                    if not ok:
                        break
                    new_tracks.append((centres, cand.yaw, half))
                if ok:
                    accepted.extend(group)
                    tracks.extend(new_tracks)
                    break
    counters: dict[str, int] = {}
    agents = []
    for cand in accepted:
        k = counters.get(cand.kind, 0)
        counters[cand.kind] = k + 1
        name = f"{cand.kind}-{k:03d}"
        pos = np.array([*town.to_global(cand.center[None, :2])[0], cand.center[2]])
        c, s = np.cos(town.yaw), np.sin(town.yaw)
        vel = np.array([c * cand.velocity[0] - s * cand.velocity[1], s * cand.velocity[0] + c * cand.velocity[1], 0.0])
        agents.append(Agent(name=name, kind=cand.kind, category=AGENT_KINDS[cand.kind], attribute=cand.attribute,
                            size=cand.size, position=pos, velocity=vel, yaw=float(cand.yaw + town.yaw),
                            body=make_body(cand.kind, cand.size, rng),
                            instance_token=make_token(seed, f"instance/{scene_name}/{name}")))
    return tuple(agents)


def _propose(what: str, town: TownLayout, route: np.ndarray, max_range: float,
             rng: np.random.Generator) -> list[_Candidate] | None:
    """One candidate (a list, as road works come as a group) near the route, town frame, or None."""
    hw, lw, sw = town.road_half_width, town.lane_width, town.sidewalk_width
    anchor = route[int(rng.integers(len(route)))] + rng.uniform(-1, 1, 2) * min(60.0, max_range * 0.75)
    lines = np.asarray(town.road_lines)
    # The road nearest the anchor: along x (y = line) or along y (x = line).
    dy = np.abs(anchor[1] - lines).min()
    dx = np.abs(anchor[0] - lines).min()
    along_x = dy < dx
    line = lines[np.argmin(np.abs((anchor[1] if along_x else anchor[0]) - lines))]
    along = float(anchor[0] if along_x else anchor[1])
    cross = np.abs(along - lines).min()  # distance from the nearest intersection centre, along the road
    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    # Right-hand traffic: heading +x keeps to y < line; heading +y keeps to x > line.
    side = -direction if along_x else direction
    heading = (0.0 if direction > 0 else np.pi) if along_x else (np.pi / 2 if direction > 0 else -np.pi / 2)
    unit = np.array([np.cos(heading), np.sin(heading)])

    def at(lateral: float, bottom: float, kind: str, attribute: str, speed: float,
           yaw: float = heading, size: tuple[float, float, float] | None = None,
           shift: float = 0.0) -> _Candidate:
        size = size or random_size(kind, rng)
        a = along + shift * direction
        xy = (a, line + side * lateral) if along_x else (line + side * lateral, a)
        return _Candidate(kind, attribute, size, np.array([xy[0], xy[1], bottom + 0.05 + size[2] / 2]),
                          unit * speed, float(yaw))

    zr, zs = town.road_z, town.sidewalk_z
    near_junction = cross < hw + sw + 4.0
    if what == "parked_car":
        if near_junction:
            return None
        kind = "car" if rng.uniform() < 0.85 else "truck"
        size = random_size(kind, rng)
        return [at(hw - 0.25 - size[1] / 2, zr, kind, "vehicle.parked", 0.0, size=size)]
    if what in ("moving_car", "truck", "bus"):
        kind = "car" if what == "moving_car" else what
        lane = int(rng.integers(town.lanes_per_direction))
        speed = rng.uniform(4.0, 11.0)
        if kind != "car" and rng.uniform() < 0.3:
            if near_junction:
                return None
            size = random_size(kind, rng)
            return [at(hw - 0.25 - size[1] / 2, zr, kind, "vehicle.parked", 0.0, size=size)]
        return [at(lw * (lane + 0.5), zr, kind, "vehicle.moving", speed)]
    if what == "cyclist":
        size = random_size("cyclist", rng)
        return [at(hw - 0.6 - size[1] / 2, zr, "cyclist", "cycle.with_rider", rng.uniform(3.0, 6.0), size=size)]
    if what == "pedestrian":
        lateral = hw + rng.uniform(1.2, 1.8)
        if rng.uniform() < 0.25:
            return [at(lateral, zs, "pedestrian", "pedestrian.standing", 0.0, yaw=rng.uniform(-np.pi, np.pi))]
        return [at(lateral, zs, "pedestrian", "pedestrian.moving", rng.uniform(0.9, 1.6))]
    if what == "roadworks":
        if cross < hw + sw + 20.0:
            return None
        outer = lw * (town.lanes_per_direction - 0.5)
        group = [at(outer, zr, "barrier", "", 0.0, yaw=heading + np.pi / 2)]
        for k in range(4):
            group.append(at(outer - lw / 2 + 0.45, zr, "cone", "", 0.0, shift=-(3.0 + 3.0 * k),
                            size=random_size("cone", rng)))
        return group
    raise ValueError(f"unknown spawn kind {what!r}")


def _overlap(c1: np.ndarray, yaw1: np.ndarray, half1: np.ndarray, c2: np.ndarray, yaw2: np.ndarray,
             half2: np.ndarray) -> np.ndarray:
    """Separating-axis test of two oriented rectangles per time step: ``(T,)`` bool, True = overlap."""
    d = c2 - c1
    overlap = np.ones(len(c1), bool)
    axes = []
    for yaw in (yaw1, yaw2):
        axes.append(np.stack([np.cos(yaw), np.sin(yaw)], axis=1))
        axes.append(np.stack([-np.sin(yaw), np.cos(yaw)], axis=1))
    a1, b1, a2, b2 = axes
    for ax in axes:
        r1 = half1[0] * np.abs((a1 * ax).sum(1)) + half1[1] * np.abs((b1 * ax).sum(1))
        r2 = half2[0] * np.abs((a2 * ax).sum(1)) + half2[1] * np.abs((b2 * ax).sum(1))
        overlap &= np.abs((d * ax).sum(1)) <= r1 + r2
    return overlap
