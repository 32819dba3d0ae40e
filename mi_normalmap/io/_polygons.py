"""Polygon helpers shared by the mesh format modules (:mod:`.ply`, :mod:`.obj`)."""
from __future__ import annotations

import numpy as np

__all__ = ["fan_triangulate"]

def fan_triangulate(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation of polygons stored back to back.

    Polygon ``i`` has ``counts[i] >= 3`` corners, stored at positions ``start_i ...
    start_i + counts[i] - 1`` of a flat corner array (``start_i`` = sum of the earlier
    counts). Its triangles are ``(c0, c1, c2), (c0, c2, c3), ...`` around its first corner
    ``c0``, which keeps the polygon's winding (and so its normal) and is how Mitsuba's OBJ loader
    and most tools triangulate convex polygons.

    Args:
        counts: (P,) integer corner counts, each >= 3 (checked by the caller).

    Returns:
        ``(corners, polygon)``: (T, 3) int64 positions into the flat corner array, with
        ``T = sum(counts - 2)``, and (T,) int64 index of the polygon each triangle came from.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.size and counts.min() == 3 and counts.max() == 3:     # triangles already
        polygon = np.arange(counts.size, dtype=np.int64)
        return np.arange(3 * counts.size, dtype=np.int64).reshape(-1, 3), polygon
    starts = np.cumsum(counts) - counts                       # (P,)
    per_poly = counts - 2                                     # triangles per polygon
    polygon = np.repeat(np.arange(counts.size, dtype=np.int64), per_poly)   # (T,)
    first_tri = np.cumsum(per_poly) - per_poly                # (P,)
    k = np.arange(polygon.size, dtype=np.int64) - first_tri[polygon] + 1    # 1 .. count-2
    c0 = starts[polygon]
    return np.stack([c0, c0 + k, c0 + k + 1], axis=1), polygon
