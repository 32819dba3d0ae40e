"""Tests of mi_normalmap.io.gltf and mi_normalmap.assets.gltf: glTF 2.0 files -> Mitsuba scenes.

The fixtures in tests/data/gltf are written by tools/make_gltf_fixtures.py with pygltflib; their
TANGENT comes from a reference MikkTSpace (npm ``mikktspace``), not from our code, with glTF's
sign (``w = -`` MikkTSpace's sign on the file's v-down UVs). The ``*_gltf_transform.glb`` files
are another tool's: glTF-Transform unwelded them, wrote TANGENT with its own sign handling
and wrote the GLB, so they check our reader and the sign convention independently.
"""
from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mi_normalmap.assets import gltf as ag
from mi_normalmap.io import gltf as gio
from mi_normalmap.meshes import read_ply
from mi_normalmap.render import mitsuba_values

from tests.support import DATA as SUPPORT_DATA
from tests.support import TOL

DATA = SUPPORT_DATA / "gltf"
FIXTURES = sorted(p.name for p in DATA.iterdir() if p.suffix in (".glb", ".gltf"))
QUADS = [f for f in FIXTURES if f.startswith("quad_islands")]
SPHERES = [f for f in FIXTURES if f.startswith("sphere_mirrored")]


def corner_frames(part):
    """(F, 3, 3) unit tangents and (F, 3) signs per face corner of a part."""
    t = part.tangents[part.mesh.faces].astype(np.float64)
    return t / np.linalg.norm(t, axis=-1, keepdims=True), part.tsign[part.mesh.faces]


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------
def test_fixtures_cover_what_they_claim():
    """Each mesh exists as GLB and .gltf + .bin, with and without TANGENT, under a mirroring
    node, and as written by glTF-Transform; the quad's UVs are normalised uint16 and the
    sphere's POSITION/NORMAL strided."""
    assert len(QUADS) == len(SPHERES) == 6
    for name in FIXTURES:
        f = gio.read_gltf(DATA / name)
        (prim,) = f.primitives
        has_t = "notangent" not in name
        assert (prim.tangents is not None) == has_t
        det = np.linalg.det(prim.world[:3, :3])
        assert (det < 0) == ("mirrornode" in name), name
        assert f.materials[0].normal_texture is not None
        if "gltf_transform" in name:
            data = (DATA / name).read_bytes()
            (length,) = struct.unpack("<I", data[12:16])
            assert "glTF-Transform" in json.loads(data[20:20 + length])["asset"]["generator"]
            assert len(prim.positions) == prim.faces.size       # unwelded by that tool
    raw = json.loads((DATA / "sphere_mirrored.gltf").read_text())
    assert raw["bufferViews"][raw["accessors"][raw["meshes"][0]["primitives"][0]["attributes"]
                                               ["POSITION"]]["bufferView"]]["byteStride"] == 24
    quad = json.loads((DATA / "quad_islands.gltf").read_text())
    uv = quad["accessors"][quad["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
    assert uv["componentType"] == 5123 and uv["normalized"]
    assert (DATA / "quad_islands.bin").is_file()


@pytest.mark.parametrize("name", FIXTURES)
def test_our_mikktspace_equals_the_files_tangents(name):
    """Loaded with the file's TANGENT and recomputed by our MikkTSpace, every corner's tangent
    agrees to 0.05 degrees (the reference parity bound) and every sign is equal: proof that
    vertex_tsign = -w (the file's w is glTF's, the reference's negated). For the files without
    TANGENT, both sides are ours; their own comparison is against the sibling with TANGENT."""
    auto = ag.read_gltf_model(DATA / name, tangents="auto").parts[0]
    ours = ag.read_gltf_model(DATA / name, tangents="recompute").parts[0]
    assert ours.tangent_source == "mikktspace"
    if "notangent" in name:
        sibling = name.replace("_notangent", "").replace(".gltf", ".glb")
        auto = ag.read_gltf_model(DATA / sibling).parts[0]
    assert auto.tangent_source == "file"
    ta, sa = corner_frames(auto)
    to, so = corner_frames(ours)
    pa = auto.mesh.positions[auto.mesh.faces]
    po = ours.mesh.positions[ours.mesh.faces]
    np.testing.assert_allclose(pa, po, atol=TOL.f32_pipeline)     # same corners, same order
    angle = np.degrees(np.arccos(np.clip(np.einsum("fki,fki->fk", ta, to), -1.0, 1.0)))
    assert angle.max() <= TOL.mikk_angle_deg
    assert (sa == so).all()
    # And the raw file values: our sign is minus glTF's w, corner by corner.
    prim = auto.primitive
    if prim.tangents is not None and "mirrornode" not in name:
        w_file = prim.tangents[prim.faces][..., 3]
        assert (so == -w_file).all()


@pytest.mark.parametrize("name", ["quad_islands_mirrornode.glb", "sphere_mirrored_mirrornode.glb"])
def test_a_mirroring_node_reverses_winding_and_flips_signs(name):
    """Under a node with det < 0 the winding is reversed (face normals follow the transformed
    normals) and each sign is the negative of the unmirrored file's."""
    plain = ag.read_gltf_model(DATA / name.replace("_mirrornode", "")).parts[0]
    part = ag.read_gltf_model(DATA / name).parts[0]
    p = part.mesh.positions[part.mesh.faces].astype(np.float64)
    face_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    ok = np.linalg.norm(face_n, axis=1) > 1e-9
    vn = part.mesh.normals[part.mesh.faces].mean(axis=1)
    assert (np.einsum("ij,ij->i", face_n[ok], vn[ok]) > 0).all()
    np.testing.assert_array_equal(part.mesh.faces, plain.mesh.faces[:, [0, 2, 1]])
    np.testing.assert_array_equal(part.tsign, -plain.tsign)


def test_node_trs_and_matrix_agree_and_compose():
    """A node's T * R * S equals the same transform given as a column-major matrix."""
    class Node:
        matrix = None
        translation = [1.0, 2.0, 3.0]
        rotation = [0.0, np.sin(0.3), 0.0, np.cos(0.3)]          # 0.6 rad about +Y
        scale = [2.0, 1.0, 0.5]
    m = gio.node_matrix(Node)
    c, s = np.cos(0.6), np.sin(0.6)
    want = np.array([[c, 0, s, 1], [0, 1, 0, 2], [-s, 0, c, 3], [0, 0, 0, 1]]) @ np.diag(
        [2.0, 1.0, 0.5, 1.0])
    np.testing.assert_allclose(m, want, atol=1e-12)

    class ByMatrix:
        matrix = want.T.reshape(-1).tolist()
    np.testing.assert_allclose(gio.node_matrix(ByMatrix), want, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Renders
# ---------------------------------------------------------------------------------------
def _render(scene_dict, spp=None):
    import mitsuba as mi

    return np.asarray(mi.render(mi.load_dict(scene_dict), spp=spp or 0), dtype=np.float64)


@pytest.mark.parametrize("name", [f for f in FIXTURES if "notangent" not in f])
def test_render_with_the_files_tangents_equals_one_with_ours(llvm, name):
    """Same scene, tangents from the file vs from our MikkTSpace: the renders agree to 1e-4."""
    a = _render(ag.load_gltf(DATA / name, tangents="auto", width=64, height=64, spp=4))
    b = _render(ag.load_gltf(DATA / name, tangents="recompute", width=64, height=64, spp=4))
    assert a.mean() > 1e-3
    assert np.abs(a - b).max() <= TOL.gltf_render_parity


def _island_scene(parts, bsdf_of, light_dir, resolution=(320, 64)):
    """Orthographic view from +z of the parts, a directional light, each part with
    ``bsdf_of(part)``; returns the (radiance, world position) images."""
    import mitsuba as mi

    from mi_normalmap.meshes import to_mitsuba

    lo = np.min([p.mesh.positions.min(0) for p in parts], 0)
    hi = np.max([p.mesh.positions.max(0) for p in parts], 0)
    c = (lo + hi) / 2
    half = 0.55 * float(hi[0] - lo[0])
    w, h = resolution
    cam = {"type": "orthographic",
           "to_world": mi.ScalarTransform4f().look_at(origin=[c[0], c[1], 10.0],
                                                      target=[c[0], c[1], 0.0], up=[0, 1, 0])
           @ mi.ScalarTransform4f().scale([half, half, 1.0]),
           "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}},
           "sampler": {"type": "independent", "sample_count": 1}}
    shapes = {}
    for i, part in enumerate(parts):
        mesh = to_mitsuba(part.mesh, part.tangents, part.tsign, name=f"p{i}")
        mesh.set_bsdf(mi.load_dict(bsdf_of(part)))
        shapes[f"p{i}"] = mesh
    light = {"type": "directional", "direction": [-x for x in light_dir],
             "irradiance": {"type": "rgb", "value": 1.0}}
    # One ray per pixel (box filter of radius 1/2): radiance and position come from the same
    # ray, so an edge pixel is wholly one island or background, never a blend.
    out = _render({"type": "scene", "camera": cam, "light": light, **shapes,
                   "integrator": {"type": "aov", "aovs": "p:position",
                                  "img": {"type": "direct"}}}, spp=1)
    return out[..., :3], out[..., 3:6]


TEXEL = np.array([0.35, 0.45])          # tools/make_gltf_fixtures.py QUAD_TEXEL_NORMAL
LIGHT = np.array([0.45, 0.55, 0.70]) / np.linalg.norm([0.45, 0.55, 0.70])
ALBEDO = 0.5


def _texel():
    """The quad's normal-map texel as the 8-bit PNG stores it, decoded and normalised."""
    rgb = gio.read_gltf(DATA / "quad_islands.glb").images[0].decode()[0, 0, :3]
    n = rgb.astype(np.float64) / 255.0 * 2.0 - 1.0
    np.testing.assert_allclose(n[:2], TEXEL, atol=1 / 255)
    return n / np.linalg.norm(n)


def island_errors(parts, tsign_scale=1.0, builtin=False):
    """Relative error of every UV island's radiance against the analytic Lambertian value.

    Each island is planar and affinely mapped, so its world ``dp/du``, ``dp/dv`` follow from a
    least-squares fit of positions against UVs (exact here, independent of any tangent code).
    OpenGL maps tilt ``+y`` towards the image's top row, i.e. along ``-dp/dv``, so the shading
    normal is ``normalize(x T + y (-dp/dv) + z N)`` and the radiance ``albedo / pi * cos``.
    """
    import mitsuba as mi

    n_tex = _texel()
    png = str(DATA / "quad_islands_normal.png")

    def bsdf_of(part):
        nested = {"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}}
        bitmap = {"type": "bitmap", "filename": png, "raw": True}
        if builtin:
            return {"type": "normalmap", "normalmap": bitmap, "bsdf": nested,
                    "use_shadowing_function": False}
        return {"type": "tangentnormalmap", "normalmap": bitmap, "bsdf": nested,
                "use_shadowing_function": False}

    scaled = [ag.GltfPart(p.name, p.mesh, p.tangents, p.tsign * tsign_scale, p.tangent_source,
                          p.material, p.primitive) for p in parts]
    radiance, position = _island_scene(scaled, bsdf_of, LIGHT)
    del mi
    mesh = parts[0].mesh
    # Islands: 32 consecutive faces each (4 x 4 quads), in file order.
    errors = []
    for island in range(5):
        prim = parts[0].primitive
        sel = np.unique(prim.faces[32 * island:32 * island + 32])
        fit_p = prim.positions[sel].astype(np.float64)
        fit_uv = prim.texcoords[0][sel].astype(np.float64)
        world = prim.world
        fit_p = fit_p @ world[:3, :3].T + world[:3, 3]
        design = np.concatenate([fit_uv, np.ones((len(sel), 1))], axis=1)
        coef, *_ = np.linalg.lstsq(design, fit_p, rcond=None)
        dpdu, dpdv = coef[0], coef[1]
        normal = np.cross(dpdu, dpdv)
        normal = normal / np.linalg.norm(normal)
        face_n = mesh.normals[0]
        normal = normal if np.dot(normal, face_n) > 0 else -normal
        t = dpdu / np.linalg.norm(dpdu)
        b_up = -dpdv - np.dot(-dpdv, t) * t
        b_up /= np.linalg.norm(b_up)
        n_world = n_tex[0] * t + n_tex[1] * b_up + n_tex[2] * normal
        want = ALBEDO / np.pi * max(float(np.dot(n_world, LIGHT)), 0.0)
        # Pixels well inside this island (position AOV within its fitted UV square).
        pts = position.reshape(-1, 3)
        uv = np.linalg.lstsq(coef[:2].T, (pts - coef[2]).T, rcond=None)[0].T
        on = np.abs((pts - coef[2] - uv @ coef[:2]) @ normal) < 1e-3
        inside = on & (uv > 0.1).all(1) & (uv < 0.9).all(1)
        assert inside.sum() > 50, "the island is not in view"
        got = radiance[..., 0].reshape(-1)[inside].mean()
        errors.append(abs(got - want) / want)
    return np.array(errors)


@pytest.mark.parametrize("name", QUADS)
def test_every_uv_island_shades_as_its_uv_frame_says(llvm, name):
    """Authored, mirrored and rotated (90/180/270) islands each match the analytic radiance of
    the normal the map encodes in that island's UV frame; Mitsuba's built-in normalmap gets the
    mirrored island wrong; a deliberately wrong sign (tsign = +w) fails the same check."""
    parts = ag.read_gltf_model(DATA / name).parts
    errors = island_errors(parts)
    assert errors.max() <= TOL.gltf_island_radiance, errors
    wrong = island_errors(parts, tsign_scale=-1.0)
    assert wrong.min() > 10 * TOL.gltf_island_radiance, wrong
    # The built-in normalmap takes Mitsuba's sh_frame without the UV handedness: right where
    # the world-space UV frame has tsign = -1 (v down the picture, as authored), wrong where it
    # has +1: the island mirrored in the file, or every other one under a mirroring node.
    builtin = island_errors(parts, builtin=True)
    tsign = parts[0].tsign[parts[0].mesh.faces[np.arange(5) * 32, 0]]
    assert set(tsign) == {-1.0, 1.0}
    assert (tsign[1] > 0) == ("mirrornode" not in name)
    assert builtin[tsign < 0].max() <= TOL.gltf_island_radiance, builtin
    assert builtin[tsign > 0].min() > 10 * TOL.gltf_island_radiance, builtin


def _symmetric_view(model, scene, spp):
    """Camera and light in the sphere's symmetry plane (the node's image of x = 0)."""
    import mitsuba as mi

    world = model.parts[0].primitive.world
    r = ag._rigid(world)[:3, :3]
    centre = world[:3, 3]
    up = r @ np.array([0.0, 1.0, 0.0])
    eye = centre + r @ np.array([0.0, 1.2, 4.0])
    scene = dict(scene)
    scene["camera"] = {"type": "perspective", "fov": 40.0,
                       "to_world": mi.ScalarTransform4f().look_at(origin=eye.tolist(),
                                                                  target=centre.tolist(),
                                                                  up=up.tolist()),
                       "film": {"type": "hdrfilm", "width": 96, "height": 96,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": spp}}
    scene["light"] = {"type": "point", "position": (centre + r @ np.array([0.0, 3.0, 2.0])).tolist(),
                      "intensity": {"type": "rgb", "value": 12.0}}
    return scene


def _asymmetry(img):
    return np.abs(img - img[:, ::-1]).sum() / img.sum()


@pytest.mark.parametrize("name", SPHERES)
def test_mirrored_half_of_the_sphere_shades_like_its_unmirrored_half(llvm, name):
    """Viewed and lit in its symmetry plane, the sphere whose left half re-uses the right
    half's UVs mirrored renders as a mirror-symmetric picture (to noise: two seeds differ as
    much); with Mitsuba's built-in normalmap it does not."""
    import mitsuba as mi

    model = ag.read_gltf_model(DATA / name)
    scene = _symmetric_view(model, ag.scene_dict(model, framing=False), spp=32)
    scene["integrator"] = {"type": "direct"}
    img = _render(scene)
    other_seed = {**scene, "camera": {**scene["camera"], "sampler": {
        "type": "independent", "sample_count": 32, "seed": 7}}}
    seed_noise = np.abs(img - _render(other_seed)).sum() / img.sum()
    assert _asymmetry(img) <= TOL.gltf_symmetry_vs_noise * seed_noise
    # The built-in, same mesh and map: the mirrored half inverts the bumps.
    part = model.parts[0]
    from mi_normalmap.meshes import to_mitsuba

    mesh = to_mitsuba(part.mesh, name="sphere")
    mesh.set_bsdf(mi.load_dict({
        "type": "normalmap", "normalmap": {"type": "bitmap", "raw": True,
                                           "filename": str(DATA / "sphere_mirrored_normal.png")},
        "bsdf": {"type": "principled", "base_color": {"type": "rgb", "value": 0.7},
                 "metallic": 0.0, "roughness": 0.5}}))
    builtin = _render({**{k: v for k, v in scene.items() if k != part.name}, "sphere": mesh})
    assert _asymmetry(builtin) > 5 * TOL.gltf_symmetry_vs_noise * seed_noise


# ---------------------------------------------------------------------------------------
# Small files made here: features and bad input
# ---------------------------------------------------------------------------------------
def _png(rgb) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


NORMAL_PNG = _png(np.full((4, 4, 3), (160, 170, 230)))


def tiny_doc(*, tangents=False, image=True):
    """A unit quad (two triangles, +z facing, glTF UVs) as a glTF JSON dict and its buffer."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    nrm = np.tile(np.float32([0, 0, 1]), (4, 1))
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    idx = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    chunks = [pos.tobytes(), nrm.tobytes(), uv.tobytes(), idx.tobytes()]
    tan = np.tile(np.float32([1, 0, 0, 1]), (4, 1))
    if tangents:
        chunks.append(tan.tobytes())
    if image:
        chunks.append(NORMAL_PNG + b"\0" * (-len(NORMAL_PNG) % 4))
    views, off = [], 0
    for c in chunks:
        views.append({"buffer": 0, "byteOffset": off, "byteLength": len(c)})
        off += len(c)
    views[3]["byteLength"] = 12
    if image:
        views[-1]["byteLength"] = len(NORMAL_PNG)
    acc = [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
            "min": [0, 0, 0], "max": [1, 1, 0]},
           {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC3"},
           {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC2"},
           {"bufferView": 3, "componentType": 5123, "count": 6, "type": "SCALAR"}]
    attrs = {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}
    if tangents:
        acc.append({"bufferView": 4, "componentType": 5126, "count": 4, "type": "VEC4"})
        attrs["TANGENT"] = 4
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "name": "quad"}],
           "meshes": [{"primitives": [{"attributes": attrs, "indices": 3, "material": 0}]}],
           "materials": [{"name": "m", "pbrMetallicRoughness": {"metallicFactor": 0.0}}],
           "accessors": acc, "bufferViews": views, "buffers": [{"byteLength": off}]}
    if image:
        doc["images"] = [{"bufferView": len(views) - 1, "mimeType": "image/png"}]
        doc["textures"] = [{"source": 0}]
        doc["materials"][0]["normalTexture"] = {"index": 0}
    return doc, b"".join(chunks)


def write_glb(path: Path, doc: dict, blob: bytes) -> Path:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = (struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(blob), 0x004E4942) + blob)
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    return path


def write_gltf_json(path: Path, doc: dict, blob: bytes | None, *, bin_name="t.bin") -> Path:
    doc = json.loads(json.dumps(doc))
    if blob is not None:
        (path.parent / bin_name).write_bytes(blob)
        doc["buffers"][0]["uri"] = bin_name
    path.write_text(json.dumps(doc))
    return path


def test_tiny_quad_loads_with_its_tangents_sign_negated(llvm, tmp_path):
    """TANGENT (1, 0, 0, w=+1) on a quad whose v runs down the picture: glTF's bitangent
    w cross(n, t) = +y points up the picture, so vertex_tsign = -1 (ours along +dp/dv = -y),
    which is also what our MikkTSpace computes."""
    import mitsuba as mi

    doc, blob = tiny_doc(tangents=True)
    part = ag.read_gltf_model(write_glb(tmp_path / "q.glb", doc, blob)).parts[0]
    np.testing.assert_array_equal(part.tsign, -1.0)
    ours = ag.read_gltf_model(tmp_path / "q.glb", tangents="recompute").parts[0]
    np.testing.assert_array_equal(ours.tsign, -1.0)
    np.testing.assert_allclose(ours.tangents, part.tangents, atol=TOL.f32)
    scene = ag.load_gltf(tmp_path / "q.glb", width=16, height=16, spp=1)
    shape = scene["quad_0"]
    assert shape.has_attribute("vertex_tsign") and shape.has_attribute("vertex_tangent")
    assert "tangentnormalmap" in str(shape.bsdf()).lower() or "TangentNormalMap" in str(
        shape.bsdf())
    mi.load_dict(scene)


def test_non_indexed_sparse_and_strided_accessors(tmp_path):
    """A primitive without indices draws its vertices in order; a sparse accessor replaces
    the listed elements of its base (or of zeros when it has no bufferView)."""
    doc, blob = tiny_doc(image=False)
    # Non-indexed: 6 vertices (two triangles) made from the indexed ones via a sparse accessor
    # on a zero base: values at indices 0..5.
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]],
                   np.float32)
    sp_idx = np.arange(1, 6, dtype=np.uint8)            # element 0 stays (0, 0, 0)
    extra = sp_idx.tobytes() + b"\0" * 3 + pos[1:].tobytes()
    base = len(blob)
    blob = blob + extra
    doc["bufferViews"] += [{"buffer": 0, "byteOffset": base, "byteLength": 5},
                           {"buffer": 0, "byteOffset": base + 8, "byteLength": 60}]
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["accessors"].append({"componentType": 5126, "count": 6, "type": "VEC3",
                             "sparse": {"count": 5,
                                        "indices": {"bufferView": 4, "componentType": 5121},
                                        "values": {"bufferView": 5}}})
    prim = doc["meshes"][0]["primitives"][0]
    prim["attributes"] = {"POSITION": 4}
    del prim["indices"]
    f = gio.read_gltf(write_glb(tmp_path / "s.glb", doc, blob))
    (p,) = f.primitives
    np.testing.assert_array_equal(p.positions, pos)
    np.testing.assert_array_equal(p.faces, [[0, 1, 2], [3, 4, 5]])
    assert p.normals is None
    # No NORMAL: flat normals, one vertex per corner.
    part = ag.read_gltf_model(tmp_path / "s.glb").parts[0]
    np.testing.assert_allclose(part.mesh.normals, np.tile([0, 0, 1], (6, 1)), atol=TOL.f32)


def test_normalized_integer_texcoords_are_converted(tmp_path):
    """UNSIGNED_BYTE normalised UVs read as c / 255."""
    doc, blob = tiny_doc(image=False)
    q = np.array([[0, 255], [255, 255], [255, 0], [0, 0]], np.uint8)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": 8})
    blob += q.tobytes()
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["accessors"].append({"bufferView": 4, "componentType": 5121, "normalized": True,
                             "count": 4, "type": "VEC2"})
    doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = 4
    (p,) = gio.read_gltf(write_glb(tmp_path / "u.glb", doc, blob)).primitives
    np.testing.assert_allclose(p.texcoords[0], q / 255.0, atol=1e-7)


def test_materials_samplers_and_texture_transform(llvm, tmp_path):
    """baseColor factor x texture (linear), metallicRoughness channels x factors, sampler
    wrap / filter, KHR_texture_transform offset and scale, MASK alpha, doubleSided."""
    import mitsuba as mi

    doc, blob = tiny_doc()
    color = _png(np.array([[[255, 128, 0, 255], [0, 0, 255, 64]]] * 2))
    mr = _png(np.array([[[0, 200, 50], [0, 100, 250]]] * 2))
    for data in (color, mr):
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob),
                                   "byteLength": len(data)})
        blob += data + b"\0" * (-len(data) % 4)
        doc["images"].append({"bufferView": len(doc["bufferViews"]) - 1,
                              "mimeType": "image/png"})
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["samplers"] = [{"wrapS": 33071, "wrapT": 33071, "magFilter": 9728}]
    doc["textures"] += [{"source": 1, "sampler": 0}, {"source": 2}]
    doc["extensionsUsed"] = ["KHR_texture_transform"]
    doc["materials"][0] = {
        "name": "m", "alphaMode": "MASK", "alphaCutoff": 0.5, "doubleSided": True,
        "normalTexture": {"index": 0, "scale": 0.5, "extensions": {"KHR_texture_transform": {
            "offset": [0.25, 0.0], "scale": [2.0, 2.0]}}},
        "pbrMetallicRoughness": {
            "baseColorFactor": [0.5, 1.0, 1.0, 1.0], "baseColorTexture": {"index": 1},
            "metallicFactor": 0.5, "roughnessFactor": 0.8,
            "metallicRoughnessTexture": {"index": 2}}}
    model = ag.read_gltf_model(write_glb(tmp_path / "m.glb", doc, blob))
    textures = ag._Textures(model)
    bsdf = ag.bsdf_dict(model.parts[0].material, textures)
    assert bsdf["type"] == "mask"
    two = bsdf["bsdf"]
    assert two["type"] == "twosided"
    tnm = two["bsdf"]
    assert tnm["type"] == "tangentnormalmap" and tnm["strength"] == 0.5
    np.testing.assert_allclose(np.asarray(tnm["normalmap"]["to_uv"].values)[:2],
                               [[2, 0, 0.25], [0, 2, 0]])
    pr = tnm["bsdf"]
    base = pr["base_color"]
    assert base["wrap_mode"] == "clamp" and base["filter_type"] == "nearest" and base["raw"]
    def px(b):
        return np.asarray(b).reshape(2, 2, -1)

    np.testing.assert_allclose(px(base["bitmap"])[0, 0], [0.5 * 1.0, 0.21586, 0.0], atol=1e-4)   # sRGB 128
    np.testing.assert_allclose(px(pr["roughness"]["bitmap"])[0, :, 0],
                               [0.8 * 200 / 255, 0.8 * 100 / 255], atol=1e-6)
    np.testing.assert_allclose(px(pr["metallic"]["bitmap"])[0, :, 0],
                               [0.5 * 50 / 255, 0.5 * 250 / 255], atol=1e-6)
    np.testing.assert_array_equal(px(bsdf["opacity"]["bitmap"])[0, :, 0], [1.0, 0.0])
    mi.load_dict(mitsuba_values(bsdf))
    mi.load_dict(ag.load_gltf(tmp_path / "m.glb", width=8, height=8, spp=1))


def test_a_rotated_normal_texture_is_refused(tmp_path):
    doc, blob = tiny_doc()
    doc["materials"][0]["normalTexture"]["extensions"] = {
        "KHR_texture_transform": {"rotation": 0.3}}
    path = write_glb(tmp_path / "r.glb", doc, blob)
    with pytest.raises(ValueError, match=r"r\.glb: .*rotation 0\.3 on the normalTexture"):
        ag.write_gltf_scene_xml(path, tmp_path / "r.xml")
    assert not (tmp_path / "r.xml").exists()


def test_cameras_and_punctual_lights_become_the_sensor_and_emitters(llvm, tmp_path):
    """A glTF camera (looking down its -Z) and KHR_lights_punctual point / spot / directional
    lights are placed by their nodes."""
    import mitsuba as mi

    doc, blob = tiny_doc()
    doc["cameras"] = [{"type": "perspective", "perspective": {"yfov": 0.5, "aspectRatio": 2.0,
                                                              "znear": 0.1}}]
    doc["extensionsUsed"] = ["KHR_lights_punctual"]
    doc["extensions"] = {"KHR_lights_punctual": {"lights": [
        {"type": "point", "intensity": 5.0, "color": [1, 0.5, 0.25]},
        {"type": "spot", "spot": {"outerConeAngle": 0.5, "innerConeAngle": 0.2}},
        {"type": "directional", "intensity": 2.0}]}}
    doc["nodes"] += [{"camera": 0, "translation": [0.5, 0.5, 3.0]},
                     {"translation": [0, 2, 0], "extensions": {"KHR_lights_punctual": {"light": 0}}},
                     {"translation": [0, 0, 2], "extensions": {"KHR_lights_punctual": {"light": 1}}},
                     {"rotation": [-0.7071068, 0, 0, 0.7071068],
                      "extensions": {"KHR_lights_punctual": {"light": 2}}}]
    doc["scenes"][0]["nodes"] = [0, 1, 2, 3, 4]
    scene = ag.load_gltf(write_glb(tmp_path / "c.glb", doc, blob), height=32, spp=1)
    cam = scene["camera"]
    assert cam["film"]["width"] == 64 and cam["fov_axis"] == "y"
    assert abs(cam["fov"] - np.degrees(0.5)) < 1e-9
    m = np.asarray(cam["to_world"].matrix)
    np.testing.assert_allclose(m[:3, 3], [0.5, 0.5, 3.0], atol=1e-6)
    np.testing.assert_allclose(m[:3, 2], [0, 0, -1], atol=1e-6)    # Mitsuba looks along +Z
    assert scene["light"]["type"] == "point"
    np.testing.assert_allclose(scene["light"]["intensity"]["value"], [5, 2.5, 1.25])
    assert scene["light_1"]["type"] == "spot"
    assert abs(scene["light_1"]["cutoff_angle"] - np.degrees(0.5)) < 1e-9
    np.testing.assert_allclose(np.asarray(scene["light_1"]["to_world"].matrix)[:3, 2],
                               [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(scene["light_2"]["direction"], [0, -1, 0], atol=1e-6)
    img = np.asarray(mi.render(mi.load_dict(scene)))
    assert img.shape == (32, 64, 3) and img.mean() > 0


def test_convert_writes_xml_that_renders_like_load_gltf(llvm, tmp_path):
    """The XML (PLY meshes with tangents, images written beside it) renders like the dict."""
    import mitsuba as mi

    out = tmp_path / "out"
    out.mkdir()
    src = DATA / "sphere_mirrored.glb"
    result = ag.write_gltf_scene_xml(src, out / "s.xml", width=48, height=48, spp=4)
    assert result.image_paths and all(p.is_file() for p in result.image_paths)
    mesh, attrs = read_ply(result.ply_paths[0], return_attributes=True)
    part = ag.read_gltf_model(src).parts[0]
    np.testing.assert_array_equal(attrs["vertex_tsign"][:, 0], part.tsign)
    a = np.asarray(mi.render(mi.load_file(str(out / "s.xml"))))
    b = np.asarray(mi.render(mi.load_dict(ag.load_gltf(src, width=48, height=48, spp=4))))
    assert np.abs(a - b).max() <= TOL.gltf_render_parity


def _bad(tmp_path, kind):
    """Write a broken variant of the tiny quad; returns its path."""
    doc, blob = tiny_doc()
    if kind == "missing_buffer":
        write_gltf_json(tmp_path / "bad.gltf", doc, None)
        d = json.loads((tmp_path / "bad.gltf").read_text())
        d["buffers"][0]["uri"] = "gone.bin"
        (tmp_path / "bad.gltf").write_text(json.dumps(d))
        return tmp_path / "bad.gltf"
    if kind == "missing_image":
        doc["images"] = [{"uri": "gone.png"}]
        return write_gltf_json(tmp_path / "bad.gltf", doc, blob)
    if kind == "not_json":
        (tmp_path / "bad.gltf").write_text("{not json")
        return tmp_path / "bad.gltf"
    if kind == "truncated":
        path = write_glb(tmp_path / "bad.glb", doc, blob)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) - 40])
        return path
    if kind == "mode":
        doc["meshes"][0]["primitives"][0]["mode"] = 1
    elif kind == "required":
        doc["extensionsUsed"] = doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    elif kind == "index":
        idx = np.array([0, 1, 2, 0, 2, 9], np.uint16).tobytes()
        v = doc["bufferViews"][3]
        blob = blob[:v["byteOffset"]] + idx + blob[v["byteOffset"] + 12:]
    elif kind == "nan":
        blob = np.float32([np.nan]).tobytes() + blob[4:]
    elif kind == "accessor":
        doc["accessors"][0]["count"] = 400
    elif kind == "no_position":
        doc["meshes"][0]["primitives"][0]["attributes"] = {}
    return write_glb(tmp_path / "bad.glb", doc, blob)


BAD = {
    "missing_buffer": (FileNotFoundError, r"bad\.gltf: buffers\[0\] file 'gone\.bin'"),
    "missing_image": (FileNotFoundError, r"bad\.gltf: images\[0\] file 'gone\.png' not found"),
    "truncated": (ValueError, r"bad\.glb: truncated GLB"),
    "mode": (ValueError, r"bad\.glb: meshes\[0\]\.primitives\[0\]: mode 1 \(LINES\) is not "
                         r"supported; accepted: 4 \(TRIANGLES\)"),
    "required": (ValueError, r"bad\.glb: requires the extension 'KHR_draco_mesh_compression'"),
    "index": (ValueError, r"bad\.glb: .*index 5 is 9, out of range for 4 vertices"),
    "nan": (ValueError, r"bad\.glb: .*POSITION .*element 0 is \[nan, 0\.0, 0\.0\]"),
    "accessor": (ValueError, r"bad\.glb: accessors\[0\] .*truncated or inconsistent"),
    "not_json": (ValueError, r"bad\.gltf: not a readable glTF 2\.0 file"),
    "no_position": (ValueError, r"bad\.glb: meshes\[0\]\.primitives\[0\] has no POSITION"),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_files_raise_naming_the_file(tmp_path, kind):
    """load_gltf's reader raises ValueError or OSError naming the file and what is wrong."""
    error, match = BAD[kind]
    with pytest.raises(error, match=match):
        ag.read_gltf_model(_bad(tmp_path, kind))


@pytest.mark.parametrize("kind", sorted(BAD))
def test_cli_convert_reports_bad_files_in_one_line(tmp_path, kind):
    """`mi-normalmap convert bad.glb -o x.xml`: one line on stderr, exit 2, nothing written."""
    path = _bad(tmp_path, kind)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.run([sys.executable, "-m", "mi_normalmap.cli", "convert", str(path),
                           "-o", str(out / "x.xml")], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mi-normalmap: error: "), proc.stderr
    assert path.name in lines[0]
    assert list(out.iterdir()) == []


def test_cli_convert_glb(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mi_normalmap.cli", "convert",
                           str(DATA / "quad_islands.glb"), "-o", str(tmp_path / "q.xml"),
                           "--mesh-dir", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "1 shape(s)" in proc.stdout
    assert (tmp_path / "q.xml").is_file() and (tmp_path / "q_asset_0.ply").is_file()


def test_convert_xml_with_transform_alpha_camera_and_lights_renders_like_the_dict(llvm,
                                                                                  tmp_path):
    """to_uv matrices, mask + twosided, a glTF camera and the three punctual light types
    survive the XML writer: the XML renders exactly like load_gltf's dict."""
    import mitsuba as mi

    doc, blob = tiny_doc()
    m = doc["materials"][0]
    m["normalTexture"]["extensions"] = {"KHR_texture_transform": {"offset": [0.25, 0.0],
                                                                  "scale": [2.0, 2.0]}}
    m.update(alphaMode="BLEND", doubleSided=True)
    m["pbrMetallicRoughness"]["baseColorFactor"] = [1, 0.5, 0.5, 0.5]
    doc["cameras"] = [{"type": "perspective", "perspective": {"yfov": 0.5, "aspectRatio": 2.0,
                                                              "znear": 0.1}}]
    doc["extensions"] = {"KHR_lights_punctual": {"lights": [
        {"type": "point", "intensity": 5.0}, {"type": "spot"}, {"type": "directional"}]}}
    doc["nodes"] += [{"camera": 0, "translation": [0.5, 0.5, 3.0]},
                     {"translation": [0, 2, 1], "extensions": {"KHR_lights_punctual": {"light": 0}}},
                     {"translation": [0, 0, 2], "extensions": {"KHR_lights_punctual": {"light": 1}}},
                     {"rotation": [-0.3826834, 0, 0, 0.9238795],
                      "extensions": {"KHR_lights_punctual": {"light": 2}}}]
    doc["scenes"][0]["nodes"] = [0, 1, 2, 3, 4]
    path = write_glb(tmp_path / "c.glb", doc, blob)
    ag.write_gltf_scene_xml(path, tmp_path / "c.xml", height=32, spp=4)
    a = np.asarray(mi.render(mi.load_file(str(tmp_path / "c.xml"))))
    b = np.asarray(mi.render(mi.load_dict(ag.load_gltf(path, height=32, spp=4))))
    assert a.shape == (32, 64, 3) and a.mean() > 1e-3
    assert np.abs(a - b).max() <= TOL.gltf_render_parity


def test_a_grey_normal_texture_is_refused_before_anything_is_written(tmp_path):
    """A one-channel image cannot be a tangent-space normal map."""
    doc, blob = tiny_doc(image=False)
    grey = _png(np.full((4, 4), 128))
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(grey)})
    blob += grey
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["images"] = [{"bufferView": 4, "mimeType": "image/png"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"][0]["normalTexture"] = {"index": 0}
    path = write_glb(tmp_path / "g.glb", doc, blob)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(ValueError, match=r"g\.glb: material 'm': the normal texture "
                                         r"\(images\[0\]\) has 1 channel\(s\); expected RGB"):
        ag.write_gltf_scene_xml(path, out / "g.xml")
    assert list(out.iterdir()) == []


def test_instances_scenes_and_arguments(tmp_path):
    """A mesh drawn by two nodes becomes two shapes with unique names, each in its own world
    space; scene_index picks a scene; bad arguments are refused by name."""
    doc, blob = tiny_doc()
    doc["nodes"] = [{"mesh": 0, "name": "quad"}, {"mesh": 0, "name": "quad",
                                                 "translation": [3.0, 0.0, 0.0]}]
    doc["scenes"] = [{"nodes": [0, 1]}, {"nodes": [1]}]
    path = write_glb(tmp_path / "i.glb", doc, blob)
    model = ag.read_gltf_model(path)
    assert [p.name for p in model.parts] == ["quad_0", "quad_0_2"]
    np.testing.assert_allclose(model.parts[1].mesh.positions - model.parts[0].mesh.positions,
                               np.tile([3.0, 0.0, 0.0], (4, 1)))
    assert len(ag.read_gltf_model(path, scene_index=1).parts) == 1
    with pytest.raises(ValueError, match=r"i\.glb: scene_index=2 is out of range; the file "
                                         r"has 2 scene"):
        ag.read_gltf_model(path, scene_index=2)
    with pytest.raises(ValueError, match=r"tangents='mikk'; accepted: 'auto', 'recompute'"):
        ag.read_gltf_model(path, tangents="mikk")


def test_what_mitsuba_cannot_hold_is_warned_about(llvm, tmp_path):
    """Different S and T wrap modes (Mitsuba's bitmap has one) and a texture on another UV set
    than the shape's each give a GltfWarning naming the file and material."""
    doc, blob = tiny_doc()
    doc["samplers"] = [{"wrapS": 33071, "wrapT": 10497}]
    doc["textures"] = [{"source": 0, "sampler": 0}]
    doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0,
                                                                      "texCoord": 1}
    path = write_glb(tmp_path / "w.glb", doc, blob)
    with pytest.warns(ag.GltfWarning) as record:
        ag.load_gltf(path, width=8, height=8, spp=1)
    text = " ".join(str(w.message) for w in record)
    assert "w.glb: material 'm'" in text
    assert "wraps S with clamp and T with repeat" in text
    assert "uses TEXCOORD_1, but the shape has TEXCOORD_0" in text
