"""A compiled (Numba) scanner for the OBJ files exporters write: the fast path of
:func:`mi_normalmap.io.obj.parse_obj`.

One pass over the file's bytes parses ``v``/``vt``/``vn`` numbers and resolves ``f`` corners
(any mix of ``v``, ``v/vt``, ``v//vn``, ``v/vt/vn``; negative indices), and records where
``usemtl``/``mtllib`` names and skipped keywords are. It gives *exactly* what the Python
path gives or gives up (status != 0), and the Python path, which also writes the error
messages, takes over. It gives up on anything it does not know to reproduce bit for bit:
bytes outside printable ASCII (other than tab, CR, LF, VT, FF), line continuations and
every malformed statement. Numbers that are plain decimals with at most 18 digits, a
mantissa up to 2**53 and a power of ten up to 22 are ``m * 10**e`` or ``m / 10**-e``, one
correctly rounded operation (as ``strtod``); other decimals are deferred to Python's
``float``.

:func:`scan_into` reads one run of whole lines into arrays numpy made (big ones get
transparent huge pages: a fresh process pays fewer page faults than for Numba's own
allocations); :func:`scan_obj` cuts a large file into runs (:func:`cut_lines`) and scans
them on threads. Two runs share one set of big arrays: the first writes its rows backwards
from a common row, the second forwards from it, so their rows are adjacent and no join
copies them (more runs: one concatenation per pair). A pre-pass (:func:`line_count`, eight
bytes per step) sizes the arrays and finds the bytes the scan does not reproduce.

The scan is one loop with no helper that takes an array (each such call costs Numba's
reference counting: ~14 % of the old scanner's samples), integers for indices, numbers as
an integer mantissa and a power of ten. (Digits eight bytes at a time, SWAR, measured
slower than these byte loops: 0.30 against 0.25 s for the 116 MB torus.) :func:`weld`
numbers the corners' ``(v, vt, vn)`` rows (an O(C) path for ``f a/a/a``); :func:`fan_faces`
and :func:`vertex_arrays` do the rest of the parse's per-vertex and per-face work (what
numpy did in several passes), bit for bit.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from .._aot import njit

OK = 0
GIVE_UP = 1
DEFER = 2

_POW10 = np.array([10.0 ** i for i in range(23)], np.float64)


@njit(cache=True, nogil=True, inline="always")
def _is_stop(c):
    """The byte ends a token: space, tab, a line end or ``#``."""
    return c == 32 or c == 9 or c == 10 or c == 13 or c == 11 or c == 12 or c == 35


#: Most digits a number's mantissa may have for the quick path (10**18 < 2**63: no
#: overflow); a longer one is deferred to Python's ``float``.
_MAX_DIGITS = 18
#: Mantissas up to 2**53 are exact in float64: ``m * 10**e`` (or ``m / 10**-e``), e <= 22,
#: is then one correctly rounded operation (Clinger's fast path), as ``strtod`` rounds.
_EXACT = 2**53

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


#: ``out`` slots of :func:`scan_into` (its counts, the run's own).
(O_STATUS, O_V, O_VT, O_VN, O_C, O_F, O_U, O_L, O_S, O_D, O_NEG, O_NO_VT, O_NO_VN,
 O_TOP) = range(14)
OUT_SIZE = O_TOP + 3
#: :func:`scan_into` status: ``corners`` or ``neg`` were too short (the caller retries with
#: more room).
ROOM = 3


@njit(cache=True, nogil=True, inline="always")
def _reverse_rows(a, lo, hi):
    """Reverse rows ``lo`` .. ``hi`` (both included) of the 2-D array ``a`` in place (once per
    scan, after its loop: the call's reference counting does not matter there)."""
    for k in range((hi - lo + 1) // 2):
        p, q = lo + k, hi - k
        for j in range(a.shape[1]):
            a[p, j], a[q, j] = a[q, j], a[p, j]


@njit(cache=True, nogil=True,
      aot="uint8[::1], int64, int64, float64[::1], int64, float64[:, ::1], float64[:, ::1], "
          "float64[:, ::1], int64[:, ::1], int64[::1], int64[::1], int64[:, ::1], "
          "int64[:, ::1], int64[:, ::1], int64[:, ::1], int64[::1], int64[::1]")
def scan_into(data, lo, hi, pow10, back, v, vt, vn, corners, sizes, poly_mtl, usemtl, mtllib,
              skipped, defer, neg, out):
    """Scan the bytes ``data[lo:hi]`` (uint8) of an OBJ file into arrays the caller made: the
    whole file, or a run of whole lines of it (``lo`` is 0 or follows a line end; ``hi`` is
    the file's end or follows a line end), so that runs can be scanned on several threads
    (see :func:`scan_obj`). Counts and indices are the run's own; byte ranges index ``data``.

    Rows: ``v`` (nv, 3), ``vt`` (nvt, 2), ``vn`` (nvn, 3) f8 values; ``corners`` (C, 3)
    0-based (v, vt, vn), -1 where absent; ``sizes`` / ``poly_mtl`` (P,) corners per polygon
    and the index of the ``usemtl`` statement in effect (-1: none before the run's first).
    With ``back`` = 0 they are written from row 0 on; with ``back`` = 1 from the last row
    backwards, then reversed in place, so that they end up as the *last* rows in file
    order: two runs write into one array from a common row outwards and their rows are
    adjacent, with no join copy. Always from row 0: ``usemtl`` (U, 2) byte ranges of the
    names, ``mtllib`` (L, 2) ranges of the rest of each ``mtllib`` line, ``skipped`` (S, 2)
    ranges of the skipped keywords, ``defer`` (D, 4) deferred numbers (pool 0 v / 1 vt / 2
    vn, flat index in the run's pool, byte range), ``neg`` (K,) flat indices into the run's
    corners of negative (relative) indices.

    ``v``, ``vt``, ``vn``, ``sizes``, ``poly_mtl``, ``usemtl``, ``mtllib``, ``skipped`` need a
    row per line, ``defer`` three (:func:`line_count` gives the lines); ``corners`` and
    ``neg`` too short give status :data:`ROOM`. ``out`` (:data:`OUT_SIZE`,) gets the status
    and the counts (slots ``O_*``; ``O_NO_VT`` / ``O_NO_VN``: corners without a vt / vn),
    ``top`` the largest index per column outside ``neg``.

    A negative index counts back from the elements defined before it. In a run that starts
    the file (``lo == 0``) it is resolved here (or the scan gives up); in a later run it is
    left as (elements of the run before it) + index and listed in ``neg``: the caller adds
    the elements of the earlier runs.

    One loop, no helper that takes an array (each such call costs Numba's reference
    counting), integers for indices, a mantissa and a power of ten for numbers.
    """
    n = hi
    nv = nvt = nvn = nc = nf = nu = nl = ns = nd = nneg = no_vt = no_vn = 0
    top0 = top1 = top2 = -1
    current = -1
    status = np.int64(OK)
    cap_c = corners.shape[0]
    cap_k = neg.shape[0]
    rv, rvt, rvn, rf = v.shape[0] - 1, vt.shape[0] - 1, vn.shape[0] - 1, sizes.shape[0] - 1
    rc = cap_c - 1
    i = lo
    while i < n:
        c = data[i]
        while c == 32 or c == 9:                 # leading blanks
            i += 1
            if i >= n:
                break
            c = data[i]
        if i >= n:
            break
        if c == 10 or c == 13 or c == 11 or c == 12 or c == 35:    # blank line, comment
            while i < n and not (data[i] == 10 or data[i] == 13 or data[i] == 11
                                 or data[i] == 12):
                i += 1
            i += 1
            continue
        k0 = i
        while i < n and not _is_stop(data[i]):
            i += 1
        klen = i - k0
        kind = np.int64(-1)            # 0 v, 1 vt, 2 vn, 3 f, 4 usemtl, 5 mtllib
        c0 = data[k0]
        if klen == 1:
            if c0 == 118:
                kind = np.int64(0)
            elif c0 == 102:
                kind = np.int64(3)
        elif klen == 2 and c0 == 118:
            if data[k0 + 1] == 116:
                kind = np.int64(1)
            elif data[k0 + 1] == 110:
                kind = np.int64(2)
        elif klen == 6:
            if c0 == 117 and data[k0 + 1] == 115 and data[k0 + 2] == 101 \
                    and data[k0 + 3] == 109 and data[k0 + 4] == 116 and data[k0 + 5] == 108:
                kind = np.int64(4)
            elif c0 == 109 and data[k0 + 1] == 116 and data[k0 + 2] == 108 \
                    and data[k0 + 3] == 108 and data[k0 + 4] == 105 and data[k0 + 5] == 98:
                kind = np.int64(5)
        if kind <= 2 and kind >= 0:              # v / vt / vn: numbers
            ncol = np.int64(2) if kind == 1 else np.int64(3)
            count = nv if kind == 0 else (nvt if kind == 1 else nvn)
            if back:
                row = (rv if kind == 0 else (rvt if kind == 1 else rvn)) - count
            else:
                row = count
            for j in range(ncol):
                while i < n and (data[i] == 32 or data[i] == 9):
                    i += 1
                if kind == 1 and j == 1 and (i >= n or data[i] == 10 or data[i] == 13
                                             or data[i] == 11 or data[i] == 12
                                             or data[i] == 35):
                    vt[row, 1] = 0.0             # "vt u": v = 0
                    break
                t0 = i
                minus = False
                if i < n and (data[i] == 45 or data[i] == 43):
                    minus = data[i] == 45
                    i += 1
                m = np.int64(0)
                digits = 0
                exp10 = 0
                while i < n:
                    d = np.int64(data[i]) - 48
                    if d < 0 or d > 9:
                        break
                    if digits < _MAX_DIGITS:
                        m = m * 10 + d
                    digits += 1
                    i += 1
                if i < n and data[i] == 46:      # '.'
                    i += 1
                    f0 = i
                    while i < n:
                        d = np.int64(data[i]) - 48
                        if d < 0 or d > 9:
                            break
                        if digits < _MAX_DIGITS:
                            m = m * 10 + d
                        digits += 1
                        i += 1
                    exp10 = f0 - i
                if digits == 0:
                    status = np.int64(GIVE_UP)
                    break
                if i < n and (data[i] == 101 or data[i] == 69):      # e, E
                    i += 1
                    eneg = False
                    if i < n and (data[i] == 45 or data[i] == 43):
                        eneg = data[i] == 45
                        i += 1
                    if not (i < n and 48 <= data[i] <= 57):
                        status = np.int64(GIVE_UP)
                        break
                    e = 0
                    while i < n and 48 <= data[i] <= 57:
                        if e < 100000:
                            e = e * 10 + (np.int64(data[i]) - 48)
                        i += 1
                    exp10 += -e if eneg else e
                if i < n and not _is_stop(data[i]):
                    status = np.int64(GIVE_UP)     # "1.5x", "1/2": not a number token
                    break
                if digits > _MAX_DIGITS or m > _EXACT or (m != 0 and (exp10 > 22
                                                                     or exp10 < -22)):
                    defer[nd, 0], defer[nd, 1] = kind, ncol * count + j
                    defer[nd, 2], defer[nd, 3] = t0, i
                    nd += 1
                    x = 0.0
                elif m == 0:
                    x = 0.0
                elif exp10 >= 0:
                    x = np.float64(m) * pow10[exp10]
                else:
                    x = np.float64(m) / pow10[-exp10]
                if minus:
                    x = -x
                if kind == 0:
                    v[row, j] = x
                elif kind == 1:
                    vt[row, j] = x
                else:
                    vn[row, j] = x
            if status != OK:
                break
            if kind == 0:
                nv += 1
            elif kind == 1:
                nvt += 1
            else:
                nvn += 1
        elif kind == 3:                          # f
            count = 0
            while True:
                while i < n and (data[i] == 32 or data[i] == 9):
                    i += 1
                if i >= n or data[i] == 10 or data[i] == 13 or data[i] == 11 \
                        or data[i] == 12 or data[i] == 35:
                    break
                if nc >= cap_c:
                    status = np.int64(ROOM)
                    break
                a0 = a1 = a2 = np.int64(-1)
                got = 0                          # bit per column given
                col = 0
                while True:
                    if i < n and (48 <= data[i] <= 57 or data[i] == 45 or data[i] == 43):
                        minus = False
                        if data[i] == 45 or data[i] == 43:
                            minus = data[i] == 45
                            i += 1
                        k = np.int64(0)
                        digits = 0
                        while i < n:
                            d = np.int64(data[i]) - 48
                            if d < 0 or d > 9:
                                break
                            k = k * 10 + d
                            digits += 1
                            if digits > 15:
                                break
                            i += 1
                        if digits == 0 or digits > 15 or k == 0:
                            status = np.int64(GIVE_UP)
                            break
                        before = nv if col == 0 else (nvt if col == 1 else nvn)
                        if not minus:
                            ix = k - 1
                        else:
                            ix = before - k
                            if lo == 0:
                                if ix < 0:
                                    status = np.int64(GIVE_UP)
                                    break
                            else:                # resolved by the caller
                                if nneg >= cap_k:
                                    status = np.int64(ROOM)
                                    break
                                neg[nneg] = 3 * nc + col
                                nneg += 1
                        got |= 1 << col
                        if col == 0:
                            a0 = ix
                        elif col == 1:
                            a1 = ix
                        else:
                            a2 = ix
                        if not minus or lo == 0:
                            if col == 0:
                                top0 = max(top0, ix)
                            elif col == 1:
                                top1 = max(top1, ix)
                            else:
                                top2 = max(top2, ix)
                    elif col == 0:
                        status = np.int64(GIVE_UP)   # no v index
                        break
                    if i < n and data[i] == 47:  # '/'
                        col += 1
                        if col > 2:
                            status = np.int64(GIVE_UP)
                            break
                        i += 1
                        continue
                    break
                if status != OK:
                    break
                if i < n and not _is_stop(data[i]):
                    status = np.int64(GIVE_UP)
                    break
                r = rc - nc if back else nc
                corners[r, 0], corners[r, 1], corners[r, 2] = a0, a1, a2
                no_vt += (got & 2) == 0
                no_vn += (got & 4) == 0
                nc += 1
                count += 1
            if status != OK:
                break
            if count < 3:
                status = np.int64(GIVE_UP)
                break
            r = rf - nf if back else nf
            sizes[r] = count
            poly_mtl[r] = current
            nf += 1
        elif kind == 4 or kind == 5:             # usemtl, mtllib: the rest of the line
            while i < n and (data[i] == 32 or data[i] == 9):
                i += 1
            s0 = i
            while i < n and not (data[i] == 10 or data[i] == 13 or data[i] == 11
                                 or data[i] == 12 or data[i] == 35):
                i += 1
            if kind == 4:
                usemtl[nu, 0], usemtl[nu, 1] = s0, i
                current = nu
                nu += 1
            else:
                mtllib[nl, 0], mtllib[nl, 1] = s0, i
                nl += 1
        else:
            skipped[ns, 0], skipped[ns, 1] = k0, i
            ns += 1
        while i < n and not (data[i] == 10 or data[i] == 13 or data[i] == 11
                             or data[i] == 12):
            i += 1                               # the rest of the line (a w, colours: ignored)
        i += 1
    if back and status == OK:                    # the rows, in file order, end the arrays
        _reverse_rows(v, rv - nv + 1, rv)
        _reverse_rows(vt, rvt - nvt + 1, rvt)
        _reverse_rows(vn, rvn - nvn + 1, rvn)
        _reverse_rows(corners, rc - nc + 1, rc)
        for a in range(nf // 2):
            p, q = rf - nf + 1 + a, rf - a
            sizes[p], sizes[q] = sizes[q], sizes[p]
            poly_mtl[p], poly_mtl[q] = poly_mtl[q], poly_mtl[p]
    out[O_STATUS], out[O_V], out[O_VT], out[O_VN], out[O_C] = status, nv, nvt, nvn, nc
    out[O_F], out[O_U], out[O_L], out[O_S], out[O_D], out[O_NEG] = nf, nu, nl, ns, nd, nneg
    out[O_NO_VT], out[O_NO_VN] = no_vt, no_vn
    out[O_TOP], out[O_TOP + 1], out[O_TOP + 2] = top0, top1, top2
    return status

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


def _map(fn, items: list):
    """``[fn(x) for x in items]``, on one thread per item where there are several (the
    kernels hold no GIL)."""
    if len(items) == 1:
        return [fn(items[0])]
    with ThreadPoolExecutor(len(items)) as pool:
        return list(pool.map(fn, items))


def _scan_spans(buf: np.ndarray, spans: list[tuple[int, int]], room: int):
    """:func:`scan_into` of each run of lines ``spans[k] = (lo, hi)`` of ``buf``, one thread
    each, into arrays made here by numpy (big ones get huge pages: fewer page faults than
    Numba's own allocations). Runs ``2j`` and ``2j + 1`` share their big arrays: the first
    writes its rows backwards from a common row, the second forwards from it, so that their
    rows are adjacent (no join copy for two runs). ``room``: bytes per corner assumed when
    sizing ``corners`` (4; 2 is a bound: a corner is a digit and a separator at least).

    Returns ``(status, per-run out, per-run small arrays, big arrays)``: status ``OK``, or
    ``GIVE_UP`` / ``ROOM`` (retry with ``room`` 2)."""
    pre = _map(lambda s: line_count(buf, s[0], s[1]), spans)
    if any(odd for _, odd in pre):                 # printable ASCII, tab and line ends only
        return GIVE_UP, None, None, None
    lines = [int(x) for x, _ in pre]
    ccap = [max(16, (hi - lo) // room + 2) for lo, hi in spans]
    jobs, blocks = [], []
    for k in range(0, len(spans), 2):
        pair = list(range(k, min(k + 2, len(spans))))
        L, C = sum(lines[j] for j in pair), sum(ccap[j] for j in pair)
        big = (np.empty((L, 3)), np.empty((L, 2)), np.empty((L, 3)), np.empty((C, 3), np.int64),
               np.empty(L, np.int64), np.empty(L, np.int64))
        blocks.append((pair, big))
        # the common row of a pair: the first run's line count (its corner capacity for corners)
        cuts = [lines[pair[0]]] * 3 + [ccap[pair[0]]] + [lines[pair[0]]] * 2
        for side, j in enumerate(pair):
            back = int(len(pair) == 2 and side == 0)
            if len(pair) == 1:
                views = big
            else:
                views = tuple(a[:c] if back else a[c:] for a, c in zip(big, cuts))
            lo, hi = spans[j]
            small = (np.empty((lines[j], 2), np.int64), np.empty((lines[j], 2), np.int64),
                     np.empty((lines[j], 2), np.int64), np.empty((3 * lines[j], 4), np.int64),
                     np.empty(0 if lo == 0 else ccap[j] * (3 if room <= 2 else 1), np.int64),
                     np.zeros(OUT_SIZE, np.int64))
            jobs.append((lo, hi, back, views, small))
    statuses = _map(lambda jb: scan_into(buf, jb[0], jb[1], _POW10, jb[2], *jb[3], *jb[4]),
                    jobs)
    if any(s == GIVE_UP for s in statuses):
        return GIVE_UP, None, None, None
    if any(s != OK for s in statuses):
        return ROOM, None, None, None
    return OK, jobs, blocks, lines


def _assemble(jobs, blocks):
    """The big arrays of all runs in file order (views where a block holds them all),
    unresolved: (v, vt, vn, corners, sizes, poly_mtl)."""
    parts = []
    for pair, big in blocks:
        outs = [jobs[j][4][-1] for j in pair]
        cnt = [(o[O_V], o[O_VT], o[O_VN], o[O_C], o[O_F], o[O_F]) for o in outs]
        if len(pair) == 1:
            parts.append(tuple(a[:c] for a, c in zip(big, cnt[0])))
            continue
        cuts = [jobs[pair[0]][3][k].shape[0] for k in range(6)]   # rows of the first run
        parts.append(tuple(a[cut - c0:cut + c1] for a, cut, c0, c1
                           in zip(big, cuts, cnt[0], cnt[1])))
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(6))


def _join(jobs, blocks):
    """One result (resolved: relative indices, the ``usemtl`` in effect, deferred numbers'
    places) from the runs', or None where a negative index reaches before the file's first
    element."""
    v, vt, vn, corners, sizes, poly_mtl = _assemble(jobs, blocks)
    outs = [jb[4][-1] for jb in jobs]
    smalls = [jb[4] for jb in jobs]
    top = np.max([o[O_TOP:O_TOP + 3] for o in outs], axis=0)
    missing = (sum(int(o[O_NO_VT]) for o in outs), sum(int(o[O_NO_VN]) for o in outs))
    if len(jobs) == 1:
        o, (usemtl, mtllib, skipped, defer, _, _) = outs[0], smalls[0]
        return (v, vt, vn, corners, sizes, poly_mtl, usemtl[:o[O_U]], mtllib[:o[O_L]],
                skipped[:o[O_S]], defer[:o[O_D]], top, missing)
    flat = corners.reshape(-1)
    base = np.zeros(4, np.int64)                        # v, vt, vn, usemtl before a run
    c_start = f_start = 0
    carry = -1                                          # the usemtl in effect before a run
    defers = []
    for o, (_, _, _, defer, neg, _) in zip(outs, smalls):
        k = neg[:o[O_NEG]] + 3 * c_start
        if k.size:
            col = k % 3
            flat[k] += base[col]
            if flat[k].min() < 0:
                return None                             # the Python path names it
            np.maximum.at(top, col, flat[k])
        if base[3] or carry != -1:
            m = poly_mtl[f_start:f_start + o[O_F]]
            unset = m < 0
            m += base[3]
            m[unset] = carry
        if o[O_U]:
            carry = int(base[3] + o[O_U] - 1)
        d = defer[:o[O_D]].copy()
        d[:, 1] += np.array([3, 2, 3], np.int64)[d[:, 0]] * base[d[:, 0]]
        defers.append(d)
        base += (o[O_V], o[O_VT], o[O_VN], o[O_U])
        c_start += o[O_C]
        f_start += o[O_F]
    usemtl, mtllib, skipped = (np.concatenate([s[k][:o[slot]] for s, o in zip(smalls, outs)])
                               for k, slot in ((0, O_U), (1, O_L), (2, O_S)))
    return (v, vt, vn, corners, sizes, poly_mtl, usemtl, mtllib, skipped,
            np.concatenate(defers), top, missing)


def scan_obj(data: bytes, runs: int | None = None):
    """:func:`scan_into` of ``data``, cut into ``runs`` runs of lines scanned on as many
    threads (default :func:`default_runs`), or None where the Python path must decide (see
    the module docstring). Names are decoded: ``(v, vt, vn, corners, sizes,
    polygon_material, materials, mtllibs, skipped, top)`` with ``polygon_material`` indexing
    ``materials`` (names in order of first ``usemtl``), ``mtllibs`` a list, ``skipped`` a dict
    keyword -> count, ``top`` (3,) the largest ``v``, ``vt``, ``vn`` index of the corners
    (-1 none) and ``missing`` (corners without a vt, without a vn)."""
    buf = np.frombuffer(data, np.uint8)
    if buf.size == 0:
        return None
    cuts = cut_lines(data, default_runs(buf.size) if runs is None else runs)
    spans = list(zip(cuts[:-1], cuts[1:]))
    for room in (4, 2):
        status, jobs, blocks, _ = _scan_spans(buf, spans, room)
        if status != ROOM:
            break
    if status != OK:
        return None
    joined = _join(jobs, blocks)
    if joined is None:
        return None
    v, vt, vn, corners, sizes, poly_mtl, usemtl, mtllib, skipped, defer, top, missing = joined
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
            top, missing)


@njit(cache=True, nogil=True,
      aot="int64[:, ::1], int64, int64, int64, int64[:, ::1], int64[::1]")
def weld(corners, n_v, vt_span, vn_span, source, inverse):
    """``np.unique(corners, axis=0, return_inverse=True)`` for (C, 3) int64 ``(v, vt, vn)``
    corners (``0 <= v < n_v``; ``-1 <= vt < vt_span - 1``, ``-1 <= vn < vn_span - 1``) without a
    global sort, into arrays the caller made: ``source`` (>= V rows) gets the unique rows in
    lexicographic order, ``inverse`` (C,) the unique row of every corner; returns V.

    Three paths, the quickest that applies:

    * every ``vt`` equal to its ``v`` (or every one absent), and the same for ``vn`` (``f
      a/a/a``, ``f a//a``, ``f a``: what most exporters write): the rows are the used ``v``
      in order; one pass to check and mark the used ``v``, one for ``inverse``;
    * one ``(vt, vn)`` per ``v`` otherwise: one pass finds that (and the first corner of
      each ``v``);
    * else corners are bucketed by ``v`` (a stable counting sort) and each bucket's distinct
      ``(vt, vn)`` sorted in place (a bucket is the few corners of one position: an
      insertion sort; a big one is argsorted).
    """
    C = corners.shape[0]
    t_same = t_none = n_same = n_none = True
    rank = np.zeros(n_v, np.int64)                 # (1: the v is used; then its row)
    for c in range(C):
        a, b, d = corners[c, 0], corners[c, 1], corners[c, 2]
        rank[a] = 1
        t_same = t_same and b == a
        t_none = t_none and b == -1
        n_same = n_same and d == a
        n_none = n_none and d == -1
        if not (t_same or t_none) or not (n_same or n_none):
            break
    if (t_same or t_none) and (n_same or n_none):
        n = 0
        for v in range(n_v):
            if rank[v]:
                rank[v] = n
                source[n, 0] = v
                source[n, 1] = v if t_same else -1
                source[n, 2] = v if n_same else -1
                n += 1
        for c in range(C):
            inverse[c] = rank[corners[c, 0]]
        return n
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
        n = 0
        for v in range(n_v):
            f = first_of[v]
            if f >= 0:
                source[n, 0], source[n, 1], source[n, 2] = v, corners[f, 1], corners[f, 2]
                first_of[v] = n
                n += 1
        for c in range(C):
            inverse[c] = first_of[corners[c, 0]]
        return n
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
    key = np.empty(64, np.int64)
    idx = np.empty(64, np.int64)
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
        if same:                                  # one (vt, vn) at this position
            source[n, 0], source[n, 1], source[n, 2] = v, corners[c0, 1], corners[c0, 2]
            for j in range(a, b):
                inverse[order[j]] = n
            n += 1
            continue
        m = b - a
        if key.shape[0] < m:
            key = np.empty(2 * m, np.int64)
            idx = np.empty(2 * m, np.int64)
        for j in range(m):
            c = order[a + j]
            key[j] = (corners[c, 1] + 1) * vn_span + corners[c, 2] + 1
            idx[j] = c
        if m <= 32:                               # insertion sort (stable)
            for j in range(1, m):
                kj, cj = key[j], idx[j]
                q = j - 1
                while q >= 0 and key[q] > kj:
                    key[q + 1], idx[q + 1] = key[q], idx[q]
                    q -= 1
                key[q + 1], idx[q + 1] = kj, cj
        else:
            rank = np.argsort(key[:m], kind="mergesort")
            sk, si = key[:m][rank], idx[:m][rank]
            key[:m], idx[:m] = sk, si
        for j in range(m):
            c = idx[j]
            if j == 0 or key[j] != key[j - 1]:
                source[n, 0], source[n, 1], source[n, 2] = v, corners[c, 1], corners[c, 2]
                n += 1
            inverse[c] = n - 1
    return n


@njit(cache=True, nogil=True, aot="int64[::1], int64[::1], int64[:, ::1], int64[::1]")
def fan_faces(sizes, inverse, faces, polygon):
    """Fan triangles of polygons stored back to back (as
    :func:`mi_normalmap.io._polygons.fan_triangulate`), their corners mapped through
    ``inverse``: ``faces`` (T, 3) and ``polygon`` (T,), ``T = sum(sizes - 2)``."""
    t = 0
    c0 = 0
    for p in range(sizes.shape[0]):
        s = sizes[p]
        for k in range(1, s - 1):
            faces[t, 0], faces[t, 1], faces[t, 2] = inverse[c0], inverse[c0 + k], \
                inverse[c0 + k + 1]
            polygon[t] = p
            t += 1
        c0 += s


@njit(cache=True, nogil=True,
      aot="float64[:, ::1], float64[:, ::1], float64[:, ::1], int64[:, :], int64, int64, "
          "int64, float32[:, ::1], float32[:, ::1], float32[:, ::1]")
def vertex_arrays(v, vt, vn, source, with_uv, with_normal, flip, positions, uvs, normals):
    """The welded vertices' float32 arrays from the pools and ``source`` (V, 3), as
    :func:`mi_normalmap.io.obj.parse_obj` computes them with numpy, bit for bit: positions
    (float64 -> float32), uvs (0 where a corner had no ``vt``; ``1 - v`` in float32 if
    ``flip``), normals (``n / sqrt((x*x + y*y) + z*z)`` in float64, numpy's order, then
    float32). Returns 0, or 1 where a normal has zero length or is not finite, 2 where a
    position is not finite (the caller's numpy path then names it)."""
    bad = 0
    one = np.float32(1.0)
    for r in range(source.shape[0]):
        s = source[r, 0]
        for j in range(3):
            p = np.float32(v[s, j])
            if not math.isfinite(p):
                bad |= 2
            positions[r, j] = p
        if with_uv:
            s = source[r, 1]
            if s >= 0:
                uvs[r, 0], w = np.float32(vt[s, 0]), np.float32(vt[s, 1])
            else:
                uvs[r, 0], w = np.float32(0.0), np.float32(0.0)
            uvs[r, 1] = one - w if flip else w
        if with_normal:
            s = source[r, 2]
            x, y, z = vn[s, 0], vn[s, 1], vn[s, 2]
            length = math.sqrt((x * x + y * y) + z * z)
            if not (length > 0) or not math.isfinite(length):
                bad |= 1
            if length > 0:                       # (else bad: the values are not used)
                normals[r, 0], normals[r, 1] = np.float32(x / length), np.float32(y / length)
                normals[r, 2] = np.float32(z / length)
    return bad
