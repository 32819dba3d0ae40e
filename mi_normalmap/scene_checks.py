"""What a scene file asks for, checked before Mitsuba reads it (see docs/validation.md).

Mitsuba 3.9.1 trusts its inputs in places where a mistake costs more than an error message: a
PLY face index out of range reads out of bounds (a segmentation fault), a 1-channel normal map
fails deep inside a render with a long traceback, a corrupt PNG fails with "seek to offset
18446744073709551606". :func:`check_scene_file` walks a scene's XML (following ``<include>``,
substituting ``$name`` parameters and ``<default>`` values, resolving ``<ref>`` ids and
``<path>`` folders as Mitsuba's file resolver does) and checks, without loading the scene:

* every mesh file of a ``ply``, ``obj`` or ``serialized`` shape (:mod:`mi_normalmap.io.validate`:
  header, truncation, every face index in range);
* every ``bitmap`` texture's file decodes completely; the normal map of a ``normalmap``,
  ``tangentnormalmap`` or ``worldspacenormalmap`` BSDF has 3 or 4 channels, and one of the
  built-in ``normalmap`` loaded with ``raw=false`` (sRGB-decoded: wrong normals) gives a
  :class:`UserWarning` (our plugins check this themselves when they load);
* every film's ``width`` and ``height`` are integers >= 1.

:func:`check_film_memory` compares a loaded film's size with the memory available (the
smallest of ``MemAvailable``, the cgroup limit and ``RLIMIT_AS``/``RLIMIT_DATA``).

A problem raises ``ValueError`` (one line naming the file, the value and what is accepted). Files
that cannot be found are left to Mitsuba, whose resolver may know more folders.
"""
from __future__ import annotations

import re
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Mapping

from ._util import available_memory
from .io.validate import check_image, check_mesh, check_serialized

__all__ = ["NORMALMAP_BSDFS", "bytes_per_pixel", "check_film_memory", "check_scene_file"]

#: BSDF types whose child texture ``normalmap`` holds a normal map.
NORMALMAP_BSDFS = ("normalmap", "tangentnormalmap", "worldspacenormalmap")
_MESH_TYPES = ("ply", "obj", "serialized")
_PARAM = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")
_MAX_INCLUDE_DEPTH = 16


class _Walk:
    def __init__(self, scene: Path, params: Mapping[str, str]):
        self.scene = scene
        self.params = dict(params)
        self.folders: list[Path] = [scene.parent]
        self.ids: dict[str, ET.Element] = {}
        self.warned: set[str] = set()
        self.current = scene  # the file whose elements are being collected

    def value(self, el: ET.Element, attr: str = "value") -> str | None:
        text = el.get(attr)
        if text is None:
            return None
        return _PARAM.sub(lambda m: self.params.get(m[1], m[0]), text)

    def resolve(self, name: str) -> Path | None:
        p = Path(name)
        if p.is_absolute():
            return p if p.exists() else None
        for folder in self.folders + [Path.cwd()]:
            if (folder / p).exists():
                return folder / p
        return None

    def prop(self, el: ET.Element, name: str) -> ET.Element | None:
        return next((c for c in el if c.get("name") == name), None)


class _Element(ET.Element):
    """An element that remembers where it is (``where``)."""


def _parse(path: Path) -> ET.Element:
    """The XML tree of ``path``; each element's ``where`` attribute is ``FILE:LINE:COL``."""
    from xml.parsers import expat

    parser = expat.ParserCreate()
    stack: list[ET.Element] = []
    roots: list[ET.Element] = []

    def start(tag, attrs):
        el = _Element(tag, attrs)
        el.where = f"{path}:{parser.CurrentLineNumber}:{parser.CurrentColumnNumber + 1}"
        (stack[-1].append(el) if stack else roots.append(el))
        stack.append(el)

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    try:
        with open(path, "rb") as f:
            parser.ParseFile(f)
    except (expat.ExpatError, OSError, ValueError):
        raise _Unparsed from None  # Mitsuba's own parser gives the better message
    if not roots:
        raise _Unparsed
    return roots[0]


class _Unparsed(Exception):
    pass


def _collect(walk: _Walk, root: ET.Element, depth: int) -> list[tuple[ET.Element, Path]]:
    """Every element of ``root`` and its includes, with the file it came from, in order."""
    out = []
    for el in root.iter():
        out.append((el, getattr(el, "where", walk.current)))
        if el.tag == "default" and el.get("name") and el.get("name") not in walk.params:
            walk.params[el.get("name")] = el.get("value", "")
        elif el.tag == "path" and el.get("value"):
            folder = Path(walk.value(el))
            walk.folders.append(folder if folder.is_absolute() else walk.scene.parent / folder)
        elif el.tag == "include" and el.get("filename") and depth < _MAX_INCLUDE_DEPTH:
            found = walk.resolve(walk.value(el, "filename"))
            if found is not None and found.suffix.lower() == ".xml":
                try:
                    sub = _parse(found)
                except _Unparsed:
                    continue
                before = walk.current
                walk.current = found
                out.extend(_collect(walk, sub, depth + 1))
                walk.current = before
        if el.get("id") and el.tag != "ref":
            walk.ids[el.get("id")] = el
    return out


def _filename(walk: _Walk, el: ET.Element) -> Path | None:
    """The file named by ``el``'s ``filename`` property, resolved as Mitsuba would, or None
    (no such property, an empty value, or not found: Mitsuba reports those itself)."""
    fn = walk.prop(el, "filename")
    name = walk.value(fn) if fn is not None else None
    return walk.resolve(name) if name else None


def _check_mesh(walk: _Walk, shape: ET.Element, origin: Path) -> None:
    found = _filename(walk, shape)
    if found is None:
        return
    index = 0
    si = walk.prop(shape, "shape_index")
    if si is not None:
        try:
            index = int(walk.value(si))
        except (TypeError, ValueError):
            index = 0
    try:
        if shape.get("type") == "serialized":
            check_serialized(found, index)
        elif found.suffix.lower() in (".ply", ".obj"):
            check_mesh(found)
    except ValueError as exc:
        raise ValueError(f"{origin}: {shape.get('type')} shape {exc}") from None


def _bitmap_of(walk: _Walk, el: ET.Element | None) -> ET.Element | None:
    if el is None:
        return None
    if el.tag == "ref":
        el = walk.ids.get(walk.value(el, "id") or "")
    if el is not None and el.tag == "texture" and el.get("type") == "bitmap":
        return el
    return None


def _check_bitmap(walk: _Walk, tex: ET.Element, origin: Path, normal_map_of: str | None):
    found = _filename(walk, tex)
    if found is None:
        return
    try:
        check_image(found, (3, 4) if normal_map_of else None)
    except ValueError as exc:
        extra = (f"; a normal map needs RGB (3) or RGBA (4) channels (bsdf "
                 f"{normal_map_of!r})") if normal_map_of and "channel" in str(exc) else ""
        raise ValueError(f"{origin}: bitmap texture {exc}{extra}") from None
    if normal_map_of == "normalmap":  # our plugins warn themselves (also for scene dicts)
        raw = walk.prop(tex, "raw")
        raw_value = (walk.value(raw) or "").strip().lower() if raw is not None else "false"
        key = str(found)
        if raw_value != "true" and key not in walk.warned:
            walk.warned.add(key)
            warnings.warn(f"{found}: normal map of a {normal_map_of!r} bsdf is loaded with "
                          f"raw=false, so Mitsuba sRGB-decodes it and the normals are wrong; "
                          f"add <boolean name=\"raw\" value=\"true\"/> (in {origin})",
                          UserWarning, stacklevel=3)


def _check_film(walk: _Walk, film: ET.Element, origin: Path) -> None:
    for name in ("width", "height"):
        el = walk.prop(film, name)
        if el is None:
            continue
        text = walk.value(el)
        try:
            v = int(text)
        except (TypeError, ValueError):
            continue  # Mitsuba names the bad literal itself
        if v < 1:
            raise ValueError(f"{origin}: film {name}={v} must be an integer >= 1")


def check_scene_file(path, params: Mapping[str, str] | None = None) -> None:
    """Check the files and film a scene XML refers to (see the module docstring).

    Args:
        path: the scene XML.
        params: its ``$name`` parameters as given to ``mi.load_file`` (they override the
            XML's ``<default>`` values).

    Raises:
        ValueError: a mesh, image or film value that Mitsuba would crash on, misrender or
            report badly; one line naming the file and the problem.

    Warns:
        UserWarning: a normal map loaded with ``raw=false``.

    An XML file that does not parse is left to Mitsuba (its message has the line and column).
    """
    scene = Path(path)
    params = {k: str(v) for k, v in (params or {}).items()}
    try:
        st = scene.stat()
        key = (str(scene.resolve()), st.st_mtime_ns, st.st_size, tuple(sorted(params.items())))
    except OSError:
        key = None
    if key is not None and key in _PASSED:
        return
    _check_scene_file(scene, params)
    if key is not None:
        _PASSED.add(key)


#: Scenes (path, mtime, size, params) that passed in this process: the command line checks
#: a scene before importing Mitsuba, and load_scene checks it again; once is enough.
_PASSED: set = set()


def _check_scene_file(scene: Path, params: dict) -> None:
    walk = _Walk(scene, params)
    try:
        root = _parse(scene)
    except _Unparsed:
        return
    elements = _collect(walk, root, 0)
    for el, origin in elements:
        kind = el.get("type")
        if el.tag == "shape" and kind in _MESH_TYPES:
            _check_mesh(walk, el, origin)
        elif el.tag == "film":
            _check_film(walk, el, origin)
        elif el.tag == "bsdf" and kind in NORMALMAP_BSDFS:
            tex = _bitmap_of(walk, walk.prop(el, "normalmap"))
            if tex is not None:
                _check_bitmap(walk, tex, origin, kind)
    checked = set()
    for el, origin in elements:
        if el.tag == "texture" and el.get("type") == "bitmap" and id(el) not in checked:
            checked.add(id(el))
            _check_bitmap(walk, el, origin, None)


def bytes_per_pixel(channels: int, passes: int) -> int:
    """Bytes of host and JIT memory a render of ``channels`` channels holds per pixel.

    The film's storage (channels + weight, float32, and its developed copy), the image copied
    out of it and the EXR writer's planes, the float64 sum of several passes, plus 8 bytes of
    slack: 64 for RGB, where ``benchmarks/validation.py`` measures a peak of 56-57 bytes per
    pixel (2048^2 and 4096^2 at 1 spp, llvm_ad_rgb). An estimate, not an exact account.
    """
    per = 4 * (channels + 1) * 2 + 4 * channels * 2 + 8  # film + develop, image + EXR, slack
    if passes > 1:
        per += 8 * channels
    return per


def check_film_memory(width: int, height: int, channels: int, passes: int = 1, *,
                      available: int | None = None, label: str = "film") -> None:
    """Refuse a film whose image would not fit in the memory available.

    Raises:
        ValueError: ``width`` or ``height`` < 1, or ``width * height *``
            :func:`bytes_per_pixel` exceeds ``available`` (default
            :func:`mi_normalmap._util.available_memory`); the message gives both figures.
    """
    if width < 1 or height < 1:
        raise ValueError(f"{label}: film size {width}x{height}: width and height must be >= 1")
    need = int(width) * int(height) * bytes_per_pixel(int(channels), int(passes))
    have = available_memory() if available is None else available
    if have is not None and need > have:
        raise ValueError(f"{label}: a {width}x{height} film with {channels} channel(s) needs "
                         f"about {need / 2**30:.1f} GiB, but {have / 2**30:.1f} GiB of memory "
                         "is available; render a smaller film (-D width=... / height=...) or "
                         "in crops")
