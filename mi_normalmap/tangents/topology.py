"""MikkTSpace's combinatorial half, vectorised in numpy: :class:`TangentTopology`.

MikkTSpace (Morten Mikkelsen's ``mikktspace.c``, the reference Blender, Unity, Unreal and glTF
follow) splits into a *topology* step that only decides which corners share a tangent, and
a *math* step that sums and normalises face tangents. This module is the first; the second
lives in :mod:`mi_normalmap.tangents` (Dr.Jit) and :mod:`mi_normalmap.tangents.numpy_baseline`.

What is reproduced, step by step (names are those of ``mikktspace.c``):

1. **Welding** (``GenerateSharedVerticesIndexList``): vertices whose float32 position,
   normal and UV are all exactly equal (``==``, so ``-0.0 == 0.0``) become one vertex.
2. **Degenerate triangles** (``MARK_DEGENERATE``): two corners at the same position. They
   take no part in grouping and later copy the tangent space of the first non-degenerate
   corner (in face order) of the same welded vertex (``DegenEpilogue``), or keep the
   default ``(1, 0, 0)``, ``w = -1``.
3. **Per-triangle flags** (``InitTriInfo``, float32 arithmetic in the same order):
   ``ORIENT_PRESERVING`` when the doubled signed UV area is ``> 0``; ``GROUP_WITH_ANY``
   ("GWA", the triangle contributes nothing) unless the area and both derivative magnitudes
   ``|vOs|/|area|``, ``|vOt|/|area|`` exceed ``FLT_MIN``.
4. **Neighbours** (``BuildNeighborsFast``): edges are sorted by (min index, max index,
   triangle) and each edge is paired greedily with the first later unpaired triangle that
   has it in the opposite direction (non-manifold edges included).
5. **Groups** (``Build4RuleGroups`` / ``AssignRecur``): around each welded vertex, corners of
   triangles connected through shared edges and with equal orientation form a group. A GWA
   triangle takes the orientation of the first group that reaches it (the algorithm's one
   order dependency), so around vertices touched by GWA triangles the depth-first search
   is replayed sequentially in the reference order; everywhere else groups are the connected
   components of a corner graph, found with a vectorised union-find.

Not reproduced: quads (only triangles are accepted) and the sub-group split of
``GenerateTSpaces``. With the default 180 degree threshold a sub-group splits only where two
projected unit tangents (or bitangents) of one group have a float32 dot product ``<= -1``,
i.e. are antiparallel to within ~0.02 degrees, which takes folded UVs inside one orientation
group; such groups are summed whole here.

The topology depends on faces, on which values are *equal* and on UV orientation, not on the
values themselves otherwise: build it once and reuse it across calls and AD iterations while
the mesh keeps its connectivity and UV layout.

:meth:`TangentTopology.sum_plan` derives from it how the Dr.Jit kernels form the group sums
without a scatter-reduction (fixed-width gather tables, :class:`SumPlan`) and which corners
share a result (the (group, vertex, sign) pairs).
"""
from __future__ import annotations

import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .numpy_baseline import FLT_MIN, vertex_normals
from .parallel import PARALLEL_MIN_FACES, parallel as _parallel, ranges as _ranges  # noqa: F401
from .parallel import threads as _threads

__all__ = ["SENTINEL", "SUM_WIDTH", "SumPlan", "TangentTopology", "build_topology",
           "build_topology_numpy", "cache_get", "cache_put", "clear_topology_cache",
           "fast_unit_normals", "numba_available", "sum_plan", "sum_plan_numpy", "topology_key"]

F32 = np.float32


@dataclass(eq=False)
class TangentTopology:
    """Cached MikkTSpace topology of one triangle mesh (all arrays numpy, original face order).

    Build with :meth:`build` (or :func:`mi_normalmap.tangents.TangentTopology.build`); pass
    it as ``topology=`` to :func:`~mi_normalmap.tangents.corner_tangents` /
    ``corner_tangents_dr`` with ``method="mikktspace"``.

    Attributes:
        n_vertices, n_faces: mesh size V, F.
        faces: (F, 3) int32 vertex indices the topology was built for.
        has_uvs: whether UVs were given (without UVs: welding ignores UVs and every face uses
            Mitsuba's no-UV derivative ``dp_du = p1 - p0``).
        weld: (V,) int32 welded vertex id.
        degenerate: (F,) bool, two corners at one position (MikkTSpace ``MARK_DEGENERATE``).
        contrib_faces: (Fc,) int32 faces whose tangent enters the sums (not degenerate, not GWA).
        face_sign: (F,) float32 +-1, ``+1`` where the UV area is positive (``ORIENT_PRESERVING``).
        corner_group: (F, 3) int32 group each contributing corner adds into, -1 elsewhere.
        corner_out: (F, 3) int32 group whose tangent a corner outputs, -1 for the default.
        corner_sign: (F, 3) float32 output sign ``w`` (``-1`` for default corners).
        n_groups: number of tangent spaces (groups).
        n_sequential: corners whose grouping needed the sequential replay (GWA neighbourhoods).
        timings: seconds per build stage (and ``sum_plan`` once :meth:`sum_plan` ran).
    """

    n_vertices: int
    n_faces: int
    faces: np.ndarray
    has_uvs: bool
    weld: np.ndarray
    degenerate: np.ndarray
    contrib_faces: np.ndarray
    face_sign: np.ndarray
    corner_group: np.ndarray
    corner_out: np.ndarray
    corner_sign: np.ndarray
    n_groups: int
    n_sequential: int = 0
    timings: dict = field(default_factory=dict)
    #: Per-backend device copies of the tables, keyed by types-namespace name; filled and read
    #: by :func:`mi_normalmap.tangents.kernels._device_topology` (built once per backend).
    device_cache: dict = field(default_factory=dict, repr=False)
    _plan: "SumPlan | None" = field(default=None, repr=False)

    @classmethod
    def build(cls, positions, uvs, faces, normals=None) -> "TangentTopology":
        """Validate the mesh and build its topology (numpy in; Dr.Jit arrays accepted).

        Args:
            positions: (V, 3) vertex positions.
            uvs: (V, 2) texture coordinates as Mitsuba holds them, or None.
            faces: (F, 3) integer vertex indices.
            normals: (V, 3) vertex normals (normalised here), or None for Mitsuba's
                generated angle-weighted normals (:func:`~mi_normalmap.tangents.vertex_normals`).

        Raises:
            ValueError: as :func:`~mi_normalmap.tangents.corner_tangents`.
        """
        from .inputs import check_arrays

        where = "TangentTopology.build"
        P, UV, Fc, N = check_arrays(positions, uvs, faces, normals, where=where)
        if N is None:
            return build_topology(P, UV, Fc, vertex_normals(P, Fc.astype(np.int64)))
        return build_topology(P, UV, Fc, N, unit=False, where=where)

    def sum_plan(self) -> "SumPlan":
        """The :class:`SumPlan` of this topology (built on first use, ~15 ms at 1M faces with
        Numba, ~0.2-0.4 s with numpy alone, recorded in ``timings["sum_plan"]``, then
        cached)."""
        if self._plan is None:
            t0 = time.perf_counter()
            self._plan = sum_plan(self)       # (the module function)
            self.timings["sum_plan"] = time.perf_counter() - t0
        return self._plan

    def summary(self) -> str:
        """One line: sizes, group count and build time."""
        total = sum(self.timings.values())
        return (f"TangentTopology(V={self.n_vertices}, F={self.n_faces}, "
                f"groups={self.n_groups}, contributing faces={len(self.contrib_faces)}, "
                f"degenerate={int(self.degenerate.sum())}, sequential corners="
                f"{self.n_sequential}, built in {total * 1e3:.1f} ms)")


# ---------------------------------------------------------------------------------------
# Build steps
# ---------------------------------------------------------------------------------------
def _bits(n: int) -> int:
    return max(1, int(n - 1).bit_length())


def _weld(P, N, UV):
    """Welded vertex ids (V,) int64, compact, for exact equality of position, normal and UV."""
    V = len(P)
    if V == 0:
        return np.zeros(0, np.int64)
    pb = (P + F32(0)).view(np.uint32).astype(np.uint64)          # + 0 turns -0.0 into +0.0
    h = (pb[:, 0] * np.uint64(0x9E3779B185EBCA87)) ^ (pb[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F))
    h ^= pb[:, 2] * np.uint64(0x165667B19E3779F9)
    ib = np.uint64(_bits(V))
    key = ((h >> ib) << ib) | np.arange(V, dtype=np.uint64)        # sort values, not argsort
    key.sort()
    hs = key >> ib
    idx = (key & ((np.uint64(1) << ib) - np.uint64(1))).astype(np.int64)
    same = hs[1:] == hs[:-1]
    dup = np.zeros(V, bool)
    dup[1:] |= same
    dup[:-1] |= same
    weld = np.arange(V, dtype=np.int64)
    cand = idx[dup]                    # vertices whose position hash is shared: weld exactly
    if cand.size:
        cols = [P[cand], N[cand]] + ([UV[cand]] if UV is not None else [])
        rows = np.ascontiguousarray(np.concatenate(cols, axis=1) + F32(0))
        rows = rows.view(np.dtype((np.void, rows.shape[1] * 4))).ravel()
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
        weld[cand] = cand[first[inverse.ravel()]]
    is_rep = weld == np.arange(V)
    return (np.cumsum(is_rep) - 1)[weld]


def _tri_info(P, UV, F):
    """``InitTriInfo`` in float32: (orientation preserving, contributes) per face."""
    p0, p1, p2 = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    d1, d2 = p1 - p0, p2 - p0
    if UV is None:
        area = np.ones(len(F), F32)
        vos, vot = d1, d2
    else:
        t1, t2, t3 = UV[F[:, 0]], UV[F[:, 1]], UV[F[:, 2]]
        t21x, t21y = t2[:, 0] - t1[:, 0], t2[:, 1] - t1[:, 1]
        t31x, t31y = t3[:, 0] - t1[:, 0], t3[:, 1] - t1[:, 1]
        area = t21x * t31y - t21y * t31x
        vos = t31y[:, None] * d1 - t21y[:, None] * d2
        vot = (-t31x)[:, None] * d1 + t21x[:, None] * d2
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        len_s = np.sqrt(vos[:, 0] * vos[:, 0] + vos[:, 1] * vos[:, 1] + vos[:, 2] * vos[:, 2])
        len_t = np.sqrt(vot[:, 0] * vot[:, 0] + vot[:, 1] * vot[:, 1] + vot[:, 2] * vot[:, 2])
        abs_area = np.abs(area)
        nz = abs_area > FLT_MIN
        safe = np.where(nz, abs_area, F32(1))
        contrib = nz & (len_s / safe > FLT_MIN) & (len_t / safe > FLT_MIN)
    return area > 0, contrib


def _neighbors(cw):
    """``BuildNeighborsFast``: (Fg, 3) neighbour across edge k = (v_k, v_k+1), or -1."""
    Fg = len(cw)
    n = 3 * Fg
    nb = np.full(n, -1, np.int64)
    if Fg == 0:
        return nb.reshape(0, 3)
    a = cw.reshape(-1)
    b = cw[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    vb = _bits(int(cw.max()) + 1)
    ib = _bits(n)
    if 2 * vb + ib <= 63:                 # pack (edge, entry) into one int64 and sort values
        key = (((lo << vb) | hi) << ib) | np.arange(n, dtype=np.int64)
        key.sort()
        order = key & ((1 << ib) - 1)
        ks = key >> ib
    else:
        order = np.lexsort((np.arange(n), hi, lo))
        ks = np.stack([lo[order], hi[order]], axis=1)
    new = np.ones(n, bool)
    new[1:] = (ks[1:] != ks[:-1]) if ks.ndim == 1 else (ks[1:] != ks[:-1]).any(axis=1)
    starts = np.flatnonzero(new)
    lens = np.diff(np.append(starts, n))
    s2 = starts[lens == 2]
    e1, e2 = order[s2], order[s2 + 1]
    opposite = a[e1] == b[e2]
    e1, e2 = e1[opposite], e2[opposite]
    nb[e1] = e2 // 3
    nb[e2] = e1 // 3
    # Non-manifold edges (3+ triangles): replay the reference's greedy pairing in face order.
    for s, length in zip(starts[lens > 2].tolist(), lens[lens > 2].tolist()):
        ents = order[s:s + length].tolist()
        for i, e in enumerate(ents):
            if nb[e] != -1:
                continue
            for e2 in ents[i + 1:]:
                if nb[e2] == -1 and a[e] == b[e2]:
                    nb[e] = e2 // 3
                    nb[e2] = e // 3
                    break
    return nb.reshape(Fg, 3)


def _union_find(n, u, v):
    """Root (smallest node id) of every node of the graph with edges (u, v); numpy only."""
    parent = np.arange(n, dtype=np.int32)             # int32 halves the memory traffic
    u, v = u.astype(np.int32), v.astype(np.int32)
    mark = np.zeros(n, bool)
    mark[u] = True
    mark[v] = True
    nodes = np.flatnonzero(mark).astype(np.int32)
    while u.size:
        pu, pv = parent[u], parent[v]
        keep = pu != pv
        if not keep.any():
            break
        u, v, pu, pv = u[keep], v[keep], pu[keep], pv[keep]
        parent[np.maximum(pu, pv)] = np.minimum(pu, pv)       # hook roots under smaller roots
        while True:                                            # pointer jumping
            pn = parent[nodes]
            ppn = parent[pn]
            if np.array_equal(pn, ppn):
                break
            parent[nodes] = ppn
    return parent


def _corner_of(cw, faces_idx, verts):
    """Index k in 0..2 with ``cw[faces_idx, k] == verts``."""
    return np.argmax(cw[faces_idx] == verts[:, None], axis=1)


def _replay(cw, nb, gwa, orient, seq_vertex, first_gid):
    """``Build4RuleGroups`` + ``AssignRecur`` replayed sequentially for corners at the
    vertices flagged in ``seq_vertex`` (those touched by a GWA triangle).

    Mutates ``orient`` (GWA triangles adopt an orientation). Returns (assigned (3Fg,) group id
    or -1 for the replayed corners, group orientations list, number of replayed corners).
    """
    Fg = len(cw)
    in_seq = seq_vertex[cw].reshape(-1)
    assigned = np.full(3 * Fg, -1, np.int64)
    seeds = np.flatnonzero(in_seq & ~np.repeat(gwa, 3))
    cwl, nbl, gwal = cw.tolist(), nb.tolist(), gwa.tolist()
    orl = orient.tolist()
    asg = assigned.tolist()
    group_orient = []
    gid = first_gid
    for c in seeds.tolist():
        if asg[c] != -1:
            continue
        f, i = divmod(c, 3)
        vert, gor = cwl[f][i], orl[f]
        asg[c] = gid
        group_orient.append(gor)
        stack = [nbl[f][(i + 2) % 3], nbl[f][i]]          # L is visited before R
        while stack:
            t = stack.pop()
            if t < 0:
                continue
            j = cwl[t].index(vert)
            c2 = 3 * t + j
            if asg[c2] != -1:                                # own group or another group
                continue
            if gwal[t] and asg[3 * t] == -1 and asg[3 * t + 1] == -1 and asg[3 * t + 2] == -1:
                orl[t] = gor                                 # first group decides (order!)
            if orl[t] != gor:
                continue
            asg[c2] = gid
            stack.append(nbl[t][(j + 2) % 3])
            stack.append(nbl[t][j])
        gid += 1
    orient[:] = orl
    return np.asarray(asg, np.int64), group_orient, int(in_seq.sum())


def build_topology_numpy(P, UV, F, N) -> TangentTopology:
    """Build a :class:`TangentTopology` from validated float32 arrays (see the module doc):
    the vectorised numpy reference of :func:`build_topology`.

    Args:
        P: (V, 3) float32 positions. UV: (V, 2) float32 or None. F: (F, 3) integer faces.
        N: (V, 3) float32 unit normals (the ones the tangent math will use).
    """
    timings = {}
    t0 = time.perf_counter()
    V, nF = len(P), len(F)
    F = np.asarray(F, np.int64)
    weld = _weld(P, N, UV)
    cw_all = weld[F]
    timings["weld"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    p0, p1, p2 = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    deg = (p0 == p1).all(1) | (p0 == p2).all(1) | (p1 == p2).all(1)
    orient_all, contrib_all = _tri_info(P, UV, F)
    gf = np.flatnonzero(~deg)                       # good faces, original order
    cw = cw_all[gf]
    gwa = ~contrib_all[gf]
    orient = orient_all[gf].copy()
    Fg = len(gf)
    timings["flags"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    nb = _neighbors(cw)
    timings["neighbors"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    Vw = int(weld.max()) + 1 if V else 0
    seq_vertex = np.zeros(Vw, bool)
    seq_vertex[cw[gwa].reshape(-1)] = True
    # corner graph: corner (f, k) ~ corner of neighbour g at the same vertex, equal orientation
    e = np.flatnonzero(nb.reshape(-1) >= 0)
    fi, k = e // 3, e % 3
    gj = nb.reshape(-1)[e]
    sel = (fi < gj) & ~gwa[fi] & ~gwa[gj] & (orient[fi] == orient[gj])
    fi, k, gj = fi[sel], k[sel], gj[sel]
    u_list, v_list = [], []
    for kk in (k, (k + 1) % 3):
        vert = cw[fi, kk]
        ok = ~seq_vertex[vert]
        u_list.append((3 * fi + kk)[ok])
        v_list.append((3 * gj + _corner_of(cw, gj, vert))[ok])
    u = np.concatenate(u_list) if u_list else np.zeros(0, np.int64)
    v = np.concatenate(v_list) if v_list else np.zeros(0, np.int64)
    root = _union_find(3 * Fg, u, v)
    vec = np.flatnonzero(~np.repeat(gwa, 3) & ~seq_vertex[cw].reshape(-1))
    is_root = np.zeros(3 * Fg, bool)
    is_root[vec] = root[vec] == vec
    gid_of_root = np.cumsum(is_root) - 1
    n_vec = int(is_root.sum())
    assigned = np.full(3 * Fg, -1, np.int64)
    assigned[vec] = gid_of_root[root[vec]]
    group_orient = orient[np.flatnonzero(is_root) // 3].tolist()
    n_seq = 0
    if seq_vertex.any():
        asg, seq_orient, n_seq = _replay(cw, nb, gwa, orient, seq_vertex, n_vec)
        m = asg >= 0
        assigned[m] = asg[m]
        group_orient += seq_orient
    g_sign = np.where(np.asarray(group_orient, bool), F32(1), F32(-1))
    timings["groups"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    corner_group = np.full((nF, 3), -1, np.int32)
    corner_out = np.full((nF, 3), -1, np.int32)
    corner_sign = np.full((nF, 3), -1, F32)
    contributing = ~np.repeat(gwa, 3)
    cg = np.where(contributing, assigned, -1).reshape(Fg, 3)
    corner_group[gf] = cg
    corner_out[gf] = assigned.reshape(Fg, 3)
    sign_g = np.where(assigned >= 0, g_sign[np.maximum(assigned, 0)] if len(g_sign) else -1, -1)
    corner_sign[gf] = sign_g.reshape(Fg, 3)
    dfaces = np.flatnonzero(deg)
    if dfaces.size:                                  # DegenEpilogue
        first = np.full(Vw, np.iinfo(np.int64).max, np.int64)
        np.minimum.at(first, cw.reshape(-1), np.arange(3 * Fg))
        src = first[cw_all[dfaces]]
        has = src < 3 * Fg
        srcc = np.where(has, src, 0)
        corner_out[dfaces] = np.where(has, assigned[srcc] if Fg else -1, -1)
        corner_sign[dfaces] = np.where(has, sign_g[srcc] if Fg else -1, -1)
    timings["outputs"] = time.perf_counter() - t0

    return TangentTopology(
        n_vertices=V, n_faces=nF, faces=F.astype(np.int32), has_uvs=UV is not None,
        weld=weld.astype(np.int32), degenerate=deg,
        contrib_faces=gf[~gwa].astype(np.int32),
        face_sign=np.where(orient_all, F32(1), F32(-1)),
        corner_group=corner_group, corner_out=corner_out, corner_sign=corner_sign,
        n_groups=len(group_orient), n_sequential=n_seq, timings=timings)


# ---------------------------------------------------------------------------------------
# How the per-call math forms the group sums (used by the Dr.Jit kernels)
# ---------------------------------------------------------------------------------------
#: Entries one summation step adds (the unrolled width of the Dr.Jit summation kernels).
SUM_WIDTH = 8
#: Marks an unused slot of a summation table (the kernels skip it: masked gather).
SENTINEL = 0xFFFFFFFF


@dataclass(eq=False)
class SumPlan:
    """The MikkTSpace group sums as fixed-width gathers, and the corners' output entries.

    Summing by gathers instead of a scatter-reduction makes the sums deterministic (fixed
    order: face order within a group) and ~2x cheaper on Dr.Jit's LLVM backend, whose
    scatter-add resolves every distinct address of a 16-lane packet in turn.

    Level 0's entries are the contributions of the contributing corners, code ``3 i + k``
    for corner k of ``contrib_faces[i]``. Each table (``SUM_WIDTH``, n) lists per output row
    the (at most ``SUM_WIDTH``) rows of the previous level it sums, padded with
    :data:`SENTINEL`; groups with more contributions are summed in chunks over several
    levels (one level for every mesh whose groups have at most ``SUM_WIDTH`` contributing
    corners). The last table has one column per *pair*.

    A corner's tangent is ``GS(normalize(sum of its group), n of its vertex)`` with a sign
    fixed by the topology, so corners with the same (group, vertex, sign) share it: these
    triples are the pairs. Pairs ``0..n_groups`` are the groups themselves (``n_groups`` is
    MikkTSpace's default frame, no contributions) with one of their corners' vertex and sign;
    on a mesh whose groups sit at one vertex index each these are all of them.

    Attributes:
        tables: list of (SUM_WIDTH, n_l) uint32 tables, the last one per pair.
        pair: (3F,) int64 pair of every corner (corner ``c = 3 f + k``).
        pair_group: (P,) group of every pair (``n_groups`` = the default frame).
        pair_vertex: (P,) vertex of every pair. pair_sign: (P,) float32 w of every pair.
    """

    tables: list
    pair: np.ndarray
    pair_group: np.ndarray
    pair_vertex: np.ndarray
    pair_sign: np.ndarray


def _gather_tables(target: np.ndarray, n_targets: int, width: int = SUM_WIDTH) -> list:
    """Tables that sum the entries with equal ``target`` in fixed-width gather steps.

    Args:
        target: (E,) int target row of every entry (``0 <= target < n_targets``).

    Returns:
        list of (width, n_l) uint32 tables; the last has ``n_targets`` columns, column t
        listing (in entry order) what target t sums from the level before it.
    """
    target = np.asarray(target, np.int64)
    tables = []
    while True:
        order = np.argsort(target, kind="stable")             # entries grouped, entry order
        counts = np.bincount(target, minlength=n_targets)
        start = np.cumsum(counts) - counts
        rank = np.arange(len(target)) - start[target[order]]
        if counts.max(initial=0) <= width:
            table = np.full((width, n_targets), SENTINEL, np.uint32)
            table[rank, target[order]] = order
            tables.append(table)
            return tables
        n_chunks = np.maximum(1, -(-counts // width))
        chunk = (np.cumsum(n_chunks) - n_chunks)[target[order]] + rank // width
        table = np.full((width, int(n_chunks.sum())), SENTINEL, np.uint32)
        table[rank % width, chunk] = order
        tables.append(table)
        target = np.repeat(np.arange(n_targets), n_chunks)   # the chunks are the next entries


def _corner_pairs(topo: TangentTopology):
    """(pair (3F,), pair_group, pair_vertex, pair_sign): see :class:`SumPlan`."""
    G = topo.n_groups
    out = topo.corner_out.reshape(-1).astype(np.int64)
    out[out < 0] = G
    vert = topo.faces.reshape(-1).astype(np.int64)
    sign = topo.corner_sign.reshape(-1)
    rep = np.zeros(G + 1, np.int64)
    rep[out] = np.arange(len(out))                  # some corner of each group represents it
    rep_v, rep_s = vert[rep], sign[rep]
    pair = out.copy()
    other = np.flatnonzero((vert != rep_v[out]) | (sign != rep_s[out]))
    keys = np.stack([out[other], vert[other], (sign[other] > 0).astype(np.int64)], axis=1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    pair[other] = G + 1 + inv.reshape(-1)
    return (pair, np.concatenate([np.arange(G + 1), uniq[:, 0]]),
            np.concatenate([rep_v, uniq[:, 1]]),
            np.concatenate([rep_s, np.where(uniq[:, 2] > 0, F32(1), F32(-1))]).astype(F32))


def sum_plan_numpy(topo: TangentTopology) -> SumPlan:
    """Build the :class:`SumPlan` of ``topo`` (numpy reference; ~0.2 s at 1M faces)."""
    G = topo.n_groups
    cg = topo.corner_group[topo.contrib_faces].reshape(-1).astype(np.int64)
    cg[cg < 0] = G                     # (none in practice) a corner no group owns: unused row
    tables = _gather_tables(cg, G + 1)
    pair, pg, pv, ps = _corner_pairs(topo)
    tables[-1] = np.ascontiguousarray(tables[-1][:, pg])
    tables[-1][:, pg == G] = SENTINEL             # the default frame sums nothing
    return SumPlan(tables=tables, pair=pair, pair_group=pg, pair_vertex=pv, pair_sign=ps)


# ---------------------------------------------------------------------------------------
# The compiled fast path (Numba) and the dispatch
# ---------------------------------------------------------------------------------------
_NUMBA = None
#: ``impl="auto"`` on a mesh below this many faces, while the compiled builder is not loaded
#: yet, uses the numpy builder: loading Numba and the compiled functions costs a new
#: process ~0.5-1 s (more under load), the numpy builder ~2 us per face. Once the numpy
#: builds of a process have cost :data:`NUMBA_LOAD_BUDGET_S` in all, or a bigger mesh
#: came, the compiled builder is loaded and used from then on (identical arrays either way).
LAZY_MAX_FACES = 250_000
NUMBA_LOAD_BUDGET_S = 1.0
_NUMPY_SPENT = [0.0]


def numba_available() -> bool:
    """Whether the compiled topology builder (:mod:`.topology_kernels`) can be used:
    Numba imports and ``MI_NORMALMAP_TOPOLOGY`` is not ``"numpy"`` (loads it)."""
    return _kernels() is not None


def _kernels(load: bool = True):
    """:mod:`.topology_kernels`, or None (Numba missing, ``MI_NORMALMAP_TOPOLOGY=numpy``,
    or not loaded yet, ``load`` False and no ahead-of-time build to load in milliseconds)."""
    global _NUMBA
    if os.environ.get("MI_NORMALMAP_TOPOLOGY", "").lower() == "numpy":
        return None
    if _NUMBA is None:
        from .._aot import status
        if not load and status(__name__ + "_kernels") != "ready":
            return None
        try:
            from . import topology_kernels as kernels
        except ImportError:                    # Numba missing: the numpy builder
            kernels = False
        _NUMBA = kernels
    return _NUMBA or None


def _impl(impl: str, n_faces: int | None = None):
    """The compiled kernels module for ``impl``, or None for the numpy builder; ``auto`` on
    ``n_faces`` faces follows :data:`LAZY_MAX_FACES` (None: any size, load)."""
    if impl not in ("auto", "numba", "numpy"):
        raise ValueError(f"impl={impl!r}; expected 'auto', 'numba' or 'numpy'")
    if impl == "numpy":
        return None
    load = (impl == "numba" or n_faces is None or n_faces >= LAZY_MAX_FACES
            or _NUMPY_SPENT[0] >= NUMBA_LOAD_BUDGET_S)
    k = _kernels(load)
    if impl == "numba" and k is None:
        raise ValueError("impl='numba' but Numba is not importable (pip install numba) or "
                         "MI_NORMALMAP_TOPOLOGY=numpy is set")
    return k


def aligned_empty(shape, dtype, align: int = 64, row_pad: int = 1) -> np.ndarray:
    """An uninitialised C-order array at an ``align``-byte aligned address (Dr.Jit's LLVM
    backend can then wrap it without a copy; see ``tangents._wrap``). With ``row_pad`` > 1
    the rows of a 2-D array are padded to a multiple of ``row_pad`` elements (a strided view,
    so that every row starts aligned too)."""
    shape = tuple(int(x) for x in np.atleast_1d(shape))
    dtype = np.dtype(dtype)
    cols = shape[-1]
    padded = -(-cols // row_pad) * row_pad if len(shape) == 2 else cols
    n = int(np.prod(shape[:-1], dtype=np.int64)) * padded
    buf = np.empty(n * dtype.itemsize + align, np.uint8)
    off = -buf.ctypes.data % align
    out = buf[off:off + n * dtype.itemsize].view(dtype)
    if len(shape) == 2:
        return out.reshape(shape[0], padded)[:, :cols]
    return out.reshape(shape)


class _Scratch:
    """Scratch buffers of the compiled builder, kept between builds (named, grown on
    demand): a new mesh of a size seen before then allocates no fresh memory for them,
    which on some systems (virtual machines) costs more than the computation (~1-2 ms per
    MB of first-touched pages). Freed by :func:`clear_topology_cache`; guarded by a lock."""

    def __init__(self):
        self.bufs: dict = {}
        self.lock = threading.Lock()

    def get(self, name: str, shape, dtype) -> np.ndarray:
        dtype = np.dtype(dtype)
        shape = tuple(int(x) for x in np.atleast_1d(shape))
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        buf = self.bufs.get(name)
        if buf is None or buf.nbytes < nbytes:
            buf = np.empty(max(nbytes + nbytes // 8, 64), np.uint8)
            self.bufs[name] = buf
        return buf[:nbytes].view(dtype).reshape(shape)

    def nbytes(self) -> int:
        return sum(b.nbytes for b in self.bufs.values())


_SCRATCH = _Scratch()


def fast_unit_normals(N, where: str) -> np.ndarray:
    """(V, 3) float32 normals normalised bit-identically to
    :func:`~.inputs.unit_normals` (compiled when Numba is there).

    Raises:
        ValueError: a zero-length row (the message of ``unit_normals``).
    """
    from .inputs import unit_normals

    k = _kernels(load=False)
    if k is None or len(N) == 0:
        return unit_normals(N, where)
    N = np.ascontiguousarray(N, F32)
    out = np.empty(N.shape, F32)
    if not k.unit_normals(N, out, 0, len(N)):
        return unit_normals(N, where)           # raises, naming the row
    return out


def _faces_i32(F) -> np.ndarray:
    """(F, 3) validated indices as C-contiguous int32 (a view of uint32/int32 input)."""
    F = np.ascontiguousarray(F)
    if F.dtype == np.uint32:
        return F.view(np.int32)
    return F if F.dtype == np.int32 else F.astype(np.int32)


def build_topology(P, UV, F, N, *, impl: str = "auto", unit: bool = True,
                   where: str = "build_topology", threads: int | None = None) -> TangentTopology:
    """Build a :class:`TangentTopology` from validated float32 arrays (see the module doc).

    Args:
        P: (V, 3) float32 positions. UV: (V, 2) float32 or None. F: (F, 3) integer faces.
        N: (V, 3) float32 unit normals (the ones the tangent math will use), or with
            ``unit=False`` finite normals as given, normalised here (a zero-length one
            raises the ValueError of :func:`fast_unit_normals`, naming ``where``).
        impl: ``"auto"`` (compiled loops when Numba is there, else numpy), ``"numba"`` or
            ``"numpy"`` (:func:`build_topology_numpy`). Both give identical arrays.
        threads: threads of the compiled builder (None: :func:`_threads`); any number gives
            identical arrays.
    """
    k = _impl(impl, len(F))
    if k is None or len(F) == 0 or len(P) == 0:
        t0 = time.perf_counter()
        topo = build_topology_numpy(P, UV, F, N if unit else fast_unit_normals(N, where))
        _NUMPY_SPENT[0] += time.perf_counter() - t0
        return topo
    with _SCRATCH.lock:
        return _build_numba(k, P, UV, F, N, unit, where, _threads(len(F), threads))


def _build_numba(k, P, UV, F, N, unit, where, nt) -> TangentTopology:
    S = _SCRATCH.get
    timings = {}
    t0 = time.perf_counter()
    P = np.ascontiguousarray(P, F32)
    N = np.ascontiguousarray(N, F32)
    has_uv = UV is not None
    UVc = np.ascontiguousarray(UV, F32) if has_uv else np.zeros((1, 2), F32)
    Fi = _faces_i32(F)
    V, nF = len(P), len(Fi)
    deg = np.empty(nF, np.bool_)
    face_sign = np.empty(nF, F32)
    contrib = S("contrib", nF, np.bool_)
    vr, fr = _ranges(V, nt), _ranges(nF, nt)
    if not unit:
        Nu = S("unit_normals", N.shape, F32)
        if not all(_parallel(k.unit_normals, [(N, Nu, lo, hi) for lo, hi in vr])):
            fast_unit_normals(N, where)     # raises, naming the row
        N = Nu
    good = _parallel(k.tri_flags, [(P, UVc, Fi, has_uv, deg, face_sign, contrib, lo, hi)
                                   for lo, hi in fr])
    timings["flags"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    size = 1 << max(1, int(2 * V - 1).bit_length())
    parts = 1 << (nt.bit_length() - 1)              # a power of two <= nt
    while parts > 1 and size // parts < 2:
        parts //= 2
    weld = np.empty(V, np.int32)
    table = S("weld_table", size, np.int64)
    bits = (P.view(np.uint32), N.view(np.uint32), UVc.view(np.uint32), has_uv, table, weld)
    _parallel(k.weld, [bits + (i, parts) for i in range(parts)])
    n_welded = k.weld_ids(weld)
    timings["weld"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    at = np.concatenate([[0], np.cumsum(good)]).tolist()
    Fg = at[-1]
    gf, cw = S("gf", nF, np.int32), S("cw", (nF, 3), np.int32)
    gwa, orient = S("gwa", nF, np.bool_), S("orient", nF, np.bool_)
    n_contrib = _parallel(k.split_faces, [(Fi, weld, deg, face_sign, contrib, gf, cw, gwa,
                                           orient, lo, hi, at[i])
                                          for i, (lo, hi) in enumerate(fr)])
    cw_deg = k.degenerate_corners(Fi, weld, deg, nF - Fg) if Fg < nF else None
    gf, cw, gwa, orient = gf[:Fg], cw[:Fg], gwa[:Fg], orient[:Fg]
    timings["split"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    nb = S("nb", (Fg, 3), np.int32)
    nb.fill(-1)
    gr, wr = _ranges(Fg, nt), _ranges(n_welded, nt)
    counts = S("edge_counts", (nt, n_welded), np.int32)
    start = S("start", n_welded + 1, np.int32)
    ents = S("edges", 3 * Fg, np.int64)
    _parallel(k.edge_counts, [(cw, lo, hi, counts[i]) for i, (lo, hi) in enumerate(gr)])
    k.bucket_starts(counts, start)
    _parallel(k.fill_edges, [(cw, lo, hi, counts[i], ents) for i, (lo, hi) in enumerate(gr)])
    _parallel(k.pair_edges, [(start, ents, lo, hi, nb) for lo, hi in wr])
    timings["neighbors"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    asg, gor = S("assigned", 3 * Fg, np.int32), S("group_orient", 3 * Fg, np.bool_)
    asg.fill(-1)
    seq = S("seq", n_welded, np.bool_)
    any_gwa = k.seq_vertices(cw, gwa, seq)
    stacks = S("stack", (nt, 2 * Fg + 2), np.int32)
    n_seq = sum(_parallel(k.group_roots, [(cw, nb, gwa, orient, seq, asg, stacks[i], lo, hi)
                                          for i, (lo, hi) in enumerate(wr)]))
    n_groups = k.number_groups(asg, orient, gor)
    if any_gwa:
        n_groups = k.replay_groups(cw, nb, gwa, orient, seq, asg, gor, stacks[0], n_groups)
    timings["groups"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    corner_group = np.empty((nF, 3), np.int32)
    corner_out = np.empty((nF, 3), np.int32)
    corner_sign = np.empty((nF, 3), F32)
    contrib = aligned_empty(sum(n_contrib), np.int32)
    gor = gor[:n_groups]
    # contributing faces before each range of good faces (split_faces counted per face range)
    c_at = [0] + np.cumsum([np.count_nonzero(~gwa[lo:hi]) for lo, hi in gr]).tolist()
    _parallel(k.outputs, [(gf, gwa, asg, gor, corner_group, corner_out, corner_sign, contrib,
                           lo, hi, c_at[i]) for i, (lo, hi) in enumerate(gr)])
    if cw_deg is not None:
        k.degenerate_outputs(deg, cw, cw_deg, asg, gor, S("first", n_welded, np.int32),
                             corner_group, corner_out, corner_sign)
    faces = aligned_empty((nF, 3), np.int32)
    faces[...] = Fi
    timings["outputs"] = time.perf_counter() - t0
    return TangentTopology(
        n_vertices=V, n_faces=nF, faces=faces, has_uvs=has_uv,
        weld=weld, degenerate=deg, contrib_faces=contrib, face_sign=face_sign,
        corner_group=corner_group, corner_out=corner_out, corner_sign=corner_sign,
        n_groups=int(n_groups), n_sequential=int(n_seq), timings=timings)


def sum_plan(topo: TangentTopology, *, impl: str = "auto", threads: int | None = None) -> SumPlan:
    """Build the :class:`SumPlan` of ``topo`` (compiled when Numba is there, else
    :func:`sum_plan_numpy`; identical values; the compiled ``pair`` is uint32). ``threads``:
    as :func:`build_topology` (the gather tables and the pairs are built at once).
    ``"auto"`` never loads Numba for a sum plan (a few percent of the build's cost)."""
    k = _kernels(load=False) if impl == "auto" else _impl(impl)
    if k is None or topo.n_faces == 0:
        return sum_plan_numpy(topo)
    nt = _threads(topo.n_faces, threads)
    with _SCRATCH.lock:
        S = _SCRATCH.get
        G = topo.n_groups
        sentinel = np.uint32(SENTINEL)

        def levels():
            # the gather tables of the sums; the last one written straight into an aligned
            # table with a column per group (the result when the pairs are the groups)
            target = S("targets", 3 * len(topo.contrib_faces), np.int32)
            k.contrib_targets(topo.corner_group, topo.contrib_faces, G, target)
            counts = S("counts", G + 1, np.int32)
            tables = []
            while k.level_counts(target, counts) > SUM_WIDTH:   # groups of > SUM_WIDTH corners
                table, target = k.chunk_level(target, counts, SUM_WIDTH, sentinel)
                tables.append(table)
            last = aligned_empty((SUM_WIDTH, G + 1), np.uint32, row_pad=16)
            k.final_level(target, S("rank", G + 1, np.int32), last, sentinel)
            return tables, last

        def pairs():
            pair = aligned_empty(3 * topo.n_faces, np.uint32)
            return (pair, *k.corner_pairs(topo.corner_out, topo.faces, topo.corner_sign, G,
                                          S("rep", G + 1, np.int32), pair))

        if nt > 1:                                  # independent: on two threads at once
            (tables, last), (pair, pg, pv, ps) = _parallel(lambda f: f(), [(levels,), (pairs,)])
        else:
            (tables, last), (pair, pg, pv, ps) = levels(), pairs()
        if len(pg) == G + 1:                        # pairs 0..G are the groups themselves
            last[:, G] = sentinel                   # the default frame sums nothing
            table = last
        else:
            table = aligned_empty((SUM_WIDTH, len(pg)), np.uint32, row_pad=16)
            k.pair_table(last, pg, G, sentinel, table)
        tables.append(table)
    return SumPlan(tables=tables, pair=pair, pair_group=pg, pair_vertex=pv, pair_sign=ps)


# ---------------------------------------------------------------------------------------
# A cache of topologies keyed on the content of the mesh arrays
# ---------------------------------------------------------------------------------------
#: At most this many topologies are kept, and at most ``CACHE_MAX_FACES`` faces in all
#: (a topology with its sum plan and device copies takes ~250 bytes per face).
CACHE_MAX_ENTRIES = 8
CACHE_MAX_FACES = 4_000_000
_CACHE: "OrderedDict[tuple, TangentTopology]" = OrderedDict()


def _hash_array(k, a, lane: int) -> tuple:
    """256-bit hash of the bytes of the C-contiguous ``a``: the compiled four-lane one
    (``k``: :mod:`.topology_kernels`) or BLAKE2b (``k`` None)."""
    b = a.reshape(-1).view(np.uint8)
    if k is None:
        import hashlib

        return ("b2", hashlib.blake2b(b, digest_size=32).digest())
    h = np.array([0x243F6A8885A308D3, 0x13198A2E03707344, 0xA4093822299F31D0,
                  0x082EFA98EC4E6C89], np.uint64) ^ np.uint64(lane)
    n8 = len(b) // 8
    k.hash_words(b[:8 * n8].view(np.uint64), h)
    tail = b[8 * n8:].tobytes()
    return ("m8", int.from_bytes(tail, "little") if tail else -1) + tuple(int(x) for x in h)


def topology_key(P, UV, F, N) -> tuple:
    """Key of a mesh for the topology cache: shapes, dtypes and a 256-bit content hash of
    the bytes of every array (positions, UVs, faces, normals as given, or None).

    The topology depends on the faces, on which float32 values are equal and on the UV
    orientation, so any change of any value gives another key. The hash is a fast
    non-cryptographic one (eight multiply-xorshift chains per array folded into four 64-bit
    lanes; changing any single 8-byte word always changes it; on this thread) once the
    compiled builder is loaded or for meshes of :data:`LAZY_MAX_FACES` faces and more, else
    BLAKE2b (which needs no Numba; the two never give equal keys, so a mesh first seen
    before Numba was loaded is built once more after). A collision needs two different meshes of the same shapes
    with equal 256-bit hashes.
    """
    k = _kernels(load=len(F) >= LAZY_MAX_FACES)
    arrays = [None if a is None else np.ascontiguousarray(a) for a in (P, UV, F, N)]
    shapes = tuple(None if a is None else (a.shape, a.dtype.str) for a in arrays)

    # on this thread only: corner_tangents launches its vertex kernel on Dr.Jit's threads
    # first, which computes meanwhile (a second hashing thread measured slower on 2 cores)
    return shapes + tuple(None if a is None else _hash_array(k, a, i)
                          for i, a in enumerate(arrays))


def cache_get(key) -> "TangentTopology | None":
    """The cached topology of ``key`` (:func:`topology_key`), or None."""
    topo = _CACHE.get(key)
    if topo is not None:
        _CACHE.move_to_end(key)
    return topo


def cache_put(key, topo: TangentTopology) -> None:
    """Keep ``topo`` under ``key``; evict the least recently used beyond the limits."""
    if topo.n_faces > CACHE_MAX_FACES or CACHE_MAX_ENTRIES <= 0:
        return
    _CACHE[key] = topo
    _CACHE.move_to_end(key)
    while (len(_CACHE) > CACHE_MAX_ENTRIES
           or sum(t.n_faces for t in _CACHE.values()) > CACHE_MAX_FACES):
        _CACHE.popitem(last=False)


def clear_topology_cache() -> None:
    """Forget every cached topology (and the device buffers they hold) and free the
    compiled builder's scratch buffers."""
    _CACHE.clear()
    with _SCRATCH.lock:
        _SCRATCH.bufs.clear()
