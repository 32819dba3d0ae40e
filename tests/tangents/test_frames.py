"""Parity of :mod:`mi_normalmap.tangents` with Mitsuba 3.9.1's own frames.

Mitsuba is asked for ``si.sh_frame`` by tracing rays against meshes (loaded from PLY with
``to_world``, ``flip_normals``, ``face_normals``, with and without UVs and vertex normals)
and against its analytic ``rectangle``, ``disk`` and ``sphere``; our functions get the hit's
face index and barycentrics (or ``si.uv``) and must give the same (s, t, n) to 1e-5.
"""
from __future__ import annotations


import numpy as np
import pytest

from tests.support import TOL, use_variant
from mi_normalmap import tangents as T

from tests.support import DATA
PARITY_VARIANTS = ["scalar_rgb", "llvm_ad_rgb"]


def _mesh(det_zero: bool):
    """The bumpy irregular height field of the MikkTSpace fixtures (x, y in [0, 1])."""
    d = np.load(DATA / "mikktspace_bumpy_irregular.npz")
    P, UV, F = d["positions"].copy(), d["uvs"].copy(), d["faces"]
    if det_zero:                          # a face whose UVs coincide: Mitsuba's det == 0 branch
        for f in (40, 41, 200):
            UV[F[f, 2]] = UV[F[f, 0]]
    return P, UV, F


def _to_world():
    import mitsuba as mi

    return (mi.ScalarTransform4f().translate([0.3, -0.2, 1.0])
            @ mi.ScalarTransform4f().rotate([1, 2, 3], 40)
            @ mi.ScalarTransform4f().scale([1.5, 0.7, 1.2]))


def _write_ply(path, P, UV, F, N):
    import mitsuba as mi

    m = mi.Mesh("m", len(P), len(F), has_vertex_normals=N is not None,
                has_vertex_texcoords=UV is not None)
    params = mi.traverse(m)
    def put(key, arr):                          # mi.Float is a Python float in scalar_rgb
        params[key] = type(params[key])(np.ascontiguousarray(arr).ravel())

    put("vertex_positions", P.astype(np.float32))
    put("faces", F.astype(np.uint32))
    if UV is not None:
        put("vertex_texcoords", UV.astype(np.float32))
    if N is not None:
        put("vertex_normals", N.astype(np.float32))
    params.update()
    m.write_ply(str(path))


def _trace(scene, origins, directions):
    """(prim_index, prim_uv, s, t, n, dp_dv, uv) of the hits, numpy, any variant."""
    import drjit as dr
    import mitsuba as mi

    def one(o, d):
        ray = mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d))
        pi = scene.ray_intersect_preliminary(ray)
        si = pi.compute_surface_interaction(ray)
        f = si.sh_frame
        out = []
        for v, k in ((pi.prim_index, 1), (pi.prim_uv, 2), (f.s, 3), (f.t, 3), (f.n, 3),
                     (si.dp_dv, 3), (si.uv, 2), (si.is_valid(), 1)):
            a = np.array(v, np.float64)
            out.append(a.T if a.ndim == 2 else a.reshape(-1, k))   # JIT: (k, N) -> (N, k)
        return out

    if dr.is_jit_v(mi.Float):
        cols = one(origins.T.astype(np.float32), directions.T.astype(np.float32))
    else:
        rows = [one(o, d) for o, d in zip(origins, directions)]
        cols = [np.concatenate([r[i] for r in rows]) for i in range(8)]
    valid = cols[7][:, 0] > 0
    assert valid.mean() > 0.9
    return [c[valid] for c in cols[:7]]


def _assert_frames_close(ours, theirs):
    for a, b, name in sorted(zip(ours, theirs, "stn"), key=lambda x: x[2] != "n"):
        err = np.abs(np.asarray(a, np.float64) - b).max()
        assert err <= TOL.sh_frame, f"{name}: max |diff| {err:.2e}"


MESH_CASES = [
    # uvs, normals ("given" / "generated" / "face"), to_world, flip, det_zero
    pytest.param(True, "given", False, False, False, id="uv-normals"),
    pytest.param(True, "generated", True, False, True, id="uv-generated-to_world-det0"),
    pytest.param(True, "face", True, True, False, id="uv-face_normals-to_world-flip"),
    pytest.param(False, "generated", False, True, False, id="no_uv-generated-flip"),
    pytest.param(False, "given", True, False, False, id="no_uv-normals-to_world"),
    pytest.param(False, "face", False, False, False, id="no_uv-face_normals"),
]


@pytest.mark.parametrize("variant_name", PARITY_VARIANTS)
@pytest.mark.parametrize("uvs,normals,to_world,flip,det_zero", MESH_CASES)
def test_mesh_frame_equals_mitsuba_sh_frame(variant_name, uvs, normals, to_world, flip,
                                            det_zero, tmp_path):
    """mitsuba_frame(face, barycentrics) equals si.sh_frame of Mitsuba's own intersections."""
    use_variant(variant_name)
    import mitsuba as mi

    P, UV, F = _mesh(det_zero)
    N = T.vertex_normals(P, F) if normals == "given" else None
    if normals == "given":                # perturb so that given != generated
        N = N + 0.2 * np.sin(7 * P)
        N /= np.linalg.norm(N, axis=1, keepdims=True)
    UV = UV if uvs else None
    path = tmp_path / "m.ply"
    _write_ply(path, P, UV, F, N)
    M = _to_world() if to_world else mi.ScalarTransform4f()
    scene = mi.load_dict({"type": "scene", "m": {
        "type": "ply", "filename": str(path), "to_world": M, "flip_normals": flip,
        "face_normals": normals == "face"}})
    rng = np.random.default_rng(7)
    xy = rng.uniform(0.05, 0.95, (48, 2))
    A = np.array(M.matrix, np.float64).reshape(4, 4)
    origins = np.c_[xy, np.full(len(xy), 3.0), np.ones(len(xy))] @ A.T
    direction = A[:3, :3] @ [0.0, 0.0, -1.0]
    dirs = np.tile(direction / np.linalg.norm(direction), (len(xy), 1))
    prim, bary, s, t, n, dp_dv, _ = _trace(scene, origins[:, :3], dirs)
    ours = T.mitsuba_frame(P, UV, F, N, prim[:, 0].astype(np.int64), bary, to_world=M,
                           flip_normals=flip, face_normals=normals == "face", backend="llvm")
    _assert_frames_close(ours, (s, t, n))


@pytest.mark.parametrize("variant_name", PARITY_VARIANTS)
def test_det_zero_faces_use_coordinate_system(variant_name, tmp_path):
    """Rays onto faces with det == 0 reproduce Mitsuba's coordinate_system(face n) branch."""
    use_variant(variant_name)
    import mitsuba as mi

    P, UV, F = _mesh(det_zero=True)
    path = tmp_path / "m.ply"
    _write_ply(path, P, UV, F, None)
    scene = mi.load_dict({"type": "scene", "m": {"type": "ply", "filename": str(path),
                                                 "face_normals": True}})
    faces = np.array([40, 41, 200])
    centre = P[F[faces]].mean(1)
    origins = centre + [0.0, 0.0, 3.0]
    prim, bary, s, t, n, _, _ = _trace(scene, origins, np.tile([0.0, 0, -1], (3, 1)))
    np.testing.assert_array_equal(prim[:, 0], faces)
    cs, _ = T.coordinate_system(n.astype(np.float32))
    np.testing.assert_allclose(s, cs, atol=TOL.sh_frame)      # n is the face normal here
    _assert_frames_close(T.mitsuba_frame(P, UV, F, None, faces, bary, face_normals=True,
                                         backend="llvm"), (s, t, n))


@pytest.mark.parametrize("variant_name", PARITY_VARIANTS)
@pytest.mark.parametrize("shape", T.SHAPES)
@pytest.mark.parametrize("flip", [False, True])
def test_shape_frame_equals_mitsuba_sh_frame(variant_name, shape, flip):
    """mitsuba_shape_frame(uv) equals si.sh_frame on rectangle, disk and sphere."""
    use_variant(variant_name)
    import mitsuba as mi

    # an orthogonal rotation: Mitsuba's disk and sphere do not support sheared transforms
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    M = (mi.ScalarTransform4f().translate([0.3, -0.2, 1])
         @ mi.ScalarTransform4f().rotate(axis.tolist(), 40)
         @ mi.ScalarTransform4f().scale(1.3 if shape == "sphere" else [1.5, 0.7, 1.2]))
    scene = mi.load_dict({"type": "scene", "s": {"type": shape, "to_world": M,
                                                 "flip_normals": flip}})
    rng = np.random.default_rng(3)
    A = np.array(M.matrix, np.float64).reshape(4, 4)
    local = np.c_[rng.uniform(-0.6, 0.6, (40, 2)), np.zeros(40)]
    target = (np.c_[local, np.ones(40)] @ A.T)[:, :3]
    dirs = rng.normal(size=(40, 3))
    dirs -= 4 * (A[:3, :3] @ [0, 0, 1.0])                 # towards the surface
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = target - 6 * dirs
    _, _, s, t, n, _, uv = _trace(scene, origins, dirs)
    ours = T.mitsuba_shape_frame(shape, uv, to_world=M, flip_normals=flip, backend="llvm")
    _assert_frames_close(ours, (s, t, n))


def test_corner_tangent_is_mitsuba_frame_at_the_corner(llvm, tmp_path):
    """corner_tangents(method='mitsuba') is Mitsuba's sh_frame.s at each corner, and its w is
    the sign of dot(cross(n, s), dp_dv) that Mitsuba reports at hits on that face."""
    import mitsuba as mi

    P, UV, F = _mesh(det_zero=False)
    out = T.corner_tangents(P, UV, F, None, "mitsuba")
    for k, b in enumerate(([0.0, 0.0], [1.0, 0.0], [0.0, 1.0])):
        s, _, _ = T.mitsuba_frame(P, UV, F, None, np.arange(len(F)), np.tile(b, (len(F), 1)))
        np.testing.assert_allclose(out[:, k, :3], s, atol=TOL.sh_frame)
    path = tmp_path / "m.ply"
    _write_ply(path, P, UV, F, None)
    scene = mi.load_dict({"type": "scene", "m": {"type": "ply", "filename": str(path)}})
    rng = np.random.default_rng(5)
    xy = rng.uniform(0.05, 0.95, (64, 2))
    prim, _, s, _, n, dp_dv, _ = _trace(scene, np.c_[xy, np.full(64, 3.0)],
                                        np.tile([0.0, 0, -1], (64, 1)))
    w_mitsuba = np.where((np.cross(n, s) * dp_dv).sum(1) < 0, -1.0, 1.0)
    np.testing.assert_array_equal(out[prim[:, 0].astype(int), 0, 3], w_mitsuba)
    assert (w_mitsuba == 1).mean() > 0.5


@pytest.mark.parametrize("variant_name", PARITY_VARIANTS)
def test_vertex_normals_equal_mitsubas_generated_normals(variant_name, tmp_path):
    """vertex_normals() equals the normals Mitsuba's PLY loader generates."""
    use_variant(variant_name)
    import mitsuba as mi

    P, UV, F = _mesh(det_zero=False)
    path = tmp_path / "m.ply"
    _write_ply(path, P, UV, F, None)
    mesh = mi.load_dict({"type": "ply", "filename": str(path)})
    theirs = np.array(mi.traverse(mesh)["vertex_normals"], np.float64).reshape(-1, 3)
    np.testing.assert_allclose(T.vertex_normals(P, F, backend="numpy"), theirs, atol=TOL.sh_frame)


@pytest.mark.parametrize("variant_name", PARITY_VARIANTS)
def test_coordinate_system_equals_mitsubas(variant_name):
    """coordinate_system() is Mitsuba's, including n.z = -0.0 and the poles."""
    use_variant(variant_name)
    import mitsuba as mi

    rng = np.random.default_rng(2)
    n = rng.normal(size=(20, 3))
    n = np.vstack([n / np.linalg.norm(n, axis=1, keepdims=True),
                   [[0.6, 0.8, -0.0], [0.6, 0.8, 0.0], [0, 0, -1.0], [0, 0, 1.0]]])
    n = n.astype(np.float32)
    s, t = T.coordinate_system(n)
    for i in range(len(n)):
        ms, mt = mi.coordinate_system(mi.Vector3f(*n[i].tolist()))
        np.testing.assert_allclose(s[i], np.ravel(ms), atol=TOL.f32)
        np.testing.assert_allclose(t[i], np.ravel(mt), atol=TOL.f32)
