""":class:`~rl_eval.envs.track.Track` with the same poses, bit for bit, for less numpy overhead.

``Track.pose`` searches a window of centreline samples around the last pose with
``idx = (j + np.arange(a, b)) % n`` and fancy indexing. Those indices are the slice ``j + a : j + b``
(or, where the window wraps around the lap, the end of the lap then its start), in the same
order, so the slice (or the two slices, concatenated) minus the position is the same array as
``xy[idx] - position``, and the squares, row sums and ``argmin`` (first index on ties) are the same (a row sum of two numbers is their one addition). The nearest sample's squared distance, ``np.sum((xy[j] - p) ** 2)`` of two
squares, is ``dx * dx + dy * dy`` (numpy squares by multiplying and adds two numbers in order).
The first search (no last pose) runs ``Track.pose`` itself.
"""

from __future__ import annotations

import numpy as np

from rl_eval.envs.track import Track, TrackPose


class FastTrack(Track):
    """:class:`Track`, with :meth:`pose` taking slices instead of index arrays."""

    def pose(self, position: np.ndarray, heading: float) -> TrackPose:
        last = self._last
        if last is None:
            return super().pose(position, heading)
        windows = []
        for k, xy in enumerate(self.xy):
            n = len(xy)
            if last[0] == k:
                lo, hi = last[1] - 15, last[1] + 40
            else:
                c = int(last[1] / self.n[last[0]] * n)
                lo, hi = c - 40, c + 60
            if hi - lo > n or lo < -n or hi > 2 * n:
                return super().pose(position, heading)  # a window longer than the lap
            windows.append((lo, hi))
        px, py = float(position[0]), float(position[1])
        best = None
        for k, xy in enumerate(self.xy):
            lo, hi = windows[k]
            n = len(xy)
            if lo < 0:
                win = np.concatenate((xy[lo + n :], xy[:hi]))
            elif hi > n:
                win = np.concatenate((xy[lo:], xy[: hi - n]))
            else:
                win = xy[lo:hi]
            sq = (win - position) ** 2
            d2 = sq[:, 0] + sq[:, 1]  # = np.sum(sq, axis=1): each row's two squares, added once
            j = (lo + int(d2.argmin())) % n
            dx, dy = float(xy[j, 0]) - px, float(xy[j, 1]) - py
            d = dx * dx + dy * dy
            if best is None or d < best[0]:
                best = (d, k, j)
        _, k, j = best
        return self._pose_at(position, heading, k, j)
