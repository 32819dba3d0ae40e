"""Mitsuba scene dictionaries -> scene XML (the subset our scene builders produce).

:func:`dict_to_xml` writes a ``mi.load_dict``-style dictionary as Mitsuba 3 XML without a
Mitsuba variant. Values it understands: nested dicts with a ``"type"`` (the element's tag comes
from :data:`PLUGIN_TAGS`), ``bool`` / ``int`` / ``float`` / ``str``, ``{"type": "rgb",
"value": [r, g, b]}``, (4, 4) matrices (numpy or anything with ``.matrix``) as ``<transform>``,
and 3-vectors under the names ``position`` (``<point>``) and ``direction`` (``<vector>``).
Top-level keys become ``id`` attributes, nested keys ``name`` attributes. Anything else is a
``TypeError`` naming the key.
"""
from __future__ import annotations

from xml.etree import ElementTree as ET

import numpy as np

__all__ = ["PLUGIN_TAGS", "dict_to_xml"]

#: Plugin type -> XML tag, for the types scene builders in this package emit.
PLUGIN_TAGS = {
    **{t: "bsdf" for t in ("tangentnormalmap", "worldspacenormalmap", "blinnphong", "principled",
                           "diffuse", "twosided", "mask", "normalmap", "roughplastic",
                           "conductor", "plastic", "dielectric")},
    **{t: "texture" for t in ("bitmap", "checkerboard")},
    **{t: "shape" for t in ("ply", "obj", "serialized", "rectangle", "sphere", "disk", "cube")},
    **{t: "emitter" for t in ("point", "spot", "directional", "constant", "envmap", "area")},
    **{t: "sensor" for t in ("perspective", "orthographic", "thinlens")},
    **{t: "film" for t in ("hdrfilm",)},
    **{t: "sampler" for t in ("independent", "stratified", "multijitter")},
    **{t: "rfilter" for t in ("box", "gaussian", "tent")},
    **{t: "integrator" for t in ("direct", "path", "aov")},
}
_VECTOR_TAGS = {"position": "point", "direction": "vector"}


def _num(x) -> str:
    return repr(float(x))


def _matrix(value):
    m = getattr(value, "matrix", value)
    try:
        arr = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return arr if arr.shape == (4, 4) else None


def _element(parent, key: str, value, top: bool) -> None:
    name_attr = {"id": key} if top else {"name": key}
    if isinstance(value, dict):
        kind = value.get("type")
        if kind == "rgb":
            v = value["value"]
            v = [v] * 3 if np.isscalar(v) else list(v)
            ET.SubElement(parent, "rgb", {"name": key, "value": ", ".join(map(_num, v))})
            return
        if kind not in PLUGIN_TAGS:
            raise TypeError(f"dict_to_xml: {key!r} has plugin type {kind!r}, which has no "
                            f"known XML tag")
        el = ET.SubElement(parent, PLUGIN_TAGS[kind], {"type": kind, **name_attr})
        for k, v in value.items():
            if k != "type":
                _element(el, k, v, False)
        return
    if isinstance(value, bool):
        ET.SubElement(parent, "boolean", {"name": key, "value": str(value).lower()})
    elif isinstance(value, (int, np.integer)):
        ET.SubElement(parent, "integer", {"name": key, "value": str(int(value))})
    elif isinstance(value, (float, np.floating)):
        ET.SubElement(parent, "float", {"name": key, "value": _num(value)})
    elif isinstance(value, str):
        ET.SubElement(parent, "string", {"name": key, "value": value})
    elif key in _VECTOR_TAGS:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
        ET.SubElement(parent, _VECTOR_TAGS[key], {"name": key, "value": ", ".join(map(_num, v))})
    elif (m := _matrix(value)) is not None:
        tr = ET.SubElement(parent, "transform", {"name": key})
        ET.SubElement(tr, "matrix", {"value": " ".join(_num(x) for x in m.reshape(-1))})
    else:
        raise TypeError(f"dict_to_xml: {key!r} = {type(value).__name__} cannot be written "
                        "as XML")


def dict_to_xml(scene: dict, *, comment: str | None = None) -> str:
    """The XML text (with declaration) of a ``{"type": "scene", ...}`` dictionary."""
    if scene.get("type") != "scene":
        raise ValueError("dict_to_xml: expected a dict with type 'scene'")
    root = ET.Element("scene", {"version": "3.0.0"})
    for key, value in scene.items():
        if key != "type":
            _element(root, key, value, True)
    ET.indent(root, space="    ")
    head = '<?xml version="1.0" encoding="utf-8"?>\n'
    if comment:
        head += "<!--\n" + "\n".join(f"    {line}" for line in comment.splitlines()) + "\n-->\n"
    return head + ET.tostring(root, encoding="unicode") + "\n"
