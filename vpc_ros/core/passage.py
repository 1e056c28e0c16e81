"""Shortest collision-free passage of a disc robot among circles, on a grid then shortened.

The free space is the plane minus the inflated circles (each circle's centre with
radius r_o + inflation, inflation = d_s + r_r and any margin): a point robot there is
the disc robot keeping d_s.  :func:`shortest_passage` finds the shortest 8-connected
path on a square grid (Dijkstra, scipy.sparse.csgraph) and shortens it by line of
sight (each vertex joined to the farthest later vertex whose straight segment stays
free), so its length is that of the visibility-graph path to within the grid's
resolution.  Any frame: the world for the scene generator, the robot frame at k for
the escape (vpc_ros.core.escape).  Lengths in m.
"""

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph


def segment_clearance(a, b, circles):
    """Least distance (No,) m from the segment a-b to each circle's edge (negative: it enters).

    a, b (2,) m; circles (No, 3) [x, y, r].
    """
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ab = b - a
    length2 = float(ab @ ab)
    rel = circles[:, :2] - a
    t = np.clip(rel @ ab / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(circles))
    return np.linalg.norm(rel - t[:, None] * ab, axis=1) - circles[:, 2]


def path_length(points):
    """Length (m) of a polyline (n, 2)."""
    points = np.asarray(points, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def _shorten(points, circles):
    """The polyline with each vertex joined to a far later vertex it sees (a free segment).

    From each vertex: the last vertex if it is seen, else a bisection for the farthest seen
    one (neighbouring grid cells always see each other).
    """
    def sees(i, j):
        return not np.any(segment_clearance(points[i], points[j], circles) < 0.0)

    out, i, last = [points[0]], 0, len(points) - 1
    while i < last:
        if sees(i, last):
            j = last
        else:
            lo, hi = i + 1, last           # lo seen, hi not
            while hi - lo > 1:
                mid = (lo + hi) // 2
                lo, hi = (mid, hi) if sees(i, mid) else (lo, mid)
            j = lo
        out.append(points[j])
        i = j
    return np.array(out)


def shortest_passage(start, goal, circles, inflation, resolution=0.05, margin=1.0, blocked=None):
    """The shortest free path (n, 2) m from ``start`` to ``goal`` (both (2,)), or None if none.

    circles (No, 3) [x, y, r_o] m are inflated by ``inflation`` (m); the grid of
    ``resolution`` (m) covers the box around start, goal and the circles grown by
    ``margin`` (m).  Start or goal inside an inflated circle: None.  ``blocked``:
    extra circles (M, 3) the path must avoid as they are (not inflated), e.g. to
    force another homotopy class.  The path starts at ``start`` and ends at ``goal``.
    """
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    grown = np.column_stack((circles[:, :2], circles[:, 2] + inflation))
    if blocked is not None:
        grown = np.vstack((grown, np.asarray(blocked, dtype=float).reshape(-1, 3)))
    if len(grown) and np.any(np.linalg.norm(grown[:, :2] - start, axis=1) < grown[:, 2]):
        return None
    if len(grown) and np.any(np.linalg.norm(grown[:, :2] - goal, axis=1) < grown[:, 2]):
        return None
    if not len(grown) or np.all(segment_clearance(start, goal, grown) >= 0.0):
        return np.array([start, goal])
    corners = np.vstack((start, goal, grown[:, :2] - grown[:, 2:], grown[:, :2] + grown[:, 2:]))
    low, high = corners.min(axis=0) - margin, corners.max(axis=0) + margin
    nx, ny = (np.ceil((high - low) / resolution).astype(int) + 1)
    xs, ys = low[0] + resolution * np.arange(nx), low[1] + resolution * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys, indexing='ij')
    cells = np.column_stack((gx.ravel(), gy.ravel()))
    free = np.ones(len(cells), dtype=bool)
    for x, y, r in grown:
        free &= (cells[:, 0] - x) ** 2 + (cells[:, 1] - y) ** 2 >= r * r
    index = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = index[:nx - di, max(0, -dj):ny - max(0, dj)].ravel()    # (i, j) -> (i + di, j + dj)
        b = index[di:, max(0, dj):ny - max(0, -dj)].ravel()
        keep = free[a] & free[b]
        rows.append(a[keep])
        cols.append(b[keep])
        weights.append(np.full(int(keep.sum()), resolution * np.hypot(di, dj)))
    graph = scipy.sparse.coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                                    shape=(nx * ny, nx * ny)).tocsr()

    def nearest_free(p):
        """The free cell nearest p that sees p (a free segment), or None."""
        order = np.argsort(np.linalg.norm(cells - p, axis=1))
        for c in order[:64]:
            if free[c] and np.all(segment_clearance(p, cells[c], grown) >= 0.0):
                return int(c)
        return None

    source, target = nearest_free(start), nearest_free(goal)
    if source is None or target is None:
        return None
    dist, pred = scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=source,
                                               return_predecessors=True)
    if not np.isfinite(dist[target]):
        return None
    chain = [target]
    while chain[-1] != source:
        chain.append(int(pred[chain[-1]]))
    points = np.vstack((start, cells[chain[::-1]], goal))
    return _shorten(points, grown)
