"""Mitsuba scene XML from a plain scene description: the one place that writes scene files.

A *plain scene* is what ``mi.load_dict`` takes, restricted to plain Python values so that it can
be written as XML (and turned into Mitsuba objects by
:func:`mi_normalmap.render.mitsuba_values`):

==================================  ==========================================================
value                               XML
==================================  ==========================================================
dict with ``"type"`` (a plugin)     ``<integrator|sensor|emitter|shape|bsdf|texture|sampler|
                                    film|rfilter type=...>`` (the tag from :data:`TAGS`, else
                                    ``bsdf``); at the top level its key becomes ``id``
``{"type": "rgb", "value": [...]}`` ``<rgb value="r, g, b"/>``
``bool`` / ``int`` / ``float``      ``<boolean>`` / ``<integer>`` / ``<float>`` (floats are
                                    written with ``repr``, which reads back bit for bit)
``str``                             ``<string>``
3 numbers (list or tuple)           ``<point>`` (``<vector>`` under the name ``direction``)
:class:`LookAt`, :class:`Matrix`    ``<transform><lookat/></transform>``, ``<transform>
                                    <matrix/></transform>`` (always 16 values)
:class:`Param`                      ``value="$name"`` with the element type of its default;
                                    the scene gets ``<default name value/>``
==================================  ==========================================================

Paths are written as given (make them relative to the XML file first). Writes are atomic.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from .._util import atomic_write

__all__ = ["TAGS", "LookAt", "Matrix", "Param", "scene_to_xml", "write_scene_xml"]

#: Plugin type -> XML tag, for the plugins our scenes use (any other type is a ``bsdf``).
TAGS = {
    **dict.fromkeys(("direct", "path", "prb", "aov", "depth"), "integrator"),
    **dict.fromkeys(("perspective", "orthographic"), "sensor"),
    **dict.fromkeys(("point", "spot", "directional", "constant", "envmap", "area"), "emitter"),
    **dict.fromkeys(("ply", "obj", "serialized", "rectangle", "disk", "sphere", "cube"), "shape"),
    **dict.fromkeys(("bitmap", "checkerboard"), "texture"),
    **dict.fromkeys(("independent", "stratified", "multijitter"), "sampler"),
    "hdrfilm": "film",
    **dict.fromkeys(("box", "gaussian", "tent"), "rfilter"),
}


@dataclass(frozen=True)
class LookAt:
    """A ``to_world`` from a camera position, the point it looks at and its up vector."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]


@dataclass(frozen=True)
class Matrix:
    """A 4x4 (or 3x3, for ``to_uv``) row-major transform matrix.

    A 3x3 matrix (a 2D affine map of UVs) is written as its 4x4 embedding: Mitsuba 3.9.1's XML
    parser reads a 9-value ``<matrix>`` as a 3D linear map and so drops a UV translation
    (``tests/io/test_scene_xml.py`` renders both ways).
    """

    values: tuple[tuple[float, ...], ...]

    def __post_init__(self):
        m = np.asarray(self.values, dtype=np.float64)
        if m.shape not in ((4, 4), (3, 3)) or not np.isfinite(m).all():
            raise ValueError(f"Matrix: expected a finite 4x4 or 3x3 matrix; got shape {m.shape}")
        object.__setattr__(self, "values", tuple(tuple(float(x) for x in row) for row in m))

    def as_4x4(self) -> tuple[tuple[float, ...], ...]:
        """The matrix as 4x4: a 3x3 ``[[a, b, c], [d, e, f], [0, 0, 1]]`` becomes
        ``[[a, b, 0, c], [d, e, 0, f], [0, 0, 1, 0], [0, 0, 0, 1]]``."""
        if len(self.values) == 4:
            return self.values
        (a, b, c), (d, e, f), _ = self.values
        return ((a, b, 0.0, c), (d, e, 0.0, f), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class Param:
    """A scene parameter: ``$name`` in the XML (default ``default``), ``default`` in a dict."""

    name: str
    default: bool | int | float | str


def _fmt(x) -> str:
    """Shortest text that reads back as the same float64 (so XML and dict scenes agree)."""
    return repr(float(x))


def _is_vector3(value) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))


def _scalar(value) -> tuple[str, str]:
    """(XML tag, value text) of a plain scalar."""
    if isinstance(value, bool):
        return "boolean", str(value).lower()
    if isinstance(value, (int, np.integer)):
        return "integer", str(int(value))
    if isinstance(value, (float, np.floating)):
        return "float", _fmt(value)
    if isinstance(value, str):
        return "string", value
    raise TypeError(f"scene_to_xml: cannot write {value!r} ({type(value).__name__}) as XML")


def _element(parent: ET.Element, key: str | None, value, params: dict, *, top: bool) -> None:
    attrs = {} if key is None else {"name": key}
    if isinstance(value, Param):
        if params.setdefault(value.name, value.default) != value.default:
            raise ValueError(f"scene_to_xml: parameter ${value.name} has two defaults: "
                             f"{params[value.name]!r} and {value.default!r}")
        tag, _ = _scalar(value.default)
        ET.SubElement(parent, tag, {**attrs, "value": f"${value.name}"})
    elif isinstance(value, dict) and value.get("type") == "rgb":
        ET.SubElement(parent, "rgb", {**attrs, "value": ", ".join(_fmt(c) for c in value["value"])})
    elif isinstance(value, dict):
        if "type" not in value:
            raise ValueError(f"scene_to_xml: {key!r}: a nested dict needs a 'type'")
        kind = value["type"]
        if top:
            attrs = {} if key is None else {"id": key}
        attrs = {"type": kind, **attrs}
        if "id" in value:
            attrs["id"] = value["id"]
        el = ET.SubElement(parent, TAGS.get(kind, "bsdf"), attrs)
        for k, v in value.items():
            if k not in ("type", "id"):
                _element(el, k, v, params, top=False)
    elif isinstance(value, LookAt):
        tr = ET.SubElement(parent, "transform", attrs)
        ET.SubElement(tr, "lookat", {k: ", ".join(_fmt(c) for c in getattr(value, k))
                                     for k in ("origin", "target", "up")})
    elif isinstance(value, Matrix):
        tr = ET.SubElement(parent, "transform", attrs)
        ET.SubElement(tr, "matrix", {"value": " ".join(_fmt(x) for row in value.as_4x4()
                                                       for x in row)})
    elif _is_vector3(value):
        tag = "vector" if key == "direction" else "point"
        ET.SubElement(parent, tag, {**attrs, "value": ", ".join(_fmt(c) for c in value)})
    else:
        tag, text = _scalar(value)
        ET.SubElement(parent, tag, {**attrs, "value": text})


def scene_to_xml(scene: dict, *, comment: str | None = None) -> str:
    """The XML text of a plain scene (``{"type": "scene", id: plugin, ...}``).

    ``comment`` (lines of text) goes into an XML comment after the declaration. Parameters
    (:class:`Param`) become ``<default>`` elements at the top of the scene, in order of use.

    Raises:
        ValueError: not a scene dict, a nested dict without ``type``, a parameter with two
            defaults. TypeError: a value with no XML form.
    """
    if not isinstance(scene, dict) or scene.get("type") != "scene":
        raise ValueError("scene_to_xml: expected a dict with type 'scene'")
    root = ET.Element("scene", version="3.0.0")
    params: dict = {}
    for key, value in scene.items():
        if key != "type":
            _element(root, key, value, params, top=True)
    for i, (name, default) in enumerate(params.items()):
        root.insert(i, ET.Element("default", name=name, value=_scalar(default)[1]))
    ET.indent(root, space="    ")
    head = '<?xml version="1.0" encoding="utf-8"?>\n'
    if comment:
        head += "<!--\n" + "".join(f"    {line}\n" for line in comment.splitlines()) + "-->\n"
    return head + ET.tostring(root, encoding="unicode") + "\n"


def write_scene_xml(path, scene: dict, *, comment: str | None = None) -> Path:
    """Write :func:`scene_to_xml` of ``scene`` to ``path`` (UTF-8, atomically)."""
    data = scene_to_xml(scene, comment=comment).encode("utf-8")
    return atomic_write(Path(path), lambda f: f.write(data))
