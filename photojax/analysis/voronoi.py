"""Voronoi cell areas of disk centres in a periodic box or a bounded rectangle."""
from __future__ import annotations

import numpy as np


def _polygon_area(v: np.ndarray) -> float:
    """Area of the convex polygon with vertices ``v`` (M, 2) in any order (shoelace formula
    after sorting by angle about the centroid)."""
    c = v.mean(0)
    order = np.argsort(np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0]))
    v = v[order]
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def voronoi_areas(centers, *, box=None, bounds=None) -> np.ndarray:
    """Voronoi cell area of every centre, (N,).

    Args:
      centers: (N, 2) ``(x, y)``.
      box: ``(Lx, Ly)`` of a periodic box with origin 0 (3 x 3 periodic images are added).
      bounds: ``(xmin, ymin, xmax, ymax)`` of a bounded frame: cells are clipped to the
        rectangle exactly (each centre is mirrored across the four edges, whose bisectors are
        the edges themselves). Centres must lie inside.

    Exactly one of ``box`` / ``bounds``. The areas tile the box / rectangle.
    """
    from scipy.spatial import Voronoi

    c = np.asarray(centers, float)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centers must have shape (N, 2), got {c.shape}")
    n = len(c)
    if (box is None) == (bounds is None):
        raise ValueError("give exactly one of box=(Lx, Ly) (periodic) or bounds=(xmin, ymin, xmax, ymax)")
    if n == 0:
        return np.zeros(0)
    if box is not None:
        L = np.broadcast_to(np.asarray(box, float), (2,))
        c = np.mod(c, L)
        shifts = np.array([(i, j) for i in (0, -1, 1) for j in (0, -1, 1)], float) * L
        pts = (c[None] + shifts[:, None]).reshape(-1, 2)
    else:
        x0, y0, x1, y1 = map(float, bounds)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"bounds must be (xmin, ymin, xmax, ymax) with max > min, got {bounds}")
        if np.any((c[:, 0] < x0) | (c[:, 0] > x1) | (c[:, 1] < y0) | (c[:, 1] > y1)):
            raise ValueError("all centers must lie inside bounds")
        mirrors = [c, c * [-1, 1] + [2 * x0, 0], c * [-1, 1] + [2 * x1, 0], c * [1, -1] + [0, 2 * y0],
                   c * [1, -1] + [0, 2 * y1]]
        pts = np.concatenate(mirrors)
        if n < 3:  # Qhull needs some spread: add far corners (outside every original cell)
            big = 10 * max(x1 - x0, y1 - y0)
            pts = np.concatenate([pts, [[x0 - big, y0 - big], [x1 + big, y0 - big], [x0 - big, y1 + big],
                                        [x1 + big, y1 + big]]])
    vor = Voronoi(pts)
    areas = np.empty(n)
    for i in range(n):
        reg = vor.regions[vor.point_region[i]]
        if len(reg) == 0 or -1 in reg:
            areas[i] = np.nan
        else:
            areas[i] = _polygon_area(vor.vertices[reg])
    return areas
