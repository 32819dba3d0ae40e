"""The compiled split_vertices against the numpy one it replaced, kept as the reference.

:func:`mi_normalmap.meshes.split_vertices` runs compiled loops (:mod:`mi_normalmap.meshes._split_kernels`)
when Numba imports; it must return exactly what the vectorised numpy version
(``trimesh._split_vertices_numpy``, the implementation before) returns: the same vertex
order, every array with the same dtype, shape and bits, the same errors. Checked on the
MikkTSpace fixtures (their reference tangents), on random meshes built to have many clusters
per vertex with tangents right at the tolerance (where the greedy order and the float32
chord decide), and on a torus with a mirrored seam. The property tests of what a split
must do (every corner keeps its frame, minimal vertex count) are in tests/test_meshes.py.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mi_normalmap.meshes import ANGLE_TOL_DEG, TriMesh, split_vertices
from mi_normalmap.meshes import trimesh as tm
from tests.support import DATA

needs_numba = pytest.mark.skipif(tm._split_kernels() is None,
                                 reason="Numba not importable (or MI_NORMALMAP_SPLIT=numpy)")
pytestmark = needs_numba

FIXTURES = sorted(p.stem.removeprefix("mikktspace_") for p in DATA.glob("mikktspace_*.npz"))


def _arrays(result):
    out, tangents, tsign, source = result
    return {"positions": out.positions, "faces": out.faces, "uvs": out.uvs,
            "normals": out.normals, "tangents": tangents, "tsign": tsign, "source": source}


def assert_same_split(mesh, corner, **kwargs):
    """split_vertices == the numpy reference, array for array and bit for bit.

    A mesh without normals gets ``vertex_normals`` inside both; on the LLVM backend their
    last bits can differ from one call to the next (seen after other kernels ran: a
    scatter-add's summation order), which is not the split's doing, so both calls here get
    the normals of one ``_mesh_normals`` call.
    """
    normals = tm._mesh_normals(mesh)
    original = tm._mesh_normals
    tm._mesh_normals = lambda m: normals if m is mesh else original(m)
    try:
        new = _arrays(split_vertices(mesh, corner, return_source=True, **kwargs))
        ref = _arrays(tm._split_vertices_numpy(mesh, corner, return_source=True, **kwargs))
    finally:
        tm._mesh_normals = original
    for name, b in ref.items():
        a = new[name]
        if b is None:
            assert a is None, name
            continue
        assert a.dtype == b.dtype and a.shape == b.shape, (name, a.dtype, b.dtype, a.shape,
                                                           b.shape)
        assert a.flags.c_contiguous, name
        np.testing.assert_array_equal(a.view(np.uint8), b.view(np.uint8), err_msg=name)
    # and without return_source: the same three
    plain = split_vertices(mesh, corner, **kwargs)
    assert len(plain) == 3
    np.testing.assert_array_equal(plain[0].faces, new["faces"])
    return new


@pytest.mark.parametrize("name", FIXTURES)
@pytest.mark.parametrize("tol", [0.0, ANGLE_TOL_DEG, 1.0, 30.0])
def test_compiled_split_matches_numpy_on_fixtures(name, tol):
    d = np.load(DATA / f"mikktspace_{name}.npz")
    mesh = TriMesh(d["positions"], d["faces"], d["uvs"], d["normals"])
    assert_same_split(mesh, d["tangents"], angle_tol_deg=tol)
    no_normals = TriMesh(d["positions"], d["faces"], d["uvs"], None)
    assert_same_split(no_normals, d["tangents"], angle_tol_deg=tol)


def test_fixtures_split_somewhere():
    """The fixture test above exercises the splitting path, not only the no-split one."""
    splits = 0
    for name in FIXTURES:
        d = np.load(DATA / f"mikktspace_{name}.npz")
        mesh = TriMesh(d["positions"], d["faces"], d["uvs"], d["normals"])
        splits += split_vertices(mesh, d["tangents"])[0].vertex_count > mesh.vertex_count
    assert splits >= 1


_AXES = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, -0.8, 0]], np.float64)


@st.composite
def split_cases(draw):
    """Small meshes whose vertices have many corners with tangents a few tolerances apart
    (chains a~b, b~c, a!~c, so the greedy reference choice matters), some right at the
    tolerance, both signs; unused and repeated vertices; with or without UVs / normals."""
    nv = draw(st.integers(1, 10))
    nf = draw(st.integers(1, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    tol = draw(st.sampled_from([0.0, ANGLE_TOL_DEG, 0.5, 20.0, 90.0]))
    faces = rng.integers(0, nv, (nf, 3))
    base = _AXES[rng.integers(0, 4, (nf, 3))]
    # Rotate each corner's tangent about a fixed axis by a multiple of ~tol / 2 (plus exact
    # multiples, so chords land on the threshold), or by a random angle.
    step = np.radians(max(tol, 1e-3)) * rng.choice([0.5, 1.0, 1.0000001, 0.9999999])
    ang = rng.integers(-3, 4, (nf, 3)) * step
    ang = np.where(rng.random((nf, 3)) < 0.2, rng.uniform(-np.pi, np.pi, (nf, 3)), ang)
    perp = np.cross(base, [0.3, 0.5, 0.81])
    perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
    t = np.cos(ang)[..., None] * base + np.sin(ang)[..., None] * perp
    t *= rng.choice([1.0, 2.5, 1e-3], (nf, 3, 1))                    # not unit
    w = np.where(rng.random((nf, 3)) < draw(st.sampled_from([0.0, 0.3])), -1.0, 1.0)
    corner = np.concatenate([t, w[..., None]], axis=-1).astype(np.float32)
    P = rng.normal(size=(nv, 3))
    uvs = rng.random((nv, 2)) if draw(st.booleans()) else None
    normals = rng.normal(size=(nv, 3)) if draw(st.booleans()) else None
    if normals is None:
        P = rng.integers(0, 3, (nv, 3)).astype(np.float64)         # degenerate faces too
    return TriMesh(P, faces, uvs, normals), corner, tol


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(split_cases())
def test_compiled_split_matches_numpy_on_random_meshes(case):
    mesh, corner, tol = case
    assert_same_split(mesh, corner, angle_tol_deg=tol)


def _torus(nu, nv, mirror: bool):
    """A torus grid with its seam vertices duplicated; ``mirror`` mirrors u on half of it
    (a mirrored seam: corners of one vertex with opposite signs)."""
    i, j = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    u, v = i / nu, j / nv
    a, b = 2 * np.pi * u, 2 * np.pi * v
    P = np.stack([(1 + 0.35 * np.cos(b)) * np.cos(a), (1 + 0.35 * np.cos(b)) * np.sin(a),
                  0.35 * np.sin(b)], -1).reshape(-1, 3)
    uu = np.where(u > 0.5, 1 - u, u) if mirror else u
    UV = np.stack([uu, v], -1).reshape(-1, 2)
    idx = np.arange(P.shape[0]).reshape(nu + 1, nv + 1)
    q0, q1 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    q2, q3 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([q0, q1, q2], 1), np.stack([q0, q2, q3], 1)])
    return P, UV, F


@pytest.mark.parametrize("mirror", [False, True])
def test_compiled_split_matches_numpy_on_a_torus_with_corner_tangents(mirror):
    from mi_normalmap.tangents import corner_tangents

    P, UV, F = _torus(60, 30, mirror)
    mesh = TriMesh(P, F, UV, None)
    corner = np.asarray(corner_tangents(mesh.positions, mesh.uvs, mesh.faces, None,
                                        method="mikktspace"), np.float32)
    new = assert_same_split(mesh, corner)
    assert (new["tangents"].shape[0] > mesh.vertex_count) == mirror


def test_unit_tangents_round_like_numpy():
    """The compiled normalisation is numpy's float32 arithmetic (einsum's order of the three
    products, float32 sqrt and division), bit for bit, over a wide range of magnitudes."""
    k = tm._split_kernels()
    rng = np.random.default_rng(7)
    n = 300_000
    t = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-12, 13, (n, 1))
    ct = np.concatenate([t, np.where(rng.random((n, 1)) < 0.5, -1.0, 1.0)], 1)
    ct = ct.astype(np.float32).reshape(-1, 3, 4)
    ref_t, ref_w = tm._check_corner_tangents(ct, ct.shape[0])
    out_t, out_w = np.empty_like(ref_t), np.empty_like(ref_w)
    assert k.unit_tangents(np.ascontiguousarray(ct.reshape(-1, 4)), out_t, out_w) == k.OK
    np.testing.assert_array_equal(out_t.view(np.uint32), ref_t.view(np.uint32))
    np.testing.assert_array_equal(out_w, ref_w)


_P = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
_F = [[0, 1, 2]]


@pytest.mark.parametrize("corner, kwargs", [
    (np.zeros((2, 3, 4)), {}),
    (np.r_[1.0, 0, 0, 0.5] * np.ones((1, 3, 4)), {}),
    (np.r_[np.nan, 0, 0, 1] * np.ones((1, 3, 4)), {}),
    (np.r_[1.0, 0, np.inf, 1] * np.ones((1, 3, 4)), {}),
    (np.r_[0.0, 0, 0, 1] * np.ones((1, 3, 4)), {}),
    (np.r_[3e38, 3e38, 0, 1] * np.ones((1, 3, 4)), {}),              # length overflows
    (np.r_[1.0, 0, 0, 1] * np.ones((1, 3, 4)), {"angle_tol_deg": -1}),
    (np.r_[1.0, 0, 0, 1] * np.ones((1, 3, 4)), {"angle_tol_deg": float("nan")}),
])
def test_compiled_split_raises_what_numpy_raises(corner, kwargs):
    mesh = TriMesh(_P, _F, None, [[0, 0, 1]] * 3)
    with pytest.raises(ValueError) as ref:
        tm._split_vertices_numpy(mesh, corner, **kwargs)
    with pytest.raises(ValueError) as new:
        split_vertices(mesh, corner, **kwargs)
    assert str(new.value) == str(ref.value)


def test_numpy_path_when_asked(monkeypatch):
    """``MI_NORMALMAP_SPLIT=numpy`` runs the numpy version (what runs without Numba)."""
    monkeypatch.setenv("MI_NORMALMAP_SPLIT", "numpy")
    assert tm._split_kernels() is None
    d = np.load(DATA / "mikktspace_mirrored.npz")
    mesh = TriMesh(d["positions"], d["faces"], d["uvs"], d["normals"])
    out = split_vertices(mesh, d["tangents"])
    monkeypatch.delenv("MI_NORMALMAP_SPLIT")
    np.testing.assert_array_equal(out[0].faces, split_vertices(mesh, d["tangents"])[0].faces)


def _torus_case():
    from mi_normalmap.tangents import corner_tangents

    P, UV, F = _torus(40, 20, False)
    mesh = TriMesh(P, F, UV, None)
    corner = np.asarray(corner_tangents(mesh.positions, mesh.uvs, mesh.faces, None,
                                        method="mikktspace"), np.float32)
    return mesh, corner


def _status(mesh, corner, tol=ANGLE_TOL_DEG):
    k = tm._split_kernels()
    nv = mesh.vertex_count
    return k.one_cluster_per_vertex(np.ascontiguousarray(corner.reshape(-1, 4), np.float32),
                                    mesh.faces.reshape(-1), nv, tm._split_args(mesh, tol),
                                    np.empty(nv, np.int64), np.empty((nv, 3), np.float32),
                                    np.empty(nv, np.float32))


def test_no_split_pass_decides_only_when_no_vertex_splits():
    """The one-pass kernel for meshes that need no split says OK exactly when the general
    kernels find one cluster per vertex, SPLIT otherwise (also when the only split is at the
    very last corner), INVALID for a corner the checks refuse; the results equal numpy's
    either way."""
    k = tm._split_kernels()
    mesh, corner = _torus_case()
    assert _status(mesh, corner) == k.OK
    assert_same_split(mesh, corner)
    for c in (0, corner.shape[0] * 3 - 1):              # the first corner, the last corner
        bent = corner.copy().reshape(-1, 4)
        bent[c, 3] = -bent[c, 3]                          # opposite sign: its own cluster
        bent = bent.reshape(corner.shape)
        last = mesh.faces.reshape(-1)[c]
        shared = np.count_nonzero(mesh.faces.reshape(-1) == last) > 1
        assert _status(mesh, bent) == (k.SPLIT if shared else k.OK)
        new = assert_same_split(mesh, bent)
        assert (new["tangents"].shape[0] > mesh.vertex_count) == shared
    bad = corner.copy()
    bad[-1, -1, 0] = np.nan
    assert _status(mesh, bad) == k.INVALID
    bad[0, 0, 3] = -bad[0, 0, 3]                          # a split before the bad corner
    with pytest.raises(ValueError) as ref:
        tm._split_vertices_numpy(mesh, bad)
    with pytest.raises(ValueError) as new:
        split_vertices(mesh, bad)
    assert str(new.value) == str(ref.value)


def test_unused_vertices_on_the_no_split_pass():
    """A vertex no face uses gets Mitsuba's tangent of its normal and sign +1, as numpy."""
    P = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [1, 1, 0]]
    F = [[0, 1, 2], [1, 4, 2]]
    mesh = TriMesh(P, F, None, [[0, 0, 1], [0, 0, 1], [0, 0, 1], [0.0, 1.0, 0.0], [0, 0, 1]])
    corner = np.r_[1.0, 0, 0, -1] * np.ones((2, 3, 4))
    assert _status(mesh, corner) == tm._split_kernels().OK
    new = assert_same_split(mesh, corner)
    assert new["tsign"][3] == 1.0 and new["tsign"][0] == -1.0


def test_split_copies_unless_told_not_to():
    """split_vertices returns new arrays; the tangents file's private call (copy=False)
    keeps the input's arrays when nothing splits, with the same values."""
    mesh, corner = _torus_case()
    out, t, s = split_vertices(mesh, corner)
    shared, t2, s2 = tm._split_vertices(mesh, corner, ANGLE_TOL_DEG, False, copy=False)
    for name in ("positions", "faces", "uvs"):
        a, b = getattr(out, name), getattr(shared, name)
        assert not np.shares_memory(a, getattr(mesh, name)), name
        assert b is getattr(mesh, name), name
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(t, t2)
    np.testing.assert_array_equal(s, s2)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(split_cases())
def test_split_few_equals_the_general_kernels(case):
    """``split_few`` (per-vertex arrays + the corners that leave their vertex's first
    cluster), which split_vertices runs for meshes that split, gives the general kernels'
    arrays (``unit_tangents`` + ``cluster_corners`` + ``number_clusters``) bit for bit."""
    k = tm._split_kernels()
    mesh, corner, tol = case
    ct = np.ascontiguousarray(corner.reshape(-1, 4), np.float32)
    cv, nv, chord = mesh.faces.reshape(-1), mesh.vertex_count, tm._split_args(mesh, tol)
    t, w = np.empty((len(ct), 3), np.float32), np.empty(len(ct), np.float32)
    status, *few = k.split_few(ct, cv, nv, chord)
    if k.unit_tangents(ct, t, w) != k.OK:
        assert status in (k.INVALID, k.SPLIT)
        return
    if status == k.SPLIT:                   # many corners split: left to the general kernels
        assert len(few[0]) == 0
        return
    assert status == k.OK
    ref_of, first, nxt = (np.empty(n, np.int64) for n in (len(ct), nv, len(ct)))
    most = k.cluster_corners(cv, t, w, nv, chord, ref_of, first, nxt, np.empty(nv, np.int64))
    general = k.number_clusters(cv, t, w, nv, most, ref_of, first, nxt)
    for name, a, b in zip(("labels", "source", "ref_corner", "tangent", "sign"), few, general):
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a.view(np.uint8), b.view(np.uint8), err_msg=name)


@pytest.mark.parametrize("split_share", [0.0, 0.02, 0.1, 0.3, 1.0])
def test_split_paths_by_how_many_corners_split(split_share):
    """Whichever kernel runs (no split; ``split_few`` for a few seams; the general kernels
    once more than an eighth of the corners leave their first cluster), the arrays are
    numpy's."""
    P, UV, F = _torus(30, 15, False)
    mesh = TriMesh(P, F, UV, None)
    rng = np.random.default_rng(3)
    corner = np.zeros((len(F), 3, 4), np.float32)
    corner[..., 0], corner[..., 3] = 1.0, 1.0
    bent = rng.random(len(F)) < split_share                  # faces with their own tangent
    corner[bent, :, :3] = rng.normal(size=(int(bent.sum()), 1, 3))
    k = tm._split_kernels()
    status = k.split_few(np.ascontiguousarray(corner.reshape(-1, 4)), mesh.faces.reshape(-1),
                         mesh.vertex_count, tm._split_args(mesh, ANGLE_TOL_DEG))[0]
    if split_share <= 0.02:
        assert status == k.OK
    elif split_share >= 0.3:
        assert status == k.SPLIT
    assert_same_split(mesh, corner)
