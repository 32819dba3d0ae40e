"""Tests of how :mod:`mi_normalmap.tangents` runs on Dr.Jit: kernel reuse, fusion, the
gather-based MikkTSpace sums, determinism, and the zero-copy host buffers.

Kernel reuse is read from Dr.Jit's kernel history (``JitFlag.KernelHistory``): every
launched kernel has a ``hash`` of its generated code, so a call that launches only kernels
an earlier call launched compiles nothing (independently of Dr.Jit's in-memory and disk
caches, whose ``cache_hit`` flag also counts kernels loaded from disk), and a kernel that
``cache_hit`` marks False was compiled for that launch.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.support import TOL
from mi_normalmap import tangents as T
from mi_normalmap.tangents.backend import _aligned, _wrap
from mi_normalmap.tangents.topology import SENTINEL, SUM_WIDTH, _gather_tables

pytestmark = pytest.mark.usefixtures("llvm")


def _torus(nu: int, nv: int):
    """A (nu x nv)-quad torus with seam-duplicated vertices: float32 P, UV, N, int32 faces."""
    u, v = np.meshgrid(np.arange(nu + 1) / nu, np.arange(nv + 1) / nv, indexing="ij")
    phi, theta = 2 * np.pi * u, 2 * np.pi * v
    ring = 1 + 0.35 * np.cos(theta)
    P = np.stack([ring * np.cos(phi), ring * np.sin(phi), 0.35 * np.sin(theta)], -1)
    N = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], -1)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    f32 = lambda x: np.ascontiguousarray(x.reshape(-1, x.shape[-1]), np.float32)  # noqa: E731
    return f32(P), f32(np.stack([u, v], -1)), F.astype(np.int32), f32(N)


def _fan(n: int):
    """A flat disc of ``n`` triangles around vertex 0 (one MikkTSpace group of n corners
    there), non-affine UVs; flat, so that both backends generate the normal (0, 0, 1)."""
    phi = 2 * np.pi * np.arange(n) / n
    P = np.concatenate([[[0, 0, 0]], np.stack([np.cos(phi), np.sin(phi), 0 * phi], 1)])
    i = np.arange(n)
    F = np.stack([np.zeros(n, int), 1 + i, 1 + (i + 1) % n], 1)
    UV = 0.5 + 0.4 * P[:, :2] + 0.05 * P[:, :2] ** 2               # non-affine: varied tangents
    return P.astype(np.float32), UV.astype(np.float32), F, None


def _misaligned(arr: np.ndarray, offset: int) -> np.ndarray:
    """A copy of ``arr`` at ``offset`` bytes past a 64-byte boundary."""
    buf = np.empty(arr.nbytes + 128, np.uint8)
    start = -buf.ctypes.data % 64 + offset
    out = buf[start:start + arr.nbytes].view(arr.dtype).reshape(arr.shape)
    out[...] = arr
    return out


def _launches(fn):
    """(result, JIT kernels launched by ``fn``: list of dicts, compiled = not cache_hit)."""
    import drjit as dr

    dr.sync_thread()
    dr.kernel_history_clear()
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory):
        out = fn()
        dr.eval(out) if not isinstance(out, np.ndarray) else None
        dr.sync_thread()
        hist = dr.kernel_history()
    return out, [k for k in hist if k["type"] == dr.KernelType.JIT]


def _new(kernels, earlier):
    """Kernels of ``kernels`` that neither ``earlier`` launched nor a cache held."""
    seen = {k["hash"] for k in earlier}
    return [k["operation_count"] for k in kernels if k["hash"] not in seen or not k["cache_hit"]]


def _numpy_call(mesh, method, topo, validate=True):
    return lambda: T.corner_tangents(*mesh, method=method,
                                     topology=topo if method == "mikktspace" else None)


def _drjit_call(mesh, method, topo, validate=False):
    from drjit.llvm.ad import Float, UInt32

    P, UV, F, N = mesh
    args = (Float(P.ravel()), Float(UV.ravel()), UInt32(F.view(np.uint32).ravel()),
            None if N is None else Float(N.ravel()))       # all wrap the numpy buffers
    return lambda: T.corner_tangents_dr(*args, method=method, validate=validate,
                                        topology=topo if method == "mikktspace" else None)


def _drjit_nested_call(mesh, method, topo, validate=False):
    """corner_tangents_dr on nested Array3f/Array2f inputs whose columns wrap numpy buffers
    with the alignment of ``mesh``'s arrays."""
    from drjit.llvm.ad import Array2f, Array3f, Float, UInt32

    def nested(a, Vec):
        cols = [_misaligned(np.ascontiguousarray(a[:, k]), a.ctypes.data % 64)
                for k in range(a.shape[1])]
        return Vec(*[Float(c) for c in cols])

    P, UV, F, N = mesh
    args = (nested(P, Array3f), nested(UV, Array2f), UInt32(F.view(np.uint32).ravel()),
            None if N is None else nested(N, Array3f))
    return lambda: T.corner_tangents_dr(*args, method=method, validate=validate,
                                        topology=topo if method == "mikktspace" else None)


ENTRIES = {"numpy": _numpy_call, "drjit": _drjit_call, "drjit_nested": _drjit_nested_call}


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("given_normals", [True, False])
@pytest.mark.parametrize("method", T.METHODS)
def test_repeated_call_compiles_nothing(method, given_normals, entry):
    """A second call with a mesh of the same sizes, in freshly allocated buffers at another
    alignment, launches only cached kernels (no size or address is compiled in), and,
    where no scatter-add is involved (its float order varies), gives the same bits."""
    P, UV, F, N = _torus(30, 12)
    mesh = (P, UV, F, N if given_normals else None)
    topo = T.TangentTopology.build(*mesh)
    at = lambda offset: tuple(None if a is None else _misaligned(a, offset)  # noqa: E731
                              for a in mesh)
    first, earlier = _launches(ENTRIES[entry](at(0), method, topo))    # 64-byte aligned
    again, kernels = _launches(ENTRIES[entry](at(4), method, topo))    # 4 bytes past
    assert kernels and _new(kernels, earlier) == []
    # normals=None: Mitsuba's vertex normals are a scatter-add (atomics; their order can
    # vary when the kernel's blocks run on two threads, seen under load)
    deterministic = given_normals and method in ("per_face", "mitsuba", "mikktspace")
    if entry == "numpy" and deterministic:
        np.testing.assert_array_equal(again, first)


@pytest.mark.parametrize("method", T.METHODS)
def test_other_mesh_sizes_reuse_kernels(method):
    """Meshes of other sizes reuse the kernels: below 65,536 scatter targets entries any size,
    above within the same power-of-two octave of the target (see ``_accumulator``)."""
    for sizes in [((30, 12), (34, 11)), ((300, 250), (320, 240))]:
        launched = []
        for nu, nv in sizes:
            mesh = _torus(nu, nv)[:3] + (None,)
            topo = T.TangentTopology.build(*mesh) if method == "mikktspace" else None
            _, kernels = _launches(_numpy_call(mesh, method, topo))
            launched.append(kernels)
        assert _new(launched[1], launched[0]) == [], (method, sizes)


#: JIT kernels one warm ``corner_tangents`` call launches (given normals): the normals'
#: normalisation and checks, then per method the fused kernels named in docs/tangents.md
#: ("Speed"); ``mikktspace`` with a topology first compares the faces with the topology's.
KERNELS = {"per_face": 2, "mitsuba": 2, "average": 4, "mikktspace": 5}


@pytest.mark.parametrize("method", T.METHODS)
def test_kernels_are_fused(method):
    """A warm call launches the documented number of kernels (no per-component or per-scatter
    splits: a gather from an unevaluated Array3f or four scatters into one buffer would each
    add kernels that recompute the tangents)."""
    mesh = _torus(30, 12)
    topo = T.TangentTopology.build(*mesh)
    _launches(_numpy_call(mesh, method, topo))
    _, kernels = _launches(_numpy_call(mesh, method, topo))
    assert len(kernels) == KERNELS[method]


def test_mikktspace_is_deterministic():
    """The gather-based group sums have a fixed order: repeated calls on a mesh big enough to
    be split across threads are bit-identical (a scatter-add's float order is not)."""
    mesh = _torus(300, 150)
    topo = T.TangentTopology.build(*mesh)
    a = T.corner_tangents(*mesh, topology=topo)
    b = T.corner_tangents(*mesh, topology=topo)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("n,levels", [(5, 1), (SUM_WIDTH, 1), (SUM_WIDTH + 1, 2),
                                      (SUM_WIDTH ** 2, 2), (SUM_WIDTH ** 2 + 1, 3)])
def test_large_groups_are_summed_in_levels(n, levels):
    """A vertex whose group has more than SUM_WIDTH contributing corners is summed in chunks
    over several levels, and the result still equals the numpy baseline."""
    mesh = _fan(n)
    topo = T.TangentTopology.build(*mesh)
    assert len(topo.sum_plan().tables) == levels
    a = T.corner_tangents(*mesh, topology=topo)
    b = T.corner_tangents(*mesh, topology=topo, backend="numpy")
    t = [x[..., :3].reshape(-1, 3).astype(np.float64) for x in (a, b)]
    angle = np.arctan2(np.linalg.norm(np.cross(*t), axis=1), (t[0] * t[1]).sum(1))
    assert np.degrees(angle).max() <= TOL.impl_angle_deg
    np.testing.assert_array_equal(a[..., 3], b[..., 3])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 12), min_size=0, max_size=300), st.integers(1, 5))
def test_gather_tables_sum_like_bincount(targets, extra_rows):
    """Property: applying the tables level by level sums exactly the entries of each target
    (integer values: exact), whatever the group sizes (0 to 300 entries of one target)."""
    target = np.asarray(targets, np.int64)
    n_targets = (int(target.max()) + 1 if target.size else 0) + extra_rows
    values = np.arange(1, len(target) + 1, dtype=np.float64) ** 2
    rows = values
    for table in _gather_tables(target, n_targets):
        assert table.shape[0] == SUM_WIDTH
        rows = np.where(table != SENTINEL, np.append(rows, 0)[np.minimum(table, len(rows))],
                        0).sum(0)
    np.testing.assert_array_equal(rows, np.bincount(target, values, minlength=n_targets))


def test_corner_pairs_cover_every_corner():
    """Every corner's pair has that corner's output group, vertex and sign (so that sharing
    one Gram-Schmidt per pair is exact)."""
    mesh = _torus(12, 6)
    topo = T.TangentTopology.build(*mesh)
    plan = topo.sum_plan()
    out = np.where(topo.corner_out < 0, topo.n_groups, topo.corner_out).reshape(-1)
    np.testing.assert_array_equal(plan.pair_group[plan.pair], out)
    np.testing.assert_array_equal(plan.pair_vertex[plan.pair], topo.faces.reshape(-1))
    np.testing.assert_array_equal(plan.pair_sign[plan.pair], topo.corner_sign.reshape(-1))


def test_host_buffers_are_wrapped_aligned():
    """numpy inputs are handed to Dr.Jit 64-byte aligned: in place when they already are
    (no copy), else through one aligned copy; private copies never alias the caller's."""
    import drjit as dr
    from drjit.llvm.ad import Float

    a = np.arange(1000, dtype=np.float32)
    aligned = _aligned(a, copy=False)
    assert aligned.ctypes.data % 64 == 0
    moved = _misaligned(a, 4)
    assert _aligned(moved, copy=False).ctypes.data % 64 == 0
    assert not np.shares_memory(_aligned(moved, copy=False), moved)
    assert np.shares_memory(_aligned(aligned, copy=False), aligned)
    assert not np.shares_memory(_aligned(aligned, copy=True), aligned)
    x = _wrap(Float, aligned)                       # private copy (copy=True)
    aligned[0] = 42
    assert dr.slice(x, 0) == 0


def test_drjit_entry_rejects_a_topology_of_other_faces():
    """corner_tangents_dr(validate=True) compares the faces with the topology's on the
    device; validate=False still rejects other sizes."""
    from drjit.llvm.ad import Float, UInt32

    P, UV, F, N = _torus(8, 4)
    topo = T.TangentTopology.build(P, UV, F, N)
    G = F.copy()
    G[0] = G[0, [0, 2, 1]]
    args = (Float(P.ravel()), Float(UV.ravel()), UInt32(G.ravel().astype(np.uint32)),
            Float(N.ravel()))
    with pytest.raises(ValueError, match="topology was built for"):
        T.corner_tangents_dr(*args, topology=topo)
    small = T.TangentTopology.build(*_torus(6, 4))
    with pytest.raises(ValueError, match="topology was built for"):
        T.corner_tangents_dr(*args, topology=small, validate=False)


@pytest.mark.parametrize("bad", ["zero normal", "nan position"])
@pytest.mark.parametrize("entry", ["numpy", "drjit"])
def test_bad_values_are_reported(entry, bad):
    """A zero-length normal or a NaN position raises ValueError on the JIT paths too, although
    these checks are read only after the kernels ran (no synchronisation midway); the numpy
    entry names the row."""
    P, UV, F, N = _torus(8, 4)
    topo = T.TangentTopology.build(P, UV, F, N)
    P, N = P.copy(), N.copy()
    if bad == "zero normal":
        N[5] = 0
        match = r"normals\[5\].*zero length" if entry == "numpy" else "zero-length normal"
    else:
        P[7, 1] = np.nan
        match = r"positions\[7\].*not finite" if entry == "numpy" else "positions contains NaN"
    call = ENTRIES[entry]((P, UV, F, N), "mikktspace", topo, validate=True)
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("fixture", ["bumpy_irregular", "zero_area_uv", "sphere_poles",
                                     "mirrored"])
@pytest.mark.parametrize("variant", ["given normals", "generated normals", "no uvs"])
def test_packed_vertex_rows_give_the_split_arrays_bits(fixture, variant):
    """``corner_tangents`` gathers position, unit normal and UV from one packed row per
    vertex; ``corner_tangents_dr`` from the separate arrays. Both give the same bits (on
    fixtures with GWA, degenerate and mirrored triangles) for the same normals. Normals
    generated inside are not the same bits from call to call: they are float atomic
    scatter-adds (``kernels._vertex_normals_dr``), and Dr.Jit splits even a 64-face kernel
    over its 2 threads, so the order of the additions into a shared vertex varies. Measured
    (the lead, session 4): 1-2 calls in 300 give a different last bit on these fixtures
    with a busy thread beside them, none with ``dr.set_thread_count(1)``; Mitsuba's own
    generated normals are the same kind of sum. So those are compared to :data:`TOL.f32` (a
    flipped sign ``w`` or a wrong frame still fails)."""
    from drjit.llvm.ad import Float, UInt32

    from tests.support import DATA

    d = np.load(DATA / f"mikktspace_{fixture}.npz")
    P, UV, F, N = (np.ascontiguousarray(d[k]) for k in ("positions", "uvs", "faces",
                                                         "normals"))
    UV = None if variant == "no uvs" else UV
    N = None if variant == "generated normals" else N
    topo = T.TangentTopology.build(P, UV, F, N)
    packed = T.corner_tangents(P, UV, F, N, topology=topo)
    T.clear_topology_cache()
    same = (np.testing.assert_array_equal if N is not None else
            lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=TOL.f32))
    same(packed, T.corner_tangents(P, UV, F, N))                     # built inside, cached
    flat = lambda a: None if a is None else Float(a.astype(np.float32).ravel())  # noqa: E731
    t, w = T.corner_tangents_dr(flat(P), flat(UV), UInt32(F.astype(np.uint32).ravel()),
                                flat(N), topology=topo)
    split = np.concatenate([np.asarray(t).T, np.asarray(w)[:, None]], 1).reshape(-1, 3, 4)
    if N is not None:
        np.testing.assert_array_equal(packed.view(np.uint32), split.view(np.uint32))
    else:
        same(packed, split)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 300), st.integers(1, 900), st.integers(0, 2**32 - 1))
def test_corner_rows_travel_as_words_bit_for_bit(n, m, seed):
    """The per-entry rows reach the corners as two 64-bit words each: the output holds the
    very bits of (x, y, z, w) of every corner's entry (signed zeros and subnormals too)."""
    import drjit as dr

    from mi_normalmap.tangents.api import _corners_to_numpy
    from mi_normalmap.tangents.backend import _jit

    ty = _jit("llvm", "test")
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(n, 4)).astype(np.float32)
    rows[rng.random((n, 4)) < 0.1] = -0.0
    rows[rng.random((n, 4)) < 0.05] = np.float32(1e-41)
    index = rng.integers(0, n, 3 * m).astype(np.uint32)
    t = ty.Array3f(*[ty.Float(np.ascontiguousarray(rows[:, k])) for k in range(3)])
    out = _corners_to_numpy(ty, t, ty.Float(np.ascontiguousarray(rows[:, 3])),
                            ty.UInt32(index))
    assert out.shape == (m, 3, 4) and out.dtype == np.float32
    np.testing.assert_array_equal(out.reshape(-1, 4).view(np.uint32),
                                  rows[index].view(np.uint32))
    dr.sync_thread()


def test_mikktspace_acos_is_float32_accurate():
    """The MikkTSpace weight's acos (Dr.Jit's float32 polynomial, its square root taken as
    u * rsqrt(u)) is within a few ulps of numpy's float64 arccos on all of [-1, 1], exact at
    both ends, finite everywhere, and odd around pi/2 (acos(-x) = pi - acos(x))."""
    from mi_normalmap.tangents.backend import _jit
    from mi_normalmap.tangents.kernels import _acos

    ty = _jit("llvm", "test")
    edges = [1, -1, 0, -0.0, 0.5, -0.5, np.nextafter(np.float32(0.5), np.float32(1)),
             1 - 2.0 ** -24, -1 + 2.0 ** -24, 1e-38, 1 - 2.0 ** -12]
    x = np.concatenate([np.linspace(-1, 1, 400_001), edges]).astype(np.float32)
    got = np.asarray(_acos(ty.Float(x)))
    assert np.isfinite(got).all()
    err = np.abs(got.astype(np.float64) - np.arccos(x.astype(np.float64)))
    assert err.max() <= TOL.acos_f32
    assert got[-11] == 0 and got[-10] == np.float32(np.pi)
    np.testing.assert_allclose(np.asarray(_acos(ty.Float(-x))), np.float32(np.pi) - got,
                               atol=2 * TOL.acos_f32)


def _slivers(seed: int, n: int = 12):
    """A jittered, bumpy (n x n)-quad grid with UVs off its positions, a few sliver faces
    (one vertex moved to 1e-3 .. 1e-2 of an edge from a neighbour; thinner ones make the
    acos weights ill-conditioned for any float32 implementation) and vertex normals tilted
    up to ~80 degrees off the surface: float32 P, UV, N and int faces."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing="ij")
    P = np.stack([x + 0.3 * rng.random(x.shape), y + 0.3 * rng.random(x.shape),
                  0.5 * np.sin(x) * np.cos(0.7 * y)], -1).reshape(-1, 3)
    UV = (P[:, :2] + 0.2 * rng.normal(size=(len(P), 2))) / n
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    for v in rng.choice(len(P) - n - 2, 8, replace=False):       # slivers: v next to v + 1
        P[v] = P[v + 1] + 10.0 ** rng.uniform(-3, -2) * rng.normal(size=3)
    N = np.array([[0, 0, 1.0]]) + 2.5 * rng.normal(size=(len(P), 3)) * [1, 1, 0.2]
    return P.astype(np.float32), UV.astype(np.float32), F, N.astype(np.float32)


def _mikktspace_f64(P, UV, F, N, topo):
    """The MikkTSpace tangents of the numpy baseline's formulas in float64 (angles by atan2),
    on ``topo``'s groups: the reference the float32 implementations are measured against."""
    def unit(v):
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 0, v / np.where(n > 0, n, 1), v)

    def flat(v, n):                                     # v projected onto n's plane, unit
        return unit(v - (v * n).sum(-1, keepdims=True) * n)

    P, UV, N = P.astype(np.float64), UV.astype(np.float64), unit(N.astype(np.float64))
    fc = topo.contrib_faces
    p, q = [P[F[fc, k]] for k in range(3)], [UV[F[fc, k]] for k in range(3)]
    vos = (q[2] - q[0])[:, 1:] * (p[1] - p[0]) - (q[1] - q[0])[:, 1:] * (p[2] - p[0])
    vos = unit(vos) * topo.face_sign[fc][:, None]
    acc = np.zeros((topo.n_groups + 1, 3))
    acc[-1] = (1, 0, 0)                                  # the default frame (group -1)
    for k in range(3):
        n = N[F[fc, k]]
        v1, v2 = flat(p[(k + 2) % 3] - p[k], n), flat(p[(k + 1) % 3] - p[k], n)
        angle = np.arctan2(np.linalg.norm(np.cross(v1, v2), axis=-1), (v1 * v2).sum(-1))
        np.add.at(acc, topo.corner_group.reshape(-1, 3)[fc, k], flat(vos, n) * angle[:, None])
    return flat(acc[topo.corner_out.reshape(-1)], N[F.reshape(-1)])


@pytest.mark.parametrize("scale", [1e-20, 1.0, 1e20])
@pytest.mark.parametrize("seed", range(4))
def test_mikktspace_kernels_stay_accurate_on_slivers_and_tilted_normals(seed, scale):
    """Where the face kernel's shortcuts are weakest (one power-of-two scale per face instead
    of one per vector, norms by rsqrt, the cosine from both squared norms at once, the acos's
    root by rsqrt; the group sum not normalised before the Gram-Schmidt): sliver faces,
    normals far off the faces, positions at 1e-20 / 1e20. The Dr.Jit tangents are within
    TOL.impl_angle_deg of the same formulas in float64 (measured <= 7e-3 deg here, as the
    numpy baseline's own float32 error: the acos weights of the slivers are ill-conditioned),
    and their w equal the numpy baseline's."""
    P, UV, F, N = _slivers(seed)
    P = P * np.float32(scale)
    topo = T.TangentTopology.build(P, UV, F, N)
    a = T.corner_tangents(P, UV, F, N)
    b = T.corner_tangents(P, UV, F, N, backend="numpy")
    ref = _mikktspace_f64(P, UV, F, N, topo)
    t = a[..., :3].reshape(-1, 3).astype(np.float64)
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(t, ref), axis=1), (t * ref).sum(1)))
    assert angle.max() <= TOL.impl_angle_deg
    np.testing.assert_array_equal(a[..., 3], b[..., 3])
