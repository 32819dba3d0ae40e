"""Compiled (Numba) loops of :func:`mi_normalmap.meshes.split_vertices`: the fast path.

Same result, array for array and bit for bit, as the vectorised numpy version kept in
:mod:`mi_normalmap.meshes.trimesh` (``_split_vertices_numpy``, the reference the tests compare
against). The numpy version finds the clusters of every vertex in rounds over corners sorted
by vertex; here one pass in corner order does it, without a sort:

* a corner joins the first cluster of its vertex (in order of creation) whose reference
  corner has the same sign ``w`` and a tangent within the chord tolerance; if there is none,
  the corner starts a new cluster and is its reference. This is the greedy rule of the
  numpy rounds: cluster ``k`` of a vertex is the one made in round ``k``, and its reference
  is the first corner (in corner order) that matches none of the clusters before it.
* clusters are kept as a linked list of reference corners per vertex (most vertices have one;
  a UV seam gives two), so the pass is O(corners x clusters per vertex);
* output vertices are then numbered as the numpy rounds number them: cluster 0 of vertex
  ``i`` keeps ``i``, cluster ``k >= 1`` comes after all clusters of rounds below ``k``, in
  order of vertex index (one counting pass).

The float32 arithmetic is the numpy code's, in the same order: the tangent length
``sqrt((x*x + y*y) + z*z)`` and the squared chord ``(dx*dx + dy*dy) + dz*dz`` as numpy's
``einsum`` sums three products, divisions and comparisons in float32, no fused multiply-add.
Built ahead of time by ``make setup`` (:mod:`mi_normalmap._aot`), else compiled by Numba on
first use and cached on disk (``cache=True``); they release the GIL either way.
"""
from __future__ import annotations

import numpy as np
from .._aot import njit

#: :func:`unit_tangents` status: every corner is valid.
OK = 0
#: :func:`unit_tangents` status: some corner is not (the numpy checks then name it).
INVALID = 1
#: :func:`one_cluster_per_vertex` status: some vertex needs more than one cluster.
SPLIT = 2


@njit(cache=True, nogil=True,
      aot="float32[:, ::1], float32[:, ::1], float32[::1]")
def unit_tangents(ct, t_out, w_out):
    """Validate and normalise (C, 4) float32 corner tangents ``ct`` (C-contiguous) into
    ``t_out`` (C, 3) and ``w_out`` (C,), as ``_check_corner_tangents`` does. Returns ``OK``, or
    ``INVALID`` at the first non-finite value, sign other than +-1, or zero/infinite length."""
    C = ct.shape[0]
    for c in range(C):
        x, y, z, w = ct[c, 0], ct[c, 1], ct[c, 2], ct[c, 3]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and np.isfinite(w)):
            return INVALID
        if w != np.float32(1.0) and w != np.float32(-1.0):
            return INVALID
        length = np.sqrt((x * x + y * y) + z * z)
        if not (length > np.float32(0.0)) or not np.isfinite(length):
            return INVALID
        t_out[c, 0] = x / length
        t_out[c, 1] = y / length
        t_out[c, 2] = z / length
        w_out[c] = w
    return OK


@njit(cache=True, nogil=True,
      aot="float32[:, ::1], uint32[::1], int64, float32, int64[::1], float32[:, ::1], float32[::1]")
def one_cluster_per_vertex(ct, corner_vertex, nv, max_chord2, first_ref, tangent, sign):
    """The case of a mesh that needs no split, in one pass and O(V) memory: every corner
    checked as :func:`unit_tangents` checks it, normalised the same way, and compared with
    the first corner of its vertex as :func:`cluster_corners` compares it.

    Args:
        ct: (C, 4) float32 corner tangents (xyz, w), C-contiguous.
        corner_vertex: (C,) vertex of each corner (the faces, flattened).
        nv: vertex count.
        max_chord2: float32 squared chord of the angle tolerance.
        first_ref: (nv,) int64 out: first corner of each vertex, -1 where no face uses it.
        tangent: (nv, 3) float32 out: the unit tangent of that corner (zeros if unused).
        sign: (nv,) float32 out: its sign ``w`` (+1 if unused).

    Returns:
        ``OK`` when every corner joins the cluster of its vertex's first corner (then the
        outputs are :func:`number_clusters`' ``ref_corner``, ``tangent`` and ``sign``, and the
        labels are the vertices); ``SPLIT`` at the first corner that does not (the outputs are
        then partial: run :func:`unit_tangents` and the general kernels); ``INVALID`` at the
        first corner :func:`unit_tangents` refuses.
    """
    for v in range(nv):
        first_ref[v] = -1
        tangent[v, 0] = np.float32(0.0)
        tangent[v, 1] = np.float32(0.0)
        tangent[v, 2] = np.float32(0.0)
        sign[v] = np.float32(1.0)
    C = ct.shape[0]
    for c in range(C):
        x, y, z, w = ct[c, 0], ct[c, 1], ct[c, 2], ct[c, 3]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and np.isfinite(w)):
            return INVALID
        if w != np.float32(1.0) and w != np.float32(-1.0):
            return INVALID
        length = np.sqrt((x * x + y * y) + z * z)
        if not (length > np.float32(0.0)) or not np.isfinite(length):
            return INVALID
        tx = x / length
        ty = y / length
        tz = z / length
        v = corner_vertex[c]
        if first_ref[v] < 0:
            first_ref[v] = c
            tangent[v, 0] = tx
            tangent[v, 1] = ty
            tangent[v, 2] = tz
            sign[v] = w
            continue
        if sign[v] != w:
            return SPLIT
        dx = tx - tangent[v, 0]
        dy = ty - tangent[v, 1]
        dz = tz - tangent[v, 2]
        if not ((dx * dx + dy * dy) + dz * dz <= max_chord2):
            return SPLIT
    return OK


@njit(cache=True, nogil=True,
      aot="uint32[::1], float32[:, ::1], float32[::1], int64, float32, int64[::1], int64[::1], int64[::1], int64[::1]")
def cluster_corners(corner_vertex, t, w, nv, max_chord2, ref_of_corner, first_ref, next_ref,
                    last_ref):
    """Greedy clusters of the corners of each vertex, in one pass in corner order.

    Args:
        corner_vertex: (C,) vertex of each corner (the faces, flattened).
        t, w: (C, 3) float32 unit tangents and (C,) float32 signs.
        nv: vertex count.
        max_chord2: float32 squared chord of the angle tolerance.
        ref_of_corner: (C,) int64 out: the reference corner of each corner's cluster.
        first_ref: (nv,) int64 out: reference corner of cluster 0 per vertex, -1 if unused.
        next_ref: (C,) int64 out: at a reference corner, the reference of the vertex's next
            cluster (-1 after the last).
        last_ref: (nv,) int64 scratch.

    Returns:
        The largest number of clusters at one vertex.
    """
    C = corner_vertex.shape[0]
    for v in range(nv):
        first_ref[v] = -1
    most = 0
    for c in range(C):
        v = corner_vertex[c]
        r = first_ref[v]
        if r < 0:
            first_ref[v] = c
            last_ref[v] = c
            next_ref[c] = -1
            ref_of_corner[c] = c
            if most < 1:
                most = 1
            continue
        tx, ty, tz, wc = t[c, 0], t[c, 1], t[c, 2], w[c]
        found = -1
        k = 0
        while r >= 0:
            k += 1
            if w[r] == wc:
                dx = tx - t[r, 0]
                dy = ty - t[r, 1]
                dz = tz - t[r, 2]
                if (dx * dx + dy * dy) + dz * dz <= max_chord2:
                    found = r
                    break
            r = next_ref[r]
        if found < 0:                              # a new cluster, number k of the vertex
            next_ref[c] = -1
            next_ref[last_ref[v]] = c
            last_ref[v] = c
            found = c
            if most < k + 1:
                most = k + 1
        ref_of_corner[c] = found
    return most


@njit(cache=True, nogil=True)
def _reference_values(ref_corner, t, w):
    """``(tangent, sign)`` of each output vertex: its reference corner's ``t`` row and ``w``
    ((V', 3) and (V',) float32; zeros and +1 where ``ref_corner`` is -1)."""
    total = ref_corner.shape[0]
    tangent = np.zeros((total, 3), np.float32)
    sign = np.ones(total, np.float32)
    for i in range(total):
        r = ref_corner[i]
        if r >= 0:
            tangent[i, 0] = t[r, 0]
            tangent[i, 1] = t[r, 1]
            tangent[i, 2] = t[r, 2]
            sign[i] = w[r]
    return tangent, sign


@njit(cache=True, nogil=True,
      aot="uint32[::1], float32[:, ::1], float32[::1], int64, int64, int64[::1], int64[::1], int64[::1]")
def number_clusters(corner_vertex, t, w, nv, most, ref_of_corner, first_ref, next_ref):
    """Output vertex of every cluster, numbered as the numpy rounds number them.

    Returns:
        ``(labels, source, ref_corner, tangent, sign)``: (C,) uint32 output vertex of each
        corner; (V',) int64 original vertex of each output vertex; (V',) int64 reference
        corner of each output vertex (-1 for a vertex no face uses); (V', 3) float32 tangent
        and (V',) float32 sign of each output vertex's reference corner (unused vertices:
        zeros and +1, the caller fills in their tangent).
    """
    C = corner_vertex.shape[0]
    if most <= 1:                                   # no splits: labels are the vertices
        labels = np.empty(C, np.uint32)
        for c in range(C):
            labels[c] = corner_vertex[c]
        tangent, sign = _reference_values(first_ref, t, w)
        return labels, np.arange(nv), first_ref.copy(), tangent, sign
    count = np.zeros(most + 2, np.int64)            # clusters made in round k (k >= 1)
    for v in range(nv):
        r = first_ref[v]
        if r < 0:
            continue
        r = next_ref[r]
        k = 1
        while r >= 0:
            count[k] += 1
            r = next_ref[r]
            k += 1
    start = np.zeros(most + 2, np.int64)
    total = nv
    for k in range(1, most + 1):
        start[k] = total
        total += count[k]
    source = np.empty(total, np.int64)
    ref_corner = np.full(total, -1, np.int64)
    label_of_ref = np.empty(C, np.int64)            # set at reference corners only
    for v in range(nv):
        source[v] = v
        r = first_ref[v]
        if r < 0:
            continue
        ref_corner[v] = r
        label_of_ref[r] = v
        r = next_ref[r]
        k = 1
        while r >= 0:
            lab = start[k]
            start[k] += 1
            source[lab] = v
            ref_corner[lab] = r
            label_of_ref[r] = lab
            r = next_ref[r]
            k += 1
    labels = np.empty(C, np.uint32)
    for c in range(C):
        labels[c] = label_of_ref[ref_of_corner[c]]
    tangent, sign = _reference_values(ref_corner, t, w)
    return labels, source, ref_corner, tangent, sign


@njit(cache=True, nogil=True, inline="always")
def _unit(ct, c):
    """(tx, ty, tz, w, ok) of corner ``c``: :func:`unit_tangents`' checks and arithmetic."""
    x, y, z, w = ct[c, 0], ct[c, 1], ct[c, 2], ct[c, 3]
    zero = np.float32(0.0)
    if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and np.isfinite(w)):
        return zero, zero, zero, w, False
    if w != np.float32(1.0) and w != np.float32(-1.0):
        return zero, zero, zero, w, False
    length = np.sqrt((x * x + y * y) + z * z)
    if not (length > zero) or not np.isfinite(length):
        return zero, zero, zero, w, False
    return x / length, y / length, z / length, w, True


@njit(cache=True, nogil=True,
      aot="float32[:, ::1], uint32[::1], int64, float32")
def split_few(ct, corner_vertex, nv, max_chord2):
    """:func:`unit_tangents` + :func:`cluster_corners` + :func:`number_clusters` in memory
    that grows with the corners that split, not with all corners: the case of meshes whose
    vertices mostly keep one cluster (a few seams).

    One pass in corner order compares each corner with the first corner of its vertex
    (cluster 0, per-vertex arrays); the corners that do not join it (the *rest*, in corner
    order) then go through the clusters ``1, 2, ...`` of their vertex exactly as in
    :func:`cluster_corners` (the greedy rule: the first cluster, in order of creation, whose
    reference matches; else a new one). Output vertices are numbered as
    :func:`number_clusters` numbers them.

    Args:
        ct: (C, 4) float32 corner tangents (xyz, w), C-contiguous.
        corner_vertex: (C,) vertex of each corner (the faces, flattened).
        nv: vertex count.
        max_chord2: float32 squared chord of the angle tolerance.

    Returns:
        ``(status, labels, source, ref_corner, tangent, sign)``: ``status`` ``OK``,
        ``INVALID`` (a corner :func:`unit_tangents` refuses) or ``SPLIT`` (more than an
        eighth of the corners leave their first cluster: the general kernels are quicker
        there), the arrays then empty; and :func:`number_clusters`' arrays (unused
        vertices: tangent zeros, sign +1).
    """
    C = ct.shape[0]
    first_ref = np.full(nv, -1, np.int64)
    t0 = np.zeros((nv, 3), np.float32)
    s0 = np.ones(nv, np.float32)
    rest = np.empty(64, np.int64)
    nrest = 0
    most_rest = max(64, C // 8)
    for c in range(C):
        tx, ty, tz, w, ok = _unit(ct, c)
        if not ok:
            return (INVALID, np.empty(0, np.uint32), np.empty(0, np.int64),
                    np.empty(0, np.int64), np.empty((0, 3), np.float32),
                    np.empty(0, np.float32))
        v = corner_vertex[c]
        if first_ref[v] < 0:
            first_ref[v] = c
            t0[v, 0] = tx
            t0[v, 1] = ty
            t0[v, 2] = tz
            s0[v] = w
            continue
        if s0[v] == w:
            dx = tx - t0[v, 0]
            dy = ty - t0[v, 1]
            dz = tz - t0[v, 2]
            if (dx * dx + dy * dy) + dz * dz <= max_chord2:
                continue
        if nrest >= most_rest:                    # many splits: the general kernels
            return (SPLIT, np.empty(0, np.uint32), np.empty(0, np.int64),
                    np.empty(0, np.int64), np.empty((0, 3), np.float32),
                    np.empty(0, np.float32))
        if nrest >= rest.shape[0]:
            grown = np.empty(2 * rest.shape[0], np.int64)
            grown[:nrest] = rest[:nrest]
            rest = grown
        rest[nrest] = c
        nrest += 1
    # the rest: clusters 1, 2, ... per vertex, a linked list of references (rest indices)
    rt = np.empty((nrest, 3), np.float32)
    rw = np.empty(nrest, np.float32)
    for j in range(nrest):
        tx, ty, tz, w, ok = _unit(ct, rest[j])
        rt[j, 0] = tx
        rt[j, 1] = ty
        rt[j, 2] = tz
        rw[j] = w
    head = np.full(nv if nrest else 0, -1, np.int64)
    tail = np.empty(nv if nrest else 0, np.int64)
    nxt = np.empty(nrest, np.int64)
    ref_of = np.empty(nrest, np.int64)
    most = 1
    for j in range(nrest):
        v = corner_vertex[rest[j]]
        r = head[v]
        k = 1                                      # the cluster a new one would be
        found = -1
        while r >= 0:
            k += 1
            if rw[r] == rw[j]:
                dx = rt[j, 0] - rt[r, 0]
                dy = rt[j, 1] - rt[r, 1]
                dz = rt[j, 2] - rt[r, 2]
                if (dx * dx + dy * dy) + dz * dz <= max_chord2:
                    found = r
                    break
            r = nxt[r]
        if found < 0:
            nxt[j] = -1
            if head[v] < 0:
                head[v] = j
            else:
                nxt[tail[v]] = j
            tail[v] = j
            found = j
            if most < k + 1:
                most = k + 1
        ref_of[j] = found
    count = np.zeros(most + 2, np.int64)            # clusters made in round k (k >= 1)
    for v in range(head.shape[0]):
        r = head[v]
        k = 1
        while r >= 0:
            count[k] += 1
            r = nxt[r]
            k += 1
    start = np.zeros(most + 2, np.int64)
    total = nv
    for k in range(1, most + 1):
        start[k] = total
        total += count[k]
    source = np.empty(total, np.int64)
    ref_corner = np.empty(total, np.int64)
    tangent = np.empty((total, 3), np.float32)
    sign = np.empty(total, np.float32)
    for v in range(nv):
        source[v] = v
        ref_corner[v] = first_ref[v]
        tangent[v, 0] = t0[v, 0]
        tangent[v, 1] = t0[v, 1]
        tangent[v, 2] = t0[v, 2]
        sign[v] = s0[v]
    label_of = np.empty(nrest, np.int64)            # set at the rest's references only
    for v in range(head.shape[0]):
        r = head[v]
        k = 1
        while r >= 0:
            lab = start[k]
            start[k] += 1
            source[lab] = v
            ref_corner[lab] = rest[r]
            tangent[lab, 0] = rt[r, 0]
            tangent[lab, 1] = rt[r, 1]
            tangent[lab, 2] = rt[r, 2]
            sign[lab] = rw[r]
            label_of[r] = lab
            r = nxt[r]
            k += 1
    labels = np.empty(C, np.uint32)
    for c in range(C):
        labels[c] = corner_vertex[c]
    for j in range(nrest):
        labels[rest[j]] = label_of[ref_of[j]]
    return OK, labels, source, ref_corner, tangent, sign
