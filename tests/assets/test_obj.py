"""Tests of mi_normalmap.io.mtl, mi_normalmap.assets.obj and mi_normalmap.scenes.barrel: MTL parsing,
OBJ + MTL -> Mitsuba scenes with tangents, the XML conversion and the shipped sample model."""
from __future__ import annotations

import dataclasses
import filecmp
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mi_normalmap import textures as maps

from mi_normalmap import cli
from mi_normalmap.assets import obj as models

from mi_normalmap.io import mtl as mtlio

from mi_normalmap.scenes import barrel as sample_model
from mi_normalmap.meshes import read_ply
from mi_normalmap.io.mtl import MtlWarning, parse_mtl

from tests.support import TOL

from tests.support import REPO
SCENES = REPO / "scenes"


# ---------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------
def write_textures(folder: Path, size: int = 16, seed: int = 0) -> dict[str, Path]:
    """Small asymmetric test textures: diffuse (sRGB), specular (linear), normal (OpenGL)."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    diffuse = np.stack([0.2 + 0.7 * u, 0.3 + 0.5 * v * v, 0.1 + 0.3 * ((u + v) % 0.5)], -1)
    height = np.cumsum(np.cumsum(rng.standard_normal((size, size)), 0), 1)
    height = (height - height.min()) / np.ptp(height)
    normal = maps.height_to_normal(height, strength=6.0, wrap="clamp") * 0.5 + 0.5
    specular = np.repeat((0.1 + 0.4 * u)[..., None], 3, -1)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, img, srgb in (("diffuse", diffuse, True), ("normal", normal, False),
                            ("specular", specular, False)):
        paths[name] = maps.write_texture_png(folder / f"{name}.png", img, srgb=srgb)
    return paths


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def quiet_parse(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", MtlWarning)
        return parse_mtl(path)


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory) -> Path:
    """The sample barrel written by ``mi-normalmap sample-model``."""
    out = tmp_path_factory.mktemp("sample") / "models"
    assert cli.main(["sample-model", str(out)]) == 0
    return out


def mirrored(image: np.ndarray) -> np.ndarray:
    return image[:, ::-1]


def noise_free(scene: dict) -> dict:
    """``scene`` with one jitter-free stratified sample per pixel: every ray goes through a
    pixel centre. With a point light and the ``direct`` integrator nothing else is random
    (a BSDF-sampled ray never hits the point), so the image is deterministic and noise-free."""
    scene["camera"]["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    return scene


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))


# ---------------------------------------------------------------------------------------
# MTL
# ---------------------------------------------------------------------------------------
def test_parse_mtl_reads_every_supported_statement(tmp_path):
    """Every supported statement lands in its field: colours (grey shorthand included), the
    exponent, three textures, the options -bm, -s, -o, -clamp; materials in file order."""
    tex = write_textures(tmp_path / "tex")
    mtl = write(tmp_path / "a.mtl", f"""# comment line
newmtl first  # trailing comment
Kd 0.25 0.5 0.75
Ks 0.125
Ns 64
map_Kd -s 2 3 -o 0.5 0.25 tex/diffuse.png
map_Ks -clamp on tex/specular.png
map_Bump -bm 0.7 {tex['normal']}

newmtl second one
Kd 0 0 0
""")
    mats = quiet_parse(mtl)
    assert list(mats) == ["first", "second one"]
    m = mats["first"]
    assert m.kd == (0.25, 0.5, 0.75) and m.ks == (0.125,) * 3 and m.ns == 64.0
    assert m.map_kd.path == tex["diffuse"].resolve()
    assert (m.map_kd.scale, m.map_kd.offset, m.map_kd.clamp) == ((2.0, 3.0), (0.5, 0.25), False)
    assert m.map_ks.clamp and not m.map_ks.has_uv_transform
    assert m.normal.path == tex["normal"].resolve() and m.normal.bump_multiplier == 0.7
    assert m.where == f"{mtl}:2" and m.normal.where == f"{mtl}:8"
    assert mats["second one"].map_kd is None and mats["second one"].kd == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("keyword", ["map_Bump", "bump", "norm", "MAP_BUMP", "map_bump"])
def test_normal_map_keywords_are_equivalent(tmp_path, keyword):
    """map_Bump, bump and norm (any case) all give the material its normal map with -bm."""
    write_textures(tmp_path)
    mats = quiet_parse(write(tmp_path / "a.mtl", f"newmtl m\n{keyword} -bm 1.5 normal.png\n"))
    assert mats["m"].normal.bump_multiplier == 1.5
    assert mats["m"].normal.path.name == "normal.png"


def test_texture_paths_resolve_against_the_mtl_folder(tmp_path):
    """Relative names are resolved against the MTL's folder (not the working directory),
    names with spaces work, and a Windows separator is accepted."""
    tex = write_textures(tmp_path / "lib" / "my textures")
    mtl = write(tmp_path / "lib" / "a.mtl",
                "newmtl m\nmap_Kd my textures/diffuse.png\nmap_Ks my textures\\specular.png\n")
    mats = quiet_parse(mtl)
    assert mats["m"].map_kd.path == tex["diffuse"].resolve()
    assert mats["m"].map_ks.path == tex["specular"].resolve()


@pytest.mark.parametrize("body, line, message", [
    ("newmtl m\nKd 0.1 0.2\n", 2, "'Kd' takes 1 \\(grey\\) or 3"),
    ("newmtl m\nKd 0.1 0.2 1.5\n", 2, "must lie in \\[0, 1\\]; got 1.5"),
    ("newmtl m\nKs a b c\n", 2, "'Ks' takes numbers"),
    ("newmtl m\nNs -3\n", 2, "'Ns' must be >= 0"),
    ("newmtl m\nKd spectral x.rfl\n", 2, "'Kd spectral' is not supported"),
    ("Kd 1 1 1\n", 1, "before the first 'newmtl'"),
    ("newmtl m\n\nnewmtl m\n", 3, "already defined at .*a.mtl:1"),
    ("newmtl m\nNs 1\nNs 2\n", 3, "already has 'Ns' \\(set at .*a.mtl:2\\)"),
    ("newmtl m\nbump normal.png\nnorm normal.png\n", 3, "already has a normal map"),
    ("newmtl m\nmap_Kd -foo 1 diffuse.png\n", 2, "unknown texture option '-foo'"),
    ("newmtl m\nmap_Bump -bm normal.png\n", 2, "-bm in 'map_Bump' takes 1 argument"),
    ("newmtl m\nmap_Kd -s 0 1 diffuse.png\n", 2, "scale of 0"),
    ("newmtl m\nmap_Kd -clamp maybe diffuse.png\n", 2, "-clamp takes 'on' or 'off'"),
    ("newmtl m\nmap_Kd -bm 2\n", 2, "needs a texture file name"),
    ("newmtl\n", 1, "'newmtl' needs a material name"),
])
def test_malformed_mtl_raises_naming_file_and_line(tmp_path, body, line, message):
    """A malformed statement raises ValueError whose message starts with file:line and says
    what is wrong."""
    write_textures(tmp_path)
    mtl = write(tmp_path / "a.mtl", body)
    with pytest.raises(ValueError, match=f"^{re.escape(str(mtl))}:{line}: .*{message}"):
        parse_mtl(mtl)


def test_grey_image_is_refused_as_a_normal_map(tmp_path):
    """A one-channel image given as map_Bump is a height map: refused (naming file:line and
    the image); the same image as map_Ks is fine."""
    maps.write_texture_png(tmp_path / "h.png", np.linspace(0, 1, 64).reshape(8, 8), srgb=False)
    mtl = write(tmp_path / "a.mtl", "newmtl m\nmap_Ks h.png\nmap_Bump -bm 2 h.png\n")
    with pytest.raises(ValueError, match=f"^{re.escape(str(mtl))}:3: 'map_Bump' texture "
                                         "'h.png' has 1 channel.*height \\(bump\\) map"):
        parse_mtl(mtl)
    assert quiet_parse(write(tmp_path / "b.mtl", "newmtl m\nmap_Ks h.png\n"))["m"].map_ks


@pytest.mark.parametrize("keyword", ["map_Kd", "map_Ks", "norm"])
def test_missing_texture_raises_naming_it(tmp_path, keyword):
    """A texture that does not exist raises FileNotFoundError naming file:line and the
    texture as written."""
    mtl = write(tmp_path / "a.mtl", f"newmtl m\n\n{keyword} -bm 1 gone.png\n")
    with pytest.raises(FileNotFoundError, match=f"^{re.escape(str(mtl))}:3: {keyword} texture "
                                                "'gone.png' not found"):
        parse_mtl(mtl)


def test_unsupported_statements_and_options_warn_with_every_file_line(tmp_path):
    """Statements and options that are ignored give one MtlWarning per kind listing each
    file:line; the supported statements around them are still read."""
    write_textures(tmp_path)
    mtl = write(tmp_path / "a.mtl", "newmtl a\nKa 1 1 1\nillum 2\nKd 0.5 0.5 0.5\n"
                                    "newmtl b\nKa 0 0 0\nmap_Kd -t 0.1 0.1 diffuse.png\n")
    with pytest.warns(MtlWarning) as record:
        mats = parse_mtl(mtl)
    messages = sorted(str(w.message) for w in record)
    assert messages == sorted([
        f"{mtl}:2, {mtl}:6: statement 'Ka' ignored (not supported by mi-normalmap)",
        f"{mtl}:3: statement 'illum' ignored (not supported by mi-normalmap)",
        f"{mtl}:7: texture option -t of 'map_Kd' ignored (not supported by "
        "mi-normalmap)"])
    assert mats["a"].kd == (0.5,) * 3 and mats["b"].map_kd.path.name == "diffuse.png"


# ---------------------------------------------------------------------------------------
# OBJ + MTL -> parts
# ---------------------------------------------------------------------------------------
#: Three quads in a row (x = 0..3, y = 0..1, facing +z) plus one before any usemtl: the
#: first and third use "bumpy" (normal map), the second "plain"; groups g left / g right.
_STRIP_OBJ = """\
mtllib strip.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0
v 2 1 0
v 3 0 0
v 3 1 0
v 0 -1 0
v 1 -1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 2 0
vt 2 1
vt 3 0
vt 3 1
vt 0 -1
vt 1 -1
f 9/9 10/10 2/2 1/1
g left
usemtl bumpy
f 1/1 2/2 3/3 4/4
usemtl plain
f 2/2 5/5 6/6 3/3
g right
usemtl bumpy
f 5/5 7/7 8/8 6/6
"""


@pytest.fixture
def strip(tmp_path) -> Path:
    write_textures(tmp_path)
    write(tmp_path / "strip.mtl", "newmtl bumpy\nKd 0.5 0.5 0.5\nnorm -bm 2 normal.png\n"
                                  "newmtl plain\nmap_Kd diffuse.png\nNs 10\n")
    return write(tmp_path / "strip.obj", _STRIP_OBJ)


def _face_centres(part) -> set[tuple]:
    p = part.mesh.positions[part.mesh.faces].mean(axis=1)
    return {tuple(np.round(c, 4)) for c in p}


def test_one_part_per_material_in_order_of_first_use(strip):
    """Faces are split by usemtl into one part per material (faces before any usemtl form
    the default part), in order of first use; the parts together hold every triangle once."""
    model = models.read_model(strip)
    assert [p.name for p in model.parts] == ["default", "bumpy", "plain"]
    assert [p.mesh.face_count for p in model.parts] == [2, 4, 2]
    assert model.face_count == 8
    centres = [_face_centres(p) for p in model.parts]
    assert sum(len(c) for c in centres) == 8 and len(set().union(*centres)) == 8
    assert all(x < 1 or x > 2 for x, _, _ in centres[1])          # quads 1 and 3
    assert [p.material and p.material.name for p in model.parts] == [None, "bumpy", "plain"]
    # only the normal-mapped part carries tangents
    assert [p.tangents is not None for p in model.parts] == [False, True, False]


def test_split_objects_splits_by_group_and_material(strip):
    """split_objects=True gives one part per (o/g group, material) pair."""
    model = models.read_model(strip, split_objects=True)
    assert [(p.group, p.material and p.material.name) for p in model.parts] == [
        ("default", None), ("left", "bumpy"), ("left", "plain"), ("right", "bumpy")]
    assert [p.name for p in model.parts] == ["default_default", "left_bumpy", "left_plain",
                                             "right_bumpy"]


def test_tangents_are_computed_on_the_whole_model(tmp_path):
    """Tangents come from the whole model: where a vertex is shared by two materials, both
    parts give it the same tangent (splitting by material first would not)."""
    write_textures(tmp_path)
    write(tmp_path / "m.mtl", "newmtl a\nnorm normal.png\nnewmtl b\nnorm normal.png\n")
    # a bent strip, UVs sheared on the second quad: the shared edge x = 1 has vertices whose
    # faces lie in both materials
    obj = write(tmp_path / "m.obj", "mtllib m.mtl\n"
                "v 0 0 0\nv 1 0 0.3\nv 1 1 0.3\nv 0 1 0\nv 2 0 0\nv 2 1 0\n"
                "vt 0 0\nvt 0.5 0\nvt 0.5 1\nvt 0 1\nvt 1.2 0.5\nvt 1.2 1.5\n"
                "usemtl a\nf 1/1 2/2 3/3 4/4\nusemtl b\nf 2/2 5/5 6/6 3/3\n")
    a, b = models.read_model(obj).parts
    for corner in ([1, 0, 0.3], [1, 1, 0.3]):
        ta = a.tangents[np.all(np.isclose(a.mesh.positions, corner), axis=1)]
        tb = b.tangents[np.all(np.isclose(b.mesh.positions, corner), axis=1)]
        assert len(ta) == len(tb) == 1
        np.testing.assert_allclose(ta, tb, atol=TOL.f32)
    # ... while tangents of part a computed on its own differ there
    from mi_normalmap.tangents import corner_tangents

    alone = corner_tangents(a.mesh.positions, a.mesh.uvs, a.mesh.faces, a.mesh.normals)
    shared = np.isclose(a.mesh.positions[a.mesh.faces][..., 0], 1.0)          # (F, 3)
    ours = a.tangents[a.mesh.faces][shared]
    assert np.degrees(np.arccos(np.clip(np.sum(alone[..., :3][shared] * ours, -1), -1, 1))
                      ).min() > 1.0


def test_tangent_sign_is_relative_to_mitsubas_flipped_uvs(sample_dir):
    """Tangents are computed in Mitsuba's UVs (v = 1 - v_file): on the barrel, authored v-up,
    the unmirrored half (x > 0) has tsign -1, the mirrored half (x < 0) +1; tangents are unit,
    orthogonal to the normals and run along +u (towards +x at the front of the right half)."""
    model = models.read_model(sample_dir / "barrel.obj")
    for part in model.parts:
        m = part.mesh
        x = m.positions[:, 0]
        assert set(part.tsign[x > 1e-6]) == {-1.0} and set(part.tsign[x < -1e-6]) == {1.0}
        np.testing.assert_allclose(np.linalg.norm(part.tangents, axis=1), 1, atol=TOL.frame_ortho)
        n = m.normals / np.linalg.norm(m.normals, axis=1, keepdims=True)
        np.testing.assert_allclose(np.einsum("ij,ij->i", part.tangents, n), 0,
                                   atol=TOL.frame_ortho)
    wood = model.parts[0]
    front = (wood.mesh.positions[:, 2] > 0.3) & (wood.mesh.positions[:, 0] > 0.05)
    assert np.all(wood.tangents[front, 0] > 0.5)
    # the flipped v: the barrel's top row (y = 1.2) has v_file = 1, so v = 0 in Mitsuba's UVs
    top = wood.mesh.positions[:, 1] > 1.19
    np.testing.assert_array_equal(wood.mesh.uvs[top, 1], 0.0)


@pytest.mark.parametrize("obj, mtl, error, message", [
    ("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", None, FileNotFoundError,
     "mtllib 'gone.mtl' not found"),
    ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl nope\nf 1 2 3\n", "newmtl a\n",
     ValueError, "usemtl 'nope' is not defined .*materials: a"),
    ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n",
     "newmtl a\nnorm normal.png\n", ValueError, "material .a. has a normal map .* no texture "
     "coordinates"),
])
def test_model_errors_name_the_problem(tmp_path, obj, mtl, error, message):
    """A missing mtllib, an undefined material and a normal map on faces without UVs raise
    with a message naming the file and the problem."""
    write_textures(tmp_path)
    if mtl is not None:
        write(tmp_path / "m.mtl", mtl)
    path = write(tmp_path / "m.obj", obj)
    with pytest.raises(error, match=f"^{re.escape(str(path))}: {message}"):
        models.read_model(path)


# ---------------------------------------------------------------------------------------
# BSDF dictionaries
# ---------------------------------------------------------------------------------------
def test_bsdf_dict_maps_every_mtl_field(strip):
    """Kd/map_Kd, Ks, Ns, the normal map and -bm land where the module docstring says: the
    colour texture is sRGB-decoded, the normal map raw, inside tangentnormalmap (opengl)."""
    default, bumpy, plain = (p.material for p in models.read_model(strip).parts)
    assert models.bsdf_dict(default) == {"type": "blinnphong"}
    b = models.bsdf_dict(bumpy)
    assert {k: b[k] for k in ("type", "convention", "strength", "tangents")} == {
        "type": "tangentnormalmap", "convention": "opengl", "strength": 2.0, "tangents": "auto"}
    assert b["normalmap"]["raw"] is True and b["normalmap"]["filename"].endswith("normal.png")
    assert b["bsdf"] == {"type": "blinnphong",
                         "diffuse_reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}
    p = models.bsdf_dict(plain)
    assert p["type"] == "blinnphong" and p["exponent"] == 10.0
    assert p["diffuse_reflectance"]["raw"] is False
    assert p["diffuse_reflectance"]["wrap_mode"] == "repeat"


@pytest.mark.parametrize("scale, offset", [((2.0, 3.0), (0.5, 0.25)), ((1.0, -1.0), (0.0, 1.0)),
                                           ((0.5, 1.0), (0.0, 0.0))])
def test_uv_transform_is_the_file_convention_seen_in_mitsubas_uvs(scale, offset):
    """The to_uv written for -s/-o maps a Mitsuba UV to the texture coordinate that the MTL
    defines in the file's UVs: flip v, apply s * uv + o, flip back."""
    tex = mtlio.MtlTexture(path=Path("x.png"), scale=scale, offset=offset)
    m = models._to_uv(tex)
    rng = np.random.default_rng(1)
    uv_mi = rng.uniform(-1, 2, (50, 2))
    got = (m @ np.c_[uv_mi, np.ones(50)].T).T[:, :2]
    uv_file = np.c_[uv_mi[:, 0], 1 - uv_mi[:, 1]]
    tex_file = np.asarray(scale) * uv_file + np.asarray(offset)
    np.testing.assert_allclose(got, np.c_[tex_file[:, 0], 1 - tex_file[:, 1]], atol=TOL.ref_f64)


@pytest.mark.parametrize("bounds, fov, message", [
    ([[0, 0, 0], [1, 1]], 35.0, "bounds must be a finite \\(2, 3\\)"),
    ([[1, 0, 0], [0, 1, 1]], 35.0, "min <= max"),
    ([[0, 0, 0], [1, 1, 1]], 180.0, "fov must be in \\(0, 180\\)"),
])
def test_default_view_rejects_bad_input(bounds, fov, message):
    """default_view refuses malformed bounds and fields of view, naming them."""
    with pytest.raises(ValueError, match=message):
        models.default_view(bounds, fov=fov)


def test_default_view_frames_the_bounding_sphere():
    """The camera looks at the box's centre from the plane x = centre, and the bounding sphere
    fits in the field of view."""
    bounds = np.array([[-1.0, 0.0, -2.0], [3.0, 2.0, 0.0]])
    view = models.default_view(bounds, fov=30.0)
    centre, radius = bounds.mean(axis=0), np.linalg.norm(bounds[1] - bounds[0]) / 2
    np.testing.assert_allclose(view.target, centre)
    assert view.origin[0] == centre[0]
    distance = np.linalg.norm(np.subtract(view.origin, centre))
    assert np.degrees(np.arcsin(radius / distance)) < 15.0


# ---------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------
def _tilted_quad(tmp_path: Path) -> Path:
    """A quad tilted in 3D with UVs rotated 30 degrees (authored v-up), every texture slot."""
    write_textures(tmp_path, size=24)
    write(tmp_path / "q.mtl", "newmtl m\nNs 20\nmap_Kd diffuse.png\nmap_Ks specular.png\n"
                              "norm -bm 1 normal.png\n")
    axis = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(0.6) * k + (1 - np.cos(0.6)) * k @ k     # 34 degrees about axis
    corners = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) @ r.T
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    uv = (np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) - 0.5) @ [[c, s], [-s, c]] * 0.8 + 0.5
    n = r[:, 2]
    lines = ["mtllib q.mtl"] + [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in corners]
    lines += [f"vt {a:.9g} {b:.9g}" for a, b in uv] + [f"vn {n[0]:.9g} {n[1]:.9g} {n[2]:.9g}"]
    lines += ["usemtl m", "f 1/1/1 2/2/1 3/3/1 4/4/1"]
    return write(tmp_path / "q.obj", "\n".join(lines) + "\n")


def test_load_obj_renders_like_mitsubas_obj_loader_with_the_builtin_normalmap(llvm, tmp_path):
    """End to end against Mitsuba's own path: a tilted quad authored v-up (h < 0 after
    Mitsuba's flip) with an OpenGL map renders, through load_obj (our UV flip, MikkTSpace
    tangents, sRGB/raw textures, Ns), like Mitsuba's ``obj`` plugin with the built-in
    ``normalmap`` and the same files (identity (a) of the plugin), at equal seed."""
    import mitsuba as mi

    obj = _tilted_quad(tmp_path)
    ours = models.load_obj(obj, width=40, height=40, spp=4)
    mat = models.read_model(obj).parts[0].material
    b = models.bsdf_dict(mat)
    theirs = {k: ours[k] for k in ("type", "integrator", "camera", "light")}
    theirs["quad"] = {"type": "obj", "filename": str(obj),
                      "bsdf": {"type": "normalmap", "normalmap": b["normalmap"],
                               "bsdf": b["bsdf"]}}
    a = np.asarray(mi.render(mi.load_dict(ours), seed=3))
    c = np.asarray(mi.render(mi.load_dict(theirs), seed=3))
    assert np.isfinite(a).all() and a.max() > 0.05
    assert np.abs(a - c).max() <= TOL.models_vs_builtin


def _barrel_view(model, on_plane: bool):
    view = models.default_view(model.bounds)
    if on_plane:
        view = dataclasses.replace(view, light_position=(0.0,) + view.light_position[1:])
    return view


def _builtin(scene: dict, model) -> dict:
    """``scene`` with each tangentnormalmap replaced by Mitsuba's built-in normalmap."""
    import mitsuba as mi

    for part in model.parts:
        b = models.bsdf_dict(part.material)
        scene[part.name].set_bsdf(mi.load_dict(
            {"type": "normalmap", "normalmap": b["normalmap"], "bsdf": b["bsdf"]}))
    return scene


def test_mirrored_half_of_the_barrel_shades_like_its_unmirrored_half(llvm, sample_dir):
    """The barrel is mirror-symmetric with a mirrored UV island: seen and lit from its
    symmetry plane (noise-free pixel-centre renders), its picture through load_obj (MikkTSpace
    tangents + tangentnormalmap) equals its own mirror image to float32 rounding; with
    Mitsuba's built-in normalmap (no UV handedness) the mirrored half is visibly wrong."""
    import mitsuba as mi

    model = models.read_model(sample_dir / "barrel.obj")
    kw = dict(view=_barrel_view(model, on_plane=True), width=64, height=64)
    a = np.asarray(mi.render(mi.load_dict(noise_free(models.scene_dict(model, **kw)))))
    assert a.max() > 0.5
    assert np.abs(a - mirrored(a)).max() <= TOL.mirror_symmetry * a.max()
    b = np.asarray(mi.render(mi.load_dict(noise_free(_builtin(models.scene_dict(model, **kw),
                                                              model)))))
    assert rms(b - mirrored(b)) >= TOL.mirror_builtin_visible * rms(b)


def test_load_obj_shapes_carry_and_use_tangent_attributes(llvm, sample_dir):
    """load_obj's meshes carry vertex_tangent/vertex_tsign (the model's arrays), and the
    render depends on them: turning every tangent 90 degrees about its normal changes the
    (noise-free) image visibly; restoring them restores it exactly."""
    import mitsuba as mi

    model = models.read_model(sample_dir / "barrel.obj")
    scene = mi.load_dict(noise_free(models.scene_dict(model, width=48, height=48)))
    params = mi.traverse(scene)
    a = np.asarray(mi.render(scene))
    for part in model.parts:
        np.testing.assert_array_equal(
            np.asarray(params[f"{part.name}.vertex_tangent"]).reshape(-1, 3), part.tangents)
        np.testing.assert_array_equal(np.asarray(params[f"{part.name}.vertex_tsign"]),
                                      part.tsign)
        turned = np.cross(part.mesh.normals, part.tangents).astype(np.float32)
        params[f"{part.name}.vertex_tangent"] = mi.Float(turned.reshape(-1))
    params.update()
    assert rms(np.asarray(mi.render(scene)) - a) >= TOL.attribute_effect * rms(a)
    for part in model.parts:
        params[f"{part.name}.vertex_tangent"] = mi.Float(part.tangents.reshape(-1))
    params.update()
    np.testing.assert_array_equal(np.asarray(mi.render(scene)), a)


def test_load_obj_renders_finite_in_every_variant(variant, sample_dir):
    """load_obj's scene loads and renders finite, non-black pixels in every variant."""
    import mitsuba as mi

    scene = models.load_obj(sample_dir / "barrel.obj", width=12, height=12, spp=2)
    image = np.asarray(mi.render(mi.load_dict(scene)))
    assert image.shape == (12, 12, 3) and np.isfinite(image).all() and image.max() > 0.05


# ---------------------------------------------------------------------------------------
# XML conversion
# ---------------------------------------------------------------------------------------
def test_convert_round_trip_renders_like_load_obj(llvm, sample_dir, tmp_path):
    """write_scene_xml's XML (PLY meshes beside it, relative paths) loads, still loads once
    moved elsewhere, carries the tangent attributes, and renders like load_obj's dict at
    equal seed."""
    import mitsuba as mi

    original = tmp_path / "original"
    shutil.copytree(sample_dir, original / "models")
    result = models.write_scene_xml(original / "models" / "barrel.obj", original / "model.xml",
                                    width=40, height=40, spp=4)
    assert [p.name for p in result.ply_paths] == ["model_wood.ply", "model_lid.ply"]
    assert all(p.parent == original for p in result.ply_paths)
    shutil.copytree(original, tmp_path / "moved")
    shutil.rmtree(original)
    xml = tmp_path / "moved" / "model.xml"
    obj = sample_dir / "barrel.obj"
    model = models.read_model(obj)
    for part, name in zip(model.parts, ("model_wood.ply", "model_lid.ply")):
        mesh, attrs = read_ply(tmp_path / "moved" / name, return_attributes=True)
        # (float32 sums in the LLVM tangent kernels may round differently from run to run)
        np.testing.assert_allclose(attrs["vertex_tangent"], part.tangents, atol=TOL.f32)
        np.testing.assert_array_equal(attrs["vertex_tsign"][:, 0], part.tsign)
    from_xml = np.asarray(mi.render(mi.load_file(str(xml)), seed=5))
    from_dict = np.asarray(mi.render(mi.load_dict(models.load_obj(obj, width=40, height=40,
                                                                  spp=4)), seed=5))
    assert from_xml.max() > 0.5
    assert np.abs(from_xml - from_dict).max() <= TOL.models_round_trip


def test_write_scene_xml_rejects_bad_paths(sample_dir, tmp_path):
    """An output that is not .xml, or whose folder is missing, is refused before anything
    is written."""
    with pytest.raises(ValueError, match="must end in .xml"):
        models.write_scene_xml(sample_dir / "barrel.obj", tmp_path / "x.ply")
    with pytest.raises(FileNotFoundError, match="folder of xml_path does not exist"):
        models.write_scene_xml(sample_dir / "barrel.obj", tmp_path / "no" / "x.xml")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------
# The shipped sample
# ---------------------------------------------------------------------------------------
def test_shipped_sample_is_what_the_commands_make(sample_dir, tmp_path):
    """scenes/models/* are byte for byte what ``mi-normalmap sample-model`` writes, and scenes/model.xml
    (with its PLYs) is what converting it writes; the barrel is exactly mirror-symmetric."""
    for path in sorted(sample_dir.iterdir()):
        assert filecmp.cmp(path, SCENES / "models" / path.name, shallow=False), path.name
    layout = tmp_path / "scenes"
    shutil.copytree(sample_dir, layout / "models")
    assert cli.main(["convert", str(layout / "models" / "barrel.obj"), "-o",
                     str(layout / "model.xml"), "--mesh-dir", str(layout / "models")]) == 0
    assert (layout / "model.xml").read_text() == (SCENES / "model.xml").read_text()
    for name in ("model_wood.ply", "model_lid.ply"):
        ours, a = read_ply(layout / "models" / name, return_attributes=True)
        shipped, b = read_ply(SCENES / "models" / name, return_attributes=True)
        np.testing.assert_array_equal(ours.positions, shipped.positions)
        np.testing.assert_array_equal(ours.faces, shipped.faces)
        np.testing.assert_allclose(a["vertex_tangent"], b["vertex_tangent"], atol=TOL.f32)
    g = sample_model.barrel_geometry()
    mirror = g.v * [-1, 1, 1]
    assert all(np.any(np.all(mirror[i] == g.v, axis=1)) for i in range(len(g.v)))


def test_model_xml_renders_from_the_command_line_defaults(llvm, tmp_path):
    """scenes/model.xml renders (small film through its $width/$height/$spp parameters)
    with finite, non-black pixels."""
    from mi_normalmap import render

    result = render.render_to_files(SCENES / "model.xml", tmp_path / "m.exr", progress=False,
                                    params={"width": 24, "height": 24, "spp": 2})
    assert np.isfinite(result.image).all() and result.image.max() > 0.05


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 30), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_submesh_renumbers_like_np_unique(nv, nf, seed):
    """A part's compact mesh keeps the used vertices in order, renumbered by rank: exactly
    what ``np.unique(faces, return_inverse=True)`` gives (all vertices used or not)."""
    from mi_normalmap.assets.obj import _submesh

    rng = np.random.default_rng(seed)
    faces = rng.integers(0, nv, (nf, 3))
    P, UV, N = rng.normal(size=(nv, 3)), rng.random((nv, 2)), rng.normal(size=(nv, 3))
    used, remap = np.unique(faces, return_inverse=True)
    for uvs in (UV, None):
        mesh = _submesh(P.astype(np.float32), faces, None if uvs is None else
                        uvs.astype(np.float32), N.astype(np.float32))
        np.testing.assert_array_equal(mesh.faces, remap.reshape(-1, 3))
        np.testing.assert_array_equal(mesh.positions, P.astype(np.float32)[used])
        np.testing.assert_array_equal(mesh.normals, N.astype(np.float32)[used])
        if uvs is not None:
            np.testing.assert_array_equal(mesh.uvs, UV.astype(np.float32)[used])


@pytest.mark.parametrize("split_objects", [False, True])
def test_convert_parts_built_in_the_tangents_memory_are_the_parts_written_alone(
        strip, tmp_path, split_objects):
    """write_scene_xml builds every part's PLY records in the memory of the model's corner
    tangents, one part after the other (two normal-mapped parts with split_objects): each
    file is byte for byte the part written on its own, from fresh memory."""
    from mi_normalmap.meshes import write_ply

    out = tmp_path / "out"
    out.mkdir()
    result = models.write_scene_xml(strip, out / "s.xml", split_objects=split_objects)
    model = models.read_model(strip, split_objects=split_objects)
    assert sum(p.tangents is not None for p in model.parts) == (2 if split_objects else 1)
    assert len(result.ply_paths) == len(model.parts)
    for ply, part in zip(result.ply_paths, model.parts):
        alone = write_ply(tmp_path / f"alone_{part.name}.ply", part.mesh, part.tangents,
                          part.tsign)
        assert ply.read_bytes() == alone.read_bytes(), part.name
