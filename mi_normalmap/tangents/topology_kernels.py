"""MikkTSpace topology as compiled O(n) loops (Numba): the fast path of :func:`build_topology`.

Same result, array for array and bit for bit, as the vectorised numpy builder in
:mod:`mi_normalmap.tangents.topology` (the reference these loops are tested against); the
steps and their names are explained there. What differs is only how each step is done:

* **welding**: one open-addressing hash table over the float32 bit patterns of position,
  unit normal and UV (``-0.0`` folded into ``+0.0``), vertices visited in index order, so the
  welded ids come out in order of first appearance, as numpy's ``unique`` gives them;
* **neighbours**: edges bucketed by their smaller welded vertex with a counting sort (stable,
  so each bucket is in entry order) and paired greedily inside the bucket, which is
  ``BuildNeighborsFast``'s pairing order without a global sort;
* **groups**: a depth-first search per seed corner in corner order (``AssignRecur``) instead
  of a union-find; for vertices untouched by GWA triangles the components are the same and
  numbered in the same order (by their smallest corner), the GWA neighbourhoods are replayed
  afterwards exactly as the numpy builder replays them;
* **sum plan**: the fixed-width gather tables and the (group, vertex, sign) pairs by counting.

Every function is single-threaded, writes into buffers the caller allocates (outputs, and
scratch kept between builds by :mod:`mi_normalmap.tangents.topology`) and releases the GIL;
the steps that can be split take a range (of faces, of welded vertices or of hash
sub-tables) whose writes no other range touches, so :func:`~.topology.build_topology` runs
the ranges on several threads (:mod:`.parallel`) and gets the one-thread arrays bit for bit;
the steps that renumber (``weld_ids``, ``number_groups``) are short sequential passes.
The entry points (``aot=``: their argument types) are built ahead of time by ``make setup``
into an extension that a new process loads in milliseconds without importing Numba
(:mod:`mi_normalmap._aot`). Without it they are compiled by Numba's JIT on first use and
cached on disk (``cache=True``); a new process then pays Numba's import and the cache load
once (0.8-2.7 s measured here, by load), which is why small meshes are built with numpy
until it pays off in that case.

"""
from __future__ import annotations

import numpy as np
from .._aot import njit

F32 = np.float32
_FLT_MIN = np.float32(np.finfo(np.float32).tiny)


# ---------------------------------------------------------------------------------------
# Unit normals (bit-identical to numpy_baseline.normalize)
# ---------------------------------------------------------------------------------------
#: 2**(127 - e) for the exponent field e (the scale ``2**-floor(log2(m))`` of a float32 m
#: whose exponent field is e, clamped as the numpy baseline clamps it).
_POW2_INV = np.array([2.0 ** (127 - min(max(e, 1), 253)) for e in range(256)], np.float32)


@njit(cache=True, nogil=True,
      aot="float32[:, ::1], float32[:, ::1], int64, int64")
def unit_normals(N, out, lo, hi):
    """Rows ``lo:hi`` of the (V, 3) float32 C-contiguous ``N`` normalised as
    ``numpy_baseline.normalize`` into ``out``; returns whether every row had a non-zero
    length."""
    bits = N.view(np.uint32)                          # (N is C-contiguous)
    ok_all = True
    one = np.float32(1.0)
    for i in range(lo, hi):
        x, y, z = N[i, 0], N[i, 1], N[i, 2]
        m = max(abs(x), max(abs(y), abs(z)))
        if not (m > _FLT_MIN):
            out[i, 0], out[i, 1], out[i, 2] = x, y, z
            ok_all = False
            continue
        # 2**-floor(log2(m)) from the exponent bits of m
        ax, ay, az = bits[i, 0] & 0x7FFFFFFF, bits[i, 1] & 0x7FFFFFFF, bits[i, 2] & 0x7FFFFFFF
        mb = max(ax, max(ay, az))                    # |x| ordered as its bit pattern
        s = _POW2_INV[np.int64(mb >> 23) & 0xFF]
        ux, uy, uz = x * s, y * s, z * s
        d = ux * ux + uy * uy + uz * uz
        inv = one / np.sqrt(d)
        out[i, 0], out[i, 1], out[i, 2] = ux * inv, uy * inv, uz * inv
    return ok_all


# ---------------------------------------------------------------------------------------
# Welding
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _key_word(w):
    return np.uint32(0) if w == np.uint32(0x80000000) else w      # -0.0 == +0.0


@njit(cache=True, nogil=True,
      aot="uint32[:, ::1], uint32[:, ::1], uint32[:, ::1], boolean, int64[::1], int32[::1], int64, int64")
def weld(Pb, Nb, UVb, has_uv, table, rep, part, nparts):
    """Representative of every vertex into ``rep`` (V,) int32: the first vertex (in index
    order) with equal bit patterns of P, N (and UV) (``-0.0`` folded); :func:`weld_ids`
    turns them into welded ids. ``*b``: the arrays viewed as uint32; ``table``: (power of
    two >= 2 V,) int64 scratch, split into ``nparts`` (a power of two) sub-tables by the top
    bits of the hash: this call fills sub-table ``part`` and writes ``rep`` of the vertices
    hashed into it, so the parts run at once on separate threads.

    The table is hashed on the position alone (the vertices a seam duplicates probe a few
    slots further); each entry packs 32 bits of the hash above the representative's index,
    so that a probe compares the stored vertex's values only when the hashes agree."""
    V = Pb.shape[0]
    size = table.shape[0]
    bits = 0
    while (1 << bits) < size:
        bits += 1
    shift = np.uint64(64 - bits)
    sub = size // nparts
    base = part * sub
    table[base:base + sub] = -1
    m1 = np.uint64(0x9E3779B185EBCA87)
    m2 = np.uint64(0xC2B2AE3D27D4EB4F)
    m3 = np.uint64(0x165667B19E3779F9)
    low = np.uint64(0xFFFFFFFF)
    for v in range(V):
        x, y, z = _key_word(Pb[v, 0]), _key_word(Pb[v, 1]), _key_word(Pb[v, 2])
        h = (np.uint64(x) | (np.uint64(y) << np.uint64(32))) * m1
        h = (h ^ (h >> np.uint64(29)) ^ np.uint64(z)) * m2
        h = (h ^ (h >> np.uint64(32))) * m3
        slot = np.int64(h >> shift)
        if slot // sub != part:
            continue
        tag = np.int64(h & low) << 32
        while True:
            entry = table[slot]
            if entry == -1:
                table[slot] = tag | v
                rep[v] = v
                break
            if (entry & np.int64(-4294967296)) == tag:
                r = entry & np.int64(0xFFFFFFFF)
                if (_key_word(Pb[r, 0]) == x and _key_word(Pb[r, 1]) == y
                        and _key_word(Pb[r, 2]) == z
                        and _key_word(Nb[r, 0]) == _key_word(Nb[v, 0])
                        and _key_word(Nb[r, 1]) == _key_word(Nb[v, 1])
                        and _key_word(Nb[r, 2]) == _key_word(Nb[v, 2])
                        and (not has_uv or (_key_word(UVb[r, 0]) == _key_word(UVb[v, 0])
                                            and _key_word(UVb[r, 1]) == _key_word(UVb[v, 1])))):
                    rep[v] = r
                    break
            slot = base + ((slot - base + 1) & (sub - 1))


@njit(cache=True, nogil=True,
      aot="int32[::1]")
def weld_ids(rep):
    """Representatives (:func:`weld`) to welded ids in place, in order of first appearance
    (as numpy's ``unique`` numbers them); returns the number of welded vertices."""
    nw = 0
    for v in range(rep.shape[0]):
        r = rep[v]
        if r == v:
            rep[v] = nw
            nw += 1
        else:                                       # r < v: already an id
            rep[v] = rep[r]
    return nw


# ---------------------------------------------------------------------------------------
# Per-triangle flags (InitTriInfo in float32, same operation order as the numpy builder)
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True,
      aot="float32[:, ::1], float32[:, ::1], int32[:, ::1], boolean, boolean[::1], float32[::1], boolean[::1], int64, int64")
def tri_flags(P, UV, F, has_uv, deg, face_sign, contrib, lo, hi):
    """``InitTriInfo`` and ``MARK_DEGENERATE`` for faces ``lo:hi``: writes ``deg`` (F,) bool,
    ``face_sign`` (F,) float32 (+1 where the UV area > 0, else -1) and ``contrib`` (F,) bool
    (not GWA); returns the number of non-degenerate faces in the range. Independent of the
    welding."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    good = 0
    for f in range(lo, hi):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        p0x, p0y, p0z = P[i0, 0], P[i0, 1], P[i0, 2]
        p1x, p1y, p1z = P[i1, 0], P[i1, 1], P[i1, 2]
        p2x, p2y, p2z = P[i2, 0], P[i2, 1], P[i2, 2]
        deg[f] = ((p0x == p1x and p0y == p1y and p0z == p1z)
                  or (p0x == p2x and p0y == p2y and p0z == p2z)
                  or (p1x == p2x and p1y == p2y and p1z == p2z))
        d1x, d1y, d1z = p1x - p0x, p1y - p0y, p1z - p0z
        d2x, d2y, d2z = p2x - p0x, p2y - p0y, p2z - p0z
        if has_uv:
            t21x = UV[i1, 0] - UV[i0, 0]
            t21y = UV[i1, 1] - UV[i0, 1]
            t31x = UV[i2, 0] - UV[i0, 0]
            t31y = UV[i2, 1] - UV[i0, 1]
            area = t21x * t31y - t21y * t31x
            sx, sy, sz = t31y * d1x - t21y * d2x, t31y * d1y - t21y * d2y, t31y * d1z - t21y * d2z
            nt = -t31x
            tx, ty, tz = nt * d1x + t21x * d2x, nt * d1y + t21x * d2y, nt * d1z + t21x * d2z
        else:
            area = one
            sx, sy, sz = d1x, d1y, d1z
            tx, ty, tz = d2x, d2y, d2z
        len_s = np.sqrt(sx * sx + sy * sy + sz * sz)
        len_t = np.sqrt(tx * tx + ty * ty + tz * tz)
        aa = abs(area)
        nz = aa > _FLT_MIN
        safe = aa if nz else one
        contrib[f] = nz and (len_s / safe > _FLT_MIN) and (len_t / safe > _FLT_MIN)
        face_sign[f] = one if area > zero else -one
        good += not deg[f]
    return good


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[::1], boolean[::1], float32[::1], boolean[::1], int32[::1], int32[:, ::1], boolean[::1], boolean[::1], int64, int64, int64")
def split_faces(F, weld_id, deg, face_sign, contrib, gf, cw, gwa, og, lo, hi, at):
    """The non-degenerate faces of ``lo:hi`` written from row ``at`` on (rows in original
    face order): ``gf`` (F,) int32 face, ``cw`` (F, 3) int32 welded corners, ``gwa`` and
    orientation ``og`` (F,) bool. Returns the number of those rows that are not GWA."""
    zero = np.float32(0.0)
    j = at
    n_contrib = 0
    for f in range(lo, hi):
        if not deg[f]:
            gf[j] = f
            cw[j, 0], cw[j, 1], cw[j, 2] = weld_id[F[f, 0]], weld_id[F[f, 1]], weld_id[F[f, 2]]
            gwa[j] = not contrib[f]
            n_contrib += contrib[f]
            og[j] = face_sign[f] > zero
            j += 1
    return n_contrib


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[::1], boolean[::1], int64")
def degenerate_corners(F, weld_id, deg, nd):
    """The welded corners (nd, 3) int32 of the ``nd`` degenerate faces, in face order."""
    cwd = np.empty((nd, 3), np.int32)
    j = 0
    for f in range(F.shape[0]):
        if deg[f]:
            for k in range(3):
                cwd[j, k] = weld_id[F[f, k]]
            j += 1
    return cwd


# ---------------------------------------------------------------------------------------
# Neighbours (BuildNeighborsFast)
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int64, int64, int32[::1]")
def edge_counts(cw, lo, hi, counts):
    """Edges of faces ``lo:hi`` per bucket (their smaller welded vertex) into ``counts``
    (welded V,) int32 (zeroed here)."""
    counts[:] = 0
    for f in range(lo, hi):
        a0, a1, a2 = cw[f, 0], cw[f, 1], cw[f, 2]
        counts[min(a0, a1)] += 1
        counts[min(a1, a2)] += 1
        counts[min(a2, a0)] += 1


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[::1]")
def bucket_starts(counts, start):
    """Exclusive prefix over buckets, parts in order inside a bucket: ``counts`` (parts,
    welded V) becomes each part's fill pointer per bucket, ``start`` (welded V + 1,) the
    buckets' starts (so a bucket lists part 0's entries, then part 1's: entry order)."""
    nparts, nv = counts.shape
    run = 0
    for v in range(nv):
        start[v] = run
        for t in range(nparts):
            c = counts[t, v]
            counts[t, v] = run
            run += c
    start[nv] = run


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int64, int64, int32[::1], int64[::1]")
def fill_edges(cw, lo, hi, fill, ents):
    """Entries of the edges of faces ``lo:hi`` into their buckets (``fill``: this part's
    fill pointers, advanced). Edge k of face f (``e = 3 f + k``) is stored as
    ``hi << 32 | e << 1 | (a == lo)``."""
    for f in range(lo, hi):
        for k in range(3):
            a = cw[f, k]
            b = cw[f, 0 if k == 2 else k + 1]
            if a < b:
                j = fill[a]
                fill[a] = j + 1
                ents[j] = (np.int64(b) << 32) | (np.int64(3 * f + k) << 1) | 1
            else:
                j = fill[b]
                fill[b] = j + 1
                ents[j] = (np.int64(a) << 32) | (np.int64(3 * f + k) << 1)


@njit(cache=True, nogil=True,
      aot="int32[::1], int64[::1], int64, int64, int32[:, ::1]")
def pair_edges(start, ents, vlo, vhi, nb):
    """``BuildNeighborsFast``'s greedy pairing inside the buckets ``vlo:vhi``: writes ``nb``
    (Fg, 3) int32 (pre-filled with -1) for the entries of those buckets only, so disjoint
    bucket ranges run at once. Two entries of one undirected edge run in opposite
    directions iff their last bits differ (``lo != hi``: the faces are not degenerate)."""
    flat = nb.reshape(-1)
    for lo in range(vlo, vhi):
        s0, s1 = start[lo], start[lo + 1]
        for i in range(s0, s1 - 1):
            x = ents[i]
            e = np.int64((x >> 1) & 0x7FFFFFFF)
            if flat[e] != -1:
                continue
            hi = x >> 32
            d = x & 1
            for j in range(i + 1, s1):
                y = ents[j]
                if (y >> 32) != hi or (y & 1) == d:
                    continue
                e2 = np.int64((y >> 1) & 0x7FFFFFFF)
                if flat[e2] == -1:
                    flat[e] = e2 // 3
                    flat[e2] = e // 3
                    break


# ---------------------------------------------------------------------------------------
# Groups (Build4RuleGroups / AssignRecur)
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True,
      aot="int32[:, ::1], boolean[::1], boolean[::1]")
def seq_vertices(cw, gwa, seq):
    """Flags in ``seq`` (welded V,) bool the vertices of GWA faces; returns whether any."""
    seq[:] = False
    any_gwa = False
    for f in range(cw.shape[0]):
        if gwa[f]:
            any_gwa = True
            seq[cw[f, 0]] = True
            seq[cw[f, 1]] = True
            seq[cw[f, 2]] = True
    return any_gwa


@njit(cache=True, nogil=True)
def _dfs(cw, nb, gwa, orient, asg, stack, f, i, label, replay):
    """``AssignRecur`` from corner i of face f: every corner connected to it around its
    vertex with the seed's orientation gets ``label`` (L is visited before R)."""
    vert = cw[f, i]
    g_or = orient[f]
    asg[3 * f + i] = label
    stack[0] = nb[f, (i + 2) % 3]
    stack[1] = nb[f, i]
    top = 2
    while top > 0:
        top -= 1
        t = stack[top]
        if t < 0:
            continue
        j = 0 if cw[t, 0] == vert else (1 if cw[t, 1] == vert else 2)
        c2 = 3 * t + j
        if asg[c2] != -1:
            continue
        if replay and gwa[t] and asg[3 * t] == -1 and asg[3 * t + 1] == -1 \
                and asg[3 * t + 2] == -1:
            orient[t] = g_or                         # the first group decides
        if orient[t] != g_or:
            continue
        asg[c2] = label
        stack[top] = nb[t, (j + 2) % 3]
        stack[top + 1] = nb[t, j]
        top += 2


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[:, ::1], boolean[::1], boolean[::1], boolean[::1], int32[::1], int32[::1], int64, int64")
def group_roots(cw, nb, gwa, orient, seq, asg, stack, vlo, vhi):
    """Pass 0 of the groups at the welded vertices ``vlo:vhi`` not touched by GWA faces:
    a depth-first search (``AssignRecur``) from every unassigned non-GWA corner there, in
    corner order, labelling its group's corners with the seed corner (the group's smallest
    corner; ``asg`` (3 Fg,) int32 pre-filled with -1). A group lies at one vertex, so
    disjoint vertex ranges run at once (``stack``: >= 2 Fg + 2 per range). Returns the
    corners of the range at GWA-touched vertices (the sequential replay's)."""
    Fg = cw.shape[0]
    n_seq = 0
    for f in range(Fg):
        g = gwa[f]
        for i in range(3):
            vert = cw[f, i]
            if vert < vlo or vert >= vhi:
                continue
            if g or seq[vert]:
                n_seq += 1
                continue
            if asg[3 * f + i] == -1:
                _dfs(cw, nb, gwa, orient, asg, stack, f, i, 3 * f + i, False)
    return n_seq


@njit(cache=True, nogil=True,
      aot="int32[::1], boolean[::1], boolean[::1]")
def number_groups(asg, orient, gor):
    """Seed-corner labels (:func:`group_roots`) to group ids in place, numbered in seed
    order (as the sequential search numbers them), orientations into ``gor``; returns the
    number of groups."""
    gid = 0
    for c in range(asg.shape[0]):
        r = asg[c]
        if r == c:
            asg[c] = gid
            gor[gid] = orient[c // 3]
            gid += 1
        elif r >= 0:                                 # r < c: already an id
            asg[c] = asg[r]
    return gid


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[:, ::1], boolean[::1], boolean[::1], boolean[::1], int32[::1], boolean[::1], int32[::1], int64")
def replay_groups(cw, nb, gwa, orient, seq, asg, gor, stack, gid):
    """Pass 1: the groups at GWA-touched vertices, replayed in the reference order after
    the others (numbered from ``gid``), where a GWA triangle adopts the orientation of the
    first group that reaches it (``orient`` is modified). Returns the number of groups."""
    Fg = cw.shape[0]
    for f in range(Fg):
        if gwa[f]:
            continue
        for i in range(3):
            if not seq[cw[f, i]] or asg[3 * f + i] != -1:
                continue
            gor[gid] = orient[f]
            _dfs(cw, nb, gwa, orient, asg, stack, f, i, gid, True)
            gid += 1
    return gid


@njit(cache=True, nogil=True,
      aot="int32[::1], boolean[::1], int32[::1], boolean[::1], int32[:, ::1], int32[:, ::1], float32[:, ::1], int32[::1], int64, int64, int64")
def outputs(gf, gwa, asg, gor, corner_group, corner_out, corner_sign, contrib_faces,
            lo, hi, at):
    """Rows ``lo:hi`` of the good faces into corner_group, corner_out (F, 3) int32 and
    corner_sign (F, 3) float32 (see :class:`~.topology.TangentTopology`), their
    contributing faces into ``contrib_faces`` (Fc,) int32 from ``at`` on."""
    n = at
    for i in range(lo, hi):
        f = gf[i]
        g = gwa[i]
        if not g:
            contrib_faces[n] = f
            n += 1
        for k in range(3):
            a = asg[3 * i + k]
            corner_out[f, k] = a
            corner_group[f, k] = -1 if g else a
            corner_sign[f, k] = (np.float32(1) if gor[a] else np.float32(-1)) if a >= 0 \
                else np.float32(-1)


@njit(cache=True, nogil=True,
      aot="boolean[::1], int32[:, ::1], int32[:, ::1], int32[::1], boolean[::1], int32[::1], int32[:, ::1], int32[:, ::1], float32[:, ::1]")
def degenerate_outputs(deg, cw, cw_deg, asg, gor, first, corner_group, corner_out,
                       corner_sign):
    """``DegenEpilogue``: a degenerate face's corner takes the output of the first
    non-degenerate corner (in face order) of its welded vertex, else the default.
    Scratch: ``first`` (welded V,) int32."""
    Fg = cw.shape[0]
    first[:] = -1
    for c in range(3 * Fg - 1, -1, -1):
        first[cw[c // 3, c % 3]] = c
    j = 0
    for f in range(deg.shape[0]):
        if not deg[f]:
            continue
        for k in range(3):
            corner_group[f, k] = -1
            corner_out[f, k] = -1
            corner_sign[f, k] = -1
            src = first[cw_deg[j, k]]
            if src >= 0:
                a = asg[src]
                corner_out[f, k] = a
                corner_sign[f, k] = ((np.float32(1) if gor[a] else np.float32(-1))
                                     if a >= 0 else np.float32(-1))
        j += 1


# ---------------------------------------------------------------------------------------
# Sum plan
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True,
      aot="int32[::1], int32[::1]")
def level_counts(target, counts):
    """Entries per target into ``counts`` (n_targets,) int32; returns the largest count."""
    counts[:] = 0
    for e in range(target.shape[0]):
        counts[target[e]] += 1
    mx = 0
    for t in range(counts.shape[0]):
        mx = max(mx, counts[t])
    return mx


@njit(cache=True, nogil=True,
      aot="int32[::1], int32[::1], uint32[:, :], uint32")
def final_level(target, rank, table, sentinel):
    """The last level of ``_gather_tables`` into ``table`` (width, n_targets): column t lists
    the entries of target t in entry order. Scratch: ``rank`` (n_targets,) int32."""
    table[:] = sentinel
    rank[:] = 0
    for e in range(target.shape[0]):
        t = target[e]
        table[rank[t], t] = e
        rank[t] += 1


@njit(cache=True, nogil=True,
      aot="int32[::1], int32[::1], int64, uint32")
def chunk_level(target, counts, width, sentinel):
    """A chunked level of ``_gather_tables`` (some target has more than ``width`` entries):
    (table (width, chunks) uint32, the chunks' targets, the next level's entries)."""
    n_targets = counts.shape[0]
    first = np.empty(n_targets, np.int64)
    total = 0
    for t in range(n_targets):
        first[t] = total
        total += max(1, -(-counts[t] // width))
    table = np.full((width, total), sentinel, np.uint32)
    rank = np.zeros(n_targets, np.int64)
    for e in range(target.shape[0]):
        t = target[e]
        r = rank[t]
        table[r % width, first[t] + r // width] = e
        rank[t] += 1
    nxt = np.empty(total, np.int32)
    for t in range(n_targets):
        for c in range(max(1, -(-counts[t] // width))):
            nxt[first[t] + c] = t
    return table, nxt


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[::1], int64, int32[::1]")
def contrib_targets(corner_group, contrib_faces, G, out):
    """Group of each contributing corner into ``out`` (3 Fc,) int32, ``3 i + k`` order
    (-1 -> ``G``)."""
    n = contrib_faces.shape[0]
    for i in range(n):
        f = contrib_faces[i]
        for k in range(3):
            g = corner_group[f, k]
            out[3 * i + k] = G if g < 0 else g


@njit(cache=True, nogil=True,
      aot="int32[:, ::1], int32[:, ::1], float32[:, ::1], int64, int32[::1], uint32[::1]")
def corner_pairs(corner_out, faces, corner_sign, G, rep, pair):
    """``_corner_pairs`` of the numpy builder by counting: writes ``pair`` (3F,) uint32;
    returns (pair_group, pair_vertex, pair_sign) (pairs beyond the groups numbered in sorted
    key order). Scratch: ``rep`` (G + 1,) int32. Arrays (F, 3), C-contiguous."""
    out_f = corner_out.reshape(-1)
    vert = faces.reshape(-1)
    sign = corner_sign.reshape(-1)
    n = out_f.shape[0]
    rep[:] = 0
    vmax = 0
    for c in range(n):
        o = out_f[c]
        o = G if o < 0 else o
        rep[o] = c                                   # the last corner of a group
        pair[c] = o
        vmax = max(vmax, vert[c])
    n_other = 0
    for c in range(n):
        r = rep[pair[c]]
        if vert[c] != vert[r] or sign[c] != sign[r]:
            n_other += 1
    V2 = 2 * (np.int64(vmax) + 1)
    keys = np.empty(n_other, np.int64)
    U = 0
    uniq = keys
    if n_other:
        j = 0
        for c in range(n):
            o = pair[c]
            r = rep[o]
            if vert[c] != vert[r] or sign[c] != sign[r]:
                keys[j] = np.int64(o) * V2 + np.int64(vert[c]) * 2 + (1 if sign[c] > 0 else 0)
                j += 1
        uniq = np.unique(keys)
        U = uniq.shape[0]
        j = 0
        for c in range(n):
            o = pair[c]
            r = rep[o]
            if vert[c] != vert[r] or sign[c] != sign[r]:
                pair[c] = G + 1 + np.searchsorted(uniq, keys[j])
                j += 1
    pg = np.empty(G + 1 + U, np.int64)
    pv = np.empty(G + 1 + U, np.int64)
    ps = np.empty(G + 1 + U, np.float32)
    for g in range(G + 1):
        r = rep[g]
        pg[g] = g
        pv[g] = vert[r]
        ps[g] = sign[r]
    for u in range(U):
        key = uniq[u]
        pg[G + 1 + u] = key // V2
        pv[G + 1 + u] = (key % V2) // 2
        ps[G + 1 + u] = np.float32(1) if key % 2 else np.float32(-1)
    return pg, pv, ps


@njit(cache=True, nogil=True,
      aot="uint32[:, :], int64[::1], int64, uint32, uint32[:, :]")
def pair_table(last, pg, G, sentinel, out):
    """``last[:, pg]`` into ``out`` (width, P), the default frame's columns (``pg == G``)
    unused."""
    W = last.shape[0]
    P = pg.shape[0]
    for r in range(W):
        for p in range(P):
            out[r, p] = sentinel if pg[p] == G else last[r, pg[p]]


# ---------------------------------------------------------------------------------------
# Content hash (the topology cache key)
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True,
      aot="uint64[::1], uint64[::1]")
def hash_words(words, h):
    """Fold a uint64 array into the four 64-bit lanes ``h`` (in place): eight independent
    multiply-xorshift chains over interleaved words (enough in flight that the loop is bound
    by the multiplier's throughput, not its latency), folded pairwise into the four lanes.
    Each step is a bijection of the chain's state for a given word, so changing a single
    word always changes the result."""
    m = np.uint64(0x9E3779B185EBCA87)
    n = words.shape[0]
    a0, a1, a2, a3 = h[0], h[1], h[2], h[3]
    one = np.uint64(1)
    b0, b1, b2, b3 = a0 + one, a1 + one, a2 + one, a3 + one
    s29 = np.uint64(29)
    i = 0
    while i + 8 <= n:
        a0 = (a0 ^ words[i]) * m
        a1 = (a1 ^ words[i + 1]) * m
        a2 = (a2 ^ words[i + 2]) * m
        a3 = (a3 ^ words[i + 3]) * m
        b0 = (b0 ^ words[i + 4]) * m
        b1 = (b1 ^ words[i + 5]) * m
        b2 = (b2 ^ words[i + 6]) * m
        b3 = (b3 ^ words[i + 7]) * m
        a0 ^= a0 >> s29
        a1 ^= a1 >> s29
        a2 ^= a2 >> s29
        a3 ^= a3 >> s29
        b0 ^= b0 >> s29
        b1 ^= b1 >> s29
        b2 ^= b2 >> s29
        b3 ^= b3 >> s29
        i += 8
    while i < n:
        a0 = (a0 ^ words[i]) * m
        a0 ^= a0 >> s29
        i += 1
    # b's folded in through a multiply (a bijection), so a change in one chain shows
    h[0] = (a0 ^ np.uint64(n)) ^ (b0 * m)
    h[1] = a1 ^ (b1 * m)
    h[2] = a2 ^ (b2 * m)
    h[3] = a3 ^ (b3 * m)
