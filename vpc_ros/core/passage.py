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


NEAREST = 64     # cells tried around the start and the goal for the path's first and last cell
_WINDOW = 8      # cells each side of a point where its NEAREST cells are looked for first


def _free_cells(xs, ys, circles):
    """(len(xs), len(ys)) bool: the grid points outside every circle (on an edge: free).

    Each circle tests only the points of its bounding box, widened by a point each side
    (the others are outside it).
    """
    free = np.ones((len(xs), len(ys)), dtype=bool)
    for x, y, r in circles:
        i0, i1 = np.searchsorted(xs, x - r) - 1, np.searchsorted(xs, x + r, side='right') + 1
        j0, j1 = np.searchsorted(ys, y - r) - 1, np.searchsorted(ys, y + r, side='right') + 1
        i0, j0 = max(i0, 0), max(j0, 0)
        free[i0:i1, j0:j1] &= (xs[i0:i1, None] - x) ** 2 + (ys[None, j0:j1] - y) ** 2 >= r * r
    return free


def _nearest_cells(p, xs, ys, cells, resolution):
    """Flat indices of the NEAREST grid points to p (2,), nearest first.

    Looked for in the window of _WINDOW cells around p; the whole grid is sorted only when
    that window cannot hold them all (a point outside it is at least (_WINDOW + 0.5) cells away).
    """
    ny = len(ys)
    ci = int(np.clip(np.rint((p[0] - xs[0]) / resolution), 0, len(xs) - 1))
    cj = int(np.clip(np.rint((p[1] - ys[0]) / resolution), 0, ny - 1))
    i = np.arange(max(ci - _WINDOW, 0), min(ci + _WINDOW + 1, len(xs)))
    j = np.arange(max(cj - _WINDOW, 0), min(cj + _WINDOW + 1, ny))
    window = (i[:, None] * ny + j[None, :]).ravel()
    dist = np.linalg.norm(cells[window] - p, axis=1)
    order = np.argsort(dist, kind='stable')[:NEAREST]
    if len(order) == NEAREST and dist[order[-1]] < (_WINDOW + 0.5) * resolution:
        return window[order]
    return np.argsort(np.linalg.norm(cells - p, axis=1), kind='stable')[:NEAREST]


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
    free = _free_cells(xs, ys, grown).ravel()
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
        """The free cell among the NEAREST cells to p that sees p (a free segment), or None."""
        for c in _nearest_cells(p, xs, ys, cells, resolution):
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
