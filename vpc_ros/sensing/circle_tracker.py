"""Stable ids for posts across scans: nearest-neighbour matching of circle centres with a gate."""

import numpy as np
from scipy.optimize import linear_sum_assignment


class CircleTracker:
    """Give each fitted post an id that it keeps from scan to scan.

    Centres (m) must be in one frame for every update (the world, or the odometry frame: in the
    scan frame a moving robot moves every post).  A centre takes the id of the track whose last
    centre is nearest (one-to-one, least total distance) when within ``gate`` (m); otherwise it
    starts a new id (0, 1, 2 ... never reused).  A track unmatched for more than ``max_missed``
    consecutive updates is forgotten.
    """

    def __init__(self, gate=0.3, max_missed=2):
        if not gate > 0:
            raise ValueError(f'gate must be > 0 (m); got {gate!r}')
        if not (isinstance(max_missed, int) and max_missed >= 0):
            raise ValueError(f'max_missed must be an integer >= 0; got {max_missed!r}')
        self.gate = float(gate)
        self.max_missed = max_missed
        self.tracks = {}                # id -> [centre (2,), missed updates]
        self.next_id = 0

    def update(self, centres):
        """Ids (list of int, one per centre (K, 2) [x, y] m, same order) after matching this scan."""
        centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        ids = [None] * len(centres)
        known = list(self.tracks)
        if known and len(centres):
            previous = np.array([self.tracks[k][0] for k in known])
            dist = np.linalg.norm(centres[:, None, :] - previous[None, :, :], axis=-1)
            rows, cols = linear_sum_assignment(np.where(dist <= self.gate, dist, 1e6))
            for i, j in zip(rows, cols):
                if dist[i, j] <= self.gate:
                    ids[i] = known[j]
        matched = set(ids)
        for k in known:
            if k not in matched:
                self.tracks[k][1] += 1
                if self.tracks[k][1] > self.max_missed:
                    del self.tracks[k]
        for i, c in enumerate(centres):
            if ids[i] is None:
                ids[i] = self.next_id
                self.next_id += 1
            self.tracks[ids[i]] = [c.copy(), 0]
        return ids
