"""Cheap checks of mesh and image files before a renderer reads them: file-format knowledge only.

Mitsuba 3.9.1's mesh loaders trust the indices they read: a PLY face index of 1e9 reads out of
bounds (a segmentation fault), an index of 99 or -1 renders garbage without a word. These
functions read what a loader would trust (headers, element counts, the face indices) and
raise a ``ValueError`` naming the file and the first bad value; they return what they found
so callers can report it. They never look at what a file means in a scene (see
:mod:`mi_normalmap.scene_checks` for the walk over a scene's XML).

* :func:`check_ply`: header, element sizes (truncation), every face index in
  ``[0, vertex count)``.
* :func:`check_obj`: every ``f`` statement's indices resolve (1-based and negative relative
  indices, as the format defines them) into the ``v``/``vt``/``vn`` pools; at least one face.
* :func:`check_serialized`: Mitsuba's ``serialized`` format: identifier, version, the
  compressed mesh's counts and triangle indices (shape ``shape_index``).
* :func:`check_image`: the file decodes completely (PNG, JPEG, ... via Pillow; EXR via
  OpenEXR) and has an accepted channel count; returns ``(height, width, channels)``.
* :func:`check_mesh`: one of the mesh checks, chosen by extension.

May import: ``_util`` and the sibling format modules.
"""
from __future__ import annotations

import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ply import parse_ply_header, read_ply_elements

__all__ = ["MeshSummary", "check_image", "check_mesh", "check_obj", "check_ply",
           "check_serialized"]


@dataclass(frozen=True)
class MeshSummary:
    """What a mesh check found: the counts a loader would allocate."""

    path: str
    vertices: int
    faces: int


def _exists(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(2, "No such file or directory", str(p))
    if not p.is_file():
        raise ValueError(f"{p}: is a directory, not a file" if p.is_dir() else f"{p}: not a file")
    return p


def _index_range(source: str, idx: np.ndarray, count: int, what: str) -> None:
    """Raise unless every element of ``idx`` lies in ``[0, count)``."""
    if idx.size == 0:
        return
    idx = idx.astype(np.int64, copy=False)
    bad = (idx < 0) | (idx >= count)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{source}: {what} {int(idx[first])} (item {first}) is out of range: "
                         f"the file has {count} vertices (accepted: 0 to {count - 1}); "
                         f"{int(bad.sum())} bad index(es)")


# ---------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------
def check_ply(path) -> MeshSummary:
    """Check a PLY mesh: well-formed, not truncated, with every face index in range.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not a PLY file, malformed or truncated, no ``vertex`` element or no
            vertices, a ``face`` element without a ``vertex_indices``/``vertex_index`` list,
            a face with fewer than 3 corners, or an index outside ``[0, vertex count)``.
    """
    p = _exists(path)
    source = str(p)
    with open(p, "rb") as f:
        head = f.read(1 << 16)
    header = parse_ply_header(head, source)  # fail fast on non-PLY before reading it all
    names = [el.name for el in header.elements]
    if "vertex" not in names:
        raise ValueError(f"{source}: PLY file has no 'vertex' element (elements: {names})")
    _, elements = read_ply_elements(p)
    n_vertices = next(el.count for el in header.elements if el.name == "vertex")
    if n_vertices == 0:
        raise ValueError(f"{source}: PLY file has 0 vertices")
    faces = elements.get("face")
    n_faces = 0
    if faces is not None:
        key = next((k for k in ("vertex_indices", "vertex_index") if k in faces), None)
        if key is None:
            raise ValueError(f"{source}: PLY 'face' element has no 'vertex_indices' list "
                             f"(properties: {list(faces)})")
        lst = faces[key]
        counts = getattr(lst, "counts", None)
        if counts is None:
            raise ValueError(f"{source}: PLY face property {key!r} must be a list")
        n_faces = int(counts.size)
        if n_faces and int(counts.min()) < 3:
            first = int(np.flatnonzero(counts < 3)[0])
            raise ValueError(f"{source}: PLY face {first} has {int(counts[first])} corner(s); "
                             "a face needs at least 3")
        _index_range(source, lst.values, n_vertices, "face vertex index")
    return MeshSummary(source, n_vertices, n_faces)


# ---------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------
def check_obj(path) -> MeshSummary:
    """Check an OBJ mesh: every face corner's ``v``/``vt``/``vn`` index resolves; faces exist.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: a malformed statement, an index out of range (0, or beyond the pools;
            negative indices count back from the last element defined so far), or no faces.
    """
    from .obj import parse_obj

    p = _exists(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # missing vt / vn are the reader's notes, not errors
        data = parse_obj(p)
    return MeshSummary(str(p), int(len(data.positions)), int(len(data.faces)))


# ---------------------------------------------------------------------------------------
# Mitsuba serialized
# ---------------------------------------------------------------------------------------
_SER_ID = 0x041C
_SER_NORMALS, _SER_UV, _SER_COLORS, _SER_SINGLE, _SER_DOUBLE = 0x1, 0x2, 0x8, 0x1000, 0x2000


class _Inflater:
    """Read exact byte counts from a zlib stream without inflating it all at once."""

    def __init__(self, f, source: str):
        self.f, self.source = f, source
        self.z = zlib.decompressobj()
        self.buf = b""

    def read(self, n: int) -> bytes:
        while len(self.buf) < n:
            if self.z.unconsumed_tail:
                chunk = self.z.unconsumed_tail
            else:
                chunk = self.f.read(1 << 20)
                if not chunk:
                    raise ValueError(f"{self.source}: serialized mesh is truncated")
            try:
                self.buf += self.z.decompress(chunk, max(n - len(self.buf), 1 << 16))
            except zlib.error as exc:
                raise ValueError(f"{self.source}: serialized mesh is corrupt ({exc})") from None
            if self.z.eof and len(self.buf) < n:
                raise ValueError(f"{self.source}: serialized mesh is truncated")
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def skip(self, n: int) -> None:
        while n > 0:
            step = min(n, 1 << 24)
            self.read(step)
            n -= step


def check_serialized(path, shape_index: int = 0) -> MeshSummary:
    """Check shape ``shape_index`` of a Mitsuba ``.serialized`` file.

    Reads the 4-byte header (identifier ``0x041C``, version 3 or 4), the shape dictionary at
    the end of the file when ``shape_index > 0`` (or the file holds several shapes), then
    inflates the shape's stream, skipping the vertex data and checking every triangle index
    against the vertex count.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: wrong identifier or version, ``shape_index`` beyond the file's shapes,
            corrupt or truncated data, or an index out of range.
    """
    p = _exists(path)
    source = str(p)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(4)
        if len(head) < 4:
            raise ValueError(f"{source}: serialized mesh is truncated (under 4 bytes)")
        ident, version = struct.unpack("<HH", head)
        if ident != _SER_ID:
            raise ValueError(f"{source}: not a Mitsuba serialized mesh (identifier "
                             f"{ident:#06x}; expected {_SER_ID:#06x})")
        if version not in (3, 4):
            raise ValueError(f"{source}: serialized format version {version} is not "
                             "supported (accepted: 3, 4)")
        offset = 0
        if shape_index:
            f.seek(size - 4)
            (count,) = struct.unpack("<I", f.read(4))
            if not 0 <= shape_index < count:
                raise ValueError(f"{source}: shape_index={shape_index} but the file holds "
                                 f"{count} shape(s)")
            entry = 8 if version == 4 else 4
            table = size - 4 - entry * count
            if table < 0:
                raise ValueError(f"{source}: serialized shape dictionary is corrupt")
            f.seek(table + entry * shape_index)
            (offset,) = struct.unpack("<Q" if entry == 8 else "<I", f.read(entry))
            if offset >= size:
                raise ValueError(f"{source}: serialized shape {shape_index} starts at "
                                 f"{offset}, beyond the file's {size} bytes")
        f.seek(offset)
        head = f.read(4)
        ident, version = struct.unpack("<HH", head) if len(head) == 4 else (0, 0)
        if ident != _SER_ID:
            raise ValueError(f"{source}: shape {shape_index} has no serialized header")
        z = _Inflater(f, source)
        (flags,) = struct.unpack("<I", z.read(4))
        if version == 4:  # a NUL-terminated name
            for _ in range(1 << 16):
                if z.read(1) == b"\0":
                    break
            else:
                raise ValueError(f"{source}: serialized shape name is not terminated")
        n_vertices, n_faces = struct.unpack("<QQ", z.read(16))
        if n_vertices == 0:
            raise ValueError(f"{source}: serialized shape {shape_index} has 0 vertices")
        scalar = 8 if flags & _SER_DOUBLE else 4
        per_vertex = 3 + (3 if flags & _SER_NORMALS else 0) + (2 if flags & _SER_UV else 0) \
            + (3 if flags & _SER_COLORS else 0)
        if (n_vertices * per_vertex * scalar + n_faces * 12) > 64 * max(size, 1) + (1 << 20):
            raise ValueError(f"{source}: serialized shape claims {n_vertices} vertices and "
                             f"{n_faces} triangles, far more than its {size} bytes can hold")
        z.skip(n_vertices * per_vertex * scalar)
        wide = n_vertices > 0xFFFFFFFF
        dtype = "<u8" if wide else "<u4"
        step = 1 << 20  # triangles per chunk
        done = 0
        while done < n_faces:
            k = min(step, n_faces - done)
            idx = np.frombuffer(z.read(k * 3 * (8 if wide else 4)), dtype=dtype)
            _index_range(source, idx, n_vertices, "triangle vertex index")
            done += k
    return MeshSummary(source, int(n_vertices), int(n_faces))


def check_mesh(path, shape_index: int = 0) -> MeshSummary:
    """:func:`check_ply`, :func:`check_obj` or :func:`check_serialized`, by extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        return check_ply(path)
    if suffix == ".obj":
        return check_obj(path)
    if suffix == ".serialized":
        return check_serialized(path, shape_index)
    raise ValueError(f"{path}: unknown mesh format {suffix!r} (accepted: .ply, .obj, .serialized)")


# ---------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------
def check_image(path, channels: tuple[int, ...] | None = None) -> tuple[int, int, int]:
    """Decode an image file completely; return ``(height, width, channels)``.

    Args:
        path: a ``.exr`` (OpenEXR) or any file Pillow reads (PNG, JPEG, TGA, BMP, ...).
        channels: accepted channel counts; ``None`` accepts any.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file does not decode (not an image, corrupt, truncated), has no
            pixels, or its channel count is not in ``channels``.
    """
    p = _exists(path)
    source = str(p)
    if p.suffix.lower() == ".exr":
        from .exr import read_exr

        image, _ = read_exr(p)
        shape = image.shape
        h, w, c = shape[0], shape[1], (1 if image.ndim == 2 else shape[2])
    else:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(p) as picture:
                picture.load()  # decodes every pixel: catches truncated and corrupt data
                w, h = picture.size
                c = len(picture.getbands())
        except UnidentifiedImageError:
            raise ValueError(f"{source}: not an image file Pillow can read") from None
        except (OSError, SyntaxError, ValueError, struct.error, EOFError,
                zlib.error) as exc:
            raise ValueError(f"{source}: corrupt or truncated image "
                             f"({' '.join(str(exc).split()) or type(exc).__name__})") from None
        except Image.DecompressionBombError as exc:
            raise ValueError(f"{source}: image too large ({exc})") from None
    if h == 0 or w == 0:
        raise ValueError(f"{source}: image has no pixels ({w}x{h})")
    if channels is not None and c not in channels:
        raise ValueError(f"{source}: image has {c} channel(s); accepted: "
                         f"{' or '.join(map(str, channels))}")
    return int(h), int(w), int(c)
