"""The compiled topology builder on several threads gives the one-thread arrays, bit for bit,
and the numpy builder stands in for it on small meshes until loading Numba pays off.

The threads split the work by vertex ranges (welding sub-tables, edge buckets, groups) and
face ranges (flags, outputs); any split must leave every array, the group numbering and the
sum plan unchanged, including the sequential GWA replay and the degenerate epilogue, which
stay on one thread.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from mi_normalmap.tangents import topology as TT
from mi_normalmap.tangents.inputs import check_mesh
from mi_normalmap.tangents.numpy_baseline import vertex_normals
from tests.support import DATA, REPO
from tests.tangents.test_topology import (FIXTURES, TOPOLOGY_ARRAYS, assert_same_topology,
                                          grid_meshes, needs_numba)

pytestmark = needs_numba


def _prepared(P, UV, F, N):
    P, UV, F, N = check_mesh(P, UV, F, N, where="test")
    return P, UV, F, vertex_normals(P, F) if N is None else N


def assert_identical(a, b):
    """Every array of two compiled topologies and their sum plans (one thread, two) equal,
    dtype included."""
    assert_same_topology(a, b, TT.sum_plan(a, threads=1), TT.sum_plan(b, threads=2),
                         same_plan_dtypes=True)


def _serial_and_parallel(mesh, threads):
    P, UV, F, N = _prepared(*mesh)
    one = TT.build_topology(P, UV, F, N, impl="numba", threads=1)
    many = TT.build_topology(P, UV, F, N, impl="numba", threads=threads)
    return one, many


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grid_meshes())
def test_threads_give_the_one_thread_topology_on_random_meshes(mesh):
    for threads in (2, 3):
        assert_identical(*_serial_and_parallel(mesh, threads))


@pytest.mark.parametrize("name", FIXTURES)
def test_threads_give_the_one_thread_topology_on_fixtures(name):
    d = np.load(DATA / f"mikktspace_{name}.npz")
    mesh = (d["positions"], d["uvs"], d["faces"], d["normals"])
    one, many = _serial_and_parallel(mesh, 4)
    assert_identical(one, many)
    P, UV, F, N = _prepared(*mesh)                  # and the numpy reference
    ref = TT.build_topology(P, UV, F, N, impl="numpy")
    for name_ in TOPOLOGY_ARRAYS:
        np.testing.assert_array_equal(getattr(ref, name_), getattr(many, name_))


def _torus(nu, nv, seed=0):
    """A torus with shuffled vertex order, seams, some GWA (zero-area UV) and degenerate
    faces: every step of the builder has work for every thread."""
    i, j = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    u, v = i / nu, j / nv
    a, b = 2 * np.pi * u, 2 * np.pi * v
    P = np.stack([(1 + 0.35 * np.cos(b)) * np.cos(a), (1 + 0.35 * np.cos(b)) * np.sin(a),
                  0.35 * np.sin(b)], -1).reshape(-1, 3).astype(np.float32)
    UV = np.stack([u, v], -1).reshape(-1, 2).astype(np.float32)
    idx = (i * (nv + 1) + j)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    F = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    rng = np.random.default_rng(seed)
    UV[F[::500].reshape(-1)] = 0.25                  # zero-area UVs (GWA faces)
    F[::997, 1] = F[::997, 0]                        # degenerate faces
    perm = rng.permutation(len(P))
    inv = np.argsort(perm)
    return P[perm], UV[perm], inv[F].astype(np.int32), None


def test_threads_give_the_one_thread_topology_on_a_big_mesh():
    mesh = _torus(160, 120)                         # 38k faces
    one, many = _serial_and_parallel(mesh, 2)
    assert one.n_sequential > 0 and one.degenerate.any()
    assert_identical(one, many)
    P, UV, F, N = _prepared(*mesh)
    ref = TT.build_topology(P, UV, F, N, impl="numpy")
    for name in TOPOLOGY_ARRAYS:
        np.testing.assert_array_equal(getattr(ref, name), getattr(one, name), err_msg=name)


def test_thread_count_default_and_override(monkeypatch):
    monkeypatch.delenv("MI_NORMALMAP_TOPOLOGY_THREADS", raising=False)
    assert TT._threads(TT.PARALLEL_MIN_FACES - 1, None) == 1
    assert TT._threads(10, 3) == 3
    monkeypatch.setenv("MI_NORMALMAP_TOPOLOGY_THREADS", "2")
    assert TT._threads(10, None) == 2


def test_small_meshes_use_numpy_until_numba_pays_off(monkeypatch):
    d = np.load(DATA / "mikktspace_grid.npz")
    P, UV, F, N = _prepared(d["positions"], d["uvs"], d["faces"], d["normals"])
    kernels = TT._kernels()
    monkeypatch.setenv("MI_NORMALMAP_AOT", "0")      # no ahead-of-time build to load at once
    monkeypatch.setattr(TT, "_NUMBA", None)          # as in a process that has not loaded it
    monkeypatch.setattr(TT, "_NUMPY_SPENT", [0.0])
    small = TT.build_topology(P, UV, F, N)
    assert "split" not in small.timings and TT._NUMBA is None    # the numpy builder
    monkeypatch.setattr(TT, "_NUMPY_SPENT", [TT.NUMBA_LOAD_BUDGET_S])
    plan = TT.sum_plan(small)                       # never loads Numba: numpy's plan
    assert TT._NUMBA is None and plan.pair.dtype == np.int64
    monkeypatch.setattr(TT, "_NUMPY_SPENT", [0.0])
    assert TT._impl("auto", TT.LAZY_MAX_FACES) is kernels          # big: loads Numba
    monkeypatch.setattr(TT, "_NUMBA", None)
    monkeypatch.setattr(TT, "_NUMPY_SPENT", [TT.NUMBA_LOAD_BUDGET_S])
    again = TT.build_topology(P, UV, F, N)
    assert "split" in again.timings                 # budget spent: the compiled builder
    for name in TOPOLOGY_ARRAYS:
        np.testing.assert_array_equal(getattr(small, name), getattr(again, name))


def test_a_small_first_call_does_not_import_numba():
    code = ("import sys, numpy as np, mi_normalmap; mi_normalmap.set_variant('llvm_ad_rgb');"
            "from mi_normalmap import tangents as T;"
            f"d = np.load({str(DATA / 'mikktspace_grid.npz')!r});"
            "out = T.corner_tangents(d['positions'], d['uvs'], d['faces'], d['normals']);"
            "again = T.corner_tangents(d['positions'], d['uvs'], d['faces'], d['normals']);"
            "assert (out == again).all();"
            "print('numba' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MI_NORMALMAP_TOPOLOGY")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, env=env, check=True)
    assert res.stdout.split()[-1] == "False"
