"""The kernels built ahead of time (:mod:`mi_normalmap._aot`) are the JIT kernels, minus Numba.

* Built by ``make setup`` for the current sources, and used: each entry point is the
  extension's function, not a Numba dispatcher.
* The same outputs bit for bit as Numba's JIT running the same source, for every kernel
  module, through the functions that call them (topology + sum plan + content hash,
  ``split_vertices``, ``parse_obj``), on the MikkTSpace fixtures, a torus with GWA and
  degenerate faces and random meshes / OBJ texts. The JIT side is a second copy of each
  module (:func:`mi_normalmap._aot.jit_copy`) in the same process.
* The fallback: an extension missing, built from other sources (stale) or unloadable gives a
  one-line :class:`~mi_normalmap._aot.AOTFallbackWarning` and the JIT, with the same
  results; ``MI_NORMALMAP_AOT=0`` gives the JIT without a warning.
* A fresh process that loads a glTF without TANGENT (MikkTSpace computed, split), builds a
  topology or parses an OBJ does not import Numba.
* The extension releases the GIL while a kernel runs (``nogil=True`` in the JIT).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from mi_normalmap import _aot
from mi_normalmap.io import obj as objio
from mi_normalmap.meshes import TriMesh, split_vertices
from mi_normalmap.meshes import trimesh as tm
from mi_normalmap.tangents import topology as TT
from tests.io.test_obj_scan import obj_texts
from tests.support import DATA, REPO
from tests.tangents.test_topology import grid_meshes
from tests.test_split_vertices import split_cases

pytest.importorskip("numba")          # the JIT side of every comparison
if os.environ.get("MI_NORMALMAP_AOT", "1") == "0":
    pytest.skip("MI_NORMALMAP_AOT=0: the ahead-of-time kernels are switched off",
                allow_module_level=True)

MODULES = _aot.KERNEL_MODULES
TOPO, SPLIT, SCAN = MODULES
FIXTURES = sorted(p.stem.removeprefix("mikktspace_") for p in DATA.glob("mikktspace_*.npz"))


def _entry_points(mod) -> list[str]:
    return sorted(n for n, (disp, _) in _aot._ENTRIES[mod.__name__].items()
                  if getattr(mod, n) is disp)


@pytest.fixture(scope="module")
def pair():
    """(ahead-of-time module, JIT copy) of each kernel module, by name."""
    import importlib

    return {m: (importlib.import_module(m), _aot.jit_copy(m)) for m in MODULES}


def test_every_kernel_module_is_built_for_its_current_source():
    missing = [m for m in MODULES if _aot.status(m) not in ("ready", "aot")]
    assert not missing, (f"no ahead-of-time build of {missing} for their current sources in "
                         f"{_aot.build_dir()}: run `make setup` (scripts/build_kernels.py)")


def test_entry_points_are_the_extensions_functions(pair):
    for name, (aot, jit) in pair.items():
        assert _aot.status(name) == "aot", name
        names = _entry_points(jit)
        assert names, name
        for fn in names:
            a, j = getattr(aot, fn), getattr(jit, fn)
            # the extension's function, behind the argument check (_aot.checked)
            assert type(a.__wrapped__).__name__ == "builtin_function_or_method", (name, fn)
            assert type(j).__name__ == "CPUDispatcher", (name, fn, type(j))


# ---------------------------------------------------------------------------------------
# Same bits, AOT and JIT
# ---------------------------------------------------------------------------------------
def _with_topology_kernels(monkeypatch, k, mesh, unit):
    monkeypatch.setattr(TT, "_NUMBA", k)
    P, UV, F, N = mesh
    topo = TT.build_topology(P, UV, F, N, impl="numba", unit=unit)
    plan = TT.sum_plan(topo, impl="numba")
    key = TT.topology_key(P, UV, F, N)
    return topo, plan, key


def _assert_same_bits(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (what, a.dtype, b.dtype, a.shape, b.shape)
    np.testing.assert_array_equal(np.ascontiguousarray(a).view(np.uint8),
                                  np.ascontiguousarray(b).view(np.uint8), err_msg=what)


def assert_same_topology_both_ways(monkeypatch, pair, mesh, unit=True):
    """``unit=False``: the normals are normalised by the kernels too."""
    aot, jit = pair[TOPO]
    ta, pa, ka = _with_topology_kernels(monkeypatch, aot, mesh, unit)
    tj, pj, kj = _with_topology_kernels(monkeypatch, jit, mesh, unit)
    for name in ("faces", "weld", "degenerate", "contrib_faces", "face_sign", "corner_group",
                 "corner_out", "corner_sign"):
        _assert_same_bits(getattr(ta, name), getattr(tj, name), name)
    assert (ta.n_groups, ta.n_sequential) == (tj.n_groups, tj.n_sequential)
    for name in ("pair", "pair_group", "pair_vertex", "pair_sign"):
        _assert_same_bits(getattr(pa, name), getattr(pj, name), name)
    assert len(pa.tables) == len(pj.tables)
    for x, y in zip(pa.tables, pj.tables):
        _assert_same_bits(x, y, "table")
    assert ka == kj
    return ta


def _fixture(name):
    d = np.load(DATA / f"mikktspace_{name}.npz")
    return (d["positions"].astype(np.float32), d["uvs"].astype(np.float32),
            d["faces"].astype(np.int32), d["normals"].astype(np.float32))


@pytest.mark.parametrize("name", FIXTURES)
def test_topology_is_the_same_from_both_on_fixtures(monkeypatch, pair, name):
    assert_same_topology_both_ways(monkeypatch, pair, _fixture(name), unit=False)


def test_topology_is_the_same_from_both_on_a_torus_with_gwa_and_degenerate_faces(
        monkeypatch, pair):
    from tests.tangents.test_topology_parallel import _torus

    from mi_normalmap.tangents.numpy_baseline import vertex_normals
    P, UV, F, _ = _torus(160, 120)
    N = vertex_normals(P, F)
    monkeypatch.setenv("MI_NORMALMAP_TOPOLOGY_THREADS", "2")
    topo = assert_same_topology_both_ways(monkeypatch, pair, (P, UV, F, N))
    assert topo.n_sequential > 0 and topo.degenerate.any()


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(mesh=grid_meshes())
def test_topology_is_the_same_from_both_on_random_meshes(monkeypatch, pair, mesh):
    from mi_normalmap.tangents.inputs import check_mesh
    from mi_normalmap.tangents.numpy_baseline import vertex_normals
    P, UV, F, N = check_mesh(*mesh, where="test")
    N = vertex_normals(P, F) if N is None else N
    assert_same_topology_both_ways(monkeypatch, pair, (P, UV, F, N))


def _split_both(monkeypatch, pair, mesh, corner, tol):
    original = tm._mesh_normals                      # one normals call for both (see
    normals = original(mesh)                         # test_split_vertices)
    monkeypatch.setattr(tm, "_mesh_normals", lambda m: normals if m is mesh else original(m))
    out = []
    for k in pair[SPLIT]:
        monkeypatch.setattr(tm, "_split_kernels", lambda k=k: k)
        res, tangents, tsign, source = split_vertices(mesh, corner, angle_tol_deg=tol,
                                                      return_source=True)
        out.append([res.positions, res.faces, res.uvs, res.normals, tangents, tsign, source])
    for i, (a, b) in enumerate(zip(*out)):
        if a is None or b is None:
            assert a is None and b is None
            continue
        _assert_same_bits(a, b, f"split output {i}")


@pytest.mark.parametrize("name", FIXTURES)
@pytest.mark.parametrize("tol", [0.0, 1.0, 30.0])
def test_split_is_the_same_from_both_on_fixtures(monkeypatch, pair, name, tol):
    d = np.load(DATA / f"mikktspace_{name}.npz")
    mesh = TriMesh(d["positions"], d["faces"], d["uvs"], d["normals"])
    _split_both(monkeypatch, pair, mesh, d["tangents"].astype(np.float32), tol)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(case=split_cases())
def test_split_is_the_same_from_both_on_random_meshes(monkeypatch, pair, case):
    mesh, corner, tol = case
    _split_both(monkeypatch, pair, mesh, corner, tol)


def _parse_both(monkeypatch, pair, path):
    out = []
    for k in pair[SCAN]:
        monkeypatch.setattr(objio, "_compiled", lambda k=k: k)
        try:
            out.append(objio.parse_obj(path, flip_v=True))
        except ValueError as exc:
            out.append(str(exc))
    a, b = out
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            _assert_same_bits(x, y, name)
        else:
            assert x == y, name


@pytest.mark.filterwarnings("ignore:.*face corners have no:UserWarning")
@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(text=obj_texts())
def test_obj_parse_is_the_same_from_both_on_random_texts(monkeypatch, pair, tmp_path, text):
    path = tmp_path / "m.obj"
    path.write_text(text, newline="")
    _parse_both(monkeypatch, pair, path)


def test_obj_parse_is_the_same_from_both_on_the_shipped_meshes(monkeypatch, pair):
    objs = sorted((REPO / "scenes").rglob("*.obj")) + sorted((DATA).rglob("*.obj"))
    if not objs:
        pytest.skip("no OBJ file shipped")
    for path in objs:
        _parse_both(monkeypatch, pair, path)


# ---------------------------------------------------------------------------------------
# Fallback, fresh processes
# ---------------------------------------------------------------------------------------
FRESH = r"""
import json, sys, warnings
import numpy as np
warnings.simplefilter("always")
with warnings.catch_warnings(record=True) as caught:
    from mi_normalmap import _aot
    from mi_normalmap.tangents import topology as TT
    from mi_normalmap.tangents.numpy_baseline import vertex_normals
    d = np.load(sys.argv[1])
    P, UV, F = d["positions"].astype(np.float32), d["uvs"].astype(np.float32), d["faces"]
    topo = TT.build_topology(P, UV, F, vertex_normals(P, F), impl="numba")
print("RESULT " + json.dumps({
    "numba": "numba" in sys.modules,
    "status": _aot.status(_aot.KERNEL_MODULES[0]),
    "warnings": [str(w.message) for w in caught if w.category is _aot.AOTFallbackWarning],
    "corner_group": topo.corner_group.tobytes().hex(), "weld": topo.weld.tobytes().hex()}))
"""


def _fresh(**env) -> dict:
    full = {k: v for k, v in os.environ.items()
            if not k.startswith(("MI_NORMALMAP_AOT", "MI_NORMALMAP_TOPOLOGY"))}
    full.update(env)
    res = subprocess.run([sys.executable, "-c", FRESH, str(DATA / "mikktspace_torus.npz")],
                         capture_output=True, text=True, cwd=REPO, env=full)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(next(s for s in res.stdout.splitlines() if s.startswith("RESULT "))[7:])


@pytest.fixture(scope="module")
def aot_run():
    run = _fresh()
    assert run["status"] == "aot" and not run["numba"] and not run["warnings"], run
    return run


def _same_result(run, ref):
    assert run["corner_group"] == ref["corner_group"] and run["weld"] == ref["weld"]


def test_fallback_when_the_extension_is_missing(tmp_path, aot_run):
    run = _fresh(MI_NORMALMAP_AOT_DIR=str(tmp_path))
    assert run["status"] == "jit" and run["numba"]
    assert len(run["warnings"]) == 1 and "was not built" in run["warnings"][0]
    assert "make setup" in run["warnings"][0]
    _same_result(run, aot_run)


def test_fallback_when_the_extension_is_stale(tmp_path, aot_run):
    built = _aot.extension_path(TOPO)
    stem, _, rest = built.name.partition(".")
    stale = tmp_path / (stem.rsplit("_", 1)[0] + "_0123456789abcdef." + rest)
    shutil.copy(built, stale)                          # built from another source
    run = _fresh(MI_NORMALMAP_AOT_DIR=str(tmp_path))
    assert run["status"] == "jit" and run["numba"]
    assert len(run["warnings"]) == 1 and "built from other sources" in run["warnings"][0]
    assert stale.name in run["warnings"][0]
    _same_result(run, aot_run)


def test_fallback_when_the_extension_does_not_load(tmp_path, aot_run):
    (tmp_path / built_name()).write_bytes(b"not an ELF file")
    run = _fresh(MI_NORMALMAP_AOT_DIR=str(tmp_path))
    assert run["status"] == "jit" and run["numba"]
    assert len(run["warnings"]) == 1 and "does not load" in run["warnings"][0]
    _same_result(run, aot_run)


def built_name() -> str:
    return _aot.extension_path(TOPO).name


def test_jit_when_asked_without_a_warning(aot_run):
    run = _fresh(MI_NORMALMAP_AOT="0")
    assert run["status"] == "jit" and run["numba"] and not run["warnings"]
    _same_result(run, aot_run)


def test_the_name_changes_with_the_source(tmp_path):
    src = tmp_path / "k.py"
    src.write_text("x = 1\n")
    a = _aot.extension_name(TOPO, src)
    src.write_text("x = 2\n")
    assert _aot.extension_name(TOPO, src) != a
    assert _aot.extension_name(TOPO) == _aot.extension_path(TOPO).name.partition(".")[0]


GLTF_FRESH = r"""
import sys, numpy as np, mitsuba as mi, drjit as dr
import mi_normalmap as mn
mn.set_variant("llvm_ad_rgb"); mn.register()
from mi_normalmap import _aot
scene = mi.load_dict(mn.load_gltf(sys.argv[1], tangents="recompute"))
from mi_normalmap.io import obj
mesh = obj.parse_obj(sys.argv[2], flip_v=True)
assert obj._compiled() is not None
print("RESULT", "numba" in sys.modules, *[_aot.status(m) for m in _aot.KERNEL_MODULES])
"""


def test_a_fresh_gltf_load_and_obj_parse_do_not_import_numba(tmp_path):
    obj = tmp_path / "t.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MI_NORMALMAP_")}
    res = subprocess.run([sys.executable, "-c", GLTF_FRESH,
                          str(DATA / "gltf" / "sphere_mirrored.glb"), str(obj)],
                         capture_output=True, text=True, cwd=REPO, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    line = next(s for s in res.stdout.splitlines() if s.startswith("RESULT "))
    assert line.split()[1:] == ["False", "aot", "aot", "aot"], line


def test_the_extension_releases_the_gil(pair):
    """While one thread runs a kernel, another runs Python: its timestamps fall inside the
    kernel's run (none could with the GIL held for the call)."""
    aot, _ = pair[TOPO]
    words = np.arange(1 << 23, dtype=np.uint64)            # 64 MB: milliseconds of hashing
    h = np.zeros(4, np.uint64)
    window, stamps, done = [], [], threading.Event()

    def work():
        for _ in range(5):
            t0 = time.perf_counter()
            aot.hash_words(words, h)
            window.append((t0, time.perf_counter()))
        done.set()

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    try:
        th = threading.Thread(target=work)
        th.start()
        while not done.is_set():
            stamps.append(time.perf_counter())
        th.join()
    finally:
        sys.setswitchinterval(old)
    inside = sum(1 for s in stamps for a, b in window if a < s < b)
    assert inside > 0, (len(stamps), window)


def test_a_helper_called_from_python_runs_on_the_jit_with_a_warning(pair):
    """An entry point that lacks its ``aot`` types is a helper in the extension's module:
    called from Python it still gives the JIT's result, and says what is missing."""
    aot, jit = pair[TOPO]
    helper = aot._key_word                              # a helper: no aot types
    assert isinstance(helper, _aot._Helper)
    words = [np.uint32(0x80000000), np.uint32(7), np.uint32(0)]
    with pytest.warns(_aot.AOTFallbackWarning, match="no aot= argument types"):
        got = [int(helper(w)) for w in words]
    assert got == [int(jit._key_word(w)) for w in words] == [0, 7, 0]


# ---------------------------------------------------------------------------------------
# Arguments the extension was not built for
# ---------------------------------------------------------------------------------------
_WRONG = {
    "float64 array": lambda a: a.astype(np.float64),
    "big-endian array": lambda a: a.astype(a.dtype.newbyteorder(">")),
    "one dimension too many": lambda a: a[..., None],
    "strided": lambda a: np.repeat(a, 2, axis=-1)[..., ::2] if a.ndim else a,
    "list": lambda a: a.tolist(),
}


@pytest.mark.parametrize("wrong", sorted(_WRONG))
def test_a_mismatched_argument_raises_type_error_not_a_crash(pair, wrong):
    """pycc's extensions check no argument: a float64 array or a list where float32 is
    declared killed the process with SIGSEGV, and a strided or higher-dimensional array was
    read as if it were right. Every entry point now raises TypeError first, naming itself,
    the argument and the declared types. Run in a child process, so a crash fails the test
    instead of the whole session."""
    code = f"""
import numpy as np, sys
sys.path.insert(0, {str(REPO)!r})
from tests.test_aot import _WRONG
from mi_normalmap.meshes import _split_kernels as K
ct = np.zeros((10, 4), np.float32); t = np.zeros((10, 3), np.float32); w = np.zeros(10, np.float32)
try:
    K.unit_tangents(_WRONG[{wrong!r}](ct), t, w)
except TypeError as e:
    print("TypeError:", e)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    assert proc.stdout.startswith("TypeError: mi_normalmap.meshes._split_kernels.unit_tangents:"
                                  " argument 0 must be a 2-D <f4 (float32) array, C-contiguous"), \
        proc.stdout


def test_scalar_arguments_are_checked_and_matching_calls_pass(pair):
    aot, _ = pair["mi_normalmap.tangents.topology_kernels"]
    N = np.ones((10, 3), np.float32)
    out = np.zeros((10, 3), np.float32)
    with pytest.raises(TypeError, match=r"unit_normals: argument 2 must be a int64 number"):
        aot.unit_normals(N, out, 0.5, 10)
    with pytest.raises(TypeError, match=r"takes 4 arguments"):
        aot.unit_normals(N, out, 0)
    aot.unit_normals(N, out, np.int64(0), 10)          # numpy integers are numbers
    np.testing.assert_allclose(out, 1 / np.sqrt(3), rtol=1e-6)


def test_arg_types_parse_numba_signatures():
    assert _aot.arg_types("float32[:, ::1], int64[:], uint32, boolean[::1], float32") == (
        ("float32", 2, True), ("int64", 1, False), ("uint32", 0, False), ("bool", 1, True),
        ("float32", 0, False))
