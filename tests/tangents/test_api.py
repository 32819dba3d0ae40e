"""Tests for :mod:`mi_normalmap.tangents`: formulas, MikkTSpace parity, stability, gradients.

Parity with Mitsuba's own ray intersections lives in ``test_tangents_mitsuba.py``.
"""
from __future__ import annotations


import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.support import TOL
from mi_normalmap import tangents as T
from mi_normalmap.tangents import numpy_baseline as tnp

from tests.support import DATA
FIXTURES = sorted(p.stem.removeprefix("mikktspace_") for p in DATA.glob("mikktspace_*.npz"))
BACKENDS = ["llvm", "numpy"]


def _llvm_ok():
    from mi_normalmap.variant import probe_backends

    return probe_backends().llvm_ok


needs_llvm = pytest.mark.skipif(not _llvm_ok(), reason="Dr.Jit LLVM backend unusable here")


def _backend_param():
    return [pytest.param("llvm", marks=needs_llvm), "numpy"]


def load(name):
    d = np.load(DATA / f"mikktspace_{name}.npz")
    return {k: d[k] for k in ("positions", "uvs", "faces", "normals", "tangents")}


def angle_deg(a, b):
    """Angle between rows of two (..., 3) arrays, float64, accurate near 0 (atan2 form)."""
    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(1)))


def corner_normals(normals, faces):
    return np.asarray(normals, np.float32)[np.asarray(faces).reshape(-1)].reshape(-1, 3, 3)


def assert_valid_frames(out, normals_c):
    """Finite, unit, orthogonal to the corner normal, w in {-1, +1}."""
    assert out.dtype == np.float32 and out.shape[-1] == 4
    t, w = out[..., :3].astype(np.float64), out[..., 3]
    assert np.isfinite(out).all()
    np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1.0, atol=TOL.frame_ortho)
    np.testing.assert_allclose((t * normals_c).sum(-1), 0.0, atol=TOL.frame_ortho)
    assert np.isin(w, (-1.0, 1.0)).all()


# ---------------------------------------------------------------------------------------
# Formulas
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", _backend_param())
@pytest.mark.parametrize("mirror", [False, True])
def test_per_face_is_the_chapters_formula(backend, mirror):
    """per_face reproduces LearnOpenGL's T, B and the sign on a known triangle, by hand."""
    pos = np.array([[1.0, 2.0, 0.5], [3.0, 2.5, 0.0], [1.5, 4.0, 1.0]])
    uv = np.array([[0.1, 0.2], [0.7, 0.3], [0.2, 0.9]])
    if mirror:
        uv[:, 0] = 1 - uv[:, 0]
    e1, e2 = pos[1] - pos[0], pos[2] - pos[0]
    (du1, dv1), (du2, dv2) = uv[1] - uv[0], uv[2] - uv[0]
    f = 1.0 / (du1 * dv2 - du2 * dv1)
    t_ref = f * (dv2 * e1 - dv1 * e2)
    b_ref = f * (-du2 * e1 + du1 * e2)
    n_ref = np.cross(e1, e2) / np.linalg.norm(np.cross(e1, e2))
    w_ref = np.sign(np.dot(np.cross(n_ref, t_ref), b_ref))
    t, b, n, w = T.per_face(pos, uv, [[0, 1, 2]], backend=backend)
    np.testing.assert_allclose(t[0], t_ref / np.linalg.norm(t_ref), atol=TOL.f32_pipeline)
    np.testing.assert_allclose(b[0], b_ref / np.linalg.norm(b_ref), atol=TOL.f32_pipeline)
    np.testing.assert_allclose(n[0], n_ref, atol=TOL.f32_pipeline)
    assert w[0] == w_ref == (-1.0 if mirror else 1.0)


@pytest.mark.parametrize("backend", _backend_param())
def test_gram_schmidt_definition(backend):
    """gram_schmidt gives T = normalize(t - (t.n)n) and B = w cross(n, T)."""
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = rng.normal(size=(50, 3))
    w = np.where(rng.random(50) < 0.5, -1.0, 1.0)
    ref = t - (t * n).sum(1, keepdims=True) * n
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    if backend == "numpy":
        tt, bb = T.gram_schmidt(t, n, w)
    else:
        from drjit.llvm.ad import Array3f, Float

        tt, bb = T.gram_schmidt(Array3f(t.T.astype(np.float32)), Array3f(n.T.astype(np.float32)),
                                Float(w.astype(np.float32)))
        tt, bb = np.asarray(tt).T, np.asarray(bb).T
    np.testing.assert_allclose(tt, ref, atol=TOL.f32_pipeline)
    np.testing.assert_allclose(bb, w[:, None] * np.cross(n, ref), atol=TOL.f32_pipeline)


def test_gram_schmidt_fallback_is_coordinate_system():
    """A zero tangent or one parallel to n falls back to coordinate_system(n)[0]."""
    n = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -1.0, 0.0]], np.float32)
    t = np.array([[0.0, 0.0, 0.0], [1.2, 0.0, 1.6], [0.0, 3.0, 0.0]], np.float32)
    tt, _ = T.gram_schmidt(t, n)
    np.testing.assert_allclose(tt, T.coordinate_system(n)[0], atol=TOL.f32)


# ---------------------------------------------------------------------------------------
# MikkTSpace parity and agreement between implementations
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", _backend_param())
@pytest.mark.parametrize("name", FIXTURES)
def test_mikktspace_matches_reference(name, backend):
    """mikktspace is within 0.05 deg of the real MikkTSpace with identical w at every corner
    (fixtures from npm mikktspace 1.1.1, see tools/make_mikktspace_fixtures.py)."""
    d = load(name)
    out = T.corner_tangents(d["positions"], d["uvs"], d["faces"], d["normals"], "mikktspace",
                            backend=backend)
    n_c = corner_normals(d["normals"], d["faces"])
    ref_t, _ = tnp.gram_schmidt(d["tangents"][..., :3], n_c)   # the default (1,0,0) is not
    assert angle_deg(out[..., :3], ref_t).max() <= TOL.mikk_angle_deg
    np.testing.assert_array_equal(out[..., 3], d["tangents"][..., 3])


def test_fixtures_cover_the_hard_cases():
    """The fixture set exercises mirrored UVs, GWA triangles, degenerate triangles and seams."""
    assert {"grid", "mirrored", "zero_area_uv", "bumpy_irregular", "sphere_poles"} <= set(FIXTURES)
    z = load("zero_area_uv")
    topo = T.TangentTopology.build(z["positions"], z["uvs"], z["faces"], z["normals"])
    assert topo.n_sequential > 0 and len(topo.contrib_faces) < len(z["faces"])
    s = load("sphere_poles")
    topo = T.TangentTopology.build(s["positions"], s["uvs"], s["faces"], s["normals"])
    assert topo.degenerate.any()
    m = load("mirrored")
    assert set(np.unique(m["tangents"][..., 3])) == {-1.0, 1.0}


@needs_llvm
@pytest.mark.parametrize("method", T.METHODS)
@pytest.mark.parametrize("name", FIXTURES)
def test_numpy_baseline_agrees_with_drjit(name, method):
    """The numpy baseline and the Dr.Jit kernels compute the same frames and signs."""
    d = load(name)
    args = (d["positions"], d["uvs"], d["faces"], None, method)
    a = T.corner_tangents(*args, backend="llvm")
    b = T.corner_tangents(*args, backend="numpy")
    assert angle_deg(a[..., :3], b[..., :3]).max() <= TOL.impl_angle_deg
    np.testing.assert_array_equal(a[..., 3], b[..., 3])


@needs_llvm
def test_average_matches_on_grids_but_not_on_irregular_meshes():
    """A plain angle-weighted average equals MikkTSpace on a regular grid but is off by more
    than a degree on the bumpy irregular mesh (why the grouping details matter)."""
    g, b = load("grid"), load("bumpy_irregular")
    for d, lo, hi in ((g, 0.0, TOL.f32_angle_deg), (b, 1.0, 180.0)):
        avg = T.corner_tangents(d["positions"], d["uvs"], d["faces"], d["normals"], "average")
        n_c = corner_normals(d["normals"], d["faces"])
        ref_t, _ = tnp.gram_schmidt(d["tangents"][..., :3], n_c)
        assert lo <= angle_deg(avg[..., :3], ref_t).max() <= hi


@needs_llvm
def test_mirrored_plane_signs():
    """On the mirrored plane every method except average gives w = +1 left, -1 right."""
    d = load("mirrored")
    right = d["positions"][d["faces"]][:, :, 0].mean(1) > 1.0
    for method in ("per_face", "mitsuba", "mikktspace"):
        out = T.corner_tangents(d["positions"], d["uvs"], d["faces"], d["normals"], method)
        assert (out[right, :, 3] == -1).all() and (out[~right, :, 3] == 1).all(), method


@needs_llvm
def test_topology_reuse_and_mismatch():
    """A prebuilt TangentTopology gives the same result; one of another mesh is rejected."""
    d = load("torus")
    args = (d["positions"], d["uvs"], d["faces"], d["normals"], "mikktspace")
    topo = T.TangentTopology.build(d["positions"], d["uvs"], d["faces"], d["normals"])
    np.testing.assert_array_equal(T.corner_tangents(*args, topology=topo),
                                  T.corner_tangents(*args))
    other = load("grid")
    topo2 = T.TangentTopology.build(other["positions"], other["uvs"], other["faces"])
    with pytest.raises(ValueError, match="topology was built for"):
        T.corner_tangents(*args, topology=topo2)
    with pytest.raises(ValueError, match="only used by method='mikktspace'"):
        T.corner_tangents(*args[:4], "average", topology=topo)


@needs_llvm
def test_drjit_inputs_are_accepted():
    """Flat buffers (Mitsuba parameters), nested arrays and tensors give the numpy result.

    The normals are given: generated ones are summed by a multithreaded scatter-add, whose
    order (and so the last bit of the sum) varies from call to call.
    """
    import drjit as dr
    from drjit.llvm.ad import Array2f, Array3f, Float, TensorXf, UInt32

    d = load("sphere_poles")
    P, UV, F = d["positions"], d["uvs"], d["faces"]
    N = tnp.vertex_normals(P, F)
    ref = T.corner_tangents(P, UV, F, N)
    fi = UInt32(F.ravel().astype(np.uint32))
    flat = T.corner_tangents(Float(P.ravel()), Float(UV.ravel()), fi, Float(N.ravel()))
    nested = T.corner_tangents(Array3f(P.T), Array2f(UV.T), F, Array3f(N.T))
    tensor = T.corner_tangents(TensorXf(P), TensorXf(UV), F, TensorXf(N))
    for out in (flat, nested, tensor):
        np.testing.assert_array_equal(out, ref)
    topo = T.TangentTopology.build(P, UV, F, N)
    t, w = T.corner_tangents_dr(Float(P.ravel()), Float(UV.ravel()),
                                UInt32(F.ravel().astype(np.uint32)), Float(N.ravel()),
                                topology=topo)
    assert dr.width(t) == 3 * len(F)
    np.testing.assert_allclose(np.asarray(t).T.reshape(-1, 3, 3), ref[..., :3], atol=TOL.f32)
    np.testing.assert_array_equal(np.asarray(w).reshape(-1, 3), ref[..., 3])


# ---------------------------------------------------------------------------------------
# Stability: named hard cases
# ---------------------------------------------------------------------------------------
def _quad(uv=None, z=(0, 0, 0, 0)):
    P = np.array([[0, 0, z[0]], [1, 0, z[1]], [1, 1, z[2]], [0, 1, z[3]]], np.float64)
    UV = P[:, :2].copy() if uv is None else np.asarray(uv, np.float64)
    return P, UV, np.array([[0, 1, 2], [0, 2, 3]])


def _cases():
    """name -> (positions, uvs, faces, normals) of the stability cases."""
    c = {}
    P, UV, F = _quad(z=(0, 0.1, 0, 0.2))
    c["reference_quad"] = (P, UV, F, None)
    P2 = np.vstack([P, [[2, 0, 0], [3, 0, 0]]])
    c["zero_area_triangle"] = (P2, np.vstack([UV, [[0.5, 0], [0.7, 0.3]]]),
                               np.vstack([F, [[1, 4, 5]]]), None)
    c["collinear_uvs"] = (P, np.array([[0, 0], [0.5, 0.5], [1, 1], [0, 1.0]]), F, None)
    c["coincident_uvs"] = (P, np.array([[0.3, 0.3]] * 3 + [[0, 1.0]]), F, None)
    c["tiny_det"] = (P, UV * 1e-15, F, None)
    c["huge_coordinates"] = (P * 1e20, UV, F, None)
    c["tiny_coordinates"] = (P * 1e-20, UV, F, None)
    c["huge_uvs"] = (P, UV * 1e18, F, None)
    c["duplicated_vertices"] = (np.vstack([P, P[[0, 2]]]), np.vstack([UV, UV[[0, 2]]]),
                                np.array([[0, 1, 2], [4, 5, 3]]), None)
    c["isolated_vertex"] = (np.vstack([P, [[5, 5, 5]]]), np.vstack([UV, [[0.5, 0.5]]]), F, None)
    flat = _quad()
    c["normal_parallel_to_uv_tangent"] = (*flat, np.tile([1.0, 0.0, 0.0], (4, 1)))
    c["degenerate_coincident_positions"] = (np.vstack([P, P[[1]]]), np.vstack([UV, [[0.9, 0.1]]]),
                                            np.vstack([F, [[1, 4, 2]]]), None)
    c["seam"] = (np.vstack([P, P[[0, 2, 3]]]), np.vstack([UV, UV[[0, 2, 3]] + [1.0, 0.0]]),
                 np.array([[0, 1, 2], [4, 5, 6]]), None)
    c["mirrored_island"] = (P, np.array([[1, 0], [0, 0], [0, 1], [1, 1.0]]), F, None)
    c["flipped_winding"] = (P, UV, np.array([[0, 1, 2], [0, 3, 2]]), None)
    c["non_manifold_edge"] = (np.vstack([P, [[0.5, 0.5, 1.0], [0.5, 0.5, -1.0]]]),
                              np.vstack([UV, [[0.6, 0.4], [0.4, 0.6]]]),
                              np.array([[0, 1, 2], [0, 2, 3], [2, 0, 4], [0, 2, 5]]), None)
    return c


CASES = _cases()


@pytest.mark.parametrize("backend", _backend_param())
@pytest.mark.parametrize("method", T.METHODS)
@pytest.mark.parametrize("case", sorted(CASES))
def test_stability_named_cases(case, method, backend):
    """Every method returns finite, unit, orthogonal frames with w in {-1, +1} on each case."""
    P, UV, F, N = CASES[case]
    out = T.corner_tangents(P, UV, F, N, method, backend=backend)
    n = tnp.normalize(np.asarray(N, np.float32))[0] if N is not None else tnp.vertex_normals(
        np.asarray(P, np.float32), np.asarray(F))
    assert out.shape == (len(F), 3, 4)
    assert_valid_frames(out, corner_normals(n, F))


@needs_llvm
@pytest.mark.parametrize("method", T.METHODS)
@pytest.mark.parametrize("case,scale_p,scale_uv", [("huge_coordinates", 1e20, 1),
                                                    ("tiny_coordinates", 1e-20, 1),
                                                    ("tiny_det", 1, 1e-15),
                                                    ("huge_uvs", 1, 1e18)])
def test_scale_invariance(case, scale_p, scale_uv, method):
    """Scaling positions or UVs by huge/tiny factors does not change any tangent or sign
    (the power-of-two pre-scaling keeps float32 squares in range)."""
    P, UV, F, _ = CASES["reference_quad"]
    ref = T.corner_tangents(P, UV, F, None, method)
    out = T.corner_tangents(P * scale_p, UV * scale_uv, F, None, method)
    assert angle_deg(out[..., :3], ref[..., :3]).max() <= TOL.f32_angle_deg
    np.testing.assert_array_equal(out[..., 3], ref[..., 3])


@needs_llvm
def test_documented_case_behaviour():
    """The behaviours listed in docs/tangents.md's stability table, one assertion each."""
    # det == 0: per_face and mitsuba fall back to coordinate_system(face normal)
    P, UV, F, _ = CASES["collinear_uvs"]
    n_face = T.per_face(P, UV, F)[2]
    fb = T.coordinate_system(n_face)[0]
    for method in ("per_face", "mitsuba"):
        out = T.corner_tangents(P, UV, F, np.tile(n_face[0], (4, 1)), method)
        assert angle_deg(out[0, :, :3], np.tile(fb[0], (3, 1))).max() <= TOL.f32_angle_deg
    # normal parallel to the UV tangent: every method falls back to coordinate_system(n)
    P, UV, F, N = CASES["normal_parallel_to_uv_tangent"]
    for method in T.METHODS:
        out = T.corner_tangents(P, UV, F, N, method)
        cs = T.coordinate_system(np.array([[1.0, 0, 0]], np.float32))[0]
        assert angle_deg(out[..., :3], np.tile(cs, (6, 1))).max() <= TOL.f32_angle_deg, method
    # a lone zero-area-UV (GWA) face in mikktspace keeps MikkTSpace's default frame, w = -1
    P, UV, F, _ = CASES["coincident_uvs"]
    out = T.corner_tangents(P, UV, F, None, "mikktspace")
    assert (out[0, :, 3] == -1).all()
    # mirrored island: w = -1 for per_face, mitsuba, average, mikktspace
    P, UV, F, _ = CASES["mirrored_island"]
    for method in T.METHODS:
        assert (T.corner_tangents(P, UV, F, None, method)[..., 3] == -1).all(), method
    # duplicated vertices: mikktspace welds them (same as the shared quad), average does not
    P, UV, F, _ = CASES["duplicated_vertices"]
    Pq, UVq, Fq, _ = CASES["reference_quad"]
    a = T.corner_tangents(P, UV, F, np.tile([0, 0, 1.0], (6, 1)), "mikktspace")
    b = T.corner_tangents(Pq, UVq, Fq, np.tile([0, 0, 1.0], (4, 1)), "mikktspace")
    assert angle_deg(a[..., :3], b[..., :3]).max() <= TOL.f32_angle_deg
    # isolated vertex: no effect on any method
    P, UV, F, _ = CASES["isolated_vertex"]
    for method in T.METHODS:
        np.testing.assert_allclose(T.corner_tangents(P, UV, F, None, method),
                                   T.corner_tangents(Pq, UVq, Fq, None, method), atol=TOL.f32)


_coord = st.integers(-2, 2).map(lambda i: i * 0.5)


@st.composite
def random_meshes(draw):
    V = draw(st.integers(3, 9))
    P = np.array(draw(st.lists(st.tuples(_coord, _coord, _coord), min_size=V, max_size=V)))
    jitter = draw(st.sampled_from([0.0, 1e-3]))
    P = P + jitter * np.arange(V * 3).reshape(V, 3) % 0.7
    UV = np.array(draw(st.lists(st.tuples(_coord, _coord), min_size=V, max_size=V))) + 1
    F = np.array(draw(st.lists(st.tuples(*[st.integers(0, V - 1)] * 3), min_size=1, max_size=14)))
    with_normals = draw(st.booleans())
    N = None
    if with_normals:
        N = np.array(draw(st.lists(st.tuples(_coord, _coord, _coord).filter(any),
                                   min_size=V, max_size=V)))
    return P, (UV if draw(st.booleans()) else None), F, N


@needs_llvm
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_meshes())
def test_stability_random_meshes(mesh):
    """Property: on random meshes (duplicates, degenerate and non-manifold faces, zero-area
    UVs, no UVs, random normals) every method on every backend returns valid frames,
    orthogonal to the normals that backend uses.

    (The backends are not compared here: on degenerate faces the sign of a zero triple
    product depends on last-ulp differences between Dr.Jit's and numpy's libm, and where
    the generated vertex normal is a sum that cancels (faces of opposite winding on
    collinear points), Dr.Jit's float32 sum and numpy's float64 one differ.)"""
    P, UV, F, N = mesh
    for backend in BACKENDS:
        n = (tnp.normalize(N.astype(np.float32))[0] if N is not None
             else T.vertex_normals(P, F, backend=backend))
        for method in T.METHODS:
            out = T.corner_tangents(P, UV, F, N, method, backend=backend)
            assert_valid_frames(out, corner_normals(n, F))


# ---------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------
def _bad(**changes):
    P, UV, F = _quad()
    args = dict(positions=P, uvs=UV, faces=F, normals=None)
    args.update(changes)
    return args


@pytest.mark.parametrize("args,match", [
    (_bad(positions=np.array([[0, 0, np.nan], [1, 0, 0], [1, 1, 0], [0, 1, 0]])),
     r"positions\[0\]"),
    (_bad(uvs=np.array([[0, 0], [1, np.inf], [1, 1], [0, 1]])), r"uvs\[1\]"),
    (_bad(positions=np.ones((4, 3)) * 1e39), "beyond"),
    (_bad(faces=np.array([[0, 1, 4]])), r"faces\[0\].*outside \[0, 3\]"),
    (_bad(faces=np.array([[0, -1, 2]])), r"faces\[0\]"),
    (_bad(faces=np.array([[0.0, 1.0, 2.0]])), "faces has dtype float64"),
    (_bad(positions=np.ones((4, 2))), r"positions has shape \(4, 2\); expected \(N, 3\)"),
    (_bad(uvs=np.ones((3, 2))), "uvs has 3 rows"),
    (_bad(normals=np.zeros((4, 3))), r"normals\[0\].*zero length"),
    (_bad(positions=np.array([["a", "b", "c"]] * 4)), "positions has dtype"),
])
@pytest.mark.parametrize("backend,method", [("numpy", "mikktspace"),
                                            pytest.param("llvm", "mikktspace", marks=needs_llvm),
                                            pytest.param("llvm", "per_face", marks=needs_llvm)])
def test_invalid_input_raises_value_error(args, match, backend, method):
    """Invalid meshes raise ValueError naming the parameter, the value and what is accepted,
    on every path (llvm ``per_face`` checks NaN/Inf and zero normals on the device, after
    the kernels: the same messages)."""
    with pytest.raises(ValueError, match=match):
        T.corner_tangents(**args, method=method, backend=backend)


def test_invalid_method_and_backend():
    """Unknown method/backend names are rejected with the accepted values listed."""
    P, UV, F = _quad()
    with pytest.raises(ValueError, match="accepted: per_face, mitsuba, average, mikktspace"):
        T.corner_tangents(P, UV, F, method="lengyel")
    with pytest.raises(ValueError, match="backend='metal'"):
        T.corner_tangents(P, UV, F, backend="metal")


def test_empty_mesh():
    """A mesh without faces gives an empty (0, 3, 4) array."""
    out = T.corner_tangents(np.zeros((0, 3)), None, np.zeros((0, 3), int), backend="numpy")
    assert out.shape == (0, 3, 4)


# ---------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------
@needs_llvm
@pytest.mark.parametrize("wrt", ["positions", "uvs"])
@pytest.mark.parametrize("method", T.METHODS)
def test_gradients_match_finite_differences(method, wrt):
    """d/dx sum(c . t) by Dr.Jit AD equals central differences along a random direction."""
    import drjit as dr
    from drjit.llvm.ad import Float, UInt32

    d = load("bumpy_irregular")
    P, UV, F = d["positions"], d["uvs"], d["faces"]
    rng = np.random.default_rng(1)
    c = rng.normal(size=(len(F) * 3, 3))
    x0 = (P if wrt == "positions" else UV).astype(np.float64)
    direction = rng.normal(size=x0.shape) * 1e-2
    topo = T.TangentTopology.build(P, UV, F) if method == "mikktspace" else None
    fi = UInt32(F.ravel().astype(np.uint32))

    def tangents(x, grad=False):
        xf = Float(x.astype(np.float32).ravel())
        if grad:
            dr.enable_grad(xf)
        args = (xf, Float(UV.ravel())) if wrt == "positions" else (Float(P.ravel()), xf)
        t, _ = T.corner_tangents_dr(*args, fi, None, method, topology=topo, validate=False)
        return t, xf

    t, xf = tangents(x0, grad=True)
    loss = dr.sum(dr.dot(t, type(t)(c.T.astype(np.float32))), axis=None)
    dr.backward(loss)
    ad = float(np.dot(np.asarray(dr.grad(xf)), direction.ravel()))

    def loss_np(x):
        t, _ = tangents(x)
        return float((np.asarray(t).T.astype(np.float64) * c).sum())

    # direction is scaled by 1e-2, so the step is ~1e-4 per coordinate: small enough for the
    # near-folded UV triangles of this mesh (FD converges to AD as h -> 0, measured), large
    # enough that float32 rounding (~4e-6 in the loss) stays ~1e-5 of the derivative.
    h = 1e-2
    fd = (loss_np(x0 + h * direction) - loss_np(x0 - h * direction)) / (2 * h)
    assert abs(ad - fd) <= TOL.tangent_grad_rel * max(abs(fd), 1e-3), (ad, fd)
    assert np.isfinite(np.asarray(dr.grad(xf))).all()
