"""glTF 2.0 assets -> Mitsuba scenes with the file's tangent frames (``load_gltf``, ``convert``).

::

    read_gltf(path)              mi_normalmap.io.gltf: arrays per primitive, materials, images
    read_gltf_model(path)        -> GltfModel: world-space TriMesh + tangents per primitive
    load_gltf(path)              -> mi.load_dict scene dict (in-memory meshes and bitmaps)
    write_gltf_scene_xml(...)    -> scene XML + PLY meshes + images (``mi-normalmap convert``)

What a primitive becomes
------------------------
* **Geometry** in world space: the node's world matrix is baked into positions, normals and
  tangents (:func:`mi_normalmap.meshes.transform_mesh`); a mirroring matrix (``det < 0``)
  reverses the winding and flips the tangent signs, as glTF prescribes. Coordinates stay as
  the file has them (+Y up; no axis conversion). A primitive without ``NORMAL`` gets flat
  normals (glTF: "client implementations MUST calculate flat normals"): its triangles are
  unwelded and each carries its face normal.
* **Tangents** (only where the material has a ``normalTexture``): ``tangents="auto"`` takes the
  file's ``TANGENT`` when present, with ``vertex_tangent = xyz`` and
  **``vertex_tsign = -w``**: glTF's bitangent ``w * cross(n, t)`` points up the picture, ours
  (``tsign * cross(n, t)``) along ``+dp/dv``, down it (docs/tangents.md); a ``w`` within
  :data:`mi_normalmap.meshes.SIGN_TOL` of +-1 counts as +-1. Without ``TANGENT`` (or with
  ``tangents="recompute"``) they are MikkTSpace, computed in the primitive's own space on the
  UV set of the normal texture (what glTF prescribes) and then transformed.
* **UVs** are used as the file holds them: glTF's UV origin is the image's top-left corner,
  which is what Mitsuba's ``bitmap`` expects, so there is no v flip. A primitive has one UV set
  in Mitsuba: the normal texture's ``texCoord`` (else the base colour's, else 0); a texture on
  another set is drawn with that one (:class:`GltfWarning`).
* **BSDF**: Mitsuba's ``principled`` (``base_color`` = ``baseColorFactor`` x
  ``baseColorTexture``; ``roughness`` / ``metallic`` = factor x the G / B channel of
  ``metallicRoughnessTexture``), inside our ``tangentnormalmap`` (``convention="opengl"``,
  ``strength = normalTexture.scale``) where there is a normal texture, inside ``twosided`` when
  ``doubleSided``, inside ``mask`` for ``alphaMode`` MASK (opacity = alpha >= cutoff) and BLEND
  (opacity = alpha). No material: glTF's default (white, metallic 1, roughness 1).
* **Textures**: ``bitmap`` with the sampler's wrap mode (REPEAT -> ``repeat``, CLAMP_TO_EDGE ->
  ``clamp``, MIRRORED_REPEAT -> ``mirror``; Mitsuba has one mode for both axes: ``wrapS`` wins,
  with a warning when they differ) and ``filter_type`` ``nearest`` for a NEAREST ``magFilter``,
  else ``bilinear``. ``KHR_texture_transform`` becomes the bitmap's ``to_uv``; a rotation on a
  normal texture is refused (``tangentnormalmap`` accepts translations and scales only).
  Images that need no change are used as they are; a base colour with a factor, the split
  metallic/roughness channels and alpha masks are computed in linear float. ``load_gltf``
  keeps them in memory (``mi.Bitmap``); the XML writer writes them next to the scene.
* **Sensor and emitters**: the first camera of the scene (``yfov`` -> ``fov`` on the y axis,
  ``aspectRatio`` -> the film's width) and ``KHR_lights_punctual`` lights (point, spot,
  directional; intensities in cd / lux used as W/sr / W/m^2, colour times intensity); a scene
  without them gets :func:`mi_normalmap.assets.obj.default_view`. Keys ``camera``, ``light``,
  ``light_1``, ... so that a caller can replace them. ``emissiveFactor``/``emissiveTexture``
  and ``occlusionTexture`` are not rendered.

Importing this module does no work. :func:`load_gltf` needs an active variant with our plugins
registered; :func:`read_gltf_model` and :func:`write_gltf_scene_xml` need neither.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._util import atomic_write, stage
from ..images import srgb_decode
from ..io import gltf as gio
from ..io.exr import write_exr
from ..io.scene_xml import LookAt, Matrix
from ..io.scene_xml import write_scene_xml as write_xml
from ..meshes import (ANGLE_TOL_DEG, SIGN_TOL, TriMesh, to_mitsuba, transform_mesh,
                      write_ply)
from ..meshes.trimesh import _split_vertices
from ..render import mitsuba_values
from .. import tangents as _tangents   # lazy package: MikkTSpace loads only when computed
from ..variant import require_variant
from .obj import ConvertResult, _check_film, _identifier, default_view

__all__ = [
    "TANGENT_MODES",
    "GltfConvertResult",
    "GltfModel",
    "GltfPart",
    "GltfWarning",
    "load_gltf",
    "read_gltf_model",
    "scene_dict",
    "write_gltf_scene_xml",
]

#: Accepted values of ``tangents``.
TANGENT_MODES = ("auto", "recompute")

_FILM = dict(width=256, height=256, spp=16)


class GltfWarning(UserWarning):
    """Something in a glTF file that the scene cannot render exactly (named in the message)."""


@dataclass(frozen=True, eq=False)
class GltfPart:
    """One primitive as drawn by one node, ready for Mitsuba.

    Attributes:
        name: shape id (unique within the model).
        mesh: world-space :class:`TriMesh` (UVs as the file has them, normals always set).
        tangents: (V, 3) float32 world-space unit tangents, or ``None`` (no normal texture).
        tsign: (V,) float32 in {-1, +1}: ``bitangent = tsign * cross(n, t)`` along ``+dp/dv``.
        tangent_source: ``"file"`` (TANGENT, ``tsign = -w``), ``"mikktspace"`` or ``None``.
        material: the glTF material, or ``None`` (glTF's default material).
        primitive: the source :class:`mi_normalmap.io.gltf.GltfPrimitive`.
    """

    name: str
    mesh: TriMesh
    tangents: np.ndarray | None
    tsign: np.ndarray | None
    tangent_source: str | None
    material: gio.GltfMaterial | None
    primitive: gio.GltfPrimitive


@dataclass(frozen=True, eq=False)
class GltfModel:
    """What :func:`read_gltf_model` made of a glTF file."""

    path: Path
    file: gio.GltfFile
    parts: tuple[GltfPart, ...]
    bounds: np.ndarray

    @property
    def face_count(self) -> int:
        return sum(p.mesh.face_count for p in self.parts)


# ---------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------
def _flat(positions, faces, uvs, tangents):
    """Unweld: one vertex per corner, each with its face's unit normal (glTF flat normals)."""
    idx = faces.reshape(-1)
    p = positions[idx]
    tri = p.reshape(-1, 3, 3).astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    normals = np.repeat(n.astype(np.float32), 3, axis=0)
    new_faces = np.arange(idx.size, dtype=np.uint32).reshape(-1, 3)
    return (p, new_faces, None if uvs is None else uvs[idx], normals,
            None if tangents is None else tangents[idx])


def _uv_set(material: gio.GltfMaterial | None) -> int:
    if material is None:
        return 0
    for tex in (material.normal_texture, material.base_color_texture,
                material.metallic_roughness_texture):
        if tex is not None:
            return tex.tex_coord
    return 0


def _part(path: Path, prim: gio.GltfPrimitive, material, mode: str, name: str) -> GltfPart:
    uv_set = _uv_set(material)
    uvs = prim.texcoords.get(uv_set)
    needs = material is not None and material.normal_texture is not None
    where = f"{path}: {prim.name} (meshes[{prim.mesh}].primitives[{prim.primitive}])"
    if needs and uvs is None:
        raise ValueError(f"{where}: material {material.name!r} has a normalTexture on "
                         f"TEXCOORD_{uv_set}, which the primitive lacks")
    file_t = prim.tangents if (needs and mode == "auto") else None
    positions, faces, normals = prim.positions, prim.faces, prim.normals
    if normals is None:
        positions, faces, uvs, normals, file_t = _flat(positions, faces, uvs, file_t)
    try:
        mesh = TriMesh(positions, faces, uvs, normals)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None
    tangents = tsign = source = None
    if needs and file_t is not None:
        w = file_t[:, 3]
        off = np.abs(np.abs(w) - 1.0) > SIGN_TOL
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise ValueError(f"{where}: TANGENT element {i} has w = {float(w[i])}; glTF "
                             f"requires +1 or -1")
        tangents = np.ascontiguousarray(file_t[:, :3])
        tsign = (-np.sign(w)).astype(np.float32)          # glTF w -> our vertex_tsign
        source = "file"
    elif needs:
        with stage("tangents"):
            corner = _tangents.corner_tangents(mesh.positions, mesh.uvs, mesh.faces,
                                               mesh.normals, method="mikktspace")
        with stage("split"):                 # (no copies of the local mesh's arrays)
            mesh, tangents, tsign = _split_vertices(mesh, corner, ANGLE_TOL_DEG, False,
                                                    copy=False)
        source = "mikktspace"
    if not np.array_equal(prim.world, np.eye(4)):
        try:
            with stage("transform"):
                mesh, tangents, tsign = transform_mesh(mesh, prim.world, tangents, tsign)
        except ValueError as exc:
            raise ValueError(f"{where}: node {prim.node}: {exc}") from None
    return GltfPart(name, mesh, tangents, tsign, source, material, prim)


def read_gltf_model(path, *, scene_index: int | None = None,
                    tangents: str = "auto") -> GltfModel:
    """Read a glTF file into world-space parts with tangent frames (module docstring).

    Args:
        path: ``.gltf`` (external or data-URI buffers) or ``.glb``.
        scene_index: ``scenes[i]`` to load; ``None``: the file's default scene.
        tangents: ``"auto"`` (the file's TANGENT where present, else MikkTSpace) or
            ``"recompute"`` (always MikkTSpace).

    Raises:
        FileNotFoundError, OSError: the file, a buffer or an image is missing or unreadable.
        ValueError: a malformed or unsupported file (the message starts with the path), a
            bad ``tangents`` value, or a scene without triangles.
    """
    if tangents not in TANGENT_MODES:
        raise ValueError(f"load_gltf: tangents={tangents!r}; accepted: "
                         f"{', '.join(map(repr, TANGENT_MODES))}")
    with stage("read"):
        data = gio.read_gltf(path, scene_index=scene_index)
    if not data.primitives:
        raise ValueError(f"{data.path}: scene {data.scene} has no mesh primitives to render")
    taken: set[str] = set()
    parts = []
    for prim in data.primitives:
        material = None if prim.material is None else data.materials[prim.material]
        parts.append(_part(data.path, prim, material, tangents,
                           _identifier(prim.name, taken)))
    lo = np.min([p.mesh.positions.min(axis=0) for p in parts], axis=0)
    hi = np.max([p.mesh.positions.max(axis=0) for p in parts], axis=0)
    return GltfModel(data.path, data, tuple(parts), np.stack([lo, hi]).astype(np.float64))


# ---------------------------------------------------------------------------------------
# Textures
# ---------------------------------------------------------------------------------------
def _unit(arr: np.ndarray) -> np.ndarray:
    """uint8/uint16 pixels -> float32 in [0, 1]."""
    scale = 65535.0 if arr.dtype == np.uint16 else 255.0
    return arr.astype(np.float32) / np.float32(scale)


class _Textures:
    """Bitmap dictionaries for a model's textures, in memory or as files (cached)."""

    def __init__(self, model: GltfModel, out_dir: Path | None = None, stem: str = "scene"):
        self.model = model
        self.out_dir = out_dir
        self.stem = stem
        self._pixels: dict[int, np.ndarray] = {}
        self._by_mitsuba: dict[int, object] = {}
        self._done: dict[tuple, object] = {}
        self.written: list[Path] = []

    def pixels(self, index: int) -> np.ndarray:
        if index not in self._pixels:
            self._pixels[index] = self.model.file.images[index].decode()
        return self._pixels[index]

    def decoded_by_mitsuba(self, index: int):
        """Image ``index`` as an ``mi.Bitmap`` decoded by Mitsuba's own PNG reader, or ``None``.

        Only for an in-memory scene and an 8-bit RGB or RGBA, non-interlaced PNG (read from
        its IHDR): PNG is lossless, so these are the pixels PIL gives, and they are what
        Mitsuba reads from the file that ``convert`` writes unchanged; it spares a first
        load the import of PIL (~30 ms). Any other image, or one Mitsuba cannot read, goes
        through :meth:`pixels` (PIL) as before.
        """
        if index not in self._by_mitsuba:
            value = None
            img = self.model.file.images[index]
            if self.out_dir is None and img.mime == "image/png":
                data = img.read_bytes()
                head = data[:29]
                if (len(head) == 29 and head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR"
                        and head[24] == 8 and head[25] in (2, 6) and head[28] == 0):
                    import mitsuba as mi

                    try:
                        stream = mi.MemoryStream(len(data))
                        stream.write(data)
                        stream.seek(0)
                        bm = mi.Bitmap(stream)
                    except RuntimeError:
                        bm = None
                    if (bm is not None and bm.channel_count() in (3, 4)
                            and bm.component_format() == mi.Struct.Type.UInt8):
                        value = bm
            self._by_mitsuba[index] = value
        return self._by_mitsuba[index]

    def _source(self, key: tuple, image: int, array_fn, raw: bool, suffix: str):
        """An in-memory ``mi.Bitmap`` or a written file name for one derived image."""
        if key in self._done:
            return self._done[key]
        img = self.model.file.images[image]
        if self.out_dir is None:
            import mitsuba as mi

            arr = array_fn()
            value = mi.Bitmap(np.array(arr, order="C", copy=True))
            if arr.dtype == np.uint8 and not raw:
                value.set_srgb_gamma(True)
        else:
            name = f"{self.stem}_{img.name}{suffix}"
            if array_fn is None:                       # the file's bytes, unchanged
                file = self.out_dir / (name + img.suffix)
                data = img.read_bytes()
                atomic_write(file, lambda f: f.write(data))
            else:
                file = write_exr(self.out_dir / (name + ".exr"), array_fn())
            self.written.append(file)
            value = file
        self._done[key] = value
        return value

    def check_normal(self, tex: gio.GltfTexture, material: gio.GltfMaterial) -> None:
        """Refuse a normal texture the plugin cannot use (rotated, fewer than 3 channels)."""
        path = self.model.path
        if tex.rotation != 0.0:
            raise ValueError(f"{path}: material {material.name!r}: KHR_texture_transform "
                             f"rotation {tex.rotation} on the normalTexture is not supported "
                             "(tangentnormalmap follows translations and scales of to_uv only)")
        bm = self.decoded_by_mitsuba(tex.image)
        channels = bm.channel_count() if bm is not None else self.pixels(tex.image).shape[2]
        if channels < 3:
            raise ValueError(f"{path}: material {material.name!r}: the normal texture "
                             f"(images[{tex.image}]) has {channels} channel(s); expected RGB")

    def bitmap(self, tex: gio.GltfTexture, role: str, material: gio.GltfMaterial,
               part_uv_set: int) -> dict:
        """The bitmap dict of ``tex`` for ``role`` (normal, base_color, roughness, metallic,
        opacity)."""
        path = self.model.path
        if tex.tex_coord != part_uv_set:
            warnings.warn(f"{path}: material {material.name!r}: the {role} texture uses "
                          f"TEXCOORD_{tex.tex_coord}, but the shape has TEXCOORD_{part_uv_set} "
                          "(Mitsuba meshes hold one UV set); drawn with that one",
                          GltfWarning, stacklevel=3)
        if tex.wrap_s != tex.wrap_t:
            warnings.warn(f"{path}: material {material.name!r}: sampler wraps S with "
                          f"{tex.wrap_s} and T with {tex.wrap_t}; Mitsuba's bitmap has one "
                          f"wrap mode: {tex.wrap_s} for both", GltfWarning, stacklevel=3)
        px = lambda: self.pixels(tex.image)  # noqa: E731
        if role == "normal":
            self.check_normal(tex, material)
            bm = self.decoded_by_mitsuba(tex.image)
            src = self._source(("n", tex.image), tex.image,
                               None if self.out_dir is not None
                               else (lambda: px()[..., :3]) if bm is None
                               else (lambda: np.asarray(bm)[..., :3]), True, "")
            raw = True
        elif role == "base_color":
            factor = np.asarray(material.base_color_factor[:3], np.float32)
            if np.all(factor == 1.0):
                src = self._source(("c", tex.image), tex.image,
                                   None if self.out_dir is not None
                                   else (lambda: np.ascontiguousarray(_rgb8(px()))),
                                   False, "")
                raw = False
            else:
                src = self._source(("c", tex.image, tuple(factor)), tex.image,
                                   lambda: srgb_decode(_unit(_rgb8(px()))).astype(np.float32) * factor,
                                   True, "_basecolor")
                raw = True
        elif role in ("roughness", "metallic"):
            channel, factor = ((1, material.roughness_factor) if role == "roughness"
                               else (2, material.metallic_factor))
            src = self._source((role, tex.image, factor), tex.image,
                               lambda: _unit(_channel(px(), channel))[..., None]
                               * np.float32(factor), True, f"_{role}")
            raw = True
        elif role == "opacity":
            mode, cutoff = material.alpha_mode, material.alpha_cutoff
            a = np.float32(material.base_color_factor[3])

            def alpha():
                p = px()
                value = (_unit(p[..., -1]) if p.shape[2] in (2, 4)
                         else np.ones(p.shape[:2], np.float32)) * a
                if mode == "MASK":
                    value = (value >= cutoff).astype(np.float32)
                return value[..., None]
            src = self._source(("a", tex.image, mode, cutoff, float(a)), tex.image, alpha,
                               True, "_opacity")
            raw = True
        else:                                               # pragma: no cover
            raise AssertionError(role)
        out = {"type": "bitmap", "raw": raw,
               "filter_type": "nearest" if tex.nearest else "bilinear",
               "wrap_mode": tex.wrap_s}
        if isinstance(src, Path):
            out["filename"] = src
        else:
            out["bitmap"] = src
        if tex.has_transform:
            m = tex.uv_matrix
            out["to_uv"] = Matrix([[m[0, 0], m[0, 1], m[0, 2]], [m[1, 0], m[1, 1], m[1, 2]],
                                   [0.0, 0.0, 1.0]])
        return out


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _rgb8(p: np.ndarray) -> np.ndarray:
    """RGB of an L / LA / RGB / RGBA pixel array."""
    if p.shape[2] >= 3:
        return p[..., :3]
    return np.repeat(p[..., :1], 3, axis=2)


def _channel(p: np.ndarray, c: int) -> np.ndarray:
    return p[..., c] if p.shape[2] > c else p[..., 0]


# ---------------------------------------------------------------------------------------
# Materials
# ---------------------------------------------------------------------------------------
def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(c) for c in value]}


def bsdf_dict(material: gio.GltfMaterial | None, textures: _Textures, uv_set: int = 0) -> dict:
    """The BSDF dict of a glTF material (module docstring); matrices as numpy (4, 4)."""
    if material is None:
        return {"type": "principled", "base_color": _rgb((1.0, 1.0, 1.0)), "metallic": 1.0,
                "roughness": 1.0}
    m = material
    bsdf: dict = {"type": "principled"}
    if m.base_color_texture is not None:
        bsdf["base_color"] = textures.bitmap(m.base_color_texture, "base_color", m, uv_set)
    else:
        bsdf["base_color"] = _rgb(m.base_color_factor[:3])
    if m.metallic_roughness_texture is not None:
        bsdf["roughness"] = textures.bitmap(m.metallic_roughness_texture, "roughness", m, uv_set)
        bsdf["metallic"] = textures.bitmap(m.metallic_roughness_texture, "metallic", m, uv_set)
    else:
        bsdf["roughness"] = float(m.roughness_factor)
        bsdf["metallic"] = float(m.metallic_factor)
    if m.normal_texture is not None:
        bsdf = {"type": "tangentnormalmap",
                "normalmap": textures.bitmap(m.normal_texture, "normal", m, uv_set),
                "convention": "opengl", "strength": float(m.normal_scale),
                "tangents": "auto", "bsdf": bsdf}
    if m.double_sided:
        bsdf = {"type": "twosided", "bsdf": bsdf}
    if m.alpha_mode != "OPAQUE":
        a = float(m.base_color_factor[3])
        if m.base_color_texture is not None:
            opacity = textures.bitmap(m.base_color_texture, "opacity", m, uv_set)
        elif m.alpha_mode == "MASK":
            opacity = 1.0 if a >= m.alpha_cutoff else 0.0
        else:
            opacity = a
        if not (isinstance(opacity, float) and opacity == 1.0):
            bsdf = {"type": "mask", "opacity": opacity, "bsdf": bsdf}
    return bsdf


# ---------------------------------------------------------------------------------------
# Sensor and emitters
# ---------------------------------------------------------------------------------------
_FLIP = np.diag([-1.0, 1.0, -1.0, 1.0])   # glTF looks along -Z (x right); Mitsuba +Z (x left)


def _rigid(world: np.ndarray) -> np.ndarray:
    """The rotation + translation of a world matrix (scale and shear removed)."""
    m = np.eye(4)
    u, _, vt = np.linalg.svd(world[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = r @ np.diag([1.0, 1.0, -1.0])
    m[:3, :3], m[:3, 3] = r, world[:3, 3]
    return m


def _framing(model: GltfModel, width: int, height: int, spp: int, seed: int) -> dict:
    view = default_view(model.bounds)
    size = float(np.linalg.norm(model.bounds[1] - model.bounds[0])) or 1.0
    film = {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgb",
            "component_format": "float32", "rfilter": {"type": "box"}}
    sampler = {"type": "independent", "sample_count": spp, "seed": seed}
    out: dict = {"integrator": {"type": "direct"}}
    cams = model.file.cameras
    if cams:
        c = cams[0]
        to_world = _rigid(c.world) @ _FLIP
        if c.kind == "perspective":
            if c.aspect:
                film["width"] = max(1, int(round(height * c.aspect)))
            cam = {"type": "perspective", "fov": float(np.degrees(c.yfov)), "fov_axis": "y"}
        else:
            film["width"] = max(1, int(round(height * c.xmag / c.ymag)))
            to_world = to_world @ np.diag([c.xmag, c.ymag, 1.0, 1.0])
            cam = {"type": "orthographic"}
        cam.update(near_clip=float(max(c.znear, 1e-4)),
                   far_clip=float(c.zfar if c.zfar else 100.0 * size + 1e4),
                   to_world=Matrix(to_world))
    else:
        cam = {"type": "perspective", "fov": view.fov, "fov_axis": "smaller",
               "near_clip": 0.01, "far_clip": 1e4,
               "to_world": LookAt(view.origin, view.target, view.up)}
    cam.update(sampler=sampler, film=film)
    out["camera"] = cam
    lights = model.file.lights
    if not lights:
        out["light"] = {"type": "point", "position": list(view.light_position),
                        "intensity": _rgb([view.light_intensity] * 3)}
    for i, li in enumerate(lights):
        key = "light" if i == 0 else f"light_{i}"
        color = np.asarray(li.color, np.float64) * li.intensity
        if li.kind == "point":
            out[key] = {"type": "point", "position": [float(x) for x in li.world[:3, 3]],
                        "intensity": _rgb(color)}
        elif li.kind == "spot":
            outer = float(np.degrees(li.outer_cone_angle))
            inner = float(np.degrees(min(li.inner_cone_angle, li.outer_cone_angle)))
            out[key] = {"type": "spot", "to_world": Matrix(_rigid(li.world) @ _FLIP),
                        "cutoff_angle": outer, "beam_width": inner, "intensity": _rgb(color)}
        else:
            d = -li.world[:3, 2]
            out[key] = {"type": "directional",
                        "direction": [float(x) for x in d / (np.linalg.norm(d) or 1.0)],
                        "irradiance": _rgb(color)}
    return out


# ---------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------
def scene_dict(model: GltfModel, *, framing: bool = True, width: int = _FILM["width"],
               height: int = _FILM["height"], spp: int = _FILM["spp"], seed: int = 0) -> dict:
    """The ``mi.load_dict`` dictionary of a :class:`GltfModel` (active variant, plugins
    registered): one ``mi.Mesh`` per part under ``part.name`` with its BSDF set; ``camera``
    and ``light`` (``light_1``, ...) unless ``framing=False``."""
    mi = require_variant("load_gltf", then=" and mi_normalmap.register()")
    _check_film(width, height, spp, seed)
    out: dict = {"type": "scene"}
    if framing:
        out.update(mitsuba_values(_framing(model, int(width), int(height), int(spp),
                                                int(seed))))
    textures = _Textures(model)
    for part in model.parts:
        with stage("material"):
            bsdf = bsdf_dict(part.material, textures, _uv_set(part.material))
            try:
                bsdf = mi.load_dict(mitsuba_values(bsdf))
            except RuntimeError as exc:
                raise ValueError(f"{model.path}: {part.name}: the material cannot be built "
                                 f"({' '.join(str(exc).split())[-300:]})") from None
        with stage("mesh"):
            mesh = to_mitsuba(part.mesh, part.tangents, part.tsign, name=part.name)
        mesh.set_bsdf(bsdf)
        out[part.name] = mesh
    return out


def load_gltf(path, *, scene_index: int | None = None, tangents: str = "auto",
              framing: bool = True, width: int = _FILM["width"], height: int = _FILM["height"],
              spp: int = _FILM["spp"], seed: int = 0) -> dict:
    """Load a glTF 2.0 file (``.gltf`` / ``.glb``) as a Mitsuba scene dict.

    Needs an active variant with our plugins registered (``mi_normalmap.register()``); the
    result goes to ``mi.load_dict``. One shape per (node, primitive), its BSDF a
    ``tangentnormalmap`` where the material has a normal texture; ``camera`` and ``light``
    keys the caller may replace. See the module docstring for tangents (``vertex_tsign =
    -w``), UVs, materials, textures, cameras and lights.

    Args:
        path: the file.
        scene_index: which ``scenes[i]``; ``None``: the file's default scene.
        tangents: ``"auto"`` (the file's TANGENT, else MikkTSpace) or ``"recompute"``.
        framing: ``False`` leaves out integrator, camera and lights.
        width, height, spp, seed: film and sampler settings (a glTF camera's aspect ratio
            sets the width).

    Raises:
        FileNotFoundError, OSError, ValueError: see :func:`read_gltf_model`; every message
        starts with the file's path.
    """
    model = read_gltf_model(path, scene_index=scene_index, tangents=tangents)
    return scene_dict(model, framing=framing, width=width, height=height, spp=spp, seed=seed)


@dataclass(frozen=True)
class GltfConvertResult(ConvertResult):
    """What :func:`write_gltf_scene_xml` wrote: :class:`~mi_normalmap.assets.obj.ConvertResult`
    and the images written beside the scene (GLB-embedded or data-URI textures)."""

    image_paths: tuple[Path, ...] = ()

    def summary(self) -> str:
        return (f"{self.xml_path}: {len(self.part_names)} shape(s) "
                f"({', '.join(self.part_names)}), {self.face_count} triangles, "
                f"{self.vertex_count} vertices; {len(self.ply_paths)} mesh(es), "
                f"{len(self.image_paths)} image(s)")


def write_gltf_scene_xml(gltf_path, xml_path, *, mesh_dir=None, scene_index: int | None = None,
                         tangents: str = "auto", width: int = _FILM["width"],
                         height: int = _FILM["height"], spp: int = _FILM["spp"]
                         ) -> GltfConvertResult:
    """Convert a glTF file into a scene XML, PLY meshes (with ``tangent_x/_y/_z`` and
    ``tsign_x``) and the images the materials use, all written into ``mesh_dir`` (default:
    the XML's folder) as ``<xml stem>_<name>``. Needs no Mitsuba variant. The whole file is
    read and checked before anything is written; each file is written atomically.

    Raises:
        FileNotFoundError: the input, or the folder of ``xml_path`` / ``mesh_dir``, is missing.
        ValueError, OSError: see :func:`read_gltf_model`; ``xml_path`` must end in ``.xml``.
    """
    xml_path = Path(xml_path)
    if xml_path.suffix.lower() != ".xml":
        raise ValueError(f"write_gltf_scene_xml: xml_path={str(xml_path)!r} must end in .xml")
    _check_film(width, height, spp, 0)
    xml_dir = xml_path.parent.resolve()
    mesh_dir = xml_dir if mesh_dir is None else Path(mesh_dir).resolve()
    for folder, what in ((xml_dir, "xml_path"), (mesh_dir, "mesh_dir")):
        if not folder.is_dir():
            raise FileNotFoundError(2, f"the folder of {what} does not exist: {folder}",
                                    str(folder))
    model = read_gltf_model(gltf_path, scene_index=scene_index, tangents=tangents)
    # Decode every image first: a broken one fails before any file is written.
    staged = _Textures(model)
    for part in model.parts:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GltfWarning)
            _check_images(part.material, staged)
    textures = _Textures(model, out_dir=mesh_dir, stem=xml_path.stem)
    scene: dict = {"type": "scene"}
    scene.update(_framing(model, int(width), int(height), int(spp), 0))
    plys = []
    for part in model.parts:
        bsdf = bsdf_dict(part.material, textures, _uv_set(part.material))
        ply = mesh_dir / f"{xml_path.stem}_{part.name}.ply"
        write_ply(ply, part.mesh, part.tangents, part.tsign)
        plys.append(ply)
        scene[part.name] = {"type": "ply", "filename": _rel(ply, xml_dir), "bsdf": bsdf}
    _relative_filenames(scene, xml_dir)
    write_xml(xml_path, scene, comment=(
        f"{model.path.name} converted by mi-normalmap convert: meshes with their tangent\n"
        "frames in PLY files (tangent_x/_y/_z, tsign_x = -glTF w), principled BSDFs inside\n"
        "tangentnormalmap (OpenGL-convention normal maps). Register our plugins before\n"
        "loading (mi_normalmap.register())."))
    return GltfConvertResult(xml_path=xml_path, ply_paths=tuple(plys),
                             part_names=tuple(p.name for p in model.parts),
                             face_count=model.face_count,
                             vertex_count=sum(p.mesh.vertex_count for p in model.parts),
                             image_paths=tuple(textures.written))


def _check_images(material, staged: _Textures) -> None:
    if material is None:
        return
    for tex in (material.normal_texture, material.base_color_texture,
                material.metallic_roughness_texture):
        if tex is not None:
            staged.pixels(tex.image)
    if material.normal_texture is not None:
        staged.check_normal(material.normal_texture, material)


def _rel(path: Path, base: Path) -> str:
    import os

    return Path(os.path.relpath(path, base)).as_posix()


def _relative_filenames(d: dict, base: Path) -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            _relative_filenames(v, base)
        elif k == "filename" and isinstance(v, Path):
            d[k] = _rel(v, base)
