"""The compiled OBJ scanner (:mod:`mi_normalmap.io._obj_scan`) gives what the Python path gives.

``parse_obj`` takes the compiled path when Numba imports and the file uses only what the
scanner reproduces exactly; anything else (and every error) goes to the Python path. So for
any text, ``parse_obj`` with the scanner must equal ``parse_obj`` without it: the same
arrays bit for bit, or the same error message. Random OBJ texts below mix every corner
format, negative indices, comments, CRLF, blank lines, materials, skipped statements,
numbers the scanner defers to Python's ``float`` (tiny, huge, long) and malformed lines.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mi_normalmap.io import obj as objio

pytest.importorskip("numba")

GOOD_NUMBERS = st.one_of(
    st.floats(-1e3, 1e3, allow_nan=False, width=32).map(lambda x: f"{x:.9g}"),
    st.floats(-1, 1, allow_nan=False).map(repr),                          # 17 digits
    st.sampled_from(["0", "-0", "1", "+2.5", "1e-30", "8.26636592e-17", "3.4e38", ".5",
                     "5.", "-.25e+2", "1E3", "0.000000000000000000000000012345",
                     "123456789012345678", "0.1", "1.0000000000000002"]),
)
BAD_NUMBERS = st.sampled_from(["1e", "x", "1.5.2", "nan", "inf", "1_0", "--1"])


@st.composite
def obj_texts(draw):
    """Valid files mostly (the compiled path), with a malformed line or index in some."""
    valid = draw(st.integers(0, 3)) > 0
    numbers = GOOD_NUMBERS if valid else st.one_of(GOOD_NUMBERS, BAD_NUMBERS)
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "vt 0 0", "vn 0 0 1"] if valid else []
    nv, nvt, nvn = (3, 1, 1) if valid else (0, 0, 0)
    for _ in range(draw(st.integers(1, 40))):
        kind = draw(st.sampled_from(["v", "v", "vt", "vn", "f", "f", "f", "usemtl", "mtllib",
                                     "g", "s", "#", "", "o"]))
        if kind == "v":
            lines.append("v " + " ".join(draw(numbers) for _ in range(draw(st.sampled_from(
                [3, 3, 3, 4, 6] if valid else [3, 2])))))
            nv += 1
        elif kind == "vt":
            lines.append("vt " + " ".join(draw(numbers) for _ in range(draw(st.integers(1, 3)))))
            nvt += 1
        elif kind == "vn":
            lines.append("vn " + " ".join(draw(numbers) for _ in range(3)))
            nvn += 1
        elif kind == "f":
            fmt = draw(st.sampled_from(["v", "v/t", "v//n", "v/t/n", "mixed", "v/", "v/t/"]))
            corners = []
            for _ in range(draw(st.sampled_from([3, 3, 4, 5] if valid else [3, 2]))):
                f = fmt if fmt != "mixed" else draw(st.sampled_from(["v", "v/t", "v//n",
                                                                    "v/t/n"]))

                def idx(count):
                    if valid:
                        k = draw(st.integers(1, count))
                        return str(k if draw(st.booleans()) else k - count - 1)
                    return str(draw(st.integers(-max(count, 1) - 1, max(count, 1) + 1)))
                ref = f.replace("v", idx(nv), 1).replace("t", idx(nvt)).replace("n", idx(nvn))
                corners.append(ref)
            lines.append("f " + " ".join(corners))
        elif kind == "usemtl":
            lines.append("usemtl " + draw(st.sampled_from(["wood", "metal", " wood ", ""])))
        elif kind == "mtllib":
            lines.append("mtllib a.mtl b.mtl")
        elif kind == "#":
            lines.append("# a comment v 1 2 3")
        else:
            lines.append(kind + (" group" if kind else ""))
        if draw(st.integers(0, 9)) == 0:
            lines[-1] += " # trailing"
    eol = draw(st.sampled_from(["\n", "\r\n", "\n\n"]))
    return eol.join(lines) + draw(st.sampled_from(["", eol]))


def _parse(path, compiled: bool):
    orig = objio._compiled_scan
    if not compiled:
        objio._compiled_scan = lambda p: None
    try:
        return objio.parse_obj(path, flip_v=True), None
    except ValueError as exc:
        return None, str(exc)
    finally:
        objio._compiled_scan = orig


def assert_same(path):
    (a, ea), (b, eb) = _parse(path, True), _parse(path, False)
    assert ea == eb
    if a is None:
        return
    a.groups_per_face(), b.groups_per_face()     # the compiled scan leaves o/g groups to later
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x == y, name


@pytest.mark.filterwarnings("ignore:.*face corners have no:UserWarning")
@settings(max_examples=400, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(obj_texts())
def test_compiled_scan_equals_python_path(tmp_path, text):
    path = tmp_path / "m.obj"
    path.write_bytes(text.encode())
    assert_same(path)


def test_compiled_scan_is_taken_for_an_exporter_file(tmp_path):
    rng = np.random.default_rng(3)
    P = rng.normal(size=(50, 3)).astype(np.float32)
    P[3] = (6.1e-17, 0, -1e-30)                              # deferred to float()
    UV = rng.random((50, 2)).astype(np.float32)
    F = rng.integers(0, 50, (80, 3))
    path = tmp_path / "e.obj"
    objio.write_obj_arrays(path, P, F, UV, P / np.linalg.norm(P, axis=1, keepdims=True))
    assert objio._compiled_scan(path) is not None
    assert_same(path)


def test_non_ascii_and_continuations_take_the_python_path(tmp_path):
    for text in ("v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl b\u00e9ton\nf 1 2 3\n",
                 "v 0 0 \\\n0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"):
        path = tmp_path / "u.obj"
        path.write_bytes(text.encode())
        assert objio._compiled_scan(path) is None
        assert_same(path)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 300), st.integers(1, 30), st.integers(0, 6), st.integers(0, 6),
       st.integers(0, 2**32 - 1))
def test_compiled_weld_equals_np_unique(n_corners, n_v, n_vt, n_vn, seed):
    """The compiled welding (buckets by v, sorted (vt, vn) inside) numbers the unique
    (v, vt, vn) rows as ``np.unique(axis=0)`` does, with the same inverse; corners without vt
    or vn (-1) and positions with one or many (vt, vn) both occur (one per position: the
    quick path)."""
    from mi_normalmap.io import _obj_scan
    from mi_normalmap.io.obj import _unique_rows

    rng = np.random.default_rng(seed)
    v = rng.integers(0, n_v, n_corners)
    vt = rng.integers(-1, n_vt, n_corners) if n_vt else np.full(n_corners, -1)
    vn = rng.integers(-1, n_vn, n_corners) if n_vn else np.full(n_corners, -1)
    pick = rng.random()
    if pick < 0.3:                                  # f a/a/a: one (vt, vn) per position
        vt, vn = v.copy(), v.copy()
    elif pick < 0.5:                                # one (vt, vn) per position, other numbers
        vt = (v * 7) % (n_vt + 1) - 1
        vn = np.full(n_corners, -1) if n_vn == 0 else (v * 3 + 1) % n_vn
    corners = np.stack([v, vt, vn], 1).astype(np.int64)
    rows, inverse = np.unique(corners, axis=0, return_inverse=True)
    got_rows, got_inverse = _unique_rows(corners, _obj_scan)
    np.testing.assert_array_equal(got_rows, rows)
    np.testing.assert_array_equal(got_inverse, inverse.reshape(-1))
    key_rows, key_inverse = _unique_rows(corners)   # the numpy path (without Numba)
    np.testing.assert_array_equal(key_rows, rows)
    np.testing.assert_array_equal(key_inverse, inverse.reshape(-1))


def test_fan_triangulation_of_triangles_is_the_general_one():
    """Triangles only (the quick return) give what the general fans give for the same
    polygons followed by a quad."""
    from mi_normalmap.io._polygons import fan_triangulate

    quick, polygon = fan_triangulate(np.full(7, 3))
    general, general_polygon = fan_triangulate(np.r_[np.full(7, 3), 4])
    np.testing.assert_array_equal(quick, general[:7])
    np.testing.assert_array_equal(polygon, general_polygon[:7])
    assert quick.dtype == polygon.dtype == np.int64


def _same_scan(a, b):
    if a is None or b is None:
        return a is None and b is None
    return all(np.array_equal(x, y) and x.dtype == y.dtype if isinstance(x, np.ndarray)
               else x == y for x, y in zip(a, b, strict=True))


@pytest.mark.filterwarnings("ignore:.*face corners have no:UserWarning")
@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(obj_texts(), st.integers(2, 7))
def test_runs_on_threads_equal_one_run(tmp_path, monkeypatch, text, runs):
    """Cut into runs of lines scanned on threads and joined (negative indices resolved across
    runs, the usemtl in effect carried over, deferred numbers placed), the scan gives what one
    run gives (or gives up alike); and parse_obj still equals the Python path."""
    from mi_normalmap.io import _obj_scan

    data = text.encode()
    assert _same_scan(_obj_scan.scan_obj(data, runs), _obj_scan.scan_obj(data, 1))
    monkeypatch.setenv("MI_NORMALMAP_OBJ_THREADS", str(runs))
    path = tmp_path / "m.obj"
    path.write_bytes(data)
    assert_same(path)


def test_runs_resolve_negative_indices_and_materials_across_cuts(tmp_path, monkeypatch):
    """A file written with relative (negative) indices only, materials switching every few
    faces and CRLF line ends: every cut (1 to 9 runs, several cuts at CR LF) gives the arrays
    of the Python path."""
    from mi_normalmap.io import _obj_scan

    rng = np.random.default_rng(5)
    lines = ["mtllib m.mtl"]
    for q in range(300):
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in rng.normal(size=(3, 3))]
        lines += [f"vt {u:.6f} {w:.6f}" for u, w in rng.random((3, 2))]
        lines.append(f"vn {rng.normal():.4f} {rng.normal():.4f} 1.0")
        if q % 7 == 0:
            lines.append(f"usemtl m{q % 3}")
        lines.append("f -3/-3/-1 -2/-2/-1 -1/-1/-1" if q % 2 else "f -3/-1/1 -2/-2/1 -1/-3/1")
    data = ("\r\n".join(lines) + "\r\n").encode()
    path = tmp_path / "neg.obj"
    path.write_bytes(data)
    one = _obj_scan.scan_obj(data, 1)
    assert one is not None and len(one[6]) == 3
    for runs in range(2, 10):
        cuts = _obj_scan.cut_lines(data, runs)
        assert len(cuts) == runs + 1 and all(data[c - 1] in b"\r\n" for c in cuts[1:-1])
        assert _same_scan(_obj_scan.scan_obj(data, runs), one)
        monkeypatch.setenv("MI_NORMALMAP_OBJ_THREADS", str(runs))
        assert_same(path)
    # a relative index reaching before the first element of the file, in a later run
    bad = data + b"f -1 -2 -9999\r\n"
    for runs in (1, 2, 5):
        assert _obj_scan.scan_obj(bad, runs) is None
    path.write_bytes(bad)
    monkeypatch.setenv("MI_NORMALMAP_OBJ_THREADS", "4")
    with pytest.raises(ValueError, match="index -9999 is invalid"):
        objio.parse_obj(path)


def test_default_runs():
    from mi_normalmap.io import _obj_scan

    assert _obj_scan.default_runs(1000) == 1
    assert 1 <= _obj_scan.default_runs(1 << 30) <= _obj_scan.MAX_RUNS


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80) | st.text(st.sampled_from("v 0.5\t\n\r\x0b\x0c#/\\\x7f\x85\x1f\x08"),
                                         max_size=80).map(str.encode),
       st.integers(0, 80), st.integers(0, 80))
def test_line_count_eight_bytes_at_a_time(data, a, b):
    """The pre-pass (eight bytes per step, ends byte by byte) counts line ends and finds the
    bytes the scan does not reproduce exactly as a byte loop does."""
    from mi_normalmap.io import _obj_scan

    lo, hi = sorted((min(a, len(data)), min(b, len(data))))
    part = data[lo:hi]
    odd = any(c >= 127 or c == 92 or (c < 32 and c not in (9, 10, 11, 12, 13)) for c in part)
    lines, got_odd = _obj_scan.line_count(np.frombuffer(data, np.uint8), lo, hi)
    assert bool(got_odd) == odd
    if not odd:
        assert lines == 1 + sum(c in (10, 11, 12, 13) for c in part)


@pytest.mark.parametrize("compiled", [True, False])
def test_triangles_only_faces_are_the_welded_corners(tmp_path, monkeypatch, compiled):
    """A file of triangles only takes its faces from the welded corners without the fan
    gather: the same int64 (F, 3) faces and polygon numbers as the fan path gives, which the
    same file with one quad (fan path) shows on its triangles."""
    if not compiled:
        monkeypatch.setattr(objio, "_compiled", lambda: None)
    head = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n"
    tris = "f 1/1 2/2 3/3\nf 2/2 4/4 3/3\nf -1/-1 -3/-2 -4/-4\nf 3/1 2/2 4/3\n"
    (tmp_path / "t.obj").write_text(head + tris)
    (tmp_path / "q.obj").write_text(head + tris + "f 1/1 2/2 4/4 3/3\n")
    t, q = objio.parse_obj(tmp_path / "t.obj"), objio.parse_obj(tmp_path / "q.obj")
    assert t.faces.dtype == np.int64 and t.faces.shape == (4, 3) and t.faces.flags.c_contiguous
    np.testing.assert_array_equal(t.polygon, np.arange(4))
    assert t.polygon.dtype == q.polygon.dtype
    np.testing.assert_array_equal(t.faces, q.faces[:4])
    np.testing.assert_array_equal(t.vertex_source, q.vertex_source)
    np.testing.assert_array_equal(q.polygon, [0, 1, 2, 3, 4, 4])


# --- the one-loop scanner, its runs sharing arrays, the compiled weld and vertex arrays ---

def _with_cuts(monkeypatch, cuts):
    """Make ``scan_obj`` cut its input at ``cuts`` (a list of offsets, 0 and len included)."""
    from mi_normalmap.io import _obj_scan

    monkeypatch.setattr(_obj_scan, "cut_lines", lambda data, runs: list(cuts))


def _every_cut(data: bytes, monkeypatch, path, runs=2):
    """``scan_obj`` with a cut after every line-end byte (2 runs) or every pair of them
    (3 runs) equals one run, and parse_obj the Python path."""
    from mi_normalmap.io import _obj_scan

    one = _obj_scan.scan_obj(data, 1)
    ends = [i + 1 for i, c in enumerate(data) if c in b"\r\n\v\f" and i + 1 < len(data)]
    picks = ([[p] for p in ends] if runs == 2 else
             [[p, q] for p in ends for q in ends if p < q][:200])
    path.write_bytes(data)
    for inner in picks:
        _with_cuts(monkeypatch, [0, *inner, len(data)])
        assert _same_scan(_obj_scan.scan_obj(data, runs), one), inner
        assert_same(path)
    monkeypatch.undo()


@pytest.mark.filterwarnings("ignore:.*face corners have no:UserWarning")
@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
@pytest.mark.parametrize("runs", [2, 3])
@pytest.mark.parametrize("text", [
    "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nvt 0 0\r\nf 1/1 2/1 3/1\r\nf -3/-1 -2/-1 -1/-1\r\n",
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\nusemtl b\nv 1 1 0\nf -1 -2 -3\nf 4 1 2",
    "f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n",              # an f before the v it references
    "v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 0 1 0\n",           # a relative index before any v: error
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\nf 1//-1 2//-1 3//-1\nvn 0 0 0\n"
    "f 1//2 2//2 3//2\n",                                   # a zero-length normal: error
    "v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n",           # a position not finite in float32
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 1\nf 1/1 2/2 4/1 3/2\nf 1/2 3/1 4/2 2/1 1/1\n",
])
def test_every_cut_gives_one_runs_result(tmp_path, monkeypatch, text, runs):
    """Runs cut anywhere at a line end (inside a CR LF too: the later run then starts with
    a blank line) give the one run's arrays: relative indices and the usemtl in effect
    carried across the cut, a forward reference accepted as the Python path accepts it, and
    the errors (relative index before any element, bad normal or position) the Python
    path's."""
    _every_cut(text.encode(), monkeypatch, tmp_path / "c.obj", runs)


@pytest.mark.parametrize("text", ["f 1 2 3", "v 0 0 0", "v 0 0 0\n", "\n", "# only\r\n", "f",
                                  "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3"])
def test_one_line_and_no_final_newline(tmp_path, text):
    path = tmp_path / "one.obj"
    path.write_bytes(text.encode())
    assert_same(path)


@pytest.mark.parametrize("runs", [1, 2, 3])
def test_short_corners_retry_with_more_room(tmp_path, monkeypatch, runs):
    """Corners shorter than the 4 bytes the first sizing assumes (``f 1 2 3``; relative
    ``f -1 -2 -3`` fill ``neg`` too) make the scan retry with room for the bound; the
    result is the Python path's."""
    from mi_normalmap.io import _obj_scan

    head = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    for body in ("f 1 2 3\n" * 500, "f -1 -2 -3\n" * 500, "f 1 2 3 1 2 3 1 2 3\n" * 200):
        data = (head + body).encode()
        calls = []
        real = _obj_scan._scan_spans
        monkeypatch.setattr(_obj_scan, "_scan_spans",
                            lambda *a: calls.append(a[2]) or real(*a))
        got = _obj_scan.scan_obj(data, runs)
        monkeypatch.undo()
        assert got is not None and len(got[3]) == body.count("\n") * len(body.split("\n")[0]
                                                                          .split()[1:])
        assert _same_scan(got, _obj_scan.scan_obj(data, 1))
        assert 2 in calls or runs > 1 or body.startswith("f -")
        monkeypatch.setenv("MI_NORMALMAP_OBJ_THREADS", str(runs))
        (tmp_path / "s.obj").write_bytes(data)
        assert_same(tmp_path / "s.obj")
        monkeypatch.delenv("MI_NORMALMAP_OBJ_THREADS")


@pytest.mark.parametrize("token", [
    "9007199254740992", "9007199254740993", "900719925474099.3", "123456789012345678",
    "1234567890123456789", "0.00000000000000001", "0.000000000000000000001", "1e22", "1e23",
    "1e-22", "1e-23", "4.9e-324", "1.7976931348623157e308", "2e308", "-0.0", "+0",
    "0e999", "00000000000000000000001.5", "1.00000000000000000000", "3.14159265358979323846",
    "1E+05", "7.e-3", ".000001",
])
def test_numbers_are_python_floats(tmp_path, token):
    """Each number is Python's ``float`` of its text, bit for bit: the quick path (mantissa
    of at most 18 digits and <= 2**53, power of ten up to 22) or deferred to ``float``."""
    from mi_normalmap.io import _obj_scan

    data = f"v {token} 0 0\nvt {token}\nvn 0 {token} 1\nf 1/1/1 1/1/1 1/1/1\n".encode()
    got = _obj_scan.scan_obj(data, 1)
    want = float(token)
    for value in (got[0][0, 0], got[1][0, 0], got[2][0, 1]):
        assert np.float64(value).tobytes() == np.float64(want).tobytes()
    assert got[1][0, 1] == 0.0


def test_weld_paths_equal_np_unique():
    """The three weld paths (every vt / vn equal to v or absent; one (vt, vn) per v; the
    general buckets, small ones insertion-sorted, a big one argsorted) number the rows as
    np.unique(axis=0) does."""
    from mi_normalmap.io import _obj_scan
    from mi_normalmap.io.obj import _unique_rows

    rng = np.random.default_rng(11)
    v = rng.integers(0, 40, 3000)
    v[v == 7] = 8                                            # an unused v
    cases = {
        "a/a/a": np.stack([v, v, v], 1), "a//a": np.stack([v, -np.ones_like(v), v], 1),
        "a": np.stack([v, -np.ones_like(v), -np.ones_like(v)], 1),
        "a/a": np.stack([v, v, -np.ones_like(v)], 1),
        "one per v": np.stack([v, (v * 7) % 13, (v * 3) % 5], 1),
        "general": np.stack([v, rng.integers(-1, 4, v.size), rng.integers(-1, 3, v.size)], 1),
        "big bucket": np.stack([np.r_[v, np.zeros(500, np.int64)],
                                rng.integers(-1, 300, v.size + 500),
                                rng.integers(-1, 2, v.size + 500)], 1),
    }
    for name, corners in cases.items():
        corners = np.ascontiguousarray(corners, np.int64)
        rows, inverse = np.unique(corners, axis=0, return_inverse=True)
        got_rows, got_inverse = _unique_rows(corners, _obj_scan)
        np.testing.assert_array_equal(got_rows, rows, err_msg=name)
        np.testing.assert_array_equal(got_inverse, inverse.reshape(-1), err_msg=name)


def test_vertex_arrays_equal_the_numpy_path():
    """The compiled vertex arrays (float32 positions, flipped uvs, normals divided by
    numpy's ``linalg.norm``) equal the numpy path's bit for bit, on random and awkward
    values (tiny, huge, negative zero, rows without vt)."""
    from pathlib import Path

    from mi_normalmap.io import _obj_scan
    from mi_normalmap.io import obj as o

    rng = np.random.default_rng(2)
    n = 5000
    pools = {"v": rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-30, 30, (n, 1)),
             "vt": rng.random((n, 2)) * 3 - 1,
             "vn": rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-150, 150, (n, 1))}
    pools["vt"][:5] = (-0.0, 1e-40)
    source = np.stack([rng.integers(0, n, n), rng.integers(-1, n, n), rng.integers(0, n, n)],
                      1).astype(np.int64)
    for flip in (False, True):
        for has_vt, has_vn in ((True, True), (False, True), (True, False)):
            want = o._vertex_arrays_numpy(Path("x"), pools, source, has_vt, has_vn, flip)
            got = o._vertex_arrays(_obj_scan, pools, source, has_vt, has_vn, flip)
            for a, b in zip(got, want):
                assert (a is None) == (b is None)
                if a is not None:
                    assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    pools["vn"][source[9, 2]] = 0.0
    assert o._vertex_arrays(_obj_scan, pools, source, True, True, True) is None


@pytest.mark.parametrize("runs", [1, 2])
def test_indices_of_every_length_and_offset(tmp_path, monkeypatch, runs):
    """Indices of 1 to 9 digits at every byte offset, with signs, blanks and line ends of
    each kind, two runs cut anywhere among them, equal the Python path's."""
    rng = np.random.default_rng(4)
    n = 20000
    lines = [f"v {i % 7} {i % 5}.5 -{i % 3}e-2" for i in range(n)] + ["vt 0.5 0.25"] * 3
    for _ in range(4000):
        refs = []
        for _ in range(rng.integers(3, 6)):
            k = int(rng.integers(1, n + 1)) if rng.random() < 0.9 else int(
                rng.integers(1, 10)) * 10 ** int(rng.integers(0, 4))
            k = min(k, n)
            s = str(k) if rng.random() < 0.8 else (f"+{k}" if rng.random() < 0.5
                                                   else str(k - n - 1))
            refs.append(s + (f"/{int(rng.integers(1, 4))}" if rng.random() < 0.5 else "/-1"))
        lines.append("f" + "".join(rng.choice([" ", "  ", "\t"]) + r for r in refs)
                     + rng.choice(["", " ", " # c"]))
    eols = rng.choice(["\n", "\r\n", "\r"], len(lines))
    text = "".join(line + e for line, e in zip(lines, eols)) + "f 1/1 2/2 300000000/3"
    path = tmp_path / "i.obj"
    path.write_text(text)
    monkeypatch.setenv("MI_NORMALMAP_OBJ_THREADS", str(runs))
    assert_same(path)                                 # (an out-of-range index: the error)
    path.write_text(text[:text.rindex("f 1/1")])
    assert objio._compiled_scan(path) is not None
    assert_same(path)
