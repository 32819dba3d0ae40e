"""Tests of mi_normalmap.meshes (+ plyio, objio): validation, vertex splitting, Mitsuba meshes,
PLY / OBJ / npz I/O and the ``tangents`` file verb."""
from __future__ import annotations

import os
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mi_normalmap import meshes

from mi_normalmap.io import obj as objio

from mi_normalmap.io import ply as plyio
from mi_normalmap.meshes import (ANGLE_TOL_DEG, TriMesh, read_mesh, read_npz, read_obj,
                                 read_ply, split_vertices, to_mitsuba, write_npz, write_obj,
                                 write_ply)

from tests.support import TOL

RNG = np.random.default_rng(7)


# ---------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------
def heightfield(nx: int = 4, ny: int = 3, bump: float = 0.2, *, normals: bool = True,
                mirror_right_half: bool = False) -> TriMesh:
    """A bumpy grid over [0, 2] x [0, 1] (faces counter-clockwise seen from +z).

    uv = (x / 2, y); with ``mirror_right_half`` the right half's u runs back (u = 1 - x / 2),
    like Khronos' NormalTangentMirrorTest, sharing the seam vertices at x = 1.
    """
    x, y = np.meshgrid(np.linspace(0, 2, nx + 1), np.linspace(0, 1, ny + 1))
    z = bump * np.sin(2.1 * x + 0.3) * np.cos(1.7 * y)
    pos = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    u = x / 2
    if mirror_right_half:
        u = np.where(x > 1, 1 - x / 2, u)
    uv = np.stack([u, y], axis=-1).reshape(-1, 2)
    idx = np.arange(pos.shape[0]).reshape(ny + 1, nx + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    n = None
    if normals:   # analytic normal of the height field
        dzdx = bump * 2.1 * np.cos(2.1 * x + 0.3) * np.cos(1.7 * y)
        dzdy = -bump * 1.7 * np.sin(2.1 * x + 0.3) * np.sin(1.7 * y)
        n = np.stack([-dzdx, -dzdy, np.ones_like(x)], axis=-1).reshape(-1, 3)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    return TriMesh(pos, faces, uv, n)


def per_face_corner_tangents(mesh: TriMesh) -> np.ndarray:
    """The chapter's per-face tangent with its sign, broadcast to the corners: (F, 3, 4).

    ``T = (dv2 E1 - dv1 E2) / det``, ``B = (-du2 E1 + du1 E2) / det``,
    ``w = sign(dot(cross(N, T), B))`` with the face normal N.
    """
    p = mesh.positions[mesh.faces].astype(np.float64)
    uv = mesh.uvs[mesh.faces].astype(np.float64)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    t = (d2[:, 1:2] * e1 - d1[:, 1:2] * e2) / det[:, None]
    b = (-d2[:, 0:1] * e1 + d1[:, 0:1] * e2) / det[:, None]
    n = np.cross(e1, e2)
    w = np.sign(np.einsum("ij,ij->i", np.cross(n, t), b))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    out = np.empty((mesh.face_count, 3, 4), np.float32)
    out[:, :, :3] = t[:, None, :]
    out[:, :, 3] = w[:, None]
    return out


def angle_deg(a, b) -> np.ndarray:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(2 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=-1) / 2, 0, 1)))


def assert_split_is_faithful(mesh, corner, out, tangents, tsign, source, tol_deg):
    """Every corner keeps its position / uv / normal and its frame agrees with its vertex's."""
    assert out.face_count == mesh.face_count
    np.testing.assert_array_equal(source[out.faces], mesh.faces)
    np.testing.assert_array_equal(out.positions, mesh.positions[source])
    if mesh.uvs is not None:
        np.testing.assert_array_equal(out.uvs, mesh.uvs[source])
    if mesh.normals is not None:
        np.testing.assert_array_equal(out.normals, mesh.normals[source])
    vt = tangents[out.faces]                                     # (F, 3, 3)
    assert np.all(angle_deg(vt, corner[..., :3]) <= tol_deg + TOL.f32_angle_deg)
    np.testing.assert_array_equal(tsign[out.faces], corner[..., 3])
    np.testing.assert_allclose(np.linalg.norm(tangents, axis=1), 1.0, atol=TOL.f32)


def mitsuba_buffers(shape) -> dict[str, np.ndarray]:
    import mitsuba as mi

    params = mi.traverse(shape)
    return {k: np.array(params[k]) for k in params.keys()
            if k.startswith("vertex_") or k == "faces"}


# ---------------------------------------------------------------------------------------
# TriMesh validation
# ---------------------------------------------------------------------------------------
_P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
_F = np.array([[0, 1, 2]])


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(positions=_P[:, :2]), ValueError, r"TriMesh\.positions: expected shape \(V, 3\), got \(3, 2\)"),
    (dict(positions=np.where(_P == 1, np.nan, _P)), ValueError, r"TriMesh\.positions: row 1 .*finite"),
    (dict(positions="abc"), TypeError, r"TriMesh\.positions"),
    (dict(faces=_F.astype(float)), TypeError, r"TriMesh\.faces: expected an integer array, got dtype float64"),
    (dict(faces=np.array([[0, 1, 3]])), ValueError, r"faces\[0, 2\] = 3 is out of range for 3 vertices"),
    (dict(faces=np.array([[0, -1, 2]])), ValueError, r"faces\[0, 1\] = -1 is out of range"),
    (dict(faces=np.zeros((0, 3), int)), ValueError, r"TriMesh\.faces: expected shape \(F, 3\) with F >= 1, got \(0, 3\)"),
    (dict(faces=np.array([0, 1, 2])), ValueError, r"TriMesh\.faces: expected shape \(F, 3\)"),
    (dict(uvs=np.zeros((2, 2))), ValueError, r"TriMesh\.uvs: expected shape \(3, 2\), got \(2, 2\)"),
    (dict(normals=np.full((3, 3), np.inf)), ValueError, r"TriMesh\.normals: row 0 .*finite"),
])
def test_trimesh_rejects_bad_input_naming_the_field(kwargs, error, match):
    """Each malformed field raises a typed error naming the field, the value and what is accepted."""
    args = dict(positions=_P, faces=_F, uvs=None, normals=None) | kwargs
    with pytest.raises(error, match=match):
        TriMesh(**args)


def test_trimesh_normalises_dtypes():
    """Any numeric input becomes float32 / uint32 C-contiguous arrays with the same values."""
    m = TriMesh(np.asfortranarray(_P[:, ::-1], dtype=np.float64), _F.astype(np.int64),
                np.zeros((3, 2), int), np.ones((3, 3)))
    assert (m.positions.dtype, m.faces.dtype, m.uvs.dtype, m.normals.dtype) == (
        np.float32, np.uint32, np.float32, np.float32)
    assert all(a.flags.c_contiguous for a in (m.positions, m.faces, m.uvs, m.normals))
    np.testing.assert_array_equal(m.positions, _P[:, ::-1])
    assert (m.vertex_count, m.face_count) == (3, 1)


# ---------------------------------------------------------------------------------------
# split_vertices
# ---------------------------------------------------------------------------------------
def test_split_not_needed_returns_the_same_mesh():
    """Corner tangents that already are per vertex: no new vertex, identical arrays."""
    mesh = heightfield()
    per_vertex = RNG.normal(size=(mesh.vertex_count, 3))
    sign = np.where(RNG.random(mesh.vertex_count) < 0.5, -1.0, 1.0)
    corner = np.concatenate([per_vertex[mesh.faces], sign[mesh.faces][..., None]], axis=-1)
    out, t, s, source = split_vertices(mesh, corner, return_source=True)
    assert out.vertex_count == mesh.vertex_count
    np.testing.assert_array_equal(source, np.arange(mesh.vertex_count))
    for name in ("positions", "faces", "uvs", "normals"):
        np.testing.assert_array_equal(getattr(out, name), getattr(mesh, name))
    assert_split_is_faithful(mesh, corner, out, t, s, source, 0.0)


def test_mirrored_seam_splits_exactly_the_seam_vertices():
    """A plane whose right half has mirrored UVs: per-face tangents point +x / -x with w = +1 /
    -1; only the vertices on the seam (x = 1) are split, each into exactly two."""
    mesh = heightfield(nx=4, ny=3, bump=0.0, mirror_right_half=True)
    corner = per_face_corner_tangents(mesh)
    left = mesh.positions[mesh.faces].mean(axis=1)[:, 0] < 1
    assert np.all(corner[left, :, 3] == 1) and np.all(corner[~left, :, 3] == -1)
    out, t, s, source = split_vertices(mesh, corner, return_source=True)
    seam = np.flatnonzero(np.isclose(mesh.positions[:, 0], 1.0))
    assert out.vertex_count == mesh.vertex_count + seam.size
    np.testing.assert_array_equal(np.sort(source[mesh.vertex_count:]), seam)
    assert_split_is_faithful(mesh, corner, out, t, s, source, ANGLE_TOL_DEG)


@pytest.mark.parametrize("factor, splits", [(0.5, False), (2.0, True)])
@pytest.mark.parametrize("tol_deg", [ANGLE_TOL_DEG, 1.0, 10.0])
def test_tolerance_decides_whether_close_tangents_merge(tol_deg, factor, splits):
    """Two faces sharing an edge, tangents rotated by factor * tol about the normal: they merge
    (2 shared vertices kept) below the tolerance and split (2 new vertices) above it."""
    mesh = TriMesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]],
                   [[0, 0], [1, 0], [1, 1], [0, 1]], [[0, 0, 1]] * 4)
    a = np.radians(factor * tol_deg)
    corner = np.zeros((2, 3, 4))
    corner[0, :, :3] = [1, 0, 0]
    corner[1, :, :3] = [np.cos(a), np.sin(a), 0]
    corner[..., 3] = 1
    out, t, s, source = split_vertices(mesh, corner, angle_tol_deg=tol_deg, return_source=True)
    assert out.vertex_count == 4 + (2 if splits else 0)
    assert_split_is_faithful(mesh, corner, out, t, s, source, tol_deg)


def test_sign_alone_splits():
    """Equal tangent directions with opposite w at a shared vertex are split."""
    mesh = TriMesh(_P, [[0, 1, 2], [0, 2, 1]], None, [[0, 0, 1]] * 3)
    corner = np.zeros((2, 3, 4))
    corner[..., 0] = 1
    corner[0, :, 3], corner[1, :, 3] = 1, -1
    out, t, s = split_vertices(mesh, corner)
    assert out.vertex_count == 6
    np.testing.assert_array_equal(s[out.faces], corner[..., 3])


_DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, -0.8, 0]])


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_split_property_random_meshes(data):
    """Random meshes (repeated, degenerate and unused vertices allowed) with corner frames drawn
    from 4 directions x 2 signs: every corner keeps its attributes, its vertex carries its
    frame, and the number of vertices is minimal (one per distinct frame at each vertex)."""
    nv = data.draw(st.integers(1, 12), label="V")
    nf = data.draw(st.integers(1, 20), label="F")
    faces = np.array(data.draw(st.lists(st.integers(0, nv - 1), min_size=3 * nf,
                                        max_size=3 * nf))).reshape(nf, 3)
    frame = np.array(data.draw(st.lists(st.integers(0, 7), min_size=3 * nf, max_size=3 * nf)))
    corner = np.concatenate([_DIRECTIONS[frame % 4], np.where(frame < 4, 1.0, -1.0)[:, None]],
                            axis=1).reshape(nf, 3, 4) * np.r_[2.5, 2.5, 2.5, 1.0]  # not unit
    rng = np.random.default_rng(nf * 31 + nv)
    mesh = TriMesh(rng.normal(size=(nv, 3)), faces, rng.random((nv, 2)), rng.normal(size=(nv, 3)))
    out, t, s, source = split_vertices(mesh, corner, return_source=True)
    assert_split_is_faithful(mesh, corner, out, t, s, source, ANGLE_TOL_DEG)
    distinct = {(v, f) for v, f in zip(faces.reshape(-1), frame)}
    unused = nv - np.unique(faces).size
    assert out.vertex_count == len(distinct) + unused
    again = split_vertices(mesh, corner, return_source=True)
    for a, b in zip((out.faces, t, s, source), (again[0].faces, *again[1:])):
        np.testing.assert_array_equal(a, b)


def test_unused_vertices_keep_a_frame_orthogonal_to_their_normal():
    """A vertex no face uses stays, with tangent = coordinate_system(normal)[0] and sign +1."""
    normals = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [0.48, -0.6, -0.64]])
    mesh = TriMesh(np.vstack([_P, [[5, 5, 5]]]), _F, None, normals)
    corner = np.zeros((1, 3, 4))
    corner[..., 0], corner[..., 3] = 1, 1
    out, t, s = split_vertices(mesh, corner)
    assert out.vertex_count == 4 and s[3] == 1
    assert abs(np.dot(t[3], normals[3])) < TOL.f32 and abs(np.linalg.norm(t[3]) - 1) < TOL.f32


@pytest.mark.parametrize("corner, kwargs, match", [
    (np.zeros((2, 3, 4)), {}, r"corner_tangents has shape \(2, 3, 4\); expected \(F, 3, 4\) = \(1, 3, 4\)"),
    (np.r_[1.0, 0, 0, 0.5] * np.ones((1, 3, 4)), {}, r"corner_tangents\[0, 0, 3\] = 0\.5; the sign w must be -1 or \+1"),
    (np.r_[np.nan, 0, 0, 1] * np.ones((1, 3, 4)), {}, r"corner_tangents\[0, 0\] = .* is not finite"),
    (np.r_[0.0, 0, 0, 1] * np.ones((1, 3, 4)), {}, r"non-zero, finite length"),
    (np.r_[1.0, 0, 0, 1] * np.ones((1, 3, 4)), {"angle_tol_deg": -1}, r"angle_tol_deg = -1; accepted: 0 <= angle_tol_deg < 180"),
])
def test_split_rejects_bad_corner_tangents(corner, kwargs, match):
    """Malformed corner tangents or tolerance raise ValueError naming the entry and the rule."""
    with pytest.raises(ValueError, match=match):
        split_vertices(TriMesh(_P, _F, None, [[0, 0, 1]] * 3), corner, **kwargs)


@pytest.mark.slow
def test_split_one_million_triangles_worst_case():
    """1M triangles (a 1000 x 500 grid, every face with its own tangent, the worst case: every
    corner becomes a vertex) split without running out of memory. Its speed is measured by
    ``benchmarks/tangents_cli.py --split-only``, not here."""

    nx, ny = 1000, 500
    idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    mesh = TriMesh(RNG.random((idx.size, 3)), faces, None, np.tile([0, 0, 1.0], (idx.size, 1)))
    corner = np.ones((faces.shape[0], 3, 4), np.float32)
    corner[..., :3] = RNG.normal(size=(faces.shape[0], 1, 3))
    out, t, s = split_vertices(mesh, corner)
    assert out.vertex_count == 3 * faces.shape[0]      # no two faces share a tangent


def test_split_without_normals_keeps_mitsubas_smooth_normals(scalar):
    """A mesh without normals gets, before splitting, the normals Mitsuba computes on the
    *unsplit* mesh, so the split vertices on a seam keep one smooth normal."""
    mesh = heightfield(nx=4, ny=3, bump=0.3, normals=False, mirror_right_half=True)
    out, _, _, source = split_vertices(mesh, per_face_corner_tangents(mesh), return_source=True)
    assert out.vertex_count > mesh.vertex_count
    mitsuba_normals = mitsuba_buffers(to_mitsuba(mesh))["vertex_normals"].reshape(-1, 3)
    np.testing.assert_allclose(out.normals, mitsuba_normals[source], atol=TOL.f32)


# ---------------------------------------------------------------------------------------
# to_mitsuba
# ---------------------------------------------------------------------------------------
def _points_at_barycentrics(mesh, faces, bary) -> np.ndarray:
    """(N, 3) points ``sum_k bary[:, k] * p[faces[:, k]]`` (float64)."""
    return np.einsum("nk,nkj->nj", bary, mesh.positions[mesh.faces[faces]].astype(np.float64))


def _hits(shape, points) -> dict[str, np.ndarray]:
    """Intersect rays straight down (-z) through ``points`` with ``shape``; numpy results.

    Keys: ``prim`` (N,), ``uv`` (N, 2), ``n`` (N, 3) shading normal, and ``vertex_tangent``
    (N, 3) / ``vertex_tsign`` (N,) when the shape has them. Works in scalar and JIT variants.
    """
    import mitsuba as mi

    scene = mi.load_dict({"type": "scene", "shape": shape})
    o = (np.asarray(points, np.float64) + [0, 0, 10]).astype(np.float32)
    names = [n for n in ("vertex_tangent", "vertex_tsign") if shape.has_attribute(n)]

    def evaluate(si) -> dict:
        out = {"prim": si.prim_index, "uv": si.uv, "n": si.sh_frame.n}
        for name in names:
            fn = si.shape.eval_attribute_3 if name == "vertex_tangent" else si.shape.eval_attribute_1
            out[name] = fn(name, si)
        return {k: np.array(v) for k, v in out.items()}

    if mi.variant().startswith("scalar"):
        rows = [evaluate(scene.ray_intersect(mi.Ray3f(mi.Point3f(*p), mi.Vector3f(0, 0, -1))))
                for p in o]
        return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(0, 0, -1)))
    return {k: (v.T if v.ndim == 2 else v) for k, v in evaluate(si).items()}


def test_to_mitsuba_fills_every_buffer(variant):
    """The mi.Mesh holds exactly the TriMesh's positions, faces, uvs, normals and attributes."""
    mesh = heightfield()
    t = RNG.normal(size=(mesh.vertex_count, 3)).astype(np.float32)
    s = np.where(RNG.random(mesh.vertex_count) < 0.5, -1, 1).astype(np.float32)
    shape = to_mitsuba(mesh, t, s, name="hf")
    assert (shape.vertex_count(), shape.face_count(), shape.id() or "hf") == (
        mesh.vertex_count, mesh.face_count, "hf")
    buf = mitsuba_buffers(shape)
    np.testing.assert_array_equal(buf["vertex_positions"], mesh.positions.reshape(-1))
    np.testing.assert_array_equal(buf["faces"], mesh.faces.reshape(-1))
    np.testing.assert_array_equal(buf["vertex_texcoords"], mesh.uvs.reshape(-1))
    np.testing.assert_array_equal(buf["vertex_normals"], mesh.normals.reshape(-1))
    np.testing.assert_array_equal(buf["vertex_tangent"], t.reshape(-1))
    np.testing.assert_array_equal(buf["vertex_tsign"], s)


def test_to_mitsuba_attributes_interpolate_at_ray_hits(variant):
    """eval_attribute_3('vertex_tangent') / _1('vertex_tsign') at ray hits equal the barycentric
    blend of the vertex values, and si.uv the blend of the uvs, on a bumpy height field."""
    mesh = heightfield(nx=6, ny=5, bump=0.25)
    t = RNG.normal(size=(mesh.vertex_count, 3)).astype(np.float32)
    s = np.where(RNG.random(mesh.vertex_count) < 0.5, -1, 1).astype(np.float32)
    n = 64
    faces = RNG.integers(0, mesh.face_count, n)
    bary = RNG.dirichlet([2, 2, 2], n)
    hit = _hits(to_mitsuba(mesh, t, s), _points_at_barycentrics(mesh, faces, bary))
    np.testing.assert_array_equal(hit["prim"].reshape(-1), faces)
    fv = mesh.faces[faces]
    np.testing.assert_allclose(hit["vertex_tangent"], np.einsum("nk,nkj->nj", bary, t[fv]),
                               atol=TOL.f32_pipeline)
    np.testing.assert_allclose(hit["vertex_tsign"].reshape(-1),
                               np.einsum("nk,nk->n", bary, s[fv]), atol=TOL.f32_pipeline)
    np.testing.assert_allclose(hit["uv"], np.einsum("nk,nkj->nj", bary, mesh.uvs[fv]),
                               atol=TOL.f32_pipeline)


def test_to_mitsuba_without_normals_matches_mitsubas_loader(variant, tmp_path):
    """normals=None: Mitsuba's own vertex normals, as its ply plugin computes them on load;
    face_normals=True: no vertex normals at all (flat shading)."""
    mesh = heightfield(normals=False)
    write_ply(tmp_path / "m.ply", mesh)
    import mitsuba as mi

    loaded = mitsuba_buffers(mi.load_dict({"type": "ply", "filename": str(tmp_path / "m.ply")}))
    ours = mitsuba_buffers(to_mitsuba(mesh))
    np.testing.assert_allclose(ours["vertex_normals"], loaded["vertex_normals"], atol=TOL.f32)
    assert not to_mitsuba(mesh, face_normals=True).has_vertex_normals()


@pytest.mark.parametrize("kwargs, match", [
    (dict(tangents=np.zeros((2, 3))), r"to_mitsuba: tangents has shape \(2, 3\); expected \(3, 3\)"),
    (dict(tsign=np.zeros(3)), r"to_mitsuba: tsign contains 0\.0; accepted values: -1 and \+1"),
    (dict(tangents=np.full((3, 3), np.nan)), r"to_mitsuba: tangents contains NaN or Inf"),
    (dict(face_normals=True), r"face_normals=True but the mesh has vertex normals"),
])
def test_to_mitsuba_rejects_bad_attributes(scalar, kwargs, match):
    """Wrong attribute shapes, non-finite values, signs other than +-1 and contradictory options
    raise ValueError naming the argument."""
    with pytest.raises(ValueError, match=match):
        to_mitsuba(TriMesh(_P, _F, None, [[0, 0, 1]] * 3), **kwargs)


# ---------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------
def test_ply_round_trip_through_mitsuba(variant, tmp_path):
    """write_ply -> Mitsuba's ply plugin: positions, faces, uvs, normals, vertex_tangent and
    vertex_tsign are the written values, and ray hits see the same attributes and shading frame
    as the mesh built by to_mitsuba."""
    import mitsuba as mi

    mesh = heightfield(nx=6, ny=4, bump=0.3, mirror_right_half=True)
    out, t, s = split_vertices(mesh, per_face_corner_tangents(mesh))
    path = write_ply(tmp_path / "mesh.ply", out, t, s)
    loaded = mi.load_dict({"type": "ply", "filename": str(path)})
    buf = mitsuba_buffers(loaded)
    np.testing.assert_array_equal(buf["vertex_positions"], out.positions.reshape(-1))
    np.testing.assert_array_equal(buf["faces"], out.faces.reshape(-1))
    np.testing.assert_array_equal(buf["vertex_texcoords"], out.uvs.reshape(-1))
    np.testing.assert_allclose(buf["vertex_normals"], out.normals.reshape(-1), atol=TOL.f32)
    np.testing.assert_array_equal(buf["vertex_tangent"], t.reshape(-1))
    np.testing.assert_array_equal(buf["vertex_tsign"], s)

    faces = RNG.integers(0, out.face_count, 32)
    points = _points_at_barycentrics(out, faces, RNG.dirichlet([2, 2, 2], 32))
    a, b = _hits(loaded, points), _hits(to_mitsuba(out, t, s), points)
    assert sorted(a) == sorted(b) == ["n", "prim", "uv", "vertex_tangent", "vertex_tsign"]
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=TOL.f32_pipeline, err_msg=key)


def test_ply_round_trip_with_our_reader(tmp_path):
    """write_ply -> read_ply returns the mesh bit for bit, and the tangent properties grouped as
    Mitsuba groups them (vertex_tangent (V, 3), vertex_tsign (V, 1))."""
    mesh = heightfield()
    t = RNG.normal(size=(mesh.vertex_count, 3)).astype(np.float32)
    s = np.where(RNG.random(mesh.vertex_count) < 0.5, -1, 1).astype(np.float32)
    back, attrs = read_ply(write_ply(tmp_path / "m.ply", mesh, t, s), return_attributes=True)
    for name in ("positions", "faces", "uvs", "normals"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mesh, name))
    assert sorted(attrs) == ["vertex_tangent", "vertex_tsign"]
    np.testing.assert_array_equal(attrs["vertex_tangent"], t)
    np.testing.assert_array_equal(attrs["vertex_tsign"], s[:, None])
    flipped = read_ply(tmp_path / "m.ply", flip_v=True)
    np.testing.assert_allclose(flipped.uvs[:, 1], 1 - mesh.uvs[:, 1], atol=TOL.f32)


_ASCII_PLY = """ply
format ascii 1.0
comment written by hand; end_header in a comment is not the end
obj_info hand-made
element vertex 5
property float x
property float y
property double z
property uchar red
property float s
property float t
element face 3
property list uchar int vertex_index
property uchar flags
element edge 1
property int vertex1
property int vertex2
end_header
0 0 0 255 0 0
1 0 0 0 1 0
1 1 0.5 7 1 1
0 1 0 9 0 1
0.5 2 1e-1 1 0.5 1.5
3 0 1 2 1
4 0 2 3 4 0
3 2 1 0 1
0 1
"""


def _binary_ply(endian: str, counts=(3, 4, 5)) -> bytes:
    """A binary PLY with double positions, uint indices and polygons of the given sizes."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[endian]
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [-1, 1, 0], [-1, 0, 0]], float)
    head = (f"ply\nformat {fmt} 1.0\nelement vertex 6\nproperty double x\nproperty double y\n"
            f"property double z\nproperty float nx\nproperty float ny\nproperty float nz\n"
            f"element face {len(counts)}\nproperty list uchar uint vertex_indices\n"
            f"element note 1\nproperty short value\nend_header\n").encode()
    body = b"".join(struct.pack(endian + "3d3f", *p, 0, 0, 1) for p in pos)
    for n in counts:
        body += struct.pack(endian + "B", n) + struct.pack(f"{endian}{n}I", *range(n))
    return head + body + struct.pack(endian + "h", -3)


def _fans(counts) -> np.ndarray:
    return np.array([[0, k, k + 1] for n in counts for k in range(1, n - 1)])


def test_read_ply_ascii_polygons_other_elements_and_uv_names(tmp_path):
    """ASCII PLY: mixed property types, s/t texture names, 'vertex_index', an extra face
    property, a trailing element, and a quad triangulated as a fan around its first corner."""
    path = tmp_path / "a.ply"
    path.write_text(_ASCII_PLY)
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [2, 1, 0]])
    np.testing.assert_allclose(mesh.positions[4], [0.5, 2, 0.1], atol=TOL.f32)
    np.testing.assert_array_equal(mesh.uvs[4], [0.5, 1.5])
    assert mesh.normals is None
    header, elements = plyio.read_ply_elements(path)
    assert header.comments[0].startswith("written by hand")
    np.testing.assert_array_equal(elements["vertex"]["red"], [255, 0, 7, 9, 1])
    assert elements["vertex"]["red"].dtype == np.uint8
    np.testing.assert_array_equal(elements["edge"]["vertex2"], [1])


@pytest.mark.parametrize("endian", ["<", ">"])
@pytest.mark.parametrize("counts", [(3, 3, 3), (4, 4), (3, 4, 5)])
def test_read_ply_binary_endianness_and_polygon_sizes(tmp_path, endian, counts):
    """Binary little/big-endian PLY with double positions, uint indices, uniform (fast path) and
    mixed (record-by-record path) polygon sizes, and an element after the faces."""
    path = tmp_path / "b.ply"
    path.write_bytes(_binary_ply(endian, counts))
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.faces, _fans(counts))
    np.testing.assert_array_equal(mesh.positions[1], [1, 0, 0])
    np.testing.assert_array_equal(mesh.normals, np.tile([0, 0, 1], (6, 1)))
    _, elements = plyio.read_ply_elements(path)
    assert elements["note"]["value"].tolist() == [-3]


def test_read_ply_agrees_with_mitsubas_loader_on_ascii(scalar, tmp_path):
    """On an ASCII triangle PLY (as other tools write them) our reader and Mitsuba's give the
    same positions, faces and uvs."""
    import mitsuba as mi

    mesh = heightfield()
    lines = ["ply", "format ascii 1.0", f"element vertex {mesh.vertex_count}",
             "property float x", "property float y", "property float z",
             "property float u", "property float v",
             f"element face {mesh.face_count}", "property list uchar int vertex_indices",
             "end_header"]
    lines += [" ".join(f"{x:.9g}" for x in (*p, *uv)) for p, uv in zip(mesh.positions, mesh.uvs)]
    lines += ["3 " + " ".join(map(str, f)) for f in mesh.faces]
    (tmp_path / "a.ply").write_text("\n".join(lines) + "\n")
    ours = read_ply(tmp_path / "a.ply")
    theirs = mitsuba_buffers(mi.load_dict({"type": "ply", "filename": str(tmp_path / "a.ply")}))
    np.testing.assert_array_equal(ours.positions.reshape(-1), theirs["vertex_positions"])
    np.testing.assert_array_equal(ours.faces.reshape(-1), theirs["faces"])
    np.testing.assert_array_equal(ours.uvs.reshape(-1), theirs["vertex_texcoords"])


@pytest.mark.parametrize("data, match", [
    (b"PLY\n", r"not a PLY file"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", r"no 'end_header' line"),
    (b"ply\nformat binary 1.0\nend_header\n", r"line 2 .*expected 'format"),
    (b"ply\nformat ascii 2.0\nend_header\n", r"unsupported version '2\.0'"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", r"unknown type 'quad'"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n", r"duplicate property 'x'"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n", r"file ends inside element 'vertex'"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 0\nproperty list uchar int vertex_indices\nend_header\n0 zero 0\n", r"not a number"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + bytes(12), r"file ends inside element 'vertex'"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n",
     r"PLY face 0 has 2 corners"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float w\n"
     b"element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n", r"vertex element lacks z"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n",
     r"faces\[0, 2\] = 5 is out of range"),
])
def test_read_ply_rejects_malformed_files(tmp_path, data, match):
    """Malformed headers, truncated bodies, bad tokens and invalid meshes raise ValueError
    naming the file and the problem."""
    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=match) as info:
        read_ply(path)
    assert str(path) in str(info.value)


def test_atomic_write_leaves_nothing_behind_on_failure(tmp_path):
    """A write that fails half-way leaves the existing file untouched and no temporary file;
    a missing output directory raises FileNotFoundError."""
    from mi_normalmap._util import atomic_write

    target = tmp_path / "m.ply"
    target.write_bytes(b"old")

    def broken(f):
        f.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["m.ply"]
    with pytest.raises(FileNotFoundError, match="output directory does not exist"):
        write_ply(tmp_path / "missing" / "m.ply", heightfield())


# ---------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------
_OBJ_VERTS = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
_OBJ_VT = "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
_OBJ_VN = "vn 0 0 2\nvn 0 0 1\nvn 0 1 1\nvn 1 0 1\n"


def _obj(tmp_path, text: str, name: str = "m.obj"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("face, has_uv, has_n", [
    ("f 1 2 3\n", False, False),
    ("f 1/1 2/2 3/3\n", True, False),
    ("f 1//1 2//2 3//3\n", False, True),
    ("f 1/1/1 2/2/2 3/3/3\n", True, True),
    ("f -4/-4/-4 -3/-3/-3 -2/-2/-2\n", True, True),     # negative: from the end so far
])
def test_obj_corner_formats(tmp_path, face, has_uv, has_n):
    """v, v/vt, v//vn, v/vt/vn and negative indices give the referenced values; normals are
    normalised (as Mitsuba's loader does)."""
    mesh = read_obj(_obj(tmp_path, _OBJ_VERTS + _OBJ_VT + _OBJ_VN + face))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])
    np.testing.assert_array_equal(mesh.positions, [[0, 0, 0], [1, 0, 0], [1, 1, 0]])
    assert (mesh.uvs is not None, mesh.normals is not None) == (has_uv, has_n)
    if has_uv:
        np.testing.assert_array_equal(mesh.uvs, [[0, 0], [1, 0], [1, 1]])
    if has_n:
        np.testing.assert_allclose(mesh.normals, [[0, 0, 1], [0, 0, 1], [0, 0.5**0.5, 0.5**0.5]],
                                   atol=TOL.f32)


def test_obj_negative_indices_count_back_from_elements_defined_so_far(tmp_path):
    """'f -3 -2 -1' after each group of three 'v' lines refers to that group, not the last."""
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 0 0 5\nv 1 0 5\nv 0 1 5\nf -3 -2 -1\n"
    mesh = read_obj(_obj(tmp_path, text))
    np.testing.assert_array_equal(mesh.positions[mesh.faces][:, :, 2], [[0, 0, 0], [5, 5, 5]])


@pytest.mark.parametrize("n", [4, 5, 7])
def test_obj_polygons_are_fans_keeping_winding(tmp_path, n):
    """An n-gon becomes n - 2 triangles (c0, ck, ck+1) with the polygon's normal direction."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    verts = "".join(f"v {np.cos(a):.9g} {np.sin(a):.9g} 0\nvt {a:.9g} 0\n" for a in ang)
    face = "f " + " ".join(f"{i}/{i}" for i in range(1, n + 1)) + "\n"
    mesh = read_obj(_obj(tmp_path, verts + face))
    np.testing.assert_array_equal(mesh.faces, _fans([n]))
    p = mesh.positions[mesh.faces].astype(np.float64)
    assert np.all(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, 2] > 0)


def test_obj_corners_with_different_vt_or_vn_become_distinct_vertices(tmp_path):
    """Two triangles share positions 1 and 3 but not their vt (a UV seam) -> 6 vertices; corners
    with the same (v, vt, vn) (the third triangle) share one vertex; positions are duplicated."""
    text = _OBJ_VERTS + _OBJ_VT + "vt 0.5 0.5\nvt 0.25 0.5\nf 1/1 2/2 3/3\nf 1/5 3/6 4/4\nf 1/1 3/3 2/2\n"
    mesh = read_obj(_obj(tmp_path, text))
    assert mesh.vertex_count == 6
    np.testing.assert_array_equal(mesh.positions[mesh.faces[0]], mesh.positions[mesh.faces[2]][[0, 2, 1]])
    np.testing.assert_array_equal(mesh.positions[mesh.faces[1]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(mesh.uvs[mesh.faces[1]], [[0.5, 0.5], [0.25, 0.5], [0, 1]])
    assert len(set(mesh.faces[0]) & set(mesh.faces[1])) == 0


def test_obj_statements_continuations_comments_and_materials(tmp_path):
    """Comments, '\\' continuations, 'v x y z w', vertex colours, 'vt u' (v = 0), usemtl per face,
    mtllib names, and ignored statements counted."""
    text = ("# header\nmtllib a.mtl b.mtl\no thing\ng group\ns 1\n"
            "v 0 0 0 1\nv 1 0 0 0.5 0.5 0.5\nv 1 1 0   # trailing comment\nv 0 1 0\n"
            "vt 0.25\nvt 1 0\nvt 1 1 0\nvt 0 1\n"
            "f 1/1 2/2 \\\n  3/3\nusemtl brick\nf 1/1 3/3 4/4\nusemtl wood\nl 1 2\nusemtl brick\n"
            "f 4/4 3/3 2/2\n")
    data = objio.parse_obj(_obj(tmp_path, text))
    np.testing.assert_array_equal(data.positions[data.faces[0]], [[0, 0, 0], [1, 0, 0], [1, 1, 0]])
    np.testing.assert_array_equal(data.uvs[data.faces[0, 0]], [0.25, 0])
    assert data.materials == ("brick", "wood")
    np.testing.assert_array_equal(data.face_material, [-1, 0, 0])
    assert data.mtllibs == ("a.mtl", "b.mtl")
    assert data.skipped == {"o": 1, "g": 1, "s": 1, "l": 1}
    np.testing.assert_array_equal(data.polygon, [0, 1, 2])


def test_obj_flip_v_and_agreement_with_mitsubas_loader(scalar, tmp_path):
    """flip_v=True gives v -> 1 - v; with it, every face corner's position, uv and normal equal
    those of Mitsuba's obj plugin (default flip_tex_coords=true), quads and uv seams included."""
    import mitsuba as mi

    text = (_OBJ_VERTS + "v 2 0 0.5\nv 2 1 0.5\n" + _OBJ_VT + "vt 0.3 0.2\nvt 0.3 0.9\n"
            + _OBJ_VN + "f 1/1/1 2/2/2 3/3/3 4/4/4\nf 2/5/2 5/1/3 6/6/4 3/3/2\n")
    path = _obj(tmp_path, text)
    plain, flipped = read_obj(path), read_obj(path, flip_v=True)
    np.testing.assert_allclose(flipped.uvs[:, 1], 1 - plain.uvs[:, 1], atol=TOL.f32)
    buf = mitsuba_buffers(mi.load_dict({"type": "obj", "filename": str(path)}))
    theirs_f = buf["faces"].reshape(-1, 3)
    for ours, key, dim in ((flipped.positions, "vertex_positions", 3),
                           (flipped.uvs, "vertex_texcoords", 2),
                           (flipped.normals, "vertex_normals", 3)):
        np.testing.assert_allclose(ours[flipped.faces], buf[key].reshape(-1, dim)[theirs_f],
                                   atol=TOL.f32, err_msg=key)


@pytest.mark.parametrize("fmt", ["{v}", "{v}/{t}", "{v}//{n}", "{v}/{t}/{n}"])
@pytest.mark.parametrize("negative", [False, True])
def test_obj_bulk_and_per_corner_parsers_agree(fmt, negative):
    """The bulk corner parser (one numpy pass, taken for uniformly formatted files) resolves
    every corner exactly as the per-corner parser, negative indices included."""
    rng = np.random.default_rng(len(fmt) + negative)
    lines = []
    for size in (3, 4, 5, 3, 6):
        lines += [f"v {x} 0 0\nvt {x} 1\nvn 0 0 {x + 1}" for x in rng.random(3)]
        n_def = sum(1 for ln in lines for part in ln.split("\n") if part.startswith("v "))
        idx = rng.integers(1, n_def + 1, (size, 3))
        if negative:
            idx = idx - n_def - 1
        lines.append("f " + " ".join(fmt.format(v=a, t=b, n=c) for a, b, c in idx))
    scan = objio._Scan("synthetic.obj", "\n".join(lines) + "\n")
    bulk = objio._corners_fast(scan)
    assert bulk is not None
    per_corner = objio._corners_slow(scan)
    for a, b in zip(bulk, per_corner):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("text, match", [
    (_OBJ_VERTS + "f 0 1 2\n", r":5: v index 0 is invalid: OBJ indices start at 1"),
    (_OBJ_VERTS + "f 1 2 9\n", r":5: face references v 9, but the file defines 4 v"),
    (_OBJ_VERTS + "f 1/3 2/1 3/1\n", r":5: face references vt 3, but the file defines 0 vt"),
    (_OBJ_VERTS + "f -5 1 2\n", r":5: v index -5 is invalid.*4 v element\(s\) defined so far"),
    (_OBJ_VERTS + "f 1 2\n", r":5: a face needs at least 3 corners, got 2"),
    (_OBJ_VERTS + "f 1/1/1/1 2 3\n", r"face corner '1/1/1/1' is not one of"),
    (_OBJ_VERTS + "f 1 x 3\n", r"v index 'x' that is not an integer"),
    ("v 0 0 zero\n", r":1: 'v' has a value that is not a number"),
    ("v 0 0\n", r":1: 'v' needs at least 3 numbers"),
    (_OBJ_VERTS, r"has no faces"),
    (_OBJ_VERTS + "vn 0 0 0\nf 1//1 2//1 3//1\n", r"normal vn 1 has zero length"),
    ("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"vertex position v 1 is not finite"),
])
def test_obj_rejects_malformed_files_naming_the_line(tmp_path, text, match):
    """Bad indices, short faces, bad numbers, no faces, zero normals: ValueError naming file:line."""
    path = _obj(tmp_path, text)
    with pytest.raises(ValueError, match=match) as info:
        read_obj(path)
    assert str(path) in str(info.value)


def test_obj_mixed_attributes_warn(tmp_path):
    """Corners without vt among corners with vt get uv (0, 0); corners without vn make the file's
    normals unused; both with a warning that says so."""
    text = _OBJ_VERTS + _OBJ_VT + _OBJ_VN + "f 1/2/1 2/2/1 3/2/1\nf 1 3 4\n"
    with pytest.warns(UserWarning) as record:
        mesh = read_obj(_obj(tmp_path, text))
    messages = " ".join(str(w.message) for w in record)
    assert "3 of 6 face corners have no texture coordinate" in messages
    assert "3 of 6 face corners have no normal" in messages
    assert mesh.normals is None
    np.testing.assert_array_equal(mesh.uvs[mesh.faces[1]], np.zeros((3, 2)))
    np.testing.assert_array_equal(mesh.uvs[mesh.faces[0]], np.tile([1, 0], (3, 1)))


@pytest.mark.parametrize("flip_v", [False, True])
def test_obj_write_read_round_trip(tmp_path, flip_v):
    """write_obj -> read_obj with the same flip_v returns the mesh bit for bit (vertex order
    included); with flip_v the file holds 1 - v."""
    mesh = heightfield(nx=3, ny=2)
    mesh = TriMesh(mesh.positions, mesh.faces, mesh.uvs * np.float32(0.37) + np.float32(0.1),
                   mesh.normals)
    path = write_obj(tmp_path / "m.obj", mesh, flip_v=flip_v)
    back = read_obj(path, flip_v=flip_v)
    for name in ("positions", "faces", "normals"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mesh, name))
    np.testing.assert_allclose(back.uvs, mesh.uvs, atol=0 if not flip_v else TOL.f32)
    raw = read_obj(path)
    expected_v = 1 - mesh.uvs[:, 1] if flip_v else mesh.uvs[:, 1]
    np.testing.assert_allclose(raw.uvs[:, 1], expected_v, atol=TOL.f32)


# ---------------------------------------------------------------------------------------
# npz and file dispatch
# ---------------------------------------------------------------------------------------
def test_npz_round_trip(tmp_path):
    """write_npz -> read_npz returns the mesh and the (F, 3, 4) tangents bit for bit; a file
    without tangents gives None; a mesh without uvs/normals stays without."""
    mesh = heightfield()
    corner = per_face_corner_tangents(mesh)
    back, t = read_npz(write_npz(tmp_path / "a.npz", mesh, corner), return_tangents=True)
    for name in ("positions", "faces", "uvs", "normals"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mesh, name))
    np.testing.assert_array_equal(t, corner)
    bare = TriMesh(mesh.positions, mesh.faces)
    back, t = read_npz(write_npz(tmp_path / "b.npz", bare), return_tangents=True)
    assert back.uvs is None and back.normals is None and t is None
    with np.load(tmp_path / "a.npz") as z:
        assert sorted(z.files) == ["faces", "normals", "positions", "tangents", "uvs"]


@pytest.mark.parametrize("arrays, match", [
    (dict(positions=np.zeros((3, 3))), r"npz lacks faces \(required: positions, faces"),
    (dict(positions=np.zeros((3, 3)), faces=np.array([[0, 1, 5]])), r"faces\[0, 2\] = 5 is out of range"),
    (dict(positions=np.zeros((3, 3)), faces=np.array([[0, 1, 2]]), tangents=np.zeros((2, 3, 4))),
     r"tangents has shape \(2, 3, 4\); expected \(1, 3, 4\)"),
])
def test_read_npz_rejects_incomplete_files(tmp_path, arrays, match):
    """Missing keys, invalid mesh data and misshapen tangents raise ValueError naming the file."""
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=match):
        read_npz(tmp_path / "bad.npz", return_tangents=True)


def test_read_mesh_dispatch_and_errors(tmp_path):
    """read_mesh picks the reader by extension (any case), flips v by default only for OBJ, and
    names the path and the accepted extensions for an unknown one."""
    mesh = heightfield(nx=2, ny=2)
    write_obj(tmp_path / "m.OBJ", mesh)
    write_ply(tmp_path / "m.ply", mesh)
    write_npz(tmp_path / "m.npz", mesh)
    np.testing.assert_allclose(read_mesh(tmp_path / "m.OBJ").uvs[:, 1], 1 - mesh.uvs[:, 1],
                               atol=TOL.f32)
    np.testing.assert_array_equal(read_mesh(tmp_path / "m.OBJ", flip_v=False).uvs, mesh.uvs)
    np.testing.assert_array_equal(read_mesh(tmp_path / "m.ply").uvs, mesh.uvs)
    np.testing.assert_array_equal(read_mesh(tmp_path / "m.npz").uvs, mesh.uvs)
    np.testing.assert_allclose(read_mesh(tmp_path / "m.npz", flip_v=True).uvs[:, 1],
                               1 - mesh.uvs[:, 1], atol=TOL.f32)
    with pytest.raises(ValueError, match=r"mesh .*m\.stl: unknown mesh format '\.stl' "
                                         r"\(accepted: \.obj, \.ply, \.npz\)"):
        read_mesh(tmp_path / "m.stl")
    with pytest.raises(FileNotFoundError):
        read_mesh(tmp_path / "missing.ply")


# ---------------------------------------------------------------------------------------
# compute_tangents_file (the `mi-normalmap tangents` verb)
# ---------------------------------------------------------------------------------------
def test_tangents_file_obj_to_ply_renders_like_the_obj(scalar, tmp_path):
    """OBJ (mirrored right half) -> PLY: Mitsuba's ply plugin sees, at every face corner, the
    uvs its obj plugin gives the OBJ (v flipped), the corner's MikkTSpace tangent as
    vertex_tangent and its sign as vertex_tsign; the mirrored seam was split."""
    import mitsuba as mi

    from mi_normalmap.tangents import corner_tangents

    obj = write_obj(tmp_path / "m.obj", heightfield(nx=4, ny=3, mirror_right_half=True))
    result = meshes.compute_tangents_file(obj, tmp_path / "m.ply")
    assert result.flip_v and result.method == "mikktspace"
    assert result.vertex_count_out > result.vertex_count_in and result.negative_w > 0
    ply = mitsuba_buffers(mi.load_dict({"type": "ply", "filename": str(result.path)}))
    ref = mitsuba_buffers(mi.load_dict({"type": "obj", "filename": str(obj)}))
    pf, rf = ply["faces"].reshape(-1, 3), ref["faces"].reshape(-1, 3)
    np.testing.assert_array_equal(ply["vertex_texcoords"].reshape(-1, 2)[pf],
                                  ref["vertex_texcoords"].reshape(-1, 2)[rf])
    mesh = read_obj(obj, flip_v=True)
    corner = corner_tangents(mesh.positions, mesh.uvs, mesh.faces, mesh.normals)
    assert np.all(angle_deg(ply["vertex_tangent"].reshape(-1, 3)[pf], corner[..., :3])
                  <= ANGLE_TOL_DEG + TOL.f32_angle_deg)
    np.testing.assert_array_equal(ply["vertex_tsign"][pf], corner[..., 3])


@pytest.mark.parametrize("method", ["per_face", "mitsuba", "average", "mikktspace"])
def test_tangents_file_v_flip_flips_every_w(tmp_path, method):
    """Flipping v (the OBJ default) mirrors the UV layout: the tangents stay, every w changes
    sign, and the npz holds the uvs the tangents were computed in."""
    mesh = heightfield(nx=4, ny=3, mirror_right_half=True)
    obj = write_obj(tmp_path / "m.obj", mesh)
    flipped = meshes.compute_tangents_file(obj, tmp_path / "f.npz", method)
    plain = meshes.compute_tangents_file(obj, tmp_path / "p.npz", method, flip_v=False)
    assert (flipped.flip_v, plain.flip_v) == (True, False)
    (mf, tf), (mp, tp) = (read_npz(r.path, return_tangents=True) for r in (flipped, plain))
    np.testing.assert_array_equal(mp.uvs, mesh.uvs)
    np.testing.assert_allclose(mf.uvs[:, 1], 1 - mesh.uvs[:, 1], atol=TOL.f32)
    assert np.all(angle_deg(tf[..., :3], tp[..., :3]) <= TOL.uv_flip_angle_deg)
    np.testing.assert_array_equal(tf[..., 3], -tp[..., 3])
    assert flipped.negative_w + plain.negative_w == 3 * mesh.face_count


def test_tangents_file_ply_to_npz_keeps_the_mesh(tmp_path):
    """PLY -> npz (no flip by default): the npz holds the PLY's mesh and exactly the tangents
    corner_tangents computes for it."""
    from mi_normalmap.tangents import corner_tangents

    mesh = heightfield()
    result = meshes.compute_tangents_file(write_ply(tmp_path / "m.ply", mesh), tmp_path / "m.npz",
                                          "average")
    back, t = read_npz(result.path, return_tangents=True)
    for name in ("positions", "faces", "uvs", "normals"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mesh, name))
    np.testing.assert_array_equal(t, corner_tangents(mesh.positions, mesh.uvs, mesh.faces,
                                                     mesh.normals, method="average"))
    assert not result.flip_v and result.vertex_count_out == mesh.vertex_count


@pytest.mark.parametrize("src, dst, method, error, match", [
    ("m.ply", "out.obj", "mikktspace", ValueError, r".*out\.obj: OBJ cannot store tangents; write \.ply"),
    ("m.ply", "out.stl", "mikktspace", ValueError, r"output .*out\.stl: unknown mesh format '\.stl' \(accepted: \.ply, \.npz\)"),
    ("m.txt", "out.ply", "mikktspace", ValueError, r"mesh .*m\.txt: unknown mesh format '\.txt' \(accepted: \.obj, \.ply, \.npz\)"),
    ("m.ply", "out.ply", "bogus", ValueError, r"method 'bogus': unknown tangent method \(accepted: per_face, mitsuba, average, mikktspace\)"),
    ("missing.ply", "out.ply", "mikktspace", FileNotFoundError, r"missing\.ply"),
])
def test_tangents_file_rejects_bad_arguments(tmp_path, src, dst, method, error, match):
    """Bad extensions, OBJ output, unknown methods and missing inputs raise before any work,
    naming the argument and what is accepted; no output file appears."""
    write_ply(tmp_path / "m.ply", heightfield(nx=2, ny=2))
    (tmp_path / "m.txt").write_text("not a mesh")
    with pytest.raises(error, match=match):
        meshes.compute_tangents_file(tmp_path / src, tmp_path / dst, method)
    assert not (tmp_path / dst).exists()


@pytest.mark.parametrize("kind", ["rotate-scale", "mirror", "shear"])
def test_transform_mesh_keeps_tangent_frames_attached_to_the_surface(kind):
    """transform_mesh bakes a to_world the way Mitsuba's loaders treat positions and normals
    (affine / inverse transpose) and extends it to tangents: t' is along L t (a surface
    direction), n' stays orthogonal to the transformed surface, and the bitangent
    w' cross(n', t') still points along +dp/dv, i.e. w flips exactly for a mirroring L."""
    rng = np.random.default_rng(3)
    mesh = heightfield(5, 4, bump=0.0)          # planar: tangents along +u, bitangent +v
    t = np.tile([1.0, 0.0, 0.0], (mesh.vertex_count, 1))
    w = np.where(rng.random(mesh.vertex_count) < 0.5, -1.0, 1.0)
    b = w[:, None] * np.cross(mesh.normals, t)          # the bitangent each sign encodes
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]])
    linear = {"rotate-scale": rot @ np.diag([2.0, 0.5, 3.0]),
              "mirror": rot @ np.diag([-1.0, 1.0, 1.0]),
              "shear": np.array([[1.0, 0.6, 0.2], [0.0, 1.0, 0.3], [0.0, 0.0, 1.5]])}[kind]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = linear, [0.3, -2.0, 5.0]
    moved, t2, w2 = meshes.transform_mesh(mesh, m, t, w)
    np.testing.assert_allclose(moved.positions, mesh.positions @ linear.T + m[:3, 3], atol=1e-5)
    lt = t @ linear.T
    np.testing.assert_allclose(t2, lt / np.linalg.norm(lt, axis=1, keepdims=True), atol=TOL.f32)
    edges = (moved.positions[mesh.faces[:, 1]] - moved.positions[mesh.faces[:, 0]])
    assert np.abs(np.einsum("ij,ij->i", moved.normals[mesh.faces[:, 0]], edges)).max() < 1e-5
    assert np.abs(np.linalg.norm(moved.normals, axis=1) - 1).max() < TOL.f32
    b2 = w2[:, None] * np.cross(moved.normals, t2)
    assert (np.einsum("ij,ij->i", b2, b @ linear.T) > 0).all()
    assert (w2 == w * np.sign(np.linalg.det(linear))).all()


def test_transform_mesh_rejects_bad_matrices():
    """A singular, non-affine or wrongly shaped matrix is refused by name."""
    mesh = heightfield()
    with pytest.raises(ValueError, match="singular"):
        meshes.transform_mesh(mesh, np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="affine"):
        meshes.transform_mesh(mesh, np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"shape \(3, 3\)"):
        meshes.transform_mesh(mesh, np.eye(3))


def test_transform_mesh_reverses_winding_of_a_mirroring_transform_only():
    """A mirroring transform (det < 0) swaps corners 1 and 2 of every face, so the face normal
    cross(p1 - p0, p2 - p0) keeps pointing where the transformed normals point; a rotation
    or scale keeps the faces as they are."""
    mesh = heightfield(5, 4)
    for linear, reversed_ in ((np.diag([-1.0, 1.0, 1.0]), True),
                              (np.diag([2.0, 0.5, 3.0]), False),
                              (np.diag([-1.0, -1.0, 1.0]), False)):
        m = np.eye(4)
        m[:3, :3] = linear
        moved, _, _ = meshes.transform_mesh(mesh, m)
        want = mesh.faces[:, [0, 2, 1]] if reversed_ else mesh.faces
        np.testing.assert_array_equal(moved.faces, want)
        p = moved.positions[moved.faces].astype(np.float64)
        face_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        assert (np.einsum("ij,ij->i", face_n, moved.normals[moved.faces].mean(1)) > 0).all()


@pytest.mark.parametrize("kind", ["mirror", "rotate-scale"])
def test_tangents_recomputed_after_transform_mesh_agree_with_transformed_ones(kind):
    """MikkTSpace on the transformed mesh equals the transformed MikkTSpace frames of the
    original (up to the non-uniform scale, which rotates tangents in the plane: a mirror and a
    rotation are exact), signs included: the winding reversal keeps the sign consistent."""
    from mi_normalmap.tangents import corner_tangents

    mesh = heightfield(6, 4, mirror_right_half=True)
    corner = corner_tangents(mesh.positions, mesh.uvs, mesh.faces, mesh.normals)
    split, t, w = meshes.split_vertices(mesh, corner)
    rot = np.array([[0.6, -0.8, 0.0], [0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])
    linear = rot @ np.diag([-1.0, 1.0, 1.0]) if kind == "mirror" else rot
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = linear, [1.0, 2.0, -0.5]
    moved, t2, w2 = meshes.transform_mesh(split, m, t, w)
    again = corner_tangents(moved.positions, moved.uvs, moved.faces, moved.normals)
    t_corner = t2[moved.faces]
    cos = np.einsum("fki,fki->fk", again[..., :3], t_corner)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < TOL.mikk_angle_deg
    np.testing.assert_array_equal(again[..., 3], w2[moved.faces])


def test_to_mitsuba_snaps_signs_within_rounding_of_one(scalar):
    """Signs within SIGN_TOL of +-1 (e.g. 0.99999 from another tool) are accepted as +-1;
    0.5 is still refused."""
    mesh = TriMesh(_P, _F, None, [[0, 0, 1]] * 3)
    m = to_mitsuba(mesh, np.tile([1.0, 0, 0], (3, 1)), [0.99999, -0.9999999, 1.0])
    got = np.asarray(m.attribute_buffer("vertex_tsign"))
    np.testing.assert_array_equal(got, [1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r"tsign contains 0\.5; accepted values: -1 and \+1"):
        to_mitsuba(mesh, np.tile([1.0, 0, 0], (3, 1)), [0.5, 1.0, 1.0])


@pytest.mark.parametrize("index_type", ["char", "uchar", "short", "ushort", "int", "uint",
                                        "float", "double"])
@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_read_ply_triangles_give_what_the_fan_path_gives(tmp_path, index_type, fmt):
    """A triangles-only PLY takes its faces straight from the index list (no fan gather):
    the same uint32 faces as triangulating it as fans, for every index type (float index
    lists keep the fan path's conversion), and the same error for a negative index."""
    from mi_normalmap.io._polygons import fan_triangulate

    faces = np.array([[0, 1, 2], [2, 1, 3], [3, 1, 0]])
    head = (f"ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(faces)}\n"
            f"property list uchar {index_type} vertex_indices\nend_header\n").encode()
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    for bad in (False, True):
        f = faces.copy()
        if bad and index_type in ("char", "short", "int", "float", "double"):
            f[1, 2] = -1
        elif bad:
            continue
        if fmt == "ascii":
            body = "".join(" ".join(map(str, p)) + "\n" for p in pos.tolist())
            body += "".join("3 " + " ".join(map(str, r)) + "\n" for r in f.tolist())
            data = head + body.encode()
        else:
            code = {"char": "b", "uchar": "B", "short": "h", "ushort": "H", "int": "i",
                    "uint": "I", "float": "f", "double": "d"}[index_type]
            data = head + pos.tobytes() + b"".join(struct.pack("<B3" + code, 3, *r)
                                                    for r in f.tolist())
        path = tmp_path / f"t_{fmt}_{index_type}_{bad}.ply"
        path.write_bytes(data)
        lists = plyio.read_ply_elements(path)[1]["face"]["vertex_indices"]
        tri, _ = fan_triangulate(lists.counts)
        try:
            want = TriMesh(pos, lists.values.astype(np.int64)[tri]).faces
        except ValueError as exc:
            with pytest.raises(ValueError) as got:
                read_ply(path)
            assert str(got.value) == f"{path}: {exc}"
            continue
        got = read_ply(path).faces
        assert got.dtype == want.dtype == np.uint32
        np.testing.assert_array_equal(got, want)


def test_write_ply_in_scratch_memory_writes_the_same_bytes(tmp_path):
    """Records built in a caller's scratch array (the tangents file's corner tangents) give
    the file written without it, byte for byte; a scratch too small or read-only is not
    used (and not written to)."""
    mesh = heightfield()
    rng = np.random.default_rng(5)
    t = rng.normal(size=(mesh.vertex_count, 3)).astype(np.float32)
    s = np.where(rng.random(mesh.vertex_count) < 0.5, -1.0, 1.0).astype(np.float32)
    plain = (write_ply(tmp_path / "a.ply", mesh, t, s)).read_bytes()
    big = np.full((4 * mesh.face_count, 3, 4), 7.0, np.float32)
    assert (write_ply(tmp_path / "b.ply", mesh, t, s, scratch=big)).read_bytes() == plain
    assert not np.all(big == 7.0)                               # it was used
    small = np.full(10, 7.0, np.float32)
    frozen = np.full((4 * mesh.face_count, 3, 4), 7.0, np.float32)
    frozen.flags.writeable = False
    for scratch in (small, frozen):
        assert (write_ply(tmp_path / "c.ply", mesh, t, s, scratch=scratch)).read_bytes() == plain
        assert np.all(scratch == 7.0)


@pytest.mark.parametrize("endian, fmt", [("<", "binary_little_endian"), (">", "binary_big_endian")])
def test_ply_columns_without_copies_are_the_same_values(tmp_path, endian, fmt):
    """read_ply_elements(copy=False) (read_ply's call) gives the values of the default
    call; the default's columns stay writable copies in the machine's byte order; the mesh
    read_ply returns owns writable arrays (never a view into the file's bytes), also where
    the file is big-endian."""
    rng = np.random.default_rng(3)
    nv = 50
    rec = np.zeros(nv, [("x", endian + "f4"), ("y", endian + "f4"), ("z", endian + "f4"),
                        ("nx", endian + "f4"), ("ny", endian + "f4"), ("nz", endian + "f4"),
                        ("u", endian + "f4"), ("v", endian + "f4"), ("q", endian + "f8")])
    for name in rec.dtype.names:
        rec[name] = rng.random(nv)
    faces = rng.integers(0, nv, (40, 3))
    frec = np.zeros(40, [("n", "u1"), ("i", endian + "i4", (3,))])
    frec["n"], frec["i"] = 3, faces
    props = "".join(f"property {'double' if n == 'q' else 'float'} {n}\n" for n in rec.dtype.names)
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {nv}\n{props}element face 40\n"
            "property list uchar int vertex_indices\nend_header\n").encode()
    path = tmp_path / "m.ply"
    path.write_bytes(head + rec.tobytes() + frec.tobytes())
    _, copied = plyio.read_ply_elements(path)
    _, viewed = plyio.read_ply_elements(path, copy=False)
    for name in rec.dtype.names:
        np.testing.assert_array_equal(viewed["vertex"][name], copied["vertex"][name])
        col = copied["vertex"][name]
        assert col.flags.writeable and col.flags.c_contiguous and col.dtype.isnative
    mesh = read_mesh(path)
    for arr in (mesh.positions, mesh.normals, mesh.uvs, mesh.faces):
        assert arr.flags.writeable and arr.dtype.isnative     # (a view of the bytes is not)
    np.testing.assert_array_equal(mesh.positions[:, 0], rec["x"].astype(np.float32))
    np.testing.assert_array_equal(mesh.uvs[:, 1], rec["v"].astype(np.float32))
    np.testing.assert_array_equal(mesh.faces, faces)
    mesh.positions[0, 0] = 7.0                      # writable: not the file's bytes
