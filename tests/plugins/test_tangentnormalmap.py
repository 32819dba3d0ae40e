"""The ``tangentnormalmap`` BSDF (mi_normalmap.plugins.tangentnormalmap).

Proved here, as render identities at equal seeds (max abs pixel difference <= TOL.tnm_identity):
(a) where the UVs have ``h < 0`` (``sphere``; an OBJ authored v-up, which Mitsuba flips) an
OpenGL map renders like the built-in ``normalmap`` with the same map; (b) where ``h > 0``
(``rectangle``; a PLY whose v runs up the picture) like the built-in with green inverted; (c) a
DirectX map with ``convention="directx"`` renders like the OpenGL map; (d) a plane whose right
half has mirrored UVs renders like the same plane authored without mirroring, where the
built-in does not. Also: vertex tangents are read as documented (eval equals the TBN formula
on a mesh with arbitrary tangent attributes; a rigidly moved mesh renders the same; a PLY loaded
with ``to_world`` needs its tangents transformed, as documented); ``to_uv`` flips are followed;
``strength`` and the texels have AD gradients equal to central differences; eval/sample/pdf
are consistent and finite for degenerate texels, frames and directions; bad properties are
rejected by name; the docstring's examples load.
"""
from __future__ import annotations

import ast
import re

import numpy as np
import pytest
from tests.support import TOL, assert_bsdf_outputs_finite, use_variant
from hypothesis import example, given, settings
from hypothesis import strategies as st

from mi_normalmap import meshes, tangents

from mi_normalmap.textures import encoding

from mi_normalmap import textures as maps

# ---------------------------------------------------------------------------------------
# inputs: a normal map, meshes, scenes
# ---------------------------------------------------------------------------------------
_MAP_SIZE = 16


def _normal_map(convention="opengl"):
    """(16, 16, 3) float32 raw normal map of smooth periodic bumps (not symmetric in u or v)."""
    t = np.arange(_MAP_SIZE) / _MAP_SIZE * 2 * np.pi
    v, u = np.meshgrid(t, t, indexing="ij")
    height = np.sin(2 * u) * np.cos(3 * v) + 0.5 * np.sin(u + 2 * v + 0.3)
    n = maps.height_to_normal(height, strength=4.0, convention="opengl")
    return encoding.encode_normals(n, convention)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _mirror_u(rgb):
    """The map of the mirror image of the relief: columns reversed and red (x) inverted."""
    out = rgb[:, ::-1].copy()
    out[..., 0] = 1.0 - out[..., 0]
    return out


def _texture(mi, rgb, **extra):
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(rgb, np.float32)),
            "raw": True, **extra}


_NESTED = {"type": "roughplastic", "alpha": 0.25,
           "diffuse_reflectance": {"type": "rgb", "value": [0.6, 0.45, 0.3]}}


def _ours(mi, rgb, **props):
    return {"type": "tangentnormalmap", "normalmap": _texture(mi, rgb), "bsdf": _NESTED, **props}


def _builtin(mi, rgb, **props):
    return {"type": "normalmap", "normalmap": _texture(mi, rgb), "bsdf": _NESTED, **props}


def _grid(x0, x1, y0, y1, n, uv, z=lambda x, y: 0.0 * x):
    """A grid patch as a TriMesh: (n+1)^2 vertices, 2 n^2 CCW triangles seen from +z."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1))
    x, y = xs.ravel(), ys.ravel()
    positions = np.stack([x, y, z(x, y)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    a = (j * (n + 1) + i).ravel()
    b, c, d = a + 1, a + n + 2, a + n + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return meshes.TriMesh(positions, faces, np.stack(uv(x, y), 1))


def _merge(*parts):
    """One TriMesh from several (vertices are not shared between parts)."""
    offsets = np.cumsum([0] + [p.vertex_count for p in parts[:-1]])
    return meshes.TriMesh(np.concatenate([p.positions for p in parts]),
                          np.concatenate([p.faces + o for p, o in zip(parts, offsets)]),
                          np.concatenate([p.uvs for p in parts]))


def _bowl(x, y):
    return 0.15 * (x * x + y * y)


def _with_tangents(mesh, **kw):
    """mi.Mesh with MikkTSpace vertex_tangent / vertex_tsign (vertices split where needed)."""
    ct = tangents.corner_tangents(mesh.positions, mesh.uvs, mesh.faces, method="mikktspace")
    split, t, w = meshes.split_vertices(mesh, ct)
    return meshes.to_mitsuba(split, t, w, **kw), split, t, w


def _scene(mi, shape, bsdf, *, size=24, spp=4, env=True, camera=None, light=(1.5, 1.8, 3.0)):
    """A small scene: point light (+ a constant environment: BSDF sampling and MIS matter)."""
    T = mi.ScalarTransform4f
    sensor = camera or {"type": "perspective", "fov": 45.0,
                        "to_world": T().look_at(origin=[0.4, 0.3, 3.2], target=[0, 0, 0],
                                                up=[0, 1, 0])}
    sensor = dict(sensor, sampler={"type": "independent", "sample_count": spp},
                  film={"type": "hdrfilm", "width": size, "height": size,
                        "rfilter": {"type": "box"}})
    d = {"type": "scene", "integrator": {"type": "direct"}, "sensor": sensor,
         "light": {"type": "point", "position": list(light),
                   "intensity": {"type": "rgb", "value": [12.0, 12.0, 12.0]}},
         "shape": shape if isinstance(shape, mi.Object) else dict(shape)}
    if isinstance(shape, mi.Object):
        shape.set_bsdf(mi.load_dict(bsdf))
    else:
        d["shape"]["bsdf"] = bsdf
    if env:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.2, 0.2, 0.2]}}
    return d


def _render(mi, scene_dict, seed=1):
    return np.array(mi.render(mi.load_dict(scene_dict), seed=seed), dtype=np.float64)


def _assert_same(a, b, what, artifacts_dir=None):
    """max |a - b| <= TOL.tnm_identity, and the picture is not black."""
    err = np.abs(a - b).max()
    if err > TOL.tnm_identity and artifacts_dir is not None:
        from mi_normalmap import images

        images.write_error_map(artifacts_dir / f"{re.sub(r'[^a-z0-9]+', '_', what)}.png", a, b)
    assert a.max() > 0.05, f"{what}: the picture is black"
    assert err <= TOL.tnm_identity, f"{what}: max abs difference {err:.3g}"


def _assert_different(a, b, what):
    err = np.abs(a - b).max()
    assert err > TOL.tnm_different, f"{what}: only {err:.3g} apart; the test would not see it"


# ---------------------------------------------------------------------------------------
# (a), (b), (c): the built-in normalmap on analytic shapes
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape, builtin_map", [("sphere", "opengl"), ("rectangle", "directx")])
def test_face_frames_reproduce_the_builtin(variant, shape, builtin_map, artifacts_dir):
    """(a) sphere (h < 0): OpenGL map == built-in with the same map; (b) rectangle (h > 0):
    OpenGL map == built-in with green inverted. tangents="auto" gives the same (these shapes
    carry no tangent attributes), and the built-in with the *other* map does differ."""
    import mitsuba as mi

    gl = _normal_map("opengl")
    same, other = (gl, encoding.flip_green(gl)) if builtin_map == "opengl" else \
        (encoding.flip_green(gl), gl)
    size = 24 if variant != "scalar_rgb" else 12
    shape_d = {"type": shape}
    ours = _render(mi, _scene(mi, shape_d, _ours(mi, gl, tangents="face"), size=size))
    _assert_same(ours, _render(mi, _scene(mi, shape_d, _builtin(mi, same), size=size)),
                 f"{shape} vs built-in", artifacts_dir)
    _assert_same(_render(mi, _scene(mi, shape_d, _ours(mi, gl), size=size)), ours,
                 f"{shape} auto vs face")
    _assert_different(ours, _render(mi, _scene(mi, shape_d, _builtin(mi, other), size=size)),
                      f"{shape} vs built-in with the other map")


@pytest.mark.parametrize("flip, shadow", [(False, True), (True, False), (False, False)])
def test_mitsuba_options_have_mitsubas_meaning(llvm, flip, shadow):
    """flip_invalid_normals / use_shadowing_function switched like the built-in's give the
    built-in's image (sphere, OpenGL map, grazing views included), and they matter."""
    import mitsuba as mi

    gl = _normal_map()
    opts = {"flip_invalid_normals": flip, "use_shadowing_function": shadow}
    ours = _render(mi, _scene(mi, {"type": "sphere"}, _ours(mi, gl, **opts)))
    _assert_same(ours, _render(mi, _scene(mi, {"type": "sphere"}, _builtin(mi, gl, **opts))),
                 f"sphere flip={flip} shadow={shadow}")
    _assert_different(ours, _render(mi, _scene(mi, {"type": "sphere"}, _ours(mi, gl))),
                      "options vs defaults")


@pytest.mark.parametrize("shape, tangent_mode", [("sphere", "face"), ("rectangle", "auto")])
def test_directx_map_with_directx_convention_equals_opengl(llvm, shape, tangent_mode):
    """(c) the DirectX twin of a map (green flipped) with convention="directx" renders like
    the OpenGL map with convention="opengl"; with the conventions swapped it does not."""
    import mitsuba as mi

    gl = _normal_map("opengl")
    dx = _normal_map("directx")
    np.testing.assert_allclose(dx, encoding.flip_green(gl), atol=TOL.f32)
    ref = _render(mi, _scene(mi, {"type": shape}, _ours(mi, gl, tangents=tangent_mode)))
    got = _render(mi, _scene(mi, {"type": shape},
                             _ours(mi, dx, convention="directx", tangents=tangent_mode)))
    _assert_same(got, ref, f"{shape} directx vs opengl")
    wrong = _render(mi, _scene(mi, {"type": shape}, _ours(mi, dx, tangents=tangent_mode)))
    _assert_different(wrong, ref, f"{shape} directx map read as opengl")


# ---------------------------------------------------------------------------------------
# (a), (b) on meshes from files: OBJ authored v-up, PLY with v up the picture
# ---------------------------------------------------------------------------------------
def _warped_uv(x, y):
    """u along +x, v along +y (up the picture), not affine: per-face tangents turn from face
    to face, as on real meshes."""
    a, b = (x + 1.6) / 3.2, (y + 1.6) / 3.2
    return a + 0.15 * np.sin(np.pi * b), b + 0.15 * np.sin(np.pi * a)


def _v_up_patch():
    """A curved patch larger than the view, with :func:`_warped_uv` (v up the picture)."""
    return _grid(-1.6, 1.6, -1.6, 1.6, 8, _warped_uv, _bowl)


@pytest.mark.parametrize("fmt, builtin_map", [("obj", "opengl"), ("ply", "directx")])
def test_mesh_files_reproduce_the_builtin(llvm, tmp_path, fmt, builtin_map):
    """(a) an OBJ authored v-up (Mitsuba's loader flips v: h < 0): OpenGL map == built-in
    with the same map; (b) a PLY whose v runs up the picture (loaded as is: h > 0): == the
    built-in with green inverted. Per-face frames (the files carry no tangents)."""
    import mitsuba as mi

    mesh = _v_up_patch()
    path = tmp_path / f"patch.{fmt}"
    (meshes.write_obj if fmt == "obj" else meshes.write_ply)(path, mesh)
    gl = _normal_map()
    builtin = gl if builtin_map == "opengl" else encoding.flip_green(gl)
    shape = {"type": fmt, "filename": str(path)}
    ours = _render(mi, _scene(mi, shape, _ours(mi, gl)))
    _assert_same(ours, _render(mi, _scene(mi, shape, _builtin(mi, builtin))), f"{fmt} patch")
    _assert_different(ours, _render(mi, _scene(mi, shape, _builtin(mi, encoding.flip_green(
        builtin)))), f"{fmt} patch, built-in with the other map")


# ---------------------------------------------------------------------------------------
# (d) mirrored UV islands
# ---------------------------------------------------------------------------------------
def _mirrored_plane(mirrored: bool):
    """Plane [-1, 1]^2, split at x = 0; v = (1 - y) / 2 (the picture upright on screen).

    mirrored: left half u = x + 1, right half u = 1 - x (the right half shows the left half's
    texture mirrored, like Khronos' NormalTangentMirrorTest). Not mirrored: u = (x + 1) / 2
    over the whole plane, for a texture twice as wide holding [map | mirrored map].
    """
    v = lambda y: (1.0 - y) / 2.0  # noqa: E731
    if mirrored:
        left = _grid(-1, 0, -1, 1, 4, lambda x, y: (x + 1.0, v(y)))
        right = _grid(0, 1, -1, 1, 4, lambda x, y: (1.0 - x, v(y)))
    else:
        left = _grid(-1, 0, -1, 1, 4, lambda x, y: ((x + 1.0) / 2.0, v(y)))
        right = _grid(0, 1, -1, 1, 4, lambda x, y: ((x + 1.0) / 2.0, v(y)))
    return _merge(left, right)


def _top_view(mi):
    """Orthographic view of x, y in [-0.9, 0.9] from +z (the plane's borders out of view)."""
    T = mi.ScalarTransform4f
    return {"type": "orthographic",
            "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])
            @ T().scale([0.9, 0.9, 1.0])}


_SEAM_COLUMNS = slice(15, 17)  # the two pixel columns (of 32) touching x = 0


@pytest.mark.parametrize("tangent_mode", ["face", "auto"])
def test_mirrored_uv_islands_shade_like_unmirrored_ones(llvm, tangent_mode, artifacts_dir):
    """(d) the plane with a mirrored right half renders like the plane authored without
    mirroring (its texture holds the mirrored relief), away from the seam's filter footprint;
    the built-in renders the left halves alike but the mirrored half visibly wrong.

    Point light only: each pixel is then a deterministic function of the shading point, so
    the two planes' different (rotated) local frames cannot change the Monte Carlo samples.
    """
    import mitsuba as mi

    gl = _normal_map()
    wide = np.concatenate([gl, _mirror_u(gl)], axis=1)

    def image(plugin, mirrored):
        mesh = _mirrored_plane(mirrored)
        if tangent_mode == "auto" and plugin is _ours:
            shape = _with_tangents(mesh)[0]
        else:
            shape = meshes.to_mitsuba(mesh)
        bsdf = plugin(mi, gl if mirrored else wide,
                      **({"tangents": tangent_mode} if plugin is _ours else {}))
        d = _scene(mi, shape, bsdf, size=32, env=False, camera=_top_view(mi),
                   light=(0.8, 1.2, 1.5))
        img = _render(mi, d)
        return np.delete(img, np.r_[_SEAM_COLUMNS], axis=1)

    ours = image(_ours, True)
    _assert_same(ours, image(_ours, False), f"mirrored plane {tangent_mode}", artifacts_dir)
    builtin_mirrored, builtin_plain = image(_builtin, True), image(_builtin, False)
    half = builtin_plain.shape[1] // 2
    _assert_same(builtin_mirrored[:, :half], builtin_plain[:, :half], "built-in, left halves")
    _assert_different(builtin_mirrored[:, half:], builtin_plain[:, half:],
                      "built-in, mirrored half")


# ---------------------------------------------------------------------------------------
# vertex tangents
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("tsign", [1.0, -1.0])
def test_vertex_tangents_are_read_as_documented(llvm, tsign):
    """On a mesh with arbitrary (not in-plane, not unit) constant vertex_tangent and a
    vertex_tsign, eval with a constant texel and a diffuse nested BSDF is
    ``rho / pi * dot(wo, n')`` with ``n' = normalize(x T + y_B tsign cross(N, T) + z N)``,
    ``T = GS(tangent)``, ``y_B = -y`` (OpenGL): the attribute, its sign and its
    Gram-Schmidt are used exactly; with tangents="face" the per-face frame is used instead."""
    import mitsuba as mi

    rng = np.random.default_rng(3)
    mesh = _grid(-1, 1, -1, 1, 2, lambda x, y: ((x + 1) / 2, (1 - y) / 2), _bowl)
    attr = np.tile([0.6, 0.8, 0.5], (mesh.vertex_count, 1))  # constant: interpolation exact
    texel = np.array([0.8, 0.3, 0.8])
    shape = meshes.to_mitsuba(mesh, attr, np.full(mesh.vertex_count, tsign))
    rho = 0.5
    results = {}
    for mode in ("auto", "face"):
        shape.set_bsdf(mi.load_dict({
            "type": "tangentnormalmap", "tangents": mode, "flip_invalid_normals": False,
            "use_shadowing_function": False, "bsdf": {"type": "diffuse", "reflectance": rho},
            "normalmap": {"type": "rgb", "value": texel.tolist()}}))
        scene = mi.load_dict({"type": "scene", "shape": shape})
        n_rays = 400
        origin = np.concatenate([rng.uniform(-0.8, 0.8, (n_rays, 2)), np.full((n_rays, 1), 3.0)], 1)
        target = np.concatenate([rng.uniform(-0.5, 0.5, (n_rays, 2)), np.zeros((n_rays, 1))], 1)
        d = target - origin
        ray = mi.Ray3f(mi.Point3f(origin.T), mi.Vector3f((d / np.linalg.norm(d, axis=1,
                                                                          keepdims=True)).T))
        si = scene.ray_intersect(ray)
        wo_world = np.tile([0.3, -0.2, 0.93], (n_rays, 1)) / np.linalg.norm([0.3, -0.2, 0.93])
        wo = si.to_local(mi.Vector3f(wo_world.T))
        value = np.array(si.bsdf().eval(mi.BSDFContext(), si, wo, si.is_valid()))[0]
        frame = [np.array(a).T for a in (si.sh_frame.s, si.sh_frame.t, si.sh_frame.n)]
        dp_dv = np.array(si.dp_dv).T
        assert np.all(np.array(si.is_valid()))
        results[mode] = (value, frame, dp_dv, np.array(si.wi).T, np.array(wo).T)
    x, y, z = texel * 2 - 1
    for mode, (value, (s, t, n), dp_dv, wi_local, wo_local) in results.items():
        if mode == "auto":
            T = attr[:1] - n * np.sum(attr[:1] * n, 1, keepdims=True)
            T /= np.linalg.norm(T, axis=1, keepdims=True)
            w = tsign
        else:
            T, w = s, np.sign(np.sum(t * dp_dv, 1, keepdims=True))
        normal = x * T + (-y) * w * np.cross(n, T) + z * n
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        cos_o = np.sum(wo_world * normal, 1)
        wi_world = wi_local[:, :1] * s + wi_local[:, 1:2] * t + wi_local[:, 2:] * n
        ok = (np.sum(wi_world * normal, 1) > 0) & (cos_o > 0) & (wo_local[:, 2] > 0)
        want = np.where(ok, rho / np.pi * cos_o, 0.0)
        assert ok.sum() > 100
        np.testing.assert_allclose(value, want, atol=TOL.perturb_f32, err_msg=mode)
    assert np.abs(results["auto"][0] - results["face"][0]).max() > TOL.tnm_different


def test_flat_mesh_vertex_tangents_equal_face_frames(llvm):
    """On a flat grid with affine UVs the MikkTSpace tangents are the per-face frames, so
    "auto" renders like "face" (the attribute path adds nothing but its lookup)."""
    import mitsuba as mi

    mesh = _grid(-1.6, 1.6, -1.6, 1.6, 6, lambda x, y: ((x + 1.6) / 3.2, (1.6 - y) / 3.2))
    gl = _normal_map()
    auto = _render(mi, _scene(mi, _with_tangents(mesh)[0], _ours(mi, gl)))
    face = _render(mi, _scene(mi, _with_tangents(mesh)[0], _ours(mi, gl, tangents="face")))
    _assert_same(auto, face, "flat mesh auto vs face")


def _rigid(angle_deg=50.0):
    """A rotation about a tilted axis (Rodrigues, float64) and a translation: ``(R, b)``."""
    axis = _unit(np.array([0.3, 1.0, 0.4]))
    a = np.radians(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k, np.array([0.3, -0.2, 0.5])


def _moved_view(mi, rotation, shift):
    """The default camera and light of :func:`_scene` moved by ``x -> R x + b``."""
    move = lambda p: (rotation @ np.asarray(p, np.float64) + shift).tolist()  # noqa: E731
    camera = {"type": "perspective", "fov": 45.0, "to_world": mi.ScalarTransform4f().look_at(
        origin=move([0.4, 0.3, 3.2]), target=move([0, 0, 0]),
        up=(rotation @ np.array([0.0, 1.0, 0.0])).tolist())}
    return camera, tuple(move([1.5, 1.8, 3.0]))


def test_rigid_motion_with_transformed_tangents_renders_the_same(llvm):
    """Moving mesh (positions and tangents), camera and light by one rigid motion leaves the
    image unchanged: vertex tangents are used in the space of the positions, with the curved
    mesh's non-planar MikkTSpace frames (auto differs from face there). Point light only, so
    that no sample direction is drawn in world coordinates."""
    import mitsuba as mi

    mesh = _v_up_patch()
    gl = _normal_map()
    shape, split, t, w = _with_tangents(mesh)
    here = _render(mi, _scene(mi, shape, _ours(mi, gl), env=False))
    rotation, shift = _rigid()
    moved_mesh = meshes.TriMesh(split.positions @ rotation.T + shift, split.faces, split.uvs)
    moved = meshes.to_mitsuba(moved_mesh, t @ rotation.T, w)
    camera, light = _moved_view(mi, rotation, shift)
    there = _render(mi, _scene(mi, moved, _ours(mi, gl), camera=camera, light=light, env=False))
    _assert_same(there, here, "rigidly moved mesh")
    face = _render(mi, _scene(mi, _with_tangents(mesh)[0], _ours(mi, gl, tangents="face"),
                              env=False))
    _assert_different(here, face, "curved mesh, vertex vs face tangents")


def test_ply_to_world_needs_transformed_tangents(llvm, tmp_path):
    """A PLY with tangents loaded with a rotating to_world: Mitsuba bakes the transform into
    positions and normals but not into vertex_tangent (the documented caveat), so it renders
    unlike the same mesh written in place; setting vertex_tangent to M t through mi.traverse,
    as the docstring says, makes the two identical."""
    import mitsuba as mi

    mesh = _v_up_patch()
    _, split, t, w = _with_tangents(mesh)
    path = tmp_path / "patch.ply"
    meshes.write_ply(path, split, t, w)
    rotation, shift = _rigid(angle_deg=70.0)
    to_world = np.eye(4)
    to_world[:3, :3], to_world[:3, 3] = rotation, shift
    gl = _normal_map()
    placed = meshes.TriMesh(split.positions @ rotation.T + shift, split.faces, split.uvs)
    camera, light = _moved_view(mi, rotation, shift)
    want = _render(mi, _scene(mi, meshes.to_mitsuba(placed, t @ rotation.T, w), _ours(mi, gl),
                              camera=camera, light=light, env=False))
    ply = {"type": "ply", "filename": str(path), "to_world": mi.ScalarTransform4f(to_world)}
    scene = mi.load_dict(_scene(mi, ply, _ours(mi, gl), camera=camera, light=light, env=False))
    as_loaded = np.array(mi.render(scene, seed=1), dtype=np.float64)
    _assert_different(as_loaded, want, "PLY with untransformed tangents")
    params = mi.traverse(scene)
    tangent = np.array(params["shape.vertex_tangent"]).reshape(-1, 3)
    params["shape.vertex_tangent"] = type(params["shape.vertex_tangent"])(
        (tangent @ rotation.T).ravel().astype(np.float32))
    params.update()
    fixed = np.array(mi.render(scene, seed=1), dtype=np.float64)
    _assert_same(fixed, want, "PLY with tangents transformed through mi.traverse")


# ---------------------------------------------------------------------------------------
# to_uv
# ---------------------------------------------------------------------------------------
def test_to_uv_mirror_is_followed(llvm):
    """A texture mirrored in u by its to_uv renders like the mirrored relief stored in the
    file (columns reversed, red inverted) with no to_uv; tiling (a positive scale) needs
    nothing: a 2x2-tiled map equals a file holding the map twice in each direction."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    gl = _normal_map()
    shape = {"type": "rectangle"}
    mirrored = {"type": "tangentnormalmap", "bsdf": _NESTED, "normalmap": _texture(
        mi, gl, to_uv=T().translate([1.0, 0.0, 0.0]) @ T().scale([-1.0, 1.0, 1.0]))}
    got = _render(mi, _scene(mi, shape, mirrored))
    _assert_same(got, _render(mi, _scene(mi, shape, _ours(mi, _mirror_u(gl)))), "to_uv mirror")
    tiled = {"type": "tangentnormalmap", "bsdf": _NESTED,
             "normalmap": _texture(mi, gl, to_uv=T().scale([2.0, 2.0, 1.0]))}
    _assert_same(_render(mi, _scene(mi, shape, tiled)),
                 _render(mi, _scene(mi, shape, _ours(mi, np.tile(gl, (2, 2, 1))))), "tiling")


def test_to_uv_rotation_is_rejected_at_load_and_on_update(llvm):
    """A rotated texture cannot be followed by an orthonormal frame: loading raises, naming
    normalmap.to_uv; an update through mi.traverse to a rotation raises the same ValueError."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    d = {"type": "tangentnormalmap", "bsdf": _NESTED,
         "normalmap": _texture(mi, _normal_map(), to_uv=T().rotate([0, 0, 1], 30.0))}
    with pytest.raises(RuntimeError, match=r"tangentnormalmap: normalmap.to_uv has the linear "
                                           r"part .*; accepted: translations and"):
        mi.load_dict(d)
    bsdf = mi.load_dict(_ours(mi, _normal_map()))
    params = mi.traverse(bsdf)
    params["normalmap.to_uv"] = mi.ScalarAffineTransform3f(
        mi.ScalarMatrix3f([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match=r"normalmap.to_uv has the linear part"):
        params.update()


# ---------------------------------------------------------------------------------------
# parameters, traversal, gradients
# ---------------------------------------------------------------------------------------
def test_traverse_exposes_texels_strength_and_nested(variant):
    """mi.traverse lists normalmap.data (differentiable, discontinuous), strength and the
    nested BSDF's parameters; flags and components are the nested BSDF's."""
    import mitsuba as mi

    bsdf = mi.load_dict(_ours(mi, _normal_map(), strength=0.5))
    params = mi.traverse(bsdf)
    for key in ("normalmap.data", "strength", "nested_bsdf.alpha"):
        assert key in params.keys(), key
    assert params.flags("normalmap.data") & mi.ParamFlags.Discontinuous
    assert params["strength"][0] == 0.5
    nested = mi.load_dict(_NESTED)
    assert bsdf.flags() == nested.flags()
    assert bsdf.component_count() == nested.component_count()
    assert all(bsdf.flags(i) == nested.flags(i) for i in range(nested.component_count()))


def test_strength_update_changes_the_picture_like_a_rescaled_map(llvm):
    """strength set through mi.traverse renders like a map whose decoded x, y were scaled and
    renormalised offline (encoding.decode_normals' strength; nearest texel lookups), and 0
    renders the surface without a normal map."""
    import mitsuba as mi

    gl = _normal_map()
    nearest = {"type": "sphere"}

    def bsdf(rgb):  # nearest lookups: scaling per texel and after the lookup then agree
        return dict(_ours(mi, rgb), normalmap=_texture(mi, rgb, filter_type="nearest"))

    scene = mi.load_dict(_scene(mi, nearest, bsdf(gl)))
    params = mi.traverse(scene)
    for strength in (0.4, 0.0):
        params["shape.bsdf.strength"] = strength
        params.update()
        got = np.array(mi.render(scene, seed=1), dtype=np.float64)
        decoded = encoding.decode_normals(gl, "opengl", strength)
        offline = np.clip(decoded * 0.5 + 0.5, 0, 1).astype(np.float32)
        want = _render(mi, _scene(mi, nearest, bsdf(offline)))
        _assert_same(got, want, f"strength {strength}")
    flat = _render(mi, _scene(mi, nearest, _NESTED))
    _assert_same(got, flat, "strength 0 vs no normal map")


def _gradient_scene(mi, shape=None):
    # Direct light from a point light only: the image is then a smooth function of the
    # parameters at fixed samples. (BSDF-sampled directions move with the perturbed frame:
    # a fixed-seed difference of light reaching along them, from an environment or from
    # other parts of a curved mesh, is not the derivative of the expectation, which AD is.)
    d = _scene(mi, shape or {"type": "rectangle"}, _ours(mi, _normal_map(), strength=0.8),
               size=16, spp=4, env=False)
    d["integrator"] = {"type": "prb", "max_depth": 2}
    return mi.load_dict(d)


@pytest.mark.parametrize("source", ["face", "vertex"])
def test_strength_gradient_matches_finite_differences(llvm, source):
    """d(mean image)/d strength by prb's AD == central difference (per-face frames on the
    rectangle, vertex tangents on a curved mesh); the FD renders reuse AD's seed_grad."""
    import drjit as dr
    import mitsuba as mi

    shape = None if source == "face" else _with_tangents(_v_up_patch())[0]
    scene = _gradient_scene(mi, shape)
    params = mi.traverse(scene)
    key, s0, h = "shape.bsdf.strength", 0.8, TOL.tnm_fd_step

    def mean_image(v):
        params[key] = v
        params.update()
        return float(dr.mean(mi.render(scene, params, seed=7), axis=None).array[0])

    fd = (mean_image(s0 + h) - mean_image(s0 - h)) / (2 * h)
    params[key] = s0
    dr.enable_grad(params[key])
    params.update()
    dr.backward(dr.mean(mi.render(scene, params, seed=3, seed_grad=7), axis=None))
    ad = float(dr.grad(params[key])[0][0])
    print(f"strength ({source}): AD {ad:.6g}, FD {fd:.6g}")
    assert abs(fd) > 1e-4
    assert abs(ad - fd) <= TOL.tnm_fd_gradient * abs(fd), (ad, fd)


def test_texel_gradient_matches_finite_differences(llvm):
    """d(mean image)/d(texels) along a random direction of the whole texel array by AD ==
    the central difference along it; the gradient is not zero in every channel."""
    import drjit as dr
    import mitsuba as mi

    scene = _gradient_scene(mi)
    params = mi.traverse(scene)
    key = "shape.bsdf.normalmap.data"
    base = np.array(params[key])
    direction = np.random.default_rng(4).normal(size=base.shape).astype(np.float32)
    h = TOL.tnm_fd_step_texel

    def mean_image(delta):
        params[key] = mi.TensorXf(base + delta * direction)
        params.update()
        return float(dr.mean(mi.render(scene, params, seed=7), axis=None).array[0])

    fd = (mean_image(h) - mean_image(-h)) / (2 * h)
    params[key] = mi.TensorXf(base)
    dr.enable_grad(params[key])
    params.update()
    dr.backward(dr.mean(mi.render(scene, params, seed=3, seed_grad=7), axis=None))
    grad = np.array(dr.grad(params[key]))
    ad = float(np.sum(grad * direction))
    print(f"texels: AD {ad:.6g}, FD {fd:.6g}")
    assert all(np.abs(grad[..., c]).max() > 0 for c in range(3))
    assert abs(fd) > 1e-5
    assert abs(ad - fd) <= TOL.tnm_fd_gradient * abs(fd), (ad, fd)


# ---------------------------------------------------------------------------------------
# eval / sample / pdf: consistency and stability
# ---------------------------------------------------------------------------------------
#: Texels that break a naive implementation: zero vector, in the tangent plane, along +-s,
#: along +-t, pointing down, flat, extreme corners.
SPECIAL_TEXELS = [(0.5, 0.5, 0.5), (1.0, 0.5, 0.5), (0.0, 0.5, 0.5), (0.5, 1.0, 0.5),
                  (0.5, 0.0, 0.5), (0.5, 0.5, 0.0), (0.5, 0.5, 1.0), (1.0, 1.0, 0.5),
                  (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.9, 0.5, 0.5000001)]


def _batch_interactions(mi, dr, rng, n):
    """n interactions with random shading frames, grazing/back-facing wi, texel uv and
    random (also zero) dp_du / dp_dv; returns (si, wo local)."""
    nn = _unit(rng.normal(size=(n, 3)))
    s = _unit(np.cross(nn, rng.normal(size=(n, 3))))
    t = np.cross(nn, s)
    wi = _unit(rng.normal(size=(n, 3)))
    wi[: n // 8, 2] = 0.0                      # grazing
    wi[n // 8: n // 4, 2] = -np.abs(wi[n // 8: n // 4, 2])  # back-facing
    wo = _unit(rng.normal(size=(n, 3)))
    wo[n // 4: n // 4 + n // 8, 2] = 0.0
    dp = rng.normal(size=(2, n, 3))
    dp[:, : n // 10] = 0.0
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(mi.Vector3f(s.T), mi.Vector3f(t.T), mi.Vector3f(nn.T))
    si.n = mi.Vector3f(nn.T)
    si.wi = mi.Vector3f(_unit(wi).T)
    si.dp_du, si.dp_dv = mi.Vector3f(dp[0].T), mi.Vector3f(dp[1].T)
    k = len(SPECIAL_TEXELS)
    si.uv = mi.Point2f(((np.arange(n) % k + 0.5) / k).astype(np.float32), np.full(n, 0.5))
    return si, mi.Vector3f(_unit(wo).T)


@pytest.mark.parametrize("flip, shadow, strength", [(True, True, 1.0), (False, True, -3.0)])
def test_finite_for_degenerate_texels_frames_and_directions(llvm, flip, shadow, strength):
    """eval, pdf, eval_pdf and sample (values, pdfs, directions, weights) and the AD gradients
    w.r.t. texels and strength are finite for the special texels (nearest lookup), random
    frames, zero dp_du/dp_dv, grazing and back-facing wi and wo; values and pdfs are >= 0."""
    import drjit as dr
    import mitsuba as mi

    texels = np.array(SPECIAL_TEXELS, np.float32)[None]
    bsdf = mi.load_dict({"type": "tangentnormalmap", "bsdf": _NESTED, "strength": strength,
                         "flip_invalid_normals": flip, "use_shadowing_function": shadow,
                         "normalmap": _texture(mi, texels, filter_type="nearest")})
    params = mi.traverse(bsdf)
    for key in ("normalmap.data", "strength"):
        dr.enable_grad(params[key])
    params.update()
    rng = np.random.default_rng(12)
    si, wo = _batch_interactions(mi, dr, rng, 1100)
    ctx = mi.BSDFContext()
    n = dr.width(wo)
    u1 = mi.Float(rng.random(n).astype(np.float32))
    u2 = mi.Point2f(rng.random((2, n)).astype(np.float32))
    value, pdf = bsdf.eval_pdf(ctx, si, wo)
    bs, weight = bsdf.sample(ctx, si, u1, u2)
    outputs = [bsdf.eval(ctx, si, wo), bsdf.pdf(ctx, si, wo), value, pdf, bs.wo, bs.pdf, weight]
    for x in outputs:
        assert np.all(np.isfinite(np.array(x))), x
    for x in (value, pdf, bs.pdf, weight):
        assert np.all(np.array(x) >= 0)
    dr.backward(dr.sum(value + weight + bsdf.eval(ctx, si, wo), axis=None)
                + dr.sum(pdf + bs.pdf + bsdf.pdf(ctx, si, wo), axis=None))
    for key in ("normalmap.data", "strength"):
        assert np.all(np.isfinite(np.array(dr.grad(params[key])))), key


def test_finite_on_a_mesh_with_degenerate_tangent_attributes(llvm):
    """tangents="auto" with vertex tangents that are zero, parallel to the normal or huge,
    and signs of 0: finite eval/sample/pdf, the per-face fallback where the tangent has no
    in-plane part."""
    import mitsuba as mi

    mesh = _grid(-1, 1, -1, 1, 3, lambda x, y: ((x + 1) / 2, (1 - y) / 2))
    rng = np.random.default_rng(13)
    nv = mesh.vertex_count
    choices = np.array([[0, 0, 0], [0, 0, 1], [0, 0, -5], [3e30, 0, 1e30], [1e-30, 0, 0]])
    shape = meshes.to_mitsuba(mesh)
    shape.add_attribute("vertex_tangent", 3,
                        mi.Float(choices[rng.integers(0, len(choices), nv)].ravel()))
    shape.add_attribute("vertex_tsign", 1, mi.Float(rng.choice([-1.0, 0.0, 1.0], nv)))
    shape.set_bsdf(mi.load_dict(_ours(mi, _normal_map())))
    scene = mi.load_dict({"type": "scene", "shape": shape})
    n = 1000
    origin = np.concatenate([rng.uniform(-0.95, 0.95, (n, 2)), np.full((n, 1), 2.0)], 1)
    ray = mi.Ray3f(mi.Point3f(origin.T), mi.Vector3f(_unit(rng.normal(size=(n, 3)) * 0.2
                                                            + [0, 0, -1]).T))
    si = scene.ray_intersect(ray)
    bsdf = si.bsdf()
    wo = mi.Vector3f(_unit(rng.normal(size=(n, 3))).T)
    ctx = mi.BSDFContext()
    active = si.is_valid()
    value, pdf = bsdf.eval_pdf(ctx, si, wo, active)
    bs, weight = bsdf.sample(ctx, si, mi.Float(rng.random(n)), mi.Point2f(rng.random((2, n))),
                             active)
    assert np.array(active).sum() > n // 2
    for x in (value, pdf, bs.wo, bs.pdf, weight, bsdf.pdf(ctx, si, wo, active)):
        assert np.all(np.isfinite(np.array(x))), x


_texel = st.one_of(st.sampled_from(SPECIAL_TEXELS),
                   st.tuples(*[st.floats(0.0, 1.0, allow_nan=False)] * 3))
_component = st.floats(-1.0, 1.0, allow_nan=False)
_direction = st.one_of(st.sampled_from([(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0),
                                        (1.0, 0.0, 1e-7), (0.6, 0.8, 0.0), (0.0, 0.6, -1e-7)]),
                       st.tuples(_component, _component, _component))
_unit_float = st.floats(0.0, 1.0 - 2**-24)


_SCALAR_BSDFS: dict = {}


def _scalar_bsdf(mi, flip, shadow):
    """One scalar_rgb plugin per option pair (texel and strength change through traverse)."""
    key = (mi.variant(), flip, shadow)
    if key not in _SCALAR_BSDFS:
        bsdf = mi.load_dict({"type": "tangentnormalmap", "bsdf": _NESTED,
                             "flip_invalid_normals": flip, "use_shadowing_function": shadow,
                             "normalmap": {"type": "rgb", "value": [0.5, 0.5, 1.0]}})
        _SCALAR_BSDFS[key] = (bsdf, mi.traverse(bsdf))
    return _SCALAR_BSDFS[key]


@settings(max_examples=200, deadline=None)
@given(texel=_texel, strength=st.one_of(st.sampled_from([0.0, 1.0, -1.0]),
                                        st.floats(-50.0, 50.0)),
       wi=_direction, wo=_direction, normal=_direction, dp_dv=_direction,
       flip=st.booleans(), shadow=st.booleans(),
       u=st.tuples(_unit_float, _unit_float, _unit_float))
# Found by hypothesis: a normal perpendicular to n (strength -1), dp_dv along n and a wi in the
# perturbed tangent plane made the nested roughplastic return a NaN direction from sample().
@example(texel=(0.5, 1.0, 0.5), strength=-1.0, wi=(0.0, 1.4e-45, 1.0), wo=(0.0, 0.0, 1.0),
         normal=(0.0, 0.0, 1.0), dp_dv=(0.0, 0.0, 1.0), flip=False, shadow=False,
         u=(0.0, 0.0, 0.0))
def test_finite_for_any_input(texel, strength, wi, wo, normal, dp_dv, flip, shadow, u):
    """Property test (scalar_rgb): for any texel (constant texture), strength, frame, dp_dv
    and directions, eval/pdf/eval_pdf/sample are finite and values and pdfs >= 0."""
    use_variant("scalar_rgb")
    import drjit as dr
    import mitsuba as mi

    import mi_normalmap

    mi_normalmap.register()

    def unit(v, default=(0.0, 0.0, 1.0)):
        v = np.asarray(v, np.float64)
        return mi.Vector3f(*(v / np.linalg.norm(v) if np.linalg.norm(v) > 1e-6 else default))

    bsdf, params = _scalar_bsdf(mi, flip, shadow)
    params["normalmap.value"] = mi.Color3f(*texel)
    params["strength"] = strength
    params.update()
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.sh_frame = mi.Frame3f(unit(normal))
    si.dp_du = si.sh_frame.s
    si.dp_dv = mi.Vector3f(*dp_dv)
    si.wi = unit(wi)
    assert_bsdf_outputs_finite(bsdf, si, unit(wo), u)


def test_sample_weight_pdf_and_eval_agree(variant):
    """For sampled directions: weight * pdf(wo) == eval(wo) (the shadowing term is in both
    the weight and eval, not in pdf) and bs.pdf == pdf(wo); wo is in the unperturbed frame."""
    import drjit as dr
    import mitsuba as mi

    bsdf = mi.load_dict(_ours(mi, _normal_map()))
    rng = np.random.default_rng(14)
    ctx = mi.BSDFContext()
    count = 400 if dr.is_jit_v(mi.Float) else 40
    checked = 0
    for k in range(1 if dr.is_jit_v(mi.Float) else count):
        n = count if dr.is_jit_v(mi.Float) else 1
        si = dr.zeros(mi.SurfaceInteraction3f, n) if n > 1 else dr.zeros(mi.SurfaceInteraction3f)
        wi = _unit(rng.normal(size=(n, 3)) * 0.5 + [0, 0, 1]).astype(np.float32)
        uv = rng.random((n, 2)).astype(np.float32)
        u = rng.random((n, 3)).astype(np.float32)
        if n > 1:
            si.wi, si.uv = mi.Vector3f(wi.T), mi.Point2f(uv.T)
            u1, u2 = mi.Float(u[:, 0]), mi.Point2f(u[:, 1:].T)
        else:
            si.wi, si.uv = mi.Vector3f(*wi[0]), mi.Point2f(*uv[0])
            u1, u2 = float(u[0, 0]), mi.Point2f(*u[0, 1:])
        si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
        si.dp_du, si.dp_dv = mi.Vector3f(1, 0, 0), mi.Vector3f(0, -1, 0)
        bs, weight = bsdf.sample(ctx, si, u1, u2)
        value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
        weight, value = (np.atleast_2d(np.array(x).T) for x in (weight, value))  # (n, 3)
        pdf, bs_pdf = np.array(pdf).ravel(), np.array(bs.pdf).ravel()
        ok = (bs_pdf > 0) & (pdf > 0)
        checked += ok.sum()
        np.testing.assert_allclose(bs_pdf[ok], pdf[ok], rtol=TOL.tnm_sample_consistency)
        np.testing.assert_allclose((weight * pdf[:, None])[ok], value[ok],
                                   rtol=TOL.tnm_sample_consistency, atol=1e-7)
        np.testing.assert_allclose(np.array(bsdf.pdf(ctx, si, bs.wo)).ravel(), pdf,
                                   rtol=TOL.f32)
    assert checked > count // 2


# ---------------------------------------------------------------------------------------
# properties and documentation
# ---------------------------------------------------------------------------------------
BAD = [
    ({"convention": "OpenGL"}, r"convention='OpenGL' is not accepted; accepted: 'opengl', "
                               r"'directx'"),
    ({"convention": 1.0}, r"convention=1\.0 is not accepted"),
    ({"tangents": "vertex"}, r"tangents='vertex' is not accepted; accepted: 'auto', 'face'"),
    ({"strength": float("nan")}, r"strength=nan is not accepted; accepted: a finite float"),
    ({"strength": "2"}, r"strength='2' is not accepted"),
    ({"flip_invalid_normals": "yes"}, r"flip_invalid_normals='yes' is not accepted; "
                                      r"accepted: true or false"),
    ({"use_shadowing_function": 1}, r"use_shadowing_function=1 is not accepted"),
    ({"normalmap": None}, r"normalmap is missing; accepted: a texture"),
    ({"normalmap": 0.5}, r"normalmap=0\.5 is not accepted; accepted: a texture"),
    ({"bsdf": None}, r"needs exactly one nested BSDF; got 0 \(none\)"),
    ({"second": {"type": "diffuse"}}, r"needs exactly one nested BSDF; got 2 \(bsdf, second\)"),
]


@pytest.mark.parametrize("change, message", BAD, ids=[str(b[0]) for b in BAD])
def test_bad_properties_are_rejected(variant, change, message):
    """Each bad property raises ValueError naming the property, the value and what is
    accepted (through mi.load_dict: a RuntimeError carrying the same line)."""
    import mitsuba as mi

    d = _ours(mi, _normal_map())
    for key, value in change.items():
        if value is None:
            del d[key]
        else:
            d[key] = value
    with pytest.raises(RuntimeError, match=message):
        mi.load_dict(d)


def test_bad_property_direct_construction_is_a_value_error(llvm):
    """Constructed from Properties directly, the error is the ValueError itself."""
    import mitsuba as mi

    from mi_normalmap.plugins import tangentnormalmap

    props = mi.Properties("tangentnormalmap")
    props["normalmap"] = mi.load_dict(_texture(mi, _normal_map()))
    props["bsdf"] = mi.load_dict(_NESTED)
    props["tangents"] = "smooth"
    with pytest.raises(ValueError, match=r"tangents='smooth' is not accepted"):
        tangentnormalmap.plugin_class()(props)


def test_docstring_is_the_user_documentation(llvm, tmp_path):
    """The class docstring (== the module's) lists every parameter with its default, and its
    XML and dict examples load and build the documented plugin."""
    import mitsuba as mi

    from mi_normalmap.plugins import tangentnormalmap

    doc = tangentnormalmap.plugin_class().__doc__
    assert doc == tangentnormalmap.__doc__
    for name, default in [("normalmap", r"\(required\)"), ("convention", "``opengl``"),
                          ("strength", "1"), ("tangents", "``auto``"),
                          ("flip_invalid_normals", "true"), ("use_shadowing_function", "true")]:
        assert re.search(rf"``{name}``\s+\S+\s+{default}\s", doc), name
    texture = tmp_path / "normal.exr"
    mi.Bitmap(_normal_map()).write(str(texture))
    example = re.search(r"\(``mi.load_dict``\)::\s*\n(.*?\n    \})", doc, re.S).group(1)
    d = ast.literal_eval(example.strip())
    d["normalmap"]["filename"] = str(texture)
    assert "TangentNormalMap[convention='opengl', tangents='auto'" in str(mi.load_dict(d))
    xml = re.search(r"(<bsdf type=\"tangentnormalmap\">.*?\n    </bsdf>)", doc, re.S).group(1)
    xml = re.sub(r'value="textures/[^"]+"', f'value="{texture.as_posix()}"', xml)
    xml = xml.replace('<bsdf type="tangentnormalmap">',
                      '<bsdf version="3.0.0" type="tangentnormalmap">', 1)
    assert "nested_bsdf=BlinnPhong[" in str(mi.load_string(xml))
