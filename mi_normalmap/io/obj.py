"""Wavefront OBJ at the format level: parse into welded vertex arrays, write triangles.

:func:`parse_obj` reads the polygonal subset of OBJ that asset tools write:

* ``v x y z [w]`` (a fourth value, or vertex colours after xyz, are ignored),
  ``vt u [v [w]]`` (missing v = 0), ``vn x y z``;
* ``f`` with corners ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn``; 1-based indices, negative
  indices counted back from the last element of that kind *defined so far* (OBJ spec);
  polygons of any size, triangulated as fans around their first corner;
* ``usemtl`` / ``mtllib`` (recorded per face, for OBJ + MTL loading), a backslash at the end
  of a line continues it, ``#`` starts a comment.

Statements that do not describe the triangles (``o``, ``g``, ``s``, ``mg``, points ``p``,
lines ``l``, free-form geometry) are counted in :attr:`ObjData.skipped` and otherwise ignored.

Corners are *welded*: corners with the same ``(v, vt, vn)`` triple share one output vertex
and corners that differ in ``vt`` or ``vn`` become distinct vertices, as in Mitsuba's loader,
so every output array is indexed by the same face indices. Output vertices are ordered by
their ``(v, vt, vn)`` triple (for a file written with ``f a/a/a`` that is the file's order);
``v`` entries that no face uses are dropped.

UV orientation: values are returned as written unless ``flip_v=True`` (``v -> 1 - v``), which
is what Mitsuba's ``obj`` plugin does by default (``flip_tex_coords=true``).

Speed: with Numba installed, a compiled scanner (:mod:`mi_normalmap.io._obj_scan`) reads the
file's bytes and gives exactly what the Python path gives; files with anything it does not
reproduce bit for bit (non-ASCII bytes, line continuations, any error) take the Python path.
A file of 4 MiB or more is cut into runs of whole lines, one per CPU core (at most 4;
``$MI_NORMALMAP_OBJ_THREADS`` sets the count), scanned on threads (the compiled scan holds
no GIL) into arrays shared by pairs of runs (no join copy for two): relative indices, the
``usemtl`` in effect and the deferred numbers are carried across the cuts, so the arrays are
those of one run. The welding, fan triangles and float32 vertex arrays are compiled too
(same values as the numpy code kept for the Python path). About 0.25 s of CPU for the
116 MB OBJ of a million triangles (0.5 s before; docs/tangents.md), against 10-35 s for the
Python path. There, one Python pass sorts the statements; numbers are then parsed
in bulk by numpy, and so are the face corners when every corner has the same format. Files
that mix corner formats, or hold an invalid index, take the corner-by-corner path, which also
produces the error messages.
"""
from __future__ import annotations

import mmap
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._util import atomic_write
from ._polygons import fan_triangulate

__all__ = ["ObjData", "parse_obj", "write_obj_arrays"]

@dataclass(frozen=True)
class ObjData:
    """The triangles of an OBJ file with welded vertices.

    Attributes:
        positions: (V, 3) float32 vertex positions.
        faces: (F, 3) int64 vertex indices (0-based) of the triangles, in file order; the
            fan triangles of one polygon are consecutive.
        uvs: (V, 2) float32 texture coordinates (flipped if asked), or ``None`` if no face
            corner references a ``vt``.
        normals: (V, 3) float32 unit normals (the file's ``vn``, normalised as Mitsuba does),
            or ``None`` if no face corner references a ``vn``.
        face_material: (F,) int32 index into ``materials`` of the ``usemtl`` in effect for each
            triangle, ``-1`` before the first ``usemtl``.
        materials: material names in order of first ``usemtl``.
        mtllibs: file names given by ``mtllib`` statements, in order.
        vertex_source: (V, 3) int64 0-based ``(v, vt, vn)`` indices into the file's lists that
            each output vertex was made from (``-1`` where a corner had no vt or vn).
        polygon: (F,) int64 index of the ``f`` statement each triangle comes from.
        skipped: statement keyword -> how many such statements were ignored (``o`` and ``g``
            included: they name groups but do not change the geometry).
        face_group, groups: see :meth:`groups_per_face`, which fills them in when the fast
            (compiled) scan left them ``None``.
        source_path: the file read.
    """

    positions: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None
    normals: np.ndarray | None
    face_material: np.ndarray
    materials: tuple[str, ...]
    mtllibs: tuple[str, ...]
    vertex_source: np.ndarray
    polygon: np.ndarray
    skipped: dict[str, int] = field(default_factory=dict)
    face_group: np.ndarray | None = None
    groups: tuple[str, ...] | None = None
    source_path: Path | None = None

    def groups_per_face(self) -> tuple[np.ndarray, tuple[str, ...]]:
        """``(face_group, groups)``: (F,) int32 index into ``groups`` of the ``o``/``g`` group
        of each triangle, and the group names in order of first use, ``"OBJECT.GROUP"`` from
        the last ``o`` and ``g`` statements before the face (either part omitted when absent;
        ``"default"`` when both are). The compiled scan does not track groups; for a file it
        read that has ``o``/``g`` statements they are read here, once, from the file."""
        if self.face_group is None:
            per_f, names = _scan_groups(self.source_path)
            object.__setattr__(self, "face_group", per_f[self.polygon])
            object.__setattr__(self, "groups", names)
        return self.face_group, self.groups


class _Scan:
    """First pass over the lines: statements sorted by kind, values still unparsed text.

    ``rest[k]`` / ``line[k]`` hold, for ``k`` in v, vt, vn, f, the text after the keyword and
    the line number of every such statement; ``before[i]`` is ``(#v, #vt, #vn)`` defined
    before face ``i`` (for negative indices) and ``material[i]`` its ``usemtl`` index.
    """

    def __init__(self, source: str, text: str):
        self.source = source
        self.rest: dict[str, list[str]] = {"v": [], "vt": [], "vn": [], "f": []}
        self.line: dict[str, list[int]] = {"v": [], "vt": [], "vn": [], "f": []}
        self.before: list[tuple[int, int, int]] = []
        self.material: list[int] = []
        self.materials: dict[str, int] = {}
        self.mtllibs: list[str] = []
        self.skipped: dict[str, int] = {}
        self.group: list[int] = []
        self.groups: dict[str, int] = {}
        rest, line = self.rest, self.line
        v_rest, vt_rest, vn_rest = rest["v"], rest["vt"], rest["vn"]
        current = -1
        obj = grp = ""
        for lineno, text_line in _logical_lines(text):
            parts = text_line.split(None, 1)
            key, tail = parts[0], (parts[1] if len(parts) > 1 else "")
            if key in rest:
                if key == "f":
                    self.before.append((len(v_rest), len(vt_rest), len(vn_rest)))
                    self.material.append(current)
                    name = ".".join(x for x in (obj, grp) if x) or "default"
                    self.group.append(self.groups.setdefault(name, len(self.groups)))
                rest[key].append(tail)
                line[key].append(lineno)
            elif key == "usemtl":
                current = self.materials.setdefault(tail.strip(), len(self.materials))
            elif key == "mtllib":
                self.mtllibs.extend(tail.split())
            else:
                if key == "o":
                    obj, grp = tail.strip(), ""
                elif key == "g":
                    grp = " ".join(tail.split())
                self.skipped[key] = self.skipped.get(key, 0) + 1

    def fail(self, kind: str, i: int, why: str) -> ValueError:
        """The error for statement ``i`` of ``kind``, naming file, line and its text."""
        text = f"{kind} {self.rest[kind][i]}".strip()[:80]
        return ValueError(f"{self.source}:{self.line[kind][i]}: {why} (line: {text!r})")


def _scan_groups(path: Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """The ``o``/``g`` group of every ``f`` statement of ``path`` (index per statement) and the
    group names in order of first use (see :meth:`ObjData.groups_per_face`)."""
    obj = grp = ""
    names: dict[str, int] = {}
    per_f: list[int] = []
    for _, line in _logical_lines(path.read_text(encoding="utf-8", errors="replace")):
        key, _, tail = line.partition(" ")
        key = key.split("\t", 1)[0]
        if key == "f":
            name = ".".join(x for x in (obj, grp) if x) or "default"
            per_f.append(names.setdefault(name, len(names)))
        elif key == "o":
            obj, grp = line[1:].strip(), ""
        elif key == "g":
            grp = " ".join(line[1:].split())
    return np.asarray(per_f, np.int32), tuple(names) or ("default",)


def _fromstring(text: str, dtype, count: int) -> np.ndarray | None:
    """``count`` whitespace-separated numbers parsed in C, or ``None`` if they are not that."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")              # numpy warns (not raises) on bad tokens
        try:
            out = np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None
    return out if out.size == count else None


def _numbers(scan: _Scan, kind: str, lo: int, hi: int) -> np.ndarray:
    """(N, hi) float64 values of the ``kind`` statements (missing trailing values are 0)."""
    rests = scan.rest[kind]
    counts = [len(r.split()) for r in rests]
    if all(c == hi for c in counts):
        fast = _fromstring(" ".join(rests), np.float64, hi * len(rests))
        if fast is not None:
            return fast.reshape(-1, hi)
    out = np.zeros((len(rests), hi))
    for i, r in enumerate(rests):                   # varying counts, or a bad value
        tokens = r.split()
        if len(tokens) < lo:
            raise scan.fail(kind, i, f"'{kind}' needs at least {lo} numbers")
        try:
            out[i, :min(hi, len(tokens))] = [float(t) for t in tokens[:hi]]
        except ValueError:
            raise scan.fail(kind, i, f"'{kind}' has a value that is not a number") from None
    return out


def _resolve(scan: _Scan, i: int, text: str, count: int, kind: str) -> int:
    """0-based index of one corner field of face ``i`` (see the OBJ rules), or raise."""
    try:
        k = int(text)
    except ValueError:
        raise scan.fail("f", i, f"face corner has a {kind} index {text!r} that is not an "
                                "integer") from None
    if k > 0:
        return k - 1                    # range-checked once all elements are known
    if k < 0 and count + k >= 0:
        return count + k
    raise scan.fail("f", i, f"{kind} index {k} is invalid: OBJ indices start at 1, and a "
                            f"negative index counts back from the {count} {kind} element(s) "
                            "defined so far")


def _corners_slow(scan: _Scan) -> tuple[np.ndarray, np.ndarray]:
    """Corner by corner: any mix of corner formats; raises the precise error."""
    corners, sizes = [], []
    for i, rest in enumerate(scan.rest["f"]):
        refs = rest.split()
        if len(refs) < 3:
            raise scan.fail("f", i, f"a face needs at least 3 corners, got {len(refs)}")
        counts = scan.before[i]
        for ref in refs:
            parts = ref.split("/")
            if len(parts) > 3 or not parts[0]:
                raise scan.fail("f", i, f"face corner {ref!r} is not one of v, v/vt, v//vn, "
                                        "v/vt/vn")
            for col, kind in enumerate(("v", "vt", "vn")):
                field_ = parts[col] if col < len(parts) else ""
                corners.append(_resolve(scan, i, field_, counts[col], kind) if field_ else -1)
        sizes.append(len(refs))
    return np.asarray(corners, np.int64).reshape(-1, 3), np.asarray(sizes, np.int64)


def _corners_fast(scan: _Scan) -> tuple[np.ndarray, np.ndarray] | None:
    """All corners at once when every corner has the same format and every index is valid
    (the files tools write); ``None`` otherwise (then :func:`_corners_slow` decides)."""
    rests = scan.rest["f"]
    sizes = np.fromiter((len(r.split()) for r in rests), np.int64, len(rests))
    if np.any(sizes < 3):
        return None
    joined = " ".join(rests)
    n = int(sizes.sum())
    slashes, doubles = joined.count("/"), joined.count("//")
    if slashes % n or slashes // n > 2 or doubles not in (0, n):
        return None
    k = slashes // n
    if any(t.count("/") != k for t in joined.split()):
        return None
    cols = {0: (0,), 1: (0, 1), 2: (0, 2) if doubles else (0, 1, 2)}[k]
    raw = _fromstring(joined.replace("//", " ").replace("/", " "), np.int64, n * len(cols))
    if raw is None:
        return None
    raw = raw.reshape(n, len(cols))
    before = np.repeat(np.asarray(scan.before, np.int64).reshape(-1, 3), sizes, axis=0)
    corners = np.full((n, 3), -1, np.int64)
    for j, col in enumerate(cols):
        idx = raw[:, j]
        resolved = np.where(idx > 0, idx - 1, before[:, col] + idx)
        if np.any((idx == 0) | (resolved < 0)):
            return None
        corners[:, col] = resolved
    return corners, sizes


def _logical_lines(text: str):
    """(line number, line) pairs with comments removed and ``\\`` continuations joined;
    blank lines are skipped."""
    lines = text.splitlines()
    if "\\" not in text:                        # no continuations: the quick loop
        for lineno, raw in enumerate(lines, start=1):
            if "#" in raw:
                raw = raw.split("#", 1)[0]
            if raw and not raw.isspace():
                yield lineno, raw
        return
    pending, start = "", 0
    for lineno, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0] if "#" in raw else raw
        if not pending:
            start = lineno
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        line, pending = pending + line, ""
        if line and not line.isspace():
            yield start, line
    if pending.strip():
        yield start, pending


def _unique_rows(corners: np.ndarray, compiled=None, top=None) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(corners, axis=0, return_inverse=True)`` for (C, 3) indices >= -1 (column 0
    >= 0): with ``compiled`` (:mod:`._obj_scan`), its O(C) ``weld``; else through one int64
    key per row when it fits (a 1-D sort, ~10x faster than ``axis=0``). ``top``: the
    column maxima when known (the compiled scan's)."""
    span = (corners.max(axis=0) if top is None else np.asarray(top)) + 2   # values -1 .. max
    if compiled is not None and float(span[1]) * float(span[2]) < 2.0**62:
        source = np.empty(corners.shape, np.int64)      # (V <= C rows are written)
        inverse = np.empty(len(corners), np.int64)
        n = compiled.weld(np.ascontiguousarray(corners, np.int64), int(span[0]) - 1,
                          int(span[1]), int(span[2]), source, inverse)
        return source[:n], inverse
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
        key = ((corners[:, 0] + 1) * span[1] + corners[:, 1] + 1) * span[2] + corners[:, 2] + 1
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        return corners[first], inverse.reshape(-1)
    rows, inverse = np.unique(corners, axis=0, return_inverse=True)
    return rows, inverse.reshape(-1)


def _check_range(scan: _Scan, sizes: np.ndarray, idx: np.ndarray, count: int, kind: str):
    bad = np.flatnonzero(idx >= count)
    if bad.size:
        face = int(np.searchsorted(np.cumsum(sizes), int(bad[0]), side="right"))
        raise scan.fail("f", face, f"face references {kind} {int(idx[bad[0]]) + 1}, but the "
                                   f"file defines {count} {kind} element(s)")


def parse_obj(path, *, flip_v: bool = False) -> ObjData:
    """Read the triangles of an OBJ file (see the module docstring for what is supported).

    Args:
        path: the ``.obj`` file (UTF-8; undecodable bytes are replaced).
        flip_v: return ``v -> 1 - v``, as Mitsuba's ``obj`` plugin does by default. ``False``
            returns the texture coordinates as written in the file.

    Returns:
        :class:`ObjData`. Corners without ``vt`` when others have one get uv ``(0, 0)``;
        corners without ``vn`` when others have one make ``normals`` ``None``. Both cases
        emit a :class:`UserWarning`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: malformed statement, index out of range, no faces, or a zero-length
            normal referenced by a face; the message names the file and line.
    """
    path = Path(path)
    scanned = _compiled_scan(path)
    face_group, groups = None, None              # the compiled scan leaves groups to later
    top = None                                   # column maxima of corners, when known
    if scanned is not None:
        (pools, corners, sizes, face_material, materials, mtllibs, skipped, top,
         (no_vt, no_vn)) = scanned
        if "o" not in skipped and "g" not in skipped:
            face_group, groups = np.zeros(len(sizes), np.int32), ("default",)
    else:
        scan = _Scan(str(path), path.read_text(encoding="utf-8", errors="replace"))
        pools = {"v": _numbers(scan, "v", 3, 3), "vt": _numbers(scan, "vt", 1, 2),
                 "vn": _numbers(scan, "vn", 3, 3)}
        if not scan.rest["f"]:
            raise ValueError(f"{path}: the OBJ file has no faces ('f' statements)")
        fast = _corners_fast(scan)
        corners, sizes = fast if fast is not None else _corners_slow(scan)   # (C, 3), (P,)
        for col, kind in enumerate(("v", "vt", "vn")):
            _check_range(scan, sizes, corners[:, col], len(pools[kind]), kind)
        face_material = np.asarray(scan.material, np.int32)
        materials, mtllibs, skipped = tuple(scan.materials), tuple(scan.mtllibs), scan.skipped
        face_group, groups = np.asarray(scan.group, np.int32), tuple(scan.groups) or ("default",)
        no_vt, no_vn = int((corners[:, 1] < 0).sum()), int((corners[:, 2] < 0).sum())

    n_corners = len(corners)
    if 0 < no_vt < n_corners:
        warnings.warn(f"{path}: {no_vt} of {n_corners} face corners have no "
                      "texture coordinate; they get uv (0, 0)", UserWarning, stacklevel=2)
    if 0 < no_vn < n_corners:
        warnings.warn(f"{path}: {no_vn} of {n_corners} face corners have no "
                      "normal; the file's normals are not used", UserWarning, stacklevel=2)
        corners[:, 2] = -1
        no_vn = n_corners
        top = None
    has_vt, has_vn = no_vt < n_corners, no_vn < n_corners
    compiled = _compiled() if scanned is not None else None

    # Weld corners with equal (v, vt, vn). Vertices are numbered in lexicographic order of
    # their (v, vt, vn) triple: for files with shared indices (f a/a/a) that is the file's v
    # order, so writing and reading back keeps the vertex order.
    source, vertex_of_corner = _unique_rows(corners, _compiled(), top)  # (V, 3), (C,)

    if len(sizes) and int(sizes.min()) == 3 and int(sizes.max()) == 3:
        # triangles only: the corners are the faces already (no fan gather, no copy)
        faces = vertex_of_corner.reshape(-1, 3)
        polygon = np.arange(len(sizes), dtype=np.int64)
    elif compiled is not None:
        n_tri = int(sizes.sum()) - 2 * len(sizes)
        faces, polygon = np.empty((n_tri, 3), np.int64), np.empty(n_tri, np.int64)
        compiled.fan_faces(np.ascontiguousarray(sizes, np.int64), vertex_of_corner, faces,
                           polygon)
    else:
        tri_corners, polygon = fan_triangulate(sizes)
        faces = vertex_of_corner[tri_corners]

    arrays = None if compiled is None else _vertex_arrays(compiled, pools, source, has_vt,
                                                          has_vn, flip_v)
    if arrays is not None:
        positions, uvs, normals = arrays
    else:
        positions, uvs, normals = _vertex_arrays_numpy(path, pools, source, has_vt, has_vn,
                                                       flip_v)
    return ObjData(positions=positions, faces=faces, uvs=uvs, normals=normals,
                   face_material=face_material[polygon],
                   materials=materials, mtllibs=mtllibs,
                   vertex_source=source, polygon=polygon, skipped=dict(skipped),
                   face_group=None if face_group is None else face_group[polygon],
                   groups=groups, source_path=path)


def _vertex_arrays(compiled, pools, source, has_vt, has_vn, flip_v):
    """(positions, uvs, normals) of the welded vertices by the compiled
    :func:`._obj_scan.vertex_arrays` (the numpy path's values, bit for bit), or None where a
    value is bad (the numpy path then names it)."""
    V = len(source)
    positions = np.empty((V, 3), np.float32)
    uvs = np.empty((V if has_vt else 0, 2), np.float32)
    normals = np.empty((V if has_vn else 0, 3), np.float32)
    bad = compiled.vertex_arrays(pools["v"], pools["vt"], pools["vn"], source, int(has_vt),
                                 int(has_vn), int(flip_v), positions, uvs, normals)
    if bad:
        return None
    return positions, (uvs if has_vt else None), (normals if has_vn else None)


def _vertex_arrays_numpy(path, pools, source, has_vt, has_vn, flip_v):
    """(positions, uvs, normals) of the welded vertices; raises for a bad normal or
    position."""
    positions = pools["v"][source[:, 0]].astype(np.float32)
    uvs = normals = None
    if has_vt:
        uvs = np.zeros((len(source), 2), np.float32)
        ok = source[:, 1] >= 0
        uvs[ok] = pools["vt"][source[ok, 1]]
        if flip_v:                              # in float32, bit-identical to Mitsuba's loader
            uvs[:, 1] = np.float32(1.0) - uvs[:, 1]
    if has_vn:
        n = pools["vn"][source[:, 2]]
        length = np.linalg.norm(n, axis=1)
        bad = np.flatnonzero(~(length > 0) | ~np.isfinite(length))
        if bad.size:
            raise ValueError(f"{path}: normal vn {int(source[bad[0], 2]) + 1} has zero length "
                             "or is not finite; Mitsuba cannot use it either (remove the //vn "
                             "references to let the normals be computed)")
        normals = (n / length[:, None]).astype(np.float32)
    if not np.all(np.isfinite(positions)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(positions), axis=1))[0])
        raise ValueError(f"{path}: vertex position v {int(source[bad, 0]) + 1} is not finite")
    return positions, uvs, normals


def _compiled():
    """:mod:`._obj_scan` when Numba imports, else None."""
    try:
        from . import _obj_scan
    except ImportError:                       # Numba missing
        return None
    return _obj_scan


def _mapped(path: Path):
    """The bytes of ``path``, memory-mapped read-only (no copy: the scan's threads read the
    page cache directly), or read where the file cannot be mapped (empty, or a special
    file); the mapping closes when the last reference to it goes."""
    with open(path, "rb") as f:
        try:
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError):
            return f.read()


def _compiled_scan(path: Path):
    """The compiled scanner's result for ``path`` (:mod:`._obj_scan`, when Numba imports),
    as (pools, corners, sizes, face_material, materials, mtllibs, skipped, top, missing);
    None where the
    Python path decides (unusual syntax, any error: it writes the message)."""
    _obj_scan = _compiled()
    if _obj_scan is None:
        return None
    res = _obj_scan.scan_obj(_mapped(path))
    if res is None:
        return None
    v, vt, vn, corners, sizes, face_material, materials, mtllibs, skipped, top, missing = res
    pools = {"v": v, "vt": vt, "vn": vn}
    if not len(sizes):
        return None
    for col, kind in enumerate(("v", "vt", "vn")):
        if int(top[col]) >= len(pools[kind]):
            return None                       # out of range: the Python path names it
    return (pools, corners, sizes, face_material.astype(np.int32), materials,
            tuple(mtllibs), skipped, top, missing)


def write_obj_arrays(path, positions: np.ndarray, faces: np.ndarray, uvs: np.ndarray | None = None,
                     normals: np.ndarray | None = None, *, flip_v: bool = False,
                     comment: str | None = None) -> Path:
    """Write triangles as an OBJ file with shared indices (``f a/a/a``); atomic.

    Floats are written with 9 significant digits, so float32 values read back bit-exactly.

    Args:
        positions: (V, 3) positions.
        faces: (F, 3) 0-based vertex indices (written 1-based).
        uvs: (V, 2) or ``None``; written as ``vt u v`` (``vt u 1-v`` if ``flip_v``).
        normals: (V, 3) or ``None``.
        flip_v: write ``1 - v``, so that a reader that flips (Mitsuba's default) gets ``uvs``.
        comment: optional text for a leading ``#`` line.
    """
    positions = np.asarray(positions, dtype=np.float32)
    faces = np.asarray(faces, dtype=np.int64) + 1
    if uvs is not None:
        uvs = np.asarray(uvs, dtype=np.float32).copy()
        if flip_v:
            uvs[:, 1] = np.float32(1.0) - uvs[:, 1]
    if uvs is None and normals is None:
        corner_fmt = "%d"
    elif normals is None:
        corner_fmt = "%d/%d"
    elif uvs is None:
        corner_fmt = "%d//%d"
    else:
        corner_fmt = "%d/%d/%d"
    reps = corner_fmt.count("%d")
    face_table = np.repeat(faces, reps, axis=1)                 # (F, 3 * reps)

    def write(f) -> None:
        if comment:
            for line in comment.splitlines():
                f.write(f"# {line}\n".encode("utf-8"))
        np.savetxt(f, positions, fmt="v %.9g %.9g %.9g")
        if uvs is not None:
            np.savetxt(f, uvs, fmt="vt %.9g %.9g")
        if normals is not None:
            np.savetxt(f, np.asarray(normals, dtype=np.float32), fmt="vn %.9g %.9g %.9g")
        np.savetxt(f, face_table, fmt="f " + " ".join([corner_fmt] * 3))

    return atomic_write(path, write)
