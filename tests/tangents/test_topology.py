"""The compiled MikkTSpace topology builder against the numpy one, and the topology cache.

The compiled builder (:mod:`mi_normalmap.tangents.topology_kernels`) must reproduce every
array of the numpy builder exactly (same group numbering, same sum plan), on the MikkTSpace
fixtures (mirrored UVs, GWA and degenerate triangles, seams) and on random meshes that
exercise welding, non-manifold edges and zero-area UVs far more than any asset would. The
cache must return a topology only for a mesh whose arrays are equal to the one it was built
for.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mi_normalmap.tangents import topology as TT
from mi_normalmap import tangents as T
from mi_normalmap.tangents.inputs import check_arrays, check_mesh
from mi_normalmap.tangents.numpy_baseline import vertex_normals
from tests.support import DATA

FIXTURES = sorted(p.stem.removeprefix("mikktspace_") for p in DATA.glob("mikktspace_*.npz"))
TOPOLOGY_ARRAYS = ("faces", "weld", "degenerate", "contrib_faces", "face_sign",
                   "corner_group", "corner_out", "corner_sign")
PLAN_ARRAYS = ("pair", "pair_group", "pair_vertex", "pair_sign")

needs_numba = pytest.mark.skipif(not TT.numba_available(), reason="Numba not importable")
pytestmark = needs_numba


def _both(P, UV, F, N):
    P, UV, F, N = check_mesh(P, UV, F, N, where="test")
    if N is None:
        N = vertex_normals(P, F)
    return TT.build_topology(P, UV, F, N, impl="numpy"), TT.build_topology(P, UV, F, N,
                                                                            impl="numba")


def assert_same_topology(a, b, plan_a=None, plan_b=None, *, same_plan_dtypes=False):
    """Every array of two topologies equal (dtype, shape, values), and of their sum plans
    (by default ``a``'s from the numpy builder, ``b``'s compiled: the pair arrays' values
    equal, their dtypes may differ: compiled pairs are uint32)."""
    for name in ("n_vertices", "n_faces", "has_uvs", "n_groups", "n_sequential"):
        assert getattr(a, name) == getattr(b, name), name
    for name in TOPOLOGY_ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    pa = TT.sum_plan(a, impl="numpy") if plan_a is None else plan_a
    pb = TT.sum_plan(b, impl="numba") if plan_b is None else plan_b
    assert len(pa.tables) == len(pb.tables)
    for x, y in zip(pa.tables, pb.tables):
        assert x.dtype == y.dtype == np.uint32 and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    for name in PLAN_ARRAYS:
        x, y = getattr(pa, name), getattr(pb, name)
        assert not same_plan_dtypes or x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("name", FIXTURES)
def test_compiled_builder_matches_numpy_on_fixtures(name):
    d = np.load(DATA / f"mikktspace_{name}.npz")
    assert_same_topology(*_both(d["positions"], d["uvs"], d["faces"], d["normals"]))


@st.composite
def grid_meshes(draw):
    """Small meshes on a coarse value grid: many exactly equal positions / UVs / normals
    (welding, seams), repeated and flipped faces (non-manifold edges, mixed orientation),
    zero-area UVs (GWA) and repeated corners (degenerate)."""
    V = draw(st.integers(3, 30))
    nF = draw(st.integers(1, 60))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    P = rng.integers(0, draw(st.integers(2, 5)), (V, 3)).astype(np.float32) * 0.5
    P[rng.random((V, 3)) < 0.1] *= -0.0                           # -0.0 welds with +0.0
    UV = rng.integers(0, draw(st.integers(1, 4)), (V, 2)).astype(np.float32) * 0.5
    N = rng.normal(size=(V, 3)).astype(np.float32)
    N[rng.random(V) < 0.5] = (0, 0, 1)
    F = rng.integers(0, V, (nF, 3))
    if nF > 2 and draw(st.booleans()):
        F[nF // 2:] = F[:nF - nF // 2][:, ::-1]                  # opposite copies of faces
    return (P, UV if draw(st.booleans()) else None, F, N if draw(st.booleans()) else None)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grid_meshes())
def test_compiled_builder_matches_numpy_on_random_meshes(mesh):
    assert_same_topology(*_both(*mesh))


def test_compiled_builder_handles_big_fans():
    """A vertex with 40 corners in one group: the chunked levels of the sum plan."""
    n = 40
    phi = 2 * np.pi * np.arange(n) / n
    P = np.concatenate([[[0, 0, 0]], np.stack([np.cos(phi), np.sin(phi), 0 * phi], 1)])
    F = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
    UV = 0.5 + 0.4 * P[:, :2]
    a, b = _both(P.astype(np.float32), UV.astype(np.float32), F, None)
    assert len(TT.sum_plan(b).tables) > 1
    assert_same_topology(a, b)


def test_compiled_buffers_are_aligned_for_zero_copy_upload():
    d = np.load(DATA / "mikktspace_bumpy_irregular.npz")
    P, UV, F, N = check_mesh(d["positions"], d["uvs"], d["faces"], d["normals"], where="t")
    topo = TT.build_topology(P, UV, F, N, impl="numba", unit=False)
    plan = TT.sum_plan(topo, impl="numba")
    for arr in (topo.faces, topo.contrib_faces, plan.pair, *plan.tables[-1]):
        assert arr.ctypes.data % 64 == 0


def test_build_rejects_zero_normal_with_the_row():
    d = np.load(DATA / "mikktspace_grid.npz")
    N = d["normals"].copy()
    N[5] = 0
    with pytest.raises(ValueError, match=r"normals\[5\].*zero length"):
        T.TangentTopology.build(d["positions"], d["uvs"], d["faces"], N)


# ---------------------------------------------------------------------------------------
# The cache
# ---------------------------------------------------------------------------------------
@pytest.fixture
def mesh():
    d = np.load(DATA / "mikktspace_bumpy_irregular.npz")
    return [np.ascontiguousarray(d[k]) for k in ("positions", "uvs", "faces", "normals")]


@pytest.mark.usefixtures("llvm")
def test_cache_hit_only_for_equal_content(mesh):
    T.clear_topology_cache()
    first = T.corner_tangents(*mesh)
    assert len(TT._CACHE) == 1
    key = TT.topology_key(*check_arrays(*mesh, where="t"))
    topo = TT.cache_get(key)
    again = T.corner_tangents(*[a.copy() for a in mesh])            # equal copies: a hit
    assert len(TT._CACHE) == 1 and TT.cache_get(key) is topo
    np.testing.assert_array_equal(first, again)
    for i in range(4):                                            # any changed value: a miss
        changed = [a.copy() for a in mesh]
        flat = changed[i].reshape(-1)
        flat[7] = flat[7] + (1 if i == 2 else np.float32(1e-3))
        if i == 2:
            flat[7] %= len(mesh[0])
        assert TT.topology_key(*check_arrays(*changed, where="t")) != key
    no_uv = T.corner_tangents(mesh[0], None, mesh[2], mesh[3])
    assert len(TT._CACHE) == 2
    np.testing.assert_array_equal(no_uv, T.corner_tangents(mesh[0], None, mesh[2], mesh[3]))
    T.clear_topology_cache()
    assert len(TT._CACHE) == 0 and not TT._SCRATCH.bufs


@pytest.mark.usefixtures("llvm")
def test_cached_result_equals_uncached_and_numpy_topology(mesh, monkeypatch):
    T.clear_topology_cache()
    fast = T.corner_tangents(*mesh)
    cached = T.corner_tangents(*mesh)
    monkeypatch.setenv("MI_NORMALMAP_TOPOLOGY", "numpy")
    T.clear_topology_cache()
    reference = T.corner_tangents(*mesh)
    assert len(TT._CACHE) == 1                  # the numpy-built topology is cached too
    np.testing.assert_array_equal(fast, reference)
    np.testing.assert_array_equal(cached, reference)


@pytest.mark.usefixtures("llvm")
def test_cache_respects_its_limits(mesh, monkeypatch):
    T.clear_topology_cache()
    monkeypatch.setattr(TT, "CACHE_MAX_ENTRIES", 2)
    for s in range(4):
        P = mesh[0] + np.float32(s)
        T.corner_tangents(P, *mesh[1:])
    assert len(TT._CACHE) == 2
    monkeypatch.setattr(TT, "CACHE_MAX_FACES", len(mesh[2]) - 1)
    T.clear_topology_cache()
    T.corner_tangents(*mesh)
    assert len(TT._CACHE) == 0
    T.clear_topology_cache()


@pytest.mark.usefixtures("llvm")
def test_bad_input_still_raises_with_a_cached_topology(mesh):
    T.clear_topology_cache()
    T.corner_tangents(*mesh)
    bad = mesh[0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"positions\[3\]"):
        T.corner_tangents(bad, *mesh[1:])
    T.clear_topology_cache()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 203), st.integers(0, 2**32 - 1), st.sampled_from(["<f4", "<u4", "u1"]))
def test_content_hash_sees_every_single_change(n_bytes, seed, dtype):
    """Property of the compiled hash behind the cache key: changing any single bit of any
    byte (in the 8-word blocks, the remaining words or the tail bytes) changes the hash, for
    arrays of any length and dtype; the key also differs for another shape of equal bytes."""
    rng = np.random.default_rng(seed)
    item = np.dtype(dtype).itemsize
    a = rng.integers(0, 256, n_bytes - n_bytes % item, dtype=np.uint8).view(dtype)
    if a.size == 0:
        return
    k = TT._kernels()
    h = TT._hash_array(k, a, 0)
    assert TT._hash_array(k, a.copy(), 0) == h                  # content, not identity
    for byte in {0, a.nbytes - 1, int(rng.integers(0, a.nbytes))}:
        b = a.copy()
        b.view(np.uint8)[byte] ^= np.uint8(1 << int(rng.integers(0, 8)))
        assert TT._hash_array(k, b, 0) != h, byte


@pytest.mark.usefixtures("llvm")
@pytest.mark.parametrize("which", range(4))
def test_an_array_changed_in_place_is_never_a_stale_hit(mesh, which):
    """The very arrays of a cached call, changed in place (one value), give a result equal to
    a fresh build's, never the cached topology's; so does another mesh of the same shapes
    (the faces shuffled)."""
    T.clear_topology_cache()
    arrays = [a.copy() for a in mesh]
    T.corner_tangents(*arrays)
    flat = arrays[which].reshape(-1)
    if which == 2:                                   # faces: another vertex of the mesh
        flat[4] = (flat[4] + 1) % len(mesh[0])
    else:
        flat[4] = flat[4] + np.float32(0.25)
    again = T.corner_tangents(*arrays)
    assert len(TT._CACHE) == 2
    T.clear_topology_cache()
    np.testing.assert_array_equal(again, T.corner_tangents(*arrays))
    T.clear_topology_cache()
    shuffled = [a.copy() for a in mesh]
    shuffled[2] = shuffled[2][np.random.default_rng(which).permutation(len(shuffled[2]))]
    T.corner_tangents(*mesh)
    other = T.corner_tangents(*shuffled)
    assert len(TT._CACHE) == 2
    T.clear_topology_cache()
    np.testing.assert_array_equal(other, T.corner_tangents(*shuffled))
    T.clear_topology_cache()
