"""A compiled (Numba) scanner for the OBJ files exporters write: the fast path of
:func:`mi_normalmap.io.obj.parse_obj`.

One pass over the file's bytes parses ``v``/``vt``/``vn`` numbers and resolves ``f`` corners
(any mix of ``v``, ``v/vt``, ``v//vn``, ``v/vt/vn``; negative indices), and records where
``usemtl``/``mtllib`` names and skipped keywords are. It gives *exactly* what the Python
path gives or gives up (status != 0), and the Python path, which also writes the error
messages, takes over. It gives up on anything it does not know to reproduce bit for bit:
bytes outside printable ASCII (other than tab, CR, LF, VT, FF), line continuations, numbers
that are not plain decimals with at most 15 significant digits and a power of ten up to 22
(so that ``m * 10**e`` or ``m / 10**-e`` is one correctly rounded operation, as ``strtod``),
and every malformed statement.

:func:`scan` reads one run of whole lines; :func:`scan_obj` cuts a large file into runs
(:func:`cut_lines`), scans them on threads and joins them. A pre-pass (:func:`line_count`,
eight bytes per step) sizes the arrays and finds the bytes the scan does not reproduce.
:func:`weld` numbers the corners' ``(v, vt, vn)`` rows.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from .._aot import njit

OK = 0
GIVE_UP = 1
DEFER = 2

_POW10 = np.array([10.0 ** i for i in range(23)], np.float64)


@njit(cache=True, nogil=True, inline="always")
def _is_space(c):
    return c == 32 or c == 9                     # (CR, VT, FF end a line, as splitlines)


@njit(cache=True, nogil=True, inline="always")
def _is_eol(c):
    return c == 10 or c == 13 or c == 11 or c == 12


@njit(cache=True, nogil=True, inline="always")
def _float(data, i, n, pow10):
    """Parse a decimal ``[+-]digits[.digits][(e|E)[+-]digits]`` at ``data[i]``:
    (value, next index, status): ``OK``; ``GIVE_UP`` (not such a token); ``DEFER`` (such a
    token, but not one correctly rounded by one operation here: parsed afterwards by
    Python's ``float``, as correctly rounded as ``strtod``)."""
    neg = False
    if i < n and (data[i] == 45 or data[i] == 43):
        neg = data[i] == 45
        i += 1
    m = np.int64(0)
    digits = 0                                   # significant digits kept in m
    seen = False
    hard = False
    exp10 = 0
    while i < n and 48 <= data[i] <= 57:
        seen = True
        if m != 0 or data[i] != 48:
            if digits >= 15:
                hard = True
            else:
                m = m * 10 + (data[i] - 48)
                digits += 1
        i += 1
    if i < n and data[i] == 46:
        i += 1
        while i < n and 48 <= data[i] <= 57:
            seen = True
            if m == 0 and data[i] == 48:
                exp10 -= 1
            elif digits >= 15:
                hard = True
            else:
                m = m * 10 + (data[i] - 48)
                digits += 1
                exp10 -= 1
            i += 1
    if not seen:
        return 0.0, i, GIVE_UP
    if i < n and (data[i] == 101 or data[i] == 69):
        i += 1
        eneg = False
        if i < n and (data[i] == 45 or data[i] == 43):
            eneg = data[i] == 45
            i += 1
        if not (i < n and 48 <= data[i] <= 57):
            return 0.0, i, GIVE_UP
        e = 0
        while i < n and 48 <= data[i] <= 57:
            if e < 100000:
                e = e * 10 + (data[i] - 48)
            i += 1
        exp10 += -e if eneg else e
    if i < n and not (_is_space(data[i]) or _is_eol(data[i]) or data[i] == 35):
        return 0.0, i, GIVE_UP                   # "1.5x", "1/2": not a number token
    if hard or (m != 0 and (exp10 > 22 or exp10 < -22)):
        return 0.0, i, DEFER
    if m == 0:
        v = 0.0
    elif exp10 >= 0:
        v = np.float64(m) * pow10[exp10]
    else:
        v = np.float64(m) / pow10[-exp10]
    return (-v if neg else v), i, OK


@njit(cache=True, nogil=True, inline="always")
def _int(data, i, n):
    """Parse ``[+-]digits`` at ``data[i]``: (value, next index, ok)."""
    neg = False
    if i < n and (data[i] == 45 or data[i] == 43):
        neg = data[i] == 45
        i += 1
    if not (i < n and 48 <= data[i] <= 57):
        return 0, i, False
    v = np.int64(0)
    while i < n and 48 <= data[i] <= 57:
        if v > 10**15:
            return 0, i, False
        v = v * 10 + (data[i] - 48)
        i += 1
    return (-v if neg else v), i, True


@njit(cache=True, nogil=True, inline="always")
def _skip_space(data, i, n):
    while i < n and _is_space(data[i]):
        i += 1
    return i


@njit(cache=True, nogil=True, inline="always")
def _line_end(data, i, n):
    """Index of the end of the line's content (a ``#`` or the end of line) from ``i``."""
    while i < n and not _is_eol(data[i]) and data[i] != 35:
        i += 1
    return i


@njit(cache=True, nogil=True, inline="always")
def _next_line(data, i, n):
    while i < n and not _is_eol(data[i]):
        i += 1
    return i + 1


@njit(cache=True, nogil=True, inline="always")
def _number(data, i, n, pow10, defer, nd, kind, slot):
    """:func:`_float` at ``data[i]``, a deferred token recorded as row ``nd`` of ``defer``
    (``kind``: 0 v, 1 vt, 2 vn; ``slot``: the value's flat index; its byte range):
    ``(value, next index, status, rows of defer used)``."""
    t0 = i
    x, i, st = _float(data, i, n, pow10)
    if st == DEFER:
        defer[nd, 0], defer[nd, 1], defer[nd, 2], defer[nd, 3] = kind, slot, t0, i
        nd += 1
    return x, i, st, nd


@njit(cache=True, nogil=True, inline="always")
def _byte_odd_eol(c):
    """(odd, eol) of one byte ``c``: eol for LF, CR, VT, FF; odd for what the scan does not
    reproduce: bytes >= 127, control bytes other than tab and the line ends, ``\\``."""
    eol = np.int32(c == 10) | np.int32(c == 13) | np.int32(c == 11) | np.int32(c == 12)
    odd = np.int32(c >= 127) | (np.int32(c < 32) & ~(eol | np.int32(c == 9))) \
        | np.int32(c == 92)
    return odd, eol


@njit(cache=True, nogil=True, inline="always")
def _at_least(y, t):
    """0x80 in each byte of the uint64 ``y`` (bytes < 128) whose value is >= ``t``, else 0:
    ``byte + 128 - t`` sets the byte's top bit exactly then, and never carries out of it."""
    return (y + np.uint64(0x0101010101010101) * np.uint64(128 - t)) \
        & np.uint64(0x8080808080808080)


@njit(cache=True, nogil=True,
      aot="uint8[::1], int64, int64")
def line_count(data, lo, hi):
    """``(1 + number of line-end bytes, odd)`` over ``data[lo:hi]``: line ends are LF, CR,
    VT, FF; ``odd`` != 0 where a byte is one the scan does not reproduce (see
    :func:`_byte_odd_eol`; the count is exact where ``odd`` is 0). Eight bytes at a time (as one uint64: per-byte comparisons
    without carries), the unaligned ends byte by byte."""
    lines = 1
    odd = np.int32(0)
    a = min(hi, lo + (-lo) % 8)
    b = a + (hi - a) // 8 * 8
    for i in range(lo, a):
        o, e = _byte_odd_eol(data[i])
        lines += e
        odd |= o
    for i in range(b, hi):
        o, e = _byte_odd_eol(data[i])
        lines += e
        odd |= o
    words = data[a:b].view(np.uint64)
    high = np.uint64(0x8080808080808080)
    low7 = np.uint64(0x7f7f7f7f7f7f7f7f)
    ones = np.uint64(0x0101010101010101)
    bad = np.uint64(0)
    count = np.uint64(0)
    for k in range(words.shape[0]):
        x = words[k]
        y = x & low7
        g9, g14, g32 = _at_least(y, 9), _at_least(y, 14), _at_least(y, 32)
        eol = _at_least(y, 10) & ~g14                                      # 10 .. 13
        count += ((eol >> np.uint64(7)) * ones) >> np.uint64(56)         # bytes set in eol
        bad |= (x & high) | _at_least(y, 127) | (~g9 & high) | (g14 & ~g32) \
            | (_at_least(y, 92) & ~_at_least(y, 93))                        # (92: '\\')
    return lines + np.int64(count), odd | np.int32(bad != np.uint64(0))


@njit(cache=True, nogil=True,
      aot="uint8[::1], int64, int64, float64[::1]")
def scan(data, lo, hi, pow10):
    """Scan the bytes ``data[lo:hi]`` (uint8) of an OBJ file: the whole file, or a run of
    whole lines of it (``lo`` is 0 or follows a line end; ``hi`` is the file's end or follows
    a line end), so that runs can be scanned on several threads and joined (see
    :func:`scan_obj`). Counts and indices are the run's own; byte ranges index ``data``.
    Returns a tuple:

    status, v (nv, 3) f8, vt (nvt, 2) f8, vn (nvn, 3) f8, corners (C, 3) i8 (0-based, -1 where
    absent), sizes (P,) i8, polygon_usemtl (P,) i8 (index of the ``usemtl`` statement in
    effect, -1 none before the run's first), usemtl (U, 2) i8 byte ranges of the names, mtllib
    (L, 2) i8 ranges of the rest of each ``mtllib`` line, skipped (S, 2) i8 ranges of the
    skipped keywords, defer (D, 4) i8 deferred numbers (pool, flat index, byte range), neg
    (K,) i8 flat indices into ``corners`` of negative (relative) indices, and top (3,) i8 the
    largest index per column outside ``neg`` (-1 none).

    A negative index counts back from the elements defined before it. In a run that starts
    the file (``lo == 0``) it is resolved here (or the scan gives up); in a later run it is
    left as (elements of the run before it) + index and listed in ``neg``: the caller adds the
    elements of the earlier runs.
    """
    n = hi
    # Upper bounds: one statement per line.
    lines, odd = line_count(data, lo, hi)
    v = np.empty((lines, 3), np.float64)
    vt = np.empty((lines, 2), np.float64)
    vn = np.empty((lines, 3), np.float64)
    sizes = np.empty(lines, np.int64)
    poly_mtl = np.empty(lines, np.int64)
    usemtl = np.empty((lines, 2), np.int64)
    mtllib = np.empty((lines, 2), np.int64)
    skipped = np.empty((lines, 2), np.int64)
    defer = np.empty((3 * lines, 4), np.int64)    # (pool, flat index, start, end)
    nd = 0
    cap = max(16, (hi - lo) // 4)
    corners = np.empty((cap, 3), np.int64)
    ncap = 16
    neg = np.empty(ncap, np.int64)
    nneg = 0
    top = np.full(3, -1, np.int64)
    nv = nvt = nvn = nf = nc = nu = nl = ns = 0
    current = -1
    bad = (0, v[:0], vt[:0], vn[:0], corners[:0], sizes[:0], poly_mtl[:0], usemtl[:0],
           mtllib[:0], skipped[:0], defer[:0], neg[:0], top)
    if odd:                                      # printable ASCII, tab and line ends only
        return (GIVE_UP,) + bad[1:]
    i = lo
    while i < n:
        i = _skip_space(data, i, n)
        if i >= n:
            break
        c = data[i]
        if _is_eol(c) or c == 35:                 # blank line or comment
            i = _next_line(data, i, n)
            continue
        k0 = i
        while i < n and not (_is_space(data[i]) or _is_eol(data[i]) or data[i] == 35):
            i += 1
        klen = i - k0
        if klen == 1 and data[k0] == 118:                                   # v
            for j in range(3):
                i = _skip_space(data, i, n)
                x, i, st, nd = _number(data, i, n, pow10, defer, nd, 0, 3 * nv + j)
                if st == GIVE_UP:
                    return (GIVE_UP,) + bad[1:]
                v[nv, j] = x
            nv += 1
            i = _next_line(data, i, n)           # (a w or colours after xyz: ignored)
        elif klen == 2 and data[k0] == 118 and data[k0 + 1] == 116:      # vt
            i = _skip_space(data, i, n)
            x, i, st, nd = _number(data, i, n, pow10, defer, nd, 1, 2 * nvt)
            if st == GIVE_UP:
                return (GIVE_UP,) + bad[1:]
            vt[nvt, 0] = x
            i = _skip_space(data, i, n)
            if i < n and not _is_eol(data[i]) and data[i] != 35:
                y, i, st, nd = _number(data, i, n, pow10, defer, nd, 1, 2 * nvt + 1)
                if st == GIVE_UP:
                    return (GIVE_UP,) + bad[1:]
                vt[nvt, 1] = y
            else:
                vt[nvt, 1] = 0.0
            nvt += 1
            i = _next_line(data, i, n)
        elif klen == 2 and data[k0] == 118 and data[k0 + 1] == 110:      # vn
            for j in range(3):
                i = _skip_space(data, i, n)
                x, i, st, nd = _number(data, i, n, pow10, defer, nd, 2, 3 * nvn + j)
                if st == GIVE_UP:
                    return (GIVE_UP,) + bad[1:]
                vn[nvn, j] = x
            nvn += 1
            i = _next_line(data, i, n)
        elif klen == 1 and data[k0] == 102:                                 # f
            count = 0
            while True:
                i = _skip_space(data, i, n)
                if i >= n or _is_eol(data[i]) or data[i] == 35:
                    break
                if nc >= cap:
                    cap *= 2
                    grown = np.empty((cap, 3), np.int64)
                    grown[:nc] = corners[:nc]
                    corners = grown
                for col in range(3):
                    corners[nc, col] = -1
                col = 0
                while True:
                    if i < n and (48 <= data[i] <= 57 or data[i] == 45 or data[i] == 43):
                        k, i, ok = _int(data, i, n)
                        if not ok or k == 0:
                            return (GIVE_UP,) + bad[1:]
                        before = nv if col == 0 else (nvt if col == 1 else nvn)
                        if k > 0:
                            corners[nc, col] = k - 1
                            top[col] = max(top[col], k - 1)
                        elif lo == 0:
                            if before + k < 0:
                                return (GIVE_UP,) + bad[1:]
                            corners[nc, col] = before + k
                            top[col] = max(top[col], before + k)
                        else:                    # resolved by the caller
                            corners[nc, col] = before + k
                            if nneg >= ncap:
                                ncap *= 2
                                more = np.empty(ncap, np.int64)
                                more[:nneg] = neg[:nneg]
                                neg = more
                            neg[nneg] = 3 * nc + col
                            nneg += 1
                    elif col == 0:
                        return (GIVE_UP,) + bad[1:]      # no v index
                    if i < n and data[i] == 47:          # '/'
                        col += 1
                        if col > 2:
                            return (GIVE_UP,) + bad[1:]
                        i += 1
                        continue
                    break
                if i < n and not (_is_space(data[i]) or _is_eol(data[i]) or data[i] == 35):
                    return (GIVE_UP,) + bad[1:]
                nc += 1
                count += 1
            if count < 3:
                return (GIVE_UP,) + bad[1:]
            sizes[nf] = count
            poly_mtl[nf] = current
            nf += 1
            i = _next_line(data, i, n)
        elif klen == 6 and data[k0] == 117 and data[k0 + 1] == 115 and data[k0 + 2] == 101 \
                and data[k0 + 3] == 109 and data[k0 + 4] == 116 and data[k0 + 5] == 108:
            s0 = _skip_space(data, i, n)                                       # usemtl
            usemtl[nu, 0], usemtl[nu, 1] = s0, _line_end(data, s0, n)
            current = nu
            nu += 1
            i = _next_line(data, i, n)
        elif klen == 6 and data[k0] == 109 and data[k0 + 1] == 116 and data[k0 + 2] == 108 \
                and data[k0 + 3] == 108 and data[k0 + 4] == 105 and data[k0 + 5] == 98:
            s0 = _skip_space(data, i, n)                                       # mtllib
            mtllib[nl, 0], mtllib[nl, 1] = s0, _line_end(data, s0, n)
            nl += 1
            i = _next_line(data, i, n)
        else:
            skipped[ns, 0], skipped[ns, 1] = k0, i
            ns += 1
            i = _next_line(data, i, n)
    return (OK, v[:nv], vt[:nvt], vn[:nvn], corners[:nc], sizes[:nf], poly_mtl[:nf],
            usemtl[:nu], mtllib[:nl], skipped[:ns], defer[:nd], neg[:nneg], top)


#: Files from this size up are scanned as several runs of lines on threads (the scan
#: holds no GIL); smaller ones in one run (a thread costs more than it saves there).
THREADED_BYTES = 4 << 20
#: Most runs (threads) one file is cut into.
MAX_RUNS = 4
_EOLS = (b"\n", b"\r", b"\v", b"\f")


def default_runs(size: int) -> int:
    """How many runs (one thread each) a file of ``size`` bytes is scanned as: one below
    :data:`THREADED_BYTES`, else the CPU cores (at most :data:`MAX_RUNS`);
    ``$MI_NORMALMAP_OBJ_THREADS`` overrides."""
    env = os.environ.get("MI_NORMALMAP_OBJ_THREADS", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env)
    if size < THREADED_BYTES:
        return 1
    return max(1, min(os.cpu_count() or 1, MAX_RUNS))


def cut_lines(data: bytes, runs: int) -> list[int]:
    """Offsets ``0 = c_0 < c_1 < ... < c_k = len(data)`` that cut ``data`` into at most
    ``runs`` runs of whole lines of about equal size: each inner cut follows a line end
    (LF, CR, VT or FF, the bytes that end a line here) found within 1 MiB after the
    ``j / runs`` point; a cut with no line end there is left out."""
    n = len(data)
    cuts = [0]
    for j in range(1, runs):
        p = max(n * j // runs, cuts[-1])
        found = [q for q in (data.find(e, p, p + (1 << 20)) for e in _EOLS) if q >= 0]
        if found and min(found) + 1 < n:
            cuts.append(min(found) + 1)
    cuts.append(n)
    return sorted(set(cuts))


def _scan_runs(buf: np.ndarray, cuts: list[int]) -> list[tuple]:
    if len(cuts) == 2:
        return [scan(buf, 0, buf.size, _POW10)]
    with ThreadPoolExecutor(len(cuts) - 1) as pool:
        return list(pool.map(lambda lo_hi: scan(buf, lo_hi[0], lo_hi[1], _POW10),
                             zip(cuts[:-1], cuts[1:])))


def _join(parts: list[tuple]):
    """One :func:`scan` result (resolved, no ``neg``) from those of consecutive runs, or
    None where a negative index reaches before the file's first element."""
    if len(parts) == 1:
        return parts[0][1:11] + (parts[0][12],)
    counts = np.array([[len(p[1]), len(p[2]), len(p[3]), len(p[7])] for p in parts], np.int64)
    base = np.zeros_like(counts)
    base[1:] = np.cumsum(counts[:-1], axis=0)           # elements (v, vt, vn, usemtl) before
    v, vt, vn, corners, sizes, usemtl, mtllib, skipped = (
        np.concatenate([p[k] for p in parts]) for k in (1, 2, 3, 4, 5, 7, 8, 9))
    top = np.max([p[12] for p in parts], axis=0)
    flat = corners.reshape(-1)
    start = 0
    carry = -1                                          # the usemtl in effect before a run
    poly_mtl, defer = [], []
    for p, b in zip(parts, base):
        neg = p[11] + 3 * start
        if neg.size:
            col = neg % 3
            flat[neg] += b[col]
            if flat[neg].min() < 0:
                return None                             # the Python path names it
            np.maximum.at(top, col, flat[neg])
        m = p[6]
        poly_mtl.append(np.where(m < 0, carry, m + b[3]))
        if len(p[7]):
            carry = int(b[3]) + len(p[7]) - 1
        d = p[10].copy()
        d[:, 1] += np.array([3, 2, 3], np.int64)[d[:, 0]] * b[d[:, 0]]
        defer.append(d)
        start += len(p[4])
    return (v, vt, vn, corners, sizes, np.concatenate(poly_mtl), usemtl, mtllib, skipped,
            np.concatenate(defer), top)


def scan_obj(data: bytes, runs: int | None = None):
    """:func:`scan` of ``data``, cut into ``runs`` runs of lines scanned on as many threads
    (default :func:`default_runs`), or None where the Python path must decide (see the
    module docstring). Names are decoded: ``(v, vt, vn, corners, sizes, polygon_material,
    materials, mtllibs, skipped, top)`` with ``polygon_material`` indexing ``materials``
    (names in order of first ``usemtl``), ``mtllibs`` a list, ``skipped`` a dict keyword ->
    count and ``top`` (3,) the largest ``v``, ``vt``, ``vn`` index of the corners (-1 none)."""
    buf = np.frombuffer(data, np.uint8)
    if buf.size == 0:
        return None
    parts = _scan_runs(buf, cut_lines(data, default_runs(buf.size) if runs is None else runs))
    if any(p[0] != OK for p in parts):
        return None
    joined = _join(parts)
    if joined is None:
        return None
    v, vt, vn, corners, sizes, poly_mtl, usemtl, mtllib, skipped, defer, top = joined
    pools = (v.reshape(-1), vt.reshape(-1), vn.reshape(-1))
    for pool, flat, start, end in defer.tolist():       # rare: tiny/huge or long numbers
        pools[pool][flat] = float(data[start:end])
    text = lambda r: data[r[0]:r[1]].decode("ascii")  # noqa: E731
    materials: dict[str, int] = {}
    index = np.array([materials.setdefault(text(r).strip(), len(materials)) for r in usemtl]
                     + [-1], np.int64)
    polygon_material = index[poly_mtl]                # (-1 -> the appended -1)
    mtllibs = [name for r in mtllib for name in text(r).split()]
    counts: dict[str, int] = {}
    for r in skipped:
        key = text(r)
        counts[key] = counts.get(key, 0) + 1
    return (v, vt, vn, corners, sizes, polygon_material, tuple(materials), mtllibs, counts,
            top)


@njit(cache=True, nogil=True,
      aot="int64[:, ::1], int64, int64, int64")
def weld(corners, n_v, vt_span, vn_span):
    """``np.unique(corners, axis=0, return_inverse=True)`` for (C, 3) int64 ``(v, vt, vn)``
    corners (``0 <= v < n_v``; ``-1 <= vt < vt_span - 1``, ``-1 <= vn < vn_span - 1``) without a
    global sort: corners are bucketed by ``v`` (a stable counting sort) and each bucket's
    distinct ``(vt, vn)`` are sorted in place (a bucket is the few corners of one position).

    Returns ``(first, inverse)``: (V,) int64 index of a corner with each unique row, rows in
    lexicographic order, and (C,) int64 the unique row of every corner.

    Files with one ``(vt, vn)`` per ``v`` (``f a/a/a``, ``f a//a``, ``f a``: what exporters
    write for meshes without seams in the index lists) take a quicker path: one pass finds
    that (and the first corner of each ``v``), the rows are then the used ``v`` in order."""
    C = corners.shape[0]
    first_of = np.full(n_v, -1, np.int64)
    one = True
    for c in range(C):
        v = corners[c, 0]
        f = first_of[v]
        if f < 0:
            first_of[v] = c
        elif corners[c, 1] != corners[f, 1] or corners[c, 2] != corners[f, 2]:
            one = False
            break
    if one:
        rank = np.empty(n_v, np.int64)
        first = np.empty(n_v, np.int64)
        n = 0
        for v in range(n_v):
            if first_of[v] >= 0:
                first[n] = first_of[v]
                rank[v] = n
                n += 1
        inverse = np.empty(C, np.int64)
        for c in range(C):
            inverse[c] = rank[corners[c, 0]]
        return first[:n], inverse
    start = np.zeros(n_v + 1, np.int64)
    for c in range(C):
        start[corners[c, 0] + 1] += 1
    for v in range(n_v):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    order = np.empty(C, np.int64)
    for c in range(C):
        v = corners[c, 0]
        order[fill[v]] = c
        fill[v] += 1
    inverse = np.empty(C, np.int64)
    first = np.empty(C, np.int64)
    key = np.empty(0, np.int64)
    n = 0
    for v in range(n_v):
        a, b = start[v], start[v + 1]
        if a == b:
            continue
        c0 = order[a]
        same = True
        for j in range(a + 1, b):
            c = order[j]
            if corners[c, 1] != corners[c0, 1] or corners[c, 2] != corners[c0, 2]:
                same = False
                break
        if same:                                  # one (vt, vn) at this position (f a/a/a)
            first[n] = c0
            for j in range(a, b):
                inverse[order[j]] = n
            n += 1
            continue
        m = b - a
        if key.shape[0] < m:
            key = np.empty(2 * m, np.int64)
        for j in range(m):
            c = order[a + j]
            key[j] = (corners[c, 1] + 1) * vn_span + corners[c, 2] + 1
        rank = np.argsort(key[:m], kind="mergesort")
        prev = -1
        for j in range(m):
            c = order[a + rank[j]]
            if j == 0 or key[rank[j]] != prev:
                prev = key[rank[j]]
                first[n] = c
                n += 1
            inverse[c] = n - 1
    return first[:n], inverse
