"""Stanford PLY at the format level: elements and properties as numpy arrays.

:func:`read_ply_elements` reads the three encodings (``ascii``, ``binary_little_endian``,
``binary_big_endian``), every scalar type of the format (``char``/``int8`` ... ``double``/
``float64``), list properties with uniform or varying lengths (quads, n-gons) and elements
other than ``vertex`` and ``face`` (read, so that the elements after them are found).
:func:`write_ply_arrays` writes binary little-endian files with float32 vertex properties and
triangle faces, the layout Mitsuba's ``ply`` plugin reads fastest.

The meaning of the properties (positions, normals, UVs, tangents) is given by
:mod:`mi_normalmap.meshes`; this module knows nothing of meshes.
"""
from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._util import atomic_write

__all__ = [
    "PlyElement",
    "PlyHeader",
    "PlyList",
    "PlyProperty",
    "parse_ply_header",
    "read_ply_elements",
    "write_ply_arrays",
]

#: PLY scalar type name -> numpy type (the second spellings are from the PLY 1.0 addenda).
PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_STRUCT_CHAR = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I",
                "f4": "f", "f8": "d"}


@dataclass(frozen=True)
class PlyProperty:
    """One property of an element.

    Attributes:
        name: the property name as written in the header.
        dtype: numpy type code of the value (``"f4"``, ``"i4"``, ...), or of the list items.
        count_dtype: for a list property, the numpy type code of its length; ``None`` otherwise.
    """

    name: str
    dtype: str
    count_dtype: str | None = None

    @property
    def is_list(self) -> bool:
        """Whether this is a ``property list`` (variable-length) property."""
        return self.count_dtype is not None


@dataclass(frozen=True)
class PlyElement:
    """An element declaration: ``element NAME COUNT`` and its properties, in file order."""

    name: str
    count: int
    properties: tuple[PlyProperty, ...]


@dataclass(frozen=True)
class PlyHeader:
    """A parsed PLY header.

    Attributes:
        format: ``"ascii"``, ``"binary_little_endian"`` or ``"binary_big_endian"``.
        elements: the element declarations in file order.
        comments: the text of ``comment`` lines (``obj_info`` lines are kept here too).
        data_offset: byte offset of the first byte after the ``end_header`` line.
    """

    format: str
    elements: tuple[PlyElement, ...]
    comments: tuple[str, ...]
    data_offset: int


@dataclass(frozen=True)
class PlyList:
    """The values of a list property over all records of an element (ragged).

    Attributes:
        counts: (N,) int64 list length of each record.
        values: (sum(counts),) the items, record after record, in the property's dtype.
    """

    counts: np.ndarray
    values: np.ndarray


class _PlyError(ValueError):
    """A malformed PLY file (a ValueError whose message starts with the file name)."""


def parse_ply_header(data: bytes, source: str = "<bytes>") -> PlyHeader:
    """Parse the header at the start of ``data`` (the whole file or at least its header).

    Raises:
        ValueError: not a PLY file, or a malformed header; the message names ``source`` and
            the offending header line.
    """
    if not data.startswith(b"ply"):
        raise _PlyError(f"{source}: not a PLY file (it does not start with 'ply')")
    lines: list[str] = []
    pos = 0
    while True:
        newline = data.find(b"\n", pos)
        line = data[pos:] if newline < 0 else data[pos:newline]
        pos = len(data) if newline < 0 else newline + 1
        if line.strip() == b"end_header":
            break
        if newline < 0:
            raise _PlyError(f"{source}: PLY header has no 'end_header' line")
        lines.append(line.decode("ascii", errors="replace"))
    data_offset = pos
    fmt = None
    comments: list[str] = []
    elements: list[tuple[str, int, list[PlyProperty]]] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        tokens = raw.split()
        if not tokens:
            continue
        key = tokens[0]

        def bad(why: str) -> _PlyError:
            return _PlyError(f"{source}: PLY header line {lineno} {raw.strip()!r}: {why}")

        if key in ("comment", "obj_info"):
            comments.append(raw.strip()[len(key):].strip())
        elif key == "format":
            if len(tokens) != 3 or tokens[1] not in _FORMATS:
                raise bad(f"expected 'format {{{'|'.join(_FORMATS)}}} 1.0'")
            if tokens[2] != "1.0":
                raise bad(f"unsupported version {tokens[2]!r} (accepted: 1.0)")
            fmt = tokens[1]
        elif key == "element":
            if len(tokens) != 3 or not tokens[2].isdigit():
                raise bad("expected 'element NAME COUNT' with a non-negative integer COUNT")
            elements.append((tokens[1], int(tokens[2]), []))
        elif key == "property":
            if not elements:
                raise bad("property before any element")
            if len(tokens) == 5 and tokens[1] == "list":
                ctype, itype, name = tokens[2:]
                for t in (ctype, itype):
                    if t not in PLY_TYPES:
                        raise bad(f"unknown type {t!r} (accepted: {', '.join(PLY_TYPES)})")
                if PLY_TYPES[ctype][0] == "f":
                    raise bad(f"list length type {ctype!r} must be an integer type")
                prop = PlyProperty(name, PLY_TYPES[itype], PLY_TYPES[ctype])
            elif len(tokens) == 3 and tokens[1] != "list":
                if tokens[1] not in PLY_TYPES:
                    raise bad(f"unknown type {tokens[1]!r} (accepted: {', '.join(PLY_TYPES)})")
                prop = PlyProperty(tokens[2], PLY_TYPES[tokens[1]])
            else:
                raise bad("expected 'property TYPE NAME' or 'property list CTYPE ITYPE NAME'")
            props = elements[-1][2]
            if any(p.name == prop.name for p in props):
                raise bad(f"duplicate property {prop.name!r} in element {elements[-1][0]!r}")
            props.append(prop)
        else:
            raise bad("unknown keyword (accepted: format, comment, obj_info, element, "
                      "property, end_header)")
    if fmt is None:
        raise _PlyError(f"{source}: PLY header has no 'format' line")
    return PlyHeader(fmt, tuple(PlyElement(n, c, tuple(p)) for n, c, p in elements),
                     tuple(comments), data_offset)


# ---------------------------------------------------------------------------------------
# element bodies
# ---------------------------------------------------------------------------------------
def _binary_fast(data: bytes, pos: int, el: PlyElement, endian: str, copy: bool = True):
    """All records at once, assuming every list is as long as in the first record.

    Returns ``(columns, new_pos)``, or ``None`` when the lists vary in length. ``copy=False``:
    a scalar column already in the machine's byte order is the records' own (strided,
    read-only) view instead of a copy.
    """
    fields, off, lengths = [], pos, {}
    for p in el.properties:
        if p.is_list:
            if off + np.dtype(p.count_dtype).itemsize > len(data):
                return None
            n = int(np.frombuffer(data, endian + p.count_dtype, 1, off)[0])
            lengths[p.name] = n
            fields.append((p.name + " count", endian + p.count_dtype))
            fields.append((p.name, endian + p.dtype, (n,)))
            off += np.dtype(p.count_dtype).itemsize + n * np.dtype(p.dtype).itemsize
        else:
            fields.append((p.name, endian + p.dtype))
            off += np.dtype(p.dtype).itemsize
    dtype = np.dtype(fields)
    if pos + dtype.itemsize * el.count > len(data):
        return None
    rec = np.frombuffer(data, dtype, el.count, pos)
    columns = {}
    for p in el.properties:
        if p.is_list:
            counts = rec[p.name + " count"].astype(np.int64)
            if np.any(counts != lengths[p.name]):
                return None
            columns[p.name] = PlyList(counts, rec[p.name].astype(p.dtype).reshape(-1))
        else:
            col = rec[p.name]
            columns[p.name] = (col if not copy and col.dtype == np.dtype(p.dtype)
                               else col.astype(p.dtype))
    return columns, pos + dtype.itemsize * el.count


def _negative_length(source: str, el: PlyElement, p: PlyProperty, n: int) -> _PlyError:
    return _PlyError(f"{source}: negative list length {n} in element {el.name!r}, "
                     f"property {p.name!r}")


def _truncated(source: str, el: PlyElement) -> _PlyError:
    return _PlyError(f"{source}: file ends inside element {el.name!r} "
                     f"({el.count} records declared)")


def _not_a_number(source: str, el: PlyElement) -> _PlyError:
    return _PlyError(f"{source}: element {el.name!r} contains a token that is not a number")


def _collectors(el: PlyElement) -> tuple[dict[str, list], dict[str, tuple[list, list]]]:
    """Empty per-property lists for reading ``el`` record by record: ``(scalars, lists)``,
    scalar property -> its values, list property -> (its lengths, its values back to back)."""
    return ({p.name: [] for p in el.properties if not p.is_list},
            {p.name: ([], []) for p in el.properties if p.is_list})


def _collected_columns(el: PlyElement, scalars: dict, lists: dict) -> dict:
    """The columns of ``el`` (property -> array of its dtype, or :class:`PlyList`) from the
    filled :func:`_collectors`."""
    columns = {}
    for p in el.properties:
        if p.is_list:
            counts, values = lists[p.name]
            columns[p.name] = PlyList(np.asarray(counts, np.int64),
                                      np.asarray(values).astype(p.dtype))
        else:
            columns[p.name] = np.asarray(scalars[p.name]).astype(p.dtype)
    return columns


def _binary_slow(data: bytes, pos: int, el: PlyElement, endian: str, source: str):
    """Record by record (lists of varying length)."""
    scalars, lists = _collectors(el)
    try:
        for _ in range(el.count):
            for p in el.properties:
                if p.is_list:
                    (n,) = struct.unpack_from(endian + _STRUCT_CHAR[p.count_dtype], data, pos)
                    pos += np.dtype(p.count_dtype).itemsize
                    if n < 0:
                        raise _negative_length(source, el, p, n)
                    lists[p.name][0].append(n)
                    lists[p.name][1].extend(
                        struct.unpack_from(f"{endian}{n}{_STRUCT_CHAR[p.dtype]}", data, pos))
                    pos += n * np.dtype(p.dtype).itemsize
                else:
                    scalars[p.name].append(
                        struct.unpack_from(endian + _STRUCT_CHAR[p.dtype], data, pos)[0])
                    pos += np.dtype(p.dtype).itemsize
    except struct.error:
        raise _truncated(source, el) from None
    return _collected_columns(el, scalars, lists), pos


def _to_numbers(tokens: Sequence[bytes], source: str, el: PlyElement) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.bytes_).astype(np.float64)
    except ValueError:
        raise _not_a_number(source, el) from None


def _ascii_element(tokens: list[bytes], pos: int, el: PlyElement, source: str):
    """Parse ``el`` from the whitespace-separated token stream starting at ``tokens[pos]``."""
    if el.count == 0:
        return {p.name: (PlyList(np.zeros(0, np.int64), np.zeros(0, p.dtype)) if p.is_list
                         else np.zeros(0, p.dtype)) for p in el.properties}, pos
    # Fast path: the record layout of the first record, repeated.
    layout, off = [], pos
    for p in el.properties:
        if p.is_list:
            if off >= len(tokens):
                break
            n = int(_to_numbers(tokens[off:off + 1], source, el)[0])
            if n < 0:
                raise _negative_length(source, el, p, n)
            layout.append((p, n))
            off += 1 + max(n, 0)
        else:
            layout.append((p, None))
            off += 1
    width = off - pos
    end = pos + width * el.count
    if len(layout) == len(el.properties) and end <= len(tokens):
        table = _to_numbers(tokens[pos:end], source, el).reshape(el.count, width)
        columns, col, uniform = {}, 0, True
        for p, n in layout:
            if n is None:
                columns[p.name] = table[:, col].astype(p.dtype)
                col += 1
            else:
                if np.any(table[:, col] != n):
                    uniform = False
                    break
                counts = np.full(el.count, n, np.int64)
                columns[p.name] = PlyList(counts, table[:, col + 1:col + 1 + n].astype(p.dtype)
                                          .reshape(-1))
                col += 1 + n
        if uniform:
            return columns, end
    # Slow path: record by record.
    scalars, lists = _collectors(el)
    try:
        for _ in range(el.count):
            for p in el.properties:
                if p.is_list:
                    n = int(float(tokens[pos]))
                    if n < 0:
                        raise _negative_length(source, el, p, n)
                    if pos + 1 + n > len(tokens):
                        raise IndexError
                    lists[p.name][0].append(n)
                    lists[p.name][1].extend(float(t) for t in tokens[pos + 1:pos + 1 + n])
                    pos += 1 + n
                else:
                    scalars[p.name].append(float(tokens[pos]))
                    pos += 1
    except IndexError:
        raise _truncated(source, el) from None
    except ValueError as exc:
        if isinstance(exc, _PlyError):
            raise
        raise _not_a_number(source, el) from None
    return _collected_columns(el, scalars, lists), pos


def read_ply_elements(path, *, copy: bool = True
                      ) -> tuple[PlyHeader, dict[str, dict[str, np.ndarray | PlyList]]]:
    """Read every element of a PLY file.

    Args:
        path: the ``.ply`` file.
        copy: ``False``: a scalar property of a binary file in the machine's byte order may
            come as a read-only, strided view into the file's bytes (one copy fewer, for a
            caller that copies the columns anyway, such as
            :func:`mi_normalmap.meshes.read_ply`, which stacks them).

    Returns:
        ``(header, elements)``: ``elements[element_name][property_name]`` is an (N,) numpy
        array in the property's type, or a :class:`PlyList` for list properties.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a well-formed PLY file (the message names it and says why).
    """
    path = Path(path)
    data = path.read_bytes()
    source = str(path)
    header = parse_ply_header(data, source)
    elements: dict[str, dict] = {}
    if header.format == "ascii":
        tokens = data[header.data_offset:].split()
        pos = 0
        for el in header.elements:
            elements[el.name], pos = _ascii_element(tokens, pos, el, source)
        return header, elements
    endian = _FORMATS[header.format]
    pos = header.data_offset
    for el in header.elements:
        fast = _binary_fast(data, pos, el, endian, copy)
        if fast is None:
            fast = _binary_slow(data, pos, el, endian, source)
        elements[el.name], pos = fast
    return header, elements


# ---------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------
def write_ply_arrays(path, vertex: Mapping[str, np.ndarray], faces: np.ndarray,
                     comments: Sequence[str] = (), *, scratch: np.ndarray | None = None) -> Path:
    """Write a binary little-endian PLY file of triangles; atomic.

    Args:
        path: output file.
        vertex: property name -> (V,) values, in the order they are written; every value is
            stored as ``float`` (float32), the type Mitsuba holds vertex data in.
        faces: (F, 3) non-negative integer vertex indices, written as
            ``property list uchar uint vertex_indices`` (``int`` when they fit, as most tools
            expect).
        comments: ``comment`` lines for the header (one line each).
        scratch: a writable C-contiguous array that is no longer needed (its bytes are
            overwritten) to build the binary records in when it is large enough, instead
            of new memory (in a new process every new page costs a fault; the tangents
            file passes its corner tangents, done with after the split).

    Raises:
        ValueError: a property name is empty or has whitespace, property lengths differ,
            ``faces`` is not (F, 3), or a comment is not one line of ASCII.
    """
    names = list(vertex)
    if not names:
        raise ValueError("write_ply_arrays: vertex must have at least one property (x, y, z)")
    count = None
    for name in names:
        if not name or name.split() != [name]:
            raise ValueError(f"write_ply_arrays: invalid PLY property name {name!r} "
                             "(accepted: non-empty, no whitespace)")
        n = np.shape(vertex[name])
        if len(n) != 1 or (count is not None and n[0] != count):
            want = "V" if count is None else count
            raise ValueError(f"write_ply_arrays: vertex[{name!r}] has shape {n}; every property "
                             f"must be 1-D with the same length ({want})")
        count = n[0]
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"write_ply_arrays: faces has shape {faces.shape}; expected (F, 3)")
    for c in comments:
        if "\n" in c or "\r" in c or not c.isascii():
            raise ValueError(f"write_ply_arrays: comment {c!r} must be one line of ASCII text")
    index_type, index_dtype = (("int", "<i4") if faces.size == 0 or int(faces.max()) < 2**31
                               else ("uint", "<u4"))
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in comments]
    head.append(f"element vertex {count}")
    head += [f"property float {name}" for name in names]
    head.append(f"element face {faces.shape[0]}")
    head.append(f"property list uchar {index_type} vertex_indices")
    head.append("end_header")
    vdt = np.dtype([(name, "<f4") for name in names])
    fdt = np.dtype([("n", "u1"), ("i", index_dtype, (3,))])
    vbytes, fbytes = count * vdt.itemsize, faces.shape[0] * fdt.itemsize
    if (scratch is not None and scratch.flags.c_contiguous and scratch.flags.writeable
            and scratch.nbytes >= vbytes + fbytes):
        raw = scratch.reshape(-1).view(np.uint8)
        vrec = np.ndarray(count, vdt, buffer=raw, offset=0)
        frec = np.ndarray(faces.shape[0], fdt, buffer=raw, offset=vbytes)
    else:
        vrec, frec = np.empty(count, vdt), np.empty(faces.shape[0], fdt)
    for name in names:
        vrec[name] = vertex[name]
    frec["n"] = 3
    frec["i"] = faces

    def write(f) -> None:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        # the records' own buffers (C-contiguous), not tobytes() copies of them
        f.write(memoryview(vrec).cast("B"))
        f.write(memoryview(frec).cast("B"))

    return atomic_write(path, write)
