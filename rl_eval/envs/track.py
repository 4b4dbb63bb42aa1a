"""A closed track as sampled lane centrelines: progress, lane offset, heading error, curvature ahead.

highway-env answers "where am I on the road" by asking every lane of the network; a lap needs the
answer 10 times a second, plus what the road does 5-30 m ahead (the coach and the observation
both look there). Sampling each lane's centreline once per metre makes all of it a windowed
nearest-point search in numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class TrackPose:
    """Where the car is relative to its lane."""

    lane: int
    """which lane of the track (0 = the first lane of highway-env's racetrack)"""
    index: int
    """nearest centreline sample"""
    progress_m: float
    """arc length from the track's start along lane 0's centreline (wraps each lap)"""
    lateral_m: float
    """signed distance from the lane centre (positive = right of travel direction in highway-env's frame)"""
    heading_error_rad: float
    """car heading minus lane heading, wrapped to [-pi, pi]"""


class Track:
    """Centreline samples of each lane of a closed highway-env road network."""

    def __init__(self, lanes_xy: list[np.ndarray], lanes_heading: list[np.ndarray], step_m: float) -> None:
        self.xy = lanes_xy
        self.heading = lanes_heading
        self.step_m = step_m
        self.n = [len(x) for x in lanes_xy]
        self.length_m = self.n[0] * step_m
        self._last: tuple[int, int] | None = None

    @classmethod
    def from_network(cls, network, step_m: float = 1.0, origin: str = "a") -> "Track":
        """Sample a closed network (e.g. highway-env's racetrack) lane by lane, segment by segment."""
        order = []
        node = origin
        while True:
            nexts = list(network.graph[node].keys())
            if len(nexts) != 1:
                raise ValueError(f"track network: node {node!r} has {len(nexts)} successors; a closed loop needs 1")
            order.append((node, nexts[0]))
            node = nexts[0]
            if node == origin:
                break
            if len(order) > 1000:
                raise ValueError("track network: no closed loop from node {origin!r}")
        n_lanes = min(len(network.graph[a][b]) for a, b in order)
        lanes_xy, lanes_h = [], []
        for k in range(n_lanes):
            pts, hs = [], []
            for a, b in order:
                lane = network.graph[a][b][k]
                s = np.arange(0.0, lane.length, step_m)
                pts.extend(lane.position(si, 0.0) for si in s)
                hs.extend(lane.heading_at(si) for si in s)
            lanes_xy.append(np.asarray(pts, dtype=np.float64))
            lanes_h.append(np.unwrap(np.asarray(hs, dtype=np.float64)))
        return cls(lanes_xy, lanes_h, step_m)

    def reset(self) -> None:
        self._last = None

    def pose(self, position: np.ndarray, heading: float) -> TrackPose:
        """The car's pose relative to the nearest lane centre (windowed search after the first call)."""
        best = None
        for k, xy in enumerate(self.xy):
            n = len(xy)
            if self._last is not None and self._last[0] == k:
                idx = (self._last[1] + np.arange(-15, 40)) % n
                d2 = np.sum((xy[idx] - position) ** 2, axis=1)
                j = int(idx[int(np.argmin(d2))])
            elif self._last is not None:
                # other lane: search near the same fraction of the lap
                c = int(self._last[1] / self.n[self._last[0]] * n)
                idx = (c + np.arange(-40, 60)) % n
                d2 = np.sum((xy[idx] - position) ** 2, axis=1)
                j = int(idx[int(np.argmin(d2))])
            else:
                j = int(np.argmin(np.sum((xy - position) ** 2, axis=1)))
            d = float(np.sum((xy[j] - position) ** 2))
            if best is None or d < best[0]:
                best = (d, k, j)
        _, k, j = best
        return self._pose_at(position, heading, k, j)

    def _pose_at(self, position: np.ndarray, heading: float, k: int, j: int) -> TrackPose:
        """The pose relative to sample ``j`` of lane ``k`` (the nearest); remembered for the next search."""
        self._last = (k, j)
        h = self.heading[k][j]
        t = np.array([np.cos(h), np.sin(h)])
        rel = position - self.xy[k][j]
        along = float(rel @ t)
        lateral = float(-rel[0] * t[1] + rel[1] * t[0])
        frac = (j + along / self.step_m) / self.n[k]
        return TrackPose(
            lane=k,
            index=j,
            progress_m=(frac % 1.0) * self.length_m,
            lateral_m=lateral,
            heading_error_rad=float(_wrap(heading - h)),
        )

    def heading_ahead(self, pose: TrackPose, distances_m: np.ndarray) -> np.ndarray:
        """Lane heading ``d`` metres ahead minus the lane heading here (wrapped), for each distance."""
        k, j = pose.lane, pose.index
        n = self.n[k]
        scale = n / self.n[0]
        idx = (j + np.round(np.asarray(distances_m) * scale / self.step_m).astype(int)) % n
        h = self.heading[k]
        return _wrap(h[idx] - h[j])
