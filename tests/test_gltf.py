"""Tests of mi_normalmap.io.gltf and mi_normalmap.assets.gltf: glTF 2.0 files -> Mitsuba scenes.

The fixtures in tests/data/gltf are written by tools/make_gltf_fixtures.py with pygltflib; their
TANGENT comes from a reference MikkTSpace (npm ``mikktspace``), not from our code, with glTF's
sign (``w = -`` MikkTSpace's sign on the file's v-down UVs).
"""
from __future__ import annotations

import base64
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

from conftest import TOL

DATA = Path(__file__).resolve().parent / "data" / "gltf"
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
    node; the quad's UVs are normalised uint16 and the sphere's POSITION/NORMAL strided."""
    assert len(QUADS) == len(SPHERES) == 5
    for name in FIXTURES:
        f = gio.read_gltf(DATA / name)
        (prim,) = f.primitives
        has_t = "notangent" not in name
        assert (prim.tangents is not None) == has_t
        det = np.linalg.det(prim.world[:3, :3])
        assert (det < 0) == ("mirrornode" in name), name
        assert f.materials[0].normal_texture is not None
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
    # Islands: connected groups of 25 vertices in file order (5 x 5 grids).
    errors = []
    for island in range(5):
        prim = parts[0].primitive
        sel = slice(island * 25, island * 25 + 25)
        fit_p = prim.positions[sel].astype(np.float64)
        fit_uv = prim.texcoords[0][sel].astype(np.float64)
        world = prim.world
        fit_p = fit_p @ world[:3, :3].T + world[:3, 3]
        design = np.concatenate([fit_uv, np.ones((25, 1))], axis=1)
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
    tsign = parts[0].tsign[np.arange(5) * 25]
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
