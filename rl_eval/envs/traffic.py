"""Traffic queries on the racetrack env for the coach: the lanes beside the ego and who is in them.

Functions of a :class:`~rl_eval.envs.racetrack.RacetrackTaskEnv` (or anything with its ``vehicle`` and
``road``): on which side each neighbouring lane lies, and how far the nearest cars
ahead and behind in a lane are, with the speeds they close at. The coach asks them before it suggests
a lane change to pass a slower car (``CoachConfig.pass_lane_change``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RADIUS_M = 40.0
"""cars farther than this (straight-line distance) are not considered, as in ``lead_vehicle``"""


def adjacent_lanes(env) -> dict[str, int]:
    """The ego's neighbouring lanes on its road segment, keyed by their side, ``left`` or ``right`` (left first).

    The side is measured, not assumed: a lane whose centre is right of the ego (the ego is on its
    left, negative lateral coordinate in highway-env's frame, where positive is right of travel) is
    ``right``. On the racetrack lane 1 lies right of lane 0 all the way round, so ``{"right": 1}`` from
    lane 0 and ``{"left": 0}`` from lane 1. The coach says the side's steering word (``Says.steer_right``).
    """
    ego = env.vehicle
    a, b, i = ego.lane_index
    lanes = env.road.network.graph[a][b]
    out: dict[str, int] = {}
    for j in (i - 1, i + 1):
        if 0 <= j < len(lanes):
            _, lat = lanes[j].local_coordinates(ego.position)
            out["right" if lat < 0 else "left"] = j
    return dict(sorted(out.items()))  # left before right: pass on the left where both are possible


@dataclass(frozen=True)
class LaneTraffic:
    """The nearest cars ahead of and behind the ego in one lane (centre to centre, along the ego's heading)."""

    ahead_m: float
    """distance to the nearest car ahead (inf: none within RADIUS_M)"""
    ahead_closing_mps: float
    """the ego's speed minus that car's (> 0: the ego catches up with it)"""
    behind_m: float
    """distance to the nearest car behind (or alongside: 0 <= distance)"""
    behind_closing_mps: float
    """that car's speed minus the ego's (> 0: it catches up with the ego)"""

    def clear(self, clear_m: float, horizon_s: float) -> bool:
        """No car within ``clear_m`` ahead or behind, nor one that would close to it within ``horizon_s``."""
        ahead = self.ahead_m > clear_m + max(self.ahead_closing_mps, 0.0) * horizon_s
        behind = self.behind_m > clear_m + max(self.behind_closing_mps, 0.0) * horizon_s
        return bool(ahead and behind)


def nearby_edges(network, edge: tuple[str, str], hops: int = 2) -> set[tuple[str, str]]:
    """``edge`` and the road segments up to ``hops`` before and after it (the racetrack is one closed loop).

    A lane index alone does not say where a car is: the racetrack folds back on itself, and a car 30 m
    away on the far side of the loop, driving the other way, has a lane 0 and a lane 1 too.
    """
    order = [(a, b) for a, tos in network.graph.items() for b in tos]
    succ = {a: b for a, b in order}
    pred = {b: a for a, b in order}
    out = {edge}
    back = fwd = edge
    for _ in range(hops):
        back = (pred.get(back[0], back[0]), back[0])
        fwd = (fwd[1], succ.get(fwd[1], fwd[1]))
        out |= {back, fwd}
    return out


def _in_lane(v, edges: set[tuple[str, str]], lane: int) -> bool:
    """In ``lane`` near the ego, or changing into it (an IDM car's target lane)."""
    return any(
        idx is not None and tuple(idx[:2]) in edges and idx[2] == lane
        for idx in (getattr(v, "lane_index", None), getattr(v, "target_lane_index", None))
    )


def lane_traffic(env, lane: int) -> LaneTraffic:
    """The nearest cars ahead and behind the ego in ``lane`` (in it or changing into it, on the road segments near
    the ego, driving its way)."""
    ego = env.vehicle
    edges = nearby_edges(env.road.network, tuple(ego.lane_index[:2]))
    fwd_dir = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    ahead, ahead_c, behind, behind_c = np.inf, 0.0, np.inf, 0.0
    for v in env.road.vehicles:
        if v is ego or not _in_lane(v, edges, lane) or np.cos(v.heading - ego.heading) < 0:
            continue
        d = v.position - ego.position
        if float(np.hypot(*d)) > RADIUS_M:
            continue
        fwd = float(d @ fwd_dir)
        along = float(v.speed * np.cos(v.heading - ego.heading))
        if fwd > 0 and fwd < ahead:
            ahead, ahead_c = fwd, float(ego.speed - along)
        elif fwd <= 0 and -fwd < behind:
            behind, behind_c = -fwd, float(along - ego.speed)
    return LaneTraffic(ahead, ahead_c, behind, behind_c)
