"""OBJ + MTL models -> Mitsuba scenes with MikkTSpace tangents (the chapter's model loader).

LearnOpenGL loads its model with Assimp, asks it for tangents, and binds the diffuse,
specular and normal textures of each mesh's material. Here the same step builds Mitsuba
shapes::

    read_model(obj)      OBJ (objio) + MTL (mtlio) -> Model: one ModelPart per material
    load_obj(obj)        Model -> mi.load_dict scene dict (in-memory mi.Mesh shapes)
    write_scene_xml(...) Model -> scene XML + one PLY (with tangents) per part beside it

What a part becomes
-------------------
* **Mesh**: the triangles of one material (``usemtl``), or of one material inside one ``o``/``g``
  group with ``split_objects=True``. Vertices carry the file's normals (or, when the file has
  none, Mitsuba's angle-weighted normals of the *whole* model, so shading stays smooth across
  material boundaries) and, if the material has a normal map, the attributes
  ``vertex_tangent`` (dim 3) and ``vertex_tsign`` (dim 1).
* **Tangents**: MikkTSpace (:func:`mi_normalmap.tangents.corner_tangents`) computed once on the
  whole model, as Blender does per object, then split per part
  (:func:`mi_normalmap.meshes.split_vertices`); a vertex shared by two materials gets the same
  tangent in both.
* **BSDF**: our ``blinnphong`` (``Kd``/``map_Kd`` -> ``diffuse_reflectance``, ``Ks``/``map_Ks`` ->
  ``specular_reflectance``, ``Ns`` -> ``exponent``; absent statements keep the plugin's defaults
  0.5, 0.04 and 32; a texture replaces the constant, as in Assimp's and Blender's importers),
  inside our ``tangentnormalmap`` with ``convention="opengl"`` and ``strength`` = ``-bm`` when the
  material has ``map_Bump``/``bump``/``norm``. Faces before any ``usemtl`` get a default
  ``blinnphong``.
* **Textures**: ``bitmap`` with bilinear filtering; diffuse sRGB-decoded (``raw=false``),
  specular and normal maps raw (linear data); ``-clamp on`` -> ``wrap_mode="clamp"``, else
  ``"repeat"``; ``-s``/``-o`` -> the bitmap's ``to_uv`` (converted to Mitsuba's UVs, below).

UVs, the v flip and the tangent sign
------------------------------------
OBJ texture coordinates have v up (``v = 0`` is the image's bottom row); Mitsuba's ``bitmap``
reads ``v = 0`` as the top row, which is why Mitsuba's own ``obj`` plugin flips v on load
(``flip_tex_coords=true``). The meshes built here hold the same flipped UVs,
``v_mitsuba = 1 - v_file`` (float32), and **the tangents are computed in those UVs**: the UVs
that every texture lookup uses. The tangent directions equal those Blender computes on the
file's UVs (the flip only mirrors v); the sign ``vertex_tsign`` is their negation (an
unmirrored island authored v-up has ``tsign = -1``, a mirrored one ``+1``), which is exactly
what ``tangentnormalmap`` expects: ``tsign`` relative to the UVs as Mitsuba holds them. With
``convention="opengl"`` (Blender and OBJ assets; glTF) ``+G`` then tilts the normal towards the
image's top row, i.e. towards ``+v_file``, the bitangent Blender bakes against.

An MTL ``-s su sv -o ou ov`` maps the file's UVs as ``uv_tex = s * uv + o``; in Mitsuba's UVs that
is ``u_tex = su u + ou``, ``v_tex = sv v + (1 - sv - ov)``, the ``to_uv`` written here.

Importing this module does no work. :func:`load_obj` needs an active variant with our plugins
registered; :func:`read_model` and :func:`write_scene_xml` need neither (tangents use Dr.Jit's
LLVM backend when there is one, else numpy).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._util import check_integer, stage
from ..io import obj as objio
from ..io.mtl import MtlMaterial, MtlTexture, parse_mtl
from ..io.validate import check_image
from ..meshes import ANGLE_TOL_DEG, TriMesh, to_mitsuba, write_ply
from ..meshes.trimesh import _split_vertices
from .. import tangents as _tangents   # lazy package: its modules load on first use
from ..io.scene_xml import Matrix, Param
from ..io.scene_xml import write_scene_xml as write_xml
from ..render import View, mitsuba_values
from ..variant import require_variant

__all__ = [
    "DEFAULT_MATERIAL",
    "ConvertResult",
    "Model",
    "ModelPart",
    "View",
    "bsdf_dict",
    "default_view",
    "load_obj",
    "read_model",
    "scene_dict",
    "write_scene_xml",
]

#: Name of the part made of faces that come before any ``usemtl``.
DEFAULT_MATERIAL = "default"

#: Film and sampler defaults of the scenes written here: small enough for seconds on 2 cores.
_DEFAULT_FILM = dict(width=256, height=256, spp=16)


# ---------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ModelPart:
    """One shape of a model: the triangles of one material.

    Attributes:
        name: shape id (letters, digits and ``_``; unique within the model).
        material: the MTL material, or ``None`` for faces before any ``usemtl``.
        mesh: the part's triangles, object space, UVs as Mitsuba holds them
            (``v = 1 - v_file``), with normals.
        tangents: (V, 3) float32 unit MikkTSpace tangents (object space), or ``None`` when the
            material has no normal map.
        tsign: (V,) float32 signs in {-1, +1} relative to ``mesh.uvs``
            (``bitangent = tsign * cross(normal, tangent)`` along ``+dp/dv``), or ``None``.
        group: the ``o``/``g`` group (``split_objects=True``), else ``None``.
    """

    name: str
    material: MtlMaterial | None
    mesh: TriMesh
    tangents: np.ndarray | None
    tsign: np.ndarray | None
    group: str | None = None


@dataclass(frozen=True, eq=False)
class Model:
    """An OBJ model read by :func:`read_model`.

    Attributes:
        path: the OBJ file.
        parts: the shapes, in order of first use of their material in the file.
        bounds: (2, 3) float64 ``[min, max]`` corner of the axis-aligned bounding box.
    """

    path: Path
    parts: tuple[ModelPart, ...]
    bounds: np.ndarray

    @property
    def face_count(self) -> int:
        """Triangles over all parts."""
        return sum(p.mesh.face_count for p in self.parts)


def _identifier(name: str, taken: set[str]) -> str:
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name) or "part"
    if ident[0].isdigit():
        ident = "_" + ident
    base, k = ident, 2
    while ident in taken:
        ident, k = f"{base}_{k}", k + 1
    taken.add(ident)
    return ident


def _materials(path: Path, data: objio.ObjData) -> dict[str, MtlMaterial]:
    materials: dict[str, MtlMaterial] = {}
    for lib in data.mtllibs:
        lib_path = path.parent / lib
        if not lib_path.is_file():
            raise FileNotFoundError(f"{path}: mtllib {lib!r} not found (looked for "
                                    f"{lib_path.resolve()})")
        for name, material in parse_mtl(lib_path).items():
            if name in materials:
                raise ValueError(f"{material.where}: material {name!r} is already defined at "
                                 f"{materials[name].where}")
            materials[name] = material
    missing = [m for m in data.materials if m not in materials]
    if missing:
        known = ", ".join(sorted(materials)) or "none"
        raise ValueError(f"{path}: usemtl {missing[0]!r} is not defined in its mtllib files "
                         f"({', '.join(data.mtllibs) or 'none given'}; materials: {known})")
    return materials


def _submesh(positions, faces, uvs, normals) -> TriMesh:
    """The compact mesh of ``faces``: vertices no face uses are dropped, order kept.

    The kept vertices are renumbered by rank (``np.unique(faces, return_inverse=True)``,
    computed by marking instead of sorting: O(F + V)); when every vertex is used, the arrays
    are the model's own."""
    flat = faces.reshape(-1)
    mark = np.zeros(len(positions), bool)
    mark[flat] = True
    if mark.all():
        return TriMesh(positions, faces, uvs, normals)
    used = np.flatnonzero(mark)
    rank = np.cumsum(mark, dtype=np.int64) - 1
    return TriMesh(positions[used], rank[flat].reshape(-1, 3),
                   None if uvs is None else uvs[used], normals[used])


def read_model(path, *, split_objects: bool = False) -> Model:
    """Read an OBJ file and its MTL libraries into parts with tangent frames.

    Args:
        path: the ``.obj`` file; ``mtllib`` names are resolved against its folder.
        split_objects: one part per (``o``/``g`` group, material) instead of per material.

    Returns:
        :class:`Model` (see the module docstring for what each part holds).

    Warns:
        mi_normalmap.io.mtl.MtlWarning: an ignored MTL statement or option (names file:line).

    Raises:
        FileNotFoundError: the OBJ, an ``mtllib`` or a texture does not exist.
        ValueError: a malformed OBJ or MTL (the message names file:line), a ``usemtl`` that no
            ``mtllib`` defines, or a material with a normal map on faces without UVs.
    """
    return _read_model(path, split_objects)[0]


def _read_model(path, split_objects: bool) -> tuple[Model, np.ndarray | None]:
    """:func:`read_model`, and the corner tangents (F, 3, 4) the parts were made from (or
    ``None``): no part holds them (the split gives new arrays), so a caller that only writes
    the parts may build the PLY records in their memory (``write_ply(scratch=)``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, f"no such OBJ file: {path}", str(path))
    with stage("parse"):
        data = objio.parse_obj(path, flip_v=True)
        materials = _materials(path, data)
    positions, faces, uvs = data.positions, data.faces, data.uvs
    normals = data.normals
    if normals is None:
        with stage("tangents"):
            normals = np.asarray(_tangents.vertex_normals(positions, faces), dtype=np.float32)
    needs_tangents = any(materials[m].normal is not None for m in data.materials)
    corner = None
    if needs_tangents:
        if uvs is None:
            name = next(m for m in data.materials if materials[m].normal is not None)
            raise ValueError(f"{path}: material {name!r} has a normal map "
                             f"({materials[name].normal.where}) but the faces have no texture "
                             "coordinates (vt)")
        with stage("tangents"):
            corner = _tangents.corner_tangents(positions, uvs, faces, normals, method="mikktspace")

    # Part of each face: (group, material) pairs numbered in order of first appearance.
    face_material = data.face_material                                 # (F,), -1 = none
    if split_objects:
        # Groups in sorted order of their names, as np.unique numbers them.
        face_group, groups = data.groups_per_face()
        names, rank = np.unique(np.asarray(groups), return_inverse=True)
        group = rank.reshape(-1)[face_group]                            # (F,)
    else:
        names, group = None, None
    if group is None and face_material.min() == face_material.max():
        # one part (no key, no sort: the common case of one material)
        first, part_of_face = np.zeros(1, np.int64), None
    else:
        key = face_material.astype(np.int64) + 1
        if group is not None:
            key += group * (len(data.materials) + 1)
        _, first, part_of_face = np.unique(key, return_index=True, return_inverse=True)
        part_of_face = part_of_face.reshape(-1)

    taken: set[str] = set()
    parts = []
    for label in np.argsort(first, kind="stable"):
        mask = slice(None) if part_of_face is None else part_of_face == label
        f0 = int(first[label])
        m0 = int(face_material[f0])
        mat = materials[data.materials[m0]] if m0 >= 0 else None
        grp = None if names is None else str(names[group[f0]])
        mat_name = mat.name if mat is not None else DEFAULT_MATERIAL
        name = _identifier(mat_name if grp is None else f"{grp}_{mat_name}", taken)
        with stage("split"):
            mesh = _submesh(positions, faces[mask], uvs, normals)
            tangents = tsign = None
            if mat is not None and mat.normal is not None:
                # no copies where nothing splits: the part's mesh is new or the model's own
                mesh, tangents, tsign = _split_vertices(mesh, corner[mask], ANGLE_TOL_DEG, False,
                                                        copy=False)
        parts.append(ModelPart(name, mat, mesh, tangents, tsign, grp))
    bounds = np.stack([positions.min(axis=0), positions.max(axis=0)]).astype(np.float64)
    return Model(path, tuple(parts), bounds), corner


# ---------------------------------------------------------------------------------------
# Materials -> BSDF dictionaries
# ---------------------------------------------------------------------------------------
def _to_uv(texture: MtlTexture) -> np.ndarray | None:
    """3x3 ``to_uv`` in Mitsuba's UVs for the texture's ``-s``/``-o`` (None if identity)."""
    if not texture.has_uv_transform:
        return None
    (su, sv), (ou, ov) = texture.scale, texture.offset
    return np.array([[su, 0.0, ou], [0.0, sv, 1.0 - sv - ov], [0.0, 0.0, 1.0]])


def _bitmap(texture: MtlTexture, raw: bool, path) -> dict:
    out = {"type": "bitmap", "filename": path(texture.path), "raw": raw,
           "filter_type": "bilinear", "wrap_mode": "clamp" if texture.clamp else "repeat"}
    m = _to_uv(texture)
    if m is not None:
        out["to_uv"] = Matrix(m)
    return out


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(c) for c in value]}


def plain_bsdf(material: MtlMaterial | None, path=str) -> dict:
    """The BSDF of a material as a plain scene entry (:mod:`mi_normalmap.io.scene_xml`; see the
    module docstring for the mapping). ``path`` turns a texture's path into the ``filename``
    written (e.g. relative to an XML file)."""
    bsdf: dict = {"type": "blinnphong"}
    if material is None:
        return bsdf
    if material.map_kd is not None:
        bsdf["diffuse_reflectance"] = _bitmap(material.map_kd, False, path)
    elif material.kd is not None:
        bsdf["diffuse_reflectance"] = _rgb(material.kd)
    if material.map_ks is not None:
        bsdf["specular_reflectance"] = _bitmap(material.map_ks, True, path)
    elif material.ks is not None:
        bsdf["specular_reflectance"] = _rgb(material.ks)
    if material.ns is not None:
        bsdf["exponent"] = float(material.ns)
    if material.normal is None:
        return bsdf
    return {"type": "tangentnormalmap",
            "normalmap": _bitmap(material.normal, True, path),
            "convention": "opengl",
            "strength": float(material.normal.bump_multiplier),
            "tangents": "auto",
            "bsdf": bsdf}


def bsdf_dict(material: MtlMaterial | None) -> dict:
    """:func:`plain_bsdf` as ``mi.load_dict`` takes it (a texture's ``-s``/``-o`` becomes an
    ``mi.ScalarTransform3f``, which needs an active variant)."""
    return mitsuba_values(plain_bsdf(material))


# ---------------------------------------------------------------------------------------
# Camera and light
# ---------------------------------------------------------------------------------------
def default_view(bounds, *, fov: float = 35.0) -> View:
    """Frame ``bounds`` from the front (+z), 24 degrees above, lit from the upper left.

    The camera sits on the plane ``x = centre x``: a model symmetric about that plane renders
    as a symmetric picture when the light is moved onto the plane too. The bounding sphere
    fills the film's smaller side; the light is 1.2 camera distances away and its intensity
    gives an irradiance of about 2.5 W/m^2 at the model's centre.

    Args:
        bounds: (2, 3) ``[min, max]`` corners.
        fov: degrees, in (0, 180).

    Raises:
        ValueError: ``bounds`` is not (2, 3) finite with ``min <= max``, or ``fov`` is out of
            range.
    """
    try:
        b = np.asarray(bounds, dtype=np.float64)
    except (TypeError, ValueError):
        b = None
    if b is None or b.shape != (2, 3) or not np.isfinite(b).all() or (b[0] > b[1]).any():
        raise ValueError("default_view: bounds must be a finite (2, 3) [min, max] array with "
                         f"min <= max; got {bounds!r}")
    if not 0.0 < fov < 180.0:
        raise ValueError(f"default_view: fov must be in (0, 180) degrees; got {fov!r}")
    centre = b.mean(axis=0)
    radius = max(float(np.linalg.norm(b[1] - b[0])) / 2.0, 1e-6)
    distance = 1.05 * radius / math.sin(math.radians(fov) / 2.0)
    view_dir = np.array([0.0, math.sin(math.radians(24.0)), math.cos(math.radians(24.0))])
    light_dir = np.array([-0.55, 0.75, 0.85])
    light_dir /= np.linalg.norm(light_dir)
    light_distance = 1.2 * distance
    return View(origin=tuple(centre + distance * view_dir), target=tuple(centre),
                up=(0.0, 1.0, 0.0), fov=float(fov),
                light_position=tuple(centre + light_distance * light_dir),
                light_intensity=2.5 * light_distance ** 2)


def _check_film(width, height, spp, seed) -> None:
    for name, value, low in (("width", width, 1), ("height", height, 1), ("spp", spp, 1),
                             ("seed", seed, 0)):
        check_integer("mi_normalmap.assets.obj", name, value, low=low)


# ---------------------------------------------------------------------------------------
# Model -> scene dict
# ---------------------------------------------------------------------------------------
def scene_dict(model: Model, *, view: View | None = None, framing: bool = True,
               width: int = _DEFAULT_FILM["width"], height: int = _DEFAULT_FILM["height"],
               spp: int = _DEFAULT_FILM["spp"], seed: int = 0) -> dict:
    """The ``mi.load_dict`` dictionary of a :class:`Model` (active variant, plugins registered).

    Each part is an ``mi.Mesh`` (:func:`mi_normalmap.meshes.to_mitsuba`, identity
    ``to_world``) with its BSDF (:func:`bsdf_dict`) set, under the key ``part.name``.

    Args:
        model: from :func:`read_model`.
        view: camera and light; default :func:`default_view` of the model's bounds.
        framing: ``False`` leaves out integrator, camera and light (a dict of shapes to merge
            into another scene).
        width, height, spp, seed: film size and ``independent`` sampler settings.

    Raises:
        RuntimeError: no variant is active.
        ValueError: a film/sampler setting is not a positive integer (seed: ``>= 0``).
    """
    mi = require_variant("scene_dict", then=" and mi_normalmap.register()")
    _check_film(width, height, spp, seed)
    out: dict = {"type": "scene"}
    if framing:
        out.update((view or default_view(model.bounds)).scene_entries(width, height, spp, seed))
    for part in model.parts:
        mesh = to_mitsuba(part.mesh, part.tangents, part.tsign, name=part.name)
        mesh.set_bsdf(mi.load_dict(bsdf_dict(part.material)))
        out[part.name] = mesh
    return out


def load_obj(path, *, split_objects: bool = False, view: View | None = None,
             framing: bool = True, width: int = _DEFAULT_FILM["width"],
             height: int = _DEFAULT_FILM["height"], spp: int = _DEFAULT_FILM["spp"],
             seed: int = 0) -> dict:
    """Load an OBJ + MTL model as a Mitsuba scene dict: :func:`read_model` + :func:`scene_dict`.

    Needs an active variant with our plugins registered (``mi_normalmap.register()``); the
    result goes to ``mi.load_dict``. See the module docstring for meshes, tangents, BSDFs,
    textures and the v flip.

    Raises:
        FileNotFoundError, ValueError: see :func:`read_model` and :func:`scene_dict`; also a
            texture that does not decode completely, or a normal map without 3 or 4 channels
            (checked here, not at the first render).
    """
    model = read_model(path, split_objects=split_objects)
    _check_textures(model)
    return scene_dict(model, view=view, framing=framing, width=width, height=height, spp=spp,
                      seed=seed)


# ---------------------------------------------------------------------------------------
# Model -> XML + PLY
# ---------------------------------------------------------------------------------------
def _plain_scene(model: Model, view: View, ply_paths: list[Path], xml_dir: Path,
                 width: int, height: int, spp: int) -> dict:
    """The converted scene as a plain scene (one ``ply`` shape per part), paths relative to
    ``xml_dir``, film size and spp as parameters with the given defaults."""
    def rel(p) -> str:
        return Path(os.path.relpath(p, xml_dir)).as_posix()

    scene = {"type": "scene", **view.plain_entries(Param("width", width),
                                                   Param("height", height), Param("spp", spp))}
    for part, ply in zip(model.parts, ply_paths):
        scene[part.name] = {"type": "ply", "filename": rel(ply),
                            "bsdf": plain_bsdf(part.material, rel)}
    return scene


@dataclass(frozen=True)
class ConvertResult:
    """What :func:`write_scene_xml` wrote.

    Attributes:
        xml_path: the scene.
        ply_paths: one mesh per part, in the XML's shape order.
        part_names: the shape ids.
        face_count: triangles over all parts.
        vertex_count: vertices over all parts (after splitting for tangents).
    """

    xml_path: Path
    ply_paths: tuple[Path, ...]
    part_names: tuple[str, ...]
    face_count: int
    vertex_count: int

    def summary(self) -> str:
        """One line for the command line."""
        return (f"{self.xml_path}: {len(self.part_names)} shape(s) "
                f"({', '.join(self.part_names)}), {self.face_count} triangles, "
                f"{self.vertex_count} vertices; meshes: "
                f"{', '.join(p.name for p in self.ply_paths)}")


def _check_textures(model: Model) -> None:
    """Decode every texture the model's materials use, so that a corrupt or truncated image
    (or a normal map without 3 or 4 channels) is refused here, naming the file and the MTL
    statement, and not when the converted scene is rendered."""
    seen = set()
    for part in model.parts:
        material = part.material
        if material is None:
            continue
        for texture, channels in ((material.map_kd, None), (material.map_ks, None),
                                  (material.normal, (3, 4))):
            if texture is None or (texture.path, channels) in seen:
                continue
            seen.add((texture.path, channels))
            try:
                check_image(texture.path, channels)
            except ValueError as exc:
                raise ValueError(f"{texture.where}: {exc}") from None


def write_scene_xml(obj_path, xml_path, *, split_objects: bool = False,
                    view: View | None = None, width: int = _DEFAULT_FILM["width"],
                    height: int = _DEFAULT_FILM["height"], spp: int = _DEFAULT_FILM["spp"],
                    mesh_dir=None) -> ConvertResult:
    """Convert an OBJ + MTL model into a Mitsuba scene XML (``mi-normalmap convert``).

    Writes ``xml_path`` and, for each part, ``<mesh_dir>/<xml stem>_<part>.ply`` (binary PLY
    with normals, UVs as Mitsuba holds them, and ``tangent_x/_y/_z`` + ``tsign_x`` where the
    material has a normal map; Mitsuba's ``ply`` plugin loads those as ``vertex_tangent`` and
    ``vertex_tsign``). ``mesh_dir`` defaults to the XML's folder (``scenes/model.xml`` keeps
    its meshes in ``scenes/models/``:
    ``mi-normalmap convert scenes/models/barrel.obj -o scenes/model.xml
    --mesh-dir scenes/models``). The XML references meshes and
    textures by paths relative to itself, has the camera and light of :func:`default_view` (or
    ``view``), and the parameters ``$spp``, ``$width``, ``$height`` with the given defaults.
    It renders like :func:`load_obj` of the same model (same seed: the same image). Needs no
    Mitsuba variant. Every file is written atomically.

    Raises:
        FileNotFoundError: the OBJ, an MTL or a texture is missing, or the folder of
            ``xml_path`` (or ``mesh_dir``) does not exist.
        ValueError: ``xml_path`` does not end in ``.xml``, a film setting is invalid, the
            model is malformed (see :func:`read_model`), or one of its textures does not
            decode completely (a normal map must have 3 or 4 channels).
    """
    xml_path = Path(xml_path)
    if xml_path.suffix.lower() != ".xml":
        raise ValueError(f"write_scene_xml: xml_path={str(xml_path)!r} must end in .xml")
    _check_film(width, height, spp, 0)
    xml_dir = xml_path.parent.resolve()
    mesh_dir = xml_dir if mesh_dir is None else Path(mesh_dir).resolve()
    for folder, what in ((xml_dir, "xml_path"), (mesh_dir, "mesh_dir")):
        if not folder.is_dir():
            raise FileNotFoundError(2, f"write_scene_xml: the folder of {what} does not "
                                       f"exist: {folder}", str(folder))
    model, corner = _read_model(obj_path, split_objects)
    _check_textures(model)
    plys = []
    for part in model.parts:
        ply = mesh_dir / f"{xml_path.stem}_{part.name}.ply"
        with stage("write"):        # the records in the corner tangents' memory, done with
            write_ply(ply, part.mesh, part.tangents, part.tsign, scratch=corner)
        plys.append(ply)
    del corner
    scene = _plain_scene(model, view or default_view(model.bounds), plys, xml_dir,
                         int(width), int(height), int(spp))
    write_xml(xml_path, scene, comment=(
        f"{Path(obj_path).name} converted by mi_normalmap.assets.obj.write_scene_xml\n"
        "(`mi-normalmap convert`): meshes with MikkTSpace tangents in the PLY files,\n"
        "our blinnphong inside tangentnormalmap (OpenGL-convention normal maps).\n"
        "Register our plugins before loading (mi_normalmap.register())."))
    return ConvertResult(xml_path=xml_path, ply_paths=tuple(plys),
                         part_names=tuple(p.name for p in model.parts),
                         face_count=model.face_count,
                         vertex_count=sum(p.mesh.vertex_count for p in model.parts))
